"""The GP of a node (and of GP direct) is injected from the YAML (``_target_`` / ``_partial_``)."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from hydra.utils import instantiate

from gpreps.data import stack_outcomes
from gpreps.errors import ConfigError
from gpreps.models.gp import SparseGP
from gpreps.models.graph import GPNode
from gpreps.sources import GPDirect
from gpreps.tasks.cannon import CannonTask
from tests.helpers import compose_config, episodes

SMALL = ["num_inducing=6", "iterations=3"]


class RecordingGP(SparseGP):
    """A SparseGP that records the name of every GP built (to see which class a node fits)."""

    built: list[str] = []

    def __init__(self, *, tag: str = "", **kwargs) -> None:
        super().__init__(**kwargs)
        self.tag = tag
        RecordingGP.built.append(self.name)


@pytest.fixture(autouse=True)
def _reset():
    RecordingGP.built.clear()


def _data(n: int = 20):
    g = torch.Generator().manual_seed(0)
    X = torch.rand(n, 2, generator=g, dtype=torch.float64)
    return X, torch.sin(3 * X[:, :1]) + X[:, 1:]


def test_node_fits_the_gp_class_named_by_target():
    target = f"{__name__}.RecordingGP"
    cfg = compose_config(
        [
            "task=cannon",
            "algorithm=gpreps",
            f"model.nodes.release.gp._target_={target}",
            "+model.nodes.release.gp.tag=mine",
            *(f"model.nodes.{n}.gp.{kv}" for n in ("release", "flight") for kv in SMALL),
        ]
    )
    graph = instantiate(cfg.model)
    assert RecordingGP.built == ["gp"]  # one GP built at construction, to check the options
    task = CannonTask()
    eps = episodes(task, n=4)
    data = task.training_data(
        torch.stack([e.context for e in eps]),
        torch.stack([e.omega for e in eps]),
        stack_outcomes(eps),
    )
    graph.fit(data)
    release, flight = graph["release"].model, graph["flight"].model
    assert type(release) is RecordingGP and release.tag == "mine" and release.name == "release"
    assert type(flight) is SparseGP and flight.name == "flight"
    assert (release.num_inducing, release.iterations) == (6, 3)
    assert RecordingGP.built == ["gp", "release"]
    graph.fit(data)  # a new GP per fit
    assert RecordingGP.built == ["gp", "release", "release"]
    assert graph["release"].model is not release


def test_gp_direct_fits_the_gp_class_named_by_target():
    cfg = compose_config(
        [
            "task=cannon",
            "algorithm=gp_direct",
            f"algorithm.source.gp._target_={__name__}.RecordingGP",
            *(f"algorithm.source.gp.{kv}" for kv in SMALL),
        ]
    )
    source = instantiate(cfg.algorithm.source)
    assert RecordingGP.built == ["reward"]
    task = CannonTask()
    samples = source.draw(episodes(task, n=5), task.initial_policy(), task, torch.Generator())
    assert RecordingGP.built == ["reward", "reward"]
    assert torch.isfinite(samples.returns).all()


def test_command_line_overrides_reach_the_factory():
    cfg = compose_config(
        ["task=throwing", "algorithm=gpreps", "model.nodes.dynamics.gp.num_inducing=300"]
    )
    graph = instantiate(cfg.model)
    gp = graph["dynamics"].gp_factory(name="dynamics")
    assert type(gp) is SparseGP and gp.num_inducing == 300 and gp.iterations == 100
    assert graph["release"].gp_factory(name="release").num_inducing == 30


def test_a_plain_dict_is_the_same_as_a_partial():
    X, Y = _data()
    a = GPNode("a", gp={"num_inducing": 5, "iterations": 4}).fit(X, Y)
    b = GPNode("a", gp=partial(SparseGP, num_inducing=5, iterations=4)).fit(X, Y)
    c = GPNode("a").fit(X, Y)  # None: SparseGP's defaults
    assert type(a.model) is SparseGP and c.model.num_inducing == 50
    for key, value in a.model.state_dict().items():
        assert torch.equal(value, b.model.state_dict()[key]), key


@pytest.mark.parametrize(
    "gp, match",
    [
        ({"num_inducing": -3}, "num_inducing"),
        (partial(SparseGP, approximation="dtc"), "approximation"),
        ({"num_inducng": 3}, r"node_x: gp: .*num_inducng"),
        ({"_target_": "gpreps.models.gp.SparseGP"}, "not instantiated"),
        (SparseGP(), "not a GP factory"),  # a _target_ without _partial_: true
        (partial(dict), "no fit"),
    ],
)
def test_bad_gp_is_refused_at_construction(gp, match):
    with pytest.raises(ConfigError, match=match):
        GPNode("node_x", gp=gp)
    with pytest.raises(ConfigError, match=match.replace("node_x", "reward")):
        GPDirect(gp=gp)
