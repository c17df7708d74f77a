"""Tests of gpreps.policies.controllers.PDController (alone and closing the loop on the chain)."""

from __future__ import annotations

import pytest
import torch

from gpreps.errors import ConfigError, ShapeError
from gpreps.policies.controllers import PDController
from gpreps.policies.dmp import DMP
from gpreps.sim.planar_chain import PlanarChain


def _ctrl(**kw) -> PDController:
    args = {"kp": [10.0, 20.0, 30.0], "kd": [1.0, 2.0, 3.0], "torque_limit": [5.0, 50.0, 500.0]}
    args.update(kw)
    return PDController(**args)


def test_pd_law_and_clamping():
    c = _ctrl()
    q = torch.zeros(3, dtype=torch.float64)
    q_des = torch.tensor([1.0, -1.0, 0.5], dtype=torch.float64)
    qd = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    qd_des = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    u = c(q, qd, q_des, qd_des)
    # raw: [10, -20 - 2, 15 + 6] = [10, -22, 21], clamped by [5, 50, 500]
    torch.testing.assert_close(u, torch.tensor([5.0, -22.0, 21.0], dtype=torch.float64))
    u = c(q, qd, -100 * q_des, qd_des)
    torch.testing.assert_close(u.abs().max(dim=-1).values, torch.tensor(500.0).double())
    assert bool((u.abs() <= torch.tensor([5.0, 50.0, 500.0]).double()).all())


def test_zero_error_gives_zero_torque_and_feedforward_is_added():
    c = _ctrl()
    q = torch.randn(4, 3, dtype=torch.float64)
    qd = torch.randn(4, 3, dtype=torch.float64)
    assert bool((c(q, qd, q, qd) == 0).all())
    ff = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64).expand(4, 3)
    torch.testing.assert_close(c(q, qd, q, qd, feedforward=ff), ff)
    torch.testing.assert_close(
        c(q, qd, q, qd, feedforward=10 * ff)[..., 0], 5.0 * torch.ones(4).double()
    )


def test_batched_shapes_dtype_and_loop():
    c = _ctrl()
    shape = (2, 5)
    q, qd, qdes, qddes = (torch.randn(*shape, 3) for _ in range(4))
    u = c(q, qd, qdes, qddes)
    assert u.shape == (*shape, 3) and u.dtype == torch.float32
    for i in range(2):
        for j in range(5):
            torch.testing.assert_close(u[i, j], c(q[i, j], qd[i, j], qdes[i, j], qddes[i, j]))
    # a desired state shared by the batch broadcasts
    assert c(q, qd, qdes[0, 0], None).shape == (*shape, 3)


def test_errors():
    with pytest.raises(ConfigError, match="lengths"):
        PDController([1.0, 2.0], [1.0, 2.0, 3.0], [1.0, 1.0])
    with pytest.raises(ConfigError, match="torque_limit"):
        PDController([1.0], [1.0], [0.0])
    with pytest.raises(ConfigError, match="kp"):
        PDController([-1.0], [1.0], [1.0])
    with pytest.raises(ShapeError, match="q_des"):
        _ctrl()(torch.zeros(3), torch.zeros(3), torch.zeros(4))


def test_pd_with_gravity_compensation_tracks_slow_dmp_trajectory():
    """The throwing robot follows a slow DMP (2 s, upright -> a bent pose, excursion 0.6 rad)
    with the task's control period 0.01 s (zero-order hold), one batch of three variants:
    PD + gravity compensation (observed max error 0.044 rad), PD alone (0.22 rad: it sags),
    PD + inverse dynamics of the desired motion as feed-forward (0.012 rad).

    The gains are low because at 100 Hz a diagonal PD cannot be stiff on this strongly coupled
    chain: the effective joint inertias 1 / (M^-1)_ii at upright are only [2.75, 0.47, 0.59,
    0.80] kg m^2 (the diagonal of M is [127, 65, 29, 2.8]), so larger kd make the sampled loop
    unstable."""
    chain = PlanarChain([0.5, 0.5, 1.0, 1.0], [17.5, 17.5, 26.5, 8.5])
    ctrl = PDController(
        kp=[1000.0, 400.0, 300.0, 150.0],
        kd=[100.0, 25.0, 25.0, 20.0],
        torque_limit=[2000.0, 2000.0, 1000.0, 500.0],
    )
    dt = 0.01
    dmp = DMP(4, 10, execution_time=2.0, dt=dt)
    goal = torch.tensor([0.1, -0.2, 0.3, 0.6], dtype=torch.float64)
    q_des, qd_des, qdd_des = dmp.rollout(torch.zeros(4, dtype=torch.float64), None, None, goal)
    gravity, inverse = torch.tensor([[1.0], [0.0], [0.0]]), torch.tensor([[0.0], [0.0], [1.0]])
    q = torch.zeros(3, 4, dtype=torch.float64)
    qd = torch.zeros(3, 4, dtype=torch.float64)
    err = torch.zeros(3, dtype=torch.float64)
    for t in range(dmp.n_steps):
        ff = gravity * chain.gravity_torques(q) + inverse * chain.inverse_dynamics(
            q_des[t], qd_des[t], qdd_des[t]
        )
        u = ctrl(q, qd, q_des[t], qd_des[t], feedforward=ff)
        q, qd = chain.step(q, qd, u, dt, substeps=1)
        err = torch.maximum(err, (q - q_des[t + 1]).abs().max(-1).values)
    with_gravity, pd_only, with_inverse_dynamics = err.tolist()
    assert with_gravity < 0.06, err
    assert pd_only > 3 * with_gravity, err
    assert with_inverse_dynamics < 0.02, err
