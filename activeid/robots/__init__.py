"""The robot registry: Unitree Go2, ANYmal C, Unitree G1 (29 DoF), Booster T1 (23 DoF), or any
free-base MJCF file.

``get_robot("go2")`` returns a registered :class:`RobotSpec`; ``get_robot("path/to/robot.xml",
trunk="base", foot_geoms=(...), ...)`` wraps a user's MJCF file. Unknown names list the known ones.
"""

from __future__ import annotations

from pathlib import Path

from activeid.robots.spec import DATA_DIR, RobotSpec

ROBOT_NAMES: tuple[str, ...] = ("go2", "anymal_c", "g1", "t1")


def get_robot(
    name: str | Path,
    *,
    trunk: str | None = None,
    foot_geoms: tuple[str, ...] = (),
    kp: float = 40.0,
    kd: float = 1.0,
    action_scale: float = 0.5,
    max_velocity: float = 20.0,
    max_torque: float | None = None,
) -> RobotSpec:
    """Return the :class:`RobotSpec` of a registered robot or of an MJCF file.

    Args:
        name: A registered name (see :data:`ROBOT_NAMES`) or a path ending in ``.xml``.
        trunk: MJCF robots only: the free-floating root body. Inferred when the file has exactly
            one body with a free joint.
        foot_geoms: MJCF robots only: names of the foot collision geoms (optional; checked and
            marked as feet in :attr:`RobotModel.foot_geoms` for terms of one's own, e.g. a
            foot-contact reward; the env's own terms do not read them).
        kp: MJCF robots only: nominal PD stiffness (N m/rad).
        kd: MJCF robots only: nominal PD damping (N m s/rad).
        action_scale: MJCF robots only: nominal action scale (rad).
        max_velocity: MJCF robots only: joint velocity limit (rad/s) for every joint.
        max_torque: MJCF robots only: torque limit (N m) for joints whose actuator or joint gives
            none. When ``None`` such joints are an error.

    Raises:
        KeyError: For an unknown robot name; the message lists the known names.
        activeid.robots.builder.RobotModelError: For a malformed or unsuitable MJCF file.
    """
    text = str(name)
    if text in ROBOT_NAMES:
        return RobotSpec.from_definition(DATA_DIR / f"{text}.json")
    if text.endswith(".xml"):
        from activeid.robots.mjcf import spec_from_mjcf

        return spec_from_mjcf(
            Path(text),
            trunk=trunk,
            foot_geoms=foot_geoms,
            kp=kp,
            kd=kd,
            action_scale=action_scale,
            max_velocity=max_velocity,
            max_torque=max_torque,
        )
    raise KeyError(
        f"unknown robot {text!r}; known robots: {', '.join(ROBOT_NAMES)} "
        "(or a path to an MJCF .xml file)"
    )


__all__ = ["ROBOT_NAMES", "RobotSpec", "get_robot"]
