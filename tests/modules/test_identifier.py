"""Identification network: hidden-state resets, stepping vs recurrent mode, masking, env wiring."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.modules import set_recurrent_mode

from activeid import keys as K
from activeid.descriptions import GENERAL_NORMALIZER, JOINT_NORMALIZER
from activeid.modules import (
    IdentificationLoss,
    IdentificationNet,
    URMACritic,
    make_identifier,
    make_urma_actor,
    predictions_to_physical,
)


def _net(sizes, **kwargs) -> IdentificationNet:
    torch.manual_seed(0)
    return make_identifier(**sizes["identifier"], **kwargs)


def test_outputs_shapes_and_keys(obs_factory, sizes):
    """Predictions and the next hidden state are written; intermediates are not."""
    net = _net(sizes)
    td = obs_factory([3, 5], 5)
    out = net(td)
    assert out[K.PRED_JOINT].shape == (2, 5, 23)
    assert out[K.PRED_GENERAL].shape == (2, 14)
    assert out["next", *K.IDENTIFIER_HIDDEN].shape == (2, 1, 32)
    assert not any(str(k).startswith("_identifier") for k in out.keys(True, True))
    assert (out[K.PRED_JOINT][0, 3:] == 0).all()


def test_state_update_module_advances_the_same_hidden_state(obs_factory, sizes):
    """The headless module writes the full net's next GRU state (reset rows included), shares its
    parameters and writes no predictions."""
    net = _net(sizes)
    td = obs_factory([4, 4, 4], 4)
    td[K.IDENTIFIER_HIDDEN] = torch.randn(3, 1, 32)
    td[K.IS_INIT] = torch.tensor([[True], [False], [False]])
    state_update = net.state_update_module()
    out, ref = state_update(td.clone()), net(td.clone())
    torch.testing.assert_close(out["next", *K.IDENTIFIER_HIDDEN], ref["next", *K.IDENTIFIER_HIDDEN])
    assert K.PRED_JOINT not in out.keys(True) and K.PRED_GENERAL not in out.keys(True)
    assert {id(p) for p in state_update.parameters()} <= {id(p) for p in net.parameters()}


def test_hidden_state_resets_exactly_where_is_init(obs_factory, sizes):
    """A row with is_init ignores its stored hidden state; the others use it."""
    net = _net(sizes)
    td = obs_factory([4, 4, 4], 4)
    td[K.IDENTIFIER_HIDDEN] = torch.randn(3, 1, 32)
    td[K.IS_INIT] = torch.tensor([[True], [False], [True]])
    zero = td.clone()
    zero[K.IDENTIFIER_HIDDEN] = torch.zeros(3, 1, 32)
    out, ref = net(td.clone()), net(zero.clone())
    reset = td[K.IS_INIT].squeeze(-1)
    torch.testing.assert_close(out[K.PRED_GENERAL][reset], ref[K.PRED_GENERAL][reset])
    torch.testing.assert_close(
        out["next", *K.IDENTIFIER_HIDDEN][reset], ref["next", *K.IDENTIFIER_HIDDEN][reset]
    )
    assert not torch.allclose(out[K.PRED_GENERAL][~reset], ref[K.PRED_GENERAL][~reset])
    # The same holds in recurrent mode for the first step of a sequence.
    seq = td.unsqueeze(1)
    with set_recurrent_mode(True):
        out_seq = net(seq.clone())
    torch.testing.assert_close(
        out_seq[K.PRED_GENERAL][:, 0], out[K.PRED_GENERAL], rtol=1e-5, atol=1e-6
    )


@pytest.mark.parametrize("backend", ["pad", "scan"])
def test_stepping_equals_recurrent_mode(obs_factory, sizes, backend):
    """Stepping one step at a time gives the same predictions as recurrent mode on the sequence."""
    net = _net(sizes, recurrent_backend=backend)
    n, t = 3, 7
    seq = obs_factory([3, 5, 2], 5, time=t)
    seq[K.IS_INIT] = torch.zeros(n, t, 1, dtype=torch.bool)
    seq[K.IS_INIT][0, 0] = True
    seq[K.IS_INIT][1, 3] = True
    seq[K.IS_INIT][2, 2] = seq[K.IS_INIT][2, 5] = True
    hidden = torch.randn(n, 1, 32)  # the stored start state (env 0 resets at t=0)
    preds, hiddens = [], []
    with torch.no_grad():
        for step in range(t):
            td = seq[:, step].clone()
            td[K.IDENTIFIER_HIDDEN] = hidden
            hiddens.append(hidden)
            out = net(td)
            preds.append(out[K.PRED_JOINT])
            hidden = out["next", *K.IDENTIFIER_HIDDEN]
        stepped = torch.stack(preds, 1)
        # Stored states as a collector leaves them, except that is_init rows keep a stale state:
        # the identifier must ignore it there in both modes.
        seq[K.IDENTIFIER_HIDDEN] = torch.stack(hiddens, 1)
        with set_recurrent_mode(True):
            replay = net(seq.clone())[K.PRED_JOINT]
    torch.testing.assert_close(replay, stepped, rtol=1e-5, atol=1e-5)


def test_masked_joints_have_no_influence(obs_factory, sizes):
    """NaN at padded joints changes no prediction; padded predictions are exactly 0."""
    net = _net(sizes)
    clean = obs_factory([3, 5], 5, time=4, padding_value=0.0)
    dirty = obs_factory([3, 5], 5, time=4, padding_value=float("nan"))
    with set_recurrent_mode(True):
        a, b = net(clean), net(dirty)
    torch.testing.assert_close(a[K.PRED_JOINT], b[K.PRED_JOINT])
    torch.testing.assert_close(a[K.PRED_GENERAL], b[K.PRED_GENERAL])
    assert (b[K.PRED_JOINT][0, :, 3:] == 0).all()


def test_residual_head_starts_at_nominal(obs_factory, sizes):
    """With residual heads, an untrained identifier predicts about the nominal description."""
    net = _net(sizes)
    td = obs_factory([5], 5)
    out = net(td.clone())
    assert (out[K.PRED_JOINT] - td[K.NOMINAL_JOINT_DESCRIPTION]).abs().max() < 0.1
    assert (out[K.PRED_GENERAL] - td[K.NOMINAL_GENERAL_DESCRIPTION]).abs().max() < 0.1


def test_rollout_carries_hidden_state(env_factory, sizes):
    """With InitTracker and the primer, the rollout stores the GRU state, zero where is_init."""
    net = _net(sizes)
    actor = make_urma_actor(num_slots=8, core_hidden=(32,), core_dim=16, decoder_hidden=16)
    env = env_factory(net.make_tensordict_primer(), episode_len=3)
    with torch.no_grad():
        rollout = env.rollout(7, TensorDictSequential(net, actor), break_when_any_done=False)
    hidden = rollout[K.IDENTIFIER_HIDDEN]
    is_init = rollout[K.IS_INIT].squeeze(-1)
    assert is_init[:, 0].all() and is_init[:, 3].all()
    assert (hidden[is_init] == 0).all() and (hidden[~is_init].abs().sum((-1, -2)) > 0).all()
    # The state stored at t + 1 is the one written under "next" at t.
    torch.testing.assert_close(
        hidden[:, 1:][~is_init[:, 1:]],
        rollout["next", *K.IDENTIFIER_HIDDEN][:, :-1][~is_init[:, 1:]],
    )


def test_collector_carries_hidden_across_batches(env_factory, sizes):
    """A Collector hands the GRU state over between batches; the loss replays batch 2 exactly."""
    net = _net(sizes)
    actor = make_urma_actor(num_slots=8, core_hidden=(32,), core_dim=16, decoder_hidden=16)
    env = env_factory(net.make_tensordict_primer(), episode_len=3)
    collector = Collector(
        env, TensorDictSequential(net, actor), frames_per_batch=16, total_frames=32
    )
    first, second = (batch.clone() for batch in collector)
    collector.shutdown()
    assert not second[K.IS_INIT][:, 0].any()
    start = second[K.IDENTIFIER_HIDDEN][:, 0]
    torch.testing.assert_close(start, first["next", *K.IDENTIFIER_HIDDEN][:, -1])
    assert start.abs().sum() > 0
    replay = IdentificationLoss(net)(second)["loss_identification"]
    stored = IdentificationLoss(None)(second)["loss_identification"]
    torch.testing.assert_close(replay, stored, rtol=1e-5, atol=1e-6)


def test_predictions_to_physical_denormalizes_and_masks():
    """The helper applies the description normalizers and zeroes padded joints."""
    pred_joint, pred_general = torch.randn(2, 3, 23), torch.randn(2, 14)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    joint, general = predictions_to_physical(pred_joint, pred_general, mask)
    torch.testing.assert_close(joint[mask], JOINT_NORMALIZER.denormalize(pred_joint)[mask])
    assert (joint[~mask] == 0).all()
    torch.testing.assert_close(general, GENERAL_NORMALIZER.denormalize(pred_general))


def test_identifier_key_overrides(obs_factory, sizes):
    """Input and output keys are configurable; unknown names are rejected."""
    td = obs_factory([3, 5], 5).rename_key_(K.JOINT_STATE, "js")
    net = _net(sizes, keys={"joint_state": "js", "pred_general": ("est", "general"), "hidden": "h"})
    out = net(td)
    assert ("est", "general") in out.keys(True) and ("next", "h") in out.keys(True)
    assert "js" in net.in_keys
    primer = net.make_tensordict_primer()
    assert "h" in primer.primers.keys()
    with pytest.raises(ValueError, match="valid"):
        make_identifier(keys={"hiden": "h"})


def test_descriptions_repeated_over_time_give_the_same_predictions(
    obs_factory, repeated_obs, sizes
):
    """In recurrent mode, descriptions given as stride-0 views over time (as the trainer's
    rollouts hold them) give the predictions and gradients of the same values copied out per
    step."""
    net = _net(sizes)
    seq = obs_factory([3, 5, 2], 5, time=6)
    seq[K.IS_INIT] = torch.zeros(3, 6, 1, dtype=torch.bool)
    seq[K.IS_INIT][:, 0] = True
    seq[K.IDENTIFIER_HIDDEN] = torch.zeros(3, 6, 1, 32)
    views = repeated_obs(seq)
    copies = views.apply(lambda v: v.contiguous())

    def run(td):
        net.zero_grad()
        with set_recurrent_mode(True):
            out = net(td)
        pred_joint, pred_general = out[K.PRED_JOINT], out[K.PRED_GENERAL]
        (pred_joint.square().sum() + pred_general.square().sum()).backward()
        return pred_joint, pred_general, [p.grad.clone() for p in net.parameters()]

    joint_v, general_v, grads_v = run(views)
    joint_c, general_c, grads_c = run(copies)
    torch.testing.assert_close(joint_v, joint_c, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(general_v, general_c, rtol=1e-5, atol=1e-6)
    for a, b in zip(grads_v, grads_c, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_inputs_of_another_width_and_a_missing_is_init_are_named(obs_factory, sizes):
    """An input whose width is not the one the net was built for is a ValueError naming the
    input and the constructor argument (not a matrix-product shape error deep inside); input
    without ``is_init`` says which transform provides it."""
    td = obs_factory([3, 5], 5)
    narrow = _net(sizes, joint_description_dim=20)
    with pytest.raises(ValueError, match=r"joint_description of width 20 .*build it with "):
        narrow(td.clone())
    urma = make_urma_actor(**sizes["actor"], joint_state_dim=3).module[0].module
    with pytest.raises(ValueError, match="URMA was built for joint_state of width 3"):
        urma(*(td.get(k) for k in (K.NOMINAL_JOINT_DESCRIPTION, *_URMA_STATE_KEYS)))
    with pytest.raises(KeyError, match="InitTracker"):
        _net(sizes)(td.exclude(K.IS_INIT))
    critic = URMACritic(**sizes["critic"], privileged=True)
    true_joint = td.get(K.TRUE_JOINT_DESCRIPTION)[..., :20]
    inputs = [td.get(k) for k in (K.NOMINAL_JOINT_DESCRIPTION, *_URMA_STATE_KEYS)]
    with pytest.raises(ValueError, match=r"true_joint_description .*joint_description_dim=20"):
        critic(*inputs, true_joint, td.get(K.TRUE_GENERAL_DESCRIPTION))


_URMA_STATE_KEYS = (K.JOINT_STATE, K.JOINT_MASK, K.GENERAL_STATE, K.NOMINAL_GENERAL_DESCRIPTION)
