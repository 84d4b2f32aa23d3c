"""Physics backends behind one contract (:class:`~activeid.backends.base.PhysicsBackend`).

``get_backend("mujoco")`` (CPU MuJoCo, the default) or ``get_backend("warp")`` (MuJoCo-Warp on CUDA,
or on the CPU device for tests) returns the backend class. Simulator packages are imported lazily;
a missing one gives an install hint.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from activeid.backends.base import RANDOMIZED_FIELDS, PhysicsBackend

_has_mujoco = importlib.util.find_spec("mujoco") is not None
_has_warp = (
    importlib.util.find_spec("warp") is not None
    and importlib.util.find_spec("mujoco_warp") is not None
)

BACKENDS: dict[str, tuple[str, str, bool, str]] = {
    "mujoco": (
        "activeid.backends.mujoco_cpu",
        "MujocoCpuBackend",
        _has_mujoco,
        "pip install mujoco",
    ),
    "warp": (
        "activeid.backends.mujoco_warp",
        "MujocoWarpBackend",
        _has_warp,
        "pip install warp-lang mujoco-warp",
    ),
}


def get_backend(name: str) -> Any:
    """Return the backend class registered under ``name``.

    Raises:
        ValueError: For an unknown name (the message lists the valid ones).
        ImportError: When the backend's simulator package is not installed (with the install hint).
    """
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; valid backends: {', '.join(BACKENDS)}")
    module, cls, available, hint = BACKENDS[name]
    if not available:
        raise ImportError(f"backend {name!r} needs packages that are not installed: {hint}")
    return getattr(importlib.import_module(module), cls)


__all__ = ["BACKENDS", "RANDOMIZED_FIELDS", "PhysicsBackend", "get_backend"]
