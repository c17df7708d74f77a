# Robot hockey as in the paper's real-robot experiment: tracked pucks (30 Hz camera, Butterworth
# smoothing) and desired travel d* in [0, 0.6] m. task=hockey_tracked (model: conf/model/hockey_tracked.yaml).
defaults:
  - hockey
  - _self_
context_high: [2.5, 1.5, 0.6]
tracking: {enabled: true, rate: 30.0, noise: 0.005, cutoff: 5.0, order: 2}
# the zero-phase 5 Hz filter spreads a contact's velocity jump over ~0.1 s each side (and the 30 Hz
# samples add 33 ms): without this margin the collision node learned the blurred velocities, and
# the models predicted 0.13 m of travel where the target went 0.97 m (30 episodes, seed 0)
contact_margin: 0.2
# the journal's real-robot box (b_x [1.5, 2], b_y [0.4, 0.8], d* [0, 0.6] m), b_y clipped to this box's 0.5
journal_box: [[1.5, 0.5, 0.0], [2.0, 0.8, 0.6]]
