"""What the benchmark scripts share: device synchronization, the card's name, the recipe's config.

The scripts run as ``python benchmarks/NAME.py``, so this directory is on ``sys.path`` and they
import it as ``timing``.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from pathlib import Path

import torch

#: The recipe's base configuration (the scripts apply their overrides on top of it).
RECIPE_CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "ppo_active_id.yaml"


def sync(device: torch.device | str) -> None:
    """Wait for the device's queued work (CUDA); nothing to wait for on the CPU."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def card_name(device: torch.device | str) -> str:
    """The GPU's name (``torch.cuda.get_device_name``) or the CPU's model name."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def print_profile(
    fn: Callable[[], object], device: torch.device | str, what: str, calls: int = 1, rows: int = 25
) -> None:
    """Profile ``fn()`` (``torch.profiler``, CPU and on CUDA also device activity), which makes
    ``calls`` calls of ``what``; print the ops with the most own device (CUDA) or CPU time and,
    on CUDA, how busy the device was and the kernel launches per call."""
    from torch.profiler import ProfilerActivity, profile

    device = torch.device(device)
    cuda = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    sync(device)
    start = time.perf_counter()
    with profile(activities=activities) as prof:
        fn()
        sync(device)
    wall = time.perf_counter() - start
    averages = prof.key_averages()
    sort = "self_device_time_total" if cuda else "self_cpu_time_total"
    print(f"\nprofile of {calls} {what}, sorted by {sort}:")
    print(averages.table(sort_by=sort, row_limit=rows, max_name_column_width=60))
    if cuda:
        launches = sum(e.count for e in averages if e.key in ("cudaLaunchKernel", "cuLaunchKernel"))
        busy = sum(e.self_device_time_total for e in averages) / 1e6
        print(
            f"device busy {busy:.3f} s of {wall:.3f} s profiled wall ({busy / wall:.0%}); "
            f"{launches / calls:.0f} kernel launches per call"
        )
