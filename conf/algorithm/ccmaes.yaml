# Contextual CMA-ES (Abdolmaleki et al. 2017) on the real episodes: each update uses exactly the
# episodes drawn from the current policy (window = episodes_per_update), as CMA-ES requires.
learner:
  _target_: gpreps.learners.ccmaes.ContextualCMAES
  mu_fraction: 0.5
  baseline_degree: 2
source:
  _target_: gpreps.sources.RealEpisodes
  window: ${algorithm.episodes_per_update}
initial_episodes: 20
episodes_per_update: 20
max_episodes: 1000       # default budget of real episodes (trainer.max_episodes)
