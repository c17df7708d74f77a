# @package _global_
# GPREPS on ball throwing with three model-based policy updates per real throw (as
# throwing_model_updates), a policy mean quadratic in the target and 2000 model samples x 5
# predicted throws per update in place of 500 x 20 (the same 10,000 predicted throws; REPS's
# effective sample size rises from about 120 to about 440, for the quadratic mean's 246
# coefficients). Beyond the paper (one update per throw, a linear mean): 0.92 m after 40 throws,
# 0.18 m after 60 (5 seeds); with algorithm.learner.features=quadratic as well 0.64 / 0.20 m.
# What it costs: docs/results/fig3_throwing.md, "Step size" and "To 60 throws".
#   gpreps-train experiment=throwing_model_updates_quadratic seed=7
#   gpreps-train -m experiment=throwing_model_updates_quadratic seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - throwing_model_updates
  - _self_

algorithm:
  learner:
    policy_features: quadratic
  source:
    num_samples: 2000
    num_trajectories: 5
