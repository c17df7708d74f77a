# @package _global_
# Table 2's GPREPS line with ten model-based policy updates per real episode in place of
# experiment=table2_pendulum_gpreps_model_updates's three, each on a fresh sample of the model
# fitted for that episode and allowed a tenth of a nat of entropy loss (so that exploration
# shrinks per real episode as with one update); 30 real episodes. Beyond the paper; what it
# gains and costs (and five updates, algorithm.model_updates=5
# algorithm.learner.max_entropy_loss=0.2): docs/results/table2_pendulum.md, "More model-based
# updates per real episode".
#   gpreps-train -m experiment=table2_pendulum_gpreps_ten_updates
#   python experiments/table2_pendulum.py multirun/table2_pendulum_gpreps_ten_updates
defaults:
  - table2_pendulum_gpreps_model_updates
  - _self_

algorithm:
  model_updates: 10
  learner:
    max_entropy_loss: 0.1

trainer:
  max_episodes: 30

hydra:
  sweep:
    dir: multirun/table2_pendulum_gpreps_ten_updates
