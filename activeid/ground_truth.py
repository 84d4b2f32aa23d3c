"""Ground truth of sampled embodiments, computed by Pinocchio.

One Pinocchio model per robot is built once from the compiled nominal MuJoCo model and then
*updated in place* for every sampled embodiment (joint placements, joint axes, link inertias);
nothing is re-parsed. For each embodiment it gives, at the nominal pose (trunk at the origin with
identity orientation, joints at their nominal positions, so world axes = trunk axes):

* total mass (kg), whole-body COM (m) and the composite inertia about the COM (3x3, kg m^2),
* every robot body's placement (rotation and position) in the trunk frame, from which the
  descriptions take joint anchors and axes, link COMs and the robot's bounding box.

MuJoCo <-> Pinocchio conventions, all handled here:

* **Tree.** Each robot body with a hinge gets one Pinocchio joint whose frame is the MuJoCo body
  frame translated to the joint anchor (``jnt_pos``). Bodies without a joint are welded: their
  inertia is added to the parent joint's. Joint order is MuJoCo's hinge order.
* **Hinge axes** are ``JointModelRevoluteUnaligned`` with the nominal MuJoCo axis (in the body
  frame); a randomized axis tilts the joint's placement instead, so no joint model is replaced.
* **Free-flyer configuration.** MuJoCo ``qpos[3:7]`` is a quaternion ``w x y z``; Pinocchio's
  free-flyer uses ``x y z w``. (:func:`mujoco_to_pinocchio_qpos` converts.)
* **Free-flyer velocity.** MuJoCo's free-joint ``qvel`` is (linear velocity in the world frame,
  angular velocity in the body frame); Pinocchio's is the spatial velocity (linear, angular), both
  in the body frame. (:func:`mujoco_to_pinocchio_qvel` converts.)
* **Inertia.** MuJoCo stores principal moments with the principal frame ``(ipos, iquat)`` in the
  body frame; Pinocchio takes mass, COM and the full 3x3 rotational inertia about the COM.
"""

from __future__ import annotations

import importlib.util
from collections import deque

import numpy as np
import torch
from tensordict import TensorDict

from activeid.randomization import EmbodimentSample
from activeid.robots.model import RobotModel

_has_pinocchio = importlib.util.find_spec("pinocchio") is not None


def _pin():  # noqa: ANN202
    if not _has_pinocchio:
        raise ImportError("ground truth needs Pinocchio: pip install pin")
    import pinocchio

    return pinocchio


def quat_to_matrix(q: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Rotation matrix ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` in MuJoCo order
    ``w x y z``: a float64 array for array-likes, a tensor of ``q``'s dtype for a tensor."""
    xp = torch if isinstance(q, torch.Tensor) else np
    if xp is np:
        q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_xyzw(rot: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` in Pinocchio order ``x y z w`` of rotation matrices
    ``(..., 3, 3)`` (Shepperd's method: each row uses the largest of the four diagonal
    combinations, so no division is ill-conditioned)."""
    r = rot.reshape(*rot.shape[:-2], 9)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r.unbind(-1)
    # Row k of `cand` is 4 q q_k (order x y z w) for the k-th choice of the pivot component.
    cand = torch.stack(
        [
            torch.stack([1 + r00 - r11 - r22, r01 + r10, r02 + r20, r21 - r12], -1),
            torch.stack([r01 + r10, 1 - r00 + r11 - r22, r12 + r21, r02 - r20], -1),
            torch.stack([r02 + r20, r12 + r21, 1 - r00 - r11 + r22, r10 - r01], -1),
            torch.stack([r21 - r12, r02 - r20, r10 - r01, 1 + r00 + r11 + r22], -1),
        ],
        -2,
    )
    pivot = cand.diagonal(dim1=-2, dim2=-1).max(-1).indices  # argmax is slow on a strided view
    q = cand.gather(-2, pivot[..., None, None].expand(*pivot.shape, 1, 4))[..., 0, :]
    return q / q.norm(dim=-1, keepdim=True)


def mujoco_to_pinocchio_qpos(qpos: np.ndarray) -> np.ndarray:
    """MuJoCo free-base ``qpos`` (quaternion ``w x y z``) -> Pinocchio ``q`` (``x y z w``)."""
    q = np.array(qpos, dtype=np.float64)
    q[3:7] = np.asarray(qpos)[[4, 5, 6, 3]]
    return q


def mujoco_to_pinocchio_qvel(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """MuJoCo free-base ``qvel`` (linear world, angular body) -> Pinocchio ``v`` (both body)."""
    v = np.array(qvel, dtype=np.float64)
    rot = quat_to_matrix(np.asarray(qpos)[3:7])
    v[0:3] = rot.T @ np.asarray(qvel)[0:3]
    return v


class GroundTruth:
    """Pinocchio model of one robot, updated in place per embodiment.

    Args:
        robot: The robot's compiled nominal model.
    """

    def __init__(self, robot: RobotModel) -> None:
        pin = _pin()
        self.pin = pin
        self.robot = robot
        nb = robot.num_bodies
        self.body_joint = np.zeros(nb, dtype=np.int64)  # Pinocchio joint id carrying each body
        joint_of_body = dict(zip(robot.joint_body.tolist(), range(robot.num_joints), strict=True))
        self.welded_bodies: list[int] = []  # bodies without a hinge, parents first
        model = pin.Model()
        self.body_joint[0] = model.addJoint(
            0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root"
        )
        for b in range(1, nb):
            parent = int(robot.body_parent[b])
            if b in joint_of_body:
                k = joint_of_body[b]
                axis = robot.nominal["jnt_axis"][k].numpy()
                jid = model.addJoint(
                    int(self.body_joint[parent]),
                    pin.JointModelRevoluteUnaligned(axis / np.linalg.norm(axis)),
                    pin.SE3.Identity(),
                    robot.joint_names[k],
                )
                self.body_joint[b] = jid
            else:
                self.body_joint[b] = self.body_joint[parent]
                self.welded_bodies.append(b)
        for j in range(1, model.njoints):
            model.appendBodyToJoint(j, pin.Inertia.Zero(), pin.SE3.Identity())
        hinge_ids = [int(self.body_joint[robot.joint_body[k]]) for k in range(robot.num_joints)]
        if hinge_ids != list(range(2, 2 + robot.num_joints)):
            raise AssertionError("Pinocchio joint order must follow MuJoCo's hinge order")
        self.model = model
        self.data = model.createData()
        self._body_quat = robot.nominal["body_quat"].numpy()
        self._body_rot = quat_to_matrix(self._body_quat)
        self._iquat_rot = quat_to_matrix(robot.nominal["body_iquat"].numpy())
        self._jnt_pos = robot.nominal["jnt_pos"].numpy()
        self._qpos0 = robot.mjmodel.qpos0[robot.qpos_adr].copy()
        axis = robot.nominal["jnt_axis"].numpy()
        self._nominal_axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        self._hinge_body = torch.from_numpy(robot.joint_body)
        self._hinge_parent = torch.from_numpy(robot.body_parent[robot.joint_body])
        self._body_joint = torch.from_numpy(self.body_joint)

    def _frames(self, sample: EmbodimentSample) -> dict[str, np.ndarray]:
        """Batched (torch, over all N) joint placements, joint inertias and body frames.

        A randomized hinge axis is realised by rotating the joint frame (``tilt``: the rotation
        taking the nominal axis onto the sampled one), so that each Pinocchio joint keeps its
        nominal axis and no joint model is replaced per sample.
        """
        robot = self.robot
        n, nb = sample.batch_size[0], robot.num_bodies
        body_rot = torch.from_numpy(self._body_rot)
        jnt_pos = torch.from_numpy(self._jnt_pos)
        tilt = torch.from_numpy(_rotation_between(self._nominal_axis, sample.jnt_axis.numpy()))
        untilt = tilt.transpose(-1, -2)
        # Each body's frame in the frame of the Pinocchio joint carrying it, at zero joint angles:
        # a hinge body's follows from its own joint alone, a welded body's from its parent's.
        # index_select/index_copy_ and einsum against the per-body constants: advanced indexing and
        # broadcast matmul over (N, B) are several times slower on the CPU.
        hinge_body, parent = self._hinge_body, self._hinge_parent
        fr = torch.eye(3, dtype=torch.float64).repeat(n, nb, 1, 1)  # (N, B, 3, 3)
        fp = torch.zeros(n, nb, 3, dtype=torch.float64)  # (N, B, 3)
        fr.index_copy_(1, hinge_body, untilt)
        fp.index_copy_(1, hinge_body, -(untilt @ jnt_pos[:, :, None])[..., 0])
        for b in self.welded_bodies:
            up = int(robot.body_parent[b])
            fp[:, b] = (fr[:, up] @ sample.body_pos[:, b, :, None])[..., 0] + fp[:, up]
            fr[:, b] = fr[:, up] @ body_rot[b]
        # Joint placements in their parent joint's frame, all hinges at once.
        fr_parent = fr.index_select(1, parent)
        r = torch.einsum("njab,jbc->njac", fr_parent, body_rot.index_select(0, hinge_body))
        hinge_pos = sample.body_pos.index_select(1, hinge_body)
        p = (fr_parent @ hinge_pos[..., None])[..., 0] + fp.index_select(1, parent)
        place_r = r @ tilt
        place_p = p + (r @ jnt_pos[:, :, None])[..., 0]
        # Dynamic parameters [m, m c, I_origin (xx, xy, yy, xz, yz, zz)] are linear, so the bodies
        # welded to one joint simply add up.
        rot = torch.einsum("nbij,bjk->nbik", fr, torch.from_numpy(self._iquat_rot))
        i_com = (rot * sample.body_inertia[..., None, :]) @ rot.transpose(-1, -2)
        c = (fr @ sample.body_ipos[..., None])[..., 0] + fp
        mass = sample.body_mass
        i_origin = i_com + mass[..., None, None] * (
            (c * c).sum(-1)[..., None, None] * torch.eye(3, dtype=torch.float64)
            - c[..., :, None] * c[..., None, :]
        )
        rows, cols = [0, 0, 1, 0, 1, 2], [0, 1, 1, 2, 2, 2]
        body_params = torch.cat(
            [mass[..., None], mass[..., None] * c, i_origin[..., rows, cols]], -1
        )
        joint_params = torch.zeros(
            body_params.shape[0], self.model.njoints, 10, dtype=torch.float64
        )
        joint_params.index_add_(1, self._body_joint, body_params)
        return {
            "placement": torch.cat([place_p, matrix_to_xyzw(place_r)], -1).numpy(),
            "params": joint_params.numpy(),
            "frame_r": fr.numpy(),
            "frame_p": fp.numpy(),
        }

    def compute(self, sample: EmbodimentSample) -> TensorDict:
        """Ground truth of every embodiment in ``sample`` at its nominal pose, in the trunk frame.

        Returns:
            TensorDict with batch ``[N]`` (float64): ``total_mass (N, 1)``, ``com (N, 3)``,
            ``inertia (N, 3, 3)`` (about the COM), ``body_rot (N, B, 3, 3)`` and
            ``body_pos (N, B, 3)`` (body frames in the trunk frame).
        """
        pin, model, data = self.pin, self.model, self.data
        n = sample.batch_size[0]
        f = self._frames(sample)
        placement, params = f["placement"], f["params"]
        set_placement, set_inertia = model.jointPlacements.__setitem__, model.inertias.__setitem__
        from_params, to_se3 = pin.Inertia.FromDynamicParameters, pin.XYZQUATToSE3
        homogeneous = pin.SE3.homogeneous.fget
        hinges = range(2, model.njoints)
        # Pinocchio's joint placements are the model's frames at qpos0 (a hinge's ``ref``), so its
        # angles count from there; MuJoCo's joint positions are absolute.
        q_nom = sample.nominal_position.numpy() - self._qpos0
        q = pin.neutral(model)
        zero_v = np.zeros(model.nv)
        total_mass = np.empty((n, 1))
        com = np.empty((n, 3))
        inertia = np.empty((n, 3, 3))
        joint_h = np.empty((n, model.njoints, 4, 4))
        # Per-item access to Pinocchio's vectors costs more than the item, so the loop body stays in
        # C: setters and getters mapped over the rows (drained by a zero-length deque), and oMi read
        # through one tolist().
        for i in range(n):
            deque(map(set_placement, hinges, map(to_se3, placement[i])), maxlen=0)
            deque(map(set_inertia, hinges, map(from_params, params[i, 2:])), maxlen=0)
            set_inertia(1, from_params(params[i, 1]))
            q[7:] = q_nom[i]
            pin.ccrba(model, data, q, zero_v)  # runs the forward kinematics too
            ig = data.Ig
            total_mass[i, 0] = ig.mass
            com[i] = data.com[0]
            inertia[i] = ig.inertia
            joint_h[i] = list(map(homogeneous, data.oMi.tolist()))
        h = joint_h[:, self.body_joint]  # (N, B, 4, 4)
        body_rot = h[..., :3, :3] @ f["frame_r"]
        body_pos = np.einsum("nbij,nbj->nbi", h[..., :3, :3], f["frame_p"]) + h[..., :3, 3]
        return TensorDict(
            {
                "total_mass": torch.from_numpy(total_mass),
                "com": torch.from_numpy(com),
                "inertia": torch.from_numpy(inertia),
                "body_rot": torch.from_numpy(body_rot),
                "body_pos": torch.from_numpy(body_pos),
            },
            batch_size=[n],
        )


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` taking unit vectors ``a (J, 3)`` onto ``b (N, J, 3)``
    (shortest arc)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    a = np.broadcast_to(a, b.shape)
    v = np.cross(a, b)
    c = (a * b).sum(-1)
    vx = np.zeros(b.shape + (3,))
    vx[..., 0, 1], vx[..., 0, 2] = -v[..., 2], v[..., 1]
    vx[..., 1, 0], vx[..., 1, 2] = v[..., 2], -v[..., 0]
    vx[..., 2, 0], vx[..., 2, 1] = -v[..., 1], v[..., 0]
    # Rodrigues in the form R = I + [v] + [v]^2 / (1 + c), with [v]^2 = v v^T - |v|^2 I; sampled
    # tilts are far from 180 degrees.
    vv = v[..., :, None] * v[..., None, :] - (v * v).sum(-1)[..., None, None] * np.eye(3)
    return np.eye(3) + vx + vv / (1.0 + c)[..., None, None]
