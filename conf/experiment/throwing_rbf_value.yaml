# @package _global_
# GPREPS on ball throwing as experiment=throwing_accurate_models (three model updates per real
# throw, a policy mean quadratic in the target, 2000 x 5 model samples, the limits' margin and the
# balance cost, the release learned from the hand's kinematics, a 300-pseudo-input dynamics GP
# propagating its mean) with a value function of Gaussian bumps over the targets in place of a
# quadratic one (beyond the paper): where the models predict a limit violation at the far corner
# of the box, a quadratic V(s) cannot follow the drop of the returns there, the corner's samples
# lose their weight and its policy mean drifts; the bumps keep that region's share. What it gains:
# docs/results/fig3_throwing.md, "The far corner: a value function that follows the returns".
#   gpreps-train experiment=throwing_rbf_value seed=7
#   gpreps-train -m experiment=throwing_rbf_value seed=10,11,12,13,14 trainer.num_threads=1
defaults:
  - throwing_accurate_models
  - _self_

algorithm:
  learner:
    features: rbf
