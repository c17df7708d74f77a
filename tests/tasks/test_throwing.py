import math

import pytest
import torch
from hydra.utils import instantiate

from gpreps.data import EpisodeStore
from gpreps.errors import ConfigError, ShapeError
from gpreps.tasks.throwing import ThrowingTask, landing_x
from gpreps.testing import check_task
from tests.helpers import compose_config

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def task():
    return ThrowingTask()


@pytest.fixture(scope="module")
def initial_throws(task):
    """The initial policy's mean and one sample, simulated once for the module."""
    g = torch.Generator().manual_seed(0)
    ctx = torch.tensor([[10.0, 2.0], [7.0, 1.0]], dtype=torch.float64)
    mean = task.initial_omega()
    sample = task.initial_policy().sample(ctx[1:], g)[0]
    omegas = torch.stack([mean, sample])
    return ctx, omegas, task.simulate(ctx, omegas)


def static_outcome(task, q_pose, steps=None):
    """An outcome in which the chain is held still at ``q_pose (4,)`` (qd = 0, so qdd = 0)."""
    T = task.steps if steps is None else steps
    q = q_pose.to(torch.float64).expand(T + 1, 4).clone()
    zeros = torch.zeros(T + 1, 4, dtype=torch.float64)
    u = task.chain.gravity_torques(q[:-1])
    ball = torch.zeros(task.ball_steps + 1, 4, dtype=torch.float64)
    ball[:, 1] = -torch.arange(task.ball_steps + 1, dtype=torch.float64)  # on the ground
    return {"q": q, "qd": zeros, "u": u, "ball": ball, "release": torch.tensor(1.0)}


def test_task_contract():
    """gpreps.testing's contract with one RK4 step per control period: the same simulator, nodes
    and rollout code, a third of the integration (the shipped constants: the slow case of
    tests/testing/test_planted_bugs.py)."""
    check_task(ThrowingTask(substeps=1), batch=2)


def test_balance_penalty_zero_when_standing_upright(task):
    out = static_outcome(task, torch.zeros(4))
    torch.testing.assert_close(task.centre_of_pressure(out), torch.zeros(task.steps).double())
    assert float(task.balance_violation(out).sum()) == 0.0
    assert float(task.limit_violation(out).sum()) == 0.0
    flags = task.flags(out, torch.zeros(2).double())
    assert float(flags["fell"]) == 0.0 and float(flags["limits"]) == 0.0


def test_balance_penalty_of_a_static_lean_beyond_the_toe(task):
    # q1 < 0 leans the straight chain forward (+x); held still, the CoP is under the CoM
    pose = torch.tensor([-0.3, 0.0, 0.0, 0.0], dtype=torch.float64)
    out = static_outcome(task, pose)
    m = torch.tensor([17.5, 17.5, 26.5, 8.5], dtype=torch.float64)
    heights = torch.tensor([0.25, 0.75, 1.5, 2.5], dtype=torch.float64)  # CoM along the chain
    x_com = math.sin(0.3) * float((m * heights).sum() / m.sum())
    assert x_com > task.toe
    cop = task.centre_of_pressure(out)
    torch.testing.assert_close(cop, torch.full_like(cop, x_com))
    expected = task.steps * (x_com - task.toe) ** 2
    torch.testing.assert_close(task.balance_violation(out).sum(), torch.tensor(expected).double())
    assert float(task.flags(out, torch.zeros(2).double())["fell"]) == 1.0
    # leaning back behind the heel
    out = static_outcome(task, -pose)
    torch.testing.assert_close(task.centre_of_pressure(out), -cop)
    expected = task.steps * (x_com - task.heel) ** 2
    torch.testing.assert_close(task.balance_violation(out).sum(), torch.tensor(expected).double())


def test_ball_flight_without_drag_is_the_parabola():
    task = ThrowingTask(drag=0.0)
    b0 = torch.tensor([[0.3, 2.5, 6.0, 4.0], [-0.1, 1.0, 10.0, -1.0]], dtype=torch.float64)
    path = task.ball_flight(b0)
    t = torch.arange(task.ball_steps + 1, dtype=torch.float64) * task.ball_dt
    x = b0[:, None, 0] + b0[:, None, 2] * t
    y = b0[:, None, 1] + b0[:, None, 3] * t - 0.5 * task.gravity * t**2
    torch.testing.assert_close(path[..., 0], x)
    torch.testing.assert_close(path[..., 1], y)
    torch.testing.assert_close(path[..., 3], b0[:, None, 3] - task.gravity * t)


def test_reward_by_hand(task):
    g = torch.Generator().manual_seed(3)
    # the ankle 0.15 rad beyond its dorsiflexion limit (-0.35), held still
    pose = torch.tensor([-0.5, 0.0, 0.0, 0.0], dtype=torch.float64)
    out = static_outcome(task, pose)
    out["u"] = 100.0 * torch.randn(task.steps, 4, generator=g, dtype=torch.float64)
    # a ball flying along x at height 1, then dropping below the ground
    Tb = task.ball_steps + 1
    ball = torch.zeros(Tb, 4, dtype=torch.float64)
    ball[:, 0] = torch.arange(Tb, dtype=torch.float64) * 0.5
    ball[:, 1] = 1.0
    ball[10:, 1] = -1.0  # segment 9 (x 4.5 -> 5, y 1 -> -1) crosses the ground
    out["ball"] = ball
    target = torch.tensor([3.2, 2.0], dtype=torch.float64)
    distance = 1.0  # to the point (3.2, 1) of the flight at height 1
    fc = task.steps * (0.5 - 0.35) ** 2  # states 1 .. T, one entry beyond its limit
    torques = float((out["u"] ** 2).sum())  # N^2 m^2
    # the journal's weights: c1 = 100, c2 = 1000, c3 = 1e-8
    expected = -100.0 * distance - 1000.0 * fc - 1e-8 * torques
    assert math.isclose(float(task.error(out, target)), distance, abs_tol=1e-12)
    assert math.isclose(float(task.reward(out, target)), expected, rel_tol=1e-10)
    # the balance variant: the CoM's squared distance beyond the toe instead
    com_task = ThrowingTask(penalty="com", penalty_weight=10.0)
    x_com = math.sin(0.5) * (17.5 * 0.25 + 17.5 * 0.75 + 26.5 * 1.5 + 8.5 * 2.5) / 70.0
    fc_com = task.steps * (x_com - task.toe) ** 2
    expected = -100.0 * distance - 10.0 * fc_com - 1e-8 * torques
    assert math.isclose(float(com_task.reward(out, target)), expected, rel_tol=1e-10)
    # a target beyond the landing: the closest point is on the segment that crosses the ground
    # (4.5, 1) -> (5, -1); the path below the ground (2 m under the target) does not count
    far = torch.tensor([8.0, 1.0], dtype=torch.float64)
    a, ab = torch.tensor([4.5, 1.0]).double(), torch.tensor([0.5, -2.0]).double()
    closest = a + float((far - a) @ ab / (ab @ ab)) * ab
    assert math.isclose(float(task.error(out, far)), float((far - closest).norm()), rel_tol=1e-12)


def test_limit_violation_by_hand():
    """f_c(x) = (x - x_l)^T I_l (x - x_l) + (x - x_u)^T I_u (x - x_u), x = (q, qd): each entry
    beyond its lower or upper limit adds its squared distance, entries inside add nothing."""
    task = ThrowingTask(
        q_lower=(-0.5, -0.1, -2.0, -4.0), q_upper=(0.8, 2.0, 0.5, 1.5), qd_limit=(10, 10, 8, 20)
    )
    T = 5
    q = torch.zeros(T + 1, 4, dtype=torch.float64)
    qd = torch.zeros_like(q)
    q[1:, 1] = -0.3  # knee 0.2 rad beyond its lower limit
    q[3, 3] = 1.9  # shoulder 0.4 beyond its upper limit, one step
    qd[2, 2] = -9.0  # hip speed 1 rad/s beyond -8
    qd[4, 0] = 5.0  # inside
    out = {"q": q, "qd": qd}
    expected = torch.full((T,), 0.2**2, dtype=torch.float64)
    expected[2] += 0.4**2  # state 3 = step index 2 (states 1 .. T)
    expected[1] += 1.0
    torch.testing.assert_close(task.limit_violation(out), expected)
    assert math.isclose(float(task.limit_excess(out)), 1.0, rel_tol=1e-12)  # the hip's speed
    ctx = torch.tensor([10.0, 2.0], dtype=torch.float64)
    met = task.metrics({**out, "ball": torch.zeros(3, 4, dtype=torch.float64)}, ctx)
    assert math.isclose(float(met["angle_excess"]), 0.4, rel_tol=1e-12)  # the shoulder's
    assert math.isclose(float(met["speed_excess"]), 1.0, rel_tol=1e-12)
    assert float(task.limit_violation({"q": q * 0, "qd": qd * 0}).sum()) == 0.0
    with pytest.raises(ConfigError, match="q_lower"):
        ThrowingTask(q_lower=(0.1, -0.1, -2.0, -4.0))  # upright start outside its limits
    with pytest.raises(ConfigError, match="qd_limit"):
        ThrowingTask(qd_limit=(10, 10, 0, 20))
    with pytest.raises(ConfigError, match="penalty='zmp'"):
        ThrowingTask(penalty="zmp")
    with pytest.raises(ConfigError, match="penalty_weight"):
        ThrowingTask(penalty_weight=float("nan"))


def test_penalty_margin_charges_near_a_limit_and_the_flag_keeps_the_limit():
    """penalty_margin (rad, rad/s) shrinks the limits f_c charges, by hand: a knee at -0.05 rad
    (0.04 inside its -0.09 limit) pays (0.05 - 0.04)^2 per step with a 0.05 rad margin, a hip
    speed of 9.5 rad/s (0.5 inside 10) pays (9.5 - (10 - 0.7))^2 with a 0.7 rad/s margin; the
    `limits` flag and limit_excess see neither."""
    plain = ThrowingTask()
    task = ThrowingTask(penalty_margin=(0.05, 0.7))
    T = 4
    q = torch.zeros(T + 1, 4, dtype=torch.float64)
    qd = torch.zeros_like(q)
    q[1:, 1] = -0.05
    qd[2, 2] = 9.5
    out = {"q": q, "qd": qd, "u": torch.zeros(T, 4, dtype=torch.float64)}
    expected = torch.full((T,), 0.01**2, dtype=torch.float64)
    expected[1] += 0.2**2
    torch.testing.assert_close(task.penalty_violation(out), expected)
    assert float(plain.penalty_violation(out).sum()) == 0.0
    assert float(task.flags(out, torch.zeros(2).double())["limits"]) == 0.0
    assert float(task.limit_excess(out)) == 0.0
    with pytest.raises(ConfigError, match="penalty_margin"):
        ThrowingTask(penalty_margin=(0.1, 0.0))  # past the knee's -0.09: the upright start
    with pytest.raises(ConfigError, match="penalty_margin"):
        ThrowingTask(penalty_margin=(0.01,))
    per_entry = ThrowingTask(penalty_margin=(0.15, 0.05, 0.15, 0.15, 0.5, 0.5, 0.5, 1.0))
    assert per_entry.penalty_margin.tolist() == [0.15, 0.05, 0.15, 0.15, 0.5, 0.5, 0.5, 1.0]
    # the knee keeps its 0.05 rad; the hip's speed margin is 0.5, so 9.5 rad/s pays nothing
    torch.testing.assert_close(per_entry.penalty_violation(out), torch.full((T,), 0.01**2).double())
    with pytest.raises(ConfigError, match="upright start"):
        ThrowingTask(penalty_margin=(0.15, 0.1, 0.15, 0.15, 0.5, 0.5, 0.5, 0.5))  # the knee's
    with pytest.raises(ConfigError, match="penalty='com' charges no joint limit"):
        ThrowingTask(penalty="com", penalty_margin=(0.05, 0.0))  # a margin it would ignore
    assert ThrowingTask(penalty="com").penalty == "com"  # no margin: a balance penalty is fine


def test_balance_weight_adds_the_balance_term_to_the_joint_limit_reward(task):
    """balance_weight x sum_t (CoM outside the foot)^2 as a fourth cost; the reward is minus the
    sum of the terms; 0 (the default) keeps the journal's three."""
    pose = torch.tensor([-0.3, 0.0, 0.0, 0.0], dtype=torch.float64)  # a static lean past the toe
    out = static_outcome(task, pose)
    ctx = torch.tensor([10.0, 2.0], dtype=torch.float64)
    weighted = ThrowingTask(balance_weight=500.0)
    terms = weighted.reward_terms(out, ctx)
    assert set(terms) == {"error", "penalty", "torque", "balance"}
    assert set(task.reward_terms(out, ctx)) == {"error", "penalty", "torque"}
    excess = task.centre_of_mass_x(out) - task.toe  # the CoM beyond the toe (m), every step
    assert float(excess.min()) > 0
    torch.testing.assert_close(terms["balance"], 500.0 * (excess**2).sum())
    torch.testing.assert_close(weighted.reward(out, ctx), task.reward(out, ctx) - terms["balance"])
    with pytest.raises(ConfigError, match="balance_weight"):
        ThrowingTask(balance_weight=-1.0)


def test_initial_policy_throws_about_5_m_and_violates_the_limits(task, initial_throws):
    ctx, omegas, out = initial_throws
    x = landing_x(out["ball"][:1])
    assert 3.5 < float(x) < 6.5
    flags = task.flags(out, ctx)
    assert float(flags["limits"][0]) == 1.0  # the ankle passes its dorsiflexion limit
    assert float(task.reward_terms(out, ctx)["penalty"][0]) > 0
    assert float(task.reward(out, ctx)[0]) < -100.0 * 3.0  # early rewards are bad


def test_node_data_shapes(task, initial_throws):
    ctx, omegas, out = initial_throws
    T, N = task.steps, 2
    data = task.training_data(ctx, omegas, out)
    assert sorted(data) == sorted(task.model_nodes)
    X, Y = data["dynamics"]
    assert X.shape == (N * T, 12) and Y.shape == (N * T, 8)
    torch.testing.assert_close(X[:T, :4], out["q"][0, :-1])
    torch.testing.assert_close(Y[:T, :4], out["q"][0, 1:])
    X, Y = data["release"]
    assert X.shape == (N, 8) and Y.shape == (N, 4)
    k = int(out["release"][0])
    torch.testing.assert_close(X[0], torch.cat([out["q"][0, k], out["qd"][0, k]]))
    torch.testing.assert_close(Y, out["ball"][:, 0])
    X, Y = data["flight"]
    assert X.ndim == 2 and X.shape[1] == 4 and X.shape == Y.shape and X.shape[0] >= N
    with pytest.raises(KeyError):
        task.node_data("nope", ctx, omegas, out)


def test_gpreps_smoke_run_on_throwing(tmp_path):
    """GPREPS end to end on throwing at a toy scale: real throws, the three GP nodes fitted,
    predicted roll-outs scored, REPS updates, evaluation on the 5 x 5 grid."""
    from gpreps.config import build_trainer

    small_gp = "{num_inducing: 15, approximation: fitc, iterations: 10}"
    cfg = compose_config(
        [
            "task=throwing",
            "task.substeps=1",  # one RK4 step per control period: the same code, less time
            "algorithm=gpreps",
            "logger=none",
            "trainer.progress=false",
            "trainer.max_episodes=6",
            "algorithm.initial_episodes=4",
            "algorithm.source.num_samples=30",
            "algorithm.source.num_trajectories=3",
            f"model.nodes.dynamics.gp={small_gp}",
            f"model.nodes.release.gp={small_gp}",
            f"model.nodes.flight.gp={small_gp}",
        ]
    )
    trainer = build_trainer(cfg, tmp_path / "run")
    before = trainer.policy.mean(trainer.task.eval_contexts()).clone()
    last = trainer.run()
    assert last["episode"] == 6
    updates = [m for m in trainer.metrics if m.get("samples")]
    assert [m["episode"] for m in updates] == [4, 5, 6]  # after the initial 4, then each throw
    for m in updates:
        assert m["samples"] == 30 and m["dropped_trajectories"] == 0
        assert m["fit_s"] > 0 and m["rollout_s"] > 0 and m["kl"] > 0
    for m in trainer.metrics:
        assert math.isfinite(m["eval_error"]) and 0.0 <= m["eval_fell_rate"] <= 1.0
        assert 0.0 <= m["eval_limits_rate"] <= 1.0 and m["eval_limit_violation"] >= 0
    after = trainer.policy.mean(trainer.task.eval_contexts())
    assert not torch.allclose(before, after)
    assert len(list((tmp_path / "run" / "episodes").glob("*.pt"))) == 6

    # gpreps-eval on the run: one row per target with the task's fall flag
    import csv

    from omegaconf import OmegaConf

    from gpreps.cli import evaluate

    (tmp_path / "run" / ".hydra").mkdir()
    OmegaConf.save(cfg, tmp_path / "run" / ".hydra" / "config.yaml")
    contexts = tmp_path / "targets.csv"
    contexts.write_text("target_x,target_y\n6.0,1.1\n14.5,1.2\n")
    evaluate([str(tmp_path / "run"), "--contexts", str(contexts), "--out", str(tmp_path / "o.csv")])
    rows = list(csv.DictReader(open(tmp_path / "o.csv")))
    assert [r["target_x"] for r in rows] == ["6.0", "14.5"]
    assert all(r["fell"] in ("0.0", "1.0") and float(r["error"]) >= 0 for r in rows)


# ------------------------------------------------ recalibration (issue #10)
def test_state_at_interpolates_within_the_control_step(task):
    x = torch.arange(12, dtype=torch.float64).reshape(1, 6, 2) ** 2  # (1, T+1 = 6, 2)
    step = torch.tensor([2.25], dtype=torch.float64)
    expected = 0.75 * x[0, 2] + 0.25 * x[0, 3]
    torch.testing.assert_close(task.state_at(x, step)[0], expected)
    torch.testing.assert_close(task.state_at(x, torch.tensor([5.0]).double())[0], x[0, 5])


def test_landing_is_continuous_in_the_release_time(task):
    """1 ms apart, the landing moves by about the same few centimetres each time (rounding t_r
    to the 20 ms control step moved it 0 m nineteen times and ~1 m once); the release state
    is the interpolated one."""
    om = task.initial_omega().expand(9, -1).clone()
    om[:, -1] = 0.75 + 0.001 * torch.arange(9, dtype=torch.float64)  # 0.750 .. 0.758 s
    out = task.simulate(torch.zeros(9, 2, dtype=torch.float64), om)
    x = landing_x(out["ball"])
    assert bool(torch.isfinite(x).all())
    steps = (x[1:] - x[:-1]).abs()
    assert float(steps.min()) > 0.01 and float(steps.max()) < 1.5 * float(steps.min()), steps
    k = 3  # t_r = 0.753 s = step 37.65
    xs = torch.cat([out["q"][k], out["qd"][k]], -1)
    x_rel = 0.35 * xs[37] + 0.65 * xs[38]
    torch.testing.assert_close(out["ball"][k, 0], task.hand_state(x_rel[:4], x_rel[4:]))
    torch.testing.assert_close(out["release"][k], torch.tensor(37.65).double())


def test_balance_measures_of_a_static_lean(task):
    """Held still, CoM = capture point = CoP (zero velocity, zero acceleration)."""
    pose = torch.tensor([-0.3, 0.0, 0.0, 0.0], dtype=torch.float64)
    out = static_outcome(task, pose)
    x_com = math.sin(0.3) * (17.5 * 0.25 + 17.5 * 0.75 + 26.5 * 1.5 + 8.5 * 2.5) / 70.0
    for measure in ("com", "capture_point", "cop"):
        exc = task.balance_excess(out, measure)
        torch.testing.assert_close(exc, torch.full_like(exc, x_com - task.toe))
    with pytest.raises(ConfigError, match="balance='zmp'"):
        ThrowingTask(balance="zmp")


def test_capture_point_of_a_moving_com(task):
    """Upright chain moving: capture point = x_com + xd_com / sqrt(g / y_com)."""
    q = torch.zeros(task.steps + 1, 4, dtype=torch.float64)
    qd = torch.zeros_like(q)
    qd[:, 0] = -0.5  # ankle rotating forward
    out = {"q": q, "qd": qd}
    m = torch.tensor([17.5, 17.5, 26.5, 8.5], dtype=torch.float64)
    h = torch.tensor([0.25, 0.75, 1.5, 2.5], dtype=torch.float64)
    y_com = float((m * h).sum() / m.sum())
    xd_com = 0.5 * y_com  # v = omega x r, all links rotate about the ankle
    expected = xd_com / math.sqrt(task.gravity / y_com)
    cp = task.capture_point(out)
    torch.testing.assert_close(cp, torch.full_like(cp, expected))


def test_the_fall_flags_and_metrics_of_the_initial_throw(task, initial_throws):
    """The arm swing alone unloads the foot (CoP outside); a forward lean of 0.4 rad moves the
    CoM out too: both flags are set, and the metrics report both excesses."""
    ctx, omegas, out = initial_throws
    assert float(task.flags(out, ctx)["cop_fell"][0]) == 1.0
    assert float(task.metrics(out, ctx)["cop_excess"][0]) > 0.5
    lean = ThrowingTask(demo_swing_amplitude=(0.0, 0.0, 0.4, 1.0))
    o = lean.simulate(ctx[:1], lean.initial_omega()[None])
    flags = lean.flags(o, ctx[:1])
    assert float(flags["fell"][0]) == 1.0 and float(flags["cop_fell"][0]) == 1.0
    assert float(lean.metrics(o, ctx[:1])["balance_excess"][0]) > 0.1  # CoM ~0.41 m, toe 0.2
    arm_only = ThrowingTask(demo_swing_amplitude=(0.0, 0.0, 0.0, 1.0))
    c = ctx[:1]
    o = arm_only.simulate(c, arm_only.initial_omega()[None])
    assert float(arm_only.flags(o, c)["fell"][0]) == 0.0  # CoM within +-0.05 m
    assert float(arm_only.flags(o, c)["cop_fell"][0]) == 1.0


def test_per_joint_initial_exploration(task):
    K = task.dmp.n_weights_per_dim
    scale = task.omega_scale([0.015, 0.015, 0.06, 0.45], 0.14)
    ref = task.omega_scale(1.0, 0.14)[:K]
    torch.testing.assert_close(scale[:K], 0.015 * ref)
    torch.testing.assert_close(scale[3 * K : 4 * K], 0.45 * ref)
    assert float(scale[-1]) == 0.14
    std = task.initial_policy().Sigma.diagonal().sqrt()
    torch.testing.assert_close(std, scale)
    with pytest.raises(ConfigError, match="initial_weight_std"):
        ThrowingTask(initial_weight_std=[0.1, 0.1])


def test_model_bias_diagnostic_on_a_tiny_gpreps_run(tmp_path, capsys):
    """experiments/throwing_model_bias.py refits a run's models and prints predicted beside
    true numbers, without writing into the run directory."""
    from omegaconf import OmegaConf

    from gpreps.config import build_trainer
    from tests.experiments import experiment

    small_gp = "{num_inducing: 8, approximation: fitc, iterations: 5}"
    overrides = [
        "task=throwing",
        "task.substeps=1",
        "algorithm=gpreps",
        "logger=none",
        "trainer.progress=false",
        "trainer.max_episodes=4",
        "algorithm.initial_episodes=3",
        "algorithm.source.num_samples=8",
        "algorithm.source.num_trajectories=2",
        f"model.nodes.dynamics.gp={small_gp}",
        f"model.nodes.release.gp={small_gp}",
        f"model.nodes.flight.gp={small_gp}",
    ]
    cfg = compose_config(overrides)
    run = tmp_path / "run"
    build_trainer(cfg, run).run()
    (run / ".hydra").mkdir()
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    before = sorted((p.relative_to(run), p.stat().st_mtime_ns) for p in run.rglob("*"))
    mod = experiment("throwing_model_bias")
    small = "model.nodes.dynamics.gp.num_inducing=6"
    args = ["--trajectories", "2", "--samples", "3", "--set", small]
    mod.main([str(run), *args])
    out = capsys.readouterr().out
    assert "4 episodes" in out and "simulator: reward" in out
    assert out.count("model (dynamics sample_scale") == 2
    corner = torch.tensor([13.0, 3.0])
    far = sum(bool((e.context >= corner).all()) for e in EpisodeStore(run / "episodes").episodes)
    assert f"far (2 targets, {far} real throws)" in out
    assert f"rest (23 targets, {4 - far} real throws)" in out
    # the within-target rank correlation is Spearman's
    import scipy.stats

    a, b = torch.randn(2, 7, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    rho = torch.corrcoef(torch.stack([mod._ranks(a), mod._ranks(b)]))[0, 1]
    assert float(rho) == pytest.approx(scipy.stats.spearmanr(a, b).statistic)
    assert sorted((p.relative_to(run), p.stat().st_mtime_ns) for p in run.rglob("*")) == before


def test_region_errors_split_the_grid_at_the_far_region(task):
    """error_far covers exactly the grid targets beyond [13, 3] m in x and y, error_near the
    rest; their nan-means weight back to the grid's mean error."""
    ctx = task.eval_contexts()
    omegas = task.initial_omega()[None].expand(len(ctx), -1).to(torch.float64)
    out = task.simulate(ctx, omegas)
    met = task.metrics(out, ctx)
    error = task.error(out, ctx)
    far = [(float(x), float(y)) for (x, y), e in zip(ctx, met["error_far"]) if not torch.isnan(e)]
    assert sorted(far) == [(15.0, 3.0), (15.0, 4.0)]  # 5 x 5 grid over [5, 15] x [0, 4]
    assert int(torch.isnan(met["error_near"]).sum()) == 2
    n_far = 2
    mean = (met["error_far"].nanmean() * n_far + met["error_near"].nansum()) / len(ctx)
    torch.testing.assert_close(mean, error.sum() / len(ctx))
    with pytest.raises(ConfigError, match="far_region"):
        ThrowingTask(far_region=(13.0,))


def test_yaml_holds_every_constant_with_the_code_defaults():
    import inspect
    from pathlib import Path

    yaml = pytest.importorskip("yaml")
    path = Path(__file__).resolve().parents[2] / "conf" / "task" / "throwing.yaml"
    cfg = yaml.safe_load(path.read_text())
    assert cfg.pop("_target_") == "gpreps.tasks.throwing.ThrowingTask"
    params = dict(inspect.signature(ThrowingTask.__init__).parameters)
    params.pop("self")
    assert set(cfg) == set(params)
    for name, value in cfg.items():
        default = params[name].default
        default = list(default) if isinstance(default, tuple) else default
        assert default == value, name


def test_release_noise_has_the_journals_std_and_comes_from_the_generator():
    """release_noise = alpha: the ball's state at release gets N(0, alpha^2 (7.5 cm, 7.5 cm,
    0.3 m/s, 0.3 m/s)^2) noise from the simulation's generator, or item k's from generator[k]
    (item_generators: the noisy task's batch is its items, so it is batch-executed too)."""
    # one RK4 step per control period (the noise is added at release, whatever the integration)
    clean, noisy = ThrowingTask(substeps=1), ThrowingTask(substeps=1, release_noise=0.5)
    assert clean.batch_execution and noisy.batch_execution and noisy.item_generators
    n = 400
    ctx = torch.zeros(n, 2, dtype=torch.float64) + torch.tensor([10.0, 2.0], dtype=torch.float64)
    om = clean.initial_omega().expand(n, -1)
    b_clean = clean.simulate(ctx[:1], om[:1])["ball"][0, 0]
    b = noisy.simulate(ctx, om, torch.Generator().manual_seed(0))["ball"][:, 0]
    z = (b - b_clean) / (0.5 * torch.tensor([0.075, 0.075, 0.3, 0.3], dtype=torch.float64))
    assert float(z.mean(0).abs().max()) < 4 / n**0.5
    assert float((z.std(0) - 1).abs().max()) < 0.15
    again = noisy.simulate(ctx, om, torch.Generator().manual_seed(0))["ball"][:, 0]
    torch.testing.assert_close(again, b, rtol=0, atol=0)
    with pytest.raises(ConfigError, match="release_noise"):
        ThrowingTask(release_noise=-1.0)
    # one generator per item: item k is what a batch of one draws from a generator of its seed
    gens = [torch.Generator().manual_seed(7 + k) for k in range(3)]
    batch = noisy.simulate(ctx[:3], om[:3], gens)
    for k in range(3):
        one, _ = noisy.execute(ctx[k], om[k], torch.Generator().manual_seed(7 + k))
        for field, v in one.items():
            torch.testing.assert_close(batch[field][k], v)  # up to the batch's round-off
    assert not torch.equal(batch["ball"][0], batch["ball"][1])  # each its own noise
    with pytest.raises(ShapeError, match="2 generators for a batch of shape"):
        noisy.simulate(ctx[:3], om[:3], gens[:2])


def test_noisy_throws_run_as_a_batch_and_store_what_one_by_one_would(tmp_path):
    """With release noise the real throws of an update run as one batch, each on its own
    generator: the stored episodes are those of the same run executed throw by throw
    (batch_execution off), up to the batch's round-off. (One batch: after a REPS update of a
    few episodes, round-off is enough to change the next policy.)"""
    from gpreps.config import build_trainer

    cfg = compose_config(
        [
            "task=throwing",
            "task.substeps=1",
            "task.release_noise=1.0",
            "algorithm=reps",
            "logger=none",
            "trainer.progress=false",
            "trainer.max_episodes=5",
            "algorithm.initial_episodes=5",
        ]
    )
    batched = build_trainer(cfg, tmp_path / "batched")
    calls = []
    batched.task.execute = lambda *a, _run=batched.task.execute: calls.append(1) or _run(*a)
    batched.run()
    assert len(calls) == 1  # the batch check's one throw alone, no episode executed alone
    single = build_trainer(cfg, tmp_path / "single")
    single.task.batch_execution = False
    single.run()
    a, b = batched.store.episodes, single.store.episodes
    assert len(a) == len(b) == 5
    for ea, eb in zip(a, b, strict=True):
        assert torch.equal(ea.omega, eb.omega) and ea.reward == pytest.approx(eb.reward, rel=1e-9)
        for field, v in ea.outcome.items():  # up to the batch's round-off
            torch.testing.assert_close(v, eb.outcome[field])
    balls = torch.stack([e.outcome["ball"][0] for e in a])
    clean = ThrowingTask(substeps=1).simulate(
        torch.stack([e.context for e in a]), torch.stack([e.omega for e in a])
    )["ball"][:, 0]
    assert bool(((balls - clean).abs() > 1e-3).all())  # every throw got its own release noise


def test_true_nodes_reproduce_the_simulator_through_the_rollout(task, initial_throws):
    """The simulator's own nodes in the graph: the rollout gives the simulated throw back."""
    from gpreps.models.graph import ForwardModelGraph

    ctx, omegas, out = initial_throws
    graph = ForwardModelGraph({n: task.true_node(n) for n in task.model_nodes})
    pred = task.rollout(graph, ctx, omegas, 2, torch.Generator().manual_seed(0))
    for k in ("q", "qd", "u", "ball"):
        torch.testing.assert_close(pred[k][:, 0], out[k], rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(pred[k][:, 1], out[k], rtol=1e-9, atol=1e-9)
    with pytest.raises(NotImplementedError, match="robot_model"):
        ThrowingTask(robot_model="tracking").true_node("dynamics")


def test_release_model_hand_learns_the_offset_from_the_hands_kinematics(task, initial_throws):
    """``release_model: hand``: the release node's target is b_0 minus the hand's state at t_r,
    zero for a noiseless release (the ball leaves from the hand), and the rollout adds the
    hand's state back: a release node that predicts a zero offset, with the simulator's other
    nodes, gives the simulated throw back (the chain's kinematics: tests/sim)."""
    from gpreps.models.graph import ForwardModelGraph, KnownNode

    ctx, omegas, out = initial_throws
    hand = ThrowingTask(release_model="hand")
    X, Y = hand.node_data("release", ctx, omegas, out)
    assert X.shape == (2, 8) and Y.shape == (2, 4)
    torch.testing.assert_close(Y, torch.zeros_like(Y), rtol=0, atol=1e-12)
    X0, Y0 = task.node_data("release", ctx, omegas, out)  # the paper's: the ball itself
    torch.testing.assert_close(X0, X)
    torch.testing.assert_close(Y0, out["ball"][:, 0])

    class ZeroOffset(KnownNode):
        def function(self, X):
            return torch.zeros(*X.shape[:-1], 4, dtype=X.dtype)

    nodes = {n: hand.true_node(n) for n in ("dynamics", "flight")}
    graph = ForwardModelGraph({**nodes, "release": ZeroOffset("release")})
    pred = hand.rollout(graph, ctx, omegas, 2, torch.Generator().manual_seed(0))
    torch.testing.assert_close(pred["ball"][:, 1], out["ball"], rtol=1e-9, atol=1e-9)
    with pytest.raises(NotImplementedError, match="release_model"):
        hand.true_node("release")
    with pytest.raises(ConfigError, match="release_model='kinematic'"):
        ThrowingTask(release_model="kinematic")


@pytest.mark.parametrize(
    "experiment, policy_features, samples",
    [
        ("throwing_model_updates", "linear", (500, 20)),
        ("throwing_model_updates_quadratic", "quadratic", (2000, 5)),
    ],
)
def test_the_model_update_experiments_compose(experiment, policy_features, samples):
    """conf/experiment/throwing_model_updates*: GPREPS on throwing, three model updates per real
    throw at a third of a nat of entropy each, 40 throws; the quadratic one adds its mean and
    its 2000 x 5 samples."""
    from tests.helpers import compose_config

    run = compose_config([f"experiment={experiment}"])
    assert run.task._target_.endswith("ThrowingTask")
    algo = run.algorithm
    assert algo.model_updates == 3 and algo.learner.max_entropy_loss == pytest.approx(0.333)
    assert algo.episodes_per_update == 1 and run.trainer.max_episodes == 40
    assert algo.learner.policy_features == policy_features
    assert (algo.source.num_samples, algo.source.num_trajectories) == samples


def test_the_within_limits_experiment_is_its_override_list():
    """conf/experiment/throwing_within_limits composes to the override list its page names."""
    run = compose_config(["experiment=throwing_within_limits"])
    listed = compose_config(
        [
            "experiment=throwing_model_updates_quadratic",
            "algorithm.learner.features=quadratic",
            "task.penalty_margin=[0.05,0.5]",
            "task.balance_weight=10000",
        ]
    )
    assert run == listed
    task = instantiate(run.task)
    assert task.balance_weight == 10000.0
    assert task.penalty_margin.tolist() == [0.05] * 4 + [0.5] * 4


def test_the_accurate_models_experiment_is_its_override_list():
    """conf/experiment/throwing_accurate_models composes to throwing_within_limits plus the
    three model overrides its page names, and the dynamics node it builds propagates the mean."""
    run = compose_config(["experiment=throwing_accurate_models"])
    listed = compose_config(
        [
            "experiment=throwing_within_limits",
            "task.release_model=hand",
            "model.nodes.dynamics.sample_scale=0.0",
            "model.nodes.dynamics.gp.num_inducing=300",
        ]
    )
    assert run == listed
    graph = instantiate(run.model)
    assert graph["dynamics"].sample_scale == 0.0
    assert instantiate(run.task).release_model == "hand"


@pytest.mark.parametrize(
    "experiment, base, override",
    [
        ("throwing_rbf_value", "throwing_accurate_models", "algorithm.learner.features=rbf"),
        (
            "throwing_more_pseudo_inputs",
            "throwing_rbf_value",
            "model.nodes.dynamics.gp.num_inducing=500",
        ),
    ],
)
def test_the_later_experiments_are_their_override_lists(experiment, base, override):
    """conf/experiment/throwing_rbf_value is throwing_accurate_models with the value function of
    bumps, throwing_more_pseudo_inputs that with a 500-pseudo-input dynamics GP; what each adds
    is built (the learner's 25 bumps over the 2-D target, the GP's 500 pseudo inputs)."""
    run = compose_config([f"experiment={experiment}"])
    assert run == compose_config([f"experiment={base}", override])
    learner = instantiate(run.algorithm.learner)
    assert learner.features.kind == "rbf" and learner.features.num_features(2) == 25
    gp = instantiate(run.model)["dynamics"].gp_factory(name="dynamics")
    assert gp.num_inducing == (500 if experiment == "throwing_more_pseudo_inputs" else 300)
