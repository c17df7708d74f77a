# Ball throwing with a 4-link planar robot within human-like joint limits (gpreps/tasks/throwing.py).
# Settings from the AAAI paper unless marked (journal): Kupcsik et al., Artificial Intelligence 247, 2017.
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
torque_limit: [600.0, 600.0, 450.0, 225.0]  # N m: within the joint limits below, 2/3 of these cannot reach (15, 4) m (docs/design/throwing.md)
dmp_weights: 10                  # basis functions per joint (paper)
heel: 0.1                        # m behind the ankle
toe: 0.2                         # m in front of the ankle
liftoff_cop: 1.0                 # m beyond the toe counted where the foot would lift off
drag: 0.01                       # 1/m, quadratic air drag
flight_time: 3.0                 # s
ball_dt: 0.05                    # s between recorded ball states
# Reward (journal): r = -c1 min_t ||b_t - s|| - c2 sum_t f_c(x_t) - c3 sum_t u_t^T u_t
penalty: joint_limits            # f_c (journal) | com | capture_point | cop (balance point outside the foot, m^2)
error_weight: 100.0              # c1 (journal)
penalty_weight: 1000.0           # c2 (journal); with a balance penalty, 10000 is the earlier calibration
torque_cost: 1.0e-8              # c3 (journal), torques in N m
penalty_margin: [0.0, 0.0]       # (rad, rad/s), or 8 values (each angle, then each speed): f_c's limits shrunk by these in the reward (ours; the limits flag keeps the limits below)
balance_weight: 0.0              # (ours) > 0: + this x sum_t (balance measure outside the foot, m)^2 in the cost
# Joint limits of f_c (rad; q = 0 upright, + rotates a link backwards, away from the target).
# The journal's values are not legible; these are human sagittal ranges of motion (American
# Academy of Orthopaedic Surgeons norms, as in Norkin & White, "Measurement of Joint Motion"):
#   ankle: dorsiflexion 20 deg (shank forward, -0.35) .. plantarflexion 50 deg (+0.87)
#   knee: 5 deg hyperextension (-0.09) .. flexion 135 deg (+2.36)
#   hip: flexion 120 deg (trunk forward, -2.09) .. extension 30 deg (+0.52)
#   shoulder (q = 0: arm overhead = flexion 180 deg): extension 60 deg behind the hanging arm
#     (-pi - 1.05 = -4.19) .. the same pose reached backwards over the head (+2.09): one turn
#     of arm orientations and no windmill beyond it. A planar chain has no abduction or external
#     rotation, through which an overarm throw cocks the hand behind the head (Fleisig et al.,
#     Am. J. Sports Med. 23, 1995); the backward range is their in-plane projection.
q_lower: [-0.35, -0.09, -2.09, -4.19]
q_upper: [0.87, 2.36, 0.52, 2.09]
# |qd| (rad/s): the order of the peak joint speeds of maximal vertical jumps at the ankle, knee and
# hip (Bobbert & van Ingen Schenau, J. Biomech. 21, 1988); the whole arm's in overarm throwing
qd_limit: [15.0, 15.0, 10.0, 20.0]
balance: com                     # the `fell` flag's measure (com | capture_point | cop), whatever the penalty
release_noise: 0.0               # alpha (journal): N(0, alpha^2 (7.5 cm, 7.5 cm, 30 cm/s, 30 cm/s)^2) on the ball's state at release
robot_model: dynamics            # the dynamics node: dynamics ((q, qd, u)_t -> (q, qd)_t+1, paper) | tracking (the DMP tracking error)
release_model: state             # the release node: state ((q, qd)(t_r) -> ball, paper) | hand (the ball's offset from the hand's known kinematics)
demo_windup_amplitude: [0.0, 0.0, 0.0, 1.0]
demo_swing_amplitude: [0.0, 0.0, 0.2, 1.0]   # ankle, knee, hip, shoulder (rad): arm swing + a forward lean of the hip
demo_windup: [0.2, 1.0]          # s
demo_swing: [0.7, 1.5]           # s
demo_release: 0.8                # s
# exploration: the max change (rad) a weight's std makes to its joint's desired angle, per joint;
# the ratios between joints put it where it moves the landing, its size sets how far each
# KL-bounded update can move (docs/design/throwing.md, "Exploration")
initial_weight_std: [0.015, 0.015, 0.06, 0.45]    # ankle, knee, hip, shoulder
initial_release_std: 0.14        # s
far_region: [13.0, 3.0]          # targets beyond it in x and y are reported apart (eval_error_far; the paper: errors grow there)
