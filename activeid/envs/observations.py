"""Observation terms of :class:`~activeid.envs.legged_env.LeggedEnv`: pure functions of state.

Scales are fixed (no running normalization), chosen so that typical values are O(1):
joint position relative to the robot's *nominal* joint position in rad, joint velocity / 10 rad/s,
applied torque / the joint's *nominal* torque limit (a weaker true motor saturates below 1, which
is what makes the limit identifiable), trunk angular velocity / 5 rad/s, projected gravity (unit
vector). Every term is computable on the real robot: from its sensors and its nominal description,
never from the sampled embodiment's parameters, which are what the identifier must find (the
sampled nominal position moves where the PD law pulls, so it shows in the joint positions).
"""

from __future__ import annotations

import torch

JOINT_VELOCITY_SCALE = 10.0
ANGULAR_VELOCITY_SCALE = 5.0


def quat_rotate_inverse(quat: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate world vectors ``v (N, 3)`` into the frame of unit quaternions ``quat (N, 4)``
    (wxyz)."""
    w, xyz = quat[:, :1], quat[:, 1:]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v - w * t + torch.cross(xyz, t, dim=-1)


def trunk_quat(root: torch.Tensor) -> torch.Tensor:
    """Unit trunk quaternions ``(N, 4)`` (wxyz) from free-joint positions ``root (N, 7)``."""
    return root[:, 3:7] / root[:, 3:7].norm(dim=-1, keepdim=True).clamp_min(1e-9)


def trunk_height_and_up(root: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Trunk height ``(N,)`` (m) and the world-z component of its z axis ``(N,)`` (1 = upright)."""
    quat = trunk_quat(root)
    x, y = quat[:, 1], quat[:, 2]
    up_z = 1.0 - 2.0 * (x * x + y * y)
    return root[:, 2], up_z


def joint_state(
    q: torch.Tensor,
    qd: torch.Tensor,
    tau: torch.Tensor,
    q_nominal: torch.Tensor,
    prev_action: torch.Tensor,
    nominal_max_torque: torch.Tensor,
) -> torch.Tensor:
    """Per-joint state ``(N, J, 4)``: ``[q - q_nom, qd / 10, previous action, tau / tau_nom]``,
    with ``q_nom`` and ``tau_nom`` the robot's nominal joint positions and torque limits ``(N, J)``
    (not the sampled embodiment's)."""
    return torch.stack(
        [q - q_nominal, qd / JOINT_VELOCITY_SCALE, prev_action, tau / nominal_max_torque], dim=-1
    )


def general_state(root: torch.Tensor, root_vel: torch.Tensor) -> torch.Tensor:
    """General proprioception ``(N, 6)``: trunk angular velocity (trunk frame) / 5, projected
    gravity (trunk frame)."""
    quat = trunk_quat(root)
    gravity = torch.zeros_like(root[:, :3])
    gravity[:, 2] = -1.0
    return torch.cat(
        [root_vel[:, 3:6] / ANGULAR_VELOCITY_SCALE, quat_rotate_inverse(quat, gravity)], dim=-1
    )
