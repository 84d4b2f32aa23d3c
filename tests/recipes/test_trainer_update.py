"""The trainer's reward, advantages and update against independent expectations: r_id added to
the env reward, GAE against a hand-written recursion, the minibatch schedule, the annealed
learning rate Adam steps with, the identification coefficient and the PPO settings."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase

from activeid import keys, training
from activeid.config import load_cfg
from activeid.training import ActiveIdTrainer

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "recipes" / "configs" / "ppo_active_id.yaml"
TINY = [
    "robots=[go2,t1]",
    "env.num_envs=4",
    "collector.rollout_steps=12",
    "collector.total_frames=192",
    "loss.ppo_epochs=3",
    "loss.num_minibatches=2",
]


@pytest.fixture
def make_trainer(small_networks: list[str]) -> Callable[..., ActiveIdTrainer]:
    """A CPU trainer of small networks, with ``key=value`` overrides."""

    def make(*overrides: str) -> ActiveIdTrainer:
        return ActiveIdTrainer(load_cfg(CONFIG, [*TINY, *small_networks, *overrides]))

    return make


def _scored_rollout(trainer: ActiveIdTrainer) -> tuple[TensorDictBase, torch.Tensor]:
    """A collected rollout after the trainer's reward, and the env's own reward before it."""
    batch = trainer.collect(trainer.cfg.collector.rollout_steps)
    env_reward = batch["next", keys.REWARD].clone()
    trainer.reward(batch)
    return batch, env_reward


def test_the_policy_reward_is_the_env_reward_plus_r_id(
    make_trainer: Callable[..., ActiveIdTrainer],
) -> None:
    """With an alive reward of 1 (an env reward that is not zero, so that replacing it by r_id
    shows), the policy's reward is the env's reward plus r_id, and r_id lies in (0, 1]."""
    trainer = make_trainer("env.alive_reward=1.0")
    batch, env_reward = _scored_rollout(trainer)
    assert (env_reward != 0).any()
    r_id = batch["next", keys.ID_REWARD]
    assert (r_id > 0).all() and (r_id <= 1).all()
    torch.testing.assert_close(batch["next", keys.REWARD], env_reward + r_id)


def test_advantages_follow_the_gae_recursion(make_trainer: Callable[..., ActiveIdTrainer]) -> None:
    """GAE with gamma 0.9 and lambda 0.5 (different, so that a swap shows): the critic's values of
    o_t and o_{t+1}, bootstrapped except at terminations, the trace cut at every episode end."""
    trainer = make_trainer("loss.gamma=0.9", "loss.lmbda=0.5", "env.episode_length_s=0.1")
    batch, _ = _scored_rollout(trainer)
    for key in (keys.TERMINATED, keys.DONE):  # one termination besides the truncations
        batch["next", key][0, 2] = True
    trainer.advantages(batch)
    with torch.no_grad():
        value = trainer.critic(batch.select(*trainer.critic.in_keys).clone())["state_value"]
        nxt = batch["next"].select(*trainer.critic.in_keys).clone()
        next_value = trainer.critic(nxt)["state_value"]
    reward = batch["next", keys.REWARD]
    terminated = batch["next", keys.TERMINATED].float()
    done = batch["next", keys.DONE].float()
    assert (done - terminated).any()  # episodes of 5 steps are truncated inside 12 steps
    expected = torch.zeros_like(reward)
    running = torch.zeros_like(reward[:, 0])
    for t in reversed(range(reward.shape[1])):
        delta = reward[:, t] + 0.9 * next_value[:, t] * (1 - terminated[:, t]) - value[:, t]
        running = delta + 0.9 * 0.5 * (1 - done[:, t]) * running
        expected[:, t] = running
    torch.testing.assert_close(batch["advantage"], expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(batch["value_target"], expected + value, rtol=1e-4, atol=1e-5)


def test_each_epoch_steps_through_a_fresh_permutation_in_equal_minibatches(
    make_trainer: Callable[..., ActiveIdTrainer], monkeypatch: pytest.MonkeyPatch
) -> None:
    """3 epochs x 2 minibatches of 4 of the 8 env sequences each, every env once per epoch, the
    epochs in different orders; the reported losses are the minibatches' mean."""
    trainer = make_trainer("env.num_envs=8", "collector.rollout_steps=4")
    batch, _ = _scored_rollout(trainer)
    batch["row"] = torch.arange(8)[:, None].expand(8, 4).clone()
    monkeypatch.setattr(trainer, "update_keys", lambda: ["row"])
    monkeypatch.setattr(trainer, "advantages", lambda batch: batch)
    seen = []

    def step(sub: TensorDictBase, layout: object = None) -> dict[str, torch.Tensor]:
        seen.append(sub["row"][:, 0].tolist())
        assert sub.batch_size == (4, 4)
        return {"loss": torch.tensor(float(len(seen)))}

    monkeypatch.setattr(trainer, "minibatch_step", step)
    losses = trainer.update(batch)
    assert len(seen) == 3 * 2
    epochs = [sorted(seen[2 * e] + seen[2 * e + 1]) for e in range(3)]
    assert epochs == [list(range(8))] * 3
    orders = {tuple(seen[2 * e] + seen[2 * e + 1]) for e in range(3)}
    assert len(orders) > 1
    assert losses["loss"] == pytest.approx(sum(range(1, 7)) / 6)


def test_adam_steps_with_the_annealed_learning_rate(
    make_trainer: Callable[..., ActiveIdTrainer], monkeypatch: pytest.MonkeyPatch
) -> None:
    """lr 1e-3 annealed linearly over 4 iterations: Adam steps with 1e-3, then 7.5e-4, and the
    logged lr is the one it stepped with."""
    trainer = make_trainer("optim.lr=0.001", "optim.anneal_lr=true", "loss.ppo_epochs=1")
    assert trainer.total_iterations == 4
    stepped: list[float] = []
    step = trainer.optimizer.step

    def recording_step(*args: object, **kwargs: object) -> object:
        stepped.append(float(trainer.optimizer.param_groups[0]["lr"]))
        return step(*args, **kwargs)

    monkeypatch.setattr(trainer.optimizer, "step", recording_step)
    logged = [trainer.iteration_step()["lr"] for _ in range(2)]
    assert stepped == pytest.approx([1e-3, 1e-3, 7.5e-4, 7.5e-4])
    assert logged == pytest.approx([1e-3, 7.5e-4])


@pytest.mark.parametrize("coef", [0.0, 1.0])
def test_identification_coef_scales_the_identifiers_step(
    make_trainer: Callable[..., ActiveIdTrainer], coef: float
) -> None:
    """With the coefficient 0 the identifier's weights do not move in an update; with 1 they do.
    The actor moves either way."""
    trainer = make_trainer(f"loss.identification_coef={coef}", "loss.ppo_epochs=1")
    before_id = [p.detach().clone() for p in trainer.identifier.parameters()]
    before_actor = [p.detach().clone() for p in trainer.actor.parameters()]
    trainer.iteration_step()

    def moved(before: list[torch.Tensor], module: torch.nn.Module) -> bool:
        after = list(module.parameters())
        return any(not torch.equal(a, p) for a, p in zip(before, after, strict=True))

    moved_id, moved_actor = moved(before_id, trainer.identifier), moved(before_actor, trainer.actor)
    assert moved_id == (coef > 0) and moved_actor


def test_identification_coef_scales_the_identifiers_gradient(
    make_trainer: Callable[..., ActiveIdTrainer],
) -> None:
    """The identifier's gradient is the coefficient times that of its loss: in one update of one
    minibatch (no clipping: max_grad_norm 1e9) the logged identifier gradient norm at 0.5 is
    half that at 1, on the same rollout, while the actor's is the same."""
    single = ("loss.ppo_epochs=1", "loss.num_minibatches=1", "optim.max_grad_norm=1e9")
    metrics = {
        coef: make_trainer(f"loss.identification_coef={coef}", *single).iteration_step()
        for coef in (0.5, 1.0)
    }
    half, full = metrics[0.5], metrics[1.0]
    assert full["grad_norm_identifier"] > 0
    assert half["grad_norm_identifier"] == pytest.approx(
        0.5 * full["grad_norm_identifier"], rel=1e-4
    )
    assert half["grad_norm_actor"] == pytest.approx(full["grad_norm_actor"], rel=1e-4)


def test_ppo_settings_reach_the_loss(make_trainer: Callable[..., ActiveIdTrainer]) -> None:
    """The clip range, advantage normalization and the entropy and critic coefficients of the
    config (none at its default) are the PPO loss module's; the entropy bonus is on only for a
    positive entropy coefficient (the default is 0)."""
    trainer = make_trainer(
        "loss.clip_epsilon=0.3",
        "loss.normalize_advantage=false",
        "loss.entropy_coef=0.02",
        "loss.critic_coef=0.7",
    )
    loss = trainer.ppo_loss
    assert float(loss.clip_epsilon) == pytest.approx(0.3)
    assert loss.normalize_advantage is False
    assert float(loss.entropy_coeff) == pytest.approx(0.02)
    assert float(loss.critic_coeff) == pytest.approx(0.7)
    assert loss.entropy_bonus is True
    default = make_trainer().ppo_loss
    assert default.normalize_advantage is True and default.entropy_bonus is False
    assert float(default.critic_coeff) == pytest.approx(1.0)


def test_a_zero_critic_coefficient_leaves_the_critic_alone(
    make_trainer: Callable[..., ActiveIdTrainer],
) -> None:
    """With ``loss.critic_coef=0`` the value loss reaches no parameter: the update steps the
    actor and the identifier, leaves the critic's weights as they were, and logs a critic
    gradient norm of 0 on the trainer's device, stacked with the others. (On the CPU the norm
    ``clip_grad_norm_`` gives a group without gradients is on the trainer's device anyway: the
    device fault this guards against, a CPU zero stacked with CUDA norms, is the gpu-marked
    ``test_update_without_a_critic_loss_steps_on_cuda``'s.)"""
    trainer = make_trainer("loss.critic_coef=0")
    batch, _ = _scored_rollout(trainer)
    critic = [p.detach().clone() for p in trainer.critic.parameters()]
    actor = [p.detach().clone() for p in trainer.actor.parameters()]
    out = trainer.minibatch_step(training.select_rows(trainer.update_batch(batch), torch.arange(2)))
    assert float(out["grad_norm_critic"]) == 0.0
    assert out["grad_norm_critic"].device == out["grad_norm_actor"].device == trainer.device
    assert float(out["grad_norm_actor"]) > 0 and float(out["grad_norm_identifier"]) > 0
    for p, q in zip(trainer.critic.parameters(), critic, strict=True):
        assert torch.equal(p, q)
    moved = [not torch.equal(p, q) for p, q in zip(trainer.actor.parameters(), actor, strict=True)]
    assert any(moved)
    norms = torch.stack([out[f"grad_norm_{n}"] for n in ("identifier", "actor", "critic")])
    torch.testing.assert_close(out["grad_norm"], torch.linalg.vector_norm(norms))


def test_steps_per_s_counts_the_whole_iteration(
    make_trainer: Callable[..., ActiveIdTrainer], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The logged ``steps_per_s`` divides the iteration's frames by all of its time: the work
    between collection and the update (r_id, the per-robot errors) counts too. The trainer's
    clock is one that only the errors' pass moves (by 100 s)."""
    trainer = make_trainer()
    clock = [0.0]
    monkeypatch.setattr(training.time, "perf_counter", lambda: clock[0])
    errors = trainer.robot_errors

    def slow_errors(batch: TensorDictBase) -> dict[str, float]:
        clock[0] += 100.0
        return errors(batch)

    monkeypatch.setattr(trainer, "robot_errors", slow_errors)
    metrics = trainer.iteration_step()
    assert metrics["steps_per_s"] == pytest.approx(trainer.frames_per_iteration / 100.0)


def test_nonfinite_actions_are_counted_and_warned_of_once(
    make_trainer: Callable[..., ActiveIdTrainer],
) -> None:
    """A policy whose output went non-finite does not stop the run (the env zeroes its actions),
    but the iteration's metrics count the non-finite action entries and the first such iteration
    warns; a healthy policy counts none."""
    trainer = make_trainer("loss.ppo_epochs=1")
    assert trainer.iteration_step()["nonfinite_actions"] == 0
    assert trainer.nonfinite_networks() == []
    with torch.no_grad():
        for p in trainer.actor.parameters():
            p.fill_(float("nan"))
    assert trainer.nonfinite_networks() == ["actor"]
    with pytest.warns(UserWarning, match="non-finite action entries"):
        first = trainer.iteration_step()
    n, t = trainer.cfg.env.num_envs, trainer.cfg.collector.rollout_steps
    assert first["nonfinite_actions"] > 0 and first["nonfinite_actions"] <= n * t * 29
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # shown once: a second warning would raise here
        assert trainer.iteration_step()["nonfinite_actions"] > 0


def test_collect_reports_each_step_to_its_progress_callback(
    make_trainer: Callable[..., ActiveIdTrainer],
) -> None:
    """``collect(steps, progress)`` calls ``progress(1)`` once per step (a tqdm bar's update:
    evaluate.py's bar over a 1000-step episode), and the rollout is the same without it."""
    calls: list[int] = []
    with_bar = make_trainer().collect(5, progress=calls.append)
    assert calls == [1] * 5
    without = make_trainer().collect(5)
    torch.testing.assert_close(with_bar[keys.ACTION], without[keys.ACTION])
