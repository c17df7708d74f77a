# @package _global_
# Table 2's GPREPS line with three model-based policy updates per real episode (each re-samples
# the model fitted for that episode; a third of a nat of entropy each, so that exploration
# shrinks per real episode as with one update): the journal version's suggestion against
# PILCO. 5 seeds, 40 real episodes; experiments/table2_pendulum.py reads the sweep like the others.
#   gpreps-train -m experiment=table2_pendulum_gpreps_model_updates
defaults:
  - table2_pendulum_gpreps

algorithm:
  model_updates: 3
  learner:
    max_entropy_loss: 0.333

trainer:
  max_episodes: 40

hydra:
  sweep:
    dir: multirun/table2_pendulum_gpreps_model_updates
