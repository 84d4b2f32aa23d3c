"""Inspect sampled embodiments: write each as a self-contained MJCF plus its true descriptions.

``python -m activeid.inspect ROBOT --samples K --seed S --out DIR`` writes, for the nominal robot
and ``K`` sampled embodiments, ``DIR/nominal.xml``, ``DIR/sample_000.xml``, ... and a JSON file
beside each (same stem)::

    {"robot": ..., "seed": ..., "index": null | k,
     "ground_truth": {"total_mass": kg, "com": [m] * 3, "inertia": [[kg m^2] * 3] * 3},
     "general": {field: value, ...}, "joints": {joint_name: {field: value, ...}, ...}}

Ground truth is Pinocchio's (trunk frame, nominal pose); ``general`` and ``joints`` hold the true
descriptions in physical units under the names of :data:`activeid.descriptions.GENERAL_SLICES`
and :data:`activeid.descriptions.JOINT_SLICES` (scalars as floats, vectors as lists). Each MJCF
opens with ``mujoco.MjModel.from_xml_path`` and has a keyframe ``nominal``: trunk at the origin,
identity orientation, joints at the *sampled* nominal positions.

The MJCF is made by :func:`embodiment_mjspec`, which edits a copy of the robot's scene `MjSpec`
with one sample's parameters (the same parameters :meth:`EmbodimentSample.model_fields` writes
into a compiled model), so a file viewed in MuJoCo's viewer is the robot the agent trained on.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from activeid.descriptions import GENERAL_SLICES, JOINT_SLICES, describe
from activeid.ground_truth import GroundTruth
from activeid.randomization import EmbodimentSample, EmbodimentSampler
from activeid.robots import ROBOT_NAMES, get_robot
from activeid.robots.builder import RobotModelError
from activeid.robots.model import RobotModel, load_robot_model

_QUAT = mujoco.mjtOrientation.mjORIENTATION_QUAT
_UNSET6 = [math.nan] * 6  # "not given" for fromto and fullinertia
# Geoms and assets that reference files next to the user's MJCF; they are visual only here (the
# builder turns mesh colliders off), so dropping them keeps the written file self-contained.
_FILE_GEOMS = (mujoco.mjtGeom.mjGEOM_MESH, mujoco.mjtGeom.mjGEOM_HFIELD, mujoco.mjtGeom.mjGEOM_SDF)


def embodiment_mjspec(
    robot_model: RobotModel, sample: EmbodimentSample, index: int
) -> mujoco.MjSpec:
    """Return the scene of one sampled embodiment as a new `MjSpec` (the robot's is not modified).

    Every body, joint, geom and actuator is rewritten from the compiled nominal model and the
    sample's row ``index``: body offsets, masses, principal inertias and COMs (with the nominal
    principal orientation), hinge axes, ranges, damping, armature, frictionloss, stiffness with
    its spring reference at the sampled nominal position, geom sizes and offsets, PD gains and
    torque limits. Alternative orientations, ``fromto`` and frames are reset, and inertias are
    never recomputed from geoms, so that compiling the result gives the same model as writing
    :meth:`EmbodimentSample.model_fields` into the nominal model and calling ``mj_setConst``.
    The keyframe ``nominal`` holds the sampled nominal joint positions (also as ``ctrl``).

    Args:
        robot_model: The robot's compiled nominal model.
        sample: A batch of embodiments of that robot (``[N]``).
        index: Row of ``sample`` to build, ``0 <= index < N``.

    Returns:
        The embodiment's scene; compile it with :func:`activeid.robots.builder.compile_scene`.

    Raises:
        IndexError: When ``index`` is outside the sample's batch.
    """
    n = sample.batch_size[0]
    if not 0 <= index < n:
        raise IndexError(f"sample index {index} out of range for a batch of {n}")
    rm, m = robot_model, robot_model.mjmodel
    row = {k: v[index].detach().cpu().numpy() for k, v in sample.model_fields(rm).items()}
    spec = rm.mjspec.copy()
    if any(b.id < 0 for b in spec.bodies):  # element ids are set by compilation
        spec.compile()
    spec.modelname = f"{rm.name}_sample_{index:03d}"
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE

    # Compiled values are relative to the parent body; identity frames make them apply as is.
    for frame in spec.frames:
        frame.pos, frame.quat, frame.alt.type = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], _QUAT
    for body in spec.bodies:
        i = body.id
        if i == 0:
            continue
        body.pos, body.quat, body.alt.type = row["body_pos"][i], m.body_quat[i], _QUAT
        body.mass, body.ipos, body.inertia = (
            float(row["body_mass"][i]),
            row["body_ipos"][i],
            row["body_inertia"][i],
        )
        body.iquat, body.ialt.type = m.body_iquat[i], _QUAT
        body.fullinertia = _UNSET6
        body.explicitinertial = True
    for joint in spec.joints:
        i = joint.id
        if m.jnt_type[i] != mujoco.mjtJoint.mjJNT_HINGE:
            continue
        dof, adr = m.jnt_dofadr[i], m.jnt_qposadr[i]
        joint.pos, joint.axis, joint.range = m.jnt_pos[i], row["jnt_axis"][i], row["jnt_range"][i]
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.damping = [float(row["dof_damping"][dof]), 0.0, 0.0]
        joint.armature = float(row["dof_armature"][dof])
        joint.frictionloss = float(row["dof_frictionloss"][dof])
        joint.stiffness = [float(row["jnt_stiffness"][i]), 0.0, 0.0]
        joint.springref = float(row["qpos_spring"][adr])
        joint.ref = float(m.qpos0[adr])  # in radians: the file's unit may have been degrees
    for geom in spec.geoms:
        i = geom.id
        geom.fromto = _UNSET6
        geom.pos, geom.quat, geom.alt.type = row["geom_pos"][i], m.geom_quat[i], _QUAT
        if geom.type not in _FILE_GEOMS:
            geom.size = row["geom_size"][i]
    for site in spec.sites:  # orientations may have been given in degrees, as euler angles
        site.pos, site.quat, site.alt.type = m.site_pos[site.id], m.site_quat[site.id], _QUAT
    for camera in spec.cameras:
        i = camera.id
        camera.pos, camera.quat, camera.alt.type = m.cam_pos[i], m.cam_quat[i], _QUAT
    for act in spec.actuators:
        i = act.id
        act.gainprm = row["actuator_gainprm"][i]
        act.biasprm = row["actuator_biasprm"][i]
        act.forcerange = row["actuator_forcerange"][i]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    q_nom = sample.nominal_position[index].detach().cpu().numpy()
    qpos = m.qpos0.copy()
    qpos[0:7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    qpos[rm.qpos_adr] = q_nom
    for key in list(spec.keys):
        spec.delete(key)
    spec.add_key(name="nominal", qpos=qpos.tolist(), ctrl=q_nom.tolist())

    for geom in [g for g in spec.geoms if g.type in _FILE_GEOMS]:
        spec.delete(geom)
    for asset in [*spec.meshes, *spec.hfields, *spec.skins, *spec.textures]:
        spec.delete(asset)
    for mat in spec.materials:
        mat.textures = [""] * len(mat.textures)
    return spec


def _fmt(values: float | np.ndarray, count: int | None = None) -> str:
    """Shortest round-trip (bit-exact) text of floats, optionally only the first ``count``."""
    flat = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    return " ".join(repr(float(v)) for v in flat[:count])


def to_xml_full_precision(spec: mujoco.MjSpec) -> str:
    """Save a compiled scene as MJCF with every edited number written bit-exactly.

    ``MjSpec.to_xml`` prints numbers with ``%g`` (6 significant digits), which moves sampled
    masses and COMs by ~1e-6 relative and can push a principal inertia on the triangle-inequality
    boundary (``A + B = C``, common after :func:`~activeid.randomization` repairs it) to the wrong
    side, so the file no longer compiles. This rewrites, with Python's shortest round-trip
    ``repr``, every attribute :func:`embodiment_mjspec` sets (body and inertial poses, masses,
    inertias, joint, geom, actuator and keyframe values, in elements and in class defaults) and
    leaves the rest as MuJoCo wrote it.
    Unnamed bodies, joints, geoms and actuators get a name first, so that the XML elements can be
    matched to the spec's.

    Args:
        spec: The scene; it must have been compiled (``spec.compile()``).

    Returns:
        The MJCF text.
    """
    groups = {
        "body": spec.bodies[1:],
        "joint": spec.joints,
        "geom": spec.geoms,
        "actuator": spec.actuators,
    }
    for kind, elements in groups.items():
        taken = {e.name for e in elements}
        for e in elements:
            if not e.name:
                name = f"{kind}{e.id}"
                while name in taken:
                    name += "_"
                e.name = name
                taken.add(name)
    root = ET.fromstring(spec.to_xml())
    world = root.find("worldbody")  # not root.iter: <default> holds nameless bodyless elements

    def put(el: ET.Element, attr: str, value: float | np.ndarray, keep_count: bool = False) -> None:
        if attr in el.attrib:
            count = len(el.attrib[attr].split()) if keep_count else None
            el.attrib[attr] = _fmt(value, count)

    def put_joint(el: ET.Element, j: mujoco.MjsJoint) -> None:
        for attr in ("pos", "axis", "range", "armature", "frictionloss", "springref", "ref"):
            put(el, attr, getattr(j, attr))
        put(el, "damping", j.damping, keep_count=True)
        put(el, "stiffness", j.stiffness, keep_count=True)

    def put_geom(el: ET.Element, g: mujoco.MjsGeom) -> None:
        put(el, "pos", g.pos)
        put(el, "quat", g.quat)
        put(el, "size", g.size, keep_count=True)

    def put_actuator(el: ET.Element, a: mujoco.MjsActuator) -> None:
        for attr in ("gainprm", "biasprm", "forcerange", "gear"):
            put(el, attr, getattr(a, attr), keep_count=attr != "forcerange")

    # Attributes equal to their class default are written only in <default>: rewrite those too.
    for el in root.iter("default"):
        d = spec.find_default(el.get("class", "main"))
        for child in el:
            if child.tag == "joint":
                put_joint(child, d.joint)
            elif child.tag == "geom":
                put_geom(child, d.geom)
            elif child.tag in ("general", "motor", "position", "velocity"):
                put_actuator(child, d.actuator)
    for el in world.iter("body"):
        b = spec.body(el.get("name"))
        put(el, "pos", b.pos)
        put(el, "quat", b.quat)
        inertial = el.find("inertial")
        if inertial is not None:
            put(inertial, "pos", b.ipos)
            put(inertial, "quat", b.iquat)
            put(inertial, "mass", b.mass)
            put(inertial, "diaginertia", b.inertia)
    for el in world.iter("joint"):
        j = spec.joint(el.get("name"))
        if j is not None and j.type == mujoco.mjtJoint.mjJNT_HINGE:
            put_joint(el, j)
    for el in world.iter("geom"):
        put_geom(el, spec.geom(el.get("name")))
    act = root.find("actuator")
    for el in [] if act is None else list(act):
        put_actuator(el, spec.actuator(el.get("name")))
    for el in root.iter("key"):
        k = spec.key(el.get("name"))
        put(el, "qpos", k.qpos)
        put(el, "ctrl", k.ctrl)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def _as_json(x: torch.Tensor) -> float | list:
    """A scalar or width-1 field as a float, a vector as a list."""
    x = x.detach().cpu().to(torch.float64)
    return float(x.reshape(())) if x.numel() == 1 else x.tolist()


def _record(
    rm: RobotModel,
    sample: EmbodimentSample,
    truth: TensorDict,
    row: int,
    seed: int,
    index: int | None,
) -> dict[str, Any]:
    desc = describe(rm, sample[row : row + 1], truth[row : row + 1])
    general = desc.general[0]
    joint = desc.joint[0]
    return {
        "robot": rm.name,
        "seed": seed,
        "index": index,
        "ground_truth": {
            "total_mass": float(truth["total_mass"][row, 0]),
            "com": truth["com"][row].tolist(),
            "inertia": truth["inertia"][row].tolist(),
        },
        "general": {name: _as_json(general[sl]) for name, sl in GENERAL_SLICES.items()},
        "joints": {
            name: {f: _as_json(joint[k, sl]) for f, sl in JOINT_SLICES.items()}
            for k, name in enumerate(rm.joint_names)
        },
    }


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m activeid.inspect",
        description="Write the nominal robot and K sampled embodiments as MJCF files with their "
        "ground truth and true descriptions (JSON).",
    )
    p.add_argument(
        "robot", help=f"a registered robot ({', '.join(ROBOT_NAMES)}) or an MJCF .xml path"
    )
    p.add_argument(
        "--samples", type=int, default=4, metavar="K", help="number of samples (default 4)"
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="torch seed (default 0)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument("--trunk", default=None, help="MJCF robots: the free-floating trunk body")
    p.add_argument("--feet", nargs="+", default=(), metavar="GEOM", help="MJCF robots: foot geoms")
    p.add_argument(
        "--max-torque",
        type=float,
        default=None,
        metavar="NM",
        help="MJCF robots: torque limit for joints whose file gives none",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the inspector.

    Args:
        argv: Command-line arguments (without the program name); ``None`` reads ``sys.argv``.

    Returns:
        The exit status (0). Usage errors (unknown robot, unsuitable MJCF, bad options) exit with
        status 2 through ``argparse``.
    """
    parser = _parser()
    args = parser.parse_args(argv)
    if args.samples < 0:
        parser.error(f"--samples must be >= 0, got {args.samples}")
    is_mjcf = args.robot.endswith(".xml")
    if not is_mjcf and (args.trunk or args.feet or args.max_torque is not None):
        parser.error("--trunk, --feet and --max-torque apply to MJCF robots only")
    try:
        if is_mjcf:
            spec = get_robot(
                args.robot,
                trunk=args.trunk,
                foot_geoms=tuple(args.feet),
                max_torque=args.max_torque,
            )
        else:
            spec = get_robot(args.robot)
        rm = load_robot_model(spec)
    except KeyError as err:
        parser.error(err.args[0])
    except RobotModelError as err:
        parser.error(str(err))

    sampler = EmbodimentSampler(rm)
    gen = torch.Generator().manual_seed(args.seed)
    samples = [("nominal", None, sampler.nominal(1))]
    if args.samples:
        batch = sampler.sample(args.samples, gen)
        samples += [(f"sample_{k:03d}", k, batch[k : k + 1]) for k in range(args.samples)]
    gt = GroundTruth(rm)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    row = "{:<12} {:>7} {:>9}  {:<27} {:<23}"
    print(row.format("robot", "index", "mass kg", "com (trunk frame) m", "dims l w h m"))
    for stem, index, s in samples:
        truth = gt.compute(s)
        record = _record(rm, s, truth, 0, args.seed, index)
        mjspec = embodiment_mjspec(rm, s, 0)
        mjspec.modelname = f"{rm.name}_{stem}"
        mjspec.compile()
        (out / f"{stem}.xml").write_text(to_xml_full_precision(mjspec))
        (out / f"{stem}.json").write_text(json.dumps(record, indent=2) + "\n")
        com = " ".join(f"{c:+.4f}" for c in record["ground_truth"]["com"])
        dims = " ".join(f"{d:.3f}" for d in record["general"]["dimensions"])
        idx = "nominal" if index is None else str(index)
        mass = f"{record['ground_truth']['total_mass']:.3f}"
        print(row.format(rm.name, idx, mass, com, dims))
    print(f"wrote {len(samples)} MJCF + JSON pairs to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
