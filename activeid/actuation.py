"""Actuation: from normalized actions to PD targets and speed-dependent torque limits.

The PD law itself runs inside the physics (a MuJoCo position actuator per joint, see
:mod:`activeid.robots.builder`): ``tau = kp (q* - q) - kd qd`` with ``q* = q_nom + sigma a``,
clipped to the actuator's ``forcerange``. This module computes the two inputs the env gives it at
every control step:

* :func:`joint_targets`: ``q* = q_nom + sigma a`` for ``a`` in [-1, 1];
* :func:`torque_speed_limits`: the ``forcerange`` of a DC motor's linear torque-speed curve. A
  joint turning at ``qd`` can push in its direction of motion with at most
  ``tau_max (1 - |qd| / v_max)`` (zero at or beyond ``v_max``) and brake with the full
  ``tau_max``. This is what makes the max velocity act on the dynamics (so it is identifiable).
  It is evaluated from the velocity at the start of each control step (50 Hz) and held for the
  substeps, so that it runs outside the physics step (and its CUDA graph).
"""

from __future__ import annotations

import torch


def joint_targets(
    action: torch.Tensor, nominal: torch.Tensor, action_scale: torch.Tensor
) -> torch.Tensor:
    """PD targets ``(N, J)`` from actions ``(N, J)`` in [-1, 1], nominal positions ``(N, J)`` and
    per-env action scales ``(N,)`` (rad)."""
    return nominal + action_scale[:, None] * action


def torque_speed_limits(
    qvel: torch.Tensor, max_torque: torch.Tensor, max_velocity: torch.Tensor
) -> torch.Tensor:
    """Per-joint ``(N, J, 2)`` torque bounds ``[low, high]`` (N m) of a linear torque-speed curve.

    Args:
        qvel: ``(N, J)`` joint velocities (rad/s).
        max_torque: ``(N, J)`` stall torque limits (N m).
        max_velocity: ``(N, J)`` no-load speeds (rad/s).
    """
    ratio = qvel / max_velocity
    high = max_torque * (1.0 - ratio).clamp(0.0, 1.0)
    low = -max_torque * (1.0 + ratio).clamp(0.0, 1.0)
    return torch.stack([low, high], dim=-1)
