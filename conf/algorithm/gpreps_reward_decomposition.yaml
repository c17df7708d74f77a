# GPREPS (reward decomposition, the journal version): a GP per reward term on (s, omega) from the real episodes; minus their sum scores M artificial samples.
learner:
  _target_: gpreps.learners.reps.ContextualREPS
  epsilon: 1.0
  features: linear         # phi(s) of the value function V(s) (eq. 4): linear | quadratic | rbf (bumps on a grid, rbf_centres per dim) | per_context
  rbf_centres: 5           # grid points per context dimension of features: rbf (5 x 5 bumps on throwing)
  policy_features: linear  # phi(s) of the policy mean a + A phi(s): linear (paper) | quadratic
  covariance: entropy      # ml (textbook, the paper's) | old_mean (bolero) | entropy (docs/results/upper_level_learners.md)
  max_entropy_loss: 1.0    # nats per update (covariance: entropy)
source:
  _target_: gpreps.sources.RewardDecomposition
  num_samples: 500
  gp:  # a factory, called per fit; _target_: any class with SparseGP's interface
    _target_: gpreps.models.gp.SparseGP
    _partial_: true
    num_inducing: 50
    approximation: fitc
    iterations: 150
initial_episodes: 10
model_updates: 1        # policy updates per draw: each further one re-samples the same fitted model
episodes_per_update: 1
max_episodes: 40       # default budget of real episodes (trainer.max_episodes)
