"""`RobotSpec`: what the project needs to know about one robot, and how its MuJoCo model is built.

A robot is data: either one of the project's definitions (``activeid/robots/data/<name>.json``,
made from measured facts) or any free-base MJCF file plus the few names that cannot be inferred.
Both paths end in the same place, :func:`activeid.robots.builder.build_scene`, which adds the floor,
the PD actuators, the collision filter and the simulation options.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DATA_DIR = Path(__file__).resolve().parent / "data"


@dataclass(frozen=True)
class RobotSpec:
    """Immutable description of a robot: where its model comes from and its nominal control.

    Attributes:
        name: Registry name (``"go2"``) or the MJCF file's stem for user robots.
        trunk: Name of the free-floating root body.
        kp: Nominal proportional gain of every joint's PD controller (N m/rad).
        kd: Nominal derivative gain (N m s/rad).
        action_scale: Nominal action scaling sigma: target = q_nom + sigma * a (rad).
        home: Joint name -> nominal (home) position (rad). Missing joints default to 0.
        max_torque: Joint name -> torque limit (N m).
        max_velocity: Joint name -> velocity limit (rad/s).
        foot_geoms: Names of the collision geoms that are feet (for the user's MJCF), or empty to
            take the feet from the definition's ``foot`` flags.
        min_height_fraction: The episode terminates when the trunk falls below this fraction of
            its nominal standing height.
        max_tilt: ... or when the trunk's z axis tilts more than this from vertical (rad).
        definition: The parsed project definition (``None`` for an MJCF robot).
        mjcf_path: The MJCF file (``None`` for a project definition).
        reference: Reference totals of the real robot (mass, home COM) for tests.
    """

    name: str
    trunk: str
    kp: float
    kd: float
    action_scale: float
    home: dict[str, float] = field(default_factory=dict)
    max_torque: dict[str, float] = field(default_factory=dict)
    max_velocity: dict[str, float] = field(default_factory=dict)
    foot_geoms: tuple[str, ...] = ()
    min_height_fraction: float = 0.4
    max_tilt: float = 1.2
    definition: dict[str, Any] | None = field(default=None, repr=False, compare=False)
    mjcf_path: Path | None = None
    reference: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def __hash__(self) -> int:
        return hash((self.name, self.mjcf_path))

    @classmethod
    def from_definition(cls, path: Path) -> RobotSpec:
        """Load one of the project's robot definitions (JSON, see ``scripts/``)."""
        d = json.loads(Path(path).read_text())
        joints = [b["joint"] for b in d["bodies"] if b["joint"] is not None]
        return cls(
            name=d["name"],
            trunk=d["trunk"],
            kp=d["control"]["kp"],
            kd=d["control"]["kd"],
            action_scale=d["control"]["action_scale"],
            home={j["name"]: j["home"] for j in joints},
            max_torque={j["name"]: j["max_torque"] for j in joints},
            max_velocity={j["name"]: j["max_velocity"] for j in joints},
            min_height_fraction=d["termination"]["min_height_fraction"],
            max_tilt=d["termination"]["max_tilt"],
            definition=d,
            reference=d["reference"],
        )
