# Forward-model graph of robot hockey (paper, "Robot Hockey with Simulated Environment"):
# racket-puck contact, puck free dynamics, puck-puck contact (gpreps/tasks/hockey/forward_model.py, node_data).
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  strike:                        # omega (15) -> shooter (x, y, vx, vy, t) after strike_distance m
    _target_: gpreps.models.graph.GPNode
    warm_start: false           # from scratch: warm starts cost hit rate (docs/design/hockey.md)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    gp:  # a factory, called per fit; _target_: any class with SparseGP's interface
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 40
      approximation: fitc
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
  slide:                         # puck b_k -> b_{k + model_stride} (free sliding), both pucks
    _target_: gpreps.models.graph.GPNode
    warm_start: false           # from scratch: warm starts cost hit rate (docs/design/hockey.md)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    delta: true                  # learn the change
    max_points: 1000
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 30
      approximation: fitc
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
  collision:                     # shooter velocity relative to the target (contact frame: n, t)
    _target_: gpreps.models.graph.GPNode   # -> both velocities after the contact (n, t each)
    warm_start: false           # from scratch: warm starts cost hit rate (docs/design/hockey.md)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 20
      approximation: fitc
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
