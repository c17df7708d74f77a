# @package _global_
# GPREPS on robot hockey as experiment=hockey_box_model_updates (trained on the whole box, the
# quadratic policy mean, 2000 x 5 model samples) with five model-based policy updates per real
# episode in place of three, each allowed a fifth of a nat of entropy loss (so that the
# exploration shrinks per real episode as with one update): beyond the paper, which updates once
# per episode. What it gains and costs: docs/results/fig6_hockey.md, "Five model-based updates
# per episode".
#   gpreps-train experiment=hockey_box_five_updates seed=5
#   gpreps-train -m experiment=hockey_box_five_updates seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - hockey_box_model_updates
  - _self_

algorithm:
  model_updates: 5
  learner:
    max_entropy_loss: 0.2
