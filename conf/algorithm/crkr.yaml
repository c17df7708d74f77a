# Cost-regularized kernel regression (Kober et al. 2010), linear kernel as in the paper.
learner:
  _target_: gpreps.learners.crkr.CrKR
  lam: 0.5
source:
  _target_: gpreps.sources.RealEpisodes
  window: 200
initial_episodes: 20
episodes_per_update: 20
max_episodes: 1000       # default budget of real episodes (trainer.max_episodes)
