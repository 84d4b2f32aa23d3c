"""URMA policy and critic: equivariance, padding, mixed joint counts, distributions, PPO wiring."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict.nn import set_interaction_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from activeid import keys as K
from activeid.modules import (
    URMA,
    JointEncoder,
    MaskedNormal,
    MaskedTanhNormal,
    URMACritic,
    URMAKeys,
    make_urma_actor,
    make_urma_critic,
)

OBS_KEYS = URMAKeys().observation_keys()


def _inputs(td):
    return [td.get(k) for k in OBS_KEYS]


def _permute_joints(td, perm):
    out = td.clone()
    for key in (K.NOMINAL_JOINT_DESCRIPTION, K.JOINT_STATE, K.JOINT_MASK, K.TRUE_JOINT_DESCRIPTION):
        out.set(key, td.get(key)[:, perm])
    return out


def test_encoder_padded_joints_contribute_exactly_zero(obs_factory):
    """Padded rows, even NaN, add exactly nothing to the pooled latent."""
    torch.manual_seed(0)
    enc = JointEncoder(23, 4, num_slots=8, latent_dim=4)
    td = obs_factory([3, 3], 6, padding_value=float("nan"))
    desc, state, mask = td[K.NOMINAL_JOINT_DESCRIPTION], td[K.JOINT_STATE], td[K.JOINT_MASK]
    pooled, attention, latent = enc(desc, state, mask)
    ref, _, _ = enc(desc[:, :3], state[:, :3], mask[:, :3])
    assert torch.isfinite(pooled).all()
    torch.testing.assert_close(pooled, ref, rtol=0, atol=1e-6)
    assert (attention[:, 3:] == 0).all() and (latent[:, 3:] == 0).all()
    torch.testing.assert_close(attention[:, :3].sum(-1), torch.ones(2, 3))
    assert enc.temperature.item() == pytest.approx(1.0)


def test_urma_permuting_joints_permutes_actions(obs_factory, sizes):
    """Permuting joints with their descriptions permutes loc and scale (equivariant decoder)."""
    torch.manual_seed(0)
    net = URMA(**sizes["actor"])
    td = obs_factory([4, 6], 6)
    perm = torch.tensor([5, 2, 0, 4, 1, 3])
    loc, scale = net(*_inputs(td))
    loc_p, scale_p = net(*_inputs(_permute_joints(td, perm)))
    torch.testing.assert_close(loc_p, loc[:, perm], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(scale_p, scale[:, perm], rtol=1e-5, atol=1e-6)


def test_critic_is_permutation_invariant(obs_factory, sizes):
    """The value does not depend on the joint order."""
    torch.manual_seed(0)
    critic = URMACritic(**sizes["critic"])
    td = obs_factory([4, 6], 6)
    perm = torch.tensor([5, 2, 0, 4, 1, 3])
    torch.testing.assert_close(
        critic(*_inputs(_permute_joints(td, perm))), critic(*_inputs(td)), rtol=1e-5, atol=1e-6
    )


def test_actor_padding_with_masked_joints_changes_nothing(obs_factory, sizes):
    """Extra masked joints (holding NaN) change neither real outputs nor the log-prob."""
    torch.manual_seed(0)
    actor = make_urma_actor(**sizes["actor"])
    critic = make_urma_critic(**sizes["critic"])
    small = obs_factory([3, 3], 3)
    padded = obs_factory([3, 3], 7, padding_value=float("nan"))
    for key in OBS_KEYS:
        value = padded.get(key)
        if value.ndim >= 2 and value.shape[1] == 7:
            value[:, :3] = small.get(key)
        else:
            value.copy_(small.get(key))
    with set_interaction_type("deterministic"):
        out_s, out_p = actor(small.clone()), actor(padded.clone())
    torch.testing.assert_close(out_p["loc"][:, :3], out_s["loc"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out_p["scale"][:, :3], out_s["scale"], rtol=1e-5, atol=1e-6)
    assert (out_p[K.ACTION][:, 3:] == 0).all()
    torch.testing.assert_close(
        out_p["action_log_prob"], out_s["action_log_prob"], rtol=1e-5, atol=1e-5
    )
    torch.testing.assert_close(
        critic(padded.clone())["state_value"], critic(small.clone())["state_value"]
    )


def test_mixed_joint_counts_12_23_29_in_one_batch(obs_factory, sizes):
    """Envs with 12, 23 and 29 joints padded to 29 give the same outputs as each env alone."""
    torch.manual_seed(0)
    net = URMA(**sizes["actor"])
    critic = URMACritic(**sizes["critic"])
    td = obs_factory([12, 23, 29], 29)
    loc, scale = net(*_inputs(td))
    value = critic(*_inputs(td))
    assert loc.shape == scale.shape == (3, 29) and value.shape == (3, 1)
    for i, nj in enumerate([12, 23, 29]):
        sub = [x[:, :nj] if x.ndim >= 2 and x.shape[1] == 29 else x for x in _inputs(td[i : i + 1])]
        loc_i, scale_i = net(*sub)
        torch.testing.assert_close(loc[i : i + 1, :nj], loc_i, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(scale[i : i + 1, :nj], scale_i, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(value[i : i + 1], critic(*sub), rtol=1e-5, atol=1e-5)
        assert (loc[i, nj:] == 0).all()


def test_leading_time_dimension_matches_flat_batch(obs_factory, sizes):
    """``(N, T, ...)`` inputs give the same outputs as the flattened batch."""
    torch.manual_seed(0)
    net = URMA(**sizes["actor"])
    td = obs_factory([3, 5], 5, time=4)
    loc, scale = net(*_inputs(td))
    loc_f, scale_f = net(*_inputs(td.reshape(-1)))
    assert loc.shape == (2, 4, 5)
    torch.testing.assert_close(loc.reshape(-1, 5), loc_f)
    torch.testing.assert_close(scale.reshape(-1, 5), scale_f)


def test_initial_std_is_one_and_loc_near_zero(obs_factory, sizes):
    """At init, std is 1 at every joint (log std within 0.15 of 0; its spread over joints is
    ~0.1) and the mean is small."""
    torch.manual_seed(0)
    loc, scale = URMA(**sizes["actor"])(*_inputs(obs_factory([3, 5], 5)))
    torch.testing.assert_close(scale.log(), torch.zeros_like(scale), atol=0.15, rtol=0)
    assert loc.abs().max() < 0.1


@pytest.mark.parametrize("privileged", [False, True])
def test_gradients_are_finite(obs_factory, sizes, privileged):
    """Actor log-prob and critic value give finite gradients for every parameter."""
    torch.manual_seed(0)
    actor = make_urma_actor(**sizes["actor"])
    critic = make_urma_critic(privileged=privileged, **sizes["critic"])
    td = obs_factory([12, 23, 29], 29, padding_value=float("nan"))
    out = critic(actor(td))
    (out["action_log_prob"].sum() + out["state_value"].sum()).backward()
    for name, p in [*actor.named_parameters(), *critic.named_parameters()]:
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name


def test_privileged_critic_reads_true_descriptions(obs_factory, sizes):
    """A privileged critic's in_keys include the targets and its value depends on them: on the
    true general description and on the true joint descriptions of real joints, not padded ones."""
    torch.manual_seed(0)
    critic = make_urma_critic(privileged=True, **sizes["critic"])
    assert (
        K.TRUE_JOINT_DESCRIPTION in critic.in_keys and K.TRUE_GENERAL_DESCRIPTION in critic.in_keys
    )
    td = obs_factory([3, 5], 5)
    value = critic(td.clone())["state_value"]
    general = td.clone()
    general[K.TRUE_GENERAL_DESCRIPTION] += 1.0
    assert not torch.allclose(critic(general)["state_value"], value)
    mask = td[K.JOINT_MASK]
    real, padded = td.clone(), td.clone()
    real[K.TRUE_JOINT_DESCRIPTION][mask] += 1.0
    padded[K.TRUE_JOINT_DESCRIPTION][~mask] += 1.0
    assert (critic(real)["state_value"] - value).abs().min() > 1e-6  # every env's value moves
    torch.testing.assert_close(critic(padded)["state_value"], value, rtol=0, atol=0)
    assert K.TRUE_JOINT_DESCRIPTION not in make_urma_critic(**sizes["critic"]).in_keys


def test_masked_normal_matches_torch_normal_on_real_joints():
    """MaskedNormal log-prob and entropy are torch's Normal summed over the real joints."""
    loc, scale = torch.randn(3, 4), torch.rand(3, 4) + 0.5
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    dist = MaskedNormal(loc, scale, mask)
    value = dist.sample()
    assert (value[~mask] == 0).all()
    ref = torch.distributions.Normal(loc, scale)
    torch.testing.assert_close(dist.log_prob(value), (ref.log_prob(value) * mask).sum(-1))
    torch.testing.assert_close(dist.entropy(), (ref.entropy() * mask).sum(-1))
    assert dist.log_prob(value).shape == (3,)
    assert dist.log_prob(dist.sample((5,))).shape == (5, 3)


def test_masked_tanh_normal_matches_change_of_variables():
    """MaskedTanhNormal log-prob is Normal(atanh a) - log(1 - a^2) on real joints; |samples| < 1."""
    loc, scale = torch.randn(2, 3, dtype=torch.float64), torch.rand(2, 3, dtype=torch.float64) + 0.3
    mask = torch.tensor([[1, 1, 0], [1, 0, 0]], dtype=torch.bool)
    dist = MaskedTanhNormal(loc, scale, mask)
    a = dist.sample((1000,))
    assert a.abs().max() < 1 and (a[:, ~mask] == 0).all()
    value = torch.tensor([[0.3, -0.7, 0.9], [0.1, 0.5, -0.2]], dtype=torch.float64)
    base = torch.distributions.Normal(loc, scale).log_prob(torch.atanh(value))
    per_joint = base - torch.log1p(-value.pow(2))
    torch.testing.assert_close(dist.log_prob(value), (per_joint * mask).sum(-1))
    torch.testing.assert_close(dist.deterministic_sample, torch.tanh(loc) * mask)
    # Saturated actions keep a finite log-prob.
    assert torch.isfinite(dist.log_prob(torch.ones(2, 3, dtype=torch.float64))).all()


def test_padded_joint_log_prob_ignores_action_value():
    """Whatever is stored at padded joints, the log-prob is the same."""
    dist = MaskedTanhNormal(
        torch.zeros(1, 3), torch.ones(1, 3), torch.tensor([[True, False, False]])
    )
    a = torch.tensor([[0.2, 0.0, 0.0]])
    b = torch.tensor([[0.2, 0.99, -0.5]])
    assert dist.log_prob(a).item() == dist.log_prob(b).item()
    assert dist.log_prob(a).item() == pytest.approx(
        torch.distributions.Normal(0.0, 1.0).log_prob(torch.atanh(torch.tensor(0.2))).item()
        - math.log(1 - 0.04),
        rel=1e-5,
    )


def test_actor_key_overrides_and_errors(obs_factory, sizes):
    """Keys are configurable; unknown key names and distributions are rejected."""
    td = obs_factory([3, 5], 5).rename_key_(K.JOINT_STATE, ("custom", "js"))
    actor = make_urma_actor(
        keys={"joint_state": ("custom", "js"), "action": ("agent", "action")}, **sizes["actor"]
    )
    out = actor(td)
    assert ("agent", "action") in out.keys(True) and ("agent", "action_log_prob") in out.keys(True)
    with pytest.raises(ValueError, match="valid names"):
        make_urma_actor(keys={"joint_states": "x"})
    with pytest.raises(ValueError, match="distribution"):
        make_urma_actor(distribution="beta")


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_clip_ppo_loss_runs_on_actor_output(env_factory, sizes, distribution):
    """ClipPPOLoss finds ``action_log_prob`` and backpropagates through actor and critic."""
    torch.manual_seed(0)
    actor = make_urma_actor(distribution=distribution, **sizes["actor"])
    critic = make_urma_critic(**sizes["critic"])
    env = env_factory()
    with torch.no_grad():
        rollout = env.rollout(6, actor, break_when_any_done=False)
    assert rollout["action_log_prob"].shape == (2, 6)
    loss = ClipPPOLoss(actor, critic, entropy_coeff=0.01)
    assert loss.tensor_keys.sample_log_prob == "action_log_prob"
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    with torch.no_grad():
        gae(rollout)
    out = loss(rollout.reshape(-1))
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    total.backward()
    assert all(p.grad is not None for p in actor.parameters())
    assert all(p.grad is not None for p in critic.parameters())
    # On-policy data: the importance ratio is exactly 1 before any update.
    assert out["kl_approx"].abs().item() < 1e-5


@pytest.mark.parametrize("state_in_attention", [True, False])
def test_descriptions_repeated_over_time_are_computed_once(
    obs_factory, repeated_obs, sizes, state_in_attention
):
    """Descriptions given as stride-0 views over time give the same outputs and parameter
    gradients as the same values copied out per step, with fewer matrix-product FLOPs: the
    description-only layers run once per sequence."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    actor = URMA(**sizes["actor"], state_in_attention=state_in_attention)
    critic = URMACritic(**sizes["critic"], state_in_attention=state_in_attention)
    views = repeated_obs(obs_factory([3, 5], 5, time=6))
    copies = views.apply(lambda v: v.contiguous())
    assert views.get(K.NOMINAL_JOINT_DESCRIPTION).stride(1) == 0

    def run(td):
        actor.zero_grad(), critic.zero_grad()
        with FlopCounterMode(display=False) as counter:
            loc, scale = actor(*_inputs(td))
            value = critic(*_inputs(td))
            (loc.square().sum() + scale.sum() + value.sum()).backward()
        grads = [p.grad.clone() for p in [*actor.parameters(), *critic.parameters()]]
        return (loc, scale, value), grads, counter.get_total_flops()

    out_v, grads_v, flops_v = run(views)
    out_c, grads_c, flops_c = run(copies)
    for a, b in zip(out_v, out_c, strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(grads_v, grads_c, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert flops_v < 0.8 * flops_c
