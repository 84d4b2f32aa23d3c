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
TensorBoard) scalars and checkpoints (atomic; also on SIGINT/SIGTERM).
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from activeid import distributed
from activeid.checkpoint import StopRequest, load_checkpoint, save_checkpoint
from activeid.config import ConfigError, load_cfg
from activeid.training import ActiveIdTrainer

CONFIG = Path(__file__).resolve().parent / "configs" / "ppo_active_id.yaml"
SUMMARY = ("reward_id", "mse_joint", "mse_general", "steps_per_s")


def main(argv: list[str]) -> int:
    try:
        cfg = load_cfg(CONFIG, argv)
        distributed.init(cfg.device)  # joins torchrun's process group when WORLD_SIZE > 1
        trainer = ActiveIdTrainer(cfg)
    except ConfigError as err:
        if distributed.is_main():
            print(f"config error: {err}", file=sys.stderr)
        distributed.teardown()
        return 2
    try:
        return train(cfg, trainer)
    finally:
        distributed.teardown()


def train(cfg: DictConfig, trainer: ActiveIdTrainer) -> int:
    main_rank = distributed.is_main()  # the only rank that logs, prints and writes files
    run_dir = Path(cfg.logger.log_dir) / cfg.logger.exp_name
    ckpt_path = Path(cfg.checkpoint_path) if cfg.checkpoint_path else run_dir / "checkpoint.pt"
    if main_rank:
        run_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    if cfg.resume:
        trainer.load_state_dict(load_checkpoint(cfg.resume))
        if main_rank:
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

    last = trainer.total_iterations
    if cfg.collector.run_iterations > 0:
        last = min(last, trainer.iteration + cfg.collector.run_iterations)
    first_metrics = None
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
            if trainer.iteration % cfg.checkpoint.every == 0:
                checkpoint(trainer, ckpt_path)
    bar.close()
    checkpoint(trainer, ckpt_path)
    if not main_rank:
        return 0
    if first_metrics is not None:
        print("            " + "  ".join(f"{k:>12}" for k in SUMMARY))
        print("first iter  " + "  ".join(f"{first_metrics[k]:12.4g}" for k in SUMMARY))
        print("last iter   " + "  ".join(f"{metrics[k]:12.4g}" for k in SUMMARY))
    print(f"iteration {trainer.iteration}, {trainer.frames} frames; checkpoint: {ckpt_path}")
    return 0


def checkpoint(trainer: ActiveIdTrainer, path: Path) -> None:
    """Collective: every rank hands its env state to rank 0, which writes the file (atomically)."""
    state = trainer.state_dict()
    if distributed.is_main():
        save_checkpoint(path, state)
        if trainer.cfg.checkpoint.portable:
            save_checkpoint(path.with_name("weights.pt"), trainer.state_dict(env_state=False))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
