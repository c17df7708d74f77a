# The forward-model graph of task=reach (algorithm=gpreps): one GP node, omega -> position.
_target_: gpreps.models.graph.ForwardModelGraph
nodes:
  plant:
    _target_: gpreps.models.graph.GPNode
    gp: {num_inducing: 10, approximation: fitc, iterations: 30}
