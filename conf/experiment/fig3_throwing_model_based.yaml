# @package _global_
# Paper Fig. 3 (model-based half): GPREPS, GP direct and GPREPS (reward decomposition, the
# journal's) on ball throwing, 5 seeds, 60 real
# episodes (10 initial + 1 per update), M = 500 artificial samples x L = 20 trajectories.
#   gpreps-train -m experiment=fig3_throwing_model_based
#   then experiment=fig3_throwing_reps and experiment=fig3_throwing_extra_context, and
#   python experiments/aggregate.py multirun/fig3_throwing_model_based multirun/fig3_throwing_reps \
#       multirun/fig3_throwing_extra_context --name fig3_throwing   (flags: docs/results/fig3_throwing.md)
defaults:
  - override /task: throwing
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

trainer:
  max_episodes: 60
  progress: false

hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/fig3_throwing_model_based
  sweeper:
    params:
      algorithm: gpreps,gp_direct,gpreps_reward_decomposition
      seed: 0,1,2,3,4
