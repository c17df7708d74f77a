"""One deliberate mistake per promise of the task contract, each a small subclass of a shipped
task (the cannon: it is cheapest), each shown to change the task's behaviour and each caught by
check_task with a message naming the promise and the method; and check_task on every shipped
task, from its YAML."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import torch

from gpreps.tasks.base import ball_path_error
from gpreps.tasks.cannon import CannonTask
from gpreps.testing import ContractNotChecked, check_task
from tests.helpers import SHORT_PENDULUM

DT = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def inputs(task, n: int = 4, seed: int = 0):
    """``n`` contexts from the task's box and omegas from its initial policy (float64)."""
    c = CannonTask().sample_contexts(n, gen(seed))
    return c, task.initial_policy().sample(c, gen(seed + 1)).to(DT)


CORNER = torch.tensor([[8.0, 0.0], [3.0, 2.0]], dtype=DT)  # corners of the cannon's box


def corner_inputs(task):
    return CORNER, task.initial_policy().mean(CORNER).to(DT)


# -- the planted bugs --------------------------------------------------------------------
class NaNForFarTargets(CannonTask):
    """Finite: the outcome is NaN in part of the box (targets beyond 7.9 m: "out of range")."""

    outcome_depends_on_context = True

    def simulate(self, contexts, omegas, generator=None):
        out = super().simulate(contexts, omegas, generator)
        far = contexts[:, 0] > 7.9
        return {"ball": torch.where(far[:, None, None], torch.nan, out["ball"])}


class RewardInfAtGroundTargets(CannonTask):
    """Finite: a cost divided by the target's height, infinite for targets on the ground."""

    def reward(self, outcome, contexts):
        return super().reward(outcome, contexts) - 0.01 / contexts[..., 1]


class Float32Outcome(CannonTask):
    """Shapes, dtypes: the outcome silently in float32 for float64 inputs."""

    def simulate(self, contexts, omegas, generator=None):
        return {"ball": super().simulate(contexts, omegas, generator)["ball"].float()}


class NoisySpeedWrittenIntoOmegas(CannonTask):
    """Inputs untouched: the launch noise applied to the omegas in place."""

    def simulate(self, contexts, omegas, generator=None):
        noise = torch.randn(omegas.shape, generator=generator, dtype=omegas.dtype)
        omegas[..., 0] += self.angle_noise * noise[..., 0]
        omegas[..., 1] *= 1.0 + self.speed_noise * noise[..., 1]
        return {"ball": self.flight(self.launch_state(omegas))}


class NodeDataClipsTheStoredBall(CannonTask):
    """Inputs untouched: node_data clips the stored ball path to the ground, in place."""

    def node_data(self, name, contexts, omegas, outcome):
        outcome["ball"][..., 1].clamp_(min=0.0)
        return super().node_data(name, contexts, omegas, outcome)


class SampleContextsFromTheGlobalRNG(CannonTask):
    """Randomness: sample_contexts ignores its generator."""

    def sample_contexts(self, n, generator=None):
        u = torch.rand(n, self.context_dim, dtype=DT)
        return self.context_low + u * (self.context_high - self.context_low)


class NumpyLaunchNoise(CannonTask):
    """Randomness: simulate's launch noise from numpy's global RNG."""

    def simulate(self, contexts, omegas, generator=None):
        draw = np.random.standard_normal(tuple(omegas.shape))  # noqa: NPY002 - the bug
        noise = torch.as_tensor(draw, dtype=DT)
        angle = omegas[..., 0] + self.angle_noise * noise[..., 0]
        speed = omegas[..., 1] * (1.0 + self.speed_noise * noise[..., 1])
        return {"ball": self.flight(self.launch_state(torch.stack([angle, speed], -1)))}


class EvalGridOffTheBox(CannonTask):
    """Contexts: the evaluation grid shifted by half a metre beyond the box."""

    def eval_contexts(self):
        grid = super().eval_contexts()
        return grid + torch.tensor([0.5, 0.0], dtype=DT)


class EvalContextsFloat32(CannonTask):
    """Contexts: the evaluation contexts built as float32."""

    def eval_contexts(self):
        return super().eval_contexts().float()


class NoisyBatchExecution(CannonTask):
    """batch_execution: set on a noisy simulator."""

    batch_execution = True


class ItemNoiseFromTheFirstGenerator(CannonTask):
    """item_generators: promised, but a batch on one generator per item draws the whole batch's
    noise from the first (item k's noise is not generator[k]'s)."""

    batch_execution = True
    item_generators = True

    def simulate(self, contexts, omegas, generator=None):
        if isinstance(generator, (list, tuple)):
            generator = generator[0]
        return super().simulate(contexts, omegas, generator)


class BatchUsesTheFirstSpeed(CannonTask):
    """batch_execution: a noise-free simulator whose batch launches every item at the first
    item's speed (a batch differs from its items run one by one)."""

    batch_execution = True

    def __init__(self):
        super().__init__(angle_noise=0.0, speed_noise=0.0)

    def simulate(self, contexts, omegas, generator=None):
        w = torch.stack([omegas[:, 0], omegas[:1, 1].expand(len(omegas))], -1)
        return super().simulate(contexts, w, generator)


class AimsAtTheTargetHeight(CannonTask):
    """outcome_depends_on_context: False (inherited), but the launch angle sees the target."""

    def simulate(self, contexts, omegas, generator=None):
        w = omegas + torch.stack([0.02 * contexts[:, 1], torch.zeros_like(omegas[:, 1])], -1)
        return super().simulate(contexts, w, generator)


class FlightRowsPairedAcrossEpisodes(CannonTask):
    """node_data: X time-major, Y episode-major: row i of X and row i of Y are different
    episodes' states once N > 1."""

    def node_data(self, name, contexts, omegas, outcome):
        if name != "flight":
            return super().node_data(name, contexts, omegas, outcome)
        ball = outcome["ball"]
        return ball[:, :-1].transpose(0, 1).reshape(-1, 4), ball[:, 1:].reshape(-1, 4)


class FlightTwoSteps(CannonTask):
    """node_data: an off-by-one slice: the flight node learns b_t -> b_{t+2}."""

    def node_data(self, name, contexts, omegas, outcome):
        if name != "flight":
            return super().node_data(name, contexts, omegas, outcome)
        ball = outcome["ball"]
        return ball[:, :-2].reshape(-1, 4), ball[:, 2:].reshape(-1, 4)


class RolloutFeedsTheLaunchState(CannonTask):
    """rollout: a stale variable: every flight step is fed the launch state b_0."""

    def rollout(self, graph, contexts, omegas, L, generator):
        M = omegas.shape[0]
        noise = torch.randn(self.steps + 1, M, L, 4, generator=generator, dtype=DT)
        noise = noise.to(omegas.dtype)
        b0 = graph["release"].sample(omegas[:, None].expand(M, L, -1), noise[0])
        path = [b0] + [graph["flight"].sample(b0, noise[t + 1]) for t in range(self.steps)]
        return {"ball": torch.stack(path, -2)}


class RolloutInFloat64(CannonTask):
    """rollout: computes in float64 whatever the roll-out's dtype."""

    def rollout(self, graph, contexts, omegas, L, generator):
        graph.to(dtype=DT)
        return super().rollout(graph, contexts.to(DT), omegas.to(DT), L, generator)


class ErrorInFloat64(CannonTask):
    """Shapes, dtypes: the error (and so the reward) always in float64."""

    def error(self, outcome, contexts):
        return ball_path_error(outcome["ball"].to(DT), contexts.to(DT))


class RolloutNoiseFromTheGlobalRNG(CannonTask):
    """Randomness: rollout draws its noise without the generator."""

    def rollout(self, graph, contexts, omegas, L, generator):
        return super().rollout(graph, contexts, omegas, L, None)


def _ball(task, c, w, seed=1):
    return task.simulate(c, w, gen(seed))["ball"]


def _differs(a, b) -> bool:
    return a.shape != b.shape or not torch.equal(torch.nan_to_num(a), torch.nan_to_num(b))


# each: the bug, how it changes the behaviour (True: it does), the message check_task gives
def changes_nan(bug, ok):
    c, w = corner_inputs(ok)
    return bool(_ball(bug, c, w).isnan().any()) and not bool(_ball(ok, c, w).isnan().any())


def changes_reward(bug, ok):
    c, w = corner_inputs(ok)
    out = ok.simulate(c, w, gen(1))
    return not bool(torch.isfinite(bug.reward(out, c)).all())


def changes_dtype(bug, ok):
    c, w = inputs(ok)
    return _ball(bug, c, w).dtype == torch.float32


def changes_omegas(bug, ok):
    c, w = inputs(ok)
    w0 = w.clone()
    bug.simulate(c, w, gen(1))
    return _differs(w, w0)


def changes_outcome_in_node_data(bug, ok):
    c, w = inputs(ok)
    out = ok.simulate(c, w, gen(1))
    ball0 = out["ball"].clone()
    bug.node_data("flight", c, w, out)
    return _differs(out["ball"], ball0)


def changes_sample_contexts(bug, ok):
    return _differs(bug.sample_contexts(4, gen(3)), bug.sample_contexts(4, gen(3)))


def changes_numpy(bug, ok):
    c, w = inputs(ok)
    return _differs(_ball(bug, c, w, 3), _ball(bug, c, w, 3))


def changes_eval_box(bug, ok):
    return bool((bug.eval_contexts() > bug.context_high).any())


def changes_eval_dtype(bug, ok):
    return bug.eval_contexts().dtype == torch.float32


def changes_noisy_batch(bug, ok):
    c, w = inputs(ok)
    return _differs(_ball(bug, c, w, 1), _ball(bug, c, w, 2))


def changes_item_noise(bug, ok):
    c, w = inputs(ok)
    alone = torch.stack([bug.execute(c[k], w[k], gen(10 + k))[0]["ball"] for k in range(len(c))])
    batch = bug.simulate(c, w, [gen(10 + k) for k in range(len(c))])["ball"]
    return _differs(batch, alone)


def changes_batch(bug, ok):
    c, w = inputs(ok)
    one = torch.stack([bug.execute(c[k], w[k], gen(1))[0]["ball"] for k in range(len(c))])
    return _differs(_ball(bug, c, w), one)


def changes_context_free(bug, ok):
    c, w = inputs(ok)
    return _differs(_ball(bug, c, w), _ball(bug, c.flip(0), w))


def changes_node_data(bug, ok):
    c, w = inputs(ok)
    out = ok.simulate(c, w, gen(1))
    X, Y = bug.node_data("flight", c, w, out)
    return _differs(torch.cat([X, Y], -1), torch.cat(ok.node_data("flight", c, w, out), -1))


def changes_rollout(bug, ok):
    from gpreps.testing import default_graph

    c, w = inputs(ok)
    graph = default_graph(ok).fit(ok.training_data(c, w, ok.simulate(c, w, gen(1))))
    a = ok.rollout(graph, c, w, 2, gen(5))["ball"]
    b = bug.rollout(graph.to(dtype=torch.float32), c.float(), w.float(), 2, gen(5))["ball"]
    graph.to(dtype=DT)
    return a.dtype != b.dtype or _differs(a, bug.rollout(graph, c, w, 2, gen(5))["ball"])


def changes_error_dtype(bug, ok):
    c, w = inputs(ok)
    out = {"ball": ok.simulate(c, w, gen(1))["ball"].float()}
    return bug.error(out, c.float()).dtype == DT


def changes_rollout_rng(bug, ok):
    from gpreps.testing import default_graph

    c, w = inputs(ok)
    graph = default_graph(ok).fit(ok.training_data(c, w, ok.simulate(c, w, gen(1))))
    return _differs(
        bug.rollout(graph, c, w, 2, gen(5))["ball"], bug.rollout(graph, c, w, 2, gen(5))["ball"]
    )


PLANTED = [
    (NaNForFarTargets, changes_nan, r"^Finite: simulate's outcome field 'ball' is non-finite"),
    (RewardInfAtGroundTargets, changes_reward, r"^Finite: reward of simulate's outcome is -inf"),
    (
        Float32Outcome,
        changes_dtype,
        r"^Shapes, dtypes: simulate got torch.float64 inputs but "
        r"returned field 'ball' as torch.float32",
    ),
    (
        NoisySpeedWrittenIntoOmegas,
        changes_omegas,
        r"^Inputs untouched: simulate modified its "
        r"argument 2 in place",
    ),
    (
        NodeDataClipsTheStoredBall,
        changes_outcome_in_node_data,
        r"^Inputs untouched: "
        r"node_data\('release', .*\) modified its argument 4\['ball'\] in place",
    ),
    (
        SampleContextsFromTheGlobalRNG,
        changes_sample_contexts,
        r"^Randomness: sample_contexts "
        r"drew from the global RNG \(torch.random\)",
    ),
    (
        NumpyLaunchNoise,
        changes_numpy,
        r"^Randomness: simulate drew from the global RNG "
        r"\(numpy.random\)",
    ),
    (EvalGridOffTheBox, changes_eval_box, r"^Contexts: eval_contexts left the context box"),
    (EvalContextsFloat32, changes_eval_dtype, r"^Contexts: eval_contexts gave torch.float32"),
    (NoisyBatchExecution, changes_noisy_batch, r"^batch_execution=True needs a noise-free"),
    (
        ItemNoiseFromTheFirstGenerator,
        changes_item_noise,
        r"^item_generators=True: item [1-9] of simulate on one generator per item must equal "
        r"execute on a generator of the same seed",
    ),
    (
        BatchUsesTheFirstSpeed,
        changes_batch,
        r"^batched simulate must equal per-item execute "
        r"\(item \d of a noise-free task; batch_execution=True",
    ),
    (
        AimsAtTheTargetHeight,
        changes_context_free,
        r"^outcome_depends_on_context=False, but the "
        r"outcome changed with the context",
    ),
    (
        FlightRowsPairedAcrossEpisodes,
        changes_node_data,
        r"^node_data: the rows of N episodes "
        r"must be those of each episode alone, concatenated in episode order \(node 'flight'",
    ),
    (
        FlightTwoSteps,
        changes_node_data,
        r"^node_data and rollout must agree: .* must give back "
        r"their recorded outcomes \(rollout \(float64\): field 'ball'",
    ),
    (
        RolloutFeedsTheLaunchState,
        changes_rollout,
        r"^node_data and rollout must agree: .* "
        r"recorded outcomes \(rollout \(float64\)",
    ),
    (
        RolloutInFloat64,
        changes_rollout,
        r"^rollout: rollout \(float32\) gave field 'ball' as "
        r"torch.float64",
    ),
    (
        ErrorInFloat64,
        changes_error_dtype,
        r"^Shapes, dtypes: reward of the rollout \(float32\)'s "
        r"outcome is torch.float64",
    ),
    (
        RolloutNoiseFromTheGlobalRNG,
        changes_rollout_rng,
        r"^Randomness: rollout drew from the "
        r"global RNG \(torch.random\)",
    ),
]


@pytest.mark.parametrize("bug,changes,rule", [pytest.param(*p, id=p[0].__name__) for p in PLANTED])
def test_a_planted_bug_changes_behaviour_and_check_task_names_its_promise(bug, changes, rule):
    assert changes(bug(), CannonTask()), f"{bug.__name__} does not change the behaviour"
    with pytest.raises(AssertionError, match=rule):
        check_task(bug())


def test_the_correct_cannon_passes_and_says_what_it_checked():
    report = check_task(CannonTask())
    assert report.not_checked == {}
    for promise in (
        "contexts",
        "randomness",
        "finite",
        "inputs untouched",
        "shapes, dtypes",
        "node_data",
        "rollout",
        "node_data + rollout replay",
    ):
        assert report[promise] == "ok"


def test_what_cannot_be_decided_is_said(short_pendulum_contract):
    """The pendulum's rollout draws its start states: the replay cannot decide, and says so
    (the shipped pendulum with 0.5 s episodes, checked once for the session)."""
    report, caught = short_pendulum_contract
    said = [
        w
        for w in caught
        if issubclass(w.category, ContractNotChecked)
        and re.search("node_data \\+ rollout replay: not checked", str(w.message))
    ]
    assert said, [str(w.message) for w in caught]
    assert report["node_data + rollout replay"].startswith("not checked: the rollout draws")


# -- every shipped task, from its YAML ------------------------------------------------------
#: (overrides, check_task's arguments) per shipped task. Hockey's rollout is not the simulator
#: with its learned parts as nodes (the strike ramp, the geometric contact, the tracked
#: observation's noise), so its replay is off (reported as not checked). The cases over ~20 s
#: are slow: throwing's check runs by default in tests/tasks/test_throwing.py (its YAML holds
#: the code's defaults; there with one RK4 substep), the pendulum's with a short episode here.
SHIPPED = [
    pytest.param("cannon", [], {}, id="cannon"),
    pytest.param("throwing", [], {"batch": 2}, id="throwing", marks=pytest.mark.slow),
    pytest.param(*SHORT_PENDULUM, id="pendulum-short"),
    pytest.param("pendulum", [], {"samples": 8}, id="pendulum", marks=pytest.mark.slow),
    pytest.param("hockey", [], {"batch": 2, "replay": False}, id="hockey"),
    pytest.param(
        "hockey_tracked", [], {"batch": 2, "samples": 8, "replay": False}, id="hockey_tracked"
    ),
]


def _shipped_contract(name: str, overrides: list[str], kwargs: dict):
    """check_task's report on the shipped task ``name`` composed with ``overrides``."""
    from hydra.utils import instantiate

    from tests.helpers import compose_config

    if name.startswith("hockey"):
        pytest.importorskip("pybullet")
        pytest.importorskip("pytorch_kinematics")
    task = instantiate(compose_config([f"task={name}", *overrides]).task)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ContractNotChecked)  # reported below
            return check_task(task, **kwargs)
    finally:
        if hasattr(task, "scene"):
            task.scene.close()


@pytest.mark.parametrize("name,overrides,kwargs", SHIPPED)
def test_every_shipped_task_keeps_the_contract(name, overrides, kwargs, request):
    if (name, overrides, kwargs) == SHORT_PENDULUM:  # the session's report (tests/conftest.py)
        report, _ = request.getfixturevalue("short_pendulum_contract")
    else:
        report = _shipped_contract(name, overrides, kwargs)
    allowed = {"node_data + rollout replay"}  # pendulum: start states drawn in the rollout
    if name.startswith("hockey"):  # rows puck after puck; a placeholder collision row
        allowed |= {"node_data 'slide' order", "node_data 'collision' order"}
    assert set(report.not_checked) <= allowed, report.not_checked


class FlightRowsTimeMajor(CannonTask):
    """The flight rows of N episodes time after time (X and Y alike): the same rows, paired
    rightly, in another order than episode after episode."""

    def node_data(self, name, contexts, omegas, outcome):
        if name != "flight":
            return super().node_data(name, contexts, omegas, outcome)
        ball = outcome["ball"]
        return ball[:, :-1].transpose(0, 1).reshape(-1, 4), ball[:, 1:].transpose(0, 1).reshape(
            -1, 4
        )


def test_the_same_rows_in_another_order_are_a_warning_not_a_pass():
    with pytest.warns(ContractNotChecked, match=r"node_data 'flight' order: .* another order"):
        report = check_task(FlightRowsTimeMajor())
    assert report["node_data 'flight' order"].startswith("warning: ")
    assert report["node_data + rollout replay"] == "ok"  # the pairs are right


def test_replay_false_is_reported_not_checked():
    with pytest.warns(ContractNotChecked, match=r"replay: not checked: replay=False"):
        report = check_task(CannonTask(), replay=False)
    assert set(report.not_checked) == {"node_data + rollout replay"}
