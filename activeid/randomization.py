"""Extreme embodiment randomization: sample robots, and turn samples into MuJoCo model fields.

:class:`EmbodimentSampler` draws, per environment and per episode, every parameter the paper
randomizes. Sampling is pure torch (float64), batched, deterministic given a ``torch.Generator``
and independent of any simulator. :meth:`EmbodimentSample.model_fields` maps a sample onto MuJoCo
field names, and :func:`write_model_fields` is the one function both backends use to apply them
(numpy views of a CPU ``MjModel`` or torch views of MuJoCo-Warp's per-world arrays), followed by
the constants recomputation (``mj_setConst`` / ``mujoco_warp.set_const``).

How each parameter is drawn (``U`` uniform, ``s`` the global size scale; the name in brackets is
the :class:`RandomizationCfg` field, and the recipe's ``randomization.<field>`` key, that holds the
range, here at its default):

* size scale ``s ~ U(0.8, 1.2)`` [``size_scale``]: all lengths scale with ``s`` (body and geom
  positions, geom sizes, COMs), masses with ``s^3``, inertias with ``s^5``, torque limits and PD
  gains with ``s^e``, ``e = 3`` [``size_exponent_actuation``];
* link lengths: each body's offset from its parent ``* U(0.85, 1.15)`` [``link_length_scale``];
* link masses ``* U(0.7, 1.3)`` [``link_mass_scale``], trunk mass ``* U(0.7, 1.6)``
  [``trunk_mass_scale``];
* link inertias: the principal *second moments of mass* ``S_i = (I_j + I_k - I_i) / 2`` (the
  diagonal of the pseudo-inertia, cf. Rucker & Wensing 2022) are scaled ``* mass factor *
  U(0.8, 1.25)`` [``inertia_scale``] per axis and mapped back (``I_i = S_j + S_k``), so that every
  sample is a physical mass distribution: positive definite and inside the triangle inequality,
  not pushed onto its boundary as scaling the moments themselves would;
* link COM ``+ U(-0.02, 0.02) m * s`` per axis [``link_com_offset``], trunk COM
  ``+ U(-0.04, 0.04) m * s`` [``trunk_com_offset``];
* joint axis tilted by ``U(0, 0.1)`` rad [``axis_tilt``] about a random perpendicular direction;
* nominal position ``home + U(-0.3, 0.3)`` rad [``nominal_offset``], inside the range;
* joint range: each end ``+ U(-0.4, 0.4)`` rad [``range_offset``], clipped to ``[-pi, pi]`` and
  kept at least 0.1 rad [``range_margin``] beyond the nominal position on both sides;
* max torque ``* U(0.6, 1.4) * s^e`` [``max_torque_scale``], max velocity ``* U(0.5, 1.5)``
  [``max_velocity_scale``];
* damping ``U(0, 0.05) * tau_nom`` [``damping_per_torque``], stiction (frictionloss)
  ``U(0, 0.03) * tau_nom`` [``stiction_per_torque``], stiffness ``U(0, 0.1) * tau_nom``
  [``stiffness_per_torque``] (a spring towards the nominal position), where ``tau_nom`` is the
  joint's nominal torque limit in N m (so light joints get light friction);
* rotor inertia (armature) ``U(0, 0.015)`` kg m^2 [``rotor_inertia``] (the paper's range);
* kp, kd, action scale: one scalar each per robot, ``* U(0.6, 1.4)`` [``kp_scale``,
  ``kd_scale``, ``action_scale_scale``] (gains also ``* s^e``).

Set ``RandomizationCfg(enabled=False)`` to sample the nominal robot.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
import torch
from tensordict import tensorclass

from activeid.robots.model import RobotModel
from activeid.tensors import masked_write

Range = tuple[float, float]

#: Model fields the randomization writes per env (:meth:`EmbodimentSample.model_fields`). Each is
#: a MuJoCo ``MjModel`` attribute of the same name; a backend stores them with a leading env
#: dimension ``(N, *mjmodel_shape)``.
RANDOMIZED_FIELDS: tuple[str, ...] = (
    "body_pos",
    "body_mass",
    "body_inertia",
    "body_ipos",
    "jnt_axis",
    "jnt_range",
    "jnt_stiffness",
    "qpos_spring",
    "dof_damping",
    "dof_armature",
    "dof_frictionloss",
    "geom_size",
    "geom_pos",
    "geom_rbound",
    "geom_aabb",
    "actuator_gainprm",
    "actuator_biasprm",
    "actuator_forcerange",
)

#: Model constants that ``mj_setConst`` / ``mujoco_warp.set_const`` derive from the randomized
#: fields (at ``qpos0``). Backends keep them per env; the embodiment pool precomputes them.
DERIVED_FIELDS: tuple[str, ...] = (
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "actuator_acc0",
)

#: Further constants that ``mj_setConst`` derives and CPU MuJoCo reads, but mujoco_warp does not
#: keep per world: whether a geom's frame is its body's or inertial frame (``geom_sameframe``: a
#: randomized COM or geom offset changes it), the geom bounds it recomputes and the midphase's
#: bounding-volume boxes (collision detection), and each dof's inertia and length at ``qpos0``.
CPU_DERIVED_FIELDS: tuple[str, ...] = (
    "geom_sameframe",
    "geom_rbound",
    "geom_aabb",
    "bvh_aabb",
    "dof_M0",
    "dof_length",
)


@dataclass
class RandomizationCfg:
    """Ranges of the extreme embodiment randomization (see the module docstring for their use)."""

    enabled: bool = True
    size_scale: Range = (0.8, 1.2)
    link_length_scale: Range = (0.85, 1.15)
    link_mass_scale: Range = (0.7, 1.3)
    trunk_mass_scale: Range = (0.7, 1.6)
    inertia_scale: Range = (0.8, 1.25)
    link_com_offset: float = 0.02
    trunk_com_offset: float = 0.04
    axis_tilt: float = 0.1
    nominal_offset: float = 0.3
    range_offset: float = 0.4
    range_margin: float = 0.1
    max_torque_scale: Range = (0.6, 1.4)
    max_velocity_scale: Range = (0.5, 1.5)
    damping_per_torque: Range = (0.0, 0.05)
    stiction_per_torque: Range = (0.0, 0.03)
    stiffness_per_torque: Range = (0.0, 0.1)
    rotor_inertia: Range = (0.0, 0.015)
    kp_scale: Range = (0.6, 1.4)
    kd_scale: Range = (0.6, 1.4)
    action_scale_scale: Range = (0.6, 1.4)
    size_exponent_actuation: float = 3.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v, name = getattr(self, f.name), f"randomization.{f.name}"
            if f.name == "enabled":
                continue
            if isinstance(v, (tuple, list)):
                if len(v) != 2 or not all(_is_finite_number(x) for x in v) or v[0] > v[1]:
                    raise ValueError(
                        f"{name} must be (low, high), finite numbers with low <= high, got {v}"
                    )
                # Factors that multiply a physical quantity must keep its sign; magnitudes
                # (damping, friction, stiffness per unit torque, rotor inertia) cannot be negative.
                if f.name.endswith("_scale") and v[0] <= 0:
                    raise ValueError(f"{name} is a factor and must be > 0, got {v}")
                if v[0] < 0:
                    raise ValueError(f"{name} is a magnitude and must be >= 0, got {v}")
                setattr(self, f.name, (float(v[0]), float(v[1])))
            elif not _is_finite_number(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
            else:
                setattr(self, f.name, float(v))


def _is_finite_number(value: object) -> bool:
    """A real number (not a bool) that is neither NaN nor infinite."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


@tensorclass
class EmbodimentSample:
    """A batch of sampled embodiments of one robot, in physical (SI) units, float64.

    Shapes (``N`` samples, ``B`` bodies, ``J`` joints, ``G`` geoms of :class:`RobotModel`):
    ``size_scale (N,)``; ``body_pos, body_ipos, body_inertia (N, B, 3)``; ``body_mass (N, B)``;
    ``jnt_axis (N, J, 3)``; ``jnt_range (N, J, 2)``; ``nominal_position, max_torque, max_velocity,
    damping, rotor_inertia, stiction, stiffness (N, J)``; ``kp, kd, action_scale (N,)``;
    ``geom_size, geom_pos (N, G, 3)``; ``geom_rbound (N, G)``; ``geom_aabb (N, G, 6)``.
    """

    size_scale: torch.Tensor
    body_pos: torch.Tensor
    body_mass: torch.Tensor
    body_inertia: torch.Tensor
    body_ipos: torch.Tensor
    jnt_axis: torch.Tensor
    jnt_range: torch.Tensor
    nominal_position: torch.Tensor
    max_torque: torch.Tensor
    max_velocity: torch.Tensor
    damping: torch.Tensor
    rotor_inertia: torch.Tensor
    stiction: torch.Tensor
    stiffness: torch.Tensor
    kp: torch.Tensor
    kd: torch.Tensor
    action_scale: torch.Tensor
    geom_size: torch.Tensor
    geom_pos: torch.Tensor
    geom_rbound: torch.Tensor
    geom_aabb: torch.Tensor

    def model_fields(self, robot: RobotModel) -> dict[str, torch.Tensor]:
        """Map the sample onto MuJoCo ``MjModel`` fields, full per-model shape ``(N, *shape)``.

        Rows of the model that the sample does not cover (the world body, the free joint, the
        floor) keep their nominal values, so the result can be written over a whole model.
        """
        m = robot.mjmodel
        n = self.batch_size[0]

        def full(name: str) -> torch.Tensor:
            return (
                torch.as_tensor(getattr(m, name), dtype=torch.float64)
                .expand(n, *getattr(m, name).shape)
                .clone()
            )

        b, j, g = robot.body_ids, robot.joint_ids, robot.geom_ids
        dof, qadr = robot.dof_adr, robot.qpos_adr
        out = {name: full(name) for name in RANDOMIZED_FIELDS}
        out["body_pos"][:, b] = self.body_pos
        out["body_mass"][:, b] = self.body_mass
        out["body_inertia"][:, b] = self.body_inertia
        out["body_ipos"][:, b] = self.body_ipos
        out["jnt_axis"][:, j] = self.jnt_axis
        out["jnt_range"][:, j] = self.jnt_range
        out["jnt_stiffness"][:, j] = self.stiffness
        out["qpos_spring"][:, qadr] = self.nominal_position
        out["dof_damping"][:, dof] = self.damping
        out["dof_armature"][:, dof] = self.rotor_inertia
        out["dof_frictionloss"][:, dof] = self.stiction
        out["geom_size"][:, g] = self.geom_size
        out["geom_pos"][:, g] = self.geom_pos
        out["geom_rbound"][:, g] = self.geom_rbound
        out["geom_aabb"][:, g] = self.geom_aabb
        out["actuator_gainprm"][:, :, 0] = self.kp[:, None]
        out["actuator_biasprm"][:, :, 1] = -self.kp[:, None]
        out["actuator_biasprm"][:, :, 2] = -self.kd[:, None]
        out["actuator_forcerange"] = torch.stack([-self.max_torque, self.max_torque], dim=-1)
        return out


def write_model_fields(
    arrays: Mapping[str, np.ndarray | torch.Tensor],
    fields: Mapping[str, torch.Tensor | np.ndarray],
    rows: torch.Tensor | slice | None = None,
    mask: torch.Tensor | None = None,
) -> None:
    """Write model fields into simulator arrays: the one path both backends apply samples by.

    Args:
        arrays: Field name -> destination. Either numpy views of one ``MjModel`` (then ``fields``
            hold that model's values, ``(*shape)``, and ``rows`` is None), or a sequence of such
            views, one per model of a batch of ``k`` CPU models (then ``fields`` hold ``(k,
            *shape)`` values, one row per model), or per-world torch views ``(num_worlds, *shape)``
            (then ``fields`` hold ``(k, *shape)`` values for ``rows``).
        fields: Field name -> values (float64 tensors, cast to the destination dtype).
        rows: Worlds to write (torch destinations only); None writes all.
        mask: Instead of ``rows`` (torch destinations only): ``(num_worlds,)`` bool; ``fields``
            then hold values for every world and only the masked worlds change (one
            ``torch.where`` per field, no host synchronization).

    Raises:
        KeyError: When a field has no destination array.
        ValueError: When a sequence of models gets a different number of rows of values.
    """
    for name, value in fields.items():
        if name not in arrays:
            raise KeyError(f"model field {name!r} has no destination; known: {sorted(arrays)}")
        dst = arrays[name]
        if isinstance(dst, (np.ndarray, list, tuple)):  # CPU models: one, or one per row
            src = value if isinstance(value, np.ndarray) else value.detach().cpu().numpy()
            if isinstance(dst, np.ndarray):
                dst[...] = src.reshape(dst.shape)
                continue
            if len(src) != len(dst):
                raise ValueError(
                    f"model field {name!r}: {len(src)} rows of values for {len(dst)} models"
                )
            if not dst:
                continue
            # Reshaped once for all rows: a reshape per row costs as much as the row's copy.
            for d, row in zip(dst, src.reshape(len(dst), *dst[0].shape), strict=True):
                d[...] = row
        elif mask is not None:
            where = mask.to(dst.device).view(-1, *([1] * (dst.dim() - 1)))
            masked_write(dst, where, value.to(device=dst.device, dtype=dst.dtype))
        elif rows is None:
            dst.copy_(value.to(dst.dtype).reshape(dst.shape))
        else:
            dst[rows] = value.to(device=dst.device, dtype=dst.dtype).reshape(dst[rows].shape)


def _uniform(gen: torch.Generator, shape: tuple[int, ...], r: Range) -> torch.Tensor:
    return torch.rand(shape, generator=gen, dtype=torch.float64) * (r[1] - r[0]) + r[0]


def _rotate(v: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues rotation of ``v (..., 3)`` about unit ``axis (..., 3)`` by ``angle (...)``."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    return (
        v * c + torch.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1 - c)
    )


def _second_moments(inertia: torch.Tensor) -> torch.Tensor:
    """Principal second moments of mass ``(..., 3)`` of principal inertias:
    ``(I_j + I_k - I_i) / 2``, clamped at 0 (a nominal body on the triangle boundary may round
    slightly below)."""
    return ((inertia.sum(-1, keepdim=True) - 2 * inertia) / 2).clamp_min(0.0)


def _repair_triangle(inertia: torch.Tensor) -> torch.Tensor:
    """Clamp principal moments ``(..., 3)`` so each is at most the sum of the other two.

    Only the largest moment can break the inequality, so one pass suffices. The sum of the other
    two is formed directly (not as ``total - self``, which rounds differently), so that a clamped
    moment equals, bit for bit, the sum MuJoCo's compiler checks it against (``A + B >= C``, no
    tolerance): a sample written as MJCF then still compiles.
    """
    inertia = inertia.clamp_min(1e-9)
    others = inertia.roll(1, dims=-1) + inertia.roll(-1, dims=-1)
    return torch.minimum(inertia, others)


class EmbodimentSampler:
    """Draws randomized embodiments of one robot.

    Args:
        robot: The robot's compiled nominal model (:func:`activeid.robots.model.load_robot_model`).
        cfg: Randomization ranges.

    Example:
        >>> sampler = EmbodimentSampler(  # doctest: +SKIP
        ...     load_robot_model(get_robot("go2")), RandomizationCfg()
        ... )
        >>> sample = sampler.sample(8, torch.Generator().manual_seed(0))  # doctest: +SKIP
    """

    def __init__(self, robot: RobotModel, cfg: RandomizationCfg | None = None) -> None:
        self.robot = robot
        self.cfg = cfg or RandomizationCfg()

    def nominal(self, num: int = 1) -> EmbodimentSample:
        """The nominal robot, repeated ``num`` times."""
        nom = self.robot.nominal
        rep = lambda x: x.expand(num, *x.shape).clone()  # noqa: E731
        return EmbodimentSample(
            size_scale=torch.ones(num, dtype=torch.float64),
            body_pos=rep(nom["body_pos"]),
            body_mass=rep(nom["body_mass"]),
            body_inertia=rep(nom["body_inertia"]),
            body_ipos=rep(nom["body_ipos"]),
            jnt_axis=rep(nom["jnt_axis"]),
            jnt_range=rep(nom["jnt_range"]),
            nominal_position=rep(nom["home"]),
            max_torque=rep(nom["max_torque"]),
            max_velocity=rep(nom["max_velocity"]),
            damping=rep(nom["damping"]),
            rotor_inertia=rep(nom["armature"]),
            stiction=rep(nom["frictionloss"]),
            stiffness=rep(nom["stiffness"]),
            kp=rep(nom["kp"]),
            kd=rep(nom["kd"]),
            action_scale=rep(nom["action_scale"]),
            geom_size=rep(nom["geom_size"]),
            geom_pos=rep(nom["geom_pos"]),
            geom_rbound=rep(nom["geom_rbound"]),
            geom_aabb=rep(nom["geom_aabb"]),
            batch_size=[num],
        )

    def sample(self, num: int, generator: torch.Generator) -> EmbodimentSample:
        """Draw ``num`` embodiments.

        Args:
            num: Number of embodiments N.
            generator: CPU ``torch.Generator``; the same generator state gives the same samples.

        Returns:
            An :class:`EmbodimentSample` with batch ``[num]`` on the CPU, float64.
        """
        if not self.cfg.enabled:
            return self.nominal(num)
        cfg, nom, g = self.cfg, self.robot.nominal, generator
        nb, nj = self.robot.num_bodies, self.robot.num_joints
        u = lambda shape, r: _uniform(g, shape, r)  # noqa: E731

        s = u((num,), cfg.size_scale)
        s1, s3, s5 = s[:, None], (s**3)[:, None], (s**5)[:, None]

        body_pos = nom["body_pos"] * s[:, None, None] * u((num, nb, 1), cfg.link_length_scale)
        body_pos[:, 0] = nom["body_pos"][0]  # the trunk's placement is the free joint's business
        mass_factor = u((num, nb), cfg.link_mass_scale)
        mass_factor[:, 0] = u((num,), cfg.trunk_mass_scale)
        body_mass = nom["body_mass"] * s3 * mass_factor
        moments = _second_moments(nom["body_inertia"]) * (s5 * mass_factor)[..., None]
        moments = moments * u((num, nb, 3), cfg.inertia_scale)
        body_inertia = _repair_triangle(moments.roll(1, dims=-1) + moments.roll(-1, dims=-1))
        com_half = torch.full((nb, 1), cfg.link_com_offset, dtype=torch.float64)
        com_half[0] = cfg.trunk_com_offset
        body_ipos = (
            nom["body_ipos"]
            + (2 * torch.rand((num, nb, 3), generator=g, dtype=torch.float64) - 1) * com_half
        ) * s[:, None, None]

        axis = nom["jnt_axis"] / nom["jnt_axis"].norm(dim=-1, keepdim=True)
        rand_dir = torch.randn((num, nj, 3), generator=g, dtype=torch.float64)
        perp = torch.cross(axis.expand_as(rand_dir), rand_dir, dim=-1)
        perp = perp / perp.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        tilt = u((num, nj), (0.0, cfg.axis_tilt))
        jnt_axis = _rotate(axis.expand_as(perp), perp, tilt)

        lo_nom = nom["jnt_range"][:, 0].clamp(-math.pi, math.pi)
        hi_nom = nom["jnt_range"][:, 1].clamp(-math.pi, math.pi)
        margin = cfg.range_margin
        q_nom = nom["home"] + u((num, nj), (-cfg.nominal_offset, cfg.nominal_offset))
        q_nom = torch.minimum(torch.maximum(q_nom, lo_nom + margin), hi_nom - margin)
        lo = (lo_nom + u((num, nj), (-cfg.range_offset, cfg.range_offset))).clamp(-math.pi, math.pi)
        hi = (hi_nom + u((num, nj), (-cfg.range_offset, cfg.range_offset))).clamp(-math.pi, math.pi)
        lo = torch.minimum(lo, q_nom - margin)
        hi = torch.maximum(hi, q_nom + margin)
        jnt_range = torch.stack([lo, hi], dim=-1)

        act = s3 ** (cfg.size_exponent_actuation / 3.0)
        tau_nom = nom["max_torque"]
        max_torque = tau_nom * act * u((num, nj), cfg.max_torque_scale)
        max_velocity = nom["max_velocity"] * u((num, nj), cfg.max_velocity_scale)
        damping = tau_nom * u((num, nj), cfg.damping_per_torque)
        stiction = tau_nom * u((num, nj), cfg.stiction_per_torque)
        stiffness = tau_nom * u((num, nj), cfg.stiffness_per_torque)
        rotor_inertia = u((num, nj), cfg.rotor_inertia)
        act1 = act[:, 0]
        kp = nom["kp"] * act1 * u((num,), cfg.kp_scale)
        kd = nom["kd"] * act1 * u((num,), cfg.kd_scale)
        action_scale = nom["action_scale"] * u((num,), cfg.action_scale_scale)

        aabb = nom["geom_aabb"] * s[:, None, None]
        return EmbodimentSample(
            size_scale=s,
            body_pos=body_pos,
            body_mass=body_mass,
            body_inertia=body_inertia,
            body_ipos=body_ipos,
            jnt_axis=jnt_axis,
            jnt_range=jnt_range,
            nominal_position=q_nom,
            max_torque=max_torque,
            max_velocity=max_velocity,
            damping=damping,
            rotor_inertia=rotor_inertia,
            stiction=stiction,
            stiffness=stiffness,
            kp=kp,
            kd=kd,
            action_scale=action_scale,
            geom_size=nom["geom_size"] * s1[..., None],
            geom_pos=nom["geom_pos"] * s1[..., None],
            geom_rbound=nom["geom_rbound"] * s1,
            geom_aabb=aabb,
            batch_size=[num],
        )
