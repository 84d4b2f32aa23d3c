"""The training recipe and evaluation: smoke run, exact resume, configuration errors, and the
trainer's rollout buffer."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from activeid import keys
from activeid.checkpoint import load_checkpoint, save_checkpoint
from activeid.config import ConfigError, load_cfg
from activeid.training import (
    ActiveIdTrainer,
    join_repeated,
    physical_targets,
    restores_rank_state,
    robot_minibatches,
    rollout_field_errors,
    select_rows,
    split_repeated,
)

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "ppo_active_id.py"
EVALUATE = ROOT / "recipes" / "evaluate.py"
CONFIG = ROOT / "recipes" / "configs" / "ppo_active_id.yaml"
TINY = [
    "robots=[go2,t1]",
    "env.num_envs=2",
    "collector.rollout_steps=16",
    "collector.total_frames=64",
    "loss.ppo_epochs=1",
    "loss.num_minibatches=2",
    "policy.num_slots=8",
    "policy.core_hidden=[32]",
    "policy.decoder_hidden=16",
    "identifier.num_slots=8",
    "identifier.encoder_hidden=32",
    "identifier.gru_hidden=32",
    "identifier.decoder_hidden=16",
    "logger.progress_bar=false",
    "checkpoint.every=1",
]


def _run(script: Path, args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(script), *args], capture_output=True, text=True, cwd=ROOT, timeout=600
    )


def test_recipe_smoke_train_resume_evaluate(tmp_path: Path) -> None:
    """The recipe trains on CPU, checkpoints, resumes from it, and evaluate.py writes its report."""
    args = [*TINY, f"logger.log_dir={tmp_path}", "logger.exp_name=smoke"]
    first = _run(RECIPE, [*args, "collector.run_iterations=1"])
    assert first.returncode == 0, first.stderr[-2000:]
    ckpt = tmp_path / "smoke" / "checkpoint.pt"
    assert ckpt.is_file() and (tmp_path / "smoke" / "config.yaml").is_file()
    assert load_checkpoint(ckpt)["iteration"] == 1
    second = _run(RECIPE, [*args, f"resume={ckpt}"])
    assert second.returncode == 0, second.stderr[-2000:]
    assert "resumed from" in second.stdout
    assert load_checkpoint(ckpt)["iteration"] == 2
    assert any((tmp_path / "smoke" / "scalars").glob("mse_joint*.csv"))
    # TorchRL's CSVLogger makes texts/ and videos/; the recipe logs neither and drops them.
    assert not any((tmp_path / "smoke" / name).exists() for name in ("texts", "videos"))
    out = tmp_path / "eval"
    ev = _run(
        EVALUATE,
        [
            f"checkpoint={ckpt}",
            f"out={out}",
            "env.episode_length_s=0.2",
            "eval.num_embodiments=1",
            "eval.baseline_iterations=1",
        ],
    )
    assert ev.returncode == 0, ev.stderr[-2000:]
    for name in (
        "table.txt",
        "final_errors.csv",
        "errors_over_time.csv",
        "identification_errors.png",
    ):
        assert (out / name).stat().st_size > 0, name
    table = (out / "table.txt").read_text()
    assert "rotor_inertia" in table and "total_mass" in table and "sine" in table


SHORT_EPISODES = "env.episode_length_s=0.2"  # 10 steps: resets inside every 16-step rollout


@pytest.mark.parametrize(
    "env_args", [[], [SHORT_EPISODES], [SHORT_EPISODES, "env.auto_reset=true"]]
)
def test_resume_is_exact(tmp_path: Path, env_args: list[str]) -> None:
    """N iterations straight equal N/2, checkpoint, resume into a new trainer, N/2 (bit for bit);
    also with episodes ending inside the rollouts (the resumed models must hold every constant
    the resets derived), by TorchRL's resets or the env's own."""
    cfg = load_cfg(CONFIG, [*TINY, "collector.total_frames=128", *env_args])
    straight = ActiveIdTrainer(cfg)
    for _ in range(4):
        straight.iteration_step()
    first = ActiveIdTrainer(cfg)
    for _ in range(2):
        first.iteration_step()
    save_checkpoint(tmp_path / "ckpt.pt", first.state_dict())
    del first
    torch.manual_seed(1234)  # a resumed process starts from some other global RNG state
    resumed = ActiveIdTrainer(cfg)
    resumed.load_state_dict(load_checkpoint(tmp_path / "ckpt.pt"))
    for _ in range(2):
        resumed.iteration_step()
    assert resumed.iteration == straight.iteration == 4
    for a, b in zip(straight.params, resumed.params, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("nope=1", "nope"),
        ("backend=bullet", "backend"),
        ("robots=[spot]", "unknown robot"),
        ("env.num_envs=abc", "num_envs"),
    ],
)
def test_recipe_config_errors_exit_nonzero_with_one_line(arg: str, message: str) -> None:
    """An unknown key, a bad backend, a bad robot or a wrong type: exit 2 with a one-line
    message."""
    res = _run(RECIPE, [arg])
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], res.stderr


def test_load_cfg_merges_backend_overlay_and_cli() -> None:
    """backend=warp merges the paper-scale overlay (device cuda); CLI items override both."""
    cfg = load_cfg(CONFIG, ["backend=warp", "loss.clip_epsilon=0.2", "device=cpu"])
    assert (
        cfg.env.num_envs == 4096
        and cfg.collector.rollout_steps == 128
        and cfg.loss.num_minibatches == 16
        and cfg.env.pool_size == 4096
        and cfg.env.auto_reset
        and cfg.env.graph_step
        and cfg.compile
    )
    assert cfg.loss.clip_epsilon == 0.2 and cfg.device == "cpu"
    cpu = load_cfg(CONFIG, [])
    assert cpu.backend == "mujoco" and not cpu.compile and not cpu.env.graph_step
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            load_cfg(CONFIG, ["backend=warp"])  # the overlay asks for cuda
    with pytest.raises(ConfigError):
        load_cfg(CONFIG, ["randomization.size_scale=[1.2,0.8]"])


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["identifier.recurrent_backend=lstm"], "recurrent_backend"),
        (["update_cudagraph=true"], "update_cudagraph=true needs"),
    ],
)
def test_update_settings_are_validated(items: list[str], message: str) -> None:
    """An unknown GRU backend, or a CUDA-graph update over the pad backend (whose segment shapes
    come from the host), is a configuration error."""
    with pytest.raises(ConfigError, match=message):
        load_cfg(CONFIG, items)
    load_cfg(CONFIG, ["update_cudagraph=true", "identifier.recurrent_backend=scan"])


def test_learning_rate_and_adam_flags_keep_the_resuming_runs_form() -> None:
    """A captured update (update_cudagraph) reads the learning rate from a tensor that must stay
    the same object, and needs a capturable Adam; an eager run keeps a float. Loading either kind
    of checkpoint keeps the resuming run's form (lr tensor, capturable and fused flags: Adam's
    load_state_dict would take the checkpoint's) and takes the checkpoint's value, and annealing
    writes into the tensor."""
    cfg = load_cfg(CONFIG, [*TINY, "logger.backend=''"])
    graph_like, eager = ActiveIdTrainer(cfg), ActiveIdTrainer(cfg)
    lr_tensor = torch.tensor(1e-3)
    for group in graph_like.optimizer.param_groups:  # what the CUDA constructor sets up
        group.update(lr=lr_tensor, capturable=True, fused=True)
    for param in eager.params:
        param.grad = torch.zeros_like(param)
    eager.optimizer.step()  # Adam's per-parameter state, step counts included
    eager._set_lr(2e-4)
    graph_like.load_state_dict(eager.state_dict())
    assert all(g["lr"] is lr_tensor for g in graph_like.optimizer.param_groups)
    assert all(g["capturable"] and g["fused"] for g in graph_like.optimizer.param_groups)
    steps = [graph_like.optimizer.state[p]["step"] for p in graph_like.params]
    assert all(s.dtype == torch.float32 and float(s) == 1.0 for s in steps)
    assert float(lr_tensor) == pytest.approx(2e-4)
    graph_like._set_lr(5e-5)
    assert graph_like.optimizer.param_groups[0]["lr"] is lr_tensor
    assert float(lr_tensor) == pytest.approx(5e-5)
    eager.load_state_dict(graph_like.state_dict())
    lr = eager.optimizer.param_groups[0]["lr"]
    assert isinstance(lr, float) and lr == pytest.approx(5e-5)
    assert not any(g["capturable"] or g["fused"] for g in eager.optimizer.param_groups)


def test_failed_update_capture_falls_back_to_the_eager_step() -> None:
    """If the CUDA-graph update step cannot be captured, the step warns once and runs eagerly:
    same losses and parameters as a run that never tried."""
    cfg = load_cfg(CONFIG, [*TINY, "logger.backend=''"])
    tried, plain = ActiveIdTrainer(cfg), ActiveIdTrainer(cfg)

    def failing_capture(sub):
        raise RuntimeError("operation not permitted when stream is capturing")

    tried._graph_step = failing_capture
    batch = plain.collect(cfg.collector.rollout_steps)
    plain.reward(batch)
    batch = plain.update_batch(batch)
    with pytest.warns(UserWarning, match="running it eagerly"):
        first = tried.minibatch_step(batch.clone())
    assert tried._graph_step is None
    second = tried.minibatch_step(batch.clone())
    for out in (first, second):
        ref = plain.minibatch_step(batch.clone())
        assert torch.equal(out["loss_identification"], ref["loss_identification"])
    for a, b in zip(tried.params, plain.params, strict=True):
        assert torch.equal(a, b)


def test_graphed_update_runs_a_minibatch_of_another_shape_eagerly() -> None:
    """The CUDA-graph update step holds the shape of the first minibatch it ran; an uneven last
    minibatch (env.num_envs not a multiple of loss.num_minibatches) runs eagerly and leaves the
    graph in use for the next even one."""
    cfg = load_cfg(CONFIG, [*TINY, "env.num_envs=3", "logger.backend=''"])
    trainer = ActiveIdTrainer(cfg)
    replayed = []

    def graph_step(packed):
        replayed.append(packed.batch_size)
        return TensorDict({"loss_identification": torch.zeros(())}, batch_size=[])

    trainer._graph_step = graph_step
    batch = trainer.collect(cfg.collector.rollout_steps)
    trainer.reward(batch)
    batch = trainer.update_batch(batch)
    [(two, _), (one, _)] = trainer.minibatch_indices(torch.arange(3), 2)
    assert (len(two), len(one)) == (2, 1)
    trainer.minibatch_step(select_rows(batch, two))
    eager = trainer.minibatch_step(select_rows(batch, one))
    trainer.minibatch_step(select_rows(batch, two))
    assert replayed == [torch.Size([2])] * 2  # the packed minibatch: (rows,)
    assert trainer._graph_step is graph_step and "loss_objective" in eager


def test_portable_checkpoint_resumes_networks_with_fresh_envs(tmp_path: Path) -> None:
    """A portable checkpoint (no env state) restores networks, optimizer and counters and then
    continues with fresh envs; it is much smaller than the full checkpoint."""
    cfg = load_cfg(CONFIG, [*TINY, "collector.total_frames=128"])
    trainer = ActiveIdTrainer(cfg)
    trainer.iteration_step()
    save_checkpoint(tmp_path / "full.pt", trainer.state_dict())
    save_checkpoint(tmp_path / "weights.pt", trainer.state_dict(env_state=False))
    assert (tmp_path / "weights.pt").stat().st_size < (tmp_path / "full.pt").stat().st_size
    resumed = ActiveIdTrainer(cfg)
    fresh_targets = resumed.carry.get(keys.TRUE_JOINT_DESCRIPTION).clone()
    resumed.load_state_dict(load_checkpoint(tmp_path / "weights.pt"))
    assert resumed.iteration == 1 and resumed.frames == trainer.frames
    # The fresh envs are seeded from seed + iteration: not the first iteration's embodiments again.
    assert not torch.equal(resumed.carry.get(keys.TRUE_JOINT_DESCRIPTION), fresh_targets)
    for a, b in zip(trainer.params, resumed.params, strict=True):
        assert torch.equal(a, b)
    saved = trainer.optimizer.state_dict()["state"]
    assert saved  # Adam's moments and step counts, per parameter: equal to the bit
    torch.testing.assert_close(resumed.optimizer.state_dict()["state"], saved, rtol=0, atol=0)
    resumed.iteration_step()
    assert resumed.iteration == 2


def test_restores_rank_state_needs_the_same_processes_device_kind_and_backend() -> None:
    """A checkpoint's env state and RNG streams are restored only on as many processes, on the
    same kind of device and with the same backend as wrote them (a CUDA generator's state does
    not fit a CPU generator, nor a CPU MuJoCo snapshot a MuJoCo-Warp one); any index of a CUDA
    device will do."""
    state = {"world_size": 1, "ranks": [{}], "config": {"device": "cuda:0", "backend": "warp"}}
    assert restores_rank_state(state, 1, "cuda", "warp")
    assert restores_rank_state(state, 1, torch.device("cuda", 1), "warp")
    assert restores_rank_state(state, 1)  # device and backend not compared
    assert not restores_rank_state(state, 1, "cpu", "warp")
    assert not restores_rank_state(state, 1, "cuda", "mujoco")
    assert not restores_rank_state(state, 2, "cuda", "warp")
    assert not restores_rank_state({**state, "ranks": []}, 1, "cuda", "warp")


def test_checkpoint_from_another_device_kind_resumes_with_fresh_envs(tmp_path: Path) -> None:
    """A checkpoint written on CUDA (its saved device, and the env's generator state that a CUDA
    generator has) resumed on the CPU restores the networks and counters and starts the envs
    and RNG streams fresh, with a warning that says why, instead of failing on the generator
    state; the run then goes on."""
    cfg = load_cfg(CONFIG, [*TINY, "collector.total_frames=128"])
    trainer = ActiveIdTrainer(cfg)
    trainer.iteration_step()
    state = trainer.state_dict()
    state["config"]["device"] = "cuda"
    state["ranks"][0]["env"]["device_rng"] = torch.zeros(16, dtype=torch.uint8)  # a CUDA state's
    save_checkpoint(tmp_path / "cuda.pt", state)
    resumed = ActiveIdTrainer(cfg)
    with pytest.warns(UserWarning, match=r"on cuda \(mujoco\), resumed on 1 on cpu \(mujoco\)"):
        resumed.load_state_dict(load_checkpoint(tmp_path / "cuda.pt"))
    assert resumed.iteration == 1 and resumed.frames == trainer.frames
    for a, b in zip(trainer.params, resumed.params, strict=True):
        assert torch.equal(a, b)
    resumed.iteration_step()
    assert resumed.iteration == 2


def test_recipe_sigterm_writes_checkpoint_and_exits_with_the_signals_status(tmp_path: Path) -> None:
    """SIGTERM mid-run: the recipe finishes its iteration, writes a checkpoint and exits with
    128 + SIGTERM (143), as a process the signal ended, saying how to continue."""
    import signal
    import time

    args = [
        *TINY,
        "collector.total_frames=100000",
        f"logger.log_dir={tmp_path}",
        "logger.exp_name=sig",
        "checkpoint.every=1000",
    ]
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *args],
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    scalars = tmp_path / "sig" / "scalars"
    deadline = time.time() + 300
    while not any(scalars.glob("mse_joint*.csv")) and time.time() < deadline:  # one iteration done
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "SIGTERM" in out and "continue with resume=" in out
    state = load_checkpoint(tmp_path / "sig" / "checkpoint.pt")
    assert 1 <= state["iteration"] < state["config"]["collector"]["total_frames"] // 32


def test_collect_equals_stacked_steps_and_shares_constants():
    """The trainer writes steps into one buffer: the same data as stacking the steps, with the
    env's constant entries stored once (stride 0 over time), also across partial resets."""
    short = ["env.num_envs=4", "env.pool_size=8", "env.episode_length_s=0.2"]  # ends at 10 steps
    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, *short, "logger.backend=''"]))
    trainer.base_env.step_count[0] = 7  # env 0 ends alone at steps 3 and 13: partial resets
    env_state, carry = trainer.base_env.get_state(), trainer.carry.clone()
    torch.manual_seed(1)
    batch = trainer.collect(24)

    trainer.base_env.set_state(env_state)
    td = carry
    torch.manual_seed(1)
    steps = []
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        for _ in range(24):
            step, td = trainer.env.step_and_maybe_reset(trainer.policy(td))
            steps.append(step)
    stacked = torch.stack(steps, dim=1)
    left_out = [*trainer.rollout_exclude, *(("next", *k) for k in trainer.rollout_exclude)]
    reference = stacked.exclude(*left_out)
    assert all(k in stacked.keys(True, True) for k in left_out)

    assert batch.batch_size == reference.batch_size == torch.Size([4, 24])
    assert set(batch.keys(True, True)) == set(reference.keys(True, True))
    hidden = keys.IDENTIFIER_HIDDEN
    for key in reference.keys(True, True):
        if key != hidden:
            assert torch.equal(batch.get(key), reference.get(key)), key
    done = reference.get(("next", keys.DONE)).squeeze(-1)
    assert done[0, 2] and not done[1:, 2].any()  # the rollout crossed a partial reset
    # The GRU state is stored once: the root of step t + 1 is the "next" of step t, also where an
    # episode starts (there TorchRL's root holds zeros, which the identifier uses in their place).
    root, nxt = batch.get(hidden), batch.get(("next", *hidden))
    assert root.untyped_storage().data_ptr() == nxt.untyped_storage().data_ptr()
    assert torch.equal(root[:, 1:], nxt[:, :-1])
    is_init = reference.get(keys.IS_INIT).squeeze(-1)
    assert is_init[0, 3] and is_init[0, 13] and is_init[1:, 10].all()
    assert torch.equal(root[~is_init], reference.get(hidden)[~is_init])
    assert not reference.get(hidden)[0, 3].any() and root[0, 3].any()
    with torch.no_grad():
        losses = [trainer.id_loss(b.clone()) for b in (batch, reference)]
    for key in losses[1].keys():
        assert torch.equal(losses[0].get(key), losses[1].get(key)), key
    for key in (keys.JOINT_MASK, keys.NOMINAL_JOINT_DESCRIPTION, ("next", *keys.JOINT_MASK)):
        assert batch.get(key).stride(1) == 0, key
    assert batch.get(keys.JOINT_STATE).stride(1) != 0
    # Targets and ground truth are stored once per step: "next" holds the root's tensors.
    mirrored = (
        keys.TRUE_JOINT_DESCRIPTION,
        keys.TRUE_GENERAL_DESCRIPTION,
        (keys.GROUND_TRUTH, "com"),
    )
    for key in mirrored:
        assert batch.get(("next", *key)) is batch.get(key), key
    # The physical targets left out come back from the normalized ones.
    joint, general = physical_targets(batch.get("next"))
    true_joint = stacked.get(("next", *keys.TRUE_JOINT_PHYSICAL))
    torch.testing.assert_close(joint, true_joint, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(
        general, stacked.get(("next", *keys.TRUE_GENERAL_PHYSICAL)), rtol=1e-5, atol=1e-7
    )


def test_auto_reset_env_gives_the_rollout_and_rewards_of_torchrl_resets():
    """With ``env.auto_reset`` (the env resets itself, TorchRL's native auto-reset) the trainer
    collects the same rollout, and r_id the same rewards: the GRU state and terminal observations
    of done rows are put back where TorchRL's native auto-reset leaves NaN."""
    short = ["env.num_envs=4", "env.episode_length_s=0.2", "env.init_joint_noise=0.05"]
    batches = []
    for auto_reset in ("false", "true"):
        args = [*TINY, *short, f"env.auto_reset={auto_reset}", "logger.backend=''"]
        trainer = ActiveIdTrainer(load_cfg(CONFIG, args))
        trainer.base_env.step_count[0] = 7  # env 0 ends alone at steps 3 and 13
        torch.manual_seed(1)
        batch = trainer.collect(24)
        trainer.reward(batch)
        batches.append(batch)
    plain, auto = batches
    done = plain.get(("next", keys.DONE)).squeeze(-1)
    assert done[0, 2] and not done[1:, 2].any() and done[1:, 9].all()
    assert set(plain.keys(True, True)) == set(auto.keys(True, True))
    for key in plain.keys(True, True):
        assert torch.equal(plain.get(key), auto.get(key)), key
    assert auto.get(keys.JOINT_MASK).stride(1) == 0  # constants still stored once


def test_select_rows_keeps_time_repeated_entries_as_views():
    """Minibatch rows: the values of ``batch[index]``, with the entries that repeat over time
    still stride-0 views (so the networks compute them once per sequence)."""
    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "env.num_envs=4", "logger.backend=''"]))
    batch = trainer.collect(8)
    index = torch.tensor([3, 0, 2])
    sub, reference = select_rows(batch, index), batch[index]
    assert sub.batch_size == reference.batch_size == torch.Size([3, 8])
    for key in reference.keys(True, True):
        assert torch.equal(sub.get(key), reference.get(key)), key
    repeated = [k for k, v in batch.items(True, True) if v.stride(1) == 0]
    assert keys.NOMINAL_JOINT_DESCRIPTION in repeated
    for key in repeated:
        assert sub.get(key).stride(1) == 0 and reference.get(key).stride(1) != 0, key
    # The split that the CUDA-graph update step reads: (N,) rows, repeated entries once per row.
    packed = split_repeated(batch)
    assert packed.batch_size == torch.Size([4])
    assert packed.get(("first", *keys.NOMINAL_JOINT_DESCRIPTION)).dim() == 3  # (N, J, Dj)
    joined = join_repeated(packed)
    for key in batch.keys(True, True):
        assert torch.equal(joined.get(key), batch.get(key)), key
        assert (joined.get(key).stride(1) == 0) == (key in repeated), key


def test_collect_stores_per_step_an_entry_that_stops_being_shared():
    """If an env hands out a new tensor for a 'constant' entry mid-rollout, the buffer keeps the
    old value for the earlier steps and the new one afterwards."""
    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "env.num_envs=2", "logger.backend=''"]))
    env = trainer.base_env
    step = trainer.env.step_and_maybe_reset
    calls = []

    def step_and_swap(td):
        calls.append(None)
        if len(calls) == 4:  # from the 4th step on: a new (doubled) nominal general description
            env.nominal_general_desc = env.nominal_general_desc * 2
        return step(td)

    before = env.nominal_general_desc.clone()
    trainer.env.step_and_maybe_reset = step_and_swap
    batch = trainer.collect(6)
    stored = batch.get(("next", *keys.NOMINAL_GENERAL_DESCRIPTION))
    assert stored.stride(1) != 0
    torch.testing.assert_close(stored[:, :3], before[:, None].expand(-1, 3, -1))
    torch.testing.assert_close(stored[:, 3:], 2 * before[:, None].expand(-1, 3, -1))
    # The root side is the previous step's "next": the new value from the 5th step on.
    root = batch.get(keys.NOMINAL_GENERAL_DESCRIPTION)
    torch.testing.assert_close(root[:, :4], before[:, None].expand(-1, 4, -1))
    torch.testing.assert_close(root[:, 4:], 2 * before[:, None].expand(-1, 2, -1))


def test_update_diagnostics_are_over_the_whole_minibatch():
    """The PPO loss runs on the (n, T) minibatch (no flattened copy); its explained variance is
    still the one over every sample, as TorchRL computes it on the flattened minibatch."""
    from torchrl.objectives import ClipPPOLoss

    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "env.num_envs=4", "logger.backend=''"]))
    batch = trainer.collect(8)
    trainer.reward(batch)
    batch = trainer.update_batch(batch)
    index = torch.tensor([0, 2])
    flat = ClipPPOLoss(trainer.actor, trainer.critic, loss_critic_type="l2")(
        batch[index].reshape(-1)
    )
    out = trainer.minibatch_step(select_rows(batch, index))
    torch.testing.assert_close(out["explained_variance"], flat["explained_variance"].squeeze())
    assert out["explained_variance"].shape == ()


def test_robot_minibatches_stratify_and_sort_by_robot():
    """Every row once per epoch; each minibatch holds a near-equal share of every robot's rows,
    robot after robot, in the permutation's order, and its layout says so."""
    robots = [(slice(0, 5), 12), (slice(5, 9), 29), (slice(9, 16), 23)]
    perm = torch.randperm(16, generator=torch.Generator().manual_seed(3))
    batches = robot_minibatches(perm, robots, 3)
    assert sorted(torch.cat([i for i, _ in batches]).tolist()) == list(range(16))
    order = {row: k for k, row in enumerate(perm.tolist())}
    for index, layout in batches:
        start = 0
        for (rows, joints), (sl, j) in zip(layout, robots, strict=True):
            block = index[start : start + rows].tolist()
            assert joints == j and all(sl.start <= r < sl.stop for r in block)
            assert block == sorted(block, key=order.get)
            start += rows
        assert start == len(index)
    counts = [[rows for rows, _ in layout] for _, layout in batches]
    assert counts == [[2, 2, 3], [2, 1, 2], [1, 1, 2]]
    # More minibatches than some robot has rows: those get none; empty minibatches are left out.
    batches = robot_minibatches(perm, robots, 6)
    assert [len(i) for i, _ in batches] == [4, 3, 3, 3, 2, 1]
    assert sorted(torch.cat([i for i, _ in batches]).tolist()) == list(range(16))
    assert len(robot_minibatches(perm, [(slice(0, 2), 12), (slice(2, 3), 29)], 4)) == 2


def test_robot_groups_step_equals_the_padded_step():
    """With loss.robot_groups the networks run each robot's rows on its own joints: the same
    losses and the same parameters after the step as on the padded minibatch."""
    args = [*TINY, "env.num_envs=4", "logger.backend=''"]
    plain = ActiveIdTrainer(load_cfg(CONFIG, args))
    grouped = ActiveIdTrainer(load_cfg(CONFIG, [*args, "loss.robot_groups=true"]))
    batch = plain.collect(8)
    plain.reward(batch)
    batch = plain.update_batch(batch)
    (index, layout), _ = grouped.minibatch_indices(torch.tensor([3, 0, 2, 1]), 2)
    assert layout == ((1, 12), (1, 23)) and index.tolist() == [0, 3]
    assert plain.minibatch_indices(torch.tensor([3, 0, 2, 1]), 2)[0][1] is None
    before = [p.detach().clone() for p in plain.params]
    ref = plain.minibatch_step(select_rows(batch, index))
    out = grouped.minibatch_step(select_rows(batch, index), layout)
    for key in ("loss_identification", "loss_objective", "loss_critic", "explained_variance"):
        torch.testing.assert_close(out[key], ref[key], rtol=1e-5, atol=1e-6)
    for a, b in zip(plain.params, grouped.params, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(a, b) for a, b in zip(before, plain.params, strict=True))


def test_compiled_networks_give_the_eager_minibatch_step():
    """``compile=true`` (on in the warp overlay) compiles the networks in place: the same initial
    weights, and a minibatch step with the eager step's losses and parameters after it."""
    args = [*TINY, "env.num_envs=4", "logger.backend=''"]
    eager = ActiveIdTrainer(load_cfg(CONFIG, args))
    compiled = ActiveIdTrainer(load_cfg(CONFIG, [*args, "compile=true"]))
    assert [n for n, _ in compiled.actor.named_parameters()] == [
        n for n, _ in eager.actor.named_parameters()
    ]  # checkpoints keep their keys
    for net in (compiled.actor, compiled.critic, compiled.identifier):  # nn.Module.compile's mark
        assert any(getattr(m, "_compiled_call_impl", None) for m in net.modules())
    for a, b in zip(eager.params, compiled.params, strict=True):
        assert torch.equal(a, b)
    batch = eager.collect(8)
    eager.reward(batch)
    batch = eager.update_batch(batch)
    rows = select_rows(batch, torch.tensor([0, 2]))
    before = [p.detach().clone() for p in eager.params]
    ref = eager.minibatch_step(rows)
    out = compiled.minibatch_step(rows)
    # Fused kernels sum in another order: float32 rounding apart, far below one Adam step (lr 4e-4).
    for key in ("loss_identification", "loss_objective", "loss_critic", "explained_variance"):
        torch.testing.assert_close(out[key], ref[key], rtol=1e-4, atol=1e-5)
    for a, b in zip(eager.params, compiled.params, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    assert any(not torch.equal(a, b) for a, b in zip(before, eager.params, strict=True))


def test_robot_errors_are_the_per_robot_means_of_the_field_errors():
    """The logged per-robot errors are each robot's mean of the per-sample field errors."""
    from activeid.modules.loss import physical_field_errors

    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "env.num_envs=4", "logger.backend=''"]))
    batch = trainer.collect(8)
    trainer.reward(batch)
    logged = trainer.robot_errors(batch)
    nxt = batch.get("next")
    errors = physical_field_errors(
        nxt.get(trainer.identifier.keys.pred_joint),
        nxt.get(trainer.identifier.keys.pred_general),
        *physical_targets(nxt),
        nxt.get(keys.JOINT_MASK),
    )
    # In chunks of one env's rows (how a paper-scale rollout is scored), the same errors (up to
    # the order of vectorized float sums).
    prediction_keys = trainer.prediction_keys()
    for max_batch in (8, None):
        chunked = rollout_field_errors(nxt, max_batch, prediction_keys)
        assert chunked.keys() == errors.keys()
        for field, e in errors.items():
            torch.testing.assert_close(chunked[field], e, rtol=1e-6, atol=0.0, msg=field)
    rid = batch.get(keys.ROBOT_ID)
    assert len(logged) == 2 * len(errors)
    for r, name in enumerate(trainer.base_env.robot_names):
        for field, e in errors.items():
            expected = e[rid == r].double().mean().item()
            assert logged[f"{name}/error_{field}"] == pytest.approx(expected, rel=1e-6), field


def test_robot_errors_read_the_estimates_where_the_reward_writes_them():
    """With r_id's prediction keys moved, the trainer's error logs follow them: the same
    errors, and nothing left under the identifier's default keys."""
    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "env.num_envs=4", "logger.backend=''"]))
    batch = trainer.collect(8)
    moved = batch.clone()
    trainer.reward(batch)
    expected = trainer.robot_errors(batch)
    trainer.reward.set_keys(
        pred_joint=("next", "estimate", "joint"), pred_general=("next", "estimate", "general")
    )
    assert trainer.prediction_keys() == [("estimate", "joint"), ("estimate", "general")]
    trainer.reward(moved)
    assert trainer.identifier.keys.pred_joint not in moved.get("next").keys(True)
    assert trainer.robot_errors(moved) == pytest.approx(expected, rel=1e-6)


def test_each_network_is_clipped_by_its_own_gradient_norm():
    """optim.max_grad_norm bounds each network's gradient on its own: a critic gradient above
    the bound is scaled down to it while the identifier's, below it, is left as it is (under one
    global norm the critic's would scale the identifier's too)."""
    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "env.num_envs=4", "logger.backend=''"]))
    batch = trainer.collect(8)
    trainer.reward(batch)
    sub = select_rows(trainer.update_batch(batch), torch.tensor([0, 2]))

    def post_clip_norm(name: str) -> float:
        grads = [p.grad for p in trainer.clip_groups[name] if p.grad is not None]
        return torch.linalg.vector_norm(torch.cat([g.flatten() for g in grads])).item()

    from omegaconf import read_write

    with read_write(trainer.cfg):
        trainer.cfg.optim.max_grad_norm = 1e9
    first = trainer.minibatch_step(sub)
    assert first["grad_norm_critic"] > 4 * first["grad_norm_identifier"]
    bound = (first["grad_norm_critic"] * first["grad_norm_identifier"]).sqrt().item()
    with read_write(trainer.cfg):
        trainer.cfg.optim.max_grad_norm = bound
    out = trainer.minibatch_step(sub)
    assert out["grad_norm_identifier"] < bound < out["grad_norm_critic"]
    assert post_clip_norm("identifier") == pytest.approx(out["grad_norm_identifier"].item(), 1e-4)
    assert post_clip_norm("critic") == pytest.approx(bound, rel=1e-4)
    assert post_clip_norm("actor") <= bound * (1 + 1e-4)
    total = torch.stack([out[f"grad_norm_{n}"] for n in ("identifier", "actor", "critic")])
    assert out["grad_norm"].item() == pytest.approx(total.norm().item(), rel=1e-5)


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("loss.gamma=1.5", "loss.gamma=1.5 must be in (0, 1]"),
        ("loss.lmbda=-2", "loss.lmbda=-2.0 must be in [0, 1]"),
        ("loss.clip_epsilon=0", "loss.clip_epsilon=0.0 must be > 0"),
        ("loss.entropy_coef=-5", "loss.entropy_coef=-5.0 must be >= 0"),
        ("optim.max_grad_norm=-1", "optim.max_grad_norm=-1.0 must be > 0"),
        ("optim.lr=nan", "optim.lr=nan must be a finite number"),
        ("reward.temperature=0", "reward.temperature=0.0 must be > 0"),
        ("collector.run_iterations=-3", "collector.run_iterations=-3 must be >= 0"),
        ("env.episode_length_s=-1", "env.episode_length_s=-1.0 must be >= 0.02"),
        ("env.pool_size=-1", "env.pool_size=-1 must be >= 0"),
        ("loss.num_minibatches=9", "loss.num_minibatches=9 must not exceed env.num_envs=8"),
        ("robots=[go2,t1,go2]", "robots lists go2 more than once"),
        ("robots=[GO2]", "did you mean go2?"),
        ("robots=[/a/robot.xml,/b/robot.xml]", "two robots named robot"),
        ("mjcf.spot.trunk=body", "mjcf.spot: robots has no MJCF file spot.xml"),
        ("env.alive_reward=nan", "env.alive_reward=nan must be a finite number"),
        ("reward.temperature=inf", "reward.temperature=inf must be a finite number"),
        ("device=gpu", "device='gpu' is not a torch device"),
        ("device=mps", "device=mps is not supported"),
        ("robots=[go2,", "robots=[go2,: not a value"),
        ("g1]", "'g1]' is not a key=value item"),
    ],
)
def test_values_out_of_range_are_config_errors(item: str, message: str) -> None:
    """Values the types allow but a run cannot use, and items a shell split at a space, are
    one-line errors naming the item (NaN and infinite settings would not stop a run: it would
    train nothing)."""
    with pytest.raises(ConfigError) as err:
        load_cfg(CONFIG, [item])
    assert message in str(err.value)


def test_robots_may_be_given_without_brackets() -> None:
    assert list(load_cfg(CONFIG, ["robots=go2"]).robots) == ["go2"]
    assert list(load_cfg(CONFIG, ["robots=go2,t1"]).robots) == ["go2", "t1"]


def test_an_infinite_gradient_norm_limit_means_no_clipping_and_is_accepted() -> None:
    assert load_cfg(CONFIG, ["optim.max_grad_norm=inf"]).optim.max_grad_norm == float("inf")


def test_an_item_with_nothing_after_the_equals_sign_is_the_empty_string() -> None:
    """``logger.backend=`` (what a shell leaves of ``logger.backend=''``) turns logging off."""
    assert load_cfg(CONFIG, ["logger.backend="]).logger.backend == ""
    assert load_cfg(CONFIG, ["logger.backend=csv"]).logger.backend == "csv"


def test_env_rejects_out_of_range_options() -> None:
    """The env checks its options itself too (library use, without the recipe's config)."""
    from activeid.factory import make_env

    with pytest.raises(ValueError, match="env.episode_length_s=0.0 must be"):
        make_env(num_envs=1, episode_length_s=0.0)


def test_schema_defaults_alone_are_a_valid_configuration() -> None:
    cfg = load_cfg(None)
    assert cfg.loss.num_minibatches <= cfg.env.num_envs


def test_a_trainer_is_freed_when_its_last_reference_goes() -> None:
    """With the cycle collector off, dropping a CPU trainer after an iteration frees it and its
    env (the critic's value hook holds the trainer weakly): trainers built one after another (an
    evaluation's methods) do not pile up their envs."""
    import gc
    import weakref

    trainer = ActiveIdTrainer(load_cfg(CONFIG, [*TINY, "logger.backend=''"]))
    metrics = trainer.iteration_step()
    assert math.isfinite(metrics["explained_variance"])  # the hook still does its work
    refs = weakref.ref(trainer), weakref.ref(trainer.base_env)
    gc.disable()
    try:
        del trainer
        assert [r() is None for r in refs] == [True, True]
    finally:
        gc.enable()
