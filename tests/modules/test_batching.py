"""Networks run block by block on each block's own joints (joint_groups) compute what they
compute on the padded batch, values and gradients."""

from __future__ import annotations

import pytest
import torch
from torchrl.modules import set_recurrent_mode

from activeid import keys as K
from activeid.modules.batching import joint_groups, run_joint_groups
from activeid.modules.identifier import IdentificationNet
from activeid.modules.urma import URMA, URMACritic

#: Rows sorted by robot: two of a 3-joint robot, three of a 5-joint one (padded to 5).
NUM_JOINTS = (3, 3, 5, 5, 5)
LAYOUT = ((2, 3), (3, 5))


def _outputs_and_grads(net, call, layout):
    with joint_groups(layout):
        outputs = call()
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    loss = sum((o * torch.linspace(0.5, 1.5, o.numel()).view_as(o)).sum() for o in outputs)
    params = [p for p in net.parameters() if p.requires_grad]
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return [o.detach() for o in outputs], grads


def _assert_same(net, call) -> None:
    out, grads = _outputs_and_grads(net, call, None)
    out_g, grads_g = _outputs_and_grads(net, call, LAYOUT)
    for a, b in zip(out, out_g, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12)
    used = [(a, b) for a, b in zip(grads, grads_g, strict=True) if a is not None]
    assert used
    for a, b in used:
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-12)


@pytest.fixture
def sequences(obs_factory, repeated_obs):
    """(5, 4) float64 sequences whose descriptions and mask repeat over time (stride 0)."""
    obs = repeated_obs(obs_factory(NUM_JOINTS, 5, time=4))
    return obs.apply(lambda v: v.double() if v.is_floating_point() else v)


def _inputs(obs):
    return [
        obs[k]
        for k in (
            K.NOMINAL_JOINT_DESCRIPTION,
            K.JOINT_STATE,
            K.JOINT_MASK,
            K.GENERAL_STATE,
            K.NOMINAL_GENERAL_DESCRIPTION,
        )
    ]


def test_urma_actor_by_joint_groups_equals_padded(sequences, sizes) -> None:
    net = URMA(**sizes["actor"]).double()
    _assert_same(net, lambda: net(*_inputs(sequences)))


def test_privileged_critic_by_joint_groups_equals_padded(sequences, sizes) -> None:
    net = URMACritic(**sizes["critic"], privileged=True).double()
    true = (sequences[K.TRUE_JOINT_DESCRIPTION], sequences[K.TRUE_GENERAL_DESCRIPTION])
    _assert_same(net, lambda: net(*_inputs(sequences), *true))


def test_identifier_over_sequences_by_joint_groups_equals_padded(sequences, sizes) -> None:
    """The identifier's encoder and heads each run by groups; the GRU between them sees whole
    sequences."""
    net = IdentificationNet(**sizes["identifier"], recurrent_backend="scan").double()
    td = sequences.copy()
    td.set(
        K.IDENTIFIER_HIDDEN,
        torch.zeros(5, 4, 1, sizes["identifier"]["hidden_size"], dtype=torch.double),
    )

    def call():
        with set_recurrent_mode(True):
            out = net(td.copy())
        return out[K.PRED_JOINT], out[K.PRED_GENERAL]

    _assert_same(net, call)


def test_a_layout_that_does_not_fit_the_call_is_ignored(sequences) -> None:
    """Another number of rows (e.g. a rollout step of all envs) or one block: the plain call."""
    mask = sequences[K.JOINT_MASK]
    args = _inputs(sequences)
    with joint_groups(((2, 3), (2, 5))):
        assert run_joint_groups(lambda *a: a[0], mask, args, (0, 1, 2), (0.0,)) is None
    with joint_groups(((5, 5),)):
        assert run_joint_groups(lambda *a: a[0], mask, args, (0, 1, 2), (0.0,)) is None
    with joint_groups(((2, 5), (3, 5))):  # every block uses every joint slot: nothing to trim
        assert run_joint_groups(lambda *a: a[0], mask, args, (0, 1, 2), (0.0,)) is None


def test_blocks_see_their_own_joints_and_outputs_are_padded(sequences) -> None:
    mask = sequences[K.JOINT_MASK]
    seen = []

    def fn(desc, joint_mask):
        seen.append((desc.shape[0], desc.shape[2], bool(joint_mask.all())))
        return torch.ones(desc.shape[:3], dtype=desc.dtype)

    with joint_groups(LAYOUT):
        out = run_joint_groups(
            fn, mask, (sequences[K.NOMINAL_JOINT_DESCRIPTION], mask), (0, 1), (7.0,)
        )
    assert seen == [(2, 3, True), (3, 5, True)]
    assert out.shape == mask.shape
    assert torch.equal(out[:2, :, 3:], torch.full((2, 4, 2), 7.0, dtype=out.dtype))
    assert torch.equal(out[:2, :, :3], torch.ones(2, 4, 3, dtype=out.dtype))


def test_apply_in_chunks_keeps_the_out_keys_of_one_call() -> None:
    """In chunks of rows, the module's output over all rows equals one call's; with ``out_keys``
    only those entries come back (not the inputs a module writes beside them)."""
    from tensordict import TensorDict

    from activeid.modules.batching import apply_in_chunks

    calls: list[int] = []

    def module(td):
        calls.append(td.batch_size.numel())
        td.set("y", td.get("x").cumsum(1) * 2.0)
        return td

    x = torch.randn(5, 3, 2)
    const = torch.randn(5, 1, 4).expand(5, 3, 4)  # stored once over time
    td = TensorDict({"x": x, "c": const}, batch_size=[5, 3])
    whole = module(td.clone())
    # Samples per call: rows of 3 time steps, as many whole rows as max_batch holds.
    for max_batch, sizes in ((3, [3] * 5), (6, [6, 6, 3]), (100, [15])):
        calls.clear()
        out = apply_in_chunks(module, td.clone(), max_batch, out_keys=["y"])
        assert calls == sizes, max_batch
        assert set(out.keys()) == {"y"} and out.batch_size == td.batch_size
        assert torch.equal(out.get("y"), whole.get("y"))
    full = apply_in_chunks(module, td.clone(), 3)
    assert set(full.keys()) == {"x", "c", "y"} and torch.equal(full.get("c"), const)
