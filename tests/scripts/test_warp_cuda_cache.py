"""scripts/warp_cuda_cache.py: what it records on the CPU and where it puts the CUDA kernels.

It leans on warp internals (``Module._compile``, ``resolved_options``, the cache's naming), so these
tests are what tells a warp upgrade broke it.
"""

from __future__ import annotations

import importlib.util
import tarfile
from pathlib import Path

import pytest

wp = pytest.importorskip("warp")

_SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "warp_cuda_cache.py"


def _load_script():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("warp_cuda_cache", _SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@wp.kernel(module="unique")
def _scale(a: wp.array(dtype=float)):
    i = wp.tid()
    a[i] = 2.0 * a[i]


@wp.kernel(module="unique")
def _tiled_sum(a: wp.array(dtype=float), out: wp.array(dtype=float)):
    _, lane = wp.tid()
    wp.atomic_add(out, 0, a[lane])


@pytest.fixture
def script(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):  # noqa: ANN201
    """The script's module, with warp's launch functions restored and its kernel cache in
    ``tmp_path/warp/<version>`` after the test."""
    from warp._src import context as wp_context

    for owner in (wp, wp_context):
        monkeypatch.setattr(owner, "launch", owner.launch)
        monkeypatch.setattr(owner, "launch_tiled", owner.launch_tiled)
    wp.init()
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path / "warp" / wp.__version__))
    return _load_script()


def test_launches_are_recorded_with_their_cuda_block_size(script) -> None:  # noqa: ANN001
    """A plain launch records CUDA's default block size, a tiled one the size it asks for (which
    the CPU resolves to 1 before ``launch`` sees it); the kernels still run."""
    launched = script.record_launches()
    a = wp.full(64, 1.0, dtype=float, device="cpu")
    out = wp.zeros(1, dtype=float, device="cpu")
    wp.launch(_scale, dim=64, inputs=[a], device="cpu")
    wp.launch_tiled(_tiled_sum, dim=[1], inputs=[a, out], block_dim=64, device="cpu")
    assert (_scale.module, 256) in launched
    assert (_tiled_sum.module, 64) in launched
    assert (_tiled_sum.module, 1) not in launched
    assert a.numpy().tolist() == [2.0] * 64
    assert out.numpy()[0] == 2.0  # one lane on the CPU


def test_kernels_are_compiled_where_a_cuda_device_looks_and_packed(script, tmp_path: Path) -> None:  # noqa: ANN001
    """The CUBIN lands in the module variant's cache folder (its name hashes the block size) under
    the name a sm_90 device loads, and the pack holds it and its metadata, relative to the
    cache's grandparent (``~/.cache`` on a machine)."""
    if 90 not in wp._src.context.runtime.nvrtc_supported_archs:
        pytest.skip("this warp build has no NVRTC for sm_90")
    module = _tiled_sum.module
    assert script.compile_for_cuda(module, 64, 90) == "compiled"
    assert script.compile_for_cuda(module, 64, 90) == "cached"
    identifier = module.get_module_identifier(64)
    assert identifier != module.get_module_identifier(256)
    cubin = Path(wp.config.kernel_cache_dir) / identifier / f"{identifier}.sm90.cubin"
    assert cubin.stat().st_size > 0

    parts = script.pack(tmp_path / "out", 90)
    assert [p.name for p in parts] == ["warp_cache.tgz.00"]
    with tarfile.open(parts[0]) as tar:
        names = tar.getnames()
    rel = f"warp/{wp.__version__}/{identifier}/{identifier}"
    assert f"{rel}.sm90.cubin" in names and f"{rel}.meta" in names
    assert all(n.endswith((".sm90.cubin", ".meta")) for n in names)
