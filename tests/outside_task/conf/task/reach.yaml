# A task of the user's own module (reach_task.py, importable through PYTHONPATH).
_target_: reach_task.ReachTask
context_names: [target]
context_low: [0.5]
context_high: [1.5]
eval_grid: [5]
gain: 2.0
noise: 0.01
force_cost: 0.01
initial_mean: 0.3
initial_std: 0.2
