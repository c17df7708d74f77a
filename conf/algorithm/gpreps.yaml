# GPREPS (paper Table 1): REPS on M artificial samples x L trajectories from learned GP models.
learner:
  _target_: gpreps.learners.reps.ContextualREPS
  epsilon: 1.0
  features: linear         # phi(s) of the value function V(s) (eq. 4): linear | quadratic | rbf (bumps on a grid, rbf_centres per dim) | per_context
  rbf_centres: 5           # grid points per context dimension of features: rbf (5 x 5 bumps on throwing)
  policy_features: linear  # phi(s) of the policy mean a + A phi(s): linear (paper) | quadratic
  covariance: entropy      # ml (textbook, the paper's) | old_mean (bolero) | entropy (docs/results/upper_level_learners.md)
  max_entropy_loss: 1.0    # nats per update (covariance: entropy)
source:
  _target_: gpreps.sources.ModelRollouts
  graph: ${model}          # conf/model/<task>.yaml
  num_samples: 500             # M
  num_trajectories: 20         # L
  omegas_per_context: 1        # K: M / K contexts with K omegas each (K > 1 for learner.features: per_context)
  dtype: float32
  device: cpu
initial_episodes: 10
model_updates: 1        # policy updates per draw: each further one re-samples the same fitted model
                        # (k > 1: learner.max_entropy_loss 1/k keeps exploration shrinking per real
                        # episode as with one; docs/results/fig3_throwing.md, "Step size")
episodes_per_update: 1
max_episodes: 40       # default budget of real episodes (trainer.max_episodes)
