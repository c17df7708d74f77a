# Forward model of the pendulum (paper): one robot-dynamics GP (x_t, u_t) -> x_{t+1}.
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  dynamics:                      # (q, qd, u)_t -> (q, qd)_{t+1}, the steps before a fall
    _target_: gpreps.models.graph.GPNode
    delta: true
    max_points: 2000
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 100
      approximation: fitc
      iterations: 100
