"""Regenerate ``activeid/robots/data/<robot>.json`` from the measured robot facts.

The facts (``shared/robots/*.json``, compiled from MuJoCo Menagerie models) hold far more than a
robot definition needs. This script keeps what the project's builder consumes: the kinematic tree
with explicit inertials, hinge joints with their passive properties and actuator limits, primitive
collision geoms, the home pose and reference totals, and adds the project's own choices (PD gains,
action scales, joint velocity limits, termination thresholds), each documented below.

Usage: ``python scripts/make_robot_definitions.py ../shared/robots``. It is a maintenance tool, not
part of the installed package.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# Nominal PD gains and action scales. Go2, ANYmal C and T1 follow the authors' values (method.md
# §3). G1 follows the authors' public G1 locomotion env (kp 45, kd 1, scale 0.5); T1 uses kp 75 and
# kd 2 (menagerie's servo kp) because a single global kp of 25 lets T1's knees sag into a crouch.
CONTROL = {
    "go2": {"kp": 20.0, "kd": 0.5, "action_scale": 0.3},
    "anymal_c": {"kp": 80.0, "kd": 2.0, "action_scale": 0.5},
    "g1": {"kp": 45.0, "kd": 1.0, "action_scale": 0.5},
    "t1": {"kp": 75.0, "kd": 2.0, "action_scale": 0.5},
}


# Joint velocity limits (rad/s). Go2: the authors' robot config (30.1 hip/thigh, 15.7 calf). The
# others are approximate vendor motor specifications, chosen here: ANYmal C drives 7.5 rad/s; G1
# 32 (hip, waist), 20 (knee), 37 (ankle, shoulder, elbow), 22 (wrist); T1 12.56 head (authors),
# 18.8 arms, 12.56 waist and hips, 11.7 knee, 18.8 ankle.
def _max_velocity(robot: str, joint: str) -> float:
    j = joint.lower()
    if robot == "go2":
        return 15.7 if "calf" in j else 30.1
    if robot == "anymal_c":
        return 7.5
    if robot == "g1":
        if "knee" in j:
            return 20.0
        if "wrist" in j:
            return 22.0
        if "hip" in j or "waist" in j:
            return 32.0
        return 37.0
    if robot == "t1":
        if "head" in j or "waist" in j or "hip" in j:
            return 12.56
        if "knee" in j:
            return 11.7
        return 18.8
    raise KeyError(robot)


# Fall detection: the trunk's height above the floor (fraction of its nominal standing height) and
# the tilt of the trunk's z axis away from vertical (rad).
TERMINATION = {
    "go2": {"min_height_fraction": 0.4, "max_tilt": 1.2},
    "anymal_c": {"min_height_fraction": 0.4, "max_tilt": 1.2},
    "g1": {"min_height_fraction": 0.5, "max_tilt": 1.0},
    "t1": {"min_height_fraction": 0.5, "max_tilt": 1.0},
}

NAMES = {
    "go2": "Unitree Go2",
    "anymal_c": "ANYbotics ANYmal C",
    "g1": "Unitree G1 (29 DoF)",
    "t1": "Booster T1 (23 DoF)",
}


def _round(x: object) -> object:
    if isinstance(x, float):
        return float(f"{x:.10g}")
    if isinstance(x, list):
        return [_round(v) for v in x]
    return x


def _geom(g: dict, foot: bool) -> dict:
    return {
        "name": g.get("name") or "",
        "type": g["type"],
        "size": _round(g["size"]),
        "pos": _round(g["pos"]),
        "quat": _round(g["quat"]),
        "friction": _round(g.get("friction", [1.0, 0.005, 0.0001])),
        "foot": foot,
    }


def convert(facts: dict) -> dict:
    robot = facts["robot"]
    joints = {j["body"]: j for j in facts["joints"] if j["type"] == "hinge"}
    torque = {}
    for a in facts["actuators"]:
        j = next(jj for jj in facts["joints"] if jj["name"] == a["joint"])
        if j["actfrclimited"]:
            torque[j["name"]] = max(abs(v) for v in j["actfrcrange"])
        elif a["forcelimited"]:
            torque[j["name"]] = max(abs(v) for v in a["forcerange"])
        else:  # torque motors: the control range is the torque limit
            torque[j["name"]] = max(abs(v) for v in a["ctrlrange"])
    foot_ids = {g["id"] for g in facts["feet"]["geoms"]}
    geoms: dict[str, list] = {}
    for g in facts["collision_geoms"]:
        geoms.setdefault(g["body"], []).append(_geom(g, g["id"] in foot_ids))
    if robot == "g1":
        # The main model's only primitive colliders are the 8 foot spheres and the shoulders; the
        # menagerie MJX variant's capsules cover the legs, trunk, head and arms (its foot boxes are
        # left out: the spheres are the feet).
        geoms = {b: [g for g in gs if g["foot"]] for b, gs in geoms.items()}
        for g in facts["g1_mjx_variant"]["primitive_collision_geoms"]:
            if "foot" not in g["name"]:
                geoms.setdefault(g["body"], []).append(_geom(g, False))
    home = facts["home"]["joint_positions"]
    bodies = []
    for b in facts["bodies"]:
        j = joints.get(b["name"])
        joint = None
        if j is not None:
            joint = {
                "name": j["name"],
                "axis": _round(j["axis"]),
                "pos": _round(j["pos"]),
                "range": _round(j["range"]),
                "armature": j["armature"],
                "damping": j["damping"],
                "frictionloss": j["frictionloss"],
                "stiffness": j["stiffness"],
                "max_torque": torque[j["name"]],
                "max_velocity": _max_velocity(robot, j["name"]),
                "home": home[j["name"]],
            }
        bodies.append(
            {
                "name": b["name"],
                "parent": b["parent"],
                "pos": _round(b["pos"]),
                "quat": _round(b["quat"]),
                "mass": b["mass"],
                "ipos": _round(b["ipos"]),
                "iquat": _round(b["iquat"]),
                "inertia": _round(b["inertia_diag"]),
                "joint": joint,
                "geoms": geoms.get(b["name"], []),
            }
        )
    qpos = facts["home"]["qpos"]
    derived = facts["derived"]
    return {
        "name": robot,
        "title": NAMES[robot],
        "provenance": {k: facts["source"][k] for k in ("repo", "path", "commit", "license")},
        "trunk": facts["bodies"][0]["name"],
        "bodies": bodies,
        "control": CONTROL[robot],
        "termination": TERMINATION[robot],
        "reference": {
            "total_mass": derived["total_mass"],
            "home_base_pos": _round(qpos[:3]),
            "home_base_quat": _round(qpos[3:7]),
            "home_com_world": _round(derived["home_subtree_com_root_world"]),
            "standing_base_height": derived["standing_base_height_geometric"],
            "num_joints": len(joints),
        },
    }


def main(src: Path) -> None:
    out = Path(__file__).resolve().parents[1] / "activeid" / "robots" / "data"
    out.mkdir(parents=True, exist_ok=True)
    for robot in ("go2", "anymal_c", "g1", "t1"):
        facts = json.loads((src / f"{robot}.json").read_text())
        (out / f"{robot}.json").write_text(json.dumps(convert(facts), indent=1) + "\n")
        print("wrote", out / f"{robot}.json")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "../shared/robots"))
