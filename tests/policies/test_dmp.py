"""Tests of gpreps.policies.dmp against movement_primitives' DMPWithFinalVelocity.

Formulation: ours is the one of ``movement_primitives.dmp.DMPWithFinalVelocity`` (quintic
moving goal, phase ``exp(-alpha_z t / tau)`` with ``alpha_z = -log 0.01``, basis centres equally
spaced in time with overlap 0.8, forcing term not scaled by the amplitude, semi-implicit Euler
with ``int_dt`` sub-steps). The only difference is arithmetic: we compose the ns linear Euler
sub-steps of one output step into one affine map (and evaluate the polynomial in normalised
time), so trajectories agree to rounding, observed ~1e-14; we assert 1e-9 (absolute, on
trajectories of magnitude ~1).

Imitation differs on purpose: we estimate velocities and accelerations of a demonstration
with second-order central differences (``torch.gradient``), movement_primitives with
first-order backward differences, so imitated weights are not compared with theirs; instead we
check that an imitated demonstration is reproduced.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import sys
import types

import numpy as np
import pytest
import torch

from gpreps.errors import ConfigError, ShapeError
from gpreps.policies.dmp import DMP, DMPParameters, quintic_goal

REF_TOL = 1e-9


def _reference_dmp_class():
    """``DMPWithFinalVelocity``; where the package's ``dmp/__init__`` cannot be imported (it
    pulls in ``pytransform3d`` for the Cartesian DMPs, which this one does not need), load the
    submodule alone and leave ``sys.modules`` as it was."""
    pytest.importorskip("movement_primitives")
    try:
        from movement_primitives.dmp import DMPWithFinalVelocity

        return DMPWithFinalVelocity
    except ImportError:
        pass
    spec = importlib.util.find_spec("movement_primitives")
    saved = {k: v for k, v in sys.modules.items() if k.startswith("movement_primitives.dmp")}
    pkg = types.ModuleType("movement_primitives.dmp")
    pkg.__path__ = [spec.submodule_search_locations[0] + "/dmp"]
    sys.modules["movement_primitives.dmp"] = pkg
    try:
        mod = importlib.import_module("movement_primitives.dmp._dmp_with_final_velocity")
    finally:
        for k in [k for k in sys.modules if k.startswith("movement_primitives.dmp")]:
            del sys.modules[k]
        sys.modules.update(saved)
    return mod.DMPWithFinalVelocity


@pytest.fixture(scope="module")
def ref_cls():
    return _reference_dmp_class()


def _reference_rollout(ref_cls, w, y0, yd0, goal, goal_vel, tau, dt, run_time, int_dt=0.001):
    """Positions and velocities of the reference at ``t_i = i dt``, ``i = 0..round(run_time/dt)``.

    ``open_loop`` returns positions only, so we run its loop (same time grid, same step
    function) and record the velocities too, and check that the positions equal
    ``open_loop``'s. (``DMPWithFinalVelocity.step`` accumulates ``t += dt``, which can land an
    ulp past ``tau`` at the last step and then treats the goal as already reached; that is a
    floating-point artefact of that entry point, so we do not use it.)
    """
    n, K = w.shape
    ref = ref_cls(n_dims=n, execution_time=tau, dt=dt, n_weights_per_dim=K, int_dt=int_dt)
    ref.set_weights(w.ravel())
    ref.configure(start_y=y0, start_yd=yd0, goal_y=goal, goal_yd=goal_vel)
    _, y_open = ref.open_loop(run_t=run_time)
    step = ref_cls.step.__globals__["dmp_step_euler_with_constraints"]
    T = np.arange(0.0, run_time + dt, dt)  # the grid open_loop uses
    y, yd, zeros = y0.copy(), yd0.copy(), np.zeros(n)
    ys, yds = [y.copy()], [yd.copy()]
    for i in range(1, len(T)):
        step(
            T[i - 1], T[i], y, yd, goal, goal_vel, zeros, y0, yd0, zeros, tau, 0.0,
            ref.alpha_y, ref.beta_y, ref.forcing_term, int_dt=int_dt,
        )  # fmt: skip
        ys.append(y.copy())
        yds.append(yd.copy())
    ys, yds = np.array(ys), np.array(yds)
    np.testing.assert_array_equal(ys, y_open)
    steps = round(run_time / dt) + 1  # np.arange may add a point past run_time
    return ys[:steps], yds[:steps]


def _random_case(rng, n, K):
    return (
        rng.normal(size=(n, K)) * 300.0,
        rng.normal(size=n),
        rng.normal(size=n),
        rng.normal(size=n),
        rng.normal(size=n),
    )


@pytest.mark.parametrize(
    "n,K,tau,run_time,dt",
    [(3, 10, 1.0, 1.0, 0.01), (2, 6, 1.5, 2.0, 0.01), (4, 10, 0.7, 1.2, 0.02)],
)
def test_matches_movement_primitives(ref_cls, n, K, tau, run_time, dt):
    rng = np.random.default_rng(0)
    w, y0, yd0, goal, gv = _random_case(rng, n, K)
    y_ref, yd_ref = _reference_rollout(ref_cls, w, y0, yd0, goal, gv, tau, dt, run_time)
    dmp = DMP(n, K, execution_time=tau, dt=dt, run_time=run_time)
    t = torch.as_tensor
    y, yd, ydd = dmp.rollout(t(y0), t(yd0), t(w), t(goal), t(gv), tau)
    assert y.shape == (round(run_time / dt) + 1, n) == y_ref.shape
    np.testing.assert_allclose(y.numpy(), y_ref, atol=REF_TOL, rtol=0)
    np.testing.assert_allclose(yd.numpy(), yd_ref, atol=REF_TOL, rtol=0)


def test_batched_tau_matches_movement_primitives(ref_cls):
    rng = np.random.default_rng(1)
    n, K, dt, run_time = 2, 8, 0.01, 1.5
    taus = [0.8, 1.0, 1.3]
    cases = [_random_case(rng, n, K) for _ in taus]
    stack = [torch.as_tensor(np.stack([c[i] for c in cases])) for i in range(5)]
    dmp = DMP(n, K, execution_time=1.0, dt=dt, run_time=run_time)
    w, y0, yd0, goal, gv = stack
    y, yd, _ = dmp.rollout(y0, yd0, w, goal, gv, torch.tensor(taus, dtype=torch.float64))
    for b, (tau, c) in enumerate(zip(taus, cases, strict=True)):
        y_ref, yd_ref = _reference_rollout(ref_cls, *c, tau, dt, run_time)
        np.testing.assert_allclose(y[b].numpy(), y_ref, atol=REF_TOL, rtol=0)
        np.testing.assert_allclose(yd[b].numpy(), yd_ref, atol=REF_TOL, rtol=0)


def test_substeps_match_reference_int_dt(ref_cls):
    rng = np.random.default_rng(2)
    w, y0, yd0, goal, gv = _random_case(rng, 2, 5)
    y_ref, _ = _reference_rollout(ref_cls, w, y0, yd0, goal, gv, 1.0, 0.01, 1.0, int_dt=0.005)
    dmp = DMP(2, 5, dt=0.01, int_dt=0.005)
    t = torch.as_tensor
    y, _, _ = dmp.rollout(t(y0), t(yd0), t(w), t(goal), t(gv))
    np.testing.assert_allclose(y.numpy(), y_ref, atol=REF_TOL, rtol=0)


def test_batched_equals_per_item_loop():
    g = torch.Generator().manual_seed(0)
    n, K = 3, 7
    dmp = DMP(n, K, execution_time=1.0, dt=0.02, run_time=1.2)
    shape = (2, 2)
    y0 = torch.randn(*shape, n, generator=g, dtype=torch.float64)
    yd0 = torch.randn(*shape, n, generator=g, dtype=torch.float64)
    w = 100 * torch.randn(*shape, n, K, generator=g, dtype=torch.float64)
    goal = torch.randn(*shape, n, generator=g, dtype=torch.float64)
    gv = torch.randn(*shape, n, generator=g, dtype=torch.float64)
    tau = 0.8 + 0.5 * torch.rand(*shape, generator=g, dtype=torch.float64)
    for tau_arg in (tau, 1.1):  # per-item durations and one shared duration
        y, yd, ydd = dmp.rollout(y0, yd0, w, goal, gv, tau_arg)
        assert y.shape == yd.shape == ydd.shape == (*shape, dmp.n_steps + 1, n)
        for i in range(shape[0]):
            for j in range(shape[1]):
                t_ij = tau_arg[i, j] if isinstance(tau_arg, torch.Tensor) else tau_arg
                yi, ydi, yddi = dmp.rollout(
                    y0[i, j], yd0[i, j], w[i, j], goal[i, j], gv[i, j], t_ij
                )
                torch.testing.assert_close(y[i, j], yi, atol=1e-12, rtol=1e-12)
                torch.testing.assert_close(yd[i, j], ydi, atol=1e-10, rtol=1e-12)
                torch.testing.assert_close(ydd[i, j], yddi, atol=1e-8, rtol=1e-12)


def test_broadcasting_shared_weights():
    dmp = DMP(2, 5)
    w = 50 * torch.randn(2, 5, dtype=torch.float64)
    y0 = torch.randn(4, 2, dtype=torch.float64)
    y, _, _ = dmp.rollout(y0, None, w)
    assert y.shape == (4, dmp.n_steps + 1, 2)
    y1, _, _ = dmp.rollout(y0[1], None, w)
    torch.testing.assert_close(y[1], y1)


def test_zero_weights_reach_goal_with_goal_velocity():
    # Without a forcing term the DMP follows the quintic moving goal (exactly in continuous
    # time), so it arrives at the goal with the goal velocity at t = tau.
    dmp = DMP(3, 10, execution_time=1.0, dt=0.01, run_time=1.0)
    y0 = torch.tensor([0.0, 1.0, -0.5], dtype=torch.float64)
    goal = torch.tensor([1.0, -1.0, 0.5], dtype=torch.float64)
    gv = torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64)
    y, yd, ydd = dmp.rollout(y0, None, None, goal, gv)
    torch.testing.assert_close(y[-1], goal, atol=2e-3, rtol=0)
    torch.testing.assert_close(yd[-1], gv, atol=5e-3, rtol=0)
    g, gd, _ = quintic_goal(dmp.times(), y0, torch.zeros(3), goal, gv, torch.tensor(1.0))
    # along the way the semi-implicit Euler scheme lags the moving goal by O(int_dt)
    torch.testing.assert_close(y, g, atol=1e-2, rtol=0)
    torch.testing.assert_close(yd, gd, atol=3e-2, rtol=0)


def test_zero_weights_settle_at_goal_after_tau():
    dmp = DMP(2, 10, execution_time=1.0, dt=0.01, run_time=3.0)
    goal = torch.tensor([1.0, -1.0], dtype=torch.float64)
    y, yd, _ = dmp.rollout(torch.zeros(2, dtype=torch.float64), None, None, goal)
    torch.testing.assert_close(y[-1], goal, atol=1e-4, rtol=0)
    torch.testing.assert_close(yd[-1], torch.zeros(2, dtype=torch.float64), atol=1e-3, rtol=0)


def test_quintic_boundary_conditions():
    y0, yd0 = torch.tensor([0.3]), torch.tensor([-1.0])
    goal, gv, tau = torch.tensor([2.0]), torch.tensor([0.7]), torch.tensor(1.7)
    g, gd, gdd = quintic_goal(torch.stack([torch.tensor(0.0), tau]), y0, yd0, goal, gv, tau)
    torch.testing.assert_close(g[:, 0], torch.stack([y0[0], goal[0]]))
    torch.testing.assert_close(gd[:, 0], torch.stack([yd0[0], gv[0]]))
    torch.testing.assert_close(gdd[:, 0], torch.zeros(2), atol=1e-5, rtol=0)


def _min_jerk(T: int, dt: float, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
    s = torch.arange(T + 1, dtype=torch.float64) / T
    return start + (end - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None]


@pytest.mark.parametrize("int_dt,tol", [(1e-3, 5e-3), (1e-4, 5e-4)])
def test_imitation_reproduces_minimum_jerk_demo(int_dt, tol):
    dt = 0.01
    start = torch.tensor([0.0, 1.0], dtype=torch.float64)
    end = torch.tensor([1.0, -0.5], dtype=torch.float64)
    demo = _min_jerk(100, dt, start, end)
    s = torch.linspace(0, 1, 101, dtype=torch.float64)[:, None]
    demo = demo + 0.3 * torch.sin(2 * math.pi * s) * torch.tensor([1.0, 0.5])  # non-trivial
    dmp = DMP(2, 10, execution_time=1.0, dt=dt, int_dt=int_dt)
    w = dmp.imitate(demo, dt)
    assert w.shape == (2, 10)
    bc = dmp.boundary_conditions(demo, dt)
    y, _, _ = dmp.rollout(bc["y0"], bc["yd0"], w, bc["goal"], bc["goal_vel"], bc["tau"])
    # error relative to the demo's range (~1.5): Euler integration dominates the error
    assert (y - demo).abs().max() < tol * (demo.max() - demo.min())


def test_imitation_generalises_in_time():
    # The shape lives in phase space: the same weights at twice the duration give the demo
    # slowed down (exactly so for zero start and goal velocities, up to integration error).
    dt = 0.01
    demo = _min_jerk(100, dt, torch.zeros(1, dtype=torch.float64), torch.ones(1))
    bump = torch.sin(math.pi * torch.linspace(0, 1, 101, dtype=torch.float64)) ** 2
    demo = demo + 0.2 * bump[:, None]  # zero velocity at both ends
    dmp = DMP(1, 10, execution_time=2.0, dt=dt, int_dt=1e-4)
    w = dmp.imitate(demo, dt)
    y2, _, _ = dmp.rollout(demo[0], None, w, demo[-1], None, 2.0)
    y1, _, _ = dmp.rollout(demo[0], None, w, demo[-1], None, 1.0)
    assert (y1[:101] - demo).abs().max() < 5e-3
    assert (y2[::2] - y1[:101]).abs().max() < 5e-4


def test_imitation_batched_equals_loop():
    dt = 0.02
    demos = torch.stack(
        [_min_jerk(50, dt, torch.randn(3).double(), torch.randn(3).double()) for _ in range(4)]
    )
    dmp = DMP(3, 6, dt=dt)
    w = dmp.imitate(demos, dt)
    assert w.shape == (4, 3, 6)
    for i in range(4):
        torch.testing.assert_close(w[i], dmp.imitate(demos[i], dt))


def test_acceleration_output_is_consistent():
    dmp = DMP(2, 10, dt=0.01, int_dt=1e-4)
    w = 200 * torch.randn(2, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    y, yd, ydd = dmp.rollout(torch.zeros(2, dtype=torch.float64), None, w, torch.ones(2))
    fd = torch.gradient(yd, spacing=0.01, dim=-2)[0]
    scale = ydd.abs().max()
    assert (fd[1:-1] - ydd[1:-1]).abs().max() < 0.05 * scale


def test_float32_and_dtype_follow_input():
    dmp = DMP(2, 5)
    w = 50 * torch.randn(3, 2, 5)
    y, yd, ydd = dmp.rollout(torch.zeros(3, 2), None, w, torch.ones(3, 2))
    assert y.dtype == yd.dtype == ydd.dtype == torch.float32
    y64, _, _ = dmp.rollout(
        torch.zeros(3, 2, dtype=torch.float64), None, w.double(), torch.ones(3, 2)
    )
    torch.testing.assert_close(y.double(), y64, atol=1e-4, rtol=1e-4)


def test_rollout_errors():
    dmp = DMP(2, 5)
    with pytest.raises(ShapeError, match="y0"):
        dmp.rollout(torch.zeros(3))
    with pytest.raises(ShapeError, match="weights"):
        dmp.rollout(torch.zeros(2), None, torch.zeros(2, 4))
    with pytest.raises(ShapeError, match="broadcast"):
        dmp.rollout(torch.zeros(3, 2), None, torch.zeros(4, 2, 5))
    with pytest.raises(ConfigError, match="tau"):
        dmp.rollout(torch.zeros(2), tau=-1.0)
    with pytest.raises(ConfigError, match="n_weights_per_dim"):
        DMP(2, 1)
    with pytest.raises(ConfigError, match="dt"):
        DMP(2, 5, dt=0.0)


# ---------------------------------------------------------------- parameter layout
def test_throwing_layout_is_41_dimensional():
    dmp = DMP(4, 10, execution_time=2.0)
    layout = DMPParameters(dmp, free=("weights", "release_time"), extras={"release_time": 1})
    assert layout.omega_dim == 41
    names = layout.names
    assert len(names) == 41 and names[0] == "weights[0,0]" and names[11] == "weights[1,1]"
    assert names[-1] == "release_time[0]"
    omega = torch.randn(5, 41, dtype=torch.float64)
    p = layout.from_omega(omega)
    assert p["weights"].shape == (5, 4, 10) and p["release_time"].shape == (5, 1)
    torch.testing.assert_close(p["weights"][2, 1, 3], omega[2, 13])
    assert p["goal"].shape == (5, 4) and bool((p["goal"] == 0).all())
    assert p["tau"].shape == (5,) and bool((p["tau"] == 2.0).all())


def test_omega_round_trip_and_defaults():
    dmp = DMP(2, 3, execution_time=1.5)
    layout = DMPParameters(
        dmp,
        free=("goal", "tau", "goal_vel"),
        defaults={"weights": torch.arange(6.0).reshape(2, 3), "goal": [0.1, 0.2]},
    )
    assert layout.omega_dim == 5
    assert layout.names == ["goal[0]", "goal[1]", "tau", "goal_vel[0]", "goal_vel[1]"]
    omega = torch.randn(3, 4, 5, dtype=torch.float64)
    p = layout.from_omega(omega)
    torch.testing.assert_close(layout.to_omega(p), omega)
    torch.testing.assert_close(p["weights"][1, 2], torch.arange(6.0).reshape(2, 3).double())
    torch.testing.assert_close(
        layout.default_omega(), torch.tensor([0.1, 0.2, 1.5, 0.0, 0.0], dtype=torch.float64)
    )
    assert layout.slices["tau"] == slice(2, 3)


def test_layout_rollout_equals_direct_rollout():
    dmp = DMP(2, 4, execution_time=1.0, run_time=1.2)
    layout = DMPParameters(dmp, free=("weights", "goal", "goal_vel", "tau"))
    omega = torch.cat(
        [100 * torch.randn(6, 8), torch.randn(6, 4), 0.8 + 0.4 * torch.rand(6, 1)], -1
    ).double()
    y0 = torch.randn(2, dtype=torch.float64)
    y, _, _ = layout.rollout(omega, y0)
    p = layout.from_omega(omega)
    y2, _, _ = dmp.rollout(y0, None, p["weights"], p["goal"], p["goal_vel"], p["tau"])
    torch.testing.assert_close(y, y2)


def test_layout_errors():
    dmp = DMP(2, 3)
    with pytest.raises(ConfigError, match="speed"):
        DMPParameters(dmp, free=("speed",))
    with pytest.raises(ConfigError, match="twice"):
        DMPParameters(dmp, free=("goal", "goal"))
    with pytest.raises(ConfigError, match="clashes"):
        DMPParameters(dmp, extras={"tau": 1})
    with pytest.raises(ConfigError, match="goal"):
        DMPParameters(dmp, defaults={"goal": [1.0, 2.0, 3.0]})
    layout = DMPParameters(dmp, free=("weights",))
    with pytest.raises(ShapeError, match="omega"):
        layout.from_omega(torch.zeros(4, 5))
    with pytest.raises(ConfigError, match="weights"):
        layout.to_omega({"goal": torch.zeros(2)})
    with pytest.raises(ShapeError, match="weights"):
        layout.to_omega({"weights": torch.zeros(3, 3)})


def test_from_omega_of_an_unbatched_omega_with_a_scalar_tau():
    """An omega of shape (W,) (no batch) with tau, a scalar part, as the hockey task has."""
    dmp = DMP(2, 3, execution_time=1.0, dt=0.01)
    layout = DMPParameters(dmp, free=("goal", "goal_vel", "tau"))
    omega = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.9], dtype=torch.float64)
    parts = layout.from_omega(omega)
    assert parts["tau"].shape == () and float(parts["tau"]) == 0.9
    torch.testing.assert_close(parts["goal"], omega[:2])
    torch.testing.assert_close(layout.from_omega(omega[None])["goal_vel"][0], omega[2:4])
