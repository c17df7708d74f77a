"""The robot-hockey task (gpreps/tasks/hockey/): the contract, bad input, the scene as a
sub-config (and an old run's flat config), the demonstration and the initial policy, and the
reward, error and hit on hand-made outcomes."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import pytest
import torch

pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from gpreps.errors import ConfigError, NonFiniteError, ShapeError  # noqa: E402
from gpreps.sim.hockey_scene import HockeyScene  # noqa: E402
from gpreps.tasks.hockey import HockeyTask, hermite_upsample, quintic_profile  # noqa: E402
from gpreps.testing import check_task  # noqa: E402
from tests.helpers import compose_config, rollouts  # noqa: E402

pytestmark = pytest.mark.pybullet
torch.set_num_threads(1)
YAML = Path(__file__).resolve().parents[2] / "conf" / "task" / "hockey.yaml"
MODEL_YAML = Path(__file__).resolve().parents[2] / "conf" / "model" / "hockey.yaml"
#: the task node of a run's .hydra/config.yaml from before the scene: node
OLD_RUN_CONFIG = (
    Path(__file__).resolve().parents[1] / "data" / "hockey_run_config_before_scene_node.yaml"
)


def gp_graph(iterations: int | None = None):
    """conf/model/hockey.yaml's graph; ``iterations``: each node's GP fits with so many Adam
    steps instead of the YAML's."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(MODEL_YAML)
    if iterations is not None:
        for node in cfg.nodes.values():
            node.gp.iterations = iterations
    return instantiate(cfg)


@pytest.fixture(scope="module")
def episodes(task):
    """15 episodes of the initial policy (contexts uniform in the box)."""
    return rollouts(task, 15, simulator_noise=False)


@pytest.fixture(scope="module")
def task():
    t = HockeyTask()
    yield t
    t.scene.close()


def C(*rows):
    return torch.tensor(rows, dtype=torch.float64)


# -- the contract and bad input ---------------------------------------------------------------
def test_task_contract(task):
    check_task(task, batch=2, replay=False)  # the rollout's strike ramp and contact are its own


def test_task_contract_with_the_gp_graph(task):
    # the contract is the graph's shapes and data, not the fit's quality: 10 Adam steps a fit
    check_task(task, batch=2, graph=gp_graph(iterations=10), replay=False)


def test_yaml_holds_every_constant_with_the_code_defaults():
    """The task's arguments at the top level, the scene's in its scene: node (all but q_start,
    which the task sets), each with the code's default."""
    yaml = pytest.importorskip("yaml")
    cfg = yaml.safe_load(YAML.read_text())
    assert cfg.pop("_target_") == "gpreps.tasks.hockey.HockeyTask"
    scene = cfg.pop("scene")
    assert scene.pop("_target_") == "gpreps.sim.hockey_scene.HockeyScene"

    def plain(v):  # tuples (nested too) as the YAML's lists
        return [plain(x) for x in v] if isinstance(v, tuple) else v

    for cls, node, not_there in (
        (HockeyTask, cfg, {"scene", "flat_scene"}),
        (HockeyScene, scene, {"q_start"}),
    ):
        params = dict(inspect.signature(cls.__init__).parameters)
        params.pop("self")
        assert set(node) == set(params) - not_there, cls
        for name, value in node.items():
            assert plain(params[name].default) == value, (cls, name)


def test_an_old_run_config_with_the_scene_at_the_task_level_builds_the_same_task(task, tmp_path):
    """A run directory made before the scene: node (its .hydra/config.yaml has the scene's
    constants, control_dt and substeps at the task level) still loads for gpreps-eval: the
    constants are read as the scene's, with a FutureWarning saying where they go now."""
    from gpreps.config import load_run_task

    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(OLD_RUN_CONFIG.read_text())
    with pytest.warns(FutureWarning, match="deprecated: give them under scene:"):
        old = load_run_task(tmp_path)
    try:
        names = set(inspect.signature(HockeyScene.__init__).parameters) - {"self", "robot_urdf"}
        for name in [*sorted(names), "urdf_path", "urdf_text"]:
            assert getattr(old.scene, name) == getattr(task.scene, name), name
        assert (old.control_dt, old.substeps, old.steps) == (
            task.control_dt,
            task.substeps,
            task.steps,
        )
        torch.testing.assert_close(old.demo_q, task.demo_q, rtol=0, atol=0)
        torch.testing.assert_close(old.initial_omega(), task.initial_omega(), rtol=0, atol=0)
        c = C([2.0, 1.0, 0.5])
        w = task.initial_omega()[None]
        torch.testing.assert_close(old.simulate(c, w), task.simulate(c, w), rtol=0, atol=0)
    finally:
        old.scene.close()


def test_an_old_run_resumes_with_todays_config_and_other_settings_are_still_refused(tmp_path):
    """The resume guard reads an old run's flat scene constants as today's scene: node
    (HockeyTask.upgrade_saved_config): a run started before it resumes with today's
    conf/task/hockey.yaml, and a scene constant that differs is still refused, by its new key."""
    from omegaconf import OmegaConf

    from gpreps.config import guard_resume, run_config_path
    from tests.helpers import compose_config

    overrides = ["task=hockey", "algorithm=gpreps", "logger=none"]
    new = compose_config(overrides)
    old = OmegaConf.to_container(new, resolve=True)
    old["task"] = OmegaConf.to_container(OmegaConf.load(OLD_RUN_CONFIG).task)
    assert "scene" not in old["task"] and old["task"]["substeps"] == 2
    run_config_path(tmp_path).parent.mkdir(parents=True)
    run_config_path(tmp_path).write_text(OmegaConf.to_yaml(old))
    assert guard_resume(new, tmp_path) == {}
    other = compose_config([*overrides, "task.scene.puck_mass=0.2"])
    with pytest.raises(ConfigError, match=r"task\.scene\.puck_mass \(0\.17 -> 0\.2\)"):
        guard_resume(other, tmp_path)
    finer = compose_config([*overrides, "task.scene.record_every=4"])
    with pytest.raises(ConfigError, match=r"task\.scene\.record_every \(2 -> 4\)"):
        guard_resume(finer, tmp_path)
    floor = compose_config([*overrides, "task.floor_weight=10.0"])  # it ran without the term
    with pytest.raises(ConfigError, match=r"task\.floor_weight \(0\.0 -> 10\.0\)"):
        guard_resume(floor, tmp_path)


def test_the_scene_node_and_flat_scene_constants_are_refused_together_or_unknown():
    with pytest.raises(ConfigError, match=r"both given; give them under scene: only"):
        HockeyTask(scene=HockeyScene(), puck_radius=0.05)
    with pytest.raises(ConfigError, match=r"no arguments \['demo_sped'\]"):
        HockeyTask(demo_sped=1.0)
    with pytest.raises(ConfigError, match="scene must be a HockeyScene, not a dict"):
        HockeyTask(scene={"puck_radius": 0.05})
    with pytest.warns(FutureWarning), pytest.raises(ConfigError, match="substeps=0 must be >= 1"):
        HockeyTask(substeps=0)


def test_context_outside_the_box_is_refused_before_anything_runs(task):
    omega = task.initial_omega()[None]
    with pytest.raises(ConfigError, match=r"target_x=2\.6.*\[1\.5, 2\.5\]"):
        task.simulate(C([2.6, 1.0, 0.5]), omega)
    with pytest.raises(ConfigError, match=r"distance=-0\.1"):
        task.execute(C([2.0, 1.0, -0.1])[0], omega[0])
    with pytest.raises(ConfigError, match="target_y=nan"):
        task.simulate(C([2.0, float("nan"), 0.5]), omega)
    with pytest.raises(ShapeError, match="expected"):
        task.simulate(C([2.0, 1.0]), omega)
    with pytest.raises(NonFiniteError, match=r"omegas\[0\]"):
        task.simulate(C([2.0, 1.0, 0.5]), torch.full_like(omega, float("nan")))


def test_missing_urdf_is_a_one_line_config_error_naming_the_file(tmp_path):
    from gpreps.config import build_component

    missing = tmp_path / "model.urdf"
    cfg = compose_config(["task=hockey", f"task.scene.robot_urdf={missing}"])
    with pytest.raises(ConfigError) as e:
        build_component(cfg.task, "task")
    assert str(e.value).startswith("task: robot_urdf:")
    assert str(missing) in str(e.value) and "\n" not in str(e.value)


def test_omega_beyond_the_limits_is_clipped_and_flagged_not_a_crash(task):
    base = task.initial_omega()
    far = base.clone()
    far[:7] += 4.0  # final positions beyond every joint limit
    fast = base.clone()
    fast[7:14] *= 20.0  # final velocities far beyond the velocity limits
    slow, negative = base.clone(), base.clone()
    slow[14], negative[14] = 5.0, -1.0  # tau outside tau_range, even negative
    omegas = torch.stack([base, far, fast, slow, negative])
    ctx = C([2.0, 1.0, 0.5]).expand(5, 3)
    out = task.simulate(ctx, omegas)
    assert out["clipped"].tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    assert task.flags(out, ctx)["clipped"].tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    assert all(bool(torch.isfinite(v).all()) for v in out.values())
    assert torch.isfinite(task.reward(out, ctx)).all()


# -- the demonstration and the initial policy ---------------------------------------------------
def test_demonstration_follows_the_racket_path_and_the_dmp_reproduces_it(task):
    pos, vel, rot = task.racket_path()
    demo = task.demo_q
    fk = task.forward_kinematics(demo)
    assert (fk[:, :3, 3] - pos).norm(dim=-1).max() < 1e-3
    assert (fk[:, :3, :3] - rot).abs().max() < 1e-3
    # the path: at rest at the start, at demo_speed along the aim at the end
    u = task.aim_direction()
    torch.testing.assert_close(vel[0], torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(vel[-1, :2], task.demo["speed"] * u)
    # the initial omega's DMP reproduces the demonstration
    y, yd, _ = task.desired(task.initial_omega())
    assert (y[: demo.shape[0]] - demo).abs().max() < 0.01  # rad
    racket = task.forward_kinematics(y[: demo.shape[0]])[:, :3, 3]
    assert (racket - pos).norm(dim=-1).max() < 5e-3  # m
    assert task.initial_omega()[14] == pytest.approx(task.demo["duration"])


def test_the_demonstrations_ik_is_solved_once_per_robot_path_and_settings(task, monkeypatch):
    """A second task with the same robot, path and IK settings reuses the first one's solution
    (a copy: changing it changes nothing cached); another demo_speed, another racket or
    another ik_iterations is solved anew."""
    from gpreps.tasks.hockey import demo

    solves = []
    real = demo.Demonstration._solve

    def counting(self, pos, rot):
        solves.append(float(self.spec["speed"]))
        return real(self, pos, rot)

    monkeypatch.setattr(demo.Demonstration, "_solve", counting)
    same = HockeyTask()
    try:
        assert solves == []
        torch.testing.assert_close(same.demo_q, task.demo_q, rtol=0, atol=0)
        same.demo_q.add_(1.0)
        torch.testing.assert_close(HockeyTask().demo_q, task.demo_q, rtol=0, atol=0)
    finally:
        same.scene.close()
    for n, kwargs in enumerate(
        (
            {"demo_speed": 1.2},
            {"scene": HockeyScene(racket_size=(0.02, 0.2, 0.06))},
            {"ik_iterations": 150},
        ),
        start=1,
    ):
        other = HockeyTask(**kwargs)
        other.scene.close()
        assert len(solves) == n, kwargs  # solved anew, not the cached path of another robot
    assert solves == [1.2, 1.4, 1.4]


def test_initial_policy_mean_hits_the_target_near_the_centre(task):
    ctx = C([2.0, 1.0, 0.5], [2.05, 1.0, 0.2], [2.0, 1.05, 0.8], [1.95, 0.95, 0.0])
    omegas = task.initial_policy().mean(ctx)
    out = task.simulate(ctx, omegas)
    assert task.flags(out, ctx)["hit"].tolist() == [1.0, 1.0, 1.0, 1.0]
    assert (task.travel(out) > 0.3).all()
    assert out["tilt"].max() < 0.01


def test_initial_exploration_spreads_the_shots(task):
    """50 sampled omegas at the grid centre: the shots fan out over ~20 degrees, many hit, and
    the hits move the target over a good part of [0, 1] m; the blade stays between the floor and
    the puck's top and no trajectory leaves the joint limits."""
    g = torch.Generator().manual_seed(0)
    ctx = C([2.0, 1.0, 0.5]).expand(50, 3)
    omegas = task.initial_policy().sample(ctx, g)
    out = task.simulate(ctx, omegas)
    flags = task.flags(out, ctx)
    assert flags["clipped"].sum() == 0 and flags["floor"].sum() == 0
    assert float(out["blade_low"].min()) > 0.0  # the blade never goes through the floor
    hit = flags["hit"] > 0
    assert 0.15 <= float(hit.float().mean()) <= 0.8
    d = task.travel(out)[hit]
    assert float(d.min()) < 0.2 and float(d.max()) > 0.8
    state, idx = task.state_after_travel(out["shooter"], 0.2)
    moved = idx >= 0
    assert float(moved.float().mean()) > 0.9
    angle = torch.rad2deg(torch.atan2(state[moved, 3], state[moved, 2]))
    assert float(angle.quantile(0.9) - angle.quantile(0.1)) > 10.0
    bottom = out["racket"][..., 2] - task.scene.racket_size[2] / 2  # the blade's lower edge
    at_hit = bottom.gather(-1, task.first_contact(out, 0).clamp_min(0)[:, None])[:, 0]
    assert float(at_hit.max()) < 0.03  # below the puck's top
    assert out["tilt"].max() < 0.05


# -- scoring on hand-made outcomes ----------------------------------------------------------
def outcome(task, shooter, target):
    T = task.steps
    zeros = torch.zeros(())
    return {
        "shooter": shooter,
        "target": target,
        "contact": torch.zeros(T, 2, dtype=torch.float64),
        "clipped": zeros.double(),
    }


def passing_shot(task, offset: float, moved=(0.3, 0.4)):
    """The shooter slides along x at 1 m/s from (0, 0) (exact samples every control_dt); the
    target waits at (0.505, offset) and jumps by ``moved`` at the last sample."""
    T, dt = task.steps, task.control_dt
    t = torch.arange(T + 1, dtype=torch.float64) * dt
    shooter = torch.stack([t, 0 * t, torch.ones_like(t), 0 * t], -1)
    target = torch.tensor([0.505, offset, 0.0, 0.0], dtype=torch.float64).repeat(T + 1, 1)
    target[-1, :2] += torch.tensor(moved, dtype=torch.float64)
    return outcome(task, shooter, target)


def test_reward_error_and_hit_by_hand(task):
    # a miss: the closest approach (0.2 m) is half-way between two samples
    out = passing_shot(task, offset=0.2)
    ctx = C([2.0, 1.0, 0.8])[0]
    assert float(task.min_distance(out)) == pytest.approx(0.2, abs=1e-12)
    assert float(task.travel(out)) == pytest.approx(0.5, abs=1e-12)
    assert float(task.error(out, ctx)) == pytest.approx(0.3, abs=1e-12)
    assert float(task.reward(out, ctx)) == pytest.approx(-(0.2**2) - 0.3**2, abs=1e-12)
    assert float(task.flags(out, ctx)["hit"]) == 0.0
    assert float(task.flags(out, ctx)["floor"]) == 0.0  # no blade_low: a prediction
    out["blade_low"] = torch.tensor(-0.001, dtype=torch.float64)
    assert float(task.flags(out, ctx)["floor"]) == 1.0
    # a hit: the centres pass within 2 r (here straight through): the distance counts as 2 r
    out = passing_shot(task, offset=0.03, moved=(0.0, 0.25))
    ctx = C([2.0, 1.0, 0.25])[0]
    assert float(task.min_distance(out)) == pytest.approx(0.08, abs=1e-12)
    assert float(task.flags(out, ctx)["hit"]) == 1.0
    assert float(task.reward(out, ctx)) == pytest.approx(-(0.08**2), abs=1e-12)
    # a graze just outside 2 r + hit_tolerance is no hit
    out = passing_shot(task, offset=0.0815)
    assert float(task.flags(out, ctx)["hit"]) == 0.0
    out = passing_shot(task, offset=0.0805)
    assert float(task.flags(out, ctx)["hit"]) == 1.0


def test_scores_are_batched_over_any_leading_shape(task):
    outs = [passing_shot(task, o) for o in (0.2, 0.03, 0.1, 0.5)]
    batch = {k: torch.stack([o[k] for o in outs]) for k in outs[0]}
    ctx = C([2.0, 1.0, 0.8], [2.0, 1.0, 0.2], [1.6, 0.7, 0.0], [2.4, 1.4, 1.0])
    r = task.reward(batch, ctx)
    assert r.shape == (4,)
    for k, o in enumerate(outs):
        assert float(r[k]) == pytest.approx(float(task.reward(o, ctx[k])), abs=1e-12)
    r2 = task.reward(
        {k: v.reshape(2, 2, *v.shape[1:]) for k, v in batch.items()}, ctx.reshape(2, 2, 3)
    )
    torch.testing.assert_close(r2.reshape(4), r)


def test_first_contact_and_state_after_travel():
    T = 6
    contact = torch.zeros(2, T, 2, dtype=torch.float64)
    contact[0, 2, 0] = contact[0, 3, 0] = contact[0, 4, 1] = 1.0
    out = {"contact": contact}
    assert HockeyTask.first_contact(out, 0).tolist() == [2, -1]
    assert HockeyTask.first_contact(out, 1).tolist() == [4, -1]
    x = torch.tensor([0.0, 0.0, 0.1, 0.25, 0.4, 0.5, 0.5], dtype=torch.float64)
    puck = torch.stack([x, 0 * x, x, x], -1)  # (T+1, 4)
    state, idx = HockeyTask.state_after_travel(torch.stack([puck, 0 * puck]), 0.2)
    assert idx.tolist() == [3, -1]
    torch.testing.assert_close(state[0], puck[3])


def test_helpers():
    t = torch.linspace(0, 0.5, 51, dtype=torch.float64)
    s, sd = quintic_profile(t, 0.5, -0.3, 0.1, 1.5)
    assert float(s[0]) == pytest.approx(-0.3) and float(s[-1]) == pytest.approx(0.1)
    assert float(sd[0]) == pytest.approx(0.0) and float(sd[-1]) == pytest.approx(1.5)
    # a cubic is reproduced exactly by the Hermite upsampling
    dt = 0.01
    tc = torch.arange(11, dtype=torch.float64) * dt
    y = (tc**3 - tc)[:, None]
    yd = (3 * tc**2 - 1)[:, None]
    fine = hermite_upsample(y, yd, dt, 4)
    tf = torch.arange(41, dtype=torch.float64) * dt / 4
    torch.testing.assert_close(fine[:, 0], tf**3 - tf)
    assert math.isclose(float(fine[-1, 0]), float(y[-1, 0]))


# -- the forward models ---------------------------------------------------------------------
def test_node_data_against_the_recorded_states(task, episodes):
    ctx, omegas, out = episodes
    N, m = ctx.shape[0], task.forward_model.model_stride
    # strike: omega -> the recorded state at the first sample >= 20 cm from the start, its time
    X, Y = task.node_data("strike", ctx, omegas, out)
    assert X.shape[1] == 15 and Y.shape[1] == 5 and X.shape[0] == Y.shape[0] >= N - 2
    for x, y in zip(X, Y):
        k = int((omegas == x).all(-1).nonzero()[0])
        i = int(round(float(y[4]) / task.control_dt))
        torch.testing.assert_close(y[:4], out["shooter"][k, i])
        d = (out["shooter"][k, :, :2] - out["shooter"][k, 0, :2]).norm(dim=-1)
        assert d[i] >= 0.2 > float(d[:i].max())
    # slide: pairs m samples apart with no contact in between
    X, Y = task.node_data("slide", ctx, omegas, out)
    assert X.shape == Y.shape and X.shape[1] == 4 and X.shape[0] > 20 * N
    for puck in ("shooter", "target"):
        rec = out[puck]
        for x, y in zip(X[::97], Y[::97]):
            hits = ((rec[:, :-m] == x).all(-1) & (rec[:, m:] == y).all(-1)).nonzero()
            if len(hits):
                k, i = (int(v) for v in hits[0])
                assert out["contact"][k, i : i + m].sum() == 0
    # the pucks' free slide: Coulomb friction decelerates them by ~0.98 m/s^2
    moving = X[:, 2:].norm(dim=-1) > 0.3
    dv = (X[moving, 2:].norm(dim=-1) - Y[moving, 2:].norm(dim=-1)) / (m * task.control_dt)
    assert 0.8 < float(dv.median()) < 1.2
    # collision: one row per episode with a puck-puck contact; energy is lost, momentum kept
    X, Y = task.node_data("collision", ctx, omegas, out)
    hits = int((task.first_contact(out, 1) >= 0).sum())
    assert hits >= 2 and X.shape == (hits, 2) and Y.shape == (hits, 4)
    assert (Y[:, :2] + Y[:, 2:] - X).norm(dim=-1).max() < 0.1 * X.norm(dim=-1).max()
    assert (Y.pow(2).sum(-1) < X.pow(2).sum(-1)).all()
    assert (Y[:, 2] < 0).all() and (Y[:, 3].abs() < 0.1).all()  # the target leaves along -n


def test_node_data_without_a_hit_still_fits(task, episodes):
    ctx, omegas, out = episodes
    miss = int((task.first_contact(out, 1) < 0).nonzero()[0])
    one = {k: v[miss : miss + 1] for k, v in out.items()}
    X, Y = task.node_data("collision", ctx[miss : miss + 1], omegas[miss : miss + 1], one)
    assert X.shape == (1, 2) and Y.shape == (1, 4)  # the frictionless head-on pseudo-observation


def test_rollout_predicts_the_mean_shot_at_the_grid_centre(task, episodes):
    """The GP graph fitted on 15 episodes: the mean prediction (nodes' predictive means) of the
    initial mean shot at the grid centre moves the target about as the simulator does (0.799
    m). Measured on 15 episodes of seeds 0-4: 0.737, 1.288, 0.656, 0.0 (a predicted miss),
    0.932 m (the collision node has 1-4 contacts to learn from; the sampled trajectories hit in
    86, 50, 42, 4, 44%): the tolerance, 0.1 m, holds for this fixture's seed 0."""
    ctx, omegas, out = episodes
    graph = gp_graph().fit(task.training_data(ctx, omegas, out))
    graph.to(dtype=torch.float64)
    c = C([2.0, 1.0, 0.5])
    w = task.initial_policy().mean(c)
    real = task.simulate(c, w)
    for node in graph.nodes.values():
        node.sample_scale = 0.0
    pred = task.rollout(graph, c, w, 2, torch.Generator().manual_seed(0))
    assert pred["shooter"].shape == (1, 2, *real["shooter"].shape[1:])
    assert float((task.travel(pred) - task.travel(real)).abs().max()) < 0.1
    assert float(task.flags(pred, c[:, None].expand(1, 2, 3))["hit"].min()) == 1.0
    # the strike state and time
    state, idx = task.state_after_travel(real["shooter"], 0.2)
    p_state, p_idx = task.state_after_travel(pred["shooter"][:, 0], 0.2)
    assert (p_state[0, :2] - state[0, :2]).norm() < 0.02
    assert abs(int(p_idx) - int(idx)) <= 2
    assert float(task.reward(pred, c[:, None].expand(1, 2, 3)).max()) <= 0.0


# -- the tracked observation ----------------------------------------------------------------
def test_tracked_task_observes_the_pucks_and_scores_the_true_travel():
    from hydra.utils import instantiate

    cfg = compose_config(["task=hockey_tracked", "algorithm=gpreps"])
    assert list(cfg.task.context_high) == [2.5, 1.5, 0.6] and cfg.task.tracking.enabled
    assert set(cfg.model.nodes) == {"strike", "slide", "collision"}
    t = instantiate(cfg.task)
    try:
        assert not t.batch_execution
        c = C([2.0, 1.0, 0.5])
        w = t.initial_policy().mean(c)
        a = t.simulate(c, w, torch.Generator().manual_seed(0))
        b = t.simulate(c, w, torch.Generator().manual_seed(0))
        torch.testing.assert_close(a, b)  # seeded
        for puck in ("shooter", "target"):
            err = (a[puck][..., :2] - a[f"{puck}_true"][..., :2]).norm(dim=-1)
            assert 0 < float(err.max()) < 0.03
        true = t.true_pucks(a)
        torch.testing.assert_close(t.error(a, c), (0.5 - t.travel(true)).abs())
        assert float(t.flags(a, c)["hit"]) == 1.0
        # the figure's contexts lie in the tracked box (d* <= 0.6 m), and the figure draws
        assert t.figure_contexts == ((1.5, 0.5, 0.3), (2.5, 1.5, 0.6))
        t.check_contexts(torch.tensor(t.figure_contexts, dtype=torch.float64))
        import matplotlib.pyplot as plt

        plt.close(t.figure(t.initial_policy()))
    finally:
        t.scene.close()


def test_tracked_collision_data_match_the_true_contact_with_the_margin():
    """Tracked pucks: the filter blurs the velocity jump of a contact; read 0.2 s away and
    extrapolated (``contact_margin``), the collision node's data match those of the true pucks
    (mean error per component 0.06-0.12 m/s measured, asserted < 0.15), where read at the
    contact they miss by 0.5-1.0 m/s (asserted > 0.4)."""
    t = HockeyTask(context_high=(2.5, 1.5, 0.6), tracking={"enabled": True}, contact_margin=0.2)
    try:
        ctx = t.eval_contexts()
        out = t.simulate(ctx, t.initial_policy().mean(ctx), torch.Generator().manual_seed(0))
        true = {**out, "shooter": out["shooter_true"], "target": out["target_true"]}
        model = t.forward_model
        ref = model.collision_events(true)
        got = model.collision_events(out)
        model.contact_margin_steps = 0
        blurred = model.collision_events(out)
        hit = ref["hit"] & got["hit"] & blurred["hit"]
        assert int(hit.sum()) >= 5
        for name in ("X", "Y"):
            err = (got[name][hit] - ref[name][hit]).abs().mean(0).max()
            assert float(err) < 0.15, (name, err)
        assert float((blurred["Y"][hit] - ref["Y"][hit]).abs().mean(0).max()) > 0.4
    finally:
        t.scene.close()


@pytest.mark.slow
def test_tracked_task_contract():
    t = HockeyTask(context_high=(2.5, 1.5, 0.6), tracking={"enabled": True})
    try:
        check_task(t, batch=2, samples=16, graph=gp_graph(), replay=False)
    finally:
        t.scene.close()


# -- the figure of a policy (frames by PyBullet's CPU renderer) --------------------------------
def test_figure_shows_frames_and_the_top_view_for_two_contexts(task, tmp_path):
    """2 rows (contexts) x (4 rendered frames + a top view), titles with the context and the
    outcome; a PNG of it is written (hockey_figure.png in the test's tmp_path)."""
    import matplotlib.pyplot as plt

    fig = task.figure(task.initial_policy())
    try:
        axes = fig.axes
        assert len(axes) == 10
        for k, c in enumerate(task.figure_contexts):
            row = axes[5 * k : 5 * k + 5]
            for ax in row[:4]:
                (img,) = ax.get_images()
                frame = img.get_array()
                assert frame.shape == (240, 320, 3)
                assert frame.std() > 5  # not a blank image
            assert f"d* = {c[2]:.2f} m" in row[0].get_ylabel()
            assert f"b = ({c[0]:.2f}, {c[1]:.2f}) m" in row[0].get_ylabel()
            assert "d = " in row[4].get_title() and f"vs d* = {c[2]:.2f} m" in row[4].get_title()
            assert len(row[4].get_lines()) >= 4  # both pucks' paths and end points
        path = tmp_path / "hockey_figure.png"
        fig.savefig(path, dpi=110)
        assert path.stat().st_size > 10_000
    finally:
        plt.close(fig)


def test_frames_show_the_pucks_where_they_are(task):
    """The first camera (above the robot) sees the green racket and the blue shooter puck, the
    second (farther up, over the robot and the pucks) both pucks and the orange arm, which
    gives the scale (the colours of the rendering client)."""
    import numpy as np

    c = C([2.0, 1.0, 0.5])  # (1, 3)
    out = task.simulate(c, task.initial_omega()[None])
    ks, frames = task.figure_frames({f: v[0] for f, v in out.items()}, c[0])
    assert ks[0] == 0 and ks[-1] == task.steps and ks == sorted(ks)
    assert frames.shape == (4, 240, 320, 3) and frames.dtype == np.uint8
    f = frames.astype(int)
    red = (f[..., 0] > 150) & (f[..., 1] < 60) & (f[..., 2] < 60)
    blue = (f[..., 2] > 150) & (f[..., 0] < 60) & (f[..., 1] < 120)
    green = (f[..., 1] > 150) & (f[..., 0] < 60) & (f[..., 2] < 100)  # the racket
    assert all(int(m.sum()) > 5 for m in (blue[0], green[0], blue[1], green[1]))
    assert all(int(m.sum()) > 5 for m in (red[2], blue[2], red[3], blue[3]))
    orange = (f[..., 0] > 180) & (f[..., 1] > 60) & (f[..., 1] < 170) & (f[..., 2] < 60)
    assert all(int(m.sum()) > 20 for m in (orange[2], orange[3]))  # the robot in view


def test_figure_changes_no_outcome(task):
    """An episode gives the same outcome before and after a figure (the rendering client is
    apart from the simulation's clients and their saved states)."""
    import matplotlib.pyplot as plt

    g = torch.Generator().manual_seed(3)
    ctx = task.sample_contexts(2, g)
    omegas = task.initial_policy().sample(ctx, g)
    before = task.simulate(ctx, omegas)
    plt.close(task.figure(task.initial_policy()))
    after = task.simulate(ctx, omegas)
    torch.testing.assert_close(before, after, rtol=0, atol=0)
    one, _ = task.execute(ctx[0], omegas[0])
    torch.testing.assert_close(one, {k: v[0] for k, v in before.items()}, rtol=0, atol=0)


# -- the paper's hockey experiments (conf/experiment/fig6_*, fig7_*) ---------------------------
@pytest.mark.parametrize(
    "experiment, task_name, algorithms, max_episodes, seeds",
    [
        ("fig6_hockey_model_based", "hockey", "gpreps,gp_direct", 120, "0,1,2,3,4"),
        ("fig6_hockey_model_free", "hockey", "reps", 10000, "0,1,2,3,4"),
        ("fig6_hockey_crkr", "hockey", "crkr", 2000, "0,1,2,3,4"),
        ("fig7_hockey_tracked", "hockey_tracked", "gpreps", 120, "0,1,2,3,4"),
    ],
)
def test_hockey_experiments_compose(experiment, task_name, algorithms, max_episodes, seeds):
    cfg = compose_config([f"experiment={experiment}"], return_hydra_config=True)
    first = algorithms.split(",")[0]
    run = compose_config([f"experiment={experiment}", f"algorithm={first}"])
    choices = cfg.hydra.runtime.choices
    assert choices.task == task_name
    assert cfg.trainer.max_episodes == max_episodes
    params = cfg.hydra.sweeper.params
    assert params.seed == seeds
    assert cfg.hydra.sweep.dir == f"multirun/{experiment}"
    assert cfg.hydra.launcher._target_.endswith("JoblibLauncher")
    if "," in algorithms:
        assert params.algorithm == algorithms
    else:
        assert choices.algorithm == algorithms and "algorithm" not in params
    # a run of the sweep: the task's YAML, the algorithm's learner, the budget
    expected = {"hockey": [2.5, 1.5, 1.0], "hockey_tracked": [2.5, 1.5, 0.6]}[task_name]
    assert list(run.task.context_high) == expected
    assert run.trainer.max_episodes == max_episodes
    if first.startswith("gp"):
        assert run.algorithm.episodes_per_update == 1
        assert set(run.model.nodes) == {"strike", "slide", "collision"}
    if experiment == "fig7_hockey_tracked":
        assert run.task.tracking.enabled and run.algorithm.source.graph == run.model


@pytest.mark.parametrize(
    "experiment, task_options",
    [
        (
            "hockey_racket",
            {"strike_inputs": "racket", "floor_weight": 10.0, "context_shape": "box"},
        ),
        ("hockey_disc_quadratic", {"strike_inputs": "omega", "context_shape": "disc"}),
        ("hockey_box_quadratic", {"strike_inputs": "omega", "context_shape": "box"}),
        ("hockey_box_model_updates", {"strike_inputs": "omega", "context_shape": "box"}),
        ("hockey_box_rbf_value", {"strike_inputs": "omega", "context_shape": "box"}),
        ("hockey_box_five_updates", {"strike_inputs": "omega", "context_shape": "box"}),
    ],
)
def test_the_beyond_the_paper_hockey_experiments_compose(experiment, task_options):
    """The single-run experiments (conf/experiment/hockey_*): GPREPS, 100 episodes, the options
    they name on today's task YAML."""
    run = compose_config([f"experiment={experiment}"])
    assert run.algorithm.episodes_per_update == 1 and run.trainer.max_episodes == 100
    assert run.task._target_.endswith("HockeyTask")
    for key, value in task_options.items():
        assert run.task[key] == value, key
    updates = 3 if experiment.endswith(("_model_updates", "_rbf_value")) else 1
    updates = 5 if experiment.endswith("_five_updates") else updates
    assert run.algorithm.model_updates == updates
    if updates > 1:  # a nat of entropy per real episode, shared by its updates
        assert run.algorithm.learner.max_entropy_loss == pytest.approx(1 / updates, abs=1e-3)
    value = "rbf" if experiment.endswith("_rbf_value") else "linear"
    assert run.algorithm.learner.features == value
    if experiment.endswith(("_quadratic", "_model_updates", "_rbf_value", "_five_updates")):
        assert run.algorithm.learner.policy_features == "quadratic"
        source = run.algorithm.source
        assert (source.num_samples, source.num_trajectories) == (2000, 5)


def test_the_disc_context_distribution_and_the_papers_evaluation_sets(task):
    """context_shape: disc draws the target uniformly within 0.5 m of [2, 1] m (a quarter of
    the draws within half the radius) and d* uniformly over [0, 1]; eval_sets holds the AAAI
    disc and the journal's box, fixed, inside the context box; bad settings are refused."""
    disc = HockeyTask(context_shape="disc")
    c = disc.sample_contexts(20000, torch.Generator().manual_seed(0))
    r = (c[:, :2] - torch.tensor([2.0, 1.0], dtype=torch.float64)).norm(dim=-1)
    assert float(r.max()) <= 0.5
    assert abs(float((r < 0.25).double().mean()) - 0.25) < 0.015  # area-uniform
    assert abs(float(c[:, 2].mean()) - 0.5) < 0.01 and float(c[:, 2].min()) >= 0.0
    box = task  # the default task (the box)
    sets = box.eval_sets()
    assert set(sets) == {"disc", "journal"}
    for name, ctx in sets.items():
        assert ctx.shape == (24, 3), name
        box.check_contexts(ctx)
    r = (sets["disc"][:, :2] - torch.tensor([2.0, 1.0], dtype=torch.float64)).norm(dim=-1)
    assert float(r.max()) <= 0.5
    j = sets["journal"]
    assert float(j[:, 1].max()) <= 1.0 and float(j[:, 0].min()) >= 1.5
    other = HockeyTask()
    torch.testing.assert_close(other.eval_sets()["disc"], sets["disc"])  # fixed
    other.scene.close()
    with pytest.raises(ConfigError, match="context_shape='ring'"):
        HockeyTask(context_shape="ring")
    with pytest.raises(ConfigError, match="disc"):
        HockeyTask(disc_radius=0.8)  # beyond the box
    clipped = HockeyTask(context_high=(2.5, 1.5, 0.6)).eval_sets()["journal"]
    assert float(clipped[:, 2].max()) <= 0.6
    with pytest.raises(ConfigError, match="journal_box"):
        HockeyTask(journal_box=[[2.6, 0.5, 0.0], [2.8, 1.0, 1.0]])  # outside the box


# -- experiments/hockey_node_errors.py ---------------------------------------------------------
def _node_errors_module():
    from tests.experiments import experiment

    return experiment("hockey_node_errors")


def test_node_errors_answer_from_the_recording(task, episodes):
    """The recorded strike is what node_data('strike') learns from; a rollout with it starts the
    shooter exactly there; where a recording is not used the learned node answers."""
    ne = _node_errors_module()
    ctx, omegas, out = episodes
    fit = slice(0, 10)
    part = {k: v[fit] for k, v in out.items()}
    graph = gp_graph(iterations=5).fit(task.training_data(ctx[fit], omegas[fit], part))
    graph.to(dtype=torch.float32)
    rec, moved = task.forward_model.strike_states(out)
    X, Y = task.node_data("strike", ctx, omegas, out)
    assert torch.equal(rec[moved], Y) and torch.equal(omegas[moved].to(X), X)
    assert bool((rec[~moved, 4] == task.forward_model.episode_duration).all())

    node = ne.Recorded("strike", rec, torch.ones(len(rec), dtype=torch.bool), graph["strike"])
    nodes = {**graph.nodes}
    graph.nodes["strike"] = node
    g = torch.Generator().manual_seed(0)
    pred = task.rollout(graph, ctx.float(), omegas.float(), 2, g)
    graph.nodes.update(nodes)
    _, idx = task.state_after_travel(out["shooter"], task.forward_model.strike_distance)
    for h in torch.nonzero(idx >= 0).flatten().tolist():
        at = pred["shooter"][h, :, idx[h]].double()
        assert torch.allclose(at, rec[h, :4].expand_as(at), atol=1e-4), h

    off = ne.Recorded("strike", rec, torch.zeros(len(rec), dtype=torch.bool), graph["strike"])
    x, noise = omegas.float()[:, None].expand(-1, 2, -1), torch.randn(len(rec), 2, 5, generator=g)
    assert torch.equal(off.sample(x, noise), graph["strike"].sample(x, noise))

    held = {k: v[10:] for k, v in out.items()}
    res = ne.node_errors(task, graph, ctx[10:], omegas[10:], held, 2, 0)
    assert list(res) == ["learned", "strike recorded", "strike + collision recorded"]
    real = (ctx[10:, 2] - task.travel(held)).abs().mean()
    for r in res.values():
        assert r["real_error"] == pytest.approx(float(real))
        assert 0 <= r["hit_agreement"] <= 1 and r["travel_error"] >= 0
    assert graph["strike"] is nodes["strike"]  # node_errors puts the learned nodes back
    # untracked: the recorded track is the true pucks, and both rates are the task's hit flag
    true_hit, seen_hit = ne.hit_rates(task, ctx, out)
    assert true_hit == seen_hit == pytest.approx(float(task.flags(out, ctx)["hit"].mean()))


# -- the journal's displacement node (contact_model: displacement) ---------------------------
def _displacement_model(task):
    from gpreps.tasks.hockey.forward_model import HockeyForwardModel

    return HockeyForwardModel(
        task.scene,
        task.control_dt,
        task.steps,
        model_stride=5,
        strike_distance=0.2,
        strike_min_speed=0.05,
        contact_margin=0.0,
        contact_model="displacement",
        read_distance=0.25,
    )


def _first_read_by_search(shooter, g0, strike_idx, dt, radius, n=400):
    """Brute force: the first of ``n`` points per recording interval, on the chord from each
    sample with its velocity, within ``radius`` of ``g0`` from the strike sample on: (offset
    across the velocity, velocity (2,)) or None."""
    for k in range(max(int(strike_idx), 0), shooter.shape[0] - 1):
        p, v = shooter[k, :2] - g0, shooter[k, 2:]
        if float(v.norm()) == 0:
            continue
        t = torch.linspace(0, dt, n, dtype=p.dtype)[:, None]
        close = ((p + t * v).norm(dim=-1) <= radius).nonzero()
        if len(close):
            at = p + t[int(close[0])] * v
            e = v / v.norm()
            return float(at[1] * e[0] - at[0] * e[1]), v
    return None


def test_displacement_node_reads_the_approach_and_the_recorded_displacement(task, episodes):
    """approach_events against a brute-force search of each recorded chord: the offset across
    the motion and the speed where the shooter first comes within read_distance, and the
    target's recorded displacement in that frame (turned back: its last position); every hit
    was read; node_data('displacement') is the read rows."""
    ctx, omegas, out = episodes
    fm = _displacement_model(task)
    assert fm.nodes == ("strike", "slide", "displacement")
    ev = fm.approach_events(ctx, out)
    _, s_idx = task.state_after_travel(out["shooter"], 0.2)
    hit = task.flags(out, ctx)["hit"] > 0
    assert bool(hit.any()) and bool(ev["read"][hit].all())
    for h in range(len(ctx)):
        found = None
        if s_idx[h] >= 0:
            found = _first_read_by_search(
                out["shooter"][h], ctx[h, :2], s_idx[h], task.control_dt, 0.25
            )
        assert (found is not None) == bool(ev["read"][h]), h
        if found is None:
            assert float(task.travel({"target": out["target"][h]})) < 1e-3  # never touched
            continue
        offset, v = found
        assert float(ev["X"][h, 0]) == pytest.approx(offset, abs=2e-3)
        assert float(ev["X"][h, 1]) == pytest.approx(float(v.norm()), rel=1e-9)
        u = v / v.norm()
        back = ev["Y"][h, 0] * u + ev["Y"][h, 1] * torch.stack([-u[1], u[0]])
        torch.testing.assert_close(back + ctx[h, :2], out["target"][h, -1, :2])
    X, Y = fm.node_data("displacement", ctx, omegas, out)
    assert torch.equal(X, ev["X"][ev["read"]]) and torch.equal(Y, ev["Y"][ev["read"]])
    # with no approach in the data: one pseudo-row of a wide pass that leaves the target
    far = {**out, "shooter": out["shooter"].clone()}
    far["shooter"][..., 1] -= 5.0
    X0, Y0 = fm.node_data("displacement", ctx, omegas, far)
    assert X0.shape == (1, 2) and torch.equal(Y0, torch.zeros(1, 2, dtype=Y0.dtype))


def test_displacement_rollout_moves_the_target_by_the_recorded_displacement(task, episodes):
    """The graph of conf/model/hockey_displacement.yaml (hockey's with the collision node
    dropped), and a rollout with the strike and the displacement answered by the recording:
    the target ends exactly where it really ended where the rollout read the approach, stays
    where it did not, and starts at rest at its start; bad settings are named."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from gpreps.config import CONF_DIR
    from gpreps.tasks.hockey.forward_model import HockeyForwardModel

    ne = _node_errors_module()
    ctx, omegas, out = episodes
    fm = _displacement_model(task)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        cfg = compose("config", overrides=["model=hockey_displacement"]).model
    for node in cfg.nodes.values():
        if node is not None:
            node.gp.iterations = 5
    graph = instantiate(cfg)
    assert list(graph.nodes) == ["strike", "slide", "displacement"]  # the null node left out
    graph.fit({n: fm.node_data(n, ctx, omegas, out) for n in fm.nodes})
    graph.to(dtype=torch.float64)
    ev = fm.approach_events(ctx, out)
    rec, _ = fm.strike_states(out)
    everyone = torch.ones(len(ctx), dtype=torch.bool)
    graph.nodes["strike"] = ne.Recorded("strike", rec, everyone, graph["strike"])
    graph.nodes["displacement"] = ne.Recorded(
        "displacement", ev["Y"], ev["read"], graph["displacement"]
    )
    pred = fm.rollout(graph, ctx, omegas, 2, torch.Generator().manual_seed(0))
    d_pred, d_real = task.travel(pred), task.travel(out)
    moved = (pred["target"][..., -1, :2] - ctx[:, None, :2]).norm(dim=-1) > 0
    for h in range(len(ctx)):
        if bool(ev["read"][h]) and bool(moved[h].all()):
            torch.testing.assert_close(d_pred[h], d_real[h].expand(2))
        elif not bool(ev["read"][h]):
            assert float(d_pred[h].max()) <= float(d_real[h]) + 1e-3  # stays (or learned)
    hit_read = ev["read"] & (d_real > 0.01)
    assert bool(moved[hit_read].all())  # the rollout read every approach that moved it
    start = pred["target"][..., 0, :2]
    torch.testing.assert_close(start, ctx[:, None, :2].expand_as(start))
    args = (task.scene, 0.01, 10, 5, 0.2, 0.05, 0.0)
    with pytest.raises(ConfigError, match="contact_model='bounce' is unknown"):
        HockeyForwardModel(*args, contact_model="bounce")
    with pytest.raises(ConfigError, match="read_distance=0.05 must be more than 2 puck_radius"):
        HockeyForwardModel(*args, read_distance=0.05)


# -- the strike node's racket inputs (strike_inputs: racket) -----------------------------------
def _first_arrival_by_search(task, omega, n: int = 40):
    """strike_features' arrival by brute force: the desired path at every control step,
    Hermite-upsampled ``n`` times (the scene's own interpolation), the blade's pose by forward
    kinematics at every fine sample, the first sample whose face is at the puck. ``a_max``: the
    largest horizontal acceleration of the blade centre (second differences of the fine samples)
    within the control step of the arrival."""
    y, yd, _ = task.desired(omega)
    fine = hermite_upsample(y, yd, task.control_dt, n)
    P = task.forward_kinematics(fine)
    p, nrm = P[:, :3, 3], P[:, :2, 0]
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    c = torch.tensor(task.shooter_start, dtype=torch.float64)
    R = task.puck_radius + task.scene.racket_size[0] / 2
    gap = (nrm * (c - p[:, :2])).sum(-1) - R
    i = int(((gap[:-1] > 0) & (gap[1:] <= 0)).nonzero()[0]) + 1
    dt = task.control_dt / n
    acc = (p[2:, :2] - 2 * p[1:-1, :2] + p[:-2, :2]).norm(dim=-1) / dt**2  # at fine j + 1
    step = (i - 1) // n  # the control step [step, step + 1] holds the arrival
    return {
        "a_max": float(acc[step * n : (step + 1) * n].max()),
        "t": i * dt,
        "z": float(p[i, 2]),
        "offset": float(nrm[i, 0] * (c - p[i, :2])[1] - nrm[i, 1] * (c - p[i, :2])[0]),
        "v": (p[i + 1, :2] - p[i - 1, :2]) / (2 * dt),
        "n": nrm[i],
    }


def test_strike_features_of_the_demonstration_are_the_demonstrated_contact(task):
    """The initial omega reproduces the demonstration, whose blade (the racket path, not the DMP
    nor the forward kinematics) reaches the puck at its face's contact point at the height
    demo_height, through the puck's centre, with the aim as its normal."""
    from gpreps.tasks.hockey import STRIKE_FEATURES

    f = dict(zip(STRIKE_FEATURES, task.strike_features(task.initial_omega()).tolist()))
    pos, vel, rot = task.racket_path()
    u = task.aim_direction()
    c = torch.tensor(task.shooter_start, dtype=torch.float64)
    R = task.puck_radius + task.scene.racket_size[0] / 2
    gap = (u * (c - pos[:, :2])).sum(-1) - R
    i = int(((gap[:-1] > 0) & (gap[1:] <= 0)).nonzero()[0]) + 1
    a = float(gap[i - 1] / (gap[i - 1] - gap[i]))
    t_demo = (i - 1 + a) * task.control_dt
    assert f["t_contact"] == pytest.approx(t_demo, abs=0.01)  # s
    assert f["blade_z"] == pytest.approx(task.demo["height"], abs=5e-3)
    assert abs(f["offset"]) < 5e-3
    v_demo = vel[i - 1, :2] + a * (vel[i, :2] - vel[i - 1, :2])
    assert (torch.tensor([f["vx"], f["vy"]]) - v_demo.float()).norm() < 0.1  # m/s of ~1.3
    assert (torch.tensor([f["nx"], f["ny"]], dtype=torch.float64) - u).norm() < 0.02


def test_strike_features_match_a_brute_force_search_along_the_desired_path(task):
    """Sampled omegas of the initial policy, batched over any leading shape: the coarse-then-fine
    search with linear interpolation between control steps against every fine sample of the
    path the scene tracks."""
    g = torch.Generator().manual_seed(3)
    ctx = task.sample_contexts(6, g)
    omegas = task.initial_policy().sample(ctx, g)
    f = task.strike_features(omegas.reshape(2, 3, -1))
    assert f.shape == (2, 3, 7)
    f = f.reshape(6, 7)
    checked = 0
    # the budgets: the search finds the first fine sample past the arrival (dt / 40 late at most,
    # a few tenths of a mm of travel), strike_features interpolates linearly between control
    # steps; its velocity is the chord of the arrival's control step, which differs from the
    # instantaneous velocity by at most the largest acceleration in that step times the step
    # (the mean value theorem), plus the search's central difference, dt / 40 of the same
    dt = task.control_dt
    for k in range(6):
        try:
            ref = _first_arrival_by_search(task, omegas[k])
        except IndexError:  # this omega's face never reaches the puck
            continue
        checked += 1
        assert float(f[k, 0]) == pytest.approx(ref["t"], abs=dt / 20)
        assert float(f[k, 1]) == pytest.approx(ref["z"], abs=5e-4)
        assert float(f[k, 2]) == pytest.approx(ref["offset"], abs=5e-4)
        assert (f[k, 3:5] - ref["v"]).norm() <= ref["a_max"] * dt * (1 + 1 / 40)
        assert (f[k, 5:7] - ref["n"]).norm() < 2e-3
    assert checked >= 4


def test_the_strike_node_learns_from_the_racket_features_with_strike_inputs_racket(episodes):
    """node_data's strike inputs are strike_features of the omegas (its outputs as with omega);
    the fitted graph predicts the initial mean shot at the grid centre as the omega node does
    (the test above), within the same 0.1 m; unknown inputs are refused."""
    ctx, omegas, out = episodes
    t = HockeyTask(strike_inputs="racket")
    try:
        X, Y = t.node_data("strike", ctx, omegas, out)
        moved = t.forward_model.strike_states(out)[1]
        torch.testing.assert_close(X, t.strike_features(omegas[moved]))
        torch.testing.assert_close(Y, t.forward_model.strike_states(out)[0][moved])
        graph = gp_graph().fit(t.training_data(ctx, omegas, out))
        graph.to(dtype=torch.float64)
        for node in graph.nodes.values():
            node.sample_scale = 0.0
        c = C([2.0, 1.0, 0.5])
        w = t.initial_policy().mean(c)
        real = t.simulate(c, w)
        pred = t.rollout(graph, c, w, 2, torch.Generator().manual_seed(0))
        print(float(t.travel(pred)[0, 0]), float(t.travel(real)[0]))
        assert float((t.travel(pred) - t.travel(real)).abs().max()) < 0.1
    finally:
        t.scene.close()
    with pytest.raises(ConfigError, match="strike_inputs='joints'"):
        HockeyTask(strike_inputs="joints")


# -- the floor term (floor_weight, beyond the paper) -----------------------------------------
def test_desired_blade_low_is_the_simulators_blade_low(task):
    """The desired path's lowest blade corner (pytorch-kinematics on the DMP's path) against the
    simulator's blade_low (PyBullet's link state on the path the arm tracked), for sampled shots
    and shots with the blade lowered through the floor and raised (joint 2): within 1 mm,
    through the floor exactly where the simulator went through it."""
    g = torch.Generator().manual_seed(3)
    c = task.eval_contexts()[:6]
    om = task.initial_policy().sample(c, g).double()
    om[:3, 1] += torch.tensor([0.03, 0.09, -0.03], dtype=torch.float64)
    low = task.desired_blade_low(om)
    real = task.simulate(c, om)["blade_low"]
    assert low.shape == (6,)
    torch.testing.assert_close(low, real, atol=1e-3, rtol=0)
    assert bool(((low < 0) == (real < 0)).all()) and bool((real[:2] < -0.01).all())
    assert task.desired_blade_low(om.reshape(2, 3, -1)).shape == (2, 3)


def test_floor_weight_charges_the_blades_depth_below_the_floor(task, episodes):
    """reward = the paper's - floor_weight * max(-blade_low, 0), by hand; 0 (the default)
    leaves the paper's; the rollout carries the known desired blade_low so that predictions
    pay it too; a negative weight or an outcome without blade_low is refused."""
    t = HockeyTask(floor_weight=10.0)
    try:
        out = passing_shot(t, offset=0.2)
        ctx = C([2.0, 1.0, 0.8])[0]
        paper = -(0.2**2) - 0.3**2
        with pytest.raises(ConfigError, match="blade_low"):
            t.reward(out, ctx)
        for low, cost in ((0.004, 0.0), (-0.002, 0.02)):
            out["blade_low"] = torch.tensor(low, dtype=torch.float64)
            assert float(t.reward(out, ctx)) == pytest.approx(paper - cost, abs=1e-12)
            assert float(task.reward(out, ctx)) == pytest.approx(paper, abs=1e-12)
        ctx_e, omegas, rec = episodes
        graph = gp_graph().fit(t.training_data(ctx_e, omegas, rec))
        c = C([2.0, 1.0, 0.5], [2.2, 0.8, 0.3])
        w = t.initial_policy().mean(c)
        w[1, 1] += 0.09  # joint 2: the blade through the floor
        pred = t.rollout(graph, c, w, 3, torch.Generator().manual_seed(0))
        assert pred["blade_low"].shape == (2, 3)
        torch.testing.assert_close(pred["blade_low"][:, 0], t.desired_blade_low(w))
        assert float(pred["blade_low"][1, 0]) < -0.01
        assert "blade_low" not in task.rollout(graph, c, w, 3, torch.Generator().manual_seed(0))
        cl = c[:, None].expand(2, 3, 3)
        gap = task.reward(pred, cl) - t.reward(pred, cl)
        torch.testing.assert_close(gap, 10.0 * (-pred["blade_low"]).clamp_min(0))
    finally:
        t.scene.close()
    with pytest.raises(ConfigError, match="floor_weight=-1"):
        HockeyTask(floor_weight=-1.0)


# -- experiments/hockey_grid_cells.py ---------------------------------------------------------
def test_grid_cells_play_the_grid_as_gpreps_eval_and_pool_the_cells(tmp_path, capsys):
    """experiments/hockey_grid_cells.py plays the final policy on the 27 grid contexts exactly as
    ``gpreps-eval --set grid`` does (same errors), pools them into the 9 (target_y, d*) cells
    whose shares sum to one, predicts the same plays through the refitted models, and writes
    nothing into the run directory."""
    from omegaconf import OmegaConf

    from gpreps.config import build_trainer, evaluate_run
    from tests.experiments import experiment
    from tests.helpers import compose_config

    small_gp = "{num_inducing: 6, approximation: fitc, iterations: 5}"
    cfg = compose_config(
        [
            "task=hockey",
            "algorithm=gpreps",
            "logger=none",
            "trainer.progress=false",
            "trainer.max_episodes=4",
            "trainer.eval_every=100",
            "algorithm.initial_episodes=3",
            "algorithm.source.num_samples=8",
            "algorithm.source.num_trajectories=2",
            *(f"model.nodes.{n}.gp={small_gp}" for n in ("strike", "slide", "collision")),
        ]
    )
    run = tmp_path / "run"
    trainer = build_trainer(cfg, run)
    try:
        trainer.run()
    finally:
        trainer.task.scene.close()
    (run / ".hydra").mkdir()
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    before = sorted((p.relative_to(run), p.stat().st_mtime_ns) for p in run.rglob("*"))
    task = HockeyTask()
    try:
        contexts = task.eval_contexts().to(torch.float64)
        reference = evaluate_run(run, contexts, 0, task=task)  # gpreps-eval --set grid
    finally:
        task.scene.close()
    cells = experiment("hockey_grid_cells").main([str(run), "--trajectories", "2"])
    assert len(cells) == 9 and sum(c["share"] for c in cells.values()) == pytest.approx(1.0)
    for (y, d), c in cells.items():
        mine = [r for r, s in zip(reference, contexts.tolist()) if (s[1], s[2]) == (y, d)]
        assert len(mine) == 3
        assert c["real_error"] == pytest.approx(sum(r["error"] for r in mine) / 3)
        assert c["real_miss"] == pytest.approx(sum(r["hit"] == 0 for r in mine) / 3)
        assert c["pred_error"] >= 0 and 0 <= c["pred_miss"] <= 1
    assert "| target_y (m) | d* (m) |" in capsys.readouterr().out
    assert sorted((p.relative_to(run), p.stat().st_mtime_ns) for p in run.rglob("*")) == before
