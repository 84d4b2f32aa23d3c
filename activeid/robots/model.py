"""`RobotModel`: one robot's compiled nominal scene and the index maps the other layers need.

Randomization, descriptions, ground truth and the backends all speak about the same bodies, joints
and geoms. This module reads them once from the compiled `MjModel`, so that a robot from the
project's definitions and a user's MJCF file look alike to everything downstream.

Conventions: *bodies* are the robot's bodies (MuJoCo body ids ``1 .. nbody-1``; index 0 here is
the trunk); *joints* are its hinge joints in MuJoCo order (the free joint is excluded), each with
its actuator (actuator ``k`` drives joint ``k``); *geoms* are the robot's geoms (the floor is
excluded).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import mujoco
import numpy as np
import torch

from activeid.robots.builder import FLOOR_NAME, build_scene, compile_scene
from activeid.robots.spec import RobotSpec


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.array(x, dtype=np.float64))


@dataclass(eq=False)
class RobotModel:
    """The compiled nominal scene of one robot plus index maps and nominal values as tensors.

    Attributes:
        spec: The robot's :class:`RobotSpec`.
        mjspec: The scene as an `MjSpec` (kept to rebuild models with new parameters).
        mjmodel: The compiled nominal scene.
        body_ids: ``(B,)`` MuJoCo ids of the robot's bodies (trunk first).
        body_parent: ``(B,)`` index into ``body_ids`` of each body's parent (-1 for the trunk).
        joint_ids: ``(J,)`` MuJoCo ids of the hinge joints.
        joint_body: ``(J,)`` index into ``body_ids`` of each joint's body.
        qpos_adr: ``(J,)`` qpos address of each hinge joint.
        dof_adr: ``(J,)`` dof address of each hinge joint.
        geom_ids: ``(G,)`` MuJoCo ids of the robot's geoms.
        geom_body: ``(G,)`` index into ``body_ids`` of each geom's body.
        geom_is_collider: ``(G,)`` bool: the geom takes part in contacts.
        foot_geoms: ``(F,)`` indices into ``geom_ids`` of foot geoms.
        num_children: ``(J,)`` number of direct child joints of each joint.
        joint_names: Hinge joint names, in order.
        nominal: Nominal values as float64 tensors (see :func:`load_robot_model`).
    """

    spec: RobotSpec
    mjspec: mujoco.MjSpec
    mjmodel: mujoco.MjModel
    body_ids: np.ndarray
    body_parent: np.ndarray
    joint_ids: np.ndarray
    joint_body: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    geom_ids: np.ndarray
    geom_body: np.ndarray
    geom_is_collider: np.ndarray
    foot_geoms: np.ndarray
    num_children: np.ndarray
    joint_names: tuple[str, ...]
    nominal: dict[str, torch.Tensor] = field(repr=False)

    @property
    def num_joints(self) -> int:
        """Number of hinge joints J."""
        return len(self.joint_ids)

    @property
    def num_bodies(self) -> int:
        """Number of robot bodies B (world excluded)."""
        return len(self.body_ids)

    @property
    def name(self) -> str:
        """The robot's name."""
        return self.spec.name

    def nominal_qpos(self, base_height: float) -> np.ndarray:
        """``(nq,)`` the nominal pose with the trunk at ``(0, 0, base_height)``, identity quat."""
        q = self.mjmodel.key_qpos[0].copy()
        q[2] = base_height
        return q


def _children(body_parent: np.ndarray, joint_body: np.ndarray) -> np.ndarray:
    has_joint = np.zeros(len(body_parent), dtype=bool)
    has_joint[joint_body] = True
    counts = np.zeros(len(body_parent), dtype=np.int64)

    # A child joint sits on a descendant body reached through joint-less (welded) bodies.
    def first_jointed_ancestor(b: int) -> int:
        p = body_parent[b]
        while p >= 0 and not has_joint[p] and p != 0:
            p = body_parent[p]
        return p

    for b in joint_body:
        a = first_jointed_ancestor(b)
        if a >= 0:
            counts[a] += 1
    return counts[joint_body]


@lru_cache(maxsize=32)
def load_robot_model(spec: RobotSpec) -> RobotModel:
    """Build, compile and index one robot's nominal scene (cached per spec).

    ``nominal`` holds float64 tensors: ``body_pos``, ``body_quat`` ``(B, 4)``, ``body_mass``,
    ``body_inertia``, ``body_ipos``, ``body_iquat``; ``jnt_axis``, ``jnt_pos``, ``jnt_range``,
    ``damping``, ``armature``, ``frictionloss``, ``stiffness``, ``home``, ``max_torque``,
    ``max_velocity`` (per joint); ``geom_size``, ``geom_pos``, ``geom_quat``, ``geom_rbound``,
    ``geom_aabb``, ``geom_type`` (per geom); and scalars ``kp``, ``kd``, ``action_scale``.
    """
    mjspec = build_scene(spec)
    m = compile_scene(mjspec)
    trunk_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, spec.trunk)
    body_ids = np.array([b for b in range(1, m.nbody) if m.body_rootid[b] == trunk_id])
    index = {int(b): k for k, b in enumerate(body_ids)}
    body_parent = np.array([index.get(int(m.body_parentid[b]), -1) for b in body_ids])
    joint_ids = np.array([j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE])
    joint_body = np.array([index[int(m.jnt_bodyid[j])] for j in joint_ids])
    act_joint = m.actuator_trnid[:, 0]
    if not np.array_equal(act_joint, joint_ids):
        raise AssertionError("actuators must drive the hinge joints in order")
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_NAME)
    geom_ids = np.array(
        [g for g in range(m.ngeom) if g != floor and int(m.geom_bodyid[g]) in index]
    )
    geom_body = np.array([index[int(m.geom_bodyid[g])] for g in geom_ids])
    collider = (m.geom_contype[geom_ids] != 0) | (m.geom_conaffinity[geom_ids] != 0)
    foot = np.array([k for k, g in enumerate(geom_ids) if m.nuser_geom and m.geom_user[g, 0] > 0.5])
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joint_ids)
    nominal = {
        "body_pos": _t(m.body_pos[body_ids]),
        "body_quat": _t(m.body_quat[body_ids]),
        "body_mass": _t(m.body_mass[body_ids]),
        "body_inertia": _t(m.body_inertia[body_ids]),
        "body_ipos": _t(m.body_ipos[body_ids]),
        "body_iquat": _t(m.body_iquat[body_ids]),
        "jnt_axis": _t(m.jnt_axis[joint_ids]),
        "jnt_pos": _t(m.jnt_pos[joint_ids]),
        "jnt_range": _t(m.jnt_range[joint_ids]),
        "damping": _t(m.dof_damping[m.jnt_dofadr[joint_ids]]),
        "armature": _t(m.dof_armature[m.jnt_dofadr[joint_ids]]),
        "frictionloss": _t(m.dof_frictionloss[m.jnt_dofadr[joint_ids]]),
        "stiffness": _t(m.jnt_stiffness[joint_ids]),
        "home": _t(m.key_qpos[0][m.jnt_qposadr[joint_ids]]),
        "max_torque": _t([spec.max_torque[n] for n in names]),
        "max_velocity": _t([spec.max_velocity[n] for n in names]),
        "geom_size": _t(m.geom_size[geom_ids]),
        "geom_pos": _t(m.geom_pos[geom_ids]),
        "geom_quat": _t(m.geom_quat[geom_ids]),
        "geom_rbound": _t(m.geom_rbound[geom_ids]),
        "geom_aabb": _t(m.geom_aabb[geom_ids]),
        "geom_type": torch.as_tensor(m.geom_type[geom_ids].astype(np.int64)),
        "kp": torch.tensor(float(spec.kp), dtype=torch.float64),
        "kd": torch.tensor(float(spec.kd), dtype=torch.float64),
        "action_scale": torch.tensor(float(spec.action_scale), dtype=torch.float64),
    }
    return RobotModel(
        spec=spec,
        mjspec=mjspec,
        mjmodel=m,
        body_ids=body_ids,
        body_parent=body_parent,
        joint_ids=joint_ids,
        joint_body=joint_body,
        qpos_adr=m.jnt_qposadr[joint_ids].copy(),
        dof_adr=m.jnt_dofadr[joint_ids].copy(),
        geom_ids=geom_ids,
        geom_body=geom_body,
        geom_is_collider=collider,
        foot_geoms=foot,
        num_children=_children(body_parent, joint_body),
        joint_names=names,
        nominal=nominal,
    )
