# GPREPS with contextual CMA-ES (gpreps/learners/ccmaes.py) as the upper-level learner on the M model
# samples, drawn fresh from the current policy every update, instead of REPS; the rest as gpreps.yaml.
learner:
  _target_: gpreps.learners.ccmaes.ContextualCMAES
  mu_fraction: 0.5
  baseline_degree: 2
source:
  _target_: gpreps.sources.ModelRollouts
  graph: ${model}          # conf/model/<task>.yaml
  num_samples: 500             # M
  num_trajectories: 20         # L
  dtype: float32
  device: cpu
initial_episodes: 10
model_updates: 1        # policy updates per draw: each further one re-samples the same fitted model
episodes_per_update: 1
max_episodes: 40       # default budget of real episodes (trainer.max_episodes)
