"""The physics backend contract: what the env asks of a simulator, and nothing more.

A backend moves state and model fields between torch tensors and one simulator holding
``num_envs`` copies of *one* robot (one kinematic tree; embodiments differ only in per-env model
fields). It contains no task logic: no observations, rewards, terminations or randomization
choices. The env (:mod:`activeid.envs.legged_env`) owns all of that.

Shapes: ``N = num_envs``; ``nq``, ``nv``, ``nu`` as in MuJoCo. All tensors live on
:attr:`PhysicsBackend.device` and use :attr:`PhysicsBackend.dtype` (float64 on CPU MuJoCo,
float32 on MuJoCo-Warp).

Out of scope on purpose: rendering, contacts beyond the overflow flag, and anything that would need
a host-device synchronization inside :meth:`PhysicsBackend.step`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import torch

from activeid.randomization import RANDOMIZED_FIELDS

__all__ = ["RANDOMIZED_FIELDS", "PhysicsBackend"]


@runtime_checkable
class PhysicsBackend(Protocol):
    """A batch of ``num_envs`` simulations of one robot, with per-env model fields."""

    num_envs: int
    device: torch.device
    dtype: torch.dtype
    nq: int
    nv: int
    nu: int
    #: The model constants this simulator derives from the randomized fields and keeps per env
    #: (a subset of what ``mj_setConst`` computes): what a reset from precomputed constants (the
    #: embodiment pool, ``write_fields(..., recompute=False)``) must write along with the fields.
    derived_fields: tuple[str, ...]
    #: Whether ``write_fields(..., mask=..., recompute=False)`` is torch operations on device
    #: tensors only (no host work): then ``torch.compile`` can trace it and a CUDA graph record it.
    traceable_writes: bool

    @property
    def qpos(self) -> torch.Tensor:
        """``(N, nq)`` generalized positions (free joint first: xyz, quaternion wxyz)."""
        ...

    @property
    def qvel(self) -> torch.Tensor:
        """``(N, nv)`` generalized velocities (free joint: linear world, angular local)."""
        ...

    @property
    def actuator_force(self) -> torch.Tensor:
        """``(N, nu)`` actuator torques applied in the last physics step (N m)."""
        ...

    @property
    def overflow(self) -> torch.Tensor:
        """``(N,)`` bool: worlds whose contact/constraint buffers overflowed since the last
        :meth:`reset` of that row (always False where the simulator cannot overflow)."""
        ...

    def reset(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Set the state of the rows where ``mask`` (``(N,)`` bool) is True; others untouched. A
        reset row's :attr:`actuator_force` is 0 until its next step (no torque applied yet).

        Args:
            mask: ``(N,)`` bool rows to reset.
            qpos: ``(N, nq)`` full-batch positions (only masked rows are read).
            qvel: ``(N, nv)`` full-batch velocities (only masked rows are read).
        """
        ...

    def step(self, ctrl: torch.Tensor, n_substeps: int) -> None:
        """Hold ``ctrl`` (``(N, nu)``) and advance every env by ``n_substeps`` physics steps."""
        ...

    def write_fields(
        self,
        fields: Mapping[str, torch.Tensor],
        env_ids: torch.Tensor | None = None,
        recompute: bool = True,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Write per-env model fields, then (if ``recompute``) recompute the derived constants.

        Args:
            fields: MuJoCo field name -> ``(k, *field_shape)`` values for the ``k`` envs in
                ``env_ids`` (or ``(N, *field_shape)`` when ``env_ids`` is None).
            env_ids: ``(k,)`` int64 env indices, or None for all envs.
            mask: ``(N,)`` bool, instead of ``env_ids``: ``fields`` are full-batch and only the
                masked rows are written (without a host synchronization where the backend can).
            recompute: Run ``mj_setConst`` / ``mujoco_warp.set_const`` for the written envs
                (needed after inertial or geometric changes; not for actuator gains or limits).
        """
        ...

    def read_field(self, name: str) -> torch.Tensor:
        """``(N, *field_shape)`` current per-env values of a model field (a copy)."""
        ...

    def get_state(self) -> dict[str, torch.Tensor]:
        """Everything needed to continue the simulation bit for bit: the full integration state
        and the per-env model fields (for checkpoints)."""
        ...

    def set_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore a :meth:`get_state` snapshot (same robot and number of envs)."""
        ...
