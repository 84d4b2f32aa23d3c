"""Running networks over batches in pieces: in chunks of rows, to bound the memory of their
activations (:func:`apply_in_chunks`), and in blocks of rows that each have their own joint count,
so that a batch mixing robots does not pay for its padded joints (:func:`joint_groups`)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from contextvars import ContextVar

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["JointLayout", "apply_in_chunks", "joint_groups", "run_joint_groups"]

#: Blocks of leading-dimension rows, each ``(rows, joints)``: the block's rows use only the first
#: ``joints`` joint slots (the rest are padding).
JointLayout = tuple[tuple[int, int], ...]

_LAYOUT: ContextVar[JointLayout | None] = ContextVar("activeid_joint_layout", default=None)


def apply_in_chunks(
    module: Callable[[TensorDictBase], TensorDictBase],
    tensordict: TensorDictBase,
    max_batch: int | None,
    out_keys: Sequence[NestedKey] | None = None,
) -> TensorDictBase:
    """``module(tensordict)`` computed over chunks of whole leading-dimension rows.

    Each call gets at most ``max_batch`` samples (the product of the batch dimensions) but at
    least one row; the outputs are written into one output of all ``N`` rows as they come (made
    from the first chunk's output: no list of chunk outputs next to their concatenation, which
    would hold the output twice). For modules that treat the rows independently, the result
    equals one call.

    Args:
        module: A tensordict-in, tensordict-out callable (e.g. a ``TensorDictModule``).
        tensordict: The input; batch ``(N, ...)``.
        max_batch: Samples per call; ``None`` (or a 0-d batch): one call.
        out_keys: Only these entries of the module's output are kept (default: all). A module
            that writes into its input returns the inputs too, and gathering those would copy
            them, expanding the ones stored once over time (stride-0 views) to full size.

    Returns:
        The module's output over all ``N`` rows.
    """

    def call(part: TensorDictBase) -> TensorDictBase:
        result = module(part)
        return result if out_keys is None else result.select(*out_keys)

    if max_batch is None or tensordict.ndim == 0:
        return call(tensordict)
    n = tensordict.shape[0]
    rows = max(1, max_batch // max(1, tensordict.batch_size[1:].numel()))
    if rows >= n:
        return call(tensordict)
    out = None
    for start in range(0, n, rows):
        part = call(tensordict[start : start + rows])
        if out is None:
            out = part.apply(
                lambda v: v.new_empty((n, *v.shape[1:])), batch_size=[n, *part.batch_size[1:]]
            )
        out[start : start + rows] = part
    return out


@contextlib.contextmanager
def joint_groups(layout: Sequence[tuple[int, int]] | None) -> Iterator[None]:
    """Within the context, the URMA networks of :mod:`activeid.modules` run a batch whose first
    dimension has ``sum(rows)`` rows as one call per block of ``layout``, each on its block's first
    ``joints`` joint slots only, and pad their per-joint outputs back (0, or 1 for the policy's
    scale: the values they have at padded joints anyway). The outputs are those of one call on the
    padded batch, up to the order of float sums; the per-joint work is that of the real joints.

    For a batch sorted by robot (e.g. the update's minibatches with ``loss.robot_groups``). The
    layout is static Python data, so a CUDA graph of the computation replays the same slices.

    Args:
        layout: ``(rows, joints)`` per block, in row order; ``None`` (or a single block): no
            grouping.
    """
    token = _LAYOUT.set(tuple((int(r), int(j)) for r, j in layout) if layout else None)
    try:
        yield
    finally:
        _LAYOUT.reset(token)


def run_joint_groups(
    fn: Callable[..., torch.Tensor | tuple[torch.Tensor, ...]],
    joint_mask: torch.Tensor,
    args: Sequence[torch.Tensor | None],
    joint_args: Sequence[int],
    out_pads: Sequence[float | None],
) -> torch.Tensor | tuple[torch.Tensor, ...] | None:
    """``fn(*args)`` block by block under the active :func:`joint_groups` layout, or ``None``
    when no layout applies (none is active, it does not cover ``joint_mask``'s rows, or every block
    uses all joint slots): the caller then computes ``fn`` as usual.

    Args:
        fn: The network's forward; called without the layout (no recursion).
        joint_mask: ``(rows, ..., J)`` mask of the call: the joint dimension of every per-joint
            argument and output is ``joint_mask.ndim - 1``.
        args: ``fn``'s positional arguments, each with ``rows`` leading rows (or None).
        joint_args: Indices of the arguments that have a joint dimension.
        out_pads: Per output of ``fn``: the value its padded joints hold, or None for an output
            without a joint dimension.
    """
    layout = _LAYOUT.get()
    full = joint_mask.shape[-1]
    if (
        layout is None
        or len(layout) < 2
        or sum(r for r, _ in layout) != joint_mask.shape[0]
        or all(j >= full for _, j in layout)
    ):
        return None
    dim = joint_mask.ndim - 1
    token = _LAYOUT.set(None)
    try:
        pieces, start = [], 0
        for rows, joints in layout:
            block = []
            for i, a in enumerate(args):
                if a is not None:
                    a = a[start : start + rows]
                    if i in joint_args:
                        a = a.narrow(dim, 0, min(joints, full))
                block.append(a)
            out = fn(*block)
            pieces.append(out if isinstance(out, tuple) else (out,))
            start += rows
    finally:
        _LAYOUT.reset(token)
    outputs = []
    for k, pad in enumerate(out_pads):
        parts = [p[k] for p in pieces]
        if pad is not None:
            parts = [_pad_joints(p, dim, full, pad) for p in parts]
        outputs.append(torch.cat(parts, 0))
    return tuple(outputs) if len(out_pads) > 1 else outputs[0]


def _pad_joints(x: torch.Tensor, dim: int, size: int, value: float) -> torch.Tensor:
    """``x`` padded with ``value`` at the end of dimension ``dim`` to ``size`` entries."""
    missing = size - x.shape[dim]
    if missing == 0:
        return x
    # F.pad counts pairs from the last dimension backwards.
    pad = [0, 0] * (x.ndim - 1 - dim) + [0, missing]
    return F.pad(x, pad, value=value)
