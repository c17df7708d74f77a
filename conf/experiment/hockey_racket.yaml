# @package _global_
# GPREPS on robot hockey over the whole context box with the strike node on the racket's contact
# (task.strike_inputs=racket: 7 numbers from omega by the arm's forward kinematics in place of the
# paper's 15-D omega) and the blade's depth below the floor charged (task.floor_weight=10 per m,
# beyond the paper's reward: the simulated robot does not collide with the floor). What it gains
# and costs: docs/results/fig6_hockey.md, "The strike node on the racket's contact".
#   gpreps-train experiment=hockey_racket seed=5
#   gpreps-train -m experiment=hockey_racket seed=5,6,7,8,9 trainer.num_threads=1
defaults:
  - override /task: hockey
  - override /algorithm: gpreps

task:
  strike_inputs: racket
  floor_weight: 10.0
trainer:
  max_episodes: 100
  eval_every: 10
