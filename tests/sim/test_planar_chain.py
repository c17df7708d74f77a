"""Tests of gpreps.sim.planar_chain: PyBullet cross-check, energy, hand-checked statics."""

from __future__ import annotations

import math

import pytest
import torch

from gpreps.errors import ConfigError, ShapeError
from gpreps.sim.planar_chain import PlanarChain
from tests.sim.urdf import planar_chain_urdf

LENGTHS = [0.5, 0.5, 1.0, 1.0]  # the throwing robot (paper)
MASSES = [17.5, 17.5, 26.5, 8.5]
G = 9.81


@pytest.fixture(scope="module")
def chain() -> PlanarChain:
    return PlanarChain(LENGTHS, MASSES, gravity=G)


def _rand(*shape, seed=0):
    return torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------ energy
def test_energy_drift_below_0p1_percent_over_2s(chain):
    """Free fall from slightly off upright, no torque, no damping, the task's dt = 0.01 s with
    the default RK4 x 4 substeps. Measured: 0.02 % of the initial energy (769 J); 3 substeps
    give 0.07 %, 2 give 0.5 %."""
    q = torch.tensor(
        [[0.05, -0.02, 0.03, 0.01], [-0.03, 0.02, 0.0, 0.04], [0.01, 0.0, 0.0, 0.0]],
        dtype=torch.float64,
    )
    qd = torch.zeros_like(q)
    tau = torch.zeros_like(q)
    e0 = chain.energy(q, qd)
    qs, qds = [], []
    for _ in range(200):
        q, qd = chain.step(q, qd, tau, 0.01)
        qs.append(q)
        qds.append(qd)
    qs, qds = torch.stack(qs), torch.stack(qds)  # (T, 3, 4)
    drift = (chain.energy(qs, qds) - e0).abs().max(0).values
    ke_max = chain.kinetic_energy(qs, qds).max(0).values
    assert bool((ke_max > 0.5 * e0).all())  # it really fell: a violent test
    assert bool((drift / e0.abs() < 1e-3).all()), (drift / e0.abs()).tolist()


def test_semi_implicit_euler_runs_and_rk4_beats_it(chain):
    q0 = torch.tensor([0.05, -0.02, 0.03, 0.01], dtype=torch.float64)
    out = {}
    for method in ("rk4", "semi_implicit_euler"):
        q, qd = q0.clone(), torch.zeros(4, dtype=torch.float64)
        for _ in range(30):
            q, qd = chain.step(q, qd, torch.zeros(4, dtype=torch.float64), 0.01, 2, method)
        out[method] = (chain.energy(q, qd) - chain.energy(q0, torch.zeros_like(q0))).abs()
    assert out["rk4"] < out["semi_implicit_euler"]


# ---------------------------------------------------------------- PyBullet check
@pytest.fixture(scope="module")
def bullet(tmp_path_factory):
    p = pytest.importorskip("pybullet")
    cid = p.connect(p.DIRECT)
    p.setGravity(0, -G, 0, physicsClientId=cid)
    bodies = {}

    def load(lengths, masses):
        key = (tuple(lengths), tuple(masses))
        if key not in bodies:
            path = tmp_path_factory.mktemp("urdf") / "chain.urdf"
            path.write_text(planar_chain_urdf(lengths, masses))
            bodies[key] = p.loadURDF(
                str(path),
                useFixedBase=True,
                flags=p.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        return bodies[key]

    yield p, cid, load
    p.disconnect(cid)


@pytest.mark.pybullet
@pytest.mark.parametrize(
    "lengths,masses",
    [(LENGTHS, MASSES), ([0.3, 0.7, 0.4], [2.0, 5.0, 1.0]), ([1.2], [3.0])],
)
def test_mass_matrix_and_inverse_dynamics_match_pybullet(bullet, lengths, masses):
    p, cid, load = bullet
    body = load(lengths, masses)
    n = len(lengths)
    assert p.getNumJoints(body, physicsClientId=cid) == n
    chain = PlanarChain(lengths, masses, gravity=G)
    for seed in range(5):
        q, qd, qdd = (2.0 * _rand(n, seed=10 * seed + k) for k in range(3))
        M_pb = torch.tensor(
            p.calculateMassMatrix(body, q.tolist(), physicsClientId=cid), dtype=torch.float64
        )
        tau_pb = torch.tensor(
            p.calculateInverseDynamics(
                body, q.tolist(), qd.tolist(), qdd.tolist(), physicsClientId=cid
            ),
            dtype=torch.float64,
        )
        M = chain.mass_matrix(q)
        tau = chain.inverse_dynamics(q, qd, qdd)
        # observed agreement ~1e-13 N m
        torch.testing.assert_close(M, M_pb.double(), atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(tau, tau_pb.double(), atol=1e-8, rtol=1e-9)
        zero = [0.0] * n
        g_pb = p.calculateInverseDynamics(body, q.tolist(), zero, zero, physicsClientId=cid)
        torch.testing.assert_close(
            chain.gravity_torques(q), torch.tensor(g_pb, dtype=torch.float64), atol=1e-8, rtol=1e-9
        )


# ------------------------------------------------------------- consistency checks
@pytest.mark.parametrize("n", [1, 4, 8])  # n = 8 takes the LAPACK solve path
def test_forward_of_inverse_dynamics_is_identity(n):
    lengths = (LENGTHS * 2)[:n]
    chain = PlanarChain(lengths, (MASSES * 2)[:n], damping=torch.linspace(0, 2, n))
    q, qd, qdd = _rand(7, n, seed=1), _rand(7, n, seed=2), _rand(7, n, seed=3)
    tau = chain.inverse_dynamics(q, qd, qdd)
    torch.testing.assert_close(chain.forward_dynamics(q, qd, tau), qdd, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(
        chain.inverse_dynamics(q, qd, chain.forward_dynamics(q, qd, tau)), tau
    )


def test_mass_matrix_symmetric_positive_definite(chain):
    M = chain.mass_matrix(_rand(10, 4, seed=4))
    torch.testing.assert_close(M, M.transpose(-1, -2))
    assert bool((torch.linalg.eigvalsh(M) > 0).all())


def test_gravity_torques_are_potential_gradient(chain):
    q = _rand(4, seed=5).requires_grad_(True)
    (grad,) = torch.autograd.grad(chain.potential_energy(q), q)
    torch.testing.assert_close(chain.gravity_torques(q.detach()), grad)
    torch.testing.assert_close(
        chain.bias_forces(q.detach(), torch.zeros(4, dtype=torch.float64)), grad
    )


def test_tip_velocity_is_jacobian_times_qd(chain):
    q, qd = _rand(4, seed=6), _rand(4, seed=7)
    J = torch.autograd.functional.jacobian(chain.tip_position, q)
    torch.testing.assert_close(chain.tip_velocity(q, qd), J @ qd)
    Jc = torch.autograd.functional.jacobian(chain.com_positions, q)  # (n, 2, n)
    torch.testing.assert_close(chain.com_jacobians(q), Jc)


def test_kinematics_upright():
    chain = PlanarChain(LENGTHS, MASSES)
    pts = chain.forward_kinematics(torch.zeros(4, dtype=torch.float64))
    expected = torch.tensor([[0, 0], [0, 0.5], [0, 1.0], [0, 2.0], [0, 3.0]], dtype=torch.float64)
    torch.testing.assert_close(pts, expected)
    # q_1 = +90 deg leans the chain to -x (counter-clockwise positive)
    tip = chain.tip_position(torch.tensor([math.pi / 2, 0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(tip, torch.tensor([-3.0, 0.0], dtype=torch.float64))


# ------------------------------------------------------ ground reaction, by hand
def test_ground_reaction_upright_at_rest(chain):
    z = torch.zeros(4, dtype=torch.float64)
    fx, fy, tau = chain.ground_reaction(z, z, z)
    weight = sum(MASSES) * G  # 686.7 N
    torch.testing.assert_close(fy, torch.tensor(weight, dtype=torch.float64))
    assert abs(float(fx)) < 1e-12 and abs(float(tau)) < 1e-12
    assert abs(float(chain.centre_of_pressure(z, z, z))) < 1e-12


def test_ground_reaction_static_leaning_two_links_by_hand():
    # Two unit rods of 1 kg, the first horizontal along +x (q1 = -90 deg), the second in line:
    # CoMs at x = 0.5 and 1.5, x_com = 1.0, weight W = 2 g. Held still, the ankle must supply
    # tau = W * x_com = 19.62 N m (counter-clockwise) and the CoP lies under the CoM at +1.0.
    chain = PlanarChain([1.0, 1.0], [1.0, 1.0], gravity=G)
    q = torch.tensor([-math.pi / 2, 0.0], dtype=torch.float64)
    z = torch.zeros(2, dtype=torch.float64)
    fx, fy, tau = chain.ground_reaction(q, z, z)
    assert abs(float(fx)) < 1e-12
    assert float(fy) == pytest.approx(2 * G, rel=1e-12)
    assert float(tau) == pytest.approx(2 * G * 1.0, rel=1e-12)
    assert float(chain.centre_of_pressure(q, z, z)) == pytest.approx(1.0, rel=1e-12)
    # the static ankle torque is the first gravity torque (what a controller must hold)
    assert float(chain.gravity_torques(q)[0]) == pytest.approx(2 * G, rel=1e-12)
    # an ankle 0.1 m above the sole: no horizontal force, so the CoP does not move
    assert float(chain.centre_of_pressure(q, z, z, ankle_height=0.1)) == pytest.approx(1.0)


def test_ground_reaction_static_general_equals_weight_times_com(chain):
    q = torch.tensor([-0.2, 0.1, 0.05, -0.1], dtype=torch.float64)
    z = torch.zeros(4, dtype=torch.float64)
    # x_com by hand from the absolute angles theta = cumsum(q)
    th = [sum(q[: i + 1].tolist()) for i in range(4)]
    x, xs = 0.0, []
    for l, t in zip(LENGTHS, th, strict=True):
        xs.append(x - 0.5 * l * math.sin(t))
        x -= l * math.sin(t)
    x_com = sum(m * xc for m, xc in zip(MASSES, xs, strict=True)) / sum(MASSES)
    fx, fy, tau = chain.ground_reaction(q, z, z)
    assert float(tau) == pytest.approx(sum(MASSES) * G * x_com, rel=1e-12)
    assert float(chain.centre_of_pressure(q, z, z)) == pytest.approx(x_com, rel=1e-12)


def test_ground_reaction_spinning_rod_by_hand():
    # One rod (m = 2, l = 1) upright spinning at omega = 3 rad/s: the CoM accelerates towards
    # the pivot at omega^2 l / 2, so F_y = m (g - omega^2 l / 2), F_x = 0 and no moment.
    chain = PlanarChain([1.0], [2.0], gravity=G)
    fx, fy, tau = chain.ground_reaction(
        torch.zeros(1, dtype=torch.float64),
        torch.tensor([3.0], dtype=torch.float64),
        torch.zeros(1, dtype=torch.float64),
    )
    assert float(fy) == pytest.approx(2.0 * (G - 9.0 * 0.5), rel=1e-12)
    assert abs(float(fx)) < 1e-12 and abs(float(tau)) < 1e-12
    # angular acceleration alpha about the pivot needs tau = (m l^2 / 3) alpha
    _, _, tau = chain.ground_reaction(
        torch.zeros(1, dtype=torch.float64),
        torch.zeros(1, dtype=torch.float64),
        torch.tensor([1.5], dtype=torch.float64),
    )
    assert float(tau) == pytest.approx(2.0 / 3.0 * 1.5, rel=1e-12)


def test_base_moment_equals_first_joint_torque(chain):
    q, qd, qdd = _rand(6, 4, seed=8), _rand(6, 4, seed=9), _rand(6, 4, seed=10)
    _, _, tau_base = chain.ground_reaction(q, qd, qdd)
    torch.testing.assert_close(tau_base, chain.inverse_dynamics(q, qd, qdd)[..., 0])


# ------------------------------------------------------------------ batching
def test_batched_equals_per_item_loop(chain):
    shape = (2, 3)
    q, qd, u = _rand(*shape, 4, seed=11), _rand(*shape, 4, seed=12), 50 * _rand(*shape, 4, seed=13)
    qdd = chain.forward_dynamics(q, qd, u)
    M = chain.mass_matrix(q)
    fx, fy, tb = chain.ground_reaction(q, qd, qdd)
    cop = chain.centre_of_pressure(q, qd, qdd)
    q1, qd1 = chain.step(q, qd, u, 0.01)
    pts = chain.forward_kinematics(q)
    energy = chain.energy(q, qd)
    for i in range(shape[0]):
        for j in range(shape[1]):
            a, b, c = q[i, j], qd[i, j], u[i, j]
            torch.testing.assert_close(qdd[i, j], chain.forward_dynamics(a, b, c))
            torch.testing.assert_close(M[i, j], chain.mass_matrix(a))
            gi = chain.ground_reaction(a, b, qdd[i, j])
            torch.testing.assert_close(torch.stack([fx[i, j], fy[i, j], tb[i, j]]), torch.stack(gi))
            torch.testing.assert_close(cop[i, j], chain.centre_of_pressure(a, b, qdd[i, j]))
            s = chain.step(a, b, c, 0.01)
            torch.testing.assert_close(q1[i, j], s[0])
            torch.testing.assert_close(qd1[i, j], s[1])
            torch.testing.assert_close(pts[i, j], chain.forward_kinematics(a))
            torch.testing.assert_close(energy[i, j], chain.energy(a, b))


def test_float32_follows_input(chain):
    q = _rand(3, 4, seed=14).float()
    qdd = chain.forward_dynamics(q, torch.zeros_like(q), torch.zeros_like(q))
    assert qdd.dtype == torch.float32
    ref = chain.forward_dynamics(q.double(), torch.zeros(3, 4).double(), torch.zeros(3, 4).double())
    torch.testing.assert_close(qdd.double(), ref, atol=1e-3, rtol=1e-4)


def test_errors(chain):
    with pytest.raises(ShapeError, match="q"):
        chain.mass_matrix(torch.zeros(3))
    with pytest.raises(ConfigError, match="masses"):
        PlanarChain([1.0, 1.0], [1.0])
    with pytest.raises(ConfigError, match="lengths"):
        PlanarChain([1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ConfigError, match="substeps"):
        chain.step(torch.zeros(4), torch.zeros(4), torch.zeros(4), 0.01, substeps=0)
    with pytest.raises(ConfigError, match="method"):
        chain.step(torch.zeros(4), torch.zeros(4), torch.zeros(4), 0.01, method="euler")
