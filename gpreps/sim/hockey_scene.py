"""The robot-hockey scene: a KUKA iiwa with a racket and two pucks on a floor, in PyBullet.

Layout (world frame: z up, the robot's base at the origin on the floor ``z = 0``):

* the robot: ``robot_urdf`` (default ``kuka_iiwa/model.urdf`` of ``pybullet_data``), fixed base,
  with a *racket* added as a child link of ``flange_link`` by a fixed joint: the URDF is read
  once, the racket link appended and the mesh paths made absolute, written to a temporary file
  and loaded (a fixed joint is rigid, unlike a constraint). The racket link's frame is the
  centre of the blade, ``racket_offset`` m along the flange's z axis; the blade is a box of
  ``racket_size = [thickness, width, height]`` along the flange's (x, y, z), so with the flange
  axis pointing down the blade is a vertical paddle whose face normal is the flange's x axis.
* the floor: a frictionless plane (restitution ``floor_restitution``) that carries the pucks.
  The robot does not collide with it (the arm reaches down near its base; the racket sweeps
  just above the floor): only the pucks do.
* two pucks, flat cylinders (``puck_radius``, ``puck_height``, ``puck_mass``) standing on the
  floor: the *shooter* at ``shooter_start`` (in reach) and the *target*, placed per episode.
  Contacts between bodies combine their coefficients as Bullet does: friction ``mu_a * mu_b``,
  restitution ``e_a * e_b`` (puck-puck friction ``puck_contact_friction^2`` and restitution
  ``puck_restitution^2``, racket-puck ``racket_friction * puck_contact_friction`` and
  ``racket_restitution * puck_restitution``).

  Sliding friction is Coulomb's law applied as a force at the puck's centre each time step,
  ``-puck_friction * m g v / |v|`` (a puck slower than ``puck_friction g dt`` is stopped), and
  a puck's horizontal moments of inertia are ``puck_tilt_inertia`` times a cylinder's. Both keep
  a struck puck flat and its path straight: with PyBullet's own floor friction and the true
  inertia, a racket contact at the rim (GJK picks one point of the line contact) tips the
  puck, and with a large inertia alone the friction of the four floor contact points (an
  arbitrary pressure distribution) makes it spin and curve (measured in docs/design/hockey.md).
  Spin decays with ``puck_angular_damping`` (1/s).

Simulation: DIRECT mode (no rendering), fixed ``time_step`` and ``solver_iterations`` (no
early exit on the residual), sleeping disabled. Contacts have no penetration push-out
(``contactERP = 0``) and the racket and pucks no speculative contacts (contact processing
threshold 0): so an impact's impulse is the restitution law's, the same whatever the depth at
which the time step found it (with PyBullet's defaults the shooter's speed and the target's
travel depend on the sub-step phase of the hit: docs/design/hockey.md).

Reset: everything is loaded once and settles for ``settle_steps`` time steps (the arm holding
``q_start``, the pucks sinking into their contact margin); :meth:`HockeyScene.run` restores
the state saved then (``restoreState``), puts the target puck at its start with
``resetBasePositionAndOrientation`` and runs one episode, so the same inputs always give the
same outcome, whatever ran before (tested; letting the idle arm sleep after its movement broke
this: restoreState does not reset all of a sleeping multibody's caches).

Pucks' world: once the movement is over and the robot is more than ``handoff_clearance`` from
both pucks, the pucks' states (pose and velocity) move to a second client holding the same
floor and pucks without the robot, where the episode ends (a time step there costs a third;
the result moves by < 1 mm, tested).

Control: the robot starts at rest at ``q_start``. Each time step ``n`` of the movement the
joints' position motors (``POSITION_CONTROL`` with ``position_gain`` and ``velocity_gain``,
``forces`` = the URDF's effort limits) get the desired position ``q_des[n]`` and the velocity
``(q_des[n + 1] - q_des[n]) / time_step`` (so an arm exactly on the trajectory stays on it);
the desired positions are first clipped to the joint limits shrunk by ``joint_margin`` and the
velocities to the URDF's velocity limits (``clipped`` in the result says whether either was
needed). After the movement the arm holds its last desired position.

Recording, every ``record_every`` time steps (``record_dt = record_every * time_step``): the
pucks' planar states ``(x, y, vx, vy)``; during the movement also the joint positions and
velocities, the blade centre's position and velocity and the lowest point of the blade; per
recording interval whether the
racket (any robot link) touched the shooter and whether the pucks touched (PyBullet's contact
points after each time step). Once the movement is over and both pucks are at rest (planar
speed below ``rest_speed``) the simulation stops and the last sample is repeated to the end
(a function of the state, so still deterministic).

pybullet is imported here only (lazily, when a scene is built), so that ``import gpreps`` does
not need it: it is an optional dependency (``gpreps[hockey]``).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gpreps.errors import ConfigError

__all__ = ["HockeyScene", "SceneResult", "import_pybullet", "resolve_urdf"]


@contextlib.contextmanager
def _quiet_fds():
    """Send the process's file descriptors 1 and 2 to /dev/null for the block: pybullet's C
    code prints "pybullet build time: ..." on import straight to fd 2 (past sys.stderr), a
    stray line in a user's output and progress. Python exceptions still propagate."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(1), os.dup(2)]
    except (OSError, ValueError):  # no real fds (an embedded interpreter): nothing to hide
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
    finally:
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)


def import_pybullet():
    """``(pybullet, pybullet_data)``, or a one-line ConfigError saying how to install them.
    pybullet's build-time line on import goes to /dev/null (`_quiet_fds`)."""
    try:
        with _quiet_fds():
            import pybullet
            import pybullet_data
    except ImportError as e:
        raise ConfigError(
            f"the hockey scene needs pybullet ({e}); install it with pip install 'gpreps[hockey]'"
        ) from e
    return pybullet, pybullet_data


def resolve_urdf(path: str) -> str:
    """The absolute path of ``path``: as given if absolute (or relative to the working
    directory and existing), else inside ``pybullet_data``. One-line ConfigError naming the
    file if it does not exist."""
    if os.path.isabs(path) or os.path.exists(path):
        full = os.path.abspath(path)
    else:
        _, pybullet_data = import_pybullet()
        full = os.path.join(pybullet_data.getDataPath(), path)
    if not os.path.isfile(full):
        raise ConfigError(f"robot_urdf: {full} not found (robot_urdf={path!r})")
    return full


def _floats(name: str, value, n: int) -> list[float]:
    v = [float(x) for x in value]
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise ConfigError(f"{name}={list(value)!r} must be {n} finite numbers")
    return v


def _positive(name: str, value) -> float:
    v = float(value)
    if not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"{name}={value!r} must be a finite number > 0")
    return v


def _non_negative(name: str, value) -> float:
    v = float(value)
    if not (v >= 0 and math.isfinite(v)):
        raise ConfigError(f"{name}={value!r} must be a finite number >= 0")
    return v


@dataclass
class SceneResult:
    """One episode, as numpy arrays (``Tr = record_steps``, ``Ta = arm_records - 1``).

    Attributes:
        shooter, target: ``(Tr + 1, 4)`` planar puck states ``(x, y, vx, vy)``.
        q, qd: ``(Ta + 1, 7)`` joint positions and velocities during the movement.
        racket: ``(Ta + 1, 6)`` the blade centre's position and velocity.
        contact: ``(Tr, 2)`` in {0, 1}: in recording interval k (after sample k, up to and
            including sample k + 1) the robot touched the shooter (column 0) / the pucks
            touched (column 1).
        clipped: whether the desired trajectory left the joint position or velocity limits.
        tilt: the largest tilt (rad) of either puck's axis from the vertical.
        blade_low: the lowest height (m) of the blade's lowest corner during the movement
            (negative: it went through the floor, which the robot does not collide with).
        sim_steps: time steps actually simulated (fewer than all when the pucks came to rest).
    """

    shooter: np.ndarray
    target: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    racket: np.ndarray
    contact: np.ndarray
    clipped: bool
    tilt: float
    blade_low: float
    sim_steps: int


class HockeyScene:
    """The PyBullet scene of the hockey task (module docstring). Every constant comes from the
    task YAML; nothing connects to PyBullet until the first :meth:`run` (or :meth:`connect`)."""

    def __init__(
        self,
        robot_urdf: str = "kuka_iiwa/model.urdf",
        flange_link: str = "lbr_iiwa_link_7",
        racket_offset: float = 0.17,
        racket_size: Sequence[float] = (0.02, 0.16, 0.06),
        racket_mass: float = 0.3,
        racket_friction: float = 0.5,
        racket_restitution: float = 0.8,
        puck_radius: float = 0.04,
        puck_height: float = 0.03,
        puck_mass: float = 0.17,
        puck_friction: float = 0.1,
        puck_contact_friction: float = 0.2,
        puck_restitution: float = 0.9,
        puck_angular_damping: float = 0.5,
        puck_tilt_inertia: float = 1000.0,
        floor_restitution: float = 0.0,
        shooter_start: Sequence[float] = (0.5, -0.4),
        q_start: Sequence[float] = (0.0,) * 7,
        gravity: float = 9.81,
        time_step: float = 0.005,
        solver_iterations: int = 30,
        position_gain: float = 0.3,
        velocity_gain: float = 1.0,
        joint_margin: float = 0.02,
        record_every: int = 2,
        rest_speed: float = 1e-3,
        settle_steps: int = 100,
        handoff_clearance: float = 0.05,
    ) -> None:
        self._cid: int | None = None
        self._cid2: int | None = None
        self._cid3: int | None = None  # the rendering client (render), made on first use
        self._p = None
        self.urdf_path = resolve_urdf(robot_urdf)
        self.flange_link = str(flange_link)
        self.racket_offset = float(racket_offset)
        self.racket_size = [
            _positive("racket_size", v) for v in _floats("racket_size", racket_size, 3)
        ]
        self.racket_mass = _positive("racket_mass", racket_mass)
        self.racket_friction = _non_negative("racket_friction", racket_friction)
        self.racket_restitution = _non_negative("racket_restitution", racket_restitution)
        self.puck_radius = _positive("puck_radius", puck_radius)
        self.puck_height = _positive("puck_height", puck_height)
        self.puck_mass = _positive("puck_mass", puck_mass)
        self.puck_friction = _non_negative("puck_friction", puck_friction)
        self.puck_contact_friction = _non_negative("puck_contact_friction", puck_contact_friction)
        self.puck_restitution = _non_negative("puck_restitution", puck_restitution)
        self.puck_angular_damping = _non_negative("puck_angular_damping", puck_angular_damping)
        self.puck_tilt_inertia = _positive("puck_tilt_inertia", puck_tilt_inertia)
        self.floor_restitution = _non_negative("floor_restitution", floor_restitution)
        self.shooter_start = _floats("shooter_start", shooter_start, 2)
        self.q_start = _floats("q_start", q_start, 7)
        self.gravity = _non_negative("gravity", gravity)
        self.time_step = _positive("time_step", time_step)
        if int(solver_iterations) < 1:
            raise ConfigError(f"solver_iterations={solver_iterations!r} must be >= 1")
        self.solver_iterations = int(solver_iterations)
        self.position_gain = _non_negative("position_gain", position_gain)
        self.velocity_gain = _non_negative("velocity_gain", velocity_gain)
        self.joint_margin = _non_negative("joint_margin", joint_margin)
        if int(record_every) < 1:
            raise ConfigError(f"record_every={record_every!r} must be >= 1")
        self.record_every = int(record_every)
        self.rest_speed = _non_negative("rest_speed", rest_speed)
        if int(settle_steps) < 0:
            raise ConfigError(f"settle_steps={settle_steps!r} must be >= 0")
        self.settle_steps = int(settle_steps)
        self.handoff_clearance = _non_negative("handoff_clearance", handoff_clearance)
        self.urdf_text = self._robot_with_racket()

    # -- the robot description ------------------------------------------------------------
    def _robot_with_racket(self) -> str:
        """The robot URDF with the racket link appended and absolute mesh paths."""
        with open(self.urdf_path, encoding="utf-8") as f:
            text = f.read()
        if f'<link name="{self.flange_link}"' not in text:
            raise ConfigError(f"flange_link={self.flange_link!r} is not a link of {self.urdf_path}")
        folder = os.path.dirname(self.urdf_path)

        def absolute(m: re.Match) -> str:
            name = m.group(1)
            if os.path.isabs(name) or "://" in name:
                return m.group(0)
            return f'filename="{os.path.join(folder, name)}"'

        text = re.sub(r'filename="([^"]+)"', absolute, text)
        tx, ty, tz = self.racket_size
        m = self.racket_mass
        ixx, iyy, izz = (
            m * (ty**2 + tz**2) / 12,
            m * (tx**2 + tz**2) / 12,
            m * (tx**2 + ty**2) / 12,
        )
        racket = f"""
  <joint name="racket_joint" type="fixed">
    <parent link="{self.flange_link}"/>
    <child link="racket"/>
    <origin rpy="0 0 0" xyz="0 0 {self.racket_offset!r}"/>
  </joint>
  <link name="racket">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <mass value="{m!r}"/>
      <inertia ixx="{ixx!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" izz="{izz!r}"/>
    </inertial>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <geometry><box size="{tx!r} {ty!r} {tz!r}"/></geometry>
    </collision>
  </link>
</robot>"""
        end = text.rfind("</robot>")
        if end < 0:
            raise ConfigError(f"robot_urdf: {self.urdf_path} has no </robot> tag")
        return text[:end] + racket + text[end + len("</robot>") :]

    def kinematic_chain(self, dtype=None):
        """The pytorch-kinematics serial chain from the base to the racket (blade centre)."""
        try:
            import pytorch_kinematics as pk
        except ImportError as e:
            raise ConfigError(
                f"the hockey task needs pytorch-kinematics ({e}); install it with pip install "
                "'gpreps[hockey]'"
            ) from e
        import torch

        chain = pk.build_serial_chain_from_urdf(self.urdf_text, "racket")
        return chain.to(dtype=dtype or torch.float64)

    # -- PyBullet ------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._cid is not None

    def connect(self) -> None:
        """Connect two DIRECT clients (the full scene, and the floor with the pucks alone),
        load everything once, let it settle and save the states."""
        if self._cid is not None:
            return
        p, _ = import_pybullet()
        self._p = p
        self._cid = self._world()
        self._cid2 = self._world()
        kw = {"physicsClientId": self._cid}
        # the robot (with the racket) from a temporary file
        with tempfile.TemporaryDirectory(prefix="gpreps_hockey_") as tmp:
            path = os.path.join(tmp, "robot_with_racket.urdf")
            with open(path, "w", encoding="utf-8") as f:
                f.write(self.urdf_text)
            self.robot = p.loadURDF(
                path, [0, 0, 0], useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, **kw
            )
        joints, lo, hi, vmax, fmax = [], [], [], [], []
        self.racket_link = -1
        for j in range(p.getNumJoints(self.robot, **kw)):
            info = p.getJointInfo(self.robot, j, **kw)
            if info[2] == p.JOINT_REVOLUTE:
                joints.append(j)
                lo.append(info[8])
                hi.append(info[9])
                fmax.append(info[10])
                vmax.append(info[11])
            if info[12].decode() == "racket":
                self.racket_link = j
        if len(joints) != 7:
            self.close()
            raise ConfigError(
                f"robot_urdf: {self.urdf_path} has {len(joints)} revolute joints, expected 7"
            )
        self.joints = joints
        self.lower = np.array(lo) + self.joint_margin
        self.upper = np.array(hi) - self.joint_margin
        self.max_velocity = np.array(vmax)
        self.max_force = list(fmax)
        self.floor, self.shooter, self.target = self._floor_and_pucks(self._cid)
        for link in range(-1, p.getNumJoints(self.robot, **kw)):
            p.setCollisionFilterPair(self.robot, self.floor, link, -1, 0, **kw)
            p.changeDynamics(
                self.robot,
                link,
                activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                linearDamping=0.0,
                angularDamping=0.0,
                **kw,
            )
        p.changeDynamics(
            self.robot,
            self.racket_link,
            lateralFriction=self.racket_friction,
            restitution=self.racket_restitution,
            contactProcessingThreshold=0.0,
            **kw,
        )
        for j, q in zip(self.joints, self.q_start):
            p.resetJointState(self.robot, j, q, 0.0, **kw)
        self.hold(self.q_start)
        for _ in range(self.settle_steps):
            p.stepSimulation(**kw)
        pose = p.getBasePositionAndOrientation(self.target, **kw)
        self._target_z, self._target_orn = pose[0][2], pose[1]
        self._state = p.saveState(**kw)
        # the pucks' world: the same floor and pucks, settled the same way
        _, *self._pucks2 = self._floor_and_pucks(self._cid2)
        for _ in range(self.settle_steps):
            p.stepSimulation(physicsClientId=self._cid2)
        self._state2 = p.saveState(physicsClientId=self._cid2)

    def _world(self) -> int:
        """A new DIRECT client with gravity and the solver settings."""
        p = self._p
        cid = p.connect(p.DIRECT)
        p.setGravity(0, 0, -self.gravity, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.time_step,
            numSolverIterations=self.solver_iterations,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            contactERP=0.0,  # no penetration push-out: a racket or puck impulse is the same
            solverResidualThreshold=0.0,  # whatever the depth the contact is found at
            physicsClientId=cid,
        )
        return cid

    def _floor_and_pucks(self, cid: int) -> tuple[int, int, int]:
        """Create the floor, the shooter (at ``shooter_start``) and the target (at [2, 1]) in
        client ``cid``; returns their body ids."""
        p, kw = self._p, {"physicsClientId": cid}
        floor = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, **kw), **kw)
        p.changeDynamics(
            floor,
            -1,
            lateralFriction=0.0,
            spinningFriction=0.0,
            rollingFriction=0.0,
            restitution=self.floor_restitution,
            **kw,
        )
        shape = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=self.puck_radius, height=self.puck_height, **kw
        )
        r, h, m = self.puck_radius, self.puck_height, self.puck_mass
        i_tilt = self.puck_tilt_inertia * m * (3 * r**2 + h**2) / 12
        pucks = []
        for xy in (self.shooter_start, (2.0, 1.0)):
            puck = p.createMultiBody(m, shape, basePosition=[*xy, h / 2], **kw)
            p.changeDynamics(
                puck,
                -1,
                lateralFriction=self.puck_contact_friction,
                spinningFriction=0.0,
                rollingFriction=0.0,
                restitution=self.puck_restitution,
                linearDamping=0.0,
                angularDamping=self.puck_angular_damping,
                localInertiaDiagonal=[i_tilt, i_tilt, m * r**2 / 2],
                contactProcessingThreshold=0.0,
                activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                **kw,
            )
            pucks.append(puck)
        return floor, pucks[0], pucks[1]

    def close(self) -> None:
        """Disconnect from PyBullet (a later :meth:`run` connects again)."""
        if self._cid is not None:
            for cid in (self._cid, self._cid2):
                try:
                    self._p.disconnect(cid)
                except Exception:  # noqa: BLE001 - already disconnected (interpreter shutdown)
                    pass
            self._cid = self._cid2 = None
        if getattr(self, "_cid3", None) is not None and self._p is not None:
            try:
                self._p.disconnect(self._cid3)
            except Exception:  # noqa: BLE001 - already disconnected (interpreter shutdown)
                pass
            self._cid3 = None

    def __del__(self) -> None:
        self.close()

    def __getstate__(self) -> dict:
        """Pickled without the PyBullet connection (it reconnects on the next run)."""
        d = dict(self.__dict__)
        d["_cid"], d["_cid2"], d["_cid3"], d["_p"] = None, None, None, None
        return d

    def hold(self, q: Sequence[float]) -> None:
        """Set the motors to hold the joint positions ``q`` at rest."""
        p, kw = self._p, {"physicsClientId": self._cid}
        p.setJointMotorControlArray(
            self.robot,
            self.joints,
            p.POSITION_CONTROL,
            targetPositions=[float(v) for v in q],
            targetVelocities=[0.0] * 7,
            forces=self.max_force,
            positionGains=[self.position_gain] * 7,
            velocityGains=[self.velocity_gain] * 7,
            **kw,
        )

    # -- one episode ----------------------------------------------------------------------
    def clip(self, q_des: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Desired positions ``(S + 1, 7)`` clipped to the (shrunk) joint limits, the motor
        velocities ``(S, 7)`` (finite differences, clipped to the velocity limits) and whether
        anything was clipped."""
        self.connect()
        q = np.clip(q_des, self.lower, self.upper)
        v = np.diff(q, axis=0) / self.time_step
        vc = np.clip(v, -self.max_velocity, self.max_velocity)
        clipped = bool((q != q_des).any() or (vc != v).any())
        return q, vc, clipped

    def run(
        self,
        target_start: Sequence[float],
        q_des: np.ndarray,
        steps: int,
        target_velocity: Sequence[float] = (0.0, 0.0),
    ) -> SceneResult:
        """One episode of ``steps`` time steps (a multiple of ``record_every``).

        The full scene runs until the movement is over and the robot is more than
        ``handoff_clearance`` from both pucks; then the pucks' states move to the pucks' world
        (the same floor and pucks without the robot, a third of the cost per time step) and the
        episode ends there.

        Args:
            target_start: the target puck's start ``(x, y)``.
            q_des: the desired joint positions ``(S + 1, 7)`` at the time steps of the
                movement (``q_des[0]`` should be ``q_start``), ``S`` a multiple of
                ``record_every`` and at most ``steps``.
            steps: time steps of the whole episode.
            target_velocity: the target puck's initial planar velocity (the task starts it at
                rest; a moving start probes the pucks' free sliding).
        """
        self.connect()
        p = self._p
        kw1 = {"physicsClientId": self._cid}
        R = self.record_every
        if steps % R:
            raise ConfigError(f"steps={steps} must be a multiple of record_every={R}")
        q_des = np.asarray(q_des, dtype=np.float64)
        if q_des.ndim != 2 or q_des.shape[1] != 7 or not 2 <= q_des.shape[0] <= steps + 1:
            raise ConfigError(f"q_des has shape {q_des.shape}, expected (S + 1, 7), S <= {steps}")
        if (q_des.shape[0] - 1) % R:
            raise ConfigError(f"q_des has {q_des.shape[0] - 1} steps, not a multiple of {R}")
        if not np.isfinite(q_des).all():
            raise ConfigError("q_des has non-finite entries")
        q_cmd, v_cmd, clipped = self.clip(q_des)
        S = q_cmd.shape[0] - 1

        p.restoreState(self._state, **kw1)
        p.resetBasePositionAndOrientation(
            self.target,
            [float(target_start[0]), float(target_start[1]), self._target_z],
            self._target_orn,
            **kw1,
        )
        vx, vy = (float(v) for v in target_velocity)
        p.resetBaseVelocity(self.target, [vx, vy, 0.0], [0.0, 0.0, 0.0], **kw1)

        n_rec, arm_rec = steps // R, S // R
        pucks = np.empty((n_rec + 1, 2, 4))
        q = np.empty((arm_rec + 1, 7))
        qd = np.empty((arm_rec + 1, 7))
        racket = np.empty((arm_rec + 1, 6))
        contact = np.zeros((n_rec, 2))
        tilt = 0.0
        blade_low = math.inf
        half = 0.5 * np.array(self.racket_size)
        robot, joints = self.robot, self.joints
        bodies = (self.shooter, self.target)  # in the world the pucks are in
        motor = dict(
            controlMode=p.POSITION_CONTROL,
            forces=self.max_force,
            positionGains=[self.position_gain] * 7,
            velocityGains=[self.velocity_gain] * 7,
            **kw1,
        )
        set_motors, step = p.setJointMotorControlArray, p.stepSimulation
        contacts, push = p.getContactPoints, p.applyExternalForce
        base_pose, base_vel = p.getBasePositionAndOrientation, p.getBaseVelocity
        world = p.WORLD_FRAME
        m, dt = self.puck_mass, self.time_step
        friction = self.puck_friction * m * self.gravity  # N
        v_stop = self.puck_friction * self.gravity * dt  # m/s lost per time step
        kw = kw1  # the world the pucks are in
        full = True  # the full scene (robot and pucks), else the pucks' world

        def record(k: int, arm: bool) -> float:
            nonlocal tilt, blade_low
            speed = 0.0
            for i, body in enumerate(bodies):
                pos, orn = base_pose(body, **kw)
                vel = base_vel(body, **kw)[0]
                pucks[k, i] = (pos[0], pos[1], vel[0], vel[1])
                tilt = max(tilt, 2.0 * math.asin(min(1.0, math.hypot(orn[0], orn[1]))))
                speed = max(speed, math.hypot(vel[0], vel[1]))
            if arm:
                states = p.getJointStates(robot, joints, **kw1)
                q[k] = [s[0] for s in states]
                qd[k] = [s[1] for s in states]
                ls = p.getLinkState(
                    robot,
                    self.racket_link,
                    computeLinkVelocity=1,
                    computeForwardKinematics=1,
                    **kw1,
                )
                racket[k] = (*ls[4], *ls[6])
                rz = p.getMatrixFromQuaternion(ls[5])[6:9]  # the third row: z of the axes
                low = ls[4][2] - float(np.abs(rz) @ half)
                blade_low = min(blade_low, low)
            return speed

        record(0, True)
        done = n_rec
        clearance = self.handoff_clearance
        for n in range(steps):
            if n < S:
                set_motors(
                    robot,
                    joints,
                    targetPositions=q_cmd[n].tolist(),
                    targetVelocities=v_cmd[n].tolist(),
                    **motor,
                )
            elif n == S and full:  # hold the last desired pose
                set_motors(
                    robot,
                    joints,
                    targetPositions=q_cmd[S].tolist(),
                    targetVelocities=[0.0] * 7,
                    **motor,
                )
            for body in bodies:  # Coulomb sliding friction at the centre
                vx, vy, _ = base_vel(body, **kw)[0]
                speed = math.hypot(vx, vy)
                if speed > 0.0:
                    if speed > v_stop:
                        f = (-friction * vx / speed, -friction * vy / speed, 0.0)
                    else:  # stops within this step
                        f = (-m * vx / dt, -m * vy / dt, 0.0)
                    push(body, -1, f, base_pose(body, **kw)[0], world, **kw)
            step(**kw)
            k = n // R  # the recording interval of this step
            if full and contacts(robot, self.shooter, **kw):
                contact[k, 0] = 1.0
            if contacts(*bodies, **kw):
                contact[k, 1] = 1.0
            if (n + 1) % R == 0:
                speed = record(k + 1, n + 1 <= S)
                if n + 1 < S:
                    continue
                if speed < self.rest_speed and not contact[k].any():
                    done = k + 1
                    break
                if full and not any(
                    p.getClosestPoints(robot, b, clearance, **kw1) for b in bodies
                ):  # hand the pucks over to the pucks' world
                    kw = {"physicsClientId": self._cid2}
                    states = [(*base_pose(b, **kw1), *base_vel(b, **kw1)) for b in bodies]
                    bodies = tuple(self._pucks2)
                    p.restoreState(self._state2, **kw)
                    for b, (pos, orn, lin, ang) in zip(bodies, states):
                        p.resetBasePositionAndOrientation(b, pos, orn, **kw)
                        p.resetBaseVelocity(b, lin, ang, **kw)
                    full = False
        if done < n_rec:  # both pucks at rest, the arm still: nothing changes any more
            pucks[done + 1 :] = pucks[done]
        return SceneResult(
            shooter=pucks[:, 0].copy(),
            target=pucks[:, 1].copy(),
            q=q,
            qd=qd,
            racket=racket,
            contact=contact,
            clipped=clipped,
            tilt=tilt,
            blade_low=blade_low,
            sim_steps=min(steps, done * R),
        )

    # -- rendering (figures) ---------------------------------------------------------------
    def render(
        self,
        q: np.ndarray,
        shooter: np.ndarray,
        target: np.ndarray,
        width: int = 320,
        height: int = 240,
        target_at: Sequence[float] = (1.3, 0.5, 0.0),
        distance: float = 3.2,
        yaw: float = -90.0,
        pitch: float = -62.0,
        fov: float = 50.0,
    ) -> np.ndarray:
        """RGB frames ``(K, height, width, 3)`` (uint8) of recorded states: the robot at the
        joint positions ``q (K, 7)`` and the pucks' centres at ``shooter, target (K, 2)``,
        seen by a camera looking down at the play area (``target_at``, ``distance``, ``yaw``,
        ``pitch``: ``computeViewMatrixFromYawPitchRoll``), drawn by PyBullet's CPU renderer
        (``ER_TINY_RENDERER``, headless).

        It draws in a third client of its own (the robot with a visible racket, the floor and
        two coloured pucks, loaded on the first call), which is only posed, never stepped: the
        episodes' clients and their saved states are not touched, so rendering changes no
        outcome."""
        self.connect()
        p = self._p
        if self._cid3 is None:
            self._cid3 = self._render_world()
        kw = {"physicsClientId": self._cid3}
        view = p.computeViewMatrixFromYawPitchRoll(
            [float(v) for v in target_at], float(distance), float(yaw), float(pitch), 0.0, 2, **kw
        )
        proj = p.computeProjectionMatrixFOV(float(fov), width / height, 0.05, 20.0, **kw)
        z = self.puck_height / 2
        frames = []
        for qk, sk, tk in zip(np.asarray(q), np.asarray(shooter), np.asarray(target)):
            for j, v in zip(self._render_joints, qk):
                p.resetJointState(self._render_robot, j, float(v), 0.0, **kw)
            for body, xy in zip(self._render_pucks, (sk, tk)):
                p.resetBasePositionAndOrientation(
                    body, [float(xy[0]), float(xy[1]), z], [0, 0, 0, 1], **kw
                )
            img = p.getCameraImage(
                width, height, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0, **kw
            )
            rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))
            frames.append(rgba[..., :3].copy())
        return np.stack(frames)

    def _render_world(self) -> int:
        """A DIRECT client for :meth:`render`: the robot (its racket given a visual shape), a
        grey floor and the pucks (shooter blue, target red), nothing simulated."""
        p = self._p
        cid = p.connect(p.DIRECT)
        kw = {"physicsClientId": cid}
        tx, ty, tz = self.racket_size
        visual = (
            f'<visual><origin rpy="0 0 0" xyz="0 0 0"/><geometry><box size="{tx!r} {ty!r} '
            f'{tz!r}"/></geometry><material name="racket"><color rgba="0.1 0.75 0.2 1"/>'
            "</material></visual>\n    <collision>"
        )
        head, tail = self.urdf_text.rsplit('<link name="racket">', 1)
        text = head + '<link name="racket">' + tail.replace("<collision>", visual, 1)
        with tempfile.TemporaryDirectory(prefix="gpreps_hockey_render_") as tmp:
            path = os.path.join(tmp, "robot_with_racket.urdf")
            with open(path, "w", encoding="utf-8") as f:
                f.write(text)
            self._render_robot = p.loadURDF(path, [0, 0, 0], useFixedBase=True, **kw)
        self._render_joints = [
            j
            for j in range(p.getNumJoints(self._render_robot, **kw))
            if p.getJointInfo(self._render_robot, j, **kw)[2] == p.JOINT_REVOLUTE
        ]
        floor = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[5.0, 5.0, 0.005], rgbaColor=[0.85, 0.87, 0.9, 1], **kw
        )
        p.createMultiBody(0, -1, floor, basePosition=[1.5, 0.5, -0.005], **kw)
        self._render_pucks = []
        for rgba in ([0.1, 0.3, 0.9, 1], [0.85, 0.1, 0.1, 1]):
            shape = p.createVisualShape(
                p.GEOM_CYLINDER,
                radius=self.puck_radius,
                length=self.puck_height,
                rgbaColor=rgba,
                **kw,
            )
            self._render_pucks.append(p.createMultiBody(0, -1, shape, **kw))
        return cid

    # -- probes for tests ----------------------------------------------------------------
    def racket_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The blade centre's world position ``(3,)`` and rotation matrix ``(3, 3)`` now."""
        self.connect()
        p, kw = self._p, {"physicsClientId": self._cid}
        ls = p.getLinkState(self.robot, self.racket_link, computeForwardKinematics=1, **kw)
        rot = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        return np.array(ls[4]), rot

    def flange_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The flange link's world position ``(3,)`` and rotation matrix ``(3, 3)`` now."""
        self.connect()
        p, kw = self._p, {"physicsClientId": self._cid}
        ls = p.getLinkState(self.robot, self.joints[-1], computeForwardKinematics=1, **kw)
        rot = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        return np.array(ls[4]), rot

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The joints' positions and velocities ``(7,)`` now."""
        self.connect()
        states = self._p.getJointStates(self.robot, self.joints, physicsClientId=self._cid)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def puck_states(self) -> np.ndarray:
        """``(2, 7)``: each puck's position (3) and orientation quaternion (4) now."""
        self.connect()
        p, kw = self._p, {"physicsClientId": self._cid}
        out = []
        for body in (self.shooter, self.target):
            pos, orn = p.getBasePositionAndOrientation(body, **kw)
            out.append([*pos, *orn])
        return np.array(out)
