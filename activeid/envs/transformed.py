"""`LeggedTransformedEnv`: TorchRL's ``TransformedEnv`` over a :class:`LeggedEnv`, without the
auto-reset work the env makes unnecessary."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import Compose, Transform, TransformedEnv

from activeid import keys


class LeggedTransformedEnv(TransformedEnv):
    """A ``TransformedEnv`` whose base is a :class:`~activeid.envs.LeggedEnv` (same arguments).

    With the env's ``auto_reset``, TorchRL NaN-fills the done rows of every ``"next"`` observation
    entry after each step and keeps a copy of each for the next root (two to three kernels per
    entry, ~56 per step for the trainer's env). For the env's own entries that work is undone
    right after: the step's values already hold the reset observation in done rows (what the next
    root needs), and the env puts its terminal observation back into ``"next"``
    (:meth:`LeggedEnv._post_step_mdp_hooks`), as it does when stepped directly. So here only the
    transforms' entries (e.g. a recurrent state) go through TorchRL's fill; the data are the same.

    Transforms that rewrite observations (``ObservationNorm``, ``CatTensors``, ...) saw the reset
    observation in the done rows of ``"next"``; their observation work (``Transform._call``, for
    transforms whose step is their ``_call``, which TorchRL keeps free of state from earlier
    steps; stateful ones such as ``RewardSum`` are left out) is run once more on the terminal
    observation and its results written into those rows (:meth:`_transform_terminal`), so the
    data equal those of TorchRL's resets there too. (A plain ``TransformedEnv`` leaves the env's
    untransformed terminal observation in those rows.) Chains that rewrite nothing, such as the
    trainer's (``InitTracker`` and the identifier's recurrent-state primer), skip that pass. One
    difference remains: a transform that reads the constant entries (joint mask, descriptions,
    robot id: the env's buffers, already the next episode's in done rows) sees the next
    episode's there.
    """

    _rewrites: tuple[tuple[int, ...], bool] | None = None  # (transform ids, rewrites anything)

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

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        base = self.base_env
        nxt, terminal = base._pending_next, base._pending_terminal
        out = super()._reset_on_native_autoreset(tensordict, tensordict_reset)
        if nxt is not None and terminal is not None:
            self._transform_terminal(nxt, terminal)
        return out

    def _transform_terminal(self, nxt: TensorDictBase, terminal: TensorDictBase) -> None:
        """Write the transforms' ``_call`` of the terminal observation ``terminal`` (the env's
        entries, all rows) into the done rows of the step's ``"next"`` (``nxt``), entry by entry
        for the entries the transforms write."""
        # Transforms whose step is their _call (the base Transform._step); the others (StepCounter,
        # RewardSum, primers, ...) do their step work from state and are left out.
        chain = [t for t in _flat(self.transform) if type(t)._step is Transform._step]
        ids = tuple(map(id, chain))
        if self._rewrites is not None and self._rewrites[0] == ids and not self._rewrites[1]:
            return
        view = nxt.clone(recurse=False).update(terminal)
        before = dict(view.items(True, True))
        for t in chain:
            view = t._call(view)
        done = nxt.get(keys.DONE)
        written = False
        for key, value in view.items(True, True):
            current = nxt.get(key, None)
            if value is before.get(key) or current is None or current.shape != value.shape:
                continue
            written = True
            rows = done.reshape(done.shape[0], *[1] * (value.dim() - 1))
            nxt.set(key, torch.where(rows, value, current))
        self._rewrites = (ids, written)


def _flat(transform: Transform) -> list[Transform]:
    """The transforms of a (possibly nested) ``Compose``, in order."""
    if isinstance(transform, Compose):
        return [t for inner in transform for t in _flat(inner)]
    return [transform]
