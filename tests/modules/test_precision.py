"""bfloat16 autocast of a network: inner layers run in bf16, outputs and gradients are float32,
state_dict is unchanged."""

from __future__ import annotations

import copy

import torch
from torch import nn

from activeid.modules import make_urma_actor
from activeid.modules.precision import autocast_module


def test_autocast_module_runs_layers_in_bfloat16_and_returns_float32():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 8), nn.ELU(), nn.Linear(8, 2))
    keys_before = list(net.state_dict())
    x = torch.randn(5, 4)
    reference = net(x)
    seen = []
    net[0].register_forward_hook(lambda mod, args, out: seen.append(out.dtype))
    autocast_module(net)
    out = net(x)
    assert seen[-1] == torch.bfloat16
    assert out.dtype == torch.float32
    assert not torch.equal(out, reference)  # really computed in reduced precision
    torch.testing.assert_close(out, reference, atol=3e-2, rtol=3e-2)
    out.sum().backward()
    assert net[0].weight.grad.dtype == torch.float32
    assert list(net.state_dict()) == keys_before
    assert not torch.is_autocast_enabled("cpu")  # the context does not leak


def test_autocast_urma_actor_keeps_float32_distribution(obs_factory, sizes):
    torch.manual_seed(0)
    actor = make_urma_actor(**sizes["actor"])
    td = obs_factory([3, 5], 5)
    autocast_module(actor.module[0].module)
    out = actor(td)
    for key in ("loc", "scale", "action", "action_log_prob"):
        assert out[key].dtype == torch.float32, key
    assert torch.isfinite(out["action_log_prob"]).all()


def test_autocast_module_survives_deepcopy():
    """A deep copy runs under autocast with its own parameters, not the original's."""
    torch.manual_seed(0)
    net = autocast_module(nn.Sequential(nn.Linear(4, 8), nn.ELU(), nn.Linear(8, 2)))
    twin = copy.deepcopy(net)
    with torch.no_grad():
        for p in twin.parameters():
            p.add_(1.0)
    x = torch.randn(5, 4)
    assert twin(x).dtype == torch.float32
    assert not torch.allclose(twin(x), net(x))
    seen = []
    twin[0].register_forward_hook(lambda mod, args, out: seen.append(out.dtype))
    twin(x)
    assert seen == [torch.bfloat16]
