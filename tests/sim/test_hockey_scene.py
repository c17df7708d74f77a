"""The robot-hockey scene (gpreps/sim/hockey_scene.py) in PyBullet: the racket on the flange, the
reset, determinism, flat pucks, the friction law, joint-limit clipping, a missing URDF, memory."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from gpreps.errors import ConfigError  # noqa: E402
from gpreps.sim.hockey_scene import HockeyScene  # noqa: E402
from gpreps.tasks.hockey import HockeyTask, hermite_upsample  # noqa: E402

pytestmark = pytest.mark.pybullet
torch.set_num_threads(1)

FIELDS = ("shooter", "target", "q", "qd", "racket", "contact")


@pytest.fixture(scope="module")
def task():
    t = HockeyTask()
    yield t
    t.scene.close()


def fine(task, omega):
    """The desired joint positions of ``omega`` at the scene's time steps."""
    y, yd, _ = task.desired(omega)
    return hermite_upsample(y, yd, task.control_dt, task.substeps).numpy()


def run(task, omega, target=(2.0, 1.0), **kw):
    return task.scene.run(target, fine(task, omega), task.steps * task.substeps, **kw)


def same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in FIELDS) and (
        a.clipped,
        a.tilt,
    ) == (b.clipped, b.tilt)


def set_joints(scene, q):
    p = scene._p
    for j, v in zip(scene.joints, q):
        p.resetJointState(scene.robot, j, float(v), 0.0, physicsClientId=scene._cid)


def test_racket_is_rigidly_fixed_to_the_flange(task):
    """The blade centre is racket_offset along the flange axis with the flange's rotation, in
    any pose, and agrees with pytorch-kinematics' forward kinematics of the same URDF."""
    scene = task.scene
    scene.connect()
    g = torch.Generator().manual_seed(0)
    lo, hi = task.joint_lower, task.joint_upper
    for _ in range(5):
        q = lo + (hi - lo) * torch.rand(7, generator=g, dtype=torch.float64)
        set_joints(scene, q.tolist())
        fpos, frot = scene.flange_pose()
        rpos, rrot = scene.racket_pose()
        np.testing.assert_allclose(rrot, frot, atol=1e-6)
        np.testing.assert_allclose(rpos, fpos + scene.racket_offset * frot[:, 2], atol=1e-6)
        fk = task.forward_kinematics(q).numpy()
        np.testing.assert_allclose(rpos, fk[:3, 3], atol=1e-6)
        np.testing.assert_allclose(rrot, fk[:3, :3], atol=1e-6)


def test_recorded_racket_follows_the_recorded_joints(task):
    """During a shot the recorded blade centre is the forward kinematics of the recorded joint
    positions (the racket moves with the flange), and the arm tracks the DMP."""
    omega = task.initial_omega()
    res = run(task, omega)
    fk = task.forward_kinematics(torch.as_tensor(res.q)).numpy()
    np.testing.assert_allclose(res.racket[:, :3], fk[:, :3, 3], atol=1e-6)
    y = task.desired(omega)[0].numpy()
    assert np.abs(res.q - y).max() < 2e-3  # rad
    assert not res.clipped


def test_reset_restores_the_start_and_is_deterministic(task):
    """Every episode starts from the saved state (robot at q_start, shooter at its start, the
    target where asked) and the same inputs give the same outcome, bit for bit, whatever ran
    in between (other shots, a shot beyond the joint limits, a moving target)."""
    g = torch.Generator().manual_seed(1)
    ctx = torch.tensor([[2.1, 1.1, 0.5]], dtype=torch.float64)
    omegas = task.initial_policy().sample(ctx.expand(3, 3), g)
    first = run(task, omegas[0], (2.1, 1.1))
    np.testing.assert_allclose(first.q[0], task.q_start.numpy(), atol=1e-5)  # settled
    np.testing.assert_allclose(first.shooter[0], [*task.shooter_start, 0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(first.target[0], [2.1, 1.1, 0.0, 0.0], atol=1e-12)
    wild = omegas[1].clone()
    wild[:7] += 3.0
    run(task, wild, (1.6, 0.6))
    run(task, omegas[2], (2.4, 1.4), target_velocity=(0.5, -0.3))
    again = run(task, omegas[0], (2.1, 1.1))
    assert same(first, again) and first.blade_low == again.blade_low
    other = HockeyTask().scene  # a fresh scene (other client ids)
    fresh = other.run((2.1, 1.1), fine(task, omegas[0]), task.steps * task.substeps)
    other.close()
    assert same(first, fresh)


def test_pucks_stay_flat_and_the_shot_goes_straight(task):
    """The demonstrated shot: the shooter leaves flat and slides on a straight line towards the
    aim, the target is struck, neither tilts."""
    res = run(task, task.initial_omega())
    assert res.tilt < 0.01
    assert res.blade_low == pytest.approx(task.demo["height"] - 0.03, abs=2e-3)
    k = int(np.argmax(res.contact[:, 1]))  # the pucks meet
    assert res.contact[:, 1].any() and res.contact[:, 0].any()
    after = res.contact[:, 0].nonzero()[0][-1] + 3
    path = res.shooter[after:k, :2]
    d = path - path[0]
    direction = d[-1] / np.linalg.norm(d[-1])
    off_line = np.abs(d[:, 0] * direction[1] - d[:, 1] * direction[0])
    assert off_line.max() < 1e-4  # m: straight
    aim = task.aim_direction().numpy()
    assert math.degrees(math.acos(float(direction @ aim))) < 1.0


def test_free_sliding_is_coulomb_friction(task):
    """A target puck started at 1.25 m/s stops after v^2 / (2 mu g) - v dt / 2 = 0.7932 m (the
    semi-implicit Euler step moves after braking, hence - v dt / 2) in v / (mu g) = 1.27 s, on
    a straight line (hand-computed from mu = 0.1, g = 9.81, dt = 5 ms); the arm holds still."""
    scene = task.scene
    hold = np.repeat(task.q_start.numpy()[None], task.substeps * 10 + 1, 0)
    v = np.array([1.0, 0.75])
    res = scene.run((2.0, 1.0), hold, task.steps * task.substeps, target_velocity=v)
    mu_g = scene.puck_friction * scene.gravity
    travel = res.target[-1, :2] - res.target[0, :2]
    assert abs(np.linalg.norm(travel) - 0.7932) < 1.5e-3
    np.testing.assert_allclose(travel / np.linalg.norm(travel), v / 1.25, atol=1e-6)
    speed = np.linalg.norm(res.target[:, 2:], axis=1)
    t = np.arange(len(speed)) * task.control_dt
    expected = np.clip(np.linalg.norm(v) - mu_g * t, 0.0, None)
    np.testing.assert_allclose(speed, expected, atol=0.01)
    np.testing.assert_allclose(res.shooter[-1], res.shooter[0], atol=1e-9)  # untouched


def test_sub_step_phase_of_a_collision_hardly_matters(task):
    """Moving the target by a fraction of a time step's travel changes its travel smoothly
    (PyBullet's default penetration push-out made it jump by up to 40%)."""
    omega = task.initial_omega()
    u = task.aim_direction().numpy()
    travels = []
    for d in np.linspace(0.0, 0.012, 5):  # the shooter moves ~1 cm per time step
        res = run(task, omega, (2.0 + d * u[0], 1.0 + d * u[1]))
        travels.append(np.linalg.norm(res.target[-1, :2] - res.target[0, :2]))
    assert min(travels) > 0.3
    assert max(travels) - min(travels) < 0.05


def test_trajectory_beyond_the_joint_limits_is_clipped_and_flagged(task):
    scene = task.scene
    wild = task.initial_omega().clone()
    wild[:7] += torch.tensor([3.0, -3.0, 3.0, 3.0, -3.0, 3.0, 3.0], dtype=torch.float64)
    res = run(task, wild)
    assert res.clipped
    lo, hi = task.joint_lower.numpy(), task.joint_upper.numpy()
    assert (res.q >= lo - 0.05).all() and (res.q <= hi + 0.05).all()
    assert np.isfinite(res.shooter).all() and np.isfinite(res.target).all()
    q, v, clipped = scene.clip(fine(task, wild))
    assert clipped and (q >= scene.lower).all() and (q <= scene.upper).all()
    assert (np.abs(v) <= scene.max_velocity).all()
    assert not scene.clip(fine(task, task.initial_omega()))[2]


def test_missing_urdf_is_a_one_line_config_error(tmp_path):
    missing = tmp_path / "no_robot" / "model.urdf"
    with pytest.raises(ConfigError) as e:
        HockeyScene(robot_urdf=str(missing))
    assert str(missing) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="kuka_iiwa/nothing.urdf"):
        HockeyScene(robot_urdf="kuka_iiwa/nothing.urdf")


def test_bad_scene_constants_are_config_errors():
    with pytest.raises(ConfigError, match="puck_radius"):
        HockeyScene(puck_radius=-0.04)
    with pytest.raises(ConfigError, match="flange_link"):
        HockeyScene(flange_link="no_such_link")
    with pytest.raises(ConfigError, match="racket_size"):
        HockeyScene(racket_size=[0.02, 0.16])


def _rss_mib() -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc (Linux)")
def test_memory_does_not_grow_over_1000_episodes(task):
    """1000 episodes (sampled shots, contexts across the box) on one scene: the resident memory
    after them exceeds the one after the first 50 by less than 20 MiB."""
    g = torch.Generator().manual_seed(7)
    ctx = task.sample_contexts(1000, g)
    omegas = task.initial_policy().sample(ctx, g)
    rss = []
    for k in range(1000):
        task.execute(ctx[k], omegas[k])
        if k in (49, 999):
            rss.append(_rss_mib())
    growth = rss[1] - rss[0]
    print(f"RSS after 50 episodes {rss[0]:.1f} MiB, after 1000 {rss[1]:.1f} MiB: +{growth:.2f}")
    assert growth < 20.0


def test_importing_pybullet_prints_nothing():
    """pybullet's C code prints its build time on import to fd 2: import_pybullet keeps it out
    of the user's output; a Python error afterwards still reaches stderr."""
    import subprocess
    import sys

    code = (
        "from gpreps.sim.hockey_scene import import_pybullet\n"
        "import_pybullet()\n"
        "import sys; print('after', file=sys.stderr)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "" and out.stderr == "after\n", (out.stdout, out.stderr)
