"""The recipe's command line, run in this process: help, one-line errors for bad input (with
nothing written), a fresh folder per new run, and resuming with the checkpoint's configuration."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

from activeid.checkpoint import load_checkpoint

TINY = [
    "robots=[go2,t1]",
    "env.num_envs=2",
    "collector.rollout_steps=8",
    "collector.total_frames=64",
    "loss.ppo_epochs=1",
    "loss.num_minibatches=2",
]


@pytest.fixture(scope="module")
def recipe(load_recipe: Callable[[str], ModuleType]) -> ModuleType:
    return load_recipe("ppo_active_id")


def test_help_prints_the_usage(recipe: ModuleType, capsys: pytest.CaptureFixture) -> None:
    assert recipe.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "resume=" in out
    # Every key with its default, nested keys under their sections.
    assert "\nenv:\n" in out and "\n  num_envs: 8\n" in out and "\n  rollout_steps:" in out


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("resume={tmp}/missing.pt", "checkpoint not found"),
        ("resume={tmp}/notes.txt", "is not a checkpoint"),
        ("robots=[{tmp}/broken.xml]", "robot error: could not load MJCF file"),
        ("loss.gamma=1.5", "loss.gamma=1.5 must be in (0, 1]"),
        ("env.episode_length_s=0", "env.episode_length_s=0.0 must be"),
        ("logger.log_dir={tmp}/notes.txt/runs", "cannot create the run's folder there"),
        ("checkpoint_path={tmp}/notes.txt/c.pt", "checkpoint_path={tmp}/notes.txt/c.pt: cannot"),
        ("resume={tmp}", "is a folder, not a checkpoint file"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(
    small_networks: list[str],
    recipe: ModuleType,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    item: str,
    message: str,
) -> None:
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><body></worldbody></mujoco>")
    runs = tmp_path / "runs"
    code = recipe.main(
        [*TINY, *small_networks, f"logger.log_dir={runs}", item.format(tmp=tmp_path)]
    )
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and message.format(tmp=tmp_path) in lines[0], lines
    assert not runs.exists()


def test_a_run_that_does_not_start_says_nothing_of_the_folder_it_would_have_taken(
    small_networks: list[str], recipe: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The note that a run takes another folder name comes once the run starts: a run stopped by
    bad input prints only its error."""
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.yaml").write_text("another run's")
    args = [*TINY, *small_networks, f"logger.log_dir={tmp_path}", "logger.exp_name=run"]
    checkpoint_path = f"checkpoint_path={tmp_path}/ck/deep/c.pt"  # its folders go again too
    assert recipe.main([*args, checkpoint_path, f"robots=[{tmp_path}/missing.xml]"]) == 2
    out = capsys.readouterr()
    assert "note:" not in out.out and "robot error" in out.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_new_runs_take_fresh_folders_and_resume_takes_the_checkpoints_config(
    small_networks: list[str], recipe: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A second run of the same command writes beside the first instead of over it; resume=
    alone continues a run with the settings it was started with (here not the YAML's); a
    setting the checkpoint cannot take is named in a one-line error."""
    args = [*TINY, *small_networks, f"logger.log_dir={tmp_path}", "logger.exp_name=run"]
    args.append("collector.run_iterations=1")
    assert recipe.main(args) == 0
    assert recipe.main(args) == 0
    first, second = tmp_path / "run" / "checkpoint.pt", tmp_path / "run_1" / "checkpoint.pt"
    assert load_checkpoint(first)["iteration"] == load_checkpoint(second)["iteration"] == 1
    # The logged learning rate is the one the update used: the configured one at first.
    assert (tmp_path / "run" / "scalars" / "lr.csv").read_text().splitlines()[0].endswith(",0.0004")
    capsys.readouterr()
    assert recipe.main([f"resume={first}"]) == 0
    assert "resumed from" in capsys.readouterr().out
    assert load_checkpoint(first)["iteration"] == 2
    assert len((tmp_path / "run" / "scalars" / "lr.csv").read_text().splitlines()) == 2
    assert recipe.main([f"resume={first}", "env.num_envs=4"]) == 2
    err = capsys.readouterr().err.strip()
    assert "does not fit" in err and "env.num_envs (2 -> 4)" in err and "\n" not in err
    assert load_checkpoint(first)["iteration"] == 2


def test_resume_keeps_the_seed_and_iteration_size_and_writes_beside_the_checkpoint(
    small_networks: list[str], recipe: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A resumed run refuses a new seed (its RNG streams come from the checkpoint) and a new
    iteration size (the iteration count and lr schedule would no longer match the frames); a
    copy of a run folder continues in the copy, leaving the original as it was; a complete run
    resumed again writes nothing."""
    args = [*TINY, *small_networks, f"logger.log_dir={tmp_path}", "logger.exp_name=run"]
    assert recipe.main([*args, "collector.run_iterations=3", "checkpoint.portable=true"]) == 0
    run, copy = tmp_path / "run", tmp_path / "copy"
    for item, change in [("seed=7", "seed ("), ("collector.rollout_steps=4", "(8 -> 4)")]:
        capsys.readouterr()
        assert recipe.main([f"resume={run / 'checkpoint.pt'}", item]) == 2
        err = capsys.readouterr().err
        assert change in err and "cannot change on resume" in err, err
    shutil.copytree(run, copy)
    shutil.copytree(run, tmp_path / "copy2")
    shutil.copytree(run, tmp_path / "copy3")
    original = (run / "checkpoint.pt").read_bytes()
    # A folder key given on the command line is followed; the others still move beside the file.
    elsewhere = tmp_path / "elsewhere.pt"
    resume2 = [f"resume={tmp_path / 'copy2' / 'checkpoint.pt'}", f"checkpoint_path={elsewhere}"]
    assert recipe.main([*resume2, "collector.run_iterations=1"]) == 0
    assert load_checkpoint(elsewhere)["iteration"] == 4
    assert len((tmp_path / "copy2" / "scalars" / "lr.csv").read_text().splitlines()) == 4
    # A portable checkpoint starts its envs and RNG streams afresh from the seed: it may change.
    weights = tmp_path / "copy3" / "weights.pt"
    assert recipe.main([f"resume={weights}", "seed=7", "collector.run_iterations=1"]) == 0
    assert (run / "checkpoint.pt").read_bytes() == original
    assert recipe.main([f"resume={copy / 'checkpoint.pt'}"]) == 0
    assert load_checkpoint(copy / "checkpoint.pt")["iteration"] == 4  # total_frames=64: 4 of 16
    assert (run / "checkpoint.pt").read_bytes() == original
    assert len((run / "scalars" / "lr.csv").read_text().splitlines()) == 3
    assert len((copy / "scalars" / "lr.csv").read_text().splitlines()) == 4
    done = (copy / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    assert recipe.main([f"resume={copy / 'checkpoint.pt'}"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert (copy / "checkpoint.pt").read_bytes() == done


def test_a_diverged_run_stops_and_keeps_its_last_finite_checkpoint(
    small_networks: list[str],
    recipe: ModuleType,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Weights that turned non-finite (here: the actor's, after the third iteration, as an update
    that diverged leaves them) stop the run with exit status 3 and a message naming the network;
    the checkpoint of the last finite iteration is not overwritten."""
    import torch

    real_step = recipe.ActiveIdTrainer.iteration_step

    def diverging_step(trainer: object) -> dict[str, float]:
        metrics = real_step(trainer)
        if trainer.iteration == 3:
            with torch.no_grad():
                next(trainer.actor.parameters()).fill_(float("nan"))
        return metrics

    monkeypatch.setattr(recipe.ActiveIdTrainer, "iteration_step", diverging_step)
    args = [*TINY, *small_networks, f"logger.log_dir={tmp_path}", "logger.exp_name=run"]
    assert recipe.main([*args, "checkpoint.every=1"]) == 3
    err = capsys.readouterr().err
    assert "training diverged at iteration 3: the actor parameters" in err
    assert "holds iteration 2" in err
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in state["actor"].values())


def test_runs_started_at_once_take_different_folders(recipe: ModuleType, tmp_path: Path) -> None:
    """Two runs that choose their folder before either has written anything (a seed sweep
    started at once) still get different folders; a folder holding other files is skipped; a
    run that does not start gives its folder back, and the folders its claim made."""
    from omegaconf import OmegaConf

    root = tmp_path / "logs" / "sweep"
    cfg = OmegaConf.create(
        {"checkpoint_path": "", "logger": {"log_dir": str(root), "exp_name": "run"}}
    )
    (root / "run_1").mkdir(parents=True)
    (root / "run_1" / "notes.txt").write_text("someone else's")
    (root / "run_2").write_text("a file, not a folder")
    first, claim_a = recipe._in_a_fresh_folder(cfg)
    second, claim_b = recipe._in_a_fresh_folder(cfg)
    assert (first.logger.exp_name, second.logger.exp_name) == ("run", "run_3")
    assert sorted(p.name for p in root.iterdir()) == ["run", "run_1", "run_2", "run_3"]
    claim_b.release()
    claim_a.release()
    assert sorted(p.name for p in root.iterdir()) == ["run_1", "run_2"]
    assert (root / "run_1" / "notes.txt").exists()
    fresh = OmegaConf.merge(cfg, {"logger": {"log_dir": str(tmp_path / "new" / "logs")}})
    _, claim = recipe._in_a_fresh_folder(fresh)
    assert (tmp_path / "new" / "logs" / "run" / "config.yaml").exists()
    claim.release()
    assert not (tmp_path / "new").exists()
    # A run with its own checkpoint path still logs into a folder of its own; a path that holds
    # a file (another run's checkpoint) is refused.
    with_path = OmegaConf.merge(cfg, {"checkpoint_path": str(tmp_path / "c.pt")})
    named, claim = recipe._in_a_fresh_folder(with_path)
    assert named.logger.exp_name == "run" and (root / "run" / "config.yaml").exists()
    claim.release()
    (tmp_path / "c.pt").write_bytes(b"another run's checkpoint")
    with pytest.raises(recipe.ConfigError, match="already exists"):
        recipe._in_a_fresh_folder(with_path)


def test_plot_run_draws_the_curves_and_writes_one_table(
    small_networks: list[str],
    recipe: ModuleType,
    tmp_path: Path,
    load_recipe: Callable[[str], ModuleType],
) -> None:
    """recipes/plot_run.py on a run: a PNG and one CSV with a column per logged metric and a row
    per iteration (the resumed run's rows after the first's)."""
    import csv

    plot = load_recipe("plot_run")
    run = tmp_path / "run"
    args = [*TINY, *small_networks, f"logger.log_dir={tmp_path}", "logger.exp_name=run"]
    assert recipe.main([*args, "collector.run_iterations=2"]) == 0
    assert recipe.main([f"resume={run / 'checkpoint.pt'}", "collector.run_iterations=1"]) == 0
    assert plot.main([str(run), f"out={tmp_path / 'plots'}"]) == 0
    assert (tmp_path / "plots" / "training_curves.png").stat().st_size > 10_000
    with (tmp_path / "plots" / "scalars.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frames"]) for r in rows] == [16, 32, 48]
    reward = [ln.split(",")[1] for ln in (run / "scalars" / "reward_id.csv").read_text().split()]
    assert [r["reward_id"] for r in rows] == reward
    assert rows[0]["go2/error_total_mass"] and rows[0]["t1/error_rotor_inertia"]
    assert plot.main([str(tmp_path / "missing")]) == 2
