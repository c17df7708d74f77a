"""Where the (s, omega, R) samples of a policy update come from.

Every algorithm of the paper shares the Trainer's loop; they differ only in the sample source:

========================  ==============================================================
``reps``                  :class:`RealEpisodes` (``real.py``): the real episodes (a window)
``reps_extra_context``    :class:`ExtraContext` (``real.py``): real outcomes re-scored for
                          many contexts
``gpreps``                :class:`ModelRollouts` (``model.py``): trajectories sampled
                          through the learned forward models
``gp_direct``             :class:`GPDirect` (``model.py``): a GP on R(s, omega)
``gpreps_reward_``        :class:`RewardDecomposition` (``model.py``): a GP per reward term
``decomposition``         on (s, omega) (the journal version's variant)
``pilco``                 :class:`PilcoDynamics` (``pilco.py``): no samples, the fitted
                          dynamics GP for the PILCO learner (``SampleSet.model``)
========================  ==============================================================

A source subclasses :class:`gpreps.interfaces.SampleSource` and overrides ``draw``; it may keep
state (``state_dict``), but the Trainer refits anything learned from the store on resume, so
most sources need none; :class:`ModelRollouts` keeps its warm-started nodes' last fits (what the
next fit continues from), so that a resumed run continues exactly.
"""

from gpreps.interfaces import SampleSet, SampleSource
from gpreps.sources.model import (
    GaussianContexts,
    GPDirect,
    ModelRollouts,
    RewardDecomposition,
    TaskContexts,
)
from gpreps.sources.pilco import PilcoDynamics
from gpreps.sources.real import ExtraContext, RealEpisodes

__all__ = [
    "ExtraContext",
    "GPDirect",
    "GaussianContexts",
    "ModelRollouts",
    "PilcoDynamics",
    "RealEpisodes",
    "RewardDecomposition",
    "SampleSet",
    "SampleSource",
    "TaskContexts",
]
