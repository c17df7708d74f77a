# @package _global_
# Paper Table 2 (GPREPS line) on the 4-link pendulum: 400 artificial samples x 10 trajectories, ~6 s
# of random experience first (15 episodes: a random controller stands 0.42 s), one real episode per
# update, 5 seeds. experiments/table2_pendulum.py turns the sweeps into the table.
#   gpreps-train -m experiment=table2_pendulum_gpreps
#   (and experiment=table2_pendulum_pilco, experiment=table2_pendulum_reps)
defaults:
  - override /task: pendulum
  - override /algorithm: gpreps
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

algorithm:
  initial_episodes: 15
  source:
    num_samples: 400
    num_trajectories: 10

trainer:
  max_episodes: 70
  progress: false
  num_threads: 1

hydra:
  launcher:
    n_jobs: 1
  sweep:
    dir: multirun/table2_pendulum_gpreps
  sweeper:
    params:
      seed: 0,1,2,3,4
