"""IdentificationLoss: hand-computed values, keys, gradient routing, ClipPPOLoss composition."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from activeid import keys as K
from activeid.descriptions import GENERAL_SLICES, JOINT_SLICES
from activeid.modules import (
    IdentificationLoss,
    IdentificationReward,
    make_identifier,
    make_urma_actor,
    make_urma_critic,
)


def _hand_batch() -> TensorDict:
    """2 envs x 2 steps, J = 2; env 1 has one padded joint holding garbage.

    Joint errors: 0.1 on every field of env 0's two joints, 0.2 on env 1's real joint.
    General errors: 0.5 on every field.
    """
    true_joint = torch.randn(2, 2, 2, 23)
    true_general = torch.randn(2, 2, 14)
    mask = torch.tensor([[True, True], [True, False]]).view(2, 1, 2).expand(2, 2, 2).clone()
    pred_joint = true_joint.clone()
    pred_joint[0] += 0.1
    pred_joint[1, :, 0] += 0.2
    pred_joint[1, :, 1] = 1e3  # padded joint: must be ignored
    return TensorDict(
        {
            K.PRED_JOINT: pred_joint,
            K.PRED_GENERAL: true_general + 0.5,
            K.TRUE_JOINT_DESCRIPTION: true_joint,
            K.TRUE_GENERAL_DESCRIPTION: true_general,
            K.JOINT_MASK: mask,
        },
        batch_size=[2, 2],
    )


def test_loss_hand_computed_values():
    """L_joint, L_general and the physical per-field errors on a 2-step, 2-env batch."""
    out = IdentificationLoss(None)(_hand_batch())
    # L_joint: 4 joint-steps with 0.1^2 and 2 with 0.2^2 on all 23 fields, over 6 * 23 entries:
    # (4 * 0.01 + 2 * 0.04) / 6 = 0.02. L_general: 0.5^2 = 0.25.
    assert out["mse_joint"].item() == pytest.approx(0.02, rel=1e-5)
    assert out["mse_general"].item() == pytest.approx(0.25, rel=1e-5)
    assert out["loss_identification"].item() == pytest.approx(0.27, rel=1e-5)
    # Physical error = normalized error * scale: max_torque scale 150 N m gives
    # (4 * 0.1 * 150 + 2 * 0.2 * 150) / 6 = 20; rotor_inertia scale 0.0075 gives 0.001;
    # total_mass scale 50 kg gives 0.5 * 50 = 25; trunk_com scale 0.1 m gives 0.05.
    assert out["error_max_torque"].item() == pytest.approx(20.0, rel=1e-4)
    assert out["error_rotor_inertia"].item() == pytest.approx(0.001, rel=1e-4)
    assert out["error_range"].item() == pytest.approx(3.1416 * 2 / 15, rel=1e-4)
    assert out["error_total_mass"].item() == pytest.approx(25.0, rel=1e-4)
    assert out["error_trunk_com"].item() == pytest.approx(0.05, rel=1e-4)
    expected = {f"error_{n}" for n in [*JOINT_SLICES, *GENERAL_SLICES]}
    assert expected <= set(out.keys())
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_identification"]


def test_loss_coefficients_weight_the_terms():
    """loss_identification = joint_coef * L_joint + general_coef * L_general."""
    out = IdentificationLoss(None, joint_coef=2.0, general_coef=0.5, diagnostics=False)(
        _hand_batch()
    )
    assert out["loss_identification"].item() == pytest.approx(2 * 0.02 + 0.5 * 0.25, rel=1e-5)
    assert "error_max_torque" not in out.keys()


def test_loss_set_keys_override():
    """set_keys renames the entries read; unknown names raise."""
    td = _hand_batch()
    td.rename_key_(K.PRED_GENERAL, ("est", "g"))
    td.rename_key_(K.TRUE_JOINT_DESCRIPTION, "tj")
    loss = IdentificationLoss(None)
    loss.set_keys(pred_general=("est", "g"), true_joint="tj")
    assert loss(td)["loss_identification"].item() == pytest.approx(0.27, rel=1e-5)
    assert ("est", "g") in loss.in_keys
    with pytest.raises(ValueError):
        loss.set_keys(prediction="x")


def _rollout(env_factory, sizes, steps=6):
    torch.manual_seed(0)
    identifier = make_identifier(**sizes["identifier"])
    actor = make_urma_actor(**sizes["actor"])
    critic = make_urma_critic(**sizes["critic"])
    env = env_factory(identifier.make_tensordict_primer(), episode_len=4)
    with torch.no_grad():
        rollout = env.rollout(
            steps, TensorDictSequential(identifier, actor), break_when_any_done=False
        )
    return identifier, actor, critic, rollout


def test_loss_replays_rollout_predictions(env_factory, sizes):
    """In recurrent mode from the stored start state, the loss sees the collected predictions."""
    identifier, _, _, rollout = _rollout(env_factory, sizes)
    replay = IdentificationLoss(identifier)(rollout)
    stored = IdentificationLoss(None)(rollout)
    for key in ("loss_identification", "mse_joint", "error_total_mass"):
        torch.testing.assert_close(replay[key], stored[key], rtol=1e-5, atol=1e-6)
    # The caller's batch is left as it was.
    assert "_identifier_core" not in rollout.keys()
    # A flattened batch would be one sequence across env rows: refused.
    with pytest.raises(ValueError, match=r"needs \(N, T\) sequences"):
        IdentificationLoss(identifier)(rollout.reshape(-1))
    IdentificationLoss(None)(rollout.reshape(-1))  # stored predictions: any batch shape


def test_loss_names_missing_inputs_instead_of_restarting_from_zeros(env_factory, sizes):
    """A batch without the stored GRU state (mid-episode slices would restart from zeros) or
    without a target is a KeyError naming the missing key, not a silent loss or a TypeError."""
    identifier, _, _, rollout = _rollout(env_factory, sizes)
    loss = IdentificationLoss(identifier)
    assert len(loss.in_keys) == len(set(loss.in_keys))
    for key in (K.IDENTIFIER_HIDDEN, K.TRUE_JOINT_DESCRIPTION):
        with pytest.raises(KeyError, match=str(key).replace("(", r"\(").replace(")", r"\)")):
            loss(rollout.exclude(key))
    with pytest.raises(KeyError, match="'identifier', 'joint'"):
        IdentificationLoss(None)(rollout.exclude(K.PRED_JOINT))


def test_loss_leaves_out_padding_steps_of_split_trajectories():
    """Steps a ``("collector", "mask")`` marks as padding (``split_trajs=True``) count in no mean:
    the loss and errors equal those of the valid steps alone, whatever the padding holds."""
    batch = _hand_batch()
    padded = torch.cat([batch, batch[:, :1].clone()], dim=1)  # (2, 3): a third, padding step
    padded.get(K.PRED_JOINT)[:, 2] = 1e3
    padded.get(K.PRED_GENERAL)[:, 2] = -1e3
    steps = torch.tensor([[True, True, False], [True, True, False]])
    padded.set(("collector", "mask"), steps)
    masked, valid = IdentificationLoss(None)(padded), IdentificationLoss(None)(batch)
    for key in ("loss_identification", "mse_joint", "mse_general", "error_total_mass"):
        torch.testing.assert_close(masked[key], valid[key])
    # Without the mask the padding counts (the check above can fail).
    assert IdentificationLoss(None)(padded.exclude("collector"))["mse_general"] > 1e5


def test_loss_gradients_reach_identifier_only(env_factory, sizes):
    """Backward of loss_identification fills identifier grads; actor and data stay untouched."""
    identifier, actor, _, rollout = _rollout(env_factory, sizes)
    before = rollout.clone()
    out = IdentificationLoss(identifier)(rollout)
    out["loss_identification"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in identifier.parameters())
    assert all(p.grad is None for p in actor.parameters())
    assert set(rollout.keys(True, True)) == set(before.keys(True, True))
    for key, value in before.items(True, True):
        assert torch.equal(rollout[key], value), key
    for key, value in out.items():
        if key != "loss_identification":
            assert not value.requires_grad, key


def test_loss_composes_with_clip_ppo_loss(env_factory, sizes):
    """Recipe pattern: r_id before GAE, ppo_loss(flat) + id_loss(sequence), one backward."""
    identifier, actor, critic, rollout = _rollout(env_factory, sizes)
    IdentificationReward(identifier, mode="replace")(rollout)
    with torch.no_grad():
        GAE(gamma=0.99, lmbda=0.95, value_network=critic)(rollout)
    ppo_loss = ClipPPOLoss(actor, critic, entropy_coeff=0.0)
    id_loss = IdentificationLoss(identifier)
    td_ppo = ppo_loss(rollout.reshape(-1))
    td_id = id_loss(rollout)
    losses = {**dict(td_ppo.items()), **dict(td_id.items())}
    loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
    assert {"loss_objective", "loss_critic", "loss_identification"} <= set(losses)
    loss.backward()
    for module in (actor, critic, identifier):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    # The optimizer groups do not overlap.
    ppo_params = {id(p) for p in ppo_loss.parameters()}
    assert not ppo_params & {id(p) for p in id_loss.parameters()}
