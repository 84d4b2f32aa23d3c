"""Running a module over a large batch in chunks, to bound the memory of its activations."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

__all__ = ["apply_in_chunks"]


def apply_in_chunks(
    module: Callable[[TensorDictBase], TensorDictBase],
    tensordict: TensorDictBase,
    max_batch: int | None,
) -> TensorDictBase:
    """``module(tensordict)`` computed over chunks of whole leading-dimension rows.

    Each call gets at most ``max_batch`` samples (the product of the batch dimensions) but at
    least one row; the outputs are concatenated along the first dimension. For modules that treat
    the rows independently, the result equals one call.

    Args:
        module: A tensordict-in, tensordict-out callable (e.g. a ``TensorDictModule``).
        tensordict: The input; batch ``(N, ...)``.
        max_batch: Samples per call; ``None`` (or a 0-d batch): one call.

    Returns:
        The module's output over all ``N`` rows.
    """
    if max_batch is None or tensordict.ndim == 0:
        return module(tensordict)
    rows = max(1, max_batch // max(1, tensordict.batch_size[1:].numel()))
    if rows >= tensordict.shape[0]:
        return module(tensordict)
    return torch.cat([module(chunk) for chunk in tensordict.split(rows)], 0)
