# @package _global_
# GPREPS on robot hockey over the whole context box with experiment=hockey_disc_quadratic's
# settings (the paper's strike node and reward; a policy mean quadratic in the context; 2000 model
# samples x 5 predicted plays per update in place of 500 x 20): that experiment trained on the box.
# What it gains and costs: docs/results/fig6_hockey.md, "A policy quadratic in the context".
#   gpreps-train experiment=hockey_box_quadratic seed=5
#   gpreps-train -m experiment=hockey_box_quadratic seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - hockey_disc_quadratic
  - _self_

task:
  context_shape: box
