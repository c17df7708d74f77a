"""Warm-started sparse-GP fits (SparseGP.fit(..., init=)) and GPNode's refit policy.

The unit conversion is checked against what it must preserve: a warm start with no iteration
on data with another standardisation reproduces the previous fit's hyper-parameters in raw
units (lengthscales, pseudo inputs, signal and noise variance, prior mean) exactly, and on the
same data its whole predictive.
"""

from __future__ import annotations

import math

import pytest
import torch

from gpreps.errors import ConfigError
from gpreps.models.gp import SparseGP, cached_predict
from gpreps.models.graph import GPNode


def _data(n=80, d=2, D=3, seed=0, shift=0.0, spread=1.0):
    g = torch.Generator().manual_seed(seed)
    X = (torch.rand(n, d, generator=g, dtype=torch.float64) * 4.0 - 2.0) * spread + shift
    cols = [torch.sin(1.5 * X[:, 0] + 0.5 * k) + 0.3 * k * X[:, -1] for k in range(D)]
    Y = torch.stack(cols, -1) * torch.tensor([1.0, 10.0, 0.1][:D], dtype=torch.float64)
    return X, Y + 0.05 * torch.randn(n, D, generator=g, dtype=torch.float64)


def _raw(cache):
    """Raw-unit hyper-parameters of a cache: ell (K, d), Z (K, m, d), sf2 and sn2 times the
    output scale squared (D,), prior mean (D,)."""
    ell = cache.lengthscale * cache.x_scale
    Z = cache.Zs * cache.lengthscale.unsqueeze(1) * cache.x_scale + cache.x_shift
    ys2 = cache.y_scale.square()
    return {
        "ell": ell,
        "Z": Z,
        "sf2": cache.outputscale * ys2,
        "sn2": cache.noise * ys2,
        "c": cache.y_shift,
    }


@pytest.mark.parametrize("shared", [False, True])
def test_zero_iteration_warm_start_on_the_same_data_reproduces_the_predictive(shared):
    X, Y = _data()
    prev = SparseGP(num_inducing=12, iterations=40, shared_kernel=shared).fit(X, Y)
    warm = SparseGP(num_inducing=12, warm_iterations=0, shared_kernel=shared).fit(X, Y, init=prev)
    assert warm.warm_started and warm.iterations_run == 0
    Xt, _ = _data(n=30, seed=1)
    m0, v0 = cached_predict(prev.cache, Xt)
    m1, v1 = cached_predict(warm.cache, Xt)
    torch.testing.assert_close(m1, m0, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(v1, v0, rtol=1e-6, atol=1e-10)
    assert warm.final_loss == pytest.approx(prev.final_loss, rel=1e-6, abs=1e-9)


def test_warm_start_converts_the_hyperparameters_into_the_new_standardisation():
    """More data, with another mean and spread (so other shifts and scales): with no iteration
    the raw-unit hyper-parameters are the previous fit's."""
    X, Y = _data(n=60)
    X2, Y2 = _data(n=90, seed=3, shift=0.7, spread=1.6)
    X2, Y2 = torch.cat([X, X2]), torch.cat([Y, 3.0 * Y2 + 2.0])
    prev = SparseGP(num_inducing=10, iterations=30).fit(X, Y)
    warm = SparseGP(num_inducing=10, warm_iterations=0).fit(X2, Y2, init=prev)
    assert not torch.allclose(warm.cache.x_scale, prev.cache.x_scale)
    assert not torch.allclose(warm.cache.y_scale, prev.cache.y_scale)
    a, b = _raw(prev.cache), _raw(warm.cache)
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=1e-6, atol=1e-9, msg=key)


def test_warm_start_continues_the_optimisation():
    X, Y = _data(n=120)
    prev = SparseGP(num_inducing=10, iterations=30).fit(X, Y)
    warm = SparseGP(num_inducing=10, warm_iterations=20, warm_lr=0.01).fit(X, Y, init=prev)
    cold = SparseGP(num_inducing=10, iterations=20, lr=0.01).fit(X, Y)
    assert warm.iterations_run == 20
    assert warm.final_loss < prev.final_loss  # it goes on downhill
    assert warm.final_loss < cold.final_loss  # 20 small steps from scratch get less far


def test_an_init_of_another_shape_is_a_fit_from_scratch():
    X, Y = _data(D=3)
    prev = SparseGP(num_inducing=10, iterations=5).fit(X, Y[:, :2])
    gp = SparseGP(num_inducing=10, iterations=5, warm_iterations=0).fit(X, Y, init=prev)
    assert not gp.warm_started and gp.iterations_run == 5
    other_m = SparseGP(num_inducing=8, iterations=5).fit(X, Y)
    assert not SparseGP(num_inducing=10, iterations=5).fit(X, Y, init=other_m).warm_started
    with pytest.raises(ConfigError, match="init is a dict"):
        SparseGP().fit(X, Y, init={})


def test_tol_stops_early_and_zero_runs_every_iteration():
    X, Y = _data()
    full = SparseGP(num_inducing=8, iterations=300, tol=0.0).fit(X, Y)
    early = SparseGP(num_inducing=8, iterations=300, tol=1e-2).fit(X, Y)
    assert full.iterations_run == 300
    assert 10 < early.iterations_run < 300
    assert math.isfinite(early.final_loss)


@pytest.mark.parametrize(
    "key,value",
    [
        ("tol", -0.1),
        ("tol", 1.0),
        ("warm_iterations", -1),
        ("warm_iterations", 1.5),
        ("warm_lr", 0.0),
        ("warm_lr", float("nan")),
    ],
)
def test_bad_warm_options_are_named(key, value):
    with pytest.raises(ConfigError, match=key):
        SparseGP(**{key: value})


def _node(**kw):
    gp = {"num_inducing": 8, "iterations": 30, "warm_iterations": 5}
    return GPNode(name="n", gp=gp, **kw)


def test_gp_node_warm_starts_and_refits_from_scratch_every_k():
    X, Y = _data(n=100)
    node = _node(warm_start=True, refit_every=3, refit_tolerance=1e9)
    kinds = []
    for n in (60, 70, 80, 90, 100):
        node.fit(X[:n], Y[:n])
        kinds.append(node.last_fit)
    # fit 0 from scratch, fit 3 both (the better kept)
    assert kinds == ["scratch", "warm", "warm", "warm+scratch", "warm"]
    off = _node(warm_start=False)
    off.fit(X[:60], Y[:60])
    off.fit(X, Y)
    assert off.last_fit == "scratch" and not off.model.warm_started


def test_gp_node_refits_from_scratch_when_the_evidence_drops_and_keeps_the_better():
    X, Y = _data(n=100)
    node = _node(warm_start=True, refit_every=100, refit_tolerance=0.0)
    node.fit(X[:50], Y[:50])
    # new data the old model explains badly (another function): the evidence per point drops
    Y2 = Y.clone()
    Y2[50:] = -3.0 * Y2[50:] + 5.0
    node.fit(X, Y2)
    assert node.last_fit == "warm+scratch"
    cold = SparseGP(num_inducing=8, iterations=30, name="n").fit(X, Y2)
    assert node.model.final_loss <= cold.final_loss + 1e-9


def test_gp_node_rejects_bad_refit_options():
    with pytest.raises(ConfigError, match="refit_every"):
        _node(warm_start=True, refit_every=0)
    with pytest.raises(ConfigError, match="warm_start"):
        _node(warm_start="yes")
    with pytest.raises(ConfigError, match="refit_tolerance"):
        _node(refit_tolerance=-1.0)


def test_gp_node_state_round_trip_and_a_malformed_state_is_named():
    from gpreps.errors import ModelFitError

    X, Y = _data(n=100)
    node = _node(warm_start=True)
    node.fit(X[:60], Y[:60])
    state = node.state_dict()
    other = _node(warm_start=True)
    other.load_state_dict(state)
    torch.testing.assert_close(other.predict(X)[0], node.predict(X)[0], rtol=0, atol=0)
    node.fit(X, Y)
    other.fit(X, Y)  # the same warm fit from the restored state
    assert other.last_fit == node.last_fit == "warm"
    torch.testing.assert_close(other.predict(X)[0], node.predict(X)[0], rtol=0, atol=0)
    assert _node(warm_start=False).state_dict() == {}
    with pytest.raises(ModelFitError, match="malformed checkpointed model"):
        _node(warm_start=True).load_state_dict({"cache": {}, "final_loss": 1.0, "fits": 1})
