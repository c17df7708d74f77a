"""Robot hockey with a KUKA iiwa in PyBullet (paper: "Robot Hockey with Simulated Environment").

One module a job:

- :mod:`gpreps.tasks.hockey.task`: :class:`HockeyTask`, the task (contexts, the DMP policy,
  episodes in the scene, reward, flags, the figure), built from ``conf/task/hockey.yaml``;
- :mod:`gpreps.tasks.hockey.demo`: the demonstrated hit (a racket path made joint-space by
  inverse kinematics) that the DMP imitates;
- :mod:`gpreps.tasks.hockey.forward_model`: GPREPS's decomposed forward model (the ``strike``,
  ``slide`` and ``collision`` nodes' training data and the rollout that chains them);
- :mod:`gpreps.tasks.hockey.legacy`: the saved configs of runs from before the ``scene:`` node
  (the scene's constants at the task level), still accepted, with a FutureWarning.

The PyBullet scene itself is :class:`gpreps.sim.hockey_scene.HockeyScene`, built from the
YAML's ``scene:`` node and handed to the task. ``gpreps.tasks.hockey.HockeyTask`` is the
``_target_`` of the task YAMLs.
"""

from gpreps.tasks.hockey.demo import quintic_profile
from gpreps.tasks.hockey.task import (
    CONTEXT_SHAPES,
    STRIKE_FEATURES,
    STRIKE_INPUTS,
    HockeyTask,
    hermite_upsample,
)

__all__ = [
    "CONTEXT_SHAPES",
    "STRIKE_FEATURES",
    "STRIKE_INPUTS",
    "HockeyTask",
    "hermite_upsample",
    "quintic_profile",
]
