# @package _global_
# GPREPS on robot hockey trained on the AAAI text's disc of contexts, with a policy mean quadratic
# in the context (beyond the paper's linear one) and 2000 model samples x 5 predicted plays per
# update in place of 500 x 20 (the same 10,000 predicted plays; REPS's effective sample size rises
# from about 140 to about 550, more than the 150 coefficients of the quadratic mean need). What it
# gains and costs: docs/results/fig6_hockey.md, "A policy quadratic in the context".
#   gpreps-train experiment=hockey_disc_quadratic seed=5
#   gpreps-train -m experiment=hockey_disc_quadratic seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - override /task: hockey
  - override /algorithm: gpreps

task:
  context_shape: disc
algorithm:
  learner:
    policy_features: quadratic
  source:
    num_samples: 2000
    num_trajectories: 5
trainer:
  max_episodes: 100
  eval_every: 10
