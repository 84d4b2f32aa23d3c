"""Shared pytest options and fixtures.

Sections are owned by different people; add new fixtures by appending a new section.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

# ================================================================================================
# MuJoCo-Warp (simulation engineer): options, kernel cache, Go2 scene, backend factory.
#
#   pytest -m warp                                  # warp's CPU device (default)
#   pytest -m warp --warp-device cuda:0             # on a GPU machine (add -m "warp or gpu")
#   pytest -m warp --warp-cache-dir /tmp/wcache     # private kernel cache (or WARP_CACHE_PATH)
# ================================================================================================

_has_warp = (
    importlib.util.find_spec("warp") is not None
    and importlib.util.find_spec("mujoco_warp") is not None
)


def pytest_addoption(parser: pytest.Parser) -> None:
    """Command-line options (warp section: ``--warp-device``, ``--warp-cache-dir``)."""
    group = parser.getgroup("warp", "MuJoCo-Warp backend tests")
    group.addoption(
        "--warp-device",
        default="cpu",
        help="torch/warp device of the warp tests (cpu, cuda, cuda:1)",
    )
    group.addoption(
        "--warp-cache-dir", default=None, help="warp kernel cache directory (default ~/.cache/warp)"
    )


def pytest_configure(config: pytest.Config) -> None:
    """Point warp at the requested kernel cache before it initializes."""
    cache_dir = config.getoption("--warp-cache-dir")
    if cache_dir and _has_warp:
        import warp as wp

        wp.config.kernel_cache_dir = os.path.expanduser(cache_dir)


@pytest.fixture(scope="session")
def warp_device(pytestconfig: pytest.Config) -> str:
    """Device string of the warp tests (``--warp-device``); skips when CUDA is asked but absent."""
    device = pytestconfig.getoption("--warp-device")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            pytest.skip("--warp-device cuda but torch sees no CUDA device")
    return device


@pytest.fixture(scope="session")
def go2_mjmodel() -> Any:
    """The compiled Go2 scene (``compile_scene(build_scene(get_robot("go2")))``). Do not mutate:
    copy it (``copy.deepcopy``) for per-test CPU models."""
    from activeid.robots import get_robot
    from activeid.robots.builder import build_scene, compile_scene

    return compile_scene(build_scene(get_robot("go2")))


@pytest.fixture(scope="session")
def go2_standing(go2_mjmodel: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(qpos (nq,), ctrl (nu,))`` of a standing Go2: keyframe ``nominal`` lifted to z = 0.3 m."""
    key = go2_mjmodel.key("nominal")
    qpos = np.array(key.qpos, dtype=np.float64)
    qpos[2] = 0.3
    return qpos, np.array(key.ctrl, dtype=np.float64)


@pytest.fixture
def make_warp_backend(go2_mjmodel: Any, warp_device: str) -> Callable[..., Any]:
    """Factory ``(num_envs=3, mjmodel=go2, **kwargs) -> MujocoWarpBackend`` on ``--warp-device``.

    Tests share one ``num_envs`` (3) so warp compiles each kernel once per session.
    """
    pytest.importorskip("mujoco_warp")
    from activeid.backends.mujoco_warp import MujocoWarpBackend

    def make(num_envs: int = 3, mjmodel: Any = None, **kwargs: Any) -> MujocoWarpBackend:
        return MujocoWarpBackend(
            go2_mjmodel if mjmodel is None else mjmodel, num_envs, device=warp_device, **kwargs
        )

    return make


# ================================================================================================
# (end of the MuJoCo-Warp section; append other sections below)
# ================================================================================================
