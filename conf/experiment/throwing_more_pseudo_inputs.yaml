# @package _global_
# GPREPS on ball throwing as experiment=throwing_rbf_value (three model updates per real throw, a
# policy mean quadratic in the target, 2000 x 5 model samples, the limits' margin and the balance
# cost, the release learned from the hand's kinematics, the dynamics GP propagating its mean, a
# value function of Gaussian bumps over the targets) with 500 pseudo inputs in the robot's
# dynamics GP in place of 300 (beyond the paper): held-out throws predicted a little better
# (docs/results/fig3_throwing.md, "Models that predict the throws"), and in learning what
# docs/results/fig3_throwing.md, "500 pseudo inputs", measures.
#   gpreps-train experiment=throwing_more_pseudo_inputs seed=7
#   gpreps-train -m experiment=throwing_more_pseudo_inputs seed=10,11,12,13,14 trainer.num_threads=1
defaults:
  - throwing_rbf_value
  - _self_

model:
  nodes:
    dynamics:
      gp:
        num_inducing: 500
