"""GPU checks of the trainer's CUDA graphs (on the device: ``pytest -m gpu``; skipped without CUDA):
the captured minibatch step against the eager one, the captured rollout policy against the eager
policy, and TorchRL's triton GRU backend against cuDNN."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from activeid.config import load_cfg
from activeid.training import ActiveIdTrainer, robot_minibatches, select_rows

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.warp,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]

CONFIG = Path(__file__).resolve().parents[2] / "recipes" / "configs" / "ppo_active_id.yaml"
SMALL = [
    "backend=warp",
    "device=cuda",
    "env.num_envs=8",
    "env.pool_size=16",
    "env.pool_refresh=4",
    "collector.rollout_steps=16",
    "loss.ppo_epochs=1",
    "loss.num_minibatches=2",
    "logger.backend=''",
    "logger.progress_bar=false",
    # The overlay's compile and env graph step are off: these tests compare update steps, and
    # compiling every trainer's networks would take minutes.
    "compile=false",
    "env.graph_step=false",
]


def _trainer(*extra: str) -> ActiveIdTrainer:
    return ActiveIdTrainer(load_cfg(CONFIG, [*SMALL, *extra]))


def _update_batch(trainer: ActiveIdTrainer):
    batch = trainer.collect(trainer.cfg.collector.rollout_steps)
    trainer.reward(batch)
    return trainer.update_batch(batch)


def _rows(batch, start: int, stop: int):
    """Minibatch rows as the update cuts them (time-repeated entries kept as views)."""
    return select_rows(batch, torch.arange(start, stop, device=batch.device))


@pytest.mark.parametrize("gru", ["scan", "triton"])
def test_graph_update_steps_match_eager_steps_and_read_the_lr(gru: str) -> None:
    """Six minibatch steps replayed from a CUDA graph (three warm-up, capture, replays) give the
    eager steps' losses and parameters; the replay reads the learning rate set after capture."""
    # The warp overlay turns the graphed update on: the reference must turn it off.
    eager = _trainer(f"identifier.recurrent_backend={gru}", "update_cudagraph=false")
    graph = _trainer(f"identifier.recurrent_backend={gru}", "update_cudagraph=true")
    assert eager._graph_step is None
    for a, b in zip(eager.params, graph.params, strict=True):
        assert torch.equal(a, b)  # same seed, same initial weights
    batch = _update_batch(eager)
    assert batch.get(("obs", "joint_description")).stride(1) == 0
    cuts = [(0, 4), (4, 8)] * 3
    loss_eager = torch.stack(
        [eager.minibatch_step(_rows(batch, *c))["loss_identification"] for c in cuts]
    )
    loss_graph = torch.stack(
        [graph.minibatch_step(_rows(batch, *c))["loss_identification"] for c in cuts]
    )
    assert graph._graph_step is not None, "the capture failed and the step fell back to eager"
    torch.testing.assert_close(loss_graph, loss_eager, rtol=1e-4, atol=1e-6)
    for a, b in zip(eager.params, graph.params, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    before = [p.detach().clone() for p in graph.params]
    graph._set_lr(0.0)
    graph.minibatch_step(_rows(batch, 0, 4))
    for p, q in zip(graph.params, before, strict=True):
        assert torch.equal(p, q)


@pytest.mark.parametrize("graphed", [False, True])
def test_update_without_a_critic_loss_steps_on_cuda(graphed: bool) -> None:
    """With loss.critic_coef=0 the critic has no gradients: its norm (0) is made on the GPU, so
    the eager step stacks it with the others and the graphed step captures (a CPU norm failed
    both)."""
    trainer = _trainer(f"update_cudagraph={str(graphed).lower()}", "loss.critic_coef=0")
    batch = _update_batch(trainer)
    critic = [p.detach().clone() for p in trainer.critic.parameters()]
    for cut in [(0, 4), (4, 8)] * 3:
        out = trainer.minibatch_step(_rows(batch, *cut))
    assert (trainer._graph_step is not None) == graphed, "the capture failed"
    assert float(out["grad_norm_critic"]) == 0.0 and float(out["grad_norm_actor"]) > 0
    for p, q in zip(trainer.critic.parameters(), critic, strict=True):
        assert torch.equal(p, q)


def test_graph_step_by_robot_groups_matches_the_padded_eager_step() -> None:
    """The captured step with loss.robot_groups (each robot's rows on its own joints, static
    slices in the graph) gives the padded eager step's losses and parameters (in full fp32: with
    TF32 the two layouts' products round differently; parameters whose gradients are near zero
    may still differ by Adam's rounding, see below)."""
    eager = _trainer("identifier.recurrent_backend=scan", "update_cudagraph=false", "tf32=false")
    graph = _trainer(
        "identifier.recurrent_backend=scan",
        "update_cudagraph=true",
        "loss.robot_groups=true",
        "tf32=false",
    )
    batch = _update_batch(eager)
    cuts = robot_minibatches(torch.arange(8, device=batch.device), eager.base_env.robot_rows, 2) * 3
    assert all(layout == cuts[0][1] for _, layout in cuts) and len(cuts[0][1]) == 4
    loss_eager = torch.stack(
        [eager.minibatch_step(select_rows(batch, i))["loss_identification"] for i, _ in cuts]
    )
    loss_graph = torch.stack(
        [graph.minibatch_step(select_rows(batch, i), lay)["loss_identification"] for i, lay in cuts]
    )
    assert graph._graph_step is not None, "the capture failed and the step fell back to eager"
    torch.testing.assert_close(loss_graph, loss_eager, rtol=1e-4, atol=1e-6)
    # The two layouts sum in different orders, and Adam divides each gradient by its running RMS:
    # a parameter whose gradient is near zero can move by up to ~lr per step on rounding alone.
    # So nearly every parameter must agree to 1e-5, and none by more than the steps' total lr (a
    # wrong grouping would move most of them, and the losses).
    pairs = zip(eager.params, graph.params, strict=True)
    diff = torch.cat([(q - p).abs().flatten() for p, q in pairs])
    assert (diff > 1e-5).float().mean() < 1e-3, f"{int((diff > 1e-5).sum())} of {diff.numel()}"
    assert diff.max() <= eager.cfg.optim.lr * len(cuts)


def test_graph_rollout_policy_matches_the_eager_policy() -> None:
    """cudagraph_policy: every replay of the captured rollout policy (identifier step + URMA actor)
    gives the eager policy's distribution and GRU state on the same input, and its sampled
    actions have the log-probabilities that distribution gives them."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    trainer = _trainer("cudagraph_policy=true")
    assert trainer.rollout_policy is not trainer.policy
    td = trainer.carry
    # As in the rollout, without autograd: an input that requires grad (the eager policy's GRU
    # state, carried into the next step) makes the graph module refuse it.
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        for _ in range(6):  # three eager warm-up calls, the capture, replays
            graphed = trainer._run_rollout_policy(td.clone())
            eager = trainer.policy(td.clone())
            for key in ("loc", "scale", ("next", "identifier", "hidden")):
                torch.testing.assert_close(graphed.get(key), eager.get(key), rtol=1e-5, atol=1e-6)
            dist = trainer.actor.get_dist(graphed)
            torch.testing.assert_close(
                dist.log_prob(graphed.get("action")),
                graphed.get("action_log_prob"),
                rtol=1e-5,
                atol=1e-5,
            )
            td = trainer.env.step_and_maybe_reset(eager)[1]
    assert trainer.rollout_policy is not trainer.policy, "the capture failed: eager fallback"


def test_auto_reset_rollout_makes_no_host_synchronization() -> None:
    """With the env resetting itself (env.auto_reset, graphed pool resets) and the scan GRU, the
    trainer's rollout (policy, identifier state, env step, resets, buffer writes) never waits for
    the GPU: torch's sync debug mode raises on any synchronizing call."""
    trainer = _trainer(
        "identifier.recurrent_backend=scan",
        "env.graph_resets=true",
        "env.auto_reset=true",
        "env.episode_length_s=0.1",  # 5-step episodes: resets inside the rollout
    )
    trainer.collect(8)  # warm-up: graph captures synchronize
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        batch = trainer.collect(8)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert batch.get(("next", "done")).any()


def test_triton_gru_backend_matches_cudnn_pad_backend() -> None:
    """The identification loss over rollout sequences (with resets inside them) is the same with
    TorchRL's triton GRU kernel as with cuDNN over the split-and-padded segments."""
    pad = _trainer("env.episode_length_s=0.1")  # 5-step episodes: resets inside every sequence
    triton = _trainer("env.episode_length_s=0.1", "identifier.recurrent_backend=triton")
    batch = _update_batch(pad)
    assert batch["is_init"][:, 1:].any()
    with torch.no_grad():
        loss_pad = pad.id_loss(batch)["loss_identification"]
        loss_triton = triton.id_loss(batch)["loss_identification"]
    torch.testing.assert_close(loss_triton, loss_pad, rtol=1e-3, atol=1e-6)
