"""The env's observation terms (:mod:`activeid.envs.observations`) on hand-computed states."""

from __future__ import annotations

import math

import torch

from activeid.envs import observations
from activeid.ground_truth import quat_to_matrix


def _root(quat_wxyz: list[float]) -> torch.Tensor:
    root = torch.zeros(1, 7)
    root[0, 2] = 0.3
    root[0, 3:7] = torch.tensor(quat_wxyz)
    return root


def test_general_state_is_body_angular_velocity_and_projected_gravity() -> None:
    """Rolled 90 degrees about x, the trunk sees gravity along its -y axis; the first three
    entries are the angular (not linear) velocity over its scale."""
    half = math.pi / 4
    rolled = _root([math.cos(half), math.sin(half), 0.0, 0.0])
    root_vel = torch.tensor([[1.0, 2.0, 3.0, 0.5, -1.0, 2.5]])  # [linear, angular]
    gs = observations.general_state(rolled, root_vel)
    torch.testing.assert_close(gs[:, :3], torch.tensor([[0.1, -0.2, 0.5]]))
    torch.testing.assert_close(gs[:, 3:], torch.tensor([[0.0, -1.0, 0.0]]), atol=1e-6, rtol=0)
    upright = observations.general_state(_root([1.0, 0.0, 0.0, 0.0]), root_vel)
    torch.testing.assert_close(upright[:, 3:], torch.tensor([[0.0, 0.0, -1.0]]))


def test_projected_gravity_is_the_inverse_rotation_of_any_orientation() -> None:
    """For random orientations, projected gravity equals ``R^T (0, 0, -1)`` of the rotation
    matrix, and the up component equals ``R[2, 2]``."""
    quat = torch.nn.functional.normalize(
        torch.randn(64, 4, generator=torch.Generator().manual_seed(0)), dim=-1
    )
    root = torch.cat([torch.zeros(64, 3), quat], -1)
    rot = quat_to_matrix(quat)
    gravity = torch.tensor([0.0, 0.0, -1.0])
    expected = rot.transpose(-1, -2) @ gravity
    gs = observations.general_state(root, torch.zeros(64, 6))
    torch.testing.assert_close(gs[:, 3:], expected, atol=1e-6, rtol=0)
    _, up = observations.trunk_height_and_up(root)
    torch.testing.assert_close(up, rot[:, 2, 2], atol=1e-6, rtol=0)


def test_joint_state_channels_are_offset_velocity_action_and_torque_ratio() -> None:
    """``[q - q_nom, qd / 10, previous action, tau / nominal limit]``."""
    q, qd, tau = torch.tensor([[0.3]]), torch.tensor([[4.0]]), torch.tensor([[6.0]])
    js = observations.joint_state(
        q, qd, tau, torch.tensor([[0.1]]), torch.tensor([[-0.5]]), torch.tensor([[20.0]])
    )
    torch.testing.assert_close(js, torch.tensor([[[0.2, 0.4, -0.5, 0.3]]]))
