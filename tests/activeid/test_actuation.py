"""The actuation terms, against hand-computed values (activeid.actuation)."""

from __future__ import annotations

import torch

from activeid.actuation import joint_targets, torque_speed_limits


def test_torque_speed_limits_follow_the_linear_curve_and_brake_at_stall_torque() -> None:
    """A motor of 20 N m stall torque and 30 rad/s no-load speed: at rest it pushes +-20 N m;
    turning at +15 rad/s it pushes on with 10 N m and brakes with 20; at -15 the mirror image;
    at or beyond +-30 rad/s it cannot push on at all and still brakes with 20 (never more)."""
    qvel = torch.tensor([[0.0, 15.0, -15.0, 30.0, -45.0]])
    bounds = torque_speed_limits(qvel, torch.full_like(qvel, 20.0), torch.full_like(qvel, 30.0))
    expected = torch.tensor(
        [[[-20.0, 20.0], [-20.0, 10.0], [-10.0, 20.0], [-20.0, 0.0], [0.0, 20.0]]]
    )
    torch.testing.assert_close(bounds, expected, rtol=0, atol=1e-6)


def test_joint_targets_scale_the_action_per_env_around_the_nominal_position() -> None:
    action = torch.tensor([[1.0, -0.5], [0.25, 0.0]])
    nominal = torch.tensor([[0.1, 0.2], [-0.3, 0.4]])
    targets = joint_targets(action, nominal, torch.tensor([0.5, 2.0]))
    torch.testing.assert_close(targets, torch.tensor([[0.6, -0.05], [0.2, 0.4]]))
