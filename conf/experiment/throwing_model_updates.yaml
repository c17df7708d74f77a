# @package _global_
# GPREPS on ball throwing with three model-based policy updates per real throw (beyond the paper,
# which updates once per throw), each allowed a third of a nat of entropy loss so that the
# exploration shrinks per real throw as with one update; about 3x the update time. What it
# gains and costs: docs/results/fig3_throwing.md, "Step size".
#   gpreps-train experiment=throwing_model_updates seed=7
#   gpreps-train -m experiment=throwing_model_updates seed=5,6,7,8,9
defaults:
  - override /task: throwing
  - override /algorithm: gpreps

algorithm:
  model_updates: 3
  learner:
    max_entropy_loss: 0.333
