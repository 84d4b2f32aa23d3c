"""Multi-process training with torch.distributed (gloo on CPU, 2 processes under torchrun).

One ``torchrun --standalone --nproc_per_node=2`` run of this file's :func:`_worker` (module
fixture) records, per rank, what the tests below compare; a second test runs the recipe itself
under torchrun and resumes its checkpoint in one process.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "ppo_active_id.py"
CONFIG = ROOT / "recipes" / "configs" / "ppo_active_id.yaml"
NETS = ("actor", "critic", "identifier")
EPOCHS, MINIBATCHES, TOTAL_ENVS = 2, 2, 8
# Tiny networks (as TINY in test_recipe.py). go2 and anymal_c both have 12 joints, so every
# minibatch holds the same number of real joints and the masked L_joint mean averages exactly;
# no entropy bonus (a sampled estimate for the TanhNormal policy). Advantage normalization on (the
# default; the ranks normalize with the statistics of the union).
SMALL = [
    "robots=[go2,anymal_c]",
    "collector.rollout_steps=16",
    "policy.num_slots=8",
    "policy.core_hidden=[32]",
    "policy.decoder_hidden=16",
    "identifier.num_slots=8",
    "identifier.encoder_hidden=32",
    "identifier.gru_hidden=32",
    "identifier.decoder_hidden=16",
    "logger.progress_bar=false",
    "checkpoint.every=1",
    "loss.normalize_advantage=true",
    "loss.entropy_coef=0.0",
    f"loss.ppo_epochs={EPOCHS}",
    f"loss.num_minibatches={MINIBATCHES}",
    f"env.num_envs={TOTAL_ENVS}",
    "collector.total_frames=1024",
]
# Metrics that are means over samples (so the mean over ranks is the union's value).
MEAN_METRICS = (
    "loss_objective",
    "loss_critic",
    "loss_identification",
    "mse_joint",
    "mse_general",
    "kl_approx",
    "clip_fraction",
    "grad_norm",
)


def _env() -> dict[str, str]:
    # One thread per process: 2 processes share the 2 cores of a CI box, and torch's default
    # intra-op threads oversubscribe them badly (torchrun sets the same for its workers).
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _run(args: list[str], nproc: int = 1) -> subprocess.CompletedProcess:
    """``python ARGS`` (``nproc`` 1) or ``torchrun --standalone --nproc_per_node=NPROC ARGS``."""
    launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
    cmd = [sys.executable, *(launcher if nproc > 1 else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300, env=_env())


def _max_dev(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return max(float((x.detach() - y.detach()).abs().max()) for x, y in zip(a, b, strict=True))


def _params(trainer) -> list[torch.Tensor]:
    return [p.detach().clone() for p in trainer.params]


def _worker(out: Path) -> None:
    """Runs on each rank under torchrun; writes ``rank{r}.pt`` (and ``ckpt.pt`` on rank 0)."""
    from activeid import distributed
    from activeid.checkpoint import load_checkpoint, save_checkpoint
    from activeid.config import load_cfg
    from activeid.training import ActiveIdTrainer, _flat

    distributed.init("cpu")
    rank = distributed.rank()
    record: dict = {"world_size": distributed.world_size()}
    cfg = load_cfg(CONFIG, SMALL)
    trainer = ActiveIdTrainer(cfg)
    record["num_envs"] = trainer.base_env.num_envs
    record["init"] = _params(trainer)
    # Broadcast really overwrites: perturb rank 1, broadcast from rank 0.
    if rank == 1:
        with torch.no_grad():
            for p in trainer.params:
                p.add_(1.0)
    distributed.broadcast_module(trainer.actor, trainer.critic, trainer.identifier)
    record["after_broadcast"] = _params(trainer)

    # One update on this rank's batch with known permutations.
    batch = trainer.collect(cfg.collector.rollout_steps)
    trainer.reward(batch)
    record["batch"], record["batch_shape"] = _flat(batch), list(batch.shape)
    record["nets_before"] = {
        k: {name: t.clone() for name, t in getattr(trainer, k).state_dict().items()} for k in NETS
    }
    gen = torch.Generator().manual_seed(100 + rank)
    perms = [torch.randperm(batch.shape[0], generator=gen) for _ in range(EPOCHS)]
    record["perms"] = perms
    record["update_metrics"] = distributed.reduce_metrics(trainer.update(batch, perms))
    record["after_update"] = _params(trainer)

    # Two full iterations, then a checkpoint (collective; rank 0 writes it).
    for _ in range(2):
        record["iteration_metrics"] = trainer.iteration_step()
    record["after_iterations"] = _params(trainer)
    state = trainer.state_dict()
    if rank == 0:
        save_checkpoint(out / "ckpt.pt", state)
    torch.distributed.barrier()
    # Resume on the same world size is exact: one more iteration straight vs resumed.
    trainer.iteration_step()
    record["straight"] = _params(trainer)
    resumed = ActiveIdTrainer(cfg)
    resumed.load_state_dict(load_checkpoint(out / "ckpt.pt"))
    resumed.iteration_step()
    record["resumed"] = _params(resumed)
    torch.save(record, out / f"rank{rank}.pt")
    distributed.teardown()


@pytest.fixture(scope="module")
def ranks(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], Path]:
    out = tmp_path_factory.mktemp("dist")
    res = _run([str(Path(__file__)), str(out)], nproc=2)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return [torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(2)], out


def test_parameters_identical_across_ranks(ranks: tuple[list[dict], Path]) -> None:
    """Each rank holds env.num_envs / 2 envs; the parameters are the same on both ranks after the
    initial broadcast (also after perturbing rank 1 and broadcasting again), after one update and
    after two full iterations (bit for bit: every rank applies the same averaged gradient)."""
    r0, r1 = ranks[0]
    assert r0["world_size"] == r1["world_size"] == 2
    assert r0["num_envs"] == r1["num_envs"] == TOTAL_ENVS // 2
    for key in ("init", "after_broadcast", "after_update", "after_iterations"):
        for a, b in zip(r0[key], r1[key], strict=True):
            assert torch.equal(a, b), key
    # Different seed streams per rank: the two ranks collected different data.
    assert not torch.equal(r0["batch"]["action"], r1["batch"]["action"])
    assert r0["iteration_metrics"] == r1["iteration_metrics"]  # reduced: identical on every rank


def test_update_equals_single_process_update_on_union(ranks: tuple[list[dict], Path]) -> None:
    """Equality with one process where it is exactly defined.

    Compared: the parameters after one ``update`` (GAE + ``loss.ppo_epochs=2`` epochs x
    ``loss.num_minibatches=2`` Adam steps, gradient clipping included) of the 2-process run (each
    rank on its own 4-env batch and permutation ``p_r`` per epoch) against a one-process trainer
    with the same starting weights, given the concatenated 8-env batch ``[batch_0; batch_1]`` and,
    per epoch, the permutation whose chunk ``k`` is ``[chunk_k(p_0); chunk_k(p_1) + 4]``: its
    minibatch ``k`` is the union of the ranks' minibatches ``k``, same ``num_minibatches``. The
    mean-over-sample loss metrics (reduced over ranks) and the gradient norm are compared too.
    This is exact up to float summation order: every loss term is a mean over equally sized
    per-rank minibatches (same joint counts, no entropy term) and the advantage is normalized with
    the union's mean and std (``distributed.standardize``).
    """
    from activeid.config import load_cfg
    from activeid.training import ActiveIdTrainer, _unflat

    r0, r1 = ranks[0]
    n = r0["num_envs"]
    single = ActiveIdTrainer(load_cfg(CONFIG, SMALL))
    assert single.base_env.num_envs == 2 * n
    for k in NETS:
        getattr(single, k).load_state_dict(r0["nets_before"][k])
    batch = torch.cat([_unflat(r["batch"], r["batch_shape"], single.device) for r in (r0, r1)])
    perms = []
    for p0, p1 in zip(r0["perms"], r1["perms"], strict=True):
        chunks = zip(p0.chunk(MINIBATCHES), p1.chunk(MINIBATCHES), strict=True)
        perms.append(torch.cat([torch.cat([a, b + n]) for a, b in chunks]))
    metrics = single.update(batch, perms)
    dev = _max_dev(single.params, r0["after_update"])
    moved = _max_dev(r0["after_update"], r0["init"])
    print(
        f"\nmax |param(2 processes) - param(1 process on the union)| = {dev:.2e} "
        f"(the update moved parameters by up to {moved:.2e})"
    )
    assert moved > 1e-4  # the update did something
    assert dev < 1e-6
    for key in MEAN_METRICS:
        assert metrics[key] == pytest.approx(r0["update_metrics"][key], rel=1e-5, abs=1e-7), key


def test_resume_on_same_world_size_is_exact(ranks: tuple[list[dict], Path]) -> None:
    """2 processes: checkpoint after 2 iterations, a 3rd straight vs a new trainer resumed from the
    checkpoint (per-rank env state, carry and RNG restored): bit for bit on both ranks."""
    for r in ranks[0]:
        for a, b in zip(r["straight"], r["resumed"], strict=True):
            assert torch.equal(a, b)
    state = torch.load(ranks[1] / "ckpt.pt", weights_only=True)
    assert state["world_size"] == 2 and len(state["ranks"]) == 2 and state["iteration"] == 2


def test_recipe_under_torchrun_then_resume_in_one_process(tmp_path: Path) -> None:
    """The recipe under torchrun (2 processes, gloo): only rank 0 prints and writes the checkpoint
    (world_size 2, both ranks' env state); resuming it in one process (another world size) warns,
    restores networks/optimizer/iteration/frames, starts fresh envs and trains on."""
    args = [*SMALL, "env.num_envs=4", f"logger.log_dir={tmp_path}", "logger.exp_name=dist"]
    res = _run([str(RECIPE), *args, "collector.run_iterations=2"], nproc=2)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert res.stdout.count("iteration 2, 128 frames") == 1, res.stdout  # rank 0 only
    ckpt = tmp_path / "dist" / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=True)
    assert state["world_size"] == 2 and len(state["ranks"]) == 2
    assert state["iteration"] == 2 and state["frames"] == 2 * 4 * 16
    assert [r["carry"]["is_init"].shape[0] for r in state["ranks"]] == [2, 2]
    one = _run([str(RECIPE), *args, f"resume={ckpt}", "collector.run_iterations=1"])
    assert one.returncode == 0, one.stderr[-3000:]
    assert "resumed from" in one.stdout and "start fresh" in one.stderr
    # The warning reads as one line of the recipe's, without Python's source-line prefix.
    line = next(x for x in one.stderr.splitlines() if "start fresh" in x)
    assert line.startswith("warning: checkpoint written by 2 process(es)"), line
    assert "UserWarning" not in one.stderr and "warnings.warn" not in one.stderr
    after = torch.load(ckpt, weights_only=True)
    assert after["world_size"] == 1 and after["iteration"] == 3 and after["frames"] == 3 * 4 * 16


def test_only_rank_zero_is_main_before_the_process_group_exists(monkeypatch) -> None:
    """Errors found before torchrun's process group is joined (a bad setting) print once."""
    from activeid import distributed

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert not distributed.is_main()
    monkeypatch.setenv("RANK", "0")
    assert distributed.is_main()
    monkeypatch.delenv("WORLD_SIZE")
    monkeypatch.setenv("RANK", "3")  # RANK without a world of several processes: one process
    assert distributed.is_main()


def test_the_robot_mix_is_the_same_at_any_process_count(monkeypatch) -> None:
    """env.num_envs over several processes must split among the robots as one process splits it:
    10 envs of 2 robots on 2 processes (5 each: 3 + 2, so 6 + 4 in all) is refused, naming the
    fix; 8 (4 each: 2 + 2) is 4 per process; one process takes an uneven split as it comes."""
    from activeid import distributed
    from activeid.config import ConfigError

    assert distributed.local_num_envs(10, 4) == 10
    monkeypatch.setattr(distributed, "world_size", lambda: 2)
    assert distributed.local_num_envs(8, 2) == 4
    with pytest.raises(ConfigError, match=r"\[6, 4\] in all, not the \[5, 5\].*multiple of 2"):
        distributed.local_num_envs(10, 2)


if __name__ == "__main__":  # a rank of the torchrun launched by the ``ranks`` fixture
    torch.set_num_threads(1)
    _worker(Path(sys.argv[1]))
