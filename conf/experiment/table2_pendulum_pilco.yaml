# @package _global_
# Paper Table 2 (PILCO line) on the 4-link pendulum: conf/algorithm/pilco.yaml (~6 s of random
# experience, then one real episode per update), 5 seeds.
#   gpreps-train -m experiment=table2_pendulum_pilco
defaults:
  - override /task: pendulum
  - override /algorithm: pilco
  - override /logger: tensorboard
  - override /hydra/launcher: joblib

algorithm:
  learner:
    iterations: 30

trainer:
  max_episodes: 30
  progress: false
  num_threads: 1

hydra:
  launcher:
    n_jobs: 1
  sweep:
    dir: multirun/table2_pendulum_pilco
  sweeper:
    params:
      seed: 0,1,2,3,4
