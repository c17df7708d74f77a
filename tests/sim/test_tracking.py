"""The tracked observation (gpreps/sim/tracking.py): the filter against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("scipy")

from gpreps.sim.tracking import butterworth, camera_times, observe, track  # noqa: E402

DT, T = 0.01, 400


def decelerating(v0=2.0, a=0.98, angle=0.6):
    """A puck sliding from (0.5, -0.4) at v0 m/s, decelerating by a m/s^2 until it rests."""
    t = torch.arange(T + 1, dtype=torch.float64) * DT
    te = v0 / a
    tt = t.clamp(max=te)
    s = v0 * tt - 0.5 * a * tt**2
    v = (v0 - a * tt) * (t < te)
    u = torch.tensor([np.cos(angle), np.sin(angle)], dtype=torch.float64)
    return torch.cat([torch.tensor([0.5, -0.4]) + s[:, None] * u, v[:, None] * u], -1)


def test_a_noise_free_decelerating_puck_is_recovered():
    traj = decelerating()
    out = track(traj, DT, rate=30.0, noise=0.0, cutoff=5.0, order=2)
    assert out.shape == traj.shape
    assert float((out[:, :2] - traj[:, :2]).norm(dim=-1).max()) < 2e-3  # m
    inner = slice(20, 180)  # away from the ends and the stop (the filter's transients)
    assert float((out[inner, 2:] - traj[inner, 2:]).norm(dim=-1).max()) < 0.02  # m/s


def test_noise_is_smoothed_and_seeded():
    traj = decelerating()
    a = track(traj, DT, noise=0.005, generator=torch.Generator().manual_seed(3))
    b = track(traj, DT, noise=0.005, generator=torch.Generator().manual_seed(3))
    c = track(traj, DT, noise=0.005, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b)
    assert not torch.equal(a, c)
    tc, raw = observe(traj, DT, 30.0, 0.005, torch.Generator().manual_seed(3))
    assert len(tc) == 121 and raw.shape == (121, 2)
    raw_err = np.linalg.norm(raw - traj[::1][np.round(tc / DT).astype(int), :2].numpy(), axis=-1)
    err = (a[:, :2] - traj[:, :2]).norm(dim=-1)
    assert float(err.mean()) < 0.7 * float(raw_err.mean())  # the filter removes noise
    assert float((a[20:180, 2:] - traj[20:180, 2:]).norm(dim=-1).mean()) < 0.1  # m/s


@pytest.mark.parametrize("order", [1, 2, 4])
def test_butterworth_is_minus_3_db_at_the_cutoff(order):
    from scipy.signal import freqz

    b, a = butterworth(30.0, 5.0, order)
    _, h = freqz(b, a, worN=[5.0], fs=30.0)
    assert 20 * np.log10(abs(h[0])) == pytest.approx(-3.0103, abs=0.01)
    _, h0 = freqz(b, a, worN=[0.0], fs=30.0)
    assert abs(h0[0]) == pytest.approx(1.0)


def test_camera_times_and_bad_cutoff():
    assert camera_times(400, 0.01, 30.0)[-1] == pytest.approx(4.0)
    with pytest.raises(ValueError, match="Nyquist"):
        butterworth(30.0, 15.0, 2)
