"""Build MuJoCo models of robots with `mujoco.MjSpec`.

:func:`robot_mjspec` turns a :class:`~activeid.robots.spec.RobotSpec` into a bare robot
(from the project's definition, or by parsing the user's MJCF), and :func:`build_scene` adds what
every simulated robot here shares:

* a flat floor;
* one PD position actuator per hinge joint: ``tau = kp (ctrl - q) - kd qd``, clipped at the joint's
  torque limit (``forcerange``); ``ctrl`` is the joint target ``q_nom + sigma a``. The torque-speed
  limit that makes the joint's max velocity act on the dynamics is applied by the env through the
  same ``forcerange`` (see :mod:`activeid.actuation`);
* collision filtering: robot geoms collide with the floor only (``contype=1, conaffinity=0`` on the
  robot, ``contype=0, conaffinity=1`` on the floor), all with ``condim=3``;
* simulation options suited to RL throughput: ``timestep=0.005`` s (4 substeps per 50 Hz control
  step), ``implicitfast`` integrator (treats the PD's ``kd`` and joint damping implicitly, which
  keeps light links stable at this step), Newton solver with 4 iterations and 8 line-search
  iterations, pyramidal friction cones;
* a keyframe ``nominal``: trunk at the origin with identity orientation, joints at their nominal
  positions;
* joint ranges clipped to [-pi, pi], the domain the randomization and descriptions use: ANYmal C's
  +-3 pi hip and knee ranges (unlimited joints) become +-pi, and so do the ends beyond it of Go2's
  thighs (front up to 3.49 rad, rear 4.54) and T1's shoulder pitch (-3.31).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from activeid.robots.spec import RobotSpec

PHYSICS_DT = 0.005
SUBSTEPS = 4
CONTROL_DT = PHYSICS_DT * SUBSTEPS
SOLVER_ITERATIONS = 4
SOLVER_LS_ITERATIONS = 8
FLOOR_NAME = "floor"

_GEOM_TYPES = {
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}


class RobotModelError(ValueError):
    """A robot model is malformed or unsuitable (the message names what is wrong)."""


def _definition_mjspec(d: dict) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.modelname = d["name"]
    bodies: dict[str, mujoco.MjsBody] = {"world": spec.worldbody}
    for b in d["bodies"]:
        parent = bodies[b["parent"]]
        body = parent.add_body(
            name=b["name"],
            pos=b["pos"],
            quat=b["quat"],
            mass=b["mass"],
            ipos=b["ipos"],
            iquat=b["iquat"],
            inertia=b["inertia"],
            explicitinertial=True,
        )
        bodies[b["name"]] = body
        if b["parent"] == "world":
            body.add_freejoint(name="root")
        j = b["joint"]
        if j is not None:
            body.add_joint(
                name=j["name"],
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=j["axis"],
                pos=j["pos"],
                range=j["range"],
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                armature=j["armature"],
                damping=j["damping"],
                frictionloss=j["frictionloss"],
                stiffness=j["stiffness"],
            )
        for k, g in enumerate(b["geoms"]):
            size = list(g["size"]) + [0.0] * (3 - len(g["size"]))
            body.add_geom(
                name=g["name"] or f"{b['name']}_{'foot' if g['foot'] else 'collision'}_{k}",
                type=_GEOM_TYPES[g["type"]],
                size=size,
                pos=g["pos"],
                quat=g["quat"],
                friction=g["friction"],
                userdata=[1.0 if g["foot"] else 0.0],
            )
    return spec


def _mjcf_mjspec(robot: RobotSpec) -> mujoco.MjSpec:
    path = Path(robot.mjcf_path)
    if not path.is_file():
        raise RobotModelError(f"MJCF file not found: {path}")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        spec.compile()
    except Exception as err:  # MuJoCo raises ValueError with its own parser message
        raise RobotModelError(f"could not load MJCF file {path}: {err}") from err
    return spec


def robot_mjspec(robot: RobotSpec) -> mujoco.MjSpec:
    """Return the bare robot (no floor, actuators or options) as an `MjSpec`."""
    if robot.definition is not None:
        return _definition_mjspec(robot.definition)
    return _mjcf_mjspec(robot)


def _check_structure(spec: mujoco.MjSpec, robot: RobotSpec) -> mujoco.MjsBody:
    """Validate the tree: one free-floating trunk, hinge joints only; return the trunk body."""
    trunk = spec.body(robot.trunk)
    if trunk is None:
        names = [b.name for b in spec.bodies if b.name and b.name != "world"]
        raise RobotModelError(
            f"{robot.name}: trunk body {robot.trunk!r} not found; bodies: {', '.join(names)}"
        )
    free = [j for j in trunk.joints if j.type == mujoco.mjtJoint.mjJNT_FREE]
    if not free or trunk.parent.name != "world":
        raise RobotModelError(
            f"{robot.name}: trunk body {robot.trunk!r} must be a child of the world with a free "
            "joint (a free-base robot)"
        )
    for j in spec.joints:
        if j.type == mujoco.mjtJoint.mjJNT_FREE and j.parent.name != robot.trunk:
            raise RobotModelError(f"{robot.name}: more than one free joint (body {j.parent.name})")
        if j.type in (mujoco.mjtJoint.mjJNT_BALL, mujoco.mjtJoint.mjJNT_SLIDE):
            raise RobotModelError(
                f"{robot.name}: joint {j.name!r} is a ball/slide joint; only hinge joints are "
                "supported below the free base"
            )
    for b in spec.bodies:
        if (
            b.name != "world"
            and len([j for j in b.joints if j.type != mujoco.mjtJoint.mjJNT_FREE]) > 1
        ):
            raise RobotModelError(f"{robot.name}: body {b.name!r} has more than one hinge joint")
    hinges = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    if not hinges:
        raise RobotModelError(f"{robot.name}: the model has no hinge joints")
    for j in hinges:
        body = j.parent
        while body.name not in (robot.trunk, "world"):
            body = body.parent
        if body.name == "world":
            raise RobotModelError(
                f"{robot.name}: hinge joint {j.name!r} (body {j.parent.name!r}) is not part of the "
                f"robot below its trunk {robot.trunk!r}; remove it or the body it moves (doors, "
                "props and other scenery are not supported)"
            )
    return trunk


def build_scene(robot: RobotSpec) -> mujoco.MjSpec:
    """Build the simulated scene of one robot: robot, floor, PD actuators, options, keyframe.

    Raises:
        RobotModelError: When the model is malformed or unsuitable (no free trunk, ball or slide
            joints, hinges outside the robot, unknown or mesh foot geoms, no primitive collider,
            missing torque limits).
    """
    spec = robot_mjspec(robot)
    _check_structure(spec, robot)

    # The project owns actuation, contacts and options: drop what a user file brought along.
    for a in list(spec.actuators):
        spec.delete(a)
    for k in list(spec.keys):
        spec.delete(k)
    for s in list(spec.sensors):
        spec.delete(s)
    for e in list(spec.excludes):
        spec.delete(e)
    for p in list(spec.pairs):
        spec.delete(p)
    for eq in list(spec.equalities):
        spec.delete(eq)
    # ... and its ground and lights: the scene is the robot on the project's floor.
    ground = (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD)
    for g in list(spec.worldbody.geoms):
        if g.type in ground or g.name == FLOOR_NAME:
            spec.delete(g)
    for light in list(spec.worldbody.lights):
        spec.delete(light)

    feet = set(robot.foot_geoms)
    known = {g.name for g in spec.geoms}
    missing = feet - known
    if missing:
        raise RobotModelError(
            f"{robot.name}: foot geoms not found: {sorted(missing)}; "
            f"named geoms: {sorted(n for n in known if n)}"
        )
    not_primitive = (
        mujoco.mjtGeom.mjGEOM_MESH,
        mujoco.mjtGeom.mjGEOM_HFIELD,
        mujoco.mjtGeom.mjGEOM_SDF,
    )
    mesh_feet = sorted(g.name for g in spec.geoms if g.name in feet and g.type in not_primitive)
    if mesh_feet:
        raise RobotModelError(
            f"{robot.name}: foot geoms {mesh_feet} are meshes; only primitive geoms (sphere, "
            "capsule, ellipsoid, cylinder, box) collide here: give each foot a primitive "
            "collision geom and name that one"
        )
    colliders = 0
    for g in spec.geoms:
        if g.type in not_primitive:
            # Visual meshes are fine; mesh colliders are not (primitives only, for throughput).
            g.contype, g.conaffinity = 0, 0
            continue
        is_collider = g.contype != 0 or g.conaffinity != 0
        if g.name in feet:
            g.userdata = [1.0]
        if is_collider:
            g.contype, g.conaffinity, g.condim = 1, 0, 3
            colliders += 1
    if colliders == 0:
        raise RobotModelError(
            f"{robot.name}: no primitive collision geom is left (mesh colliders are turned off: "
            "primitives only), so the robot would fall through the floor; add primitive "
            "collision geoms"
        )

    spec.worldbody.add_geom(
        name=FLOOR_NAME,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.0, 0.0, 0.05],
        contype=0,
        conaffinity=1,
        condim=3,
        friction=[1.0, 0.005, 0.0001],
    )
    spec.worldbody.add_light(pos=[0, 0, 3], dir=[0, 0, -1])

    opt = spec.option
    opt.timestep = PHYSICS_DT
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.iterations = SOLVER_ITERATIONS
    opt.ls_iterations = SOLVER_LS_ITERATIONS
    opt.gravity = [0.0, 0.0, -9.81]

    hinges = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    half_turn = 180.0 if spec.compiler.degree else np.pi  # a user file may give angles in degrees
    for j in hinges:
        if j.limited == mujoco.mjtLimited.mjLIMITED_FALSE or j.range[0] >= j.range[1]:
            j.range = [-half_turn, half_turn]
        j.range = np.clip(j.range, -half_turn, half_turn)
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        # The torque limit lives in the actuator's forcerange (randomized); a joint-level cap from
        # the file would silently clip a sampled limit above it.
        j.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
    no_limit = [j.name for j in hinges if j.name not in robot.max_torque]
    if no_limit:
        raise RobotModelError(f"{robot.name}: no torque limit for joints {no_limit}")
    for j in hinges:
        tau = robot.max_torque[j.name]
        spec.add_actuator(
            name=j.name,
            target=j.name,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE,
            gainprm=[robot.kp] + [0.0] * 9,
            biasprm=[0.0, -robot.kp, -robot.kd] + [0.0] * 7,
            forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            forcerange=[-tau, tau],
            ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE,
        )
    home = np.array([robot.home.get(j.name, 0.0) for j in hinges])
    qpos = np.concatenate([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], home])
    spec.add_key(name="nominal", qpos=qpos.tolist(), ctrl=home.tolist())
    return spec


def compile_scene(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile a scene and clear the frame-coincidence flags that randomization would invalidate.

    MuJoCo skips transforms for bodies whose inertial frame coincides with the body frame
    (``body_sameframe``), geoms that sit on a body or inertial frame (``geom_sameframe``) and treats
    some bodies as "simple" for the mass matrix. A randomized COM breaks all three, so they are
    switched off once here (a small, constant cost per step).
    """
    try:
        model = spec.compile()
    except Exception as err:
        raise RobotModelError(f"could not compile {spec.modelname!r}: {err}") from err
    model.body_sameframe[:] = 0
    model.geom_sameframe[:] = 0
    model.site_sameframe[:] = 0
    model.body_simple[:] = 0
    model.dof_simplenum[:] = 0
    return model
