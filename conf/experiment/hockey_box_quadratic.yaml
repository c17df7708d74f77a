# @package _global_
# GPREPS on robot hockey over the whole context box (the paper's strike node, the paper's reward)
# with a policy mean quadratic in the context and 2000 model samples x 5 predicted plays per
# update in place of 500 x 20 (the same 10,000 predicted plays): experiment=hockey_disc_quadratic
# trained on the box. What it gains and costs: docs/results/fig6_hockey.md, "A policy quadratic in
# the context".
#   gpreps-train experiment=hockey_box_quadratic seed=5
#   gpreps-train -m experiment=hockey_box_quadratic seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - override /task: hockey
  - override /algorithm: gpreps

task:
  context_shape: box
algorithm:
  learner:
    policy_features: quadratic
  source:
    num_samples: 2000
    num_trajectories: 5
trainer:
  max_episodes: 100
  eval_every: 10
