"""End-to-end runs of the Trainer on the cannon (small budgets, fixed seeds)."""

import logging
from pathlib import Path

import pytest
import torch

from gpreps.config import build_trainer
from gpreps.data import EpisodeStore
from gpreps.errors import ConfigError, ShapeError, StoreError
from gpreps.tasks.cannon import CannonTask
from gpreps.trainer import Trainer, load_policy
from tests.helpers import compose_config, episodes


def make(tmp_path, *overrides, name="run"):
    cfg = compose_config(["task=cannon", "logger=none", "trainer.progress=false", *overrides])
    return build_trainer(cfg, tmp_path / name)


@pytest.mark.parametrize(
    "algorithm,budget",
    [("reps", 120), ("reps_extra_context", 120), ("crkr", 120)],
)
def test_model_free_learners_learn_cannon(tmp_path, algorithm, budget):
    trainer = make(tmp_path, f"algorithm={algorithm}", f"trainer.max_episodes={budget}")
    last = trainer.run()
    first = trainer.metrics[0]
    assert last["episode"] == budget
    # clearly better than the initial policy (which lands ~3.4 m away from 3-8 m targets)
    assert last["eval_reward"] > first["eval_reward"] + 1.0, (first, last)
    assert last["eval_error"] < 0.6 * first["eval_error"]


def test_run_directory_layout(tmp_path):
    trainer = make(tmp_path, "algorithm=reps", "trainer.max_episodes=40", "logger=tensorboard")
    trainer.run()
    run = tmp_path / "run"
    assert sorted(p.name for p in (run / "episodes").glob("*.pt")) == [
        f"{i:06d}.pt" for i in range(40)
    ]
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in ("episode", "eval_reward", "eval_error", "kl", "eta", "entropy"):
        assert key in header
    policy = load_policy(run / "policy.pt")
    torch.testing.assert_close(
        policy.mean(torch.zeros(1, 2)), trainer.policy.mean(torch.zeros(1, 2))
    )
    assert any((run / "tb").iterdir())


def test_resume_continues_exactly(tmp_path):
    full = make(tmp_path, "algorithm=reps", "trainer.max_episodes=80", name="full")
    full.run()
    part = make(tmp_path, "algorithm=reps", "trainer.max_episodes=40", name="part")
    part.run()
    resumed = make(tmp_path, "algorithm=reps", "trainer.max_episodes=80", name="part")
    assert len(resumed.store) == 40 and resumed.iteration == 2
    resumed.run()
    for a, b in zip(full.store, resumed.store, strict=True):
        torch.testing.assert_close(a.context, b.context, rtol=0, atol=0)
        torch.testing.assert_close(a.omega, b.omega, rtol=0, atol=0)
    assert [r["eval_reward"] for r in full.metrics] == [r["eval_reward"] for r in resumed.metrics]
    # wall time: cumulative over the interrupted run, carried over the resume
    walls = [r["wall_s"] for r in resumed.metrics]
    assert walls == sorted(walls) and walls[0] >= 0
    assert walls[2] == part.metrics[2]["wall_s"]  # the rows before the resume are kept as they were


def test_other_seed_on_existing_run_is_refused(tmp_path):
    make(tmp_path, "algorithm=reps", "trainer.max_episodes=20").run()
    with pytest.raises(ConfigError, match="seed=1 differs"):
        make(tmp_path, "algorithm=reps", "trainer.max_episodes=40", "seed=1")


def test_bad_config_values_are_refused_before_any_episode(tmp_path):
    with pytest.raises(ConfigError, match="epsilon"):
        make(tmp_path, "algorithm=reps", "algorithm.learner.epsilon=-1")
    with pytest.raises(ConfigError, match="max_episodes"):
        make(tmp_path, "trainer.max_episodes=0")
    with pytest.raises(ConfigError, match="min > max"):
        make(tmp_path, "task.context_low=[9.0,0.0]")
    with pytest.raises(ConfigError, match="same length"):
        make(tmp_path, "task.context_low=[3.0]")
    assert not (tmp_path / "run" / "episodes").exists() or not any(
        (tmp_path / "run" / "episodes").glob("*.pt")
    )


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    make(tmp_path, "algorithm=reps", "trainer.max_episodes=20").run()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(StoreError, match="checkpoint.pt cannot be loaded"):
        make(tmp_path, "algorithm=reps", "trainer.max_episodes=40")


def test_gpreps_config_values_are_refused_before_any_episode(tmp_path):
    with pytest.raises(ConfigError, match="samples"):
        make(tmp_path, "algorithm=gpreps", "algorithm.source.num_samples=0")
    with pytest.raises(ConfigError, match="trajectories"):
        make(tmp_path, "algorithm=gpreps", "algorithm.source.num_trajectories=0")
    with pytest.raises(ConfigError, match="num_inducing"):
        make(tmp_path, "algorithm=gpreps", "model.nodes.release.gp.num_inducing=-3")


def test_model_nodes_that_do_not_match_the_task_fail_before_any_episode(tmp_path):
    """A node the cannon's rollout does not use (or one it lacks) in conf/model/: one line
    naming both lists, and nothing written."""
    with pytest.raises(ConfigError) as err:
        make(
            tmp_path, "algorithm=gpreps", "+model.nodes.drag={_target_: gpreps.models.graph.GPNode}"
        )
    msg = str(err.value)
    assert "\n" not in msg
    assert "['drag', 'flight', 'release']" in msg and "['flight', 'release']" in msg
    with pytest.raises(ConfigError, match=r"has nodes \['release'\].*uses \['flight', 'release'\]"):
        make(tmp_path, "algorithm=gpreps", "~model.nodes.flight")
    assert not (tmp_path / "run").exists()


def test_gpreps_on_a_model_free_task_fails_before_any_episode(tmp_path):
    from gpreps.learners.reps import ContextualREPS
    from gpreps.models.graph import ForwardModelGraph
    from gpreps.policies.upper import LinearGaussianPolicy
    from gpreps.sources import ModelRollouts
    from gpreps.tasks.base import Task

    class ModelFree(Task):
        omega_dim = 1

        def __init__(self):
            super().__init__(["s"], [0.0], [1.0])

        def initial_policy(self):
            return LinearGaussianPolicy.isotropic(torch.zeros(1), 1.0, context_dim=1)

        def reward(self, outcome, contexts):
            return -outcome["y"]

        def error(self, outcome, contexts):
            return outcome["y"]

    task = ModelFree()
    with pytest.raises(ConfigError, match="needs a ModelBasedTask"):
        Trainer(task, ContextualREPS(), ModelRollouts(ForwardModelGraph({})), tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_policy_that_does_not_match_the_task_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="policy dimensions .* do not match"):
        make(tmp_path, "task.initial_mean=[0.6,6.0,1.0]", "task.initial_std=[0.1,1.0,1.0]")


def test_diverging_episodes_are_stored_flagged_and_not_learned_from(tmp_path, caplog):
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes
    from gpreps.tasks.cannon import CannonTask
    from gpreps.trainer import Trainer

    class Diverging(CannonTask):
        def simulate(self, contexts, omegas, generator=None):
            out = super().simulate(contexts, omegas, generator)
            fast = omegas[..., 1] > 6.0  # "explodes" for fast shots
            out["ball"] = torch.where(fast[..., None, None], torch.nan, out["ball"])
            return out

    seen = []

    class Spy(RealEpisodes):
        def draw(self, episodes, policy, task, generator):
            seen.extend(e.index for e in episodes)
            return super().draw(episodes, policy, task, generator)

    t = Trainer(
        Diverging(),
        ContextualREPS(),
        Spy(),
        tmp_path,
        max_episodes=40,
        initial_episodes=20,
        episodes_per_update=20,
        progress=False,
    )
    with caplog.at_level(logging.WARNING, logger="gpreps.trainer"):
        t.run()
    failed = [e.index for e in t.store if e.failed]
    assert failed and len(t.store) == 40
    assert not set(failed) & set(seen)
    assert t.metrics[-1]["failed_episodes"] == len(failed)
    # each failed episode says why, in the log and in the store (on disk too)
    why = "outcome field 'ball' has 164 non-finite entries (of 164), the first at (0, 0): nan"
    stored = EpisodeStore(tmp_path / "episodes")
    for e in stored:
        assert e.failure == (why if e.failed else "")
    lines = [r.getMessage() for r in caplog.records if "failed:" in r.getMessage()]
    assert len(lines) == len(failed) and all(why in line for line in lines)
    assert f"episode {failed[0]} (context [" in lines[0]


def test_a_non_finite_reward_fails_the_episode_and_says_so(tmp_path, caplog):
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes
    from gpreps.tasks.cannon import CannonTask

    class LogOfHeight(CannonTask):  # -inf for targets on the ground, nan below
        def reward(self, outcome, contexts):
            return super().reward(outcome, contexts) + torch.log(contexts[..., 1] - 1.0)

    t = Trainer(
        LogOfHeight(),
        ContextualREPS(),
        RealEpisodes(),
        tmp_path,
        max_episodes=20,
        initial_episodes=20,
        episodes_per_update=20,
        progress=False,
    )
    with caplog.at_level(logging.WARNING, logger="gpreps.trainer"):
        t.collect(range(10))
    failed = [e for e in t.store if e.failed]
    assert failed and all(e.failure == "the reward is nan (the outcome is finite)" for e in failed)
    assert sum("the reward is nan" in r.getMessage() for r in caplog.records) == len(failed)


class _EvalOff(CannonTask):
    """The cannon with its evaluation grid moved (``shift``) or reshaped (``shape``)."""

    def __init__(self, shift=0.0, dtype=torch.float64, columns=None, extra=None):
        super().__init__()
        self.shift, self.dtype, self.columns, self.extra = shift, dtype, columns, extra

    def eval_contexts(self):
        grid = super().eval_contexts() + torch.tensor([self.shift, 0.0], dtype=torch.float64)
        grid = grid.to(self.dtype)
        return grid[:, : self.columns] if self.columns else grid

    def eval_sets(self):
        return {"paper": self.extra} if self.extra is not None else {}


@pytest.mark.parametrize(
    "task,error,rule",
    [
        (
            _EvalOff(shift=0.5),
            ConfigError,
            r"_EvalOff.eval_contexts\(\) has 5 of 25 contexts "
            r"outside the context box \(distance in \[3, 8\], height in \[0, 2\]\), e.g. row 20",
        ),
        (
            _EvalOff(columns=1),
            ShapeError,
            r"_EvalOff.eval_contexts\(\) gave \(25, 1\), "
            r"expected float64 \(E, 2\)",
        ),
        (_EvalOff(dtype=torch.float32), ConfigError, r"gave torch.float32 contexts"),
        (
            _EvalOff(extra=torch.tensor([[9.0, 1.0]], dtype=torch.float64)),
            ConfigError,
            r"_EvalOff.eval_sets\(\)\['paper'\] has 1 of 1 contexts outside the context box",
        ),
        (
            _EvalOff(extra=torch.zeros(0, 2, dtype=torch.float64)),
            ShapeError,
            r"eval_sets\(\)\['paper'\] gave \(0, 2\)",
        ),
    ],
    ids=["outside", "columns", "float32", "eval-set-outside", "eval-set-empty"],
)
def test_evaluation_contexts_that_break_the_contract_are_refused_before_any_episode(
    tmp_path, task, error, rule
):
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes

    with pytest.raises(error, match=rule):
        Trainer(task, ContextualREPS(), RealEpisodes(), tmp_path, progress=False)
    assert not (tmp_path / "episodes").exists()  # refused before the store was made


def test_foreign_policy_file_is_refused(tmp_path):
    path = tmp_path / "policy.pt"
    torch.save({"format": "gpreps-policy-v1", "class": "os.system", "state": {}}, path)
    with pytest.raises(StoreError, match="outside gpreps"):
        load_policy(path)
    path.write_bytes(b"\x00garbage")
    with pytest.raises(StoreError, match="cannot be loaded safely"):
        load_policy(path)


@pytest.mark.parametrize("algorithm", ["gpreps", "gp_direct"])
def test_model_based_learners_learn_cannon(tmp_path, algorithm):
    trainer = make(
        tmp_path,
        f"algorithm={algorithm}",
        "trainer.max_episodes=14",
        "algorithm.source.num_samples=200",
        *(
            [
                "algorithm.source.num_trajectories=5",
                "model.nodes.release.gp.iterations=40",
                "model.nodes.flight.gp.iterations=40",
            ]
            if algorithm == "gpreps"
            else ["algorithm.source.gp.iterations=40"]
        ),
    )
    last = trainer.run()
    first = trainer.metrics[0]
    assert last["episode"] == 14
    assert last["eval_reward"] > first["eval_reward"] + 1.0, (first, last)
    if algorithm == "gpreps":
        assert last["dropped_trajectories"] == 0


def test_num_threads_sets_torch_threads(tmp_path):
    before = torch.get_num_threads()
    try:
        make(tmp_path, "algorithm=reps", "trainer.num_threads=1")
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_extra_context_on_a_context_dependent_task_fails_before_any_episode(tmp_path):
    """ExtraContext.check runs when the Trainer is built: nothing is written."""
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import ExtraContext
    from gpreps.tasks.cannon import CannonTask

    class Dependent(CannonTask):
        outcome_depends_on_context = True

    with pytest.raises(ConfigError, match="outcome_depends_on_context=True"):
        Trainer(Dependent(), ContextualREPS(), ExtraContext(), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_policy_file_written_before_the_learners_moved_still_loads():
    """tests/data/crkr_policy_before_learners_move.pt was written at 3df3fa9 (class path
    gpreps.crkr.CrKRPolicy, now gpreps.learners.crkr)."""
    from gpreps.learners.crkr import CrKRPolicy

    path = Path(__file__).parent / "data" / "crkr_policy_before_learners_move.pt"
    policy = load_policy(path)
    assert isinstance(policy, CrKRPolicy)
    c = torch.tensor([[5.0, 1.0]], dtype=torch.float64)
    assert policy.mean(c).shape == (1, policy.omega_dim)


def test_a_policy_file_naming_a_missing_class_is_a_store_error(tmp_path):
    from gpreps.trainer import POLICY_FORMAT

    path = tmp_path / "policy.pt"
    torch.save({"format": POLICY_FORMAT, "class": "gpreps.nosuch.Policy", "state": {}}, path)
    with pytest.raises(StoreError, match="gpreps.nosuch.Policy"):
        load_policy(path)


# -- the forward models' one-step prediction error (model/ in TensorBoard) -----------------
TINY_GPREPS = [
    "algorithm=gpreps",
    "algorithm.source.num_samples=20",
    "algorithm.source.num_trajectories=2",
    "model.nodes.release.gp.iterations=20",
    "model.nodes.release.gp.num_inducing=10",
    "model.nodes.flight.gp.iterations=20",
    "model.nodes.flight.gp.num_inducing=10",
    "model.nodes.flight.max_points=300",
]


def test_gpreps_logs_each_models_held_out_error_from_the_second_update(tmp_path):
    import csv
    import math

    trainer = make(tmp_path, *TINY_GPREPS, "trainer.max_episodes=12")
    trainer.run()
    keys = ("model_release_error", "model_flight_error")
    first, *later = trainer.metrics[1:]  # updates after 10, 11, 12 episodes
    assert not any(k in first for k in keys)  # no previous model at the first update
    assert len(later) == 2
    for row in later:
        for k in keys:
            assert math.isfinite(row[k]) and 0 <= row[k] < 1.0, (k, row[k])
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert rows[1]["model_flight_error"] == "" and float(rows[2]["model_flight_error"]) >= 0


def _errors(eps, break_node=None, predict=None):
    from gpreps.models.graph import ForwardModelGraph, GPNode
    from gpreps.sources import ModelRollouts
    from gpreps.tasks.cannon import CannonTask

    gp = {"num_inducing": 10, "iterations": 40}
    graph = ForwardModelGraph(
        {"release": GPNode(gp=gp), "flight": GPNode(delta=True, max_points=300, gp=gp)}
    )
    task, policy = CannonTask(), CannonTask().initial_policy()
    src = ModelRollouts(graph, num_samples=5, num_trajectories=2)
    first = src.draw(eps[:-4], policy, task, torch.Generator().manual_seed(0))
    assert not any(k.startswith("model_") for k in first.info)
    if break_node is not None:  # the fitted model predicts zeros (or what predict says)
        graph[break_node].predict = predict or (
            lambda X: (
                torch.zeros(*X.shape[:-1], 4, dtype=X.dtype),
                torch.ones(*X.shape[:-1], 4, dtype=X.dtype),
            )
        )
    info = src.draw(eps, policy, task, torch.Generator().manual_seed(1)).info
    return {k: v for k, v in info.items() if k.startswith("model_") and k.endswith("_error")}


def test_a_bad_model_has_a_larger_error_than_a_fitted_one():
    from gpreps.tasks.cannon import CannonTask

    eps = episodes(CannonTask(), 20, dtype=torch.float64)
    good = _errors(eps)  # fitted on 16 episodes, tested on 4 more
    assert set(good) == {"model_release_error", "model_flight_error"}
    # the delta node's prediction is of the next state, compared with the next state
    assert good["model_flight_error"] < 0.5 and good["model_release_error"] < 0.5, good
    for node in ("release", "flight"):
        bad = _errors(eps, break_node=node)
        key = f"model_{node}_error"
        assert bad[key] > 1.0 and bad[key] > 5 * good[key], (node, good, bad)
        other = "model_flight_error" if node == "release" else "model_release_error"
        assert bad[other] == pytest.approx(good[other])
    # a flight model that knows nothing of the change (b_{t+1} = b_t) is no better than the
    # changes' mean: the delta node is standardised by the spread of the change it learns
    still = _errors(eps, "flight", predict=lambda X: (X.clone(), torch.ones_like(X)))
    assert still["model_flight_error"] >= 1.0, still


def test_gp_direct_logs_its_reward_models_held_out_error():
    import math

    from gpreps.sources import GPDirect
    from gpreps.tasks.cannon import CannonTask

    task = CannonTask()
    eps = episodes(task, 12, dtype=torch.float64)
    src = GPDirect(num_samples=5, gp={"num_inducing": 10, "iterations": 20})
    policy = task.initial_policy()
    assert "model_reward_error" not in src.draw(eps[:8], policy, task, torch.Generator()).info
    err = src.draw(eps, policy, task, torch.Generator()).info["model_reward_error"]
    assert math.isfinite(err) and err > 0


def test_the_figure_leaves_the_global_rng_alone(tmp_path):
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes
    from gpreps.tasks.cannon import CannonTask

    class Noisy(CannonTask):
        def figure(self, policy):
            torch.rand(100)  # e.g. a simulate() without a generator
            return super().figure(policy)

    t = Trainer(Noisy(), ContextualREPS(), RealEpisodes(), tmp_path / "r", progress=False)
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    t._figure()
    torch.testing.assert_close(torch.rand(3), expected)


def test_a_failing_final_figure_is_a_warning_and_the_run_ends_with_its_results(tmp_path, caplog):
    """The figure is for the eye: a task whose figure raises (as the tracked hockey figure did
    for a context outside its box) still ends its run with the policy, metrics and episodes."""
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes
    from gpreps.tasks.cannon import CannonTask

    class Broken(CannonTask):
        def figure(self, policy):
            raise ValueError("no figure today")

    t = Trainer(
        Broken(), ContextualREPS(), RealEpisodes(), tmp_path / "r", max_episodes=40, progress=False
    )
    with caplog.at_level("WARNING"):
        last = t.run()
    assert last["episode"] == 40
    assert "figure of the final policy failed" in caplog.text
    assert (tmp_path / "r" / "policy.pt").exists() and not (tmp_path / "r" / "final.png").exists()


def test_gpreps_resume_with_warm_started_models_continues_exactly(tmp_path):
    """The forward models' warm-start state is checkpointed: a GPREPS run killed after 13
    episodes (its fourth fit) and resumed gives the uninterrupted run's policies, bit for bit
    (warm fits, the periodic fit from scratch, the held-out model errors after the resume)."""
    small = [
        "algorithm=gpreps",
        "algorithm.source.num_samples=40",
        "algorithm.source.num_trajectories=3",
        "model.nodes.flight.gp.iterations=10",
        "model.nodes.release.gp.iterations=10",
        "model.nodes.flight.refit_every=3",
        "model.nodes.flight.max_points=300",
    ]
    full = make(tmp_path, *small, "trainer.max_episodes=16", name="full")
    full.run()
    make(tmp_path, *small, "trainer.max_episodes=13", name="part").run()
    resumed = make(tmp_path, *small, "trainer.max_episodes=16", name="part")
    assert resumed.source.graph.nodes["flight"].model is not None  # restored, not refitted
    resumed.run()
    a, b = full.metrics, resumed.metrics
    assert [r["eval_reward"] for r in a] == [r["eval_reward"] for r in b]
    assert [r.get("fit_flight_warm") for r in a] == [r.get("fit_flight_warm") for r in b]
    assert [r.get("model_flight_error") for r in a] == [r.get("model_flight_error") for r in b]
    assert {r.get("fit_flight_warm") for r in a[2:]} == {0.0, 1.0}  # both kinds of fit ran
    assert {r.get("fit_flight_warm") for r in a[5:]} == {0.0, 1.0}  # and after the resume
    for key, value in full.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[key], value, rtol=0, atol=0)


@pytest.mark.parametrize("algorithm", ["gpreps", "gp_direct"])
def test_model_updates_update_the_policy_several_times_per_draw(tmp_path, algorithm, monkeypatch):
    """algorithm.model_updates=3: three learner updates per draw, the second and third on new
    samples of the updated policy through the same fit (no refit); the run moves the policy
    further than with one update; a source without a model refuses it before any episode."""
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes

    calls = []
    real_update = ContextualREPS.update

    def counting(self, policy, contexts, omegas, returns, **kw):
        calls.append(policy.mean(contexts[:1]).clone())
        return real_update(self, policy, contexts, omegas, returns, **kw)

    monkeypatch.setattr(ContextualREPS, "update", counting)
    small = (
        ["model.nodes.release.gp.iterations=10", "model.nodes.flight.gp.iterations=10"]
        if algorithm == "gpreps"
        else ["algorithm.source.gp.iterations=10"]
    )
    common = [
        f"algorithm={algorithm}",
        "trainer.max_episodes=12",
        "algorithm.source.num_samples=60",
    ]
    if algorithm == "gpreps":
        common.append("algorithm.source.num_trajectories=3")
    fits = []
    src_cls = type(make(tmp_path, *common, *small, name="probe").source)
    real_draw = src_cls.draw
    monkeypatch.setattr(
        src_cls, "draw", lambda self, *a, **k: fits.append(1) or real_draw(self, *a, **k)
    )
    one = make(tmp_path, *common, *small, name="one")
    one.run()
    n_one, fits_one = len(calls), len(fits)
    calls.clear()
    fits.clear()
    three = make(tmp_path, *common, *small, "algorithm.model_updates=3", name="three")
    three.run()
    assert fits_one == len(fits) == 3  # one draw (one fit) per real-data update
    assert n_one == 3 and len(calls) == 9
    moved = [float((calls[i + 1] - calls[i]).abs().max()) for i in range(2)]
    assert min(moved) > 0  # the later updates start from the updated policy
    assert three.metrics[-1]["kl"] > 0
    with pytest.raises(ConfigError, match="^model_updates=2 needs"):  # the Trainer's argument
        Trainer(one.task, ContextualREPS(), RealEpisodes(), tmp_path / "r", model_updates=2)
    with pytest.raises(ConfigError, match="^algorithm.model_updates=2 needs"):  # the config key
        make(tmp_path, "algorithm=reps", "+algorithm.model_updates=2", name="reps")
    with pytest.raises(ConfigError, match="algorithm.model_updates"):
        make(tmp_path, *common, "algorithm.model_updates=0", name="zero")
    assert not (tmp_path / "reps").exists() and not (tmp_path / "zero").exists()


def test_the_named_evaluation_sets_are_reported_beside_the_grid(tmp_path):
    """A task's eval_sets: the Trainer reports eval_<name>_error, _error_max and each flag's
    rate, the error being the task's own on those contexts for the policy mean."""
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes
    from gpreps.tasks.cannon import CannonTask

    near = torch.tensor([[3.0, 0.5], [4.0, 1.0]], dtype=torch.float64)

    class WithSets(CannonTask):
        def eval_sets(self):
            return {"near": near}

    task = WithSets(angle_noise=0.0, speed_noise=0.0)
    t = Trainer(task, ContextualREPS(), RealEpisodes(), tmp_path / "r", progress=False)
    out = t.evaluate()
    mean = t.policy.mean(near).to(torch.float64)
    error = task.error(task.simulate(near, mean), near)
    assert abs(out["eval_near_error"] - float(error.mean())) < 1e-12
    assert abs(out["eval_near_error_max"] - float(error.max())) < 1e-12
    assert "eval_error" in out


class _BatchUsesTheFirstSpeed(CannonTask):
    """A noise-free cannon that says ``batch_execution`` but launches a whole batch at its first
    item's speed: the batch differs from its items run one by one."""

    batch_execution = True

    def __init__(self, broken=True):
        super().__init__(angle_noise=0.0, speed_noise=0.0)
        self.broken = broken

    def simulate(self, contexts, omegas, generator=None):
        if self.broken:
            omegas = torch.stack([omegas[:, 0], omegas[:1, 1].expand(len(omegas))], -1)
        return super().simulate(contexts, omegas, generator)


@pytest.mark.parametrize("broken", [True, False])
def test_a_batch_that_differs_from_its_items_is_refused_before_it_is_stored(tmp_path, broken):
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes

    task = _BatchUsesTheFirstSpeed(broken)
    trainer = Trainer(
        task,
        ContextualREPS(),
        RealEpisodes(),
        tmp_path,
        max_episodes=12,
        initial_episodes=6,
        episodes_per_update=6,
        progress=False,
    )
    if broken:
        with pytest.raises(ConfigError, match=r"batch_execution is True, but its batch differs"):
            trainer.run()
        assert EpisodeStore(tmp_path / "episodes").episodes == []  # nothing of the batch stored
    else:
        trainer.run()
        assert len(EpisodeStore(tmp_path / "episodes").episodes) == 12
