import math

import torch

from gpreps.tasks.base import before_landing, min_distance_to_path
from gpreps.tasks.cannon import CannonTask


def test_min_distance_matches_dense_sampling():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(7, 6, 2, generator=g, dtype=torch.float64).cumsum(-2)
    target = torch.randn(7, 2, generator=g, dtype=torch.float64)
    s = torch.linspace(0, 1, 2001, dtype=torch.float64)[:, None]
    dense = (pts[:, :-1, None] + s * (pts[:, 1:, None] - pts[:, :-1, None])).reshape(7, -1, 2)
    ref = (dense - target[:, None]).norm(dim=-1).min(-1).values
    torch.testing.assert_close(min_distance_to_path(pts, target), ref, atol=1e-3, rtol=0)


def test_before_landing_includes_crossing_segment():
    h = torch.tensor([0.0, 1.0, 0.5, -0.2, -1.0, 0.3])
    assert before_landing(h).tolist() == [True, True, True, False, False]
    below = torch.tensor([-0.01, 0.5, -0.2])  # released just below the ground
    assert before_landing(below).tolist() == [True, True]


def test_noise_free_aimed_shot_hits_target_closed_form():
    task = CannonTask(angle_noise=0.0, speed_noise=0.0)
    contexts = torch.tensor([[4.0, 0.5], [7.0, 1.5], [5.0, 0.0]], dtype=torch.float64)
    speed = 10.0
    angles = [CannonTask.aim(float(d), float(h), speed) for d, h in contexts]
    omegas = torch.tensor([[a, speed] for a in angles], dtype=torch.float64)
    out = task.simulate(contexts, omegas)
    err = task.error(out, contexts)
    # The path is a polyline through samples dt apart: the chord sags at most g dt^2 / 8 = 3.1 mm.
    assert float(err.max()) < 9.81 * task.dt**2 / 8 + 1e-6
    reward = task.reward(out, contexts)
    torch.testing.assert_close(reward, -err - 0.002 * speed**2)


def test_initial_policy_lands_about_3_4_m():
    task = CannonTask(angle_noise=0.0, speed_noise=0.0)
    omega = torch.tensor([task.initial_mean], dtype=torch.float64)
    ball = task.simulate(torch.tensor([[5.0, 0.0]], dtype=torch.float64), omega)["ball"][0]
    expected_range = 6.0**2 * math.sin(1.2) / 9.81
    landed = ball[:, 1] < 0
    first = int(torch.nonzero(landed)[0])
    assert ball[first - 1, 0] < expected_range <= ball[first, 0] + 1e-9


def test_reward_broadcasts_over_leading_dims():
    task = CannonTask()
    g = torch.Generator().manual_seed(1)
    contexts = task.sample_contexts(12, g).reshape(3, 4, 2)
    omegas = torch.tensor([0.7, 8.0], dtype=torch.float64).expand(3, 4, 2)
    out = task.simulate(contexts.reshape(-1, 2), omegas.reshape(-1, 2), g)
    out = {k: v.reshape(3, 4, *v.shape[1:]) for k, v in out.items()}
    assert task.reward(out, contexts).shape == (3, 4)


def test_eval_grid_spans_box():
    c = CannonTask().eval_contexts()
    assert c.shape == (25, 2)
    assert c[:, 0].min() == 3.0 and c[:, 0].max() == 8.0 and c[:, 1].max() == 2.0


def test_cannon_passes_the_task_contract():
    from gpreps.testing import check_task

    check_task(CannonTask())
