"""Train active embodiment identification with PPO (TorchRL) on CPU MuJoCo or MuJoCo-Warp.

    python recipes/ppo_active_id.py                       # small CPU default (backend=mujoco)
    python recipes/ppo_active_id.py backend=warp          # paper scale on a GPU
    python recipes/ppo_active_id.py robots=[go2,g1] env.num_envs=16 loss.clip_epsilon=0.2
    python recipes/ppo_active_id.py resume=runs/ppo_active_id/checkpoint.pt
    torchrun --standalone --nproc_per_node=8 recipes/ppo_active_id.py backend=warp   # 8 GPUs

Under torchrun (WORLD_SIZE > 1) each process runs env.num_envs / WORLD_SIZE envs (env.num_envs is
the total) on cuda:LOCAL_RANK (NCCL; gloo for device=cpu) and the gradients are averaged over the
processes (activeid/distributed.py); only rank 0 logs, shows the progress bar and checkpoints.

Configuration: recipes/configs/ppo_active_id.yaml (+ .warp.yaml for backend=warp) and the schema
in activeid/config.py. Writes to logger.log_dir/logger.exp_name: the effective config, CSV (or
TensorBoard) scalars and checkpoints (atomic; also on SIGINT/SIGTERM). A new run never writes into
a folder that holds another run: it takes the next free name (exp_name_1, exp_name_2, ...).
resume=PATH continues the checkpoint's run with the checkpoint's configuration, in the folder the
checkpoint lies in; key=value items change it (e.g. collector.total_frames=... to train longer; the
annealed learning rate then follows the longer schedule, so it rises to that schedule's value at the
current iteration); changing seed, env.num_envs or collector.rollout_steps is refused (exit 2).
Exit status: 0 when the run (or its collector.run_iterations share) is done, 2 for bad input, 3 when
training diverged (non-finite network parameters: it stops without overwriting the last checkpoint),
130 or 143 when SIGINT or SIGTERM stopped it early (its checkpoint written: resume it). Under
torchrun rank 0 gives the status (torchrun then reports a non-zero one as a failed child) and the
other ranks exit 0 once rank 0 has written its checkpoint.
"""

from __future__ import annotations

import itertools
import os
import sys
import tempfile
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from activeid import distributed
from activeid.checkpoint import StopRequest, load_run_checkpoint, save_checkpoint
from activeid.cli import one_line_warnings
from activeid.config import ConfigError, changed_keys, load_cfg, saved_cfg
from activeid.robots.builder import RobotModelError
from activeid.training import ActiveIdTrainer, restores_rank_state

CONFIG = Path(__file__).resolve().parent / "configs" / "ppo_active_id.yaml"
SUMMARY = ("reward_id", "mse_joint", "mse_general", "steps_per_s")


def _drop_empty_media_folders(logger: object) -> None:
    """TorchRL's ``CSVLogger`` makes ``texts/`` and ``videos/`` in the run folder up front; the
    recipe logs neither, so empty ones are removed (the logger makes them again if it writes)."""
    log_dir = getattr(getattr(logger, "experiment", None), "log_dir", None)
    if log_dir is None:  # another logger backend
        return
    for name in ("texts", "videos"):
        folder = Path(log_dir, name)
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def main(argv: list[str]) -> int:
    if {"-h", "--help", "help"} & set(argv):
        print(__doc__.strip())
        defaults = OmegaConf.to_yaml(load_cfg(CONFIG, []))
        print(f"\nThe configuration's keys and defaults (backend=mujoco):\n\n{defaults}")
        return 0
    state, claim = None, None
    try:
        resume = dict(a.split("=", 1) for a in argv if "=" in a).get("resume", "")
        if not resume:
            cfg = load_cfg(CONFIG, argv)
            resume = cfg.resume  # set in the YAML
        if resume:
            state = _load_resumable(resume)
            cfg = saved_cfg(state["config"], [*argv, f"resume={resume}"])
            _check_resumable(state, cfg, resume)
            given = {a.split("=", 1)[0] for a in argv} & set(_FOLDER_KEYS)
            cfg = _beside_the_checkpoint(cfg, resume, given)
        distributed.init(cfg.device)  # joins torchrun's process group when WORLD_SIZE > 1
        if state is None and distributed.is_main():
            cfg, claim = _in_a_fresh_folder(cfg)
        OmegaConf.set_readonly(cfg, True)
        trainer = ActiveIdTrainer(cfg)
        if state is not None:
            _restore(trainer, state, resume)
        if claim is not None and claim.note:  # only for a run that starts
            print(claim.note)
    except BaseException as err:
        if claim is not None:  # nothing is written for a run that does not start
            claim.release()
        if not isinstance(err, (ConfigError, RobotModelError)):
            raise
        if distributed.is_main():
            kind = "config error" if isinstance(err, ConfigError) else "robot error"
            print(f"{kind}: {' '.join(str(err).split())}", file=sys.stderr)
        distributed.teardown()
        return 2
    try:
        return train(cfg, trainer)
    finally:
        distributed.teardown()


def _load_resumable(path: str) -> dict:
    """The checkpoint at ``path``, or a one-line :class:`ConfigError`."""
    try:
        return load_run_checkpoint(path)
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(f"resume={path}: {err}") from err


#: Settings a resumed run keeps from its checkpoint, and why.
_FIXED_ON_RESUME = {
    "seed": "the checkpoint holds the run's RNG streams, which a resumed run continues whatever "
    "the seed; start a new run for another seed",
    "env.num_envs": "the frames of an iteration would change, and with them the iteration count "
    "and the learning-rate schedule",
    "collector.rollout_steps": "the frames of an iteration would change, and with them the "
    "iteration count and the learning-rate schedule",
}
#: Command-line keys that say where a run writes: given with resume=, they are followed.
_FOLDER_KEYS = ("logger.log_dir", "logger.exp_name", "checkpoint_path")


def _check_resumable(state: dict, cfg: DictConfig, path: str) -> None:
    """A one-line :class:`ConfigError` for a change of a :data:`_FIXED_ON_RESUME` setting. The
    seed may change where the envs and RNG streams start fresh, seeded from it (a portable
    checkpoint, or one written by another number of processes, on another kind of device or with
    another backend)."""
    saved = OmegaConf.create(state["config"])
    # Before distributed.init: the process count torchrun gives.
    world = int(os.environ.get("WORLD_SIZE", "1"))
    fresh = not restores_rank_state(state, world, cfg.device, cfg.backend)
    for key, why in _FIXED_ON_RESUME.items():
        if key == "seed" and fresh:
            continue
        old, new = OmegaConf.select(saved, key), OmegaConf.select(cfg, key)
        if old != new:
            raise ConfigError(
                f"resume={path} does not fit this configuration: {key} ({old} -> {new}) cannot "
                f"change on resume ({why})"
            )


def _beside_the_checkpoint(cfg: DictConfig, path: str, given: set[str]) -> DictConfig:
    """``cfg`` writing beside the checkpoint at ``path`` when that is not where its configuration
    says its run wrote (a copied or moved run folder, a ``weights.pt`` taken to another machine,
    or a relative ``logger.log_dir`` seen from another working folder), instead of into the run
    folder its configuration names, which may hold that run or another. The ``given`` folder
    keys (of :data:`_FOLDER_KEYS`, set on the command line) keep their values."""
    here = Path(path).resolve()
    run_dir = Path(cfg.logger.log_dir) / cfg.logger.exp_name
    written = Path(cfg.checkpoint_path) if cfg.checkpoint_path else run_dir / "checkpoint.pt"
    if here in (written.resolve(), written.with_name("weights.pt").resolve()):
        return cfg
    beside = {
        "logger.log_dir": str(here.parent.parent),
        "logger.exp_name": here.parent.name,
        "checkpoint_path": "" if here.name in ("checkpoint.pt", "weights.pt") else str(here),
    }
    moved = OmegaConf.create()
    for key, value in beside.items():
        if key not in given:
            OmegaConf.update(moved, key, value)
    if distributed.is_main():
        print(
            f"note: {path} is not at {written}, where its configuration says its run wrote "
            "(from this folder); this run writes beside it"
        )
    return OmegaConf.merge(cfg, moved)


def _restore(trainer: ActiveIdTrainer, state: dict, path: str) -> None:
    """Load ``state`` into ``trainer``; a checkpoint that does not fit its configuration is a
    :class:`ConfigError` naming the settings changed from the checkpoint's."""
    changed = changed_keys(state["config"], trainer.cfg)
    try:
        trainer.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError) as err:
        detail = " ".join(str(err).split())[:200]
        raise ConfigError(
            f"resume={path} does not fit this configuration ({detail}); changed from the "
            f"checkpoint's: {', '.join(changed) or 'nothing'}"
        ) from err
    if changed and distributed.is_main():
        print(f"note: resuming with settings changed from the checkpoint's: {', '.join(changed)}")


class _FolderClaim:
    """A run folder taken by this run: its claim file (the run's ``config.yaml``, created empty
    and exclusively, so that of two runs started at once only one gets the folder) and the
    folders the claim created, which :meth:`release` removes again while they are empty."""

    def __init__(self, claim_file: Path, created: list[Path]) -> None:
        self.claim_file = claim_file
        self.created = created
        #: What to tell once the run starts (that it took another name), or None.
        self.note: str | None = None

    def release(self) -> None:
        """Give the folder back (the run did not start): the claim file and the empty folders
        it created go."""
        self.claim_file.unlink(missing_ok=True)
        for folder in reversed(self.created):  # deepest first
            try:
                folder.rmdir()
            except OSError:  # not empty (another run writes there) or gone
                continue


def _in_a_fresh_folder(cfg: DictConfig) -> tuple[DictConfig, _FolderClaim]:
    """``cfg`` with ``logger.exp_name`` moved to the next free name (``<name>_1``, ...) if its
    run folder already holds files, so that a new run never overwrites another's checkpoint and
    appends to its logs, and the claim on the folder it got. The folder is taken by creating its
    ``config.yaml`` exclusively: runs started at the same time with the same name (a seed sweep)
    get different folders. A ``checkpoint_path`` that already holds a file is refused
    (:class:`ConfigError`): a new run would overwrite that checkpoint; ``resume=`` continues it."""
    if cfg.checkpoint_path and Path(cfg.checkpoint_path).exists():
        raise ConfigError(
            f"checkpoint_path={cfg.checkpoint_path} already exists and a new run would overwrite "
            f"it: continue that run with resume={cfg.checkpoint_path}, or choose another path"
        )
    made: list[Path] = []
    if cfg.checkpoint_path:  # found now, not at the first checkpoint after hours of training
        folder = Path(cfg.checkpoint_path).parent
        made = _missing_folders(folder)
        _check_writable(folder, "checkpoint_path", cfg.checkpoint_path)
    try:
        cfg, claim = _claim_free_folder(cfg)
        claim.created = made + claim.created
        return cfg, claim
    except OSError as err:
        raise ConfigError(
            f"logger.log_dir={cfg.logger.log_dir}: cannot create the run's folder there "
            f"({err.strerror or type(err).__name__}); choose another logger.log_dir"
        ) from err


def _missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its parents that do not exist yet, outermost first: what making it creates
    (and what :meth:`_FolderClaim.release` may remove again)."""
    return [p for p in (folder, *folder.parents) if not p.exists()][::-1]


def _check_writable(folder: Path, key: str, value: str) -> None:
    """A :class:`ConfigError` unless files can be created in ``folder`` (made if missing)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        raise ConfigError(
            f"{key}={value}: cannot write in {folder} ({err.strerror or type(err).__name__})"
        ) from err


def _claim_free_folder(cfg: DictConfig) -> tuple[DictConfig, _FolderClaim]:
    """:func:`_in_a_fresh_folder`'s search and claim (``OSError`` where the log folder cannot be
    made or written)."""
    root, name = Path(cfg.logger.log_dir), cfg.logger.exp_name
    for k in itertools.count():
        free = name if k == 0 else f"{name}_{k}"
        folder = root / free
        if folder.exists() and not folder.is_dir():  # a file of that name
            continue
        missing = _missing_folders(folder)
        folder.mkdir(parents=True, exist_ok=True)
        claim_file = folder / "config.yaml"
        try:
            claim_file.open("x").close()
        except FileExistsError:  # a run's folder (every run writes its config.yaml first)
            continue
        if all(p == claim_file for p in folder.iterdir()):
            break
        claim_file.unlink()  # the folder holds files of something else
    claim = _FolderClaim(claim_file, missing)
    if free != name:
        claim.note = f"note: {root / name} holds another run; this one writes to {folder}"
        cfg = OmegaConf.merge(cfg, {"logger": {"exp_name": free}})
    return cfg, claim


def train(cfg: DictConfig, trainer: ActiveIdTrainer) -> int:
    main_rank = distributed.is_main()  # the only rank that logs, prints and writes files
    run_dir = Path(cfg.logger.log_dir) / cfg.logger.exp_name
    ckpt_path = Path(cfg.checkpoint_path) if cfg.checkpoint_path else run_dir / "checkpoint.pt"
    last = trainer.total_iterations
    if cfg.collector.run_iterations > 0:
        last = min(last, trainer.iteration + cfg.collector.run_iterations)
    if trainer.iteration >= last:  # a finished run resumed: nothing is written
        if main_rank:
            print(
                f"nothing to do: the run is complete ({trainer.iteration} iterations, "
                f"{trainer.frames} frames); collector.total_frames=... trains it longer"
            )
        return 0
    if main_rank:
        run_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    if cfg.resume and main_rank:
        at = f"iteration {trainer.iteration} ({trainer.frames} frames)"
        print(f"resumed from {cfg.resume} at {at}")
    logger = None
    if cfg.logger.backend and main_rank:
        from torchrl.record.loggers import get_logger

        logger = get_logger(
            cfg.logger.backend,
            logger_name=str(cfg.logger.log_dir),
            experiment_name=cfg.logger.exp_name,
        )
        _drop_empty_media_folders(logger)

    if main_rank:
        per = trainer.frames_per_iteration
        total = trainer.total_iterations * per
        exact = total == cfg.collector.total_frames
        rounded = "" if exact else f" (collector.total_frames={cfg.collector.total_frames} rounded)"
        print(
            f"{trainer.total_iterations} iteration{'s' * (trainer.total_iterations != 1)} of "
            f"{per} env steps = {total}{rounded}; "
            f"this run: iterations {trainer.iteration + 1} to {last}; writing to {run_dir}"
        )
        if cfg.compile:
            print(
                "note: compile=true (the warp default): the first iteration compiles the networks "
                "(~1.5 min on an H100; compile=false skips it)"
            )
    first_metrics = None
    # The iteration the checkpoint file holds (None: this run has written none yet).
    resumed_here = cfg.resume and Path(cfg.resume).resolve() == ckpt_path.resolve()
    saved = trainer.iteration if resumed_here else None
    diverged: list[str] = []
    bar = tqdm(
        total=last * trainer.frames_per_iteration,
        initial=trainer.frames,
        unit="step",
        disable=not (cfg.logger.progress_bar and main_rank),
        dynamic_ncols=True,
    )
    with StopRequest() as stop:
        # Every rank leaves at the same iteration, whichever saw the signal.
        while trainer.iteration < last and not distributed.any_rank(stop.requested):
            metrics = trainer.iteration_step()
            first_metrics = first_metrics or metrics
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(name, value, step=trainer.frames)
            bar.update(trainer.frames_per_iteration)
            bar.set_postfix({k: f"{metrics[k]:.3g}" for k in SUMMARY})
            # Non-finite weights never recover: stop, and keep the last checkpoint's finite ones.
            diverged = trainer.nonfinite_networks()
            if diverged:
                break
            if trainer.iteration % cfg.checkpoint.every == 0:
                checkpoint(trainer, ckpt_path)
                saved = trainer.iteration
        bar.close()
        if not diverged:  # inside the handlers: a signal sent twice does not cut this write
            checkpoint(trainer, ckpt_path)
    if diverged:
        if main_rank:
            kept = f"{ckpt_path} holds iteration {saved}"
            if saved is None:
                kept = f"this run wrote none to {ckpt_path}"
            print(
                f"training diverged at iteration {trainer.iteration}: the "
                f"{', '.join(diverged)} parameters are no longer finite (a learning rate too "
                f"high, or non-finite inputs); no checkpoint was written after it ({kept}); "
                "lower optim.lr or check the settings, then resume or start again",
                file=sys.stderr,
            )
        return 3
    if not main_rank:
        # torchrun ends the other ranks once one exits non-zero: wait for rank 0's write, and
        # leave the exit status to rank 0.
        distributed.barrier()
        return 0
    # Stopped by a signal (here or on another rank): the shell's status for it.
    status = 0
    if trainer.iteration < last:
        status = stop.exit_status
    if first_metrics is not None:
        print("            " + "  ".join(f"{k:>12}" for k in SUMMARY))
        print("first iter  " + "  ".join(f"{first_metrics[k]:12.4g}" for k in SUMMARY))
        print("last iter   " + "  ".join(f"{metrics[k]:12.4g}" for k in SUMMARY))
    print(f"iteration {trainer.iteration}, {trainer.frames} frames; checkpoint: {ckpt_path}")
    if status:
        print(f"stopped before iteration {last}; continue with resume={ckpt_path}")
    distributed.barrier()
    return status


def checkpoint(trainer: ActiveIdTrainer, path: Path) -> None:
    """Collective: every rank hands its env state to rank 0, which writes the file (atomically)."""
    state = trainer.state_dict()
    if distributed.is_main():
        save_checkpoint(path, state)
        if trainer.cfg.checkpoint.portable:
            save_checkpoint(path.with_name("weights.pt"), trainer.state_dict(env_state=False))


if __name__ == "__main__":
    one_line_warnings()
    sys.exit(main(sys.argv[1:]))
