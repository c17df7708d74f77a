# @package _global_
# GPREPS on robot hockey as experiment=hockey_box_model_updates (the whole box, a quadratic policy
# mean, 2000 x 5 model samples, three model-based updates per real episode) with a value function
# of Gaussian bumps over the contexts (5 per dimension, 125) in place of the linear one: beyond
# the paper, as throwing's experiment=throwing_rbf_value, for the box's rim where the grid error
# is. Measured level with the linear V on the grid and worse on the disc (5 seeds):
# docs/results/fig6_hockey.md, "A value function of Gaussian bumps".
#   gpreps-train experiment=hockey_box_rbf_value seed=5
#   gpreps-train -m experiment=hockey_box_rbf_value seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - hockey_box_model_updates
  - _self_

algorithm:
  learner:
    features: rbf
