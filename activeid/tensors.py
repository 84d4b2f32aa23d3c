"""Tensor helpers shared by the env and the backends."""

from __future__ import annotations

import torch


def masked_write(dst: torch.Tensor, mask: torch.Tensor, value: torch.Tensor) -> None:
    """``dst[mask] = value[mask]`` in place, without a host synchronization (``mask``
    broadcasts against ``dst``; ``value`` has ``dst``'s shape): one ``torch.where`` kernel
    writing into ``dst``, or, while ``torch.compile`` traces (whose ``out=`` support excludes
    views), a ``torch.where`` copied into ``dst``, which the compiler fuses."""
    if torch.compiler.is_compiling():
        dst.copy_(torch.where(mask, value, dst))
    else:
        torch.where(mask, value, dst, out=dst)


def where_rows(rows: torch.Tensor, value: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``value`` in the rows where ``rows`` (``(N,)`` or ``(N, 1)`` bool) is set, ``other``
    elsewhere, as a new tensor (``value`` and ``other``: ``(N, ...)``)."""
    return torch.where(rows.reshape(rows.shape[0], *[1] * (value.dim() - 1)), value, other)


def foreach_clone(tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """Copies of ``tensors`` made by one multi-tensor copy (``torch._foreach_copy_``: a kernel per
    dtype on CUDA instead of one per tensor)."""
    copies = [torch.empty_like(t) for t in tensors]
    torch._foreach_copy_(copies, tensors)
    return copies
