"""`GraphedCall`: a function of fixed-shape tensors replayed as one CUDA graph, each call doing the
function's work exactly once (what an env step needs: a step must never run twice)."""

from __future__ import annotations

import contextlib
import gc
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch.utils._pytree import tree_flatten, tree_unflatten

from activeid.tensors import foreach_clone


class GraphedCall:
    """Call ``fn(*tensors)`` as one CUDA-graph replay instead of its hundreds of kernel launches.

    The first ``warmup`` calls run ``fn`` eagerly on a side stream (lazy initialisation: kernel
    modules, library handles, allocator pools). The next call captures ``fn`` over static copies
    of its arguments, executing nothing, then replays the graph once; later calls copy their
    arguments into the static ones and replay. So every call does ``fn``'s work exactly once,
    also the capturing one. If the capture fails, that call and all later ones run ``fn``
    eagerly, with a warning. (``tensordict.nn.CudaGraphModule`` runs the capturing call's work
    eagerly *and then* records it, so a failed capture there has already done the work once.)

    ``fn`` must keep its state in tensors it updates in place (rebinding an attribute to a new
    tensor would leave the graph reading the old one), must not synchronize with the host, and
    must return a sequence of tensors or tensor collections of fixed shapes. They are returned
    copied (:func:`copy_outputs`), so they stay valid after the next call overwrites the graph's
    own outputs.

    Args:
        fn: The function to replay; its first argument's device is the graph's.
        warmup: Eager calls before the capture.
        name: What ``fn`` is, for the fallback warning.
    """

    def __init__(self, fn: Callable[..., Sequence[Any]], warmup: int = 2, name: str = "") -> None:
        self.fn = fn
        self.warmup = warmup
        self.name = name or getattr(fn, "__name__", "the call")
        self.calls = 0
        #: True once a capture failed: ``fn`` runs eagerly from then on.
        self.eager = False
        self.graph: torch.cuda.CUDAGraph | None = None
        self._static_in: list[torch.Tensor] = []
        self._static_out: Sequence[Any] = ()

    def __call__(self, *args: torch.Tensor) -> tuple[Any, ...]:
        if self.eager:
            return tuple(self.fn(*args))
        if self.graph is not None:
            self._check_shapes(args)
            if self._static_in:
                torch._foreach_copy_(self._static_in, list(args))
            self.graph.replay()
            return copy_outputs(self._static_out)
        self.calls += 1
        if self.calls <= self.warmup:
            return self._on_side_stream(args)
        return self._capture_and_replay(args)

    def _on_side_stream(self, args: Sequence[torch.Tensor]) -> tuple[Any, ...]:
        device = args[0].device
        main = torch.cuda.current_stream(device)
        side = torch.cuda.Stream(device)
        side.wait_stream(main)
        with torch.cuda.stream(side):
            out = tuple(self.fn(*args))
        main.wait_stream(side)
        return out

    def _capture_and_replay(self, args: Sequence[torch.Tensor]) -> tuple[Any, ...]:
        device = args[0].device
        main = torch.cuda.current_stream(device)
        static_in = [a.clone() for a in args]
        graph = torch.cuda.CUDAGraph()
        capture_stream = torch.cuda.Stream(device)
        capture_stream.wait_stream(main)
        gc_enabled = gc.isenabled()
        gc.disable()  # a destructor that launches work would be recorded into the capture
        try:
            with torch.cuda.device(device), torch.cuda.stream(capture_stream):
                graph.capture_begin()
                try:
                    static_out = tuple(self.fn(*static_in))
                except BaseException:
                    with contextlib.suppress(RuntimeError):  # the capture is invalid: end it
                        graph.capture_end()
                    raise
                graph.capture_end()  # raises if the capture was invalidated without an error
        except Exception as err:  # noqa: BLE001 - a long run steps eagerly rather than stops
            recover_from_failed_capture(device, main)
            warnings.warn(
                f"CUDA-graph capture of {self.name} failed ({err}); running it eagerly",
                stacklevel=3,
            )
            self.eager = True
            return tuple(self.fn(*args))
        finally:
            if gc_enabled:
                gc.enable()
        main.wait_stream(capture_stream)
        self.graph, self._static_in, self._static_out = graph, static_in, static_out
        graph.replay()
        return copy_outputs(static_out)

    def _check_shapes(self, args: Sequence[torch.Tensor]) -> None:
        shapes = [tuple(a.shape) for a in args]
        captured = [tuple(a.shape) for a in self._static_in]
        if shapes != captured:
            raise ValueError(
                f"{self.name} was captured for argument shapes {captured}, got {shapes}: "
                "a CUDA graph replays fixed shapes"
            )


def copy_outputs(outputs: Sequence[Any]) -> tuple[Any, ...]:
    """Copies of ``outputs`` (tensors and pytree collections of them, e.g. TensorDicts), made
    by one multi-tensor copy (a kernel per dtype on CUDA, instead of one per tensor)."""
    leaves, spec = tree_flatten(tuple(outputs))
    return tree_unflatten(foreach_clone(leaves), spec)


def current_cuda_stream(device: torch.device) -> torch.cuda.Stream | None:
    """The current CUDA stream of ``device`` (None for a CPU device): what to hand
    :func:`recover_from_failed_capture` if a capture attempted next fails."""
    return torch.cuda.current_stream(device) if device.type == "cuda" else None


def recover_from_failed_capture(device: torch.device, stream: torch.cuda.Stream | None) -> None:
    """Undo what an interrupted CUDA-graph capture on ``device`` leaves behind, so that eager
    work can go on: ``stream`` (the one current before the capture) is made current again, and
    the device's default generator gets a fresh copy of its state.

    When ending a capture raises (the capture was invalidated, e.g. by a host read),
    ``torch.cuda.graph`` neither leaves its stream context nor ends the generator's capture, so
    every later random draw on the device fails with "Offset increment outside graph capture
    encountered unexpectedly" (seen on an H100 with torch 2.11). A stream still capturing
    cannot be recovered here; its capture must have been ended by the caller. A no-op for
    ``stream`` None (a CPU device)."""
    if stream is None:
        return
    torch.cuda.set_stream(stream)
    index = device.index if device.index is not None else torch.cuda.current_device()
    generator = torch.cuda.default_generators[index]
    generator.graphsafe_set_state(generator.clone_state())
