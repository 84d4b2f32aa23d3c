"""Mixed precision for the networks without changing their structure or parameter names.

:func:`autocast_module` runs a module's forward under ``torch.autocast`` (bfloat16 by default)
and returns its floating-point outputs in float32, so that whatever consumes them (TorchRL's
distributions and log-probabilities, the PPO ratio, value targets, losses) stays in full
precision. Parameters, gradients and optimizer state stay float32; ``state_dict`` is unchanged, so
checkpoints move freely between precisions.
"""

from __future__ import annotations

import types
from typing import Any

import torch
from torch import nn

__all__ = ["autocast_module"]


def _to_float32(value: Any) -> Any:  # noqa: ANN401
    if isinstance(value, torch.Tensor):
        return value.float() if value.is_floating_point() else value
    if isinstance(value, tuple):
        return tuple(_to_float32(v) for v in value)
    if isinstance(value, list):
        return [_to_float32(v) for v in value]
    return value


def autocast_module(module: nn.Module, dtype: torch.dtype = torch.bfloat16) -> nn.Module:
    """Make ``module``'s forward run under ``torch.autocast(dtype)``, in place.

    The autocast device type follows the module's parameters at call time. Outputs (tensors, or
    tuples/lists of tensors) that are floating point come back as float32. The class's
    ``forward`` is the one wrapped (an instance-level ``forward`` set before is replaced).

    Args:
        module: The module (e.g. a :class:`~activeid.modules.URMA` network).
        dtype: The autocast dtype (``torch.bfloat16``; ``torch.float16`` would need a gradient
            scaler, which this does not provide).

    Returns:
        ``module`` itself.
    """
    class_forward = type(module).forward

    def autocast_forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:  # noqa: ANN401
        device = next(self.parameters()).device.type
        with torch.autocast(device_type=device, dtype=dtype):
            out = class_forward(self, *args, **kwargs)
        return _to_float32(out)

    # A method bound to the instance: nn.Module.__call__ (and torch.compile) runs it in place of
    # the class's forward, the state_dict does not change, and a deepcopy rebinds it to the copy.
    module.forward = types.MethodType(autocast_forward, module)
    return module
