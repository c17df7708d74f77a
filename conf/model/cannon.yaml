# Forward-model graph of the cannon: release omega -> b_0, then free flight b_t -> b_{t+1}.
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  release:
    _target_: gpreps.models.graph.GPNode
    warm_start: true            # start each fit from the previous one's (GPNode)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    gp:  # a factory, called per fit; _target_: any class with SparseGP's interface
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 40
      approximation: fitc
      iterations: 150
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
  flight:
    _target_: gpreps.models.graph.GPNode
    warm_start: true            # start each fit from the previous one's (GPNode)
    refit_every: 10             # with warm_start: every 10th fit also from scratch
    delta: true              # learn b_{t+1} - b_t
    max_points: 2000
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 50
      approximation: fitc
      iterations: 150
      warm_iterations: 15         # a warm-started fit's Adam steps
      warm_lr: 0.02
