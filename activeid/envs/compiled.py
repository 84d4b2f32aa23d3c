"""`CompiledOrEager`: a function run through ``torch.compile``, or eagerly where it cannot be
compiled (a long run should step slower rather than stop)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
import torch._dynamo


class CompiledOrEager:
    """Call ``fn`` compiled by ``torch.compile(fullgraph=True, dynamic=False)``.

    The first call traces and compiles ``fn`` before running it. If that fails (an operation
    Dynamo cannot trace, a backend error), the failure is reported as a warning and ``fn`` runs
    eagerly from then on; no compiled code ran, so ``fn``'s in-place updates happen once. Errors
    raised by ``fn`` itself are not caught.

    Args:
        fn: The function: tensors in, tensors out, no host synchronization needed.
        backend: The ``torch.compile`` backend (``"inductor"``, ``"aot_eager"``, ...).
        name: What ``fn`` is, for the fallback warning.
    """

    def __init__(self, fn: Callable[..., Any], backend: str = "inductor", name: str = "") -> None:
        self.fn = fn
        self.name = name or getattr(fn, "__name__", "the function")
        self.compiled: Callable[..., Any] | None = torch.compile(
            fn, backend=backend, fullgraph=True, dynamic=False
        )
        self._checked = False

    @property
    def eager(self) -> bool:
        """True once compiling failed: ``fn`` runs eagerly."""
        return self.compiled is None

    def __call__(self, *args: Any) -> Any:
        if self.compiled is None:
            return self.fn(*args)
        if self._checked:
            return self.compiled(*args)
        try:
            out = self.compiled(*args)
        except torch._dynamo.exc.TorchDynamoException as err:  # inductor's errors derive from it
            warnings.warn(
                f"torch.compile of {self.name} failed ({type(err).__name__}: {err}); running it "
                "eagerly",
                stacklevel=2,
            )
            self.compiled = None
            return self.fn(*args)
        self._checked = True
        return out
