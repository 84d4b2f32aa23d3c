"""`LeggedTransformedEnv`: TorchRL's ``TransformedEnv`` over a :class:`LeggedEnv`, without the
auto-reset work the env makes unnecessary."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.envs import Compose, Transform, TransformedEnv
from torchrl.envs import transforms as tr

from activeid import keys
from activeid.tensors import where_rows

#: TorchRL transforms whose ``_call`` holds no state between calls (in the form they step with),
#: so that running it once more on the terminal observation is exact.
STATELESS_TRANSFORMS: tuple[type[Transform], ...] = (
    tr.CatTensors,
    tr.ClipTransform,
    tr.DoubleToFloat,
    tr.DTypeCastTransform,
    tr.ExcludeTransform,
    tr.FlattenObservation,
    tr.ObservationNorm,
    tr.PermuteTransform,
    tr.RenameTransform,
    tr.SelectTransform,
    tr.SignTransform,
    tr.SqueezeTransform,
    tr.UnaryTransform,
    tr.UnsqueezeTransform,
)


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
    observation in the done rows of ``"next"``; the stateless ones (:data:`STATELESS_TRANSFORMS`)
    are run once more (their ``_call``) on the terminal observation and on what derives from it,
    and the results written into those rows (:meth:`_transform_terminal`), so the data equal
    those of TorchRL's resets there too. Stateful transforms (``CatFrames``, ``VecNorm``, ...) are
    not run twice: their outputs keep what TorchRL's native auto-reset gives them. (A plain
    ``TransformedEnv`` leaves the env's untransformed terminal observation, or TorchRL's NaN for
    a reshaped entry, in those rows.) Chains that rewrite nothing, such as the trainer's
    (``InitTracker`` and the identifier's recurrent-state primer), skip that pass. One difference
    remains: a transform that reads the constant entries (joint mask, descriptions, robot id: the
    env's buffers, already the next episode's in done rows) sees the next episode's there.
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
        entries, all rows) into the done rows of the step's ``"next"`` (``nxt``): in order, each
        transform of :data:`STATELESS_TRANSFORMS` that reads an entry the terminal holds or an
        earlier one derived (the others' outputs, and what depends on them, keep their done
        rows), then the entries those transforms wrote, entry by entry."""
        chain = _flat(self.transform)
        ids = tuple(map(id, chain))
        if self._rewrites is not None and self._rewrites[0] == ids and not self._rewrites[1]:
            return
        view = nxt.clone(recurse=False).update(terminal)
        derived = {unravel_key(k) for k in terminal.keys(True, True)}  # what the terminal feeds
        rewritten: set[NestedKey] = set()  # what the transforms run here wrote
        unknown: set[NestedKey] = set()
        for t in chain:
            reads = {unravel_key(k) for k in t.in_keys}
            if not reads & (derived | unknown):
                continue
            outs = {unravel_key(k) for k in (t.out_keys or t.in_keys)}
            if isinstance(t, STATELESS_TRANSFORMS) and not reads & unknown:
                view = t._call(view)
                derived |= outs
                rewritten |= outs
            else:  # a stateful transform (or one reading what it made) is not run twice
                unknown |= outs
                derived -= outs
                rewritten -= outs
        done = nxt.get(keys.DONE)
        written = False
        for key in rewritten:
            value, current = view.get(key, None), nxt.get(key, None)
            if value is None or current is None or current.shape != value.shape:
                continue
            written = True
            nxt.set(key, where_rows(done, value, current))
        self._rewrites = (ids, written)


def _flat(transform: Transform) -> list[Transform]:
    """The transforms of a (possibly nested) ``Compose``, in order."""
    if isinstance(transform, Compose):
        return [t for inner in transform for t in _flat(inner)]
    return [transform]
