# Robot hockey as in the paper's real-robot experiment: tracked pucks (30 Hz camera, Butterworth
# smoothing) and desired travel d* in [0, 0.6] m. task=hockey_tracked (model: conf/model/hockey_tracked.yaml).
defaults:
  - hockey
  - _self_
context_high: [2.5, 1.5, 0.6]
tracking: {enabled: true, rate: 30.0, noise: 0.005, cutoff: 5.0, order: 2}
# the zero-phase filter spreads a contact's velocity jump over the samples around it: the models
# read the velocities this far from a contact (hockey.yaml; why 0.2 s: docs/design/hockey.md)
contact_margin: 0.2
# the journal's real-robot box (b_x [1.5, 2], b_y [0.4, 0.8], d* [0, 0.6] m), b_y clipped to this box's 0.5
journal_box: [[1.5, 0.5, 0.0], [2.0, 0.8, 0.6]]
