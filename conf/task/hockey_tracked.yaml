# Robot hockey as in the paper's real-robot experiment: tracked pucks (30 Hz camera, Butterworth
# smoothing) and desired travel d* in [0, 0.6] m. task=hockey_tracked (model: conf/model/hockey_tracked.yaml).
defaults:
  - hockey
  - _self_
context_high: [2.5, 1.5, 0.6]
tracking: {enabled: true, rate: 30.0, noise: 0.005, cutoff: 5.0, order: 2}
