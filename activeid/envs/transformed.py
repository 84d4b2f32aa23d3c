"""`LeggedTransformedEnv`: TorchRL's ``TransformedEnv`` over a :class:`LeggedEnv`, without the
auto-reset work the env makes unnecessary."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import TransformedEnv


class LeggedTransformedEnv(TransformedEnv):
    """A ``TransformedEnv`` whose base is a :class:`~activeid.envs.LeggedEnv` (same arguments).

    With the env's ``auto_reset``, TorchRL NaN-fills the done rows of every ``"next"`` observation
    entry after each step and keeps a copy of each for the next root (two to three kernels per
    entry, ~56 per step for the trainer's env). For the env's own entries that work is undone
    right after: the step's values already hold the reset observation in done rows (what the next
    root needs), and the env puts its terminal observation back into ``"next"``
    (:meth:`LeggedEnv._post_step_mdp_hooks`), as it does when stepped directly. So here only the
    transforms' entries (e.g. a recurrent state) go through TorchRL's fill; the data are the same.
    For transforms that leave the env's own entries as they are (the trainer's: ``InitTracker``
    and the identifier's recurrent-state primer); one that rewrote them (e.g. a normalization)
    would meet the env's untransformed terminal observation in ``"next"`` either way.
    """

    @functools.cached_property
    def _env_entries(self) -> frozenset[NestedKey]:
        """The base env's own observation entries (fixed by its specs)."""
        return frozenset(self.base_env.observation_spec.keys(True, True))

    def _native_autoreset_set_invalid_next_observation(
        self, tensordict: TensorDictBase
    ) -> dict[NestedKey, torch.Tensor]:
        nxt = tensordict.get("next")
        env_entries = self._env_entries
        others = [key for key in nxt.keys(True, True) if key not in env_entries]
        view = TensorDict({"next": nxt.select(*others)}, batch_size=tensordict.batch_size)
        filled = super()._native_autoreset_set_invalid_next_observation(view)
        if filled:
            nxt.update(view.get("next").select(*filled))
        return filled
