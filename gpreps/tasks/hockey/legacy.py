"""Configs from before the hockey task's ``scene:`` node (runs made up to commit 3221322).

Their ``.hydra/config.yaml`` holds the scene's constants, ``control_dt`` and ``substeps`` at the
task level. :class:`~gpreps.tasks.hockey.HockeyTask` passes such keys here, which builds the
scene as the old task did, with a FutureWarning, so that ``gpreps-eval`` still evaluates those
runs, and :func:`nest_flat_scene` rewrites such a saved config as today's, so that the resume
guard (:func:`gpreps.config.guard_resume`) lets the run continue with today's config.
Deprecated: a new config gives them under ``scene:`` (``conf/task/hockey.yaml``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

from gpreps.errors import ConfigError
from gpreps.sim.hockey_scene import HockeyScene

__all__ = ["FLAT_SCENE_KEYS", "nest_flat_scene", "scene_from_flat"]


#: the scene's constants as a run's config held them at the task level before the ``scene:``
#: node (runs made up to commit 3221322): HockeyScene's arguments, but ``control_dt`` and
#: ``substeps`` for its ``time_step`` and ``record_every``
FLAT_SCENE_KEYS = (
    "robot_urdf",
    "flange_link",
    "racket_offset",
    "racket_size",
    "racket_mass",
    "racket_friction",
    "racket_restitution",
    "puck_radius",
    "puck_height",
    "puck_mass",
    "puck_friction",
    "puck_contact_friction",
    "puck_restitution",
    "puck_angular_damping",
    "puck_tilt_inertia",
    "floor_restitution",
    "shooter_start",
    "gravity",
    "control_dt",
    "substeps",
    "solver_iterations",
    "position_gain",
    "velocity_gain",
    "joint_margin",
    "rest_speed",
    "settle_steps",
    "handoff_clearance",
)


#: the ``_target_`` of the ``scene:`` node that :func:`nest_flat_scene` writes
SCENE_TARGET = "gpreps.sim.hockey_scene.HockeyScene"


def nest_flat_scene(task: Mapping) -> dict:
    """A saved hockey task config (a plain mapping, e.g. the ``task`` of a run's
    ``.hydra/config.yaml``) as today's config writes it: the scene's constants at the task level
    (:data:`FLAT_SCENE_KEYS`) moved under ``scene:`` with its ``_target_``, ``control_dt`` and
    ``substeps`` as ``time_step = control_dt / substeps`` and ``record_every = substeps`` (how
    :func:`scene_from_flat` builds it). A config without such keys comes back unchanged."""
    out = dict(task)
    flat = {k: out.pop(k) for k in FLAT_SCENE_KEYS if k in out}
    if not flat or "scene" in out:
        return dict(task)
    try:
        out["scene"] = {"_target_": SCENE_TARGET, **_scene_arguments(flat)}
    except (TypeError, ValueError, ZeroDivisionError):
        return dict(task)  # not translatable: the guard shows the difference as it is
    return out


def _timing(flat: Mapping) -> tuple:
    """``(control_dt, substeps)`` of a flat scene config, the old task's defaults (0.01 s, 2)
    where it gives none."""
    return flat.get("control_dt", 0.01), flat.get("substeps", 2)


def _scene_arguments(flat: Mapping) -> dict:
    """HockeyScene's arguments from a flat scene config: its keys but ``control_dt`` and
    ``substeps``, which become ``time_step = control_dt / substeps`` and ``record_every =
    substeps``."""
    control_dt, substeps = _timing(flat)
    kw = {k: v for k, v in flat.items() if k not in ("control_dt", "substeps")}
    return {**kw, "time_step": float(control_dt) / int(substeps), "record_every": int(substeps)}


def scene_from_flat(flat: Mapping, scene: HockeyScene | None = None) -> HockeyScene:
    """The scene of a config from before the ``scene:`` node (its keys :data:`FLAT_SCENE_KEYS`
    at the task level), as that config built it (``time_step = control_dt / substeps``,
    ``record_every = substeps``); a FutureWarning says where the keys go now. ConfigError for
    other keys, or where ``scene`` is given too."""
    unknown = sorted(set(flat) - set(FLAT_SCENE_KEYS))
    if unknown:
        raise ConfigError(
            f"HockeyTask has no arguments {unknown} (the scene's constants go under scene:, "
            "conf/task/hockey.yaml)"
        )
    if scene is not None:
        raise ConfigError(
            f"scene and the scene's constants {sorted(flat)} at the task level were both given; "
            "give them under scene: only"
        )
    keys = sorted(flat)
    shown = ", ".join(keys[:4]) + (f" and {len(keys) - 4} more" if len(keys) > 4 else "")
    warnings.warn(
        f"task: the scene's constants at the task level ({shown}) are the config of a run from "
        "before the scene: node, read as scene: {_target_: gpreps.sim.hockey_scene.HockeyScene, "
        "...} with time_step = control_dt / substeps and record_every = substeps; deprecated: "
        "give them under scene: as conf/task/hockey.yaml does",
        FutureWarning,
        stacklevel=3,
    )
    control_dt, substeps = _timing(flat)
    if int(substeps) < 1:
        raise ConfigError(f"substeps={substeps!r} must be >= 1")
    if not (float(control_dt) > 0 and math.isfinite(float(control_dt))):
        raise ConfigError(f"control_dt={control_dt!r} must be a finite number > 0")
    return HockeyScene(**_scene_arguments(flat))
