# The journal version's real-robot graph of robot hockey (Kupcsik et al., Artificial Intelligence
# 247, 2017): strike and slide as conf/model/hockey.yaml, and in place of the collision node one
# that predicts the target puck's displacement from the shooter's approach (its offset across its
# motion and its speed where it first comes within task.read_distance of the target). Use it with
# the task's matching node: task.contact_model=displacement model=hockey_displacement.
defaults:
  - hockey
  - _self_
nodes:
  collision: null
  displacement:                  # shooter's approach (offset, speed) -> target displacement (along, across)
    _target_: gpreps.models.graph.GPNode
    warm_start: false
    refit_every: 10
    gp:
      _target_: gpreps.models.gp.SparseGP
      _partial_: true
      num_inducing: 20
      approximation: fitc
      iterations: 100
      warm_iterations: 15
      warm_lr: 0.02
