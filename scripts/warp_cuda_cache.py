"""Compile warp's CUDA kernels on a machine without a GPU, for a GPU machine's kernel cache.

A fresh GPU machine spends minutes compiling MuJoCo-Warp's kernels before its first measurement
(~160 s on an H100 for the four robots). Warp's NVRTC compiles CUDA code without a driver, so this
script runs a command (a Python script and its arguments) with warp on the CPU, records every warp
module it launches and the block size each launch would have on CUDA, then compiles those modules
for the target architecture (``--arch``, default 90: H100 and H200) into warp's kernel cache, and
packs the CUDA files (``.cubin`` and ``.meta``) into the parts that ``scripts/device_prelude.sh``
restores on the GPU machine.

Warp finds a cached kernel by its module's content hash, so a kernel compiled here serves the GPU
only where the GPU run builds the same module: kernels that MuJoCo-Warp specializes differently on
CUDA (block sizes it picks from the device, graph-conditional solver loops) are compiled there as
before. Nothing is ever loaded that does not match.

Usage::

    python scripts/warp_cuda_cache.py --out .warp_cache -- benchmarks/env_throughput.py \\
        --backend warp --device cpu --robots go2 anymal_c g1 t1 --num-envs 8 --steps 3 --no-rollout
"""

from __future__ import annotations

import argparse
import os
import runpy
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import warp as wp
from warp._src import context as wp_context

_CUDA_DEFAULT_BLOCK_DIM = 256


def record_launches() -> set[tuple[wp_context.Module, int]]:
    """Wrap ``wp.launch`` and ``wp.launch_tiled`` so that every launch adds ``(module, block size
    the launch would have on CUDA)`` to the returned set. (On the CPU, ``launch_tiled`` resolves its
    block size to 1 before it calls ``launch``: it records the requested size itself.)"""
    launched: set[tuple[wp_context.Module, int]] = set()
    inside_tiled = threading.local()
    launch, launch_tiled = wp_context.launch, wp_context.launch_tiled

    def record(kernel: object, block_dim: int | None) -> None:
        if isinstance(kernel, wp_context.Kernel):
            size = int(block_dim) if block_dim is not None and int(block_dim) > 0 else 0
            launched.add((kernel.module, size or _CUDA_DEFAULT_BLOCK_DIM))

    def recording_launch(kernel, *args, **kwargs):  # noqa: ANN001, ANN202
        if not getattr(inside_tiled, "active", False):
            record(kernel, kwargs.get("block_dim"))
        return launch(kernel, *args, **kwargs)

    def recording_launch_tiled(*args, **kwargs):  # noqa: ANN202
        record(kwargs.get("kernel", args[0] if args else None), kwargs.get("block_dim"))
        inside_tiled.active = True
        try:
            return launch_tiled(*args, **kwargs)
        finally:
            inside_tiled.active = False

    wp_context.launch = wp.launch = recording_launch
    wp_context.launch_tiled = wp.launch_tiled = recording_launch_tiled
    return launched


def compile_for_cuda(module: wp_context.Module, block_dim: int, arch: int) -> str:
    """Compile one module variant to a CUBIN in warp's kernel cache, where a CUDA device of
    ``arch`` looks for it; returns ``"compiled"``, ``"cached"`` or the error."""
    try:
        module.get_module_hash(block_dim)  # hashing the variant resolves its options
        options = module.resolved_options[block_dim]
        identifier = module.get_module_identifier(block_dim)
        module_dir = os.path.join(wp.config.kernel_cache_dir, identifier)
        name = module._get_compile_output_name(
            None, output_arch=arch, use_ptx=False, block_dim=block_dim
        )
        compiled = module._compile(None, module_dir, name, arch, use_ptx=False, options=options)
    except Exception as error:  # noqa: BLE001 - a module that fails here is compiled on the GPU
        return f"failed: {type(error).__name__}: {str(error).splitlines()[0][:120]}"
    return "compiled" if compiled else "cached"


def pack(out: Path, arch: int, part_mib: int = 15) -> list[Path]:
    """Tar the cache's CUDA files for ``arch`` (relative to ``~/.cache``, as the prelude
    restores them) into ``out/warp_cache.tgz.NN`` parts."""
    cache = Path(wp.config.kernel_cache_dir)
    root = cache.parent.parent  # ~/.cache: the cache is ~/.cache/warp/<version>
    files = sorted(
        str(p.relative_to(root))
        for p in cache.glob("*/*")
        if p.name.endswith((f".sm{arch}.cubin", ".meta"))
        and any(p.parent.glob(f"*.sm{arch}.cubin"))
    )
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("warp_cache.tgz.*"):
        old.unlink()
    tar = subprocess.Popen(
        ["tar", "-C", str(root), "-czf", "-", "-T", "-"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    split = subprocess.Popen(
        ["split", "-b", f"{part_mib}M", "-d", "-", str(out / "warp_cache.tgz.")], stdin=tar.stdout
    )
    tar.stdin.write("\n".join(files).encode())
    tar.stdin.close()
    if tar.wait() != 0 or split.wait() != 0:
        raise RuntimeError("packing the kernel cache failed")
    return sorted(out.glob("warp_cache.tgz.*"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", type=int, default=90, help="CUDA architecture (90: H100, H200)")
    parser.add_argument("--out", type=Path, default=Path(".warp_cache"), help="parts' folder")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="compiling threads")
    parser.add_argument("--verbose", action="store_true", help="name every module compiled")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- SCRIPT.py [ARGS...]")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("name the script to run: -- SCRIPT.py [ARGS...]")

    launched = record_launches()
    sys.argv = command
    sys.path.insert(0, str(Path(command[0]).resolve().parent))
    runpy.run_path(command[0], run_name="__main__")

    variants = sorted(launched, key=lambda mb: (mb[0].name, mb[1]))
    print(f"\n{len(variants)} module variants launched; compiling for sm_{args.arch}", flush=True)
    counts: dict[str, int] = {}
    start = time.perf_counter()
    # ctypes releases the GIL while NVRTC compiles, so threads compile modules side by side.
    with ThreadPoolExecutor(args.jobs) as pool:
        outcomes = pool.map(lambda mb: compile_for_cuda(*mb, args.arch), variants)
        for i, ((module, block_dim), outcome) in enumerate(zip(variants, outcomes, strict=True), 1):
            kind = outcome.split(":")[0]
            counts[kind] = counts.get(kind, 0) + 1
            if kind == "failed" or (kind == "compiled" and args.verbose):
                print(f"  {module.name} (block_dim {block_dim}): {outcome}", flush=True)
            if i % 25 == 0:
                print(f"  {i}/{len(variants)} ({time.perf_counter() - start:.0f} s)", flush=True)
    print(f"compiled in {time.perf_counter() - start:.0f} s: {counts}")
    parts = pack(args.out, args.arch)
    size = sum(p.stat().st_size for p in parts) / 2**20
    print(f"packed {len(parts)} part(s), {size:.1f} MiB, into {args.out}/")


if __name__ == "__main__":
    main()
