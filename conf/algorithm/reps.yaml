# Model-free contextual REPS on the real episodes only.
learner:
  _target_: gpreps.learners.reps.ContextualREPS
  epsilon: 0.5
  features: linear         # phi(s) of the value function V(s) (eq. 4): linear | quadratic | rbf (bumps on a grid, rbf_centres per dim)
  rbf_centres: 5           # grid points per context dimension of features: rbf (5 x 5 bumps on throwing)
  policy_features: linear  # phi(s) of the policy mean a + A phi(s): linear (paper) | quadratic
  covariance: entropy      # ml (textbook, the paper's) | old_mean (bolero) | entropy (docs/results/upper_level_learners.md)
  max_entropy_loss: 1.0    # nats per update (covariance: entropy)
source:
  _target_: gpreps.sources.RealEpisodes
  window: 200              # most recent real episodes used per update
initial_episodes: 20
episodes_per_update: 20
max_episodes: 1000       # default budget of real episodes (trainer.max_episodes)
