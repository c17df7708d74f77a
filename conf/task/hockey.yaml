# Robot hockey with a KUKA iiwa in PyBullet (gpreps/tasks/hockey/, gpreps/sim/hockey_scene.py).
# Needs the hockey extra: pip install 'gpreps[hockey]' (pybullet, pytorch-kinematics).
_target_: gpreps.tasks.hockey.HockeyTask
context_names: [target_x, target_y, distance]
context_low: [1.5, 0.5, 0.0]      # target puck start within 0.5 m of [2, 1] m (paper), desired travel d* (m)
context_high: [2.5, 1.5, 1.0]
eval_grid: [3, 3, 3]              # 27 evaluation contexts: eval_error = mean |d* - d|, eval_hit_rate

# -- the scene (gpreps/sim/hockey_scene.py): built first and handed to the task, which sets its
# q_start (the demonstration's first pose) ----------------------------------------------------
scene:
  _target_: gpreps.sim.hockey_scene.HockeyScene
  robot_urdf: kuka_iiwa/model.urdf  # absolute, or relative to the working directory or to pybullet_data
  flange_link: lbr_iiwa_link_7
  racket_offset: 0.17               # m from the flange frame to the blade centre, along the flange axis
  racket_size: [0.02, 0.16, 0.06]   # blade thickness (face normal = flange x), width, height (along the flange axis), m
  racket_mass: 0.3                  # kg
  racket_friction: 0.5              # combined with the puck's: 0.5 * 0.2 = 0.1 racket-puck
  racket_restitution: 0.8           # combined with the puck's: 0.72 racket-puck
  puck_radius: 0.04                 # m (an ice-hockey puck is 0.038)
  puck_height: 0.03                 # m
  puck_mass: 0.17                   # kg
  puck_friction: 0.1                # Coulomb sliding friction on the floor (force at the centre): 0.98 m/s^2
  puck_contact_friction: 0.2        # in puck-puck (0.04) and racket-puck contacts
  puck_restitution: 0.9             # puck-puck 0.81
  puck_angular_damping: 0.5         # 1/s, spin decay
  puck_tilt_inertia: 1000.0         # horizontal inertia factor: keeps a puck flat when struck at the rim
  floor_restitution: 0.0
  shooter_start: [0.5, -0.4]        # m, in reach; the sweep through it is tangential to the arm (mostly joint 1)
  gravity: 9.81
  time_step: 0.005                  # s, PyBullet's fixed time step
  solver_iterations: 30             # PyBullet's constraint solver (fewer: faster, less accurate; docs/design/hockey.md)
  position_gain: 0.3                # PyBullet position-motor gains (the velocity target is the DMP's)
  velocity_gain: 1.0
  joint_margin: 0.02                # rad inside the URDF joint limits where the DMP is clipped
  record_every: 2                   # time steps per recorded sample; the task's control step (DMP step,
                                    # recording interval of the pucks and the arm) is
                                    # control_dt = time_step * record_every = 0.01 s
  rest_speed: 0.001                 # m/s: after the movement, both pucks slower end the simulation
  settle_steps: 100                 # time steps the loaded scene settles before its state is saved
  handoff_clearance: 0.05           # m: after the movement, once the robot is this far from both pucks
                                    # they slide on in a world without the robot (cheaper per step)

# -- the episode and the DMP -----------------------------------------------------------------
duration: 4.0                     # s per episode (episode_duration): movement + the pucks sliding
movement_time: 1.2                # s the DMP runs (then the arm holds its last pose)
dmp_weights: 10                   # basis functions per joint (shape learned once, fixed)
tau_range: [0.5, 1.0]             # s; tau outside is clipped and flagged (clipped)

# -- the demonstration (a racket path, made joint-space by IK with pytorch-kinematics) -------
demo_aim: [2.0, 1.0]              # the sweep's direction: from the shooter puck towards here
demo_height: 0.045                # m, blade centre above the floor: its lower edge 15 mm up, in the
                                  # middle of the 0-30 mm it must be in to hit the puck without touching the floor
demo_start: 0.25                  # m behind the contact point at t = 0 (at rest)
demo_backswing: 0.1               # m further back, reached at demo_backswing_time
demo_backswing_time: 0.3          # s
demo_follow: 0.05                 # m past the contact point at t = tau
demo_speed: 1.4                   # m/s racket speed at t = tau
demo_duration: 0.8                # s, the demonstration's tau
ik_seed: [-0.4, 1.1, -0.45, -1.35, 0.55, 0.85, 1.35]  # rad, elbow-up with the flange pointing down
ik_iterations: 200
ik_damping: 0.01

# -- exploration of the initial policy (per omega entry, physical units) ---------------------
# final positions (rad): joints 1 and 7 (and 5) turn the blade, i.e. the aim; joints 2 and 4 lift
# it: small, so that the blade stays between the floor and the puck's top (the joints' effect on
# the blade and what sampled shots do: docs/design/hockey.md)
initial_goal_std: [0.08, 0.005, 0.02, 0.01, 0.03, 0.02, 0.12]
# final velocities (rad/s): joint 1 sets the racket speed; 2 and 4 bend the sweep's path up and
# down
initial_goal_vel_std: [0.3, 0.05, 0.1, 0.05, 0.1, 0.1, 0.3]
initial_tau_std: 0.05             # a fraction of demo_duration

# -- scoring (paper: both weights 1) ---------------------------------------------------------
distance_weight: 1.0              # on min_t ||p_shooter - p_target||^2
travel_weight: 1.0                # on (d* - d)^2
hit_tolerance: 0.001              # m beyond 2 puck_radius that still counts as a hit
floor_weight: 0.0                 # beyond the paper: minus this times the blade's depth below the floor (m);
                                  # the robot does not collide with the floor, so 0 lets it pass through

# -- the context distribution and the paper's evaluation sets (beside the grid) ---------------
context_shape: box                # training contexts mu(s): box (uniform) | disc (the AAAI text's)
disc_centre: [2.0, 1.0]           # the AAAI text: the target "within 0.5 m" of [2, 1] m
disc_radius: 0.5
journal_box: [[1.5, 0.5, 0.0], [2.5, 1.0, 1.0]]  # the journal version's [b_x, b_y, d*] box
eval_set_size: 24                 # contexts per evaluation set (eval_disc_*, eval_journal_*)

# -- the forward models (GPREPS: conf/model/hockey.yaml) -------------------------------------
model_stride: 5                   # control steps per step of the slide model (50 ms)
strike_distance: 0.2              # m: the strike node predicts the shooter's state after this travel
strike_min_speed: 0.05            # m/s: a predicted strike slower than this is no strike
contact_margin: 0.0               # s around a puck-puck contact whose velocities the models skip: the
                                  # collision node reads them this far before / after and extrapolates
                                  # (linear: Coulomb friction), the slide node leaves those pairs out
contact_model: collision          # the puck-puck node: collision (both velocities after the contact) |
                                  # displacement (the journal's real-robot node: the target's displacement
                                  # from the shooter's approach; with model=hockey_displacement)
read_distance: 0.25               # m: the displacement node reads the shooter's approach this close to the target
strike_inputs: omega              # the strike node's inputs: omega (the paper's: 15-D) | racket (how the
                                  # DMP's desired blade meets the shooter puck, 7-D from omega by the arm's
                                  # forward kinematics: HockeyTask.strike_features)

# -- the tracked observation (the real-robot pipeline, gpreps/sim/tracking.py) ---------------
# enabled: the outcome's shooter/target are what a `rate` Hz camera sees (Gaussian noise of std
# `noise` m, seeded by the episode's generator), smoothed by a zero-phase Butterworth low-pass
# (`order`, `cutoff` Hz) and differentiated; the models and the reward see these, the true ones
# are kept as shooter_true/target_true and the error (eval_error) is of the true travel.
tracking: {enabled: false, rate: 30.0, noise: 0.005, cutoff: 5.0, order: 2}
