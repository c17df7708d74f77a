# The cannon: toy contextual task with analytic flight (gpreps/tasks/cannon.py).
_target_: gpreps.tasks.cannon.CannonTask
context_names: [distance, height]
context_low: [3.0, 0.0]       # target distance (m), target height (m)
context_high: [8.0, 2.0]
eval_grid: [5, 5]
dt: 0.05                      # s between ball samples
duration: 2.0                 # s of flight recorded
gravity: 9.81
launch_height: 0.0
speed_cost: 0.002             # c in -c * speed^2
angle_noise: 0.01             # rad, launch noise of the "real system"
speed_noise: 0.02             # relative launch-speed noise
initial_mean: [0.6, 6.0]      # angle (rad), speed (m/s): lands ~3.4 m away
initial_std: [0.15, 1.5]
