"""Turn a user's free-base MJCF file into a :class:`RobotSpec`.

What the file gives is read from the compiled model: the trunk (the body with the free joint, when
there is exactly one), hinge joints, their ranges and passive properties, torque limits (from the
joint's ``actuatorfrcrange``, an actuator's ``forcerange``, or a motor's ``ctrlrange``) and a home
pose (the first keyframe, else ``qpos0``). What cannot be inferred is passed in.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from activeid.robots.builder import RobotModelError
from activeid.robots.spec import RobotSpec


def spec_from_mjcf(
    path: Path,
    *,
    trunk: str | None,
    foot_geoms: tuple[str, ...],
    kp: float,
    kd: float,
    action_scale: float,
    max_velocity: float,
    max_torque: float | None,
) -> RobotSpec:
    """Read a free-base MJCF file into a :class:`RobotSpec` (see :func:`activeid.robots.get_robot`).

    Raises:
        RobotModelError: When the file is missing, does not parse or compile, has no (or more than
            one) free joint, or lacks a torque limit for some joint and ``max_torque`` is None.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotModelError(f"MJCF file not found: {path}")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as err:
        raise RobotModelError(f"could not load MJCF file {path}: {err}") from err
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if trunk is None:
        if len(free) != 1:
            raise RobotModelError(
                f"{path}: found {len(free)} free joints; a robot needs exactly one, on its "
                "free-floating trunk (free bodies beside the robot are not supported)"
            )
        trunk = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.jnt_bodyid[free[0]])
    hinge = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    name = lambda j: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)  # noqa: E731
    torque: dict[str, float] = {}
    for j in hinge:
        limit = None
        if model.jnt_actfrclimited[j]:
            limit = float(np.max(np.abs(model.jnt_actfrcrange[j])))
        for a in range(model.nu):
            if (
                model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                and model.actuator_trnid[a, 0] == j
            ):
                gear = abs(float(model.actuator_gear[a, 0])) or 1.0
                if model.actuator_forcelimited[a]:
                    limit = limit or gear * float(np.max(np.abs(model.actuator_forcerange[a])))
                elif (
                    model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
                    and model.actuator_ctrllimited[a]
                ):
                    limit = limit or gear * float(np.max(np.abs(model.actuator_ctrlrange[a])))
        if limit is None:
            limit = max_torque
        if limit is None:
            raise RobotModelError(
                f"{path}: joint {name(j)!r} has no torque limit "
                "(no actuatorfrcrange, forcerange or motor ctrlrange); pass max_torque=... "
                f"(in the recipe: mjcf.{path.stem}.max_torque=...)"
            )
        torque[name(j)] = limit
    qpos = model.key_qpos[0] if model.nkey else model.qpos0
    home = {name(j): float(qpos[model.jnt_qposadr[j]]) for j in hinge}
    for j in hinge:
        lo, hi = model.jnt_range[j]
        if model.jnt_limited[j] and not lo - 1e-9 <= home[name(j)] <= hi + 1e-9:
            raise RobotModelError(
                f"{path}: joint {name(j)!r}'s home position {home[name(j)]:.4g} rad (the first "
                f"keyframe's, else qpos0) lies outside its range [{lo:.4g}, {hi:.4g}] rad"
            )
    return RobotSpec(
        name=path.stem,
        trunk=trunk,
        kp=kp,
        kd=kd,
        action_scale=action_scale,
        home=home,
        max_torque=torque,
        max_velocity={name(j): max_velocity for j in hinge},
        foot_geoms=tuple(foot_geoms),
        mjcf_path=path.resolve(),
    )
