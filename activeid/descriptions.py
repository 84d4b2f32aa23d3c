"""URMA embodiment descriptions: the field layout, their normalization, and how they are computed.

A description is what URMA networks read about a robot, and what the identifier predicts.

* The **joint description** (one row per joint, width :data:`JOINT_DESCRIPTION_DIM`) holds the
  paper's joint-level list: joint position (anchor) and axis relative to the trunk, the child
  link's mass, principal inertia and COM relative to the trunk, the number of direct child joints,
  the nominal position, max torque and velocity, damping, rotor inertia (armature), stiction
  (frictionloss), stiffness and the range of motion.
* The **general description** (width :data:`GENERAL_DESCRIPTION_DIM`) holds the PD gains kp and
  kd, the action scaling factor, total mass, the robot's dimensions (length, width, height of the
  bounding box of its collision geometry and joint anchors) and the trunk's mass, principal
  inertia and COM.

Every kinematic quantity is taken at the *nominal pose* (trunk at the origin with identity
orientation, joints at their nominal positions) in the trunk frame. The same code computes the
nominal descriptions (policy inputs) and the true ones (identification targets).

Normalization is affine and the same for every robot: ``normalized = (physical - offset) / scale``,
except for masses and inertias of links, which span orders of magnitude and are normalized in
log10: ``normalized = (log10(physical) - offset) / scale`` (units marked ``log10`` below).
The constants map each field's values over the four robots under the default extreme
randomization to roughly [-1, 1] (the extreme samples reach about +-2: kd, trunk inertia). That
is a common scale, not an equal weight in the identification MSE: a field that spreads little
within one robot (a joint's nominal position, ±0.3 rad of a ±pi scale) adds little to it, and the
four friction-like fields (damping, rotor inertia, stiction, stiffness), sampled over their whole
ranges, add most. (The authors' URMA code uses fixed divisors in the
same spirit, e.g. torque / 800 - 1; ours are tighter because they double as regression targets.
Positions, joint anchors and COMs, are trunk-frame metres over a fixed scale, not relative to
the robot's bounding box as there: the box's dimensions are themselves a target.)

The general fields are not appended to every joint row, as the authors' URMA code does: the
policy's and identifier's joint encoders read the joint rows alone, and the general description
enters beside the pooled joint latent (:mod:`activeid.modules.urma`); the paper's two lists are
kept apart, as its two identification heads are.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from activeid.ground_truth import quat_to_matrix

#: Joint-level fields in order: (name, width, offset, scale, unit).
JOINT_FIELDS: tuple[tuple[str, int, float, float, str], ...] = (
    ("position", 3, 0.0, 0.5, "m"),
    ("axis", 3, 0.0, 1.0, "1"),
    ("mass", 1, 0.0, 1.5, "log10 kg"),
    ("com", 3, 0.0, 0.5, "m"),
    ("inertia", 3, -2.5, 2.0, "log10 kg m^2"),
    ("num_children", 1, 1.0, 1.0, "1"),
    ("nominal_position", 1, 0.0, 3.1416, "rad"),
    ("max_torque", 1, 150.0, 150.0, "N m"),
    ("max_velocity", 1, 22.5, 22.5, "rad/s"),
    ("damping", 1, 2.5, 2.5, "N m s/rad"),
    ("rotor_inertia", 1, 0.0075, 0.0075, "kg m^2"),
    ("stiction", 1, 1.5, 1.5, "N m"),
    ("stiffness", 1, 5.0, 5.0, "N m/rad"),
    ("range", 2, 0.0, 3.1416, "rad"),
)
#: General fields in order: (name, width, offset, scale, unit).
GENERAL_FIELDS: tuple[tuple[str, int, float, float, str], ...] = (
    ("kp", 1, 60.0, 60.0, "N m/rad"),
    ("kd", 1, 1.5, 1.5, "N m s/rad"),
    ("action_scale", 1, 0.5, 0.5, "rad"),
    ("total_mass", 1, 50.0, 50.0, "kg"),
    ("dimensions", 3, 0.75, 0.75, "m"),
    ("trunk_mass", 1, 20.0, 20.0, "kg"),
    ("trunk_inertia", 3, -0.5, 1.0, "log10 kg m^2"),
    ("trunk_com", 3, 0.0, 0.1, "m"),
)


def _slices(fields: tuple[tuple[str, int, float, float, str], ...]) -> dict[str, slice]:
    out, start = {}, 0
    for name, width, *_ in fields:
        out[name] = slice(start, start + width)
        start += width
    return out


JOINT_SLICES: dict[str, slice] = _slices(JOINT_FIELDS)
"""Field name -> columns of the joint description."""
GENERAL_SLICES: dict[str, slice] = _slices(GENERAL_FIELDS)
"""Field name -> columns of the general description."""
JOINT_DESCRIPTION_DIM: int = sum(f[1] for f in JOINT_FIELDS)
GENERAL_DESCRIPTION_DIM: int = sum(f[1] for f in GENERAL_FIELDS)
JOINT_UNITS: dict[str, str] = {f[0]: f[4].removeprefix("log10 ") for f in JOINT_FIELDS}
GENERAL_UNITS: dict[str, str] = {f[0]: f[4].removeprefix("log10 ") for f in GENERAL_FIELDS}


def _affine(
    fields: tuple[tuple[str, int, float, float, str], ...],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    offset = torch.cat([torch.full((w,), o, dtype=torch.float64) for _, w, o, _, _ in fields])
    scale = torch.cat([torch.full((w,), s, dtype=torch.float64) for _, w, _, s, _ in fields])
    log = torch.cat(
        [torch.full((w,), u.startswith("log10"), dtype=torch.bool) for _, w, _, _, u in fields]
    )
    return offset, scale, log


@dataclass(frozen=True)
class Normalizer:
    """Map between physical and normalized descriptions (last dimension = fields).

    Attributes:
        offset: ``(D,)`` physical value (or its log10) that maps to 0.
        scale: ``(D,)`` physical distance (or log10 ratio) that maps to 1.
        log: ``(D,)`` bool: the column is normalized in log10.
    """

    offset: torch.Tensor
    scale: torch.Tensor
    log: torch.Tensor
    _copies: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def _like(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``offset``, ``scale``, ``log`` on ``x``'s device and dtype, copied once per pair (a
        host -> GPU copy at every call would wait for the GPU queue)."""
        key = (x.device, x.dtype)
        if key not in self._copies:
            self._copies[key] = (
                self.offset.to(x),
                self.scale.to(x),
                self.log.to(x.device),
            )
        return self._copies[key]

    def normalize(self, physical: torch.Tensor) -> torch.Tensor:
        """Physical ``(..., D)`` -> normalized ``(..., D)``."""
        offset, scale, log = self._like(physical)
        x = torch.where(log, torch.log10(physical.clamp_min(1e-9)), physical)
        return (x - offset) / scale

    def denormalize(self, normalized: torch.Tensor) -> torch.Tensor:
        """Normalized ``(..., D)`` -> physical ``(..., D)``."""
        offset, scale, log = self._like(normalized)
        x = normalized * scale + offset
        return torch.where(log, torch.pow(10.0, x.clamp(max=6.0)), x)


JOINT_NORMALIZER = Normalizer(*_affine(JOINT_FIELDS))
GENERAL_NORMALIZER = Normalizer(*_affine(GENERAL_FIELDS))


# --- computing descriptions -------------------------------------------------------------------

_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 2, 3, 4, 5, 6  # mjtGeom values


def _geom_world_half_extents(
    geom_type: torch.Tensor, size: torch.Tensor, rot: torch.Tensor
) -> torch.Tensor:
    """Half extents ``(N, G, 3)`` along the trunk axes of primitive geoms of types ``geom_type``
    ``(G,)``, sizes ``size`` ``(N, G, 3)`` and orientations ``rot`` ``(N, G, 3, 3)``.

    This is each geom's exact axis-aligned bounding box (its support function along the axes),
    not the box around the geom's own bounding box: rotating ``[r, r, r]`` would overestimate a
    sphere's extent by up to ``(sqrt(3) - 1) r``, which lifted the spawn height of robots with
    rotated foot spheres (MuJoCo size convention: sphere ``r``; capsule, cylinder ``r, h``).
    Each type's formula runs on that type's geoms only.
    """
    return _grouped_half_extents(_type_groups(geom_type, size.device), size, rot)


def _colliders(robot: "RobotModel") -> tuple[torch.Tensor, torch.Tensor]:  # noqa: F821, UP037
    """The robot's collision geoms: their indices ``(C,)`` and MuJoCo geom types ``(C,)``, the
    geoms that both the dimensions (:func:`describe`) and the start pose (:class:`StartHeight`)
    are measured from."""
    collider = torch.as_tensor(robot.geom_is_collider).nonzero()[:, 0]
    return collider, robot.nominal["geom_type"][collider]


def _type_groups(geom_type: torch.Tensor, device: torch.device) -> list[tuple[int, torch.Tensor]]:
    """The geoms of each type among ``geom_type`` ``(G,)``: ``(type, their indices on device)``."""
    return [
        (kind, (geom_type == kind).nonzero()[:, 0].to(device))
        for kind in geom_type.unique().tolist()
    ]


def _grouped_half_extents(
    groups: list[tuple[int, torch.Tensor]], size: torch.Tensor, rot: torch.Tensor
) -> torch.Tensor:
    """:func:`_geom_world_half_extents` with the geoms' :func:`_type_groups` given."""
    ext = torch.empty(size.shape, dtype=size.dtype, device=size.device)
    for kind, idx in groups:
        ext.index_copy_(
            1, idx, _half_extents(kind, size.index_select(1, idx), rot.index_select(1, idx))
        )
    return ext


def _half_extents(kind: int, size: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """:func:`_geom_world_half_extents` of geoms all of one type ``kind`` (boxes for any type
    without its own formula)."""
    r, h = size[..., 0:1], size[..., 1:2]
    if kind == _SPHERE:
        return r.expand(size.shape)
    if kind in (_CAPSULE, _CYLINDER):
        axis = rot[..., :, 2]  # (N, G, 3) the geom's z axis
        if kind == _CAPSULE:
            return axis.abs() * h + r
        return axis.abs() * h + r * (1.0 - axis * axis).clamp_min(0.0).sqrt()
    if kind == _ELLIPSOID:
        return torch.einsum("ngab,ngb->nga", rot * rot, size * size).sqrt()
    return torch.einsum("ngab,ngb->nga", rot.abs(), size)


@dataclass(frozen=True)
class Descriptions:
    """Physical-unit descriptions of a batch of embodiments.

    Attributes:
        joint: ``(N, J, Dj)`` joint descriptions (columns :data:`JOINT_SLICES`).
        general: ``(N, Dg)`` general descriptions (columns :data:`GENERAL_SLICES`).
        spawn_height: ``(N,)`` trunk height (m) at which the lowest collision geom touches the
            floor at the nominal pose with identity trunk orientation.
        bbox_min: ``(N, 3)`` lower corner of the bounding box in the trunk frame (m).
        collider_pos: ``(N, C, 3)`` positions of the collision geoms at that pose (trunk frame).
        collider_rot: ``(N, C, 3, 3)`` their orientations.
        collider_size: ``(N, C, 3)`` their sizes (MuJoCo's ``geom_size``). With the joint
            anchors and axes of :attr:`joint`, what :class:`StartHeight` needs.
    """

    joint: torch.Tensor
    general: torch.Tensor
    spawn_height: torch.Tensor
    bbox_min: torch.Tensor
    collider_pos: torch.Tensor
    collider_rot: torch.Tensor
    collider_size: torch.Tensor


def describe(robot: "RobotModel", sample: "EmbodimentSample", truth: "TensorDict") -> Descriptions:  # noqa: F821, UP037
    """Compute the physical descriptions of sampled embodiments.

    Args:
        robot: The robot's :class:`~activeid.robots.model.RobotModel`.
        sample: ``[N]`` sampled (or nominal) embodiments.
        truth: Their ground truth from :meth:`activeid.ground_truth.GroundTruth.compute`
            (supplies the nominal-pose body frames and the total mass).

    Returns:
        The :class:`Descriptions` (float64).
    """
    body_rot, body_pos = truth["body_rot"], truth["body_pos"]  # (N, B, 3, 3), (N, B, 3)
    # index_select and einsum against per-body constants: advanced indexing and broadcast matmul
    # over (N, B) cost several times more on the CPU.
    jb = torch.as_tensor(robot.joint_body)
    rot_j, pos_j = body_rot.index_select(1, jb), body_pos.index_select(1, jb)
    jnt_pos = robot.nominal["jnt_pos"]
    anchor = pos_j + torch.einsum("njab,jb->nja", rot_j, jnt_pos)
    axis = torch.einsum("njab,njb->nja", rot_j, sample.jnt_axis)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    com = pos_j + torch.einsum("njab,njb->nja", rot_j, sample.body_ipos.index_select(1, jb))
    n, nj = anchor.shape[:2]
    children = torch.as_tensor(robot.num_children, dtype=torch.float64).expand(n, nj)
    joint = torch.cat(
        [
            anchor,
            axis,
            sample.body_mass.index_select(1, jb)[..., None],
            com,
            sample.body_inertia.index_select(1, jb),
            children[..., None],
            sample.nominal_position[..., None],
            sample.max_torque[..., None],
            sample.max_velocity[..., None],
            sample.damping[..., None],
            sample.rotor_inertia[..., None],
            sample.stiction[..., None],
            sample.stiffness[..., None],
            sample.jnt_range,
        ],
        dim=-1,
    )

    collider, geom_type = _colliders(robot)
    gb = torch.as_tensor(robot.geom_body).index_select(0, collider)
    rot_g = body_rot.index_select(1, gb)
    g_rot = torch.einsum(
        "ngab,gbc->ngac", rot_g, quat_to_matrix(robot.nominal["geom_quat"][collider])
    )
    g_pos = body_pos.index_select(1, gb) + torch.einsum(
        "ngab,ngb->nga", rot_g, sample.geom_pos.index_select(1, collider)
    )
    g_size = sample.geom_size.index_select(1, collider)
    world_ext = _geom_world_half_extents(geom_type, g_size, g_rot)
    lo = torch.cat([(g_pos - world_ext), anchor], dim=1).amin(dim=1)
    hi = torch.cat([(g_pos + world_ext), anchor], dim=1).amax(dim=1)
    general = torch.cat(
        [
            sample.kp[:, None],
            sample.kd[:, None],
            sample.action_scale[:, None],
            truth["total_mass"],
            hi - lo,
            sample.body_mass[:, :1],
            sample.body_inertia[:, 0],
            sample.body_ipos[:, 0],
        ],
        dim=-1,
    )
    spawn = -(g_pos[..., 2] - world_ext[..., 2]).amin(dim=1)
    return Descriptions(
        joint=joint,
        general=general,
        spawn_height=spawn,
        bbox_min=lo,
        collider_pos=g_pos,
        collider_rot=g_rot,
        collider_size=g_size,
    )


#: Entries of :func:`activeid.pool.embodiment_targets` (with ``start_geometry``) that
#: :class:`StartHeight` reads besides the joint descriptions.
START_GEOMETRY_KEYS = ("collider_pos", "collider_rot", "collider_size")


class StartHeight:
    """Trunk height (m) at which a robot's lowest collision geom touches the floor when its joints
    start moved by ``delta`` from the nominal pose (trunk orientation the identity): the
    :attr:`Descriptions.spawn_height` of that start pose, for starts scattered around the nominal
    pose (``init_joint_noise``), which the nominal pose's height would sink into the floor.

    Forward kinematics in torch from the nominal pose's geometry: each hinge turns its subtree
    about its nominal anchor and axis, composed from the trunk outwards (MuJoCo's body order puts
    parents first), so it runs on the device, batched, without host work (inside CUDA graphs).

    Args:
        robot: The robot's :class:`~activeid.robots.model.RobotModel`.
        device: The device its inputs live on besides the CPU (the env's): its constants are
            copied there once, here, so that calls (also traced or captured ones) copy nothing.
    """

    def __init__(self, robot: "RobotModel", device: torch.device | str = "cpu") -> None:  # noqa: F821, UP037
        # One hinge per body (what the robot builder accepts): a joint turns its body's subtree.
        joint_of = {b: j for j, b in enumerate(robot.joint_body.tolist())}
        if len(joint_of) != len(robot.joint_body):
            raise ValueError(f"{robot.name}: a body has more than one hinge joint")
        #: Per joint, the joint whose motion carries its anchor (-1: none, it sits on the trunk).
        self.previous = [-1] * len(robot.joint_body)
        moved_by = [-1] * len(robot.body_parent)  # the nearest joint at or above each body
        for b, parent in enumerate(robot.body_parent.tolist()):
            if parent >= b:
                raise ValueError(f"{robot.name}: body {b}'s parent {parent} does not precede it")
            above = moved_by[parent] if parent >= 0 else -1
            if b in joint_of:
                self.previous[joint_of[b]] = above
                moved_by[b] = joint_of[b]
            else:
                moved_by[b] = above
        if any(p >= j for j, p in enumerate(self.previous)):
            raise ValueError(f"{robot.name}: joints are not numbered parents first")
        collider, geom_type = _colliders(robot)
        num_joints = len(self.previous)
        # The trunk's geoms read the identity, stored after the joints' transforms.
        geom_joint = torch.tensor(
            [
                moved_by[b] if moved_by[b] >= 0 else num_joints
                for b in robot.geom_body[collider.numpy()].tolist()
            ]
        )
        self.device = torch.device(device)
        self._cpu = (geom_joint, _type_groups(geom_type, torch.device("cpu")))
        self._on_device = (geom_joint.to(self.device), _type_groups(geom_type, self.device))

    def _on(self, device: torch.device) -> tuple[torch.Tensor, list[tuple[int, torch.Tensor]]]:
        """The geoms' joint indices and type groups on ``device`` (the CPU or :attr:`device`;
        compared by type: ``cuda`` and ``cuda:0`` are one device here)."""
        if device.type == self.device.type:
            return self._on_device
        if device.type == "cpu":
            return self._cpu
        raise ValueError(f"StartHeight was made for {self.device}; its input is on {device}")

    def __call__(self, entries: dict[str, torch.Tensor], delta: torch.Tensor) -> torch.Tensor:
        """Heights ``(N,)`` for joint offsets ``delta`` ``(N, J)`` (rad) from the nominal pose of
        the embodiments ``entries`` (``joint_phys`` and :data:`START_GEOMETRY_KEYS`, as
        :func:`activeid.pool.embodiment_targets` gives them, or a pool gather of them)."""
        joint = entries["joint_phys"]
        geom_joint, groups = self._on(joint.device)
        anchor = joint[..., JOINT_SLICES["position"]]
        axis = joint[..., JOINT_SLICES["axis"]]
        half = 0.5 * delta.to(joint.dtype)
        turn = quat_to_matrix(torch.cat([half.cos()[..., None], half.sin()[..., None] * axis], -1))
        shift = anchor - (turn @ anchor[..., None])[..., 0]  # the anchors stay in place
        rots: list[torch.Tensor] = []
        shifts: list[torch.Tensor] = []
        for j, p in enumerate(self.previous):  # p < j: checked at construction
            if p < 0:
                rots.append(turn[:, j])
                shifts.append(shift[:, j])
            else:
                rots.append(rots[p] @ turn[:, j])
                shifts.append((rots[p] @ shift[:, j, :, None])[..., 0] + shifts[p])
        n = joint.shape[0]
        rots.append(torch.eye(3, dtype=joint.dtype, device=joint.device).expand(n, 3, 3))
        shifts.append(joint.new_zeros(n, 3))
        rot_g = torch.stack(rots, 1).index_select(1, geom_joint)
        shift_g = torch.stack(shifts, 1).index_select(1, geom_joint)
        pos = (rot_g @ entries["collider_pos"][..., None])[..., 0] + shift_g
        ext = _grouped_half_extents(
            groups, entries["collider_size"], rot_g @ entries["collider_rot"]
        )
        return -(pos[..., 2] - ext[..., 2]).amin(dim=1)
