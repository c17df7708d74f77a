# @package _global_
# GPREPS on ball throwing as experiment=throwing_model_updates_quadratic (three model updates per
# real throw, a policy mean quadratic in the target, 2000 x 5 model samples) with a value
# function quadratic in the target too, and a reward that keeps the learner inside the joint
# limits and balanced (beyond the journal's): f_c charged from 0.05 rad / 0.5 rad/s inside each
# limit (the `limits` flag keeps the limits themselves) and the CoM's squared distance outside
# the foot charged at 10000 per m^2 and step. What it gains and costs: docs/results/fig3_throwing.md,
# "Within the limits and balanced".
#   gpreps-train experiment=throwing_within_limits seed=7 trainer.max_episodes=60
#   gpreps-train -m experiment=throwing_within_limits seed=5,6,7,8,9 trainer.max_episodes=60 trainer.num_threads=1
defaults:
  - throwing_model_updates_quadratic
  - _self_

task:
  penalty_margin: [0.05, 0.5]
  balance_weight: 10000.0
algorithm:
  learner:
    features: quadratic
