# Forward model of the pendulum (paper): one robot-dynamics GP (x_t, u_t) -> x_{t+1}.
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  dynamics:                      # (q, qd, u)_t -> (q, qd)_{t+1}, the steps before a fall
    _target_: gpreps.models.graph.GPNode
    warm_start: false           # from scratch each fit (warm starts measured on cannon, throwing only)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    delta: true
    max_points: 2000
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 100
      approximation: fitc
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
