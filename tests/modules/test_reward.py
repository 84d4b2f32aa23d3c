"""IdentificationReward: the formula, monotonicity, shapes, timing on a rollout, keys and modes."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from activeid import keys as K
from activeid.modules import (
    IdentificationLoss,
    IdentificationReward,
    identification_reward,
    make_identifier,
    make_urma_actor,
)


def _next(key):
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def _batch(error_joint: float, error_general: float, n: int = 2, t: int = 3) -> TensorDict:
    """Predictions off by a constant on every real field; one padded joint holding garbage."""
    true_joint, true_general = torch.randn(n, t, 3, 23), torch.randn(n, t, 14)
    mask = torch.tensor([True, True, False]).expand(n, t, 3).clone()
    pred_joint = true_joint + error_joint
    pred_joint[..., 2, :] = 1e3
    nxt = TensorDict(
        {
            K.PRED_JOINT: pred_joint,
            K.PRED_GENERAL: true_general + error_general,
            K.TRUE_JOINT_DESCRIPTION: true_joint,
            K.TRUE_GENERAL_DESCRIPTION: true_general,
            K.JOINT_MASK: mask,
            K.REWARD: torch.ones(n, t, 1),
        },
        batch_size=[n, t],
    )
    return TensorDict({"next": nxt}, batch_size=[n, t])


def test_reward_formula_on_hand_values():
    """r = 1/2 [exp(-L_joint / tau) + exp(-L_general / tau)] with L the masked MSEs."""
    td = IdentificationReward(temperature=0.1)(_batch(0.1, 0.3))
    # L_joint = 0.1^2 = 0.01, L_general = 0.3^2 = 0.09.
    expected = 0.5 * (math.exp(-0.01 / 0.1) + math.exp(-0.09 / 0.1))
    torch.testing.assert_close(td["next", K.ID_REWARD], torch.full((2, 3, 1), expected))
    assert identification_reward(torch.tensor(0.0), torch.tensor(0.0)).item() == 1.0
    assert identification_reward(
        torch.tensor(0.02), torch.tensor(0.0), 0.2
    ).item() == pytest.approx(0.5 * (math.exp(-0.1) + 1.0))


def test_reward_rises_as_prediction_approaches_truth():
    """Smaller prediction errors give strictly larger rewards, up to 1 at the truth."""
    rewards = [
        IdentificationReward()(_batch(e, e))["next", K.ID_REWARD].mean().item()
        for e in (1.0, 0.5, 0.2, 0.1, 0.0)
    ]
    assert all(a < b for a, b in zip(rewards, rewards[1:], strict=False))
    assert rewards[-1] == pytest.approx(1.0)


def test_reward_shape_and_modes():
    """Shape (N, T, 1); "add" and "replace" write into ("next", "reward")."""
    r_sep = IdentificationReward()(_batch(0.1, 0.1, n=4, t=5))
    assert r_sep["next", K.ID_REWARD].shape == (4, 5, 1)
    torch.testing.assert_close(r_sep["next", K.REWARD], torch.ones(4, 5, 1))
    r_add = IdentificationReward(mode="add", coef=2.0)(_batch(0.1, 0.1))
    torch.testing.assert_close(r_add["next", K.REWARD], 1.0 + 2.0 * r_add["next", K.ID_REWARD])
    r_rep = IdentificationReward(mode="replace")(_batch(0.1, 0.1))
    torch.testing.assert_close(r_rep["next", K.REWARD], r_rep["next", K.ID_REWARD])
    with pytest.raises(ValueError):
        IdentificationReward(mode="sum")
    with pytest.raises(ValueError):
        IdentificationReward(temperature=0.0)


def test_reward_set_keys_and_root_fallback():
    """Keys are configurable; targets missing under "next" are read from the root."""
    td = _batch(0.1, 0.3)
    td.set(K.TRUE_GENERAL_DESCRIPTION, td.get("next").pop(K.TRUE_GENERAL_DESCRIPTION))
    td.rename_key_(_next(K.PRED_JOINT), ("est", "joint"))
    reward = IdentificationReward()
    reward.set_keys(pred_joint=("est", "joint"), reward_id="r_id")
    reward(td)
    expected = 0.5 * (math.exp(-0.1) + math.exp(-0.9))
    torch.testing.assert_close(td["r_id"], torch.full((2, 3, 1), expected))
    with pytest.raises(ValueError):
        reward.set_keys(rewards="x")


def test_reward_does_not_score_root_predictions_as_next_ones():
    """Predictions are not read from the root (the estimate after o_t, one step early, as a
    rollout of the identifier alone holds): a KeyError that says to give the identifier."""
    td = _batch(0.1, 0.3)
    td.set(K.PRED_JOINT, td.get("next").pop(K.PRED_JOINT))
    with pytest.raises(KeyError, match="one step early: give IdentificationReward the identifier"):
        IdentificationReward()(td)


def test_reward_scores_the_estimate_after_the_next_observation(env_factory, sizes):
    """On a rollout, r_id at t uses the prediction after o_{t+1}, exact at episode ends."""
    torch.manual_seed(0)
    identifier = make_identifier(**sizes["identifier"])
    actor = make_urma_actor(**sizes["actor"])
    env = env_factory(identifier.make_tensordict_primer(), episode_len=3)
    with torch.no_grad():
        rollout = env.rollout(7, TensorDictSequential(identifier, actor), break_when_any_done=False)
    IdentificationReward(identifier)(rollout)
    pred_next = rollout["next", *K.PRED_JOINT]
    assert not pred_next.requires_grad
    # Within an episode the estimate after o_{t+1} is the root estimate of step t + 1.
    cont = ~rollout["next", "done"].squeeze(-1)[:, :-1]
    torch.testing.assert_close(
        pred_next[:, :-1][cont], rollout[K.PRED_JOINT][:, 1:][cont], rtol=1e-5, atol=1e-6
    )
    # At episode ends it is the identifier continuing on the terminal observation.
    done = rollout["next", "done"].squeeze(-1)
    step = rollout[done].get("next").select(*identifier.in_keys, strict=False)
    with torch.no_grad():
        ref = identifier(step)[K.PRED_JOINT]
    torch.testing.assert_close(pred_next[done], ref)
    r = rollout["next", K.ID_REWARD]
    assert r.shape == (2, 7, 1) and ((r > 0) & (r <= 1)).all()


def test_reward_in_chunks_equals_one_call(env_factory, sizes):
    """Scoring the rollout in chunks of rows (max_batch) gives the one-call rewards, and the
    identifier does run in chunks: several calls of at most max_batch samples, covering the
    rollout's 5 x 4 samples once."""
    torch.manual_seed(0)
    identifier = make_identifier(**sizes["identifier"])
    actor = make_urma_actor(**sizes["actor"])
    env = env_factory(
        identifier.make_tensordict_primer(), episode_len=3, num_joints=(3, 5, 4, 2, 5)
    )
    with torch.no_grad():
        rollout = env.rollout(4, TensorDictSequential(identifier, actor), break_when_any_done=False)
    whole = IdentificationReward(identifier)(rollout.clone())
    calls: list[int] = []

    def spy(module: torch.nn.Module, args: tuple[TensorDict, ...]) -> None:
        calls.append(args[0].batch_size.numel())

    handle = identifier.register_forward_pre_hook(spy)
    try:
        chunked = IdentificationReward(identifier, max_batch=8)(rollout.clone())  # 2 rows per call
    finally:
        handle.remove()
    assert rollout.batch_size == (5, 4)
    assert len(calls) >= 2 and max(calls) <= 8 and sum(calls) == 5 * 4, calls
    for key in (("next", *K.PRED_JOINT), ("next", K.ID_REWARD)):
        torch.testing.assert_close(chunked[key], whole[key], rtol=1e-6, atol=1e-7)


def test_reward_writes_the_estimates_under_the_identifiers_keys(env_factory, sizes):
    """An identifier with its own prediction keys: r_id writes its estimates under ("next",
    those keys), where IdentificationLoss reads them too, and scores them as with the defaults."""
    torch.manual_seed(0)
    own = {"pred_joint": ("est", "joint"), "pred_general": ("est", "general")}
    plain = make_identifier(**sizes["identifier"])
    renamed = make_identifier(**sizes["identifier"], keys=own)
    renamed.load_state_dict(plain.state_dict())
    env = env_factory(plain.make_tensordict_primer(), episode_len=3)
    policy = TensorDictSequential(plain, make_urma_actor(**sizes["actor"]))
    with torch.no_grad():
        rollout = env.rollout(4, policy, break_when_any_done=False)
    reward = IdentificationReward(renamed)
    assert reward.tensor_keys.pred_joint == ("next", "est", "joint")
    assert IdentificationLoss(renamed).tensor_keys.pred_joint == ("est", "joint")
    a, b = IdentificationReward(plain)(rollout.clone()), reward(rollout.clone())
    assert ("next", *K.PRED_JOINT) not in b.keys(True)
    torch.testing.assert_close(b["next", "est", "joint"], a["next", *K.PRED_JOINT])
    torch.testing.assert_close(b["next", K.ID_REWARD], a["next", K.ID_REWARD])


def test_reward_without_the_identifiers_recurrent_state_is_a_clear_error(env_factory, sizes):
    """A rollout whose "next" lacks the identifier's recurrent state (a collector that never ran
    the identifier) raises, naming the key, instead of restarting the GRU from zeros; without
    the episode-start flag alone (no InitTracker) it scores as with the flag, which is never set
    under "next" (no step of a rollout starts an episode there): the GRU continues from the
    stored state."""
    torch.manual_seed(0)
    identifier = make_identifier(**sizes["identifier"])
    env = env_factory(identifier.make_tensordict_primer(), episode_len=3)
    policy = TensorDictSequential(identifier, make_urma_actor(**sizes["actor"]))
    with torch.no_grad():
        rollout = env.rollout(4, policy, break_when_any_done=False)
    hidden = list(identifier.make_tensordict_primer().primers.keys(True, True))
    assert hidden and set(hidden) <= set(identifier.in_keys)
    without_state = rollout.clone()
    without_state.get("next").exclude(*hidden, inplace=True)
    with pytest.raises(KeyError, match="lacks the identifier's inputs"):
        IdentificationReward(identifier)(without_state)
    assert not rollout["next", K.IS_INIT].any()
    full = IdentificationReward(identifier)(rollout.clone())
    without_flag = rollout.clone()
    without_flag.get("next").exclude(K.IS_INIT, inplace=True)
    scored = IdentificationReward(identifier)(without_flag)
    for key in (("next", *K.PRED_JOINT), ("next", *K.PRED_GENERAL), ("next", K.ID_REWARD)):
        torch.testing.assert_close(scored[key], full[key], rtol=0, atol=0)
