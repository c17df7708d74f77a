# @package _global_
# GPREPS on ball throwing as experiment=throwing_within_limits (three model updates per real
# throw, policy mean and value function quadratic in the target, 2000 x 5 model samples, the
# limits' margin and the balance cost) with forward models that predict the throws better
# (beyond the paper): the release node learns only the ball's offset from the hand, whose state
# is the chain's known kinematics (task.release_model=hand), and the robot's dynamics GP has
# 300 pseudo inputs and propagates its mean (sample_scale 0). Held-out throws' predicted
# error: 0.03 - 0.06 m against 0.12 - 0.27 m; what it gains in learning:
# docs/results/fig3_throwing.md, "What limits the speed: the models".
#   gpreps-train experiment=throwing_accurate_models seed=7
#   gpreps-train -m experiment=throwing_accurate_models seed=10,11,12,13,14 trainer.num_threads=1
defaults:
  - throwing_within_limits
  - _self_

task:
  release_model: hand
model:
  nodes:
    dynamics:
      sample_scale: 0.0
      gp:
        num_inducing: 300
