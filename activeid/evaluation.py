"""Held-out evaluation of identification: active policy vs passive baselines.

Every method is run on the *same* held-out embodiments (a fresh env seeded with ``eval.seed``,
disjoint from the training seed, ``eval.num_embodiments`` envs per robot) for one full episode. At
each step the identifier's estimate is compared with the truth in physical units; an env's record
ends when its first episode does (a fall ends it early; the last estimate counts as its final one).

Methods:

* ``active``: the trained policy and identifier from the checkpoint; the policy's actions are
  sampled from its action distribution, as in training (the data its identifier learned
  from), not its mean;
* ``hold``: hold the nominal pose (a = 0);
* ``random``: uniform random actions in [-1, 1];
* ``sine``: a per-joint chirp excitation (0.5 amplitude, random phases, frequency sweeping linearly
  from 0.2 x to 2 x ``eval.sine_frequency_hz`` over the episode).

Each passive baseline trains its own identifier on its own data (``eval.baseline_iterations``
identifier-only iterations on the training distribution) before it is evaluated, so the
comparison is between *behaviours*, not between a trained and an untrained estimator.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from omegaconf import DictConfig
from tqdm import tqdm

from activeid import keys
from activeid.checkpoint import StopRequest, load_checkpoint, save_checkpoint
from activeid.config import changed_keys
from activeid.descriptions import GENERAL_SLICES, GENERAL_UNITS, JOINT_SLICES, JOINT_UNITS
from activeid.training import (
    INFERENCE_BATCH,
    ActiveIdTrainer,
    make_env_from_cfg,
    rollout_field_errors,
)

PAPER_JOINT = (
    "rotor_inertia",
    "range",
    "nominal_position",
    "max_torque",
    "max_velocity",
    "damping",
    "stiction",
)
PAPER_GENERAL = ("total_mass", "dimensions", "trunk_com")
METHODS = ("active", "hold", "random", "sine")


@dataclass
class EvalResult:
    """Identification errors of one method on the held-out embodiments.

    Attributes:
        method: The method's name.
        robot_names: Robot of each env block, in env order.
        robot_id: ``(N,)`` robot index of each env.
        errors: Field name -> ``(N, T)`` mean absolute error (physical units) over time.
        valid: ``(N, T)`` bool: the step belongs to the env's first episode.
    """

    method: str
    robot_names: tuple[str, ...]
    robot_id: torch.Tensor
    errors: dict[str, torch.Tensor]
    valid: torch.Tensor

    def final(self) -> dict[str, torch.Tensor]:
        """Field -> ``(N,)`` error at the last valid step of each env's episode."""
        last = (self.valid.long().cumsum(1) == self.valid.long().sum(1, keepdim=True)) & self.valid
        idx = last.float().argmax(1)
        return {k: v.gather(1, idx[:, None])[:, 0] for k, v in self.errors.items()}

    def per_robot_final(self) -> dict[str, dict[str, float]]:
        """Robot -> field -> mean final error over that robot's envs."""
        fin = self.final()
        return {
            name: {k: float(v[self.robot_id == r].mean()) for k, v in fin.items()}
            for r, name in enumerate(self.robot_names)
        }

    def per_robot_over_time(self) -> dict[str, dict[str, torch.Tensor]]:
        """Robot -> field -> ``(T,)`` mean error over the envs still in their first episode."""
        out = {}
        for r, name in enumerate(self.robot_names):
            sel = self.robot_id == r
            v = self.valid[sel].float()
            out[name] = {
                k: (e[sel] * v).sum(0) / v.sum(0).clamp_min(1) for k, e in self.errors.items()
            }
        return out


@torch.no_grad()
def evaluate_method(
    trainer: ActiveIdTrainer, cfg: DictConfig, method: str, progress: bool = False
) -> EvalResult:
    """Run one method's networks on a fresh held-out env for one episode and record errors
    (``progress``: with a progress bar over the episode's steps)."""
    env = make_env_from_cfg(
        _with_envs(cfg, cfg.eval.num_embodiments * len(cfg.robots)), seed=cfg.eval.seed
    )
    trainer.use_env(env)
    trainer.actions = "policy" if method == "active" else method
    with tqdm(
        total=env.max_episode_steps,
        desc=f"{method} episode",
        unit="step",
        disable=not progress,
        dynamic_ncols=True,
    ) as bar:
        traj = trainer.collect(env.max_episode_steps, progress=bar.update)
    # The estimate after step t is the identifier's output on o_{t+1} (the collection carries only
    # its GRU state; the reward module evaluates the heads on the "next" observations).
    trainer.reward(traj)
    nxt = traj.get("next")
    errors = {
        field: e.cpu()
        for field, e in rollout_field_errors(
            nxt, INFERENCE_BATCH, trainer.prediction_keys()
        ).items()
    }
    done = traj.get(("next", keys.DONE))[..., 0]
    # A step is valid while no earlier step of the env ended an episode.
    valid = (done.long().cumsum(1) - done.long()) == 0
    return EvalResult(method, env.robot_names, env.robot_id.cpu(), errors, valid.cpu())


def _with_envs(cfg: DictConfig, num_envs: int) -> DictConfig:
    from omegaconf import OmegaConf

    c = OmegaConf.to_container(cfg, resolve=True)
    c["env"]["num_envs"] = num_envs
    return OmegaConf.create(c)


def train_baseline(
    cfg: DictConfig,
    method: str,
    progress: Literal["bar", "lines"] | None = None,
    checkpoint: Path | None = None,
    stop: StopRequest | None = None,
) -> ActiveIdTrainer | None:
    """A fresh identifier trained on data from a passive excitation (identifier-only PPO loop)
    for ``cfg.eval.baseline_iterations`` iterations.

    Args:
        cfg: The evaluated run's configuration, with the ``eval`` overrides.
        method: The passive excitation (``hold``, ``random`` or ``sine``).
        progress: A progress bar, a line per iteration (for log files), or nothing.
        checkpoint: Where to keep the training, so that a long budget survives a stop: written
            atomically every ``checkpoint.every`` iterations and at the end, and resumed exactly
            when the file holds this method's training under the same configuration (folders,
            logging, checkpointing and the evaluation's own keys aside) and at most the budget's
            iterations (``eval.baseline_iterations`` may have grown). A file that cannot be
            resumed is moved to ``<name>.replaced``, with the reason printed.
        stop: A :class:`~activeid.checkpoint.StopRequest`: a requested stop ends the training
            after the current iteration, with ``checkpoint`` written.

    Returns:
        The trainer, or ``None`` when ``stop`` ended the training before its budget.
    """
    budget = cfg.eval.baseline_iterations
    trainer = ActiveIdTrainer(cfg, actions=method)
    if checkpoint is not None and checkpoint.exists():
        try:
            state = load_checkpoint(checkpoint)
            why = _why_not_resumed(state, trainer, budget)
        except (ValueError, FileNotFoundError) as err:
            why = str(err)
        if why is None:
            trainer.load_state_dict(state)
            print(f"  {method}: resumed from {checkpoint} at iteration {trainer.iteration}")
        else:
            kept = checkpoint.replace(checkpoint.with_name(checkpoint.name + ".replaced"))
            print(f"  {method}: not resuming {checkpoint} ({why}); moved to {kept}")
    bar = tqdm(
        total=budget,
        initial=trainer.iteration,
        desc=f"{method} baseline",
        unit="iteration",
        disable=progress != "bar",
        dynamic_ncols=True,
    )
    saved = trainer.iteration  # the iteration the checkpoint file holds, if any
    while trainer.iteration < budget and not (stop is not None and stop.requested):
        metrics = trainer.iteration_step()
        errors = {k: f"{metrics[k]:.4f}" for k in ("mse_joint", "mse_general")}
        bar.update()
        bar.set_postfix(errors)
        if progress == "lines":
            listed = " ".join(f"{k}={v}" for k, v in errors.items())
            print(f"  {method} iteration {trainer.iteration}: {listed}")
        if checkpoint is not None and trainer.iteration % cfg.checkpoint.every == 0:
            save_checkpoint(checkpoint, trainer.state_dict())
            saved = trainer.iteration
    bar.close()
    if checkpoint is not None and saved != trainer.iteration:
        save_checkpoint(checkpoint, trainer.state_dict())
    return trainer if trainer.iteration >= budget else None


def _why_not_resumed(state: dict, trainer: ActiveIdTrainer, budget: int) -> str | None:
    """Why a baseline checkpoint does not continue ``trainer``'s training (``None``: it does):
    another excitation, more iterations than ``budget``, or a setting that changes the training
    (:func:`~activeid.config.changed_keys`, plus the sine baseline's frequency)."""
    if state.get("actions") != trainer.actions:
        return f"it holds the {state.get('actions')} baseline's training"
    if int(state.get("iteration", 0)) > budget:
        return (
            f"it holds {int(state['iteration'])} iterations, more than "
            f"eval.baseline_iterations={budget}"
        )
    saved = state.get("config", {})
    changes = [
        c
        for c in changed_keys(saved, trainer.cfg)
        if not c.startswith("collector.run_iterations ")  # chunking, not what is trained
    ]
    sine = saved.get("eval", {}).get("sine_frequency_hz")
    if sine != trainer.cfg.eval.sine_frequency_hz:
        changes.append(f"eval.sine_frequency_hz ({sine} -> {trainer.cfg.eval.sine_frequency_hz})")
    return f"settings differ: {', '.join(changes)}" if changes else None


def write_report(
    results: list[EvalResult], out: Path, iterations: dict[str, int] | None = None
) -> str:
    """Write the CSVs and ``table.txt`` into ``out``; return the table (the figure is
    :func:`write_figure`, drawn after the table is printed, so a run cut short keeps the table).

    Args:
        results: One :class:`EvalResult` per method.
        out: Output folder.
        iterations: Method -> training iterations its identifier had (printed above the table).
    """
    out.mkdir(parents=True, exist_ok=True)
    finals = {r.method: r.per_robot_final() for r in results}
    robots = results[0].robot_names
    methods = [r.method for r in results]
    with open(out / "final_errors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["robot", "field", "unit", *methods])
        for robot in robots:
            for field in (*JOINT_SLICES, *GENERAL_SLICES):
                unit = JOINT_UNITS.get(field) or GENERAL_UNITS.get(field)
                w.writerow(
                    [robot, field, unit, *(f"{finals[m][robot][field]:.6g}" for m in methods)]
                )
    with open(out / "errors_over_time.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "robot", "field", "step", "error"])
        for r in results:
            for robot, fields in r.per_robot_over_time().items():
                for field, series in fields.items():
                    for t in range(0, len(series), 10):
                        w.writerow([r.method, robot, field, t, f"{float(series[t]):.6g}"])
    lines = []
    if iterations:
        lines.append(
            "identifier training iterations: "
            + ", ".join(f"{m} {n}" for m, n in iterations.items())
        )
        if len(set(iterations.values())) > 1:
            lines.append(
                "note: the identifiers trained for different numbers of iterations, so the "
                "errors compare budgets as well as behaviours (eval.baseline_iterations=0 gives "
                "every baseline the evaluated run's)"
            )
        lines.append(
            "final identification error (mean absolute, physical units), held-out embodiments"
        )
    header = f"{'robot':<9} {'parameter':<17} {'unit':<9}" + "".join(f"{m:>11}" for m in methods)
    lines.append(header)
    lines.append("-" * len(header))
    for robot in robots:
        for field in (*PAPER_JOINT, *PAPER_GENERAL):
            unit = JOINT_UNITS.get(field) or GENERAL_UNITS.get(field)
            lines.append(
                f"{robot:<9} {field:<17} {unit:<9}"
                + "".join(f"{finals[m][robot][field]:11.4g}" for m in methods)
            )
    table = "\n".join(lines)
    (out / "table.txt").write_text(table + "\n")
    return table


def write_figure(results: list[EvalResult], path: Path) -> None:
    """Bar chart like the paper's Fig. 2 (joint-level errors on top, general below, one column
    per robot, one bar per method) at ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = results[0].robot_names
    # At least ~7 inches wide: the title must fit above a single robot's column too.
    width_in = max(4.2 * len(robots), 7.0)
    fig, axes = plt.subplots(2, len(robots), figsize=(width_in, 7), squeeze=False)
    width = 0.8 / len(results)
    for col, robot in enumerate(robots):
        for row, fields in enumerate((PAPER_JOINT, PAPER_GENERAL)):
            ax = axes[row, col]
            for k, r in enumerate(results):
                fin = r.per_robot_final()[robot]
                ax.bar(
                    [i + k * width for i in range(len(fields))],
                    [fin[f] for f in fields],
                    width,
                    label=r.method,
                )
            units = [JOINT_UNITS.get(f) or GENERAL_UNITS.get(f) for f in fields]
            ax.set_xticks([i + 0.4 - width / 2 for i in range(len(fields))])
            ax.set_xticklabels(
                [f"{f}\n[{u}]" for f, u in zip(fields, units, strict=True)],
                rotation=45,
                ha="right",
                fontsize=7,
            )
            ax.set_yscale("log")
            ax.set_title(f"{robot}: {'joint-level' if row == 0 else 'general'}")
            if row == 0 and col == 0:
                ax.legend(fontsize=7)
    fig.suptitle("Identification error at the end of the episode (held-out embodiments)", wrap=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
