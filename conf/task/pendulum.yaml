# Balancing a 4-link planar pendulum (paper Table 2; gpreps/tasks/pendulum.py). Single context
# (C = 0): omega = the gains of a linear state-feedback controller u = sat(K x).
_target_: gpreps.tasks.pendulum.PendulumTask
# -- the pendulum: the throwing task's planar chain on a driven pivot, total 2 m and 70 kg ------
lengths: [0.5, 0.5, 0.5, 0.5]     # m: four equal links
masses: [25.0, 20.0, 15.0, 10.0]  # kg: heavier towards the base, like a standing body (sum 70)
gravity: 9.81
damping: 10.0                     # N m s/rad per joint (geared joints' viscous friction): the fastest open-loop
                                  # mode grows 1.34x per control step, not 2.2x undamped, so a random controller
                                  # stands 0.42 s (mean of 40), not 0.27 s, and its falls stay gentle enough to learn
                                  # from (undamped, a GP fitted on them predicted balancing worse than "no change")
# -- the episode --------------------------------------------------------------------------
control_dt: 0.05                  # s, torque held per step
substeps: 4                       # RK4 steps per control step
duration: 3.0                     # s: 60 steps
torque_limit: [600.0, 400.0, 250.0, 100.0]  # N m per joint (base first)
saturation: sin                   # u = u_max sin(v / u_max) (PILCO's squashing) | clip | none
fall_angle: 1.0                   # rad from the vertical, any link: fallen (flag `fell`), the episode stops
fall_cost: 10.0                   # per step from the fall on (~ x^T Q x of a chain hanging down, pi^2)
start_std: 0.1                    # rad per joint angle, velocities 0 ("randomly distributed starting angles")
# -- the reward: -sum_t x_t^T Q x_t, x = [q (rad), qd (rad/s)] -----------------------------
Q: [1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 0.1]  # diagonal (or a full 8 x 8 list); must be PSD
# -- the lower-level policy and the initial (random) policy -----------------------------------
offset: false                     # true: u = sat(K x + k), omega gains k (4) after K
initial_gain_std: [100.0, 10.0]   # std of each angle gain (N m/rad) and velocity gain (N m s/rad), mean 0
initial_offset_std: 10.0          # N m, with offset
eval_starts: 20                   # evaluation: the policy mean from 20 start states fixed per run
