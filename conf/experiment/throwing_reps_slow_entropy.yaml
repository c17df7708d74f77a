# @package _global_
# Model-free REPS on ball throwing (experiment=fig3_throwing_reps) with a quarter of a nat of
# entropy loss per update in place of 1 and a KL bound of 1 nat in place of 0.5 (beyond the
# paper): with the defaults every update spends its whole entropy bound, and after 250 updates
# (5000 throws) the exploration has shrunk too far to move the mean. What it gains and costs:
# docs/results/fig3_throwing.md, "Model-free REPS: the entropy bound".
#   gpreps-train -m experiment=throwing_reps_slow_entropy
defaults:
  - fig3_throwing_reps
  - _self_

algorithm:
  learner:
    epsilon: 1.0
    max_entropy_loss: 0.25

trainer:
  max_episodes: 5000

hydra:
  sweep:
    dir: multirun/throwing_reps_slow_entropy
  sweeper:
    params:
      seed: 5,6,7
