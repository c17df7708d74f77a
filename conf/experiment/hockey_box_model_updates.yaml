# @package _global_
# GPREPS on robot hockey trained on the whole box with the quadratic policy mean and 2000 x 5
# model samples (as hockey_box_quadratic) and three model-based policy updates per real episode,
# each allowed a third of a nat of entropy loss (as throwing_model_updates): beyond the paper,
# which updates once per episode. What it gains and costs: docs/results/fig6_hockey.md,
# "A policy quadratic in the context".
#   gpreps-train experiment=hockey_box_model_updates seed=5
#   gpreps-train -m experiment=hockey_box_model_updates seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - hockey_box_quadratic
  - _self_

algorithm:
  model_updates: 3
  learner:
    max_entropy_loss: 0.333
