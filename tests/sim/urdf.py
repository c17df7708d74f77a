"""URDF of a :class:`~gpreps.sim.planar_chain.PlanarChain`, for cross-checks with PyBullet.

The chain lies in the ``x-y`` plane with revolute joints about ``z``; link ``i``'s frame sits at
joint ``i`` and the rod points along the frame's ``+y`` (so ``q = 0`` is upright when gravity
is set to ``(0, -g, 0)``). Each link is a thin box whose inertia is given explicitly:
``izz = ixx = m l^2 / 12`` about the centre of mass, a tiny ``iyy`` (about the rod's axis).
Load it with ``flags=p.URDF_USE_INERTIA_FROM_FILE`` (else PyBullet recomputes the inertia from
the collision shape) and ``useFixedBase=True``.
"""

from __future__ import annotations

from collections.abc import Sequence

from gpreps.errors import ConfigError

__all__ = ["planar_chain_urdf"]


def planar_chain_urdf(
    lengths: Sequence[float], masses: Sequence[float], width: float = 0.05, name: str = "chain"
) -> str:
    """URDF text of a planar chain of uniform rods on a fixed base.

    Args:
        lengths: link lengths ``(n,)`` [m].
        masses: link masses ``(n,)`` [kg].
        width: visual/collision thickness of the boxes [m] (does not enter the dynamics).
        name: robot name.

    Returns:
        The URDF as a string (links ``base``, ``link1`` .. ``linkn``; joints ``joint1`` ..
        ``jointn``).
    """
    lengths = [float(v) for v in lengths]
    masses = [float(v) for v in masses]
    if len(lengths) != len(masses) or not lengths:
        raise ConfigError(
            f"lengths ({len(lengths)}) and masses ({len(masses)}) must be non-empty and match"
        )
    if any(v <= 0 for v in lengths + masses):
        raise ConfigError(f"lengths={lengths!r} and masses={masses!r} must be > 0")
    parts = [
        f'<?xml version="1.0"?>\n<robot name="{name}">',
        (
            '  <link name="base">\n    <inertial>\n      <mass value="0"/>\n'
            '      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>\n'
            "    </inertial>\n  </link>"
        ),
    ]
    for i, (l, m) in enumerate(zip(lengths, masses, strict=True), start=1):
        inertia = m * l * l / 12.0
        axial = m * width * width / 12.0
        parts.append(
            f"""  <link name="link{i}">
    <inertial>
      <origin xyz="0 {l / 2!r} 0" rpy="0 0 0"/>
      <mass value="{m!r}"/>
      <inertia ixx="{inertia!r}" ixy="0" ixz="0" iyy="{axial!r}" iyz="0" izz="{inertia!r}"/>
    </inertial>
    <visual>
      <origin xyz="0 {l / 2!r} 0" rpy="0 0 0"/>
      <geometry><box size="{width!r} {l!r} {width!r}"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 {l / 2!r} 0" rpy="0 0 0"/>
      <geometry><box size="{width!r} {l!r} {width!r}"/></geometry>
    </collision>
  </link>"""
        )
        parent = "base" if i == 1 else f"link{i - 1}"
        offset = 0.0 if i == 1 else lengths[i - 2]
        parts.append(
            f"""  <joint name="joint{i}" type="revolute">
    <parent link="{parent}"/>
    <child link="link{i}"/>
    <origin xyz="0 {offset!r} 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1000" upper="1000" effort="1e9" velocity="1e9"/>
    <dynamics damping="0" friction="0"/>
  </joint>"""
        )
    parts.append("</robot>\n")
    return "\n".join(parts)
