# Forward-model graph of throwing (paper): robot dynamics, ball release, ball flight.
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  dynamics:                      # (q, qd, u)_t -> (q, qd)_{t+1}
    _target_: gpreps.models.graph.GPNode
    warm_start: true            # start each fit from the previous one's (GPNode)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    delta: true
    max_points: 3000
    # Tempered per-step draws: at 1 the PD loop turns the white per-step noise into torque and
    # CoP spikes; the predicted balance penalty then correlates 0.31 with the true one over
    # 100 throws, 0.75 at 0.3 (experiments/results/throwing_diagnostics.txt).
    sample_scale: 0.3
    gp:  # a factory, called per fit; _target_: any class with SparseGP's interface
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 100
      approximation: fitc
      # One kernel (lengthscales, pseudo inputs, noise) for the 8 outputs: 7x faster to fit and
      # to roll out; along a GPREPS run it predicted the throws' reward far better than the
      # independent kernels (experiments/results/model_fits.md).
      shared_kernel: true
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
  release:                       # (q, qd)(t_r) -> ball (x, y, vx, vy)
    _target_: gpreps.models.graph.GPNode
    warm_start: true            # start each fit from the previous one's (GPNode)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 30
      approximation: fitc
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
  flight:                        # ball_k -> ball_{k+1}
    _target_: gpreps.models.graph.GPNode
    warm_start: true            # start each fit from the previous one's (GPNode)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    delta: true
    max_points: 2000
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 50
      approximation: fitc
      iterations: 100
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
