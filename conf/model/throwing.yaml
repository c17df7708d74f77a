# Forward-model graph of throwing (paper): robot dynamics, ball release, ball flight.
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  dynamics:                      # (q, qd, u)_t -> (q, qd)_{t+1}
    _target_: gpreps.models.graph.GPNode
    delta: true
    max_points: 3000
    sample_scale: 0.3            # tempered per-step draws: the PD loop turns white noise into CoP spikes
    gp: {num_inducing: 100, approximation: fitc, iterations: 100}
  release:                       # (q, qd)(t_r) -> ball (x, y, vx, vy)
    _target_: gpreps.models.graph.GPNode
    gp: {num_inducing: 30, approximation: fitc, iterations: 100}
  flight:                        # ball_k -> ball_{k+1}
    _target_: gpreps.models.graph.GPNode
    delta: true
    max_points: 2000
    gp: {num_inducing: 50, approximation: fitc, iterations: 100}
