# The task node of a hockey run's .hydra/config.yaml from before the scene: node (gpreps-train
# task=hockey at commit 3221322): the scene's constants at the task level (tests/tasks/test_hockey.py).
task:
  _target_: gpreps.tasks.hockey.HockeyTask
  context_names:
  - target_x
  - target_y
  - distance
  context_low:
  - 1.5
  - 0.5
  - 0.0
  context_high:
  - 2.5
  - 1.5
  - 1.0
  eval_grid:
  - 3
  - 3
  - 3
  robot_urdf: kuka_iiwa/model.urdf
  flange_link: lbr_iiwa_link_7
  racket_offset: 0.17
  racket_size:
  - 0.02
  - 0.16
  - 0.06
  racket_mass: 0.3
  racket_friction: 0.5
  racket_restitution: 0.8
  puck_radius: 0.04
  puck_height: 0.03
  puck_mass: 0.17
  puck_friction: 0.1
  puck_contact_friction: 0.2
  puck_restitution: 0.9
  puck_angular_damping: 0.5
  puck_tilt_inertia: 1000.0
  floor_restitution: 0.0
  shooter_start:
  - 0.5
  - -0.4
  gravity: 9.81
  control_dt: 0.01
  substeps: 2
  solver_iterations: 30
  position_gain: 0.3
  velocity_gain: 1.0
  joint_margin: 0.02
  rest_speed: 0.001
  settle_steps: 100
  handoff_clearance: 0.05
  duration: 4.0
  movement_time: 1.2
  dmp_weights: 10
  tau_range:
  - 0.5
  - 1.0
  demo_aim:
  - 2.0
  - 1.0
  demo_height: 0.045
  demo_start: 0.25
  demo_backswing: 0.1
  demo_backswing_time: 0.3
  demo_follow: 0.05
  demo_speed: 1.4
  demo_duration: 0.8
  ik_seed:
  - -0.4
  - 1.1
  - -0.45
  - -1.35
  - 0.55
  - 0.85
  - 1.35
  ik_iterations: 200
  ik_damping: 0.01
  initial_goal_std:
  - 0.08
  - 0.005
  - 0.02
  - 0.01
  - 0.03
  - 0.02
  - 0.12
  initial_goal_vel_std:
  - 0.3
  - 0.05
  - 0.1
  - 0.05
  - 0.1
  - 0.1
  - 0.3
  initial_tau_std: 0.05
  distance_weight: 1.0
  travel_weight: 1.0
  hit_tolerance: 0.001
  context_shape: box
  disc_centre:
  - 2.0
  - 1.0
  disc_radius: 0.5
  journal_box:
  - - 1.5
    - 0.5
    - 0.0
  - - 2.5
    - 1.0
    - 1.0
  eval_set_size: 24
  model_stride: 5
  strike_distance: 0.2
  strike_min_speed: 0.05
  contact_margin: 0.0
  tracking:
    enabled: false
    rate: 30.0
    noise: 0.005
    cutoff: 5.0
    order: 2
