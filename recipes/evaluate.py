"""Evaluate a trained identifier on held-out embodiments, against passive baselines.

    python recipes/evaluate.py checkpoint=runs/ppo_active_id/checkpoint.pt \\
        [out=DIR] [eval.num_embodiments=8 ...]

Uses the configuration saved in the checkpoint; ``key=value`` items override it (e.g. ``eval.*``,
``device``). Prints a table (final error per robot and parameter, active vs hold / random / sine)
and writes ``table.txt``, ``final_errors.csv`` (all fields), ``errors_over_time.csv`` and
``identification_errors.png`` into ``out`` (default: beside the checkpoint, ``eval/``).

Each baseline's identifier training is kept in ``out/baselines/<method>.pt`` (every
``checkpoint.every`` iterations and at its end): SIGINT/SIGTERM stop it after the current
iteration (exit status 130/143), and the same command resumes it exactly, also with a larger
``eval.baseline_iterations``; a finished one is not trained again, and one of another budget or
training setting is moved to ``<method>.pt.replaced``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from omegaconf import DictConfig

from activeid.checkpoint import StopRequest, load_run_checkpoint
from activeid.cli import one_line_warnings
from activeid.config import ConfigError, saved_cfg
from activeid.evaluation import (
    METHODS,
    EvalResult,
    evaluate_method,
    train_baseline,
    write_figure,
    write_report,
)
from activeid.training import ActiveIdTrainer, release_memory


def main(argv: list[str]) -> int:
    extra = dict(
        a.split("=", 1) for a in argv if a.split("=", 1)[0] in ("checkpoint", "out", "methods")
    )
    rest = [a for a in argv if a.split("=", 1)[0] not in extra]
    if "checkpoint" not in extra:
        print(
            "usage: evaluate.py checkpoint=PATH [out=DIR] [methods=active,hold,random,sine] "
            "[key=value ...]",
            file=sys.stderr,
        )
        return 2
    try:
        state = load_run_checkpoint(extra["checkpoint"])
        cfg = saved_cfg(state["config"], rest)
    except (ConfigError, FileNotFoundError, Exception) as err:  # one line, no traceback wall
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    if cfg.eval.seed == cfg.seed:
        print(
            "error: eval.seed must differ from the training seed (held-out embodiments)",
            file=sys.stderr,
        )
        return 2
    methods = extra.get("methods", ",".join(METHODS)).split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(
            f"error: unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}",
            file=sys.stderr,
        )
        return 2
    if cfg.eval.baseline_iterations == 0:  # give the baselines' identifiers the active run's budget
        cfg.eval.baseline_iterations = int(state["iteration"])
    budget = {
        m: int(state["iteration"]) if m == "active" else cfg.eval.baseline_iterations
        for m in methods
    }
    out = Path(extra.get("out", Path(extra["checkpoint"]).parent / "eval"))
    results = []
    with StopRequest() as stop:
        for method in methods:
            started = not stop.requested  # a stop during the previous method's evaluation
            trainer = _identifier_of(method, cfg, state, out, stop) if started else None
            if trainer is None:
                where = "while training the identifier of" if started else "before"
                print(
                    f"stopped ({stop.signal.name}) {where} the {method} "
                    f"method, no table written; the baselines' trainings are kept in "
                    f"{out / 'baselines'}: the same command continues",
                    file=sys.stderr,
                )
                return stop.exit_status
            results.append(_evaluated(trainer, cfg, method))
    table = write_report(results, out, budget)

    print(table, flush=True)
    write_figure(results, out / "identification_errors.png")
    print(
        f"wrote {out}/table.txt, final_errors.csv, errors_over_time.csv, identification_errors.png"
    )
    return 0


def _identifier_of(
    method: str, cfg: DictConfig, state: dict, out: Path, stop: StopRequest
) -> ActiveIdTrainer | None:
    """The trainer whose identifier ``method`` is evaluated with: the checkpoint's networks for
    ``active``; for a baseline, its own identifier trained (or resumed: ``out/baselines/``)
    for ``eval.baseline_iterations``; ``None`` when a stop was requested during that training."""
    if method == "active":
        trainer = ActiveIdTrainer(cfg)
        trainer.load_state_dict(state, networks_only=True)
        return trainer
    budget = cfg.eval.baseline_iterations
    print(f"training the {method} baseline's identifier ({budget} iterations)")
    progress = "bar" if cfg.logger.progress_bar else "lines"
    path = out / "baselines" / f"{method}.pt"
    return train_baseline(cfg, method, progress=progress, checkpoint=path, stop=stop)


def _evaluated(trainer: ActiveIdTrainer, cfg: DictConfig, method: str) -> EvalResult:
    """``method``'s errors on the held-out embodiments; frees the trainer's device memory."""
    envs = cfg.eval.num_embodiments * len(cfg.robots)
    print(f"evaluating {method}: one {cfg.env.episode_length_s:g} s episode of {envs} envs")
    start = time.perf_counter()
    result = evaluate_method(trainer, cfg, method, progress=cfg.logger.progress_bar)
    del trainer
    release_memory(cfg.device)  # its envs and graphs, before the next method's are built
    print(f"evaluated {method} ({time.perf_counter() - start:.0f} s)")
    return result


if __name__ == "__main__":
    one_line_warnings()
    sys.exit(main(sys.argv[1:]))
