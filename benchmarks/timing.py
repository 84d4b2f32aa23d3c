"""What the benchmark scripts share: device synchronization, the card's name, the recipe's config.

The scripts run as ``python benchmarks/NAME.py``, so this directory is on ``sys.path`` and they
import it as ``timing``.
"""

from __future__ import annotations

import platform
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
