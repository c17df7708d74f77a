# Ball throwing with a 4-link planar robot keeping its balance (gpreps/tasks/throwing.py).
_target_: gpreps.tasks.throwing.ThrowingTask
context_names: [target_x, target_y]
context_low: [5.0, 0.0]          # target x (m), y (m) (paper)
context_high: [15.0, 4.0]
eval_grid: [5, 5]
lengths: [0.5, 0.5, 1.0, 1.0]    # ankle-knee, knee-hip, hip-shoulder, arm (m) (paper)
masses: [17.5, 17.5, 26.5, 8.5]  # kg (paper)
gravity: 9.81
duration: 2.0                    # s, movement length
control_dt: 0.02                 # s, controller (and forward-model) period
substeps: 3                      # RK4 steps per control period
kp: [400.0, 400.0, 400.0, 400.0] # PD on joint accelerations (1/s^2) + inverse-dynamics feed-forward
kd: [40.0, 40.0, 40.0, 40.0]     # 1/s
torque_limit: [400.0, 400.0, 300.0, 150.0]  # N m
dmp_weights: 10                  # basis functions per joint (paper)
heel: 0.1                        # m behind the ankle
toe: 0.2                         # m in front of the ankle
liftoff_cop: 1.0                 # m beyond the toe counted where the foot would lift off
drag: 0.01                       # 1/m, quadratic air drag
flight_time: 3.0                 # s
ball_dt: 0.05                    # s between recorded ball states
balance: com                     # f_c: com (CoM outside the foot; default, a state-only f_c(x_t) as the paper's) | capture_point | cop
fall_penalty: 100.0              # c1
energy_cost: 0.004               # c2 (H = diag(1 / torque_limit^2))
demo_windup_amplitude: [0.0, 0.0, 0.0, 1.0]
demo_swing_amplitude: [0.0, 0.0, 0.15, 1.0]  # ankle, knee, hip, shoulder (rad): arm swing + a small forward lean of the hip
demo_windup: [0.2, 1.0]          # s
demo_swing: [0.7, 1.5]           # s
demo_release: 0.8                # s
# exploration: the max change (rad) a weight's std makes to its joint's desired angle, per joint
initial_weight_std: [0.005, 0.005, 0.02, 0.15]    # ankle, knee, hip, shoulder
initial_release_std: 0.07        # s
far_region: [13.0, 3.0]          # targets beyond it in x and y are reported apart (eval_error_far; the paper: errors grow there)
