"""A training run's logged scalars, read back: one table and one figure.

The recipe logs through TorchRL's ``CSVLogger``: ``<run>/scalars/<metric>.csv``, one headerless
``frames,value`` row per iteration, per-robot metrics in ``<run>/scalars/<robot>/``. A resumed run
appends to the same files (from an older checkpoint than the last logged rows, it logs those frame
counts again). :func:`read_scalars` reads them all, :func:`write_table` writes them as
one wide CSV with a header (a column per metric, a row per logged frame count) and
:func:`plot_run` draws the curves a person looks at first.
"""

from __future__ import annotations

import bisect
import csv
import math
import warnings
from pathlib import Path

#: Panels of :func:`plot_run`: title -> metrics drawn in it (per-robot ones as ``<robot>/<name>``).
DEFAULT_PANELS: dict[str, tuple[str, ...]] = {
    "identification reward r_id": ("reward_id",),
    "identification MSE (normalized)": ("mse_joint", "mse_general"),
    "PPO losses": ("loss_objective", "loss_critic"),
    "env steps per second": ("steps_per_s",),
    "resets and non-finite actions per iteration": (
        "nan_resets",
        "overflow_resets",
        "nonfinite_actions",
    ),
}
#: Per-robot errors (physical units) drawn one panel each, a line per robot.
ROBOT_PANELS: tuple[str, ...] = (
    "error_total_mass",
    "error_rotor_inertia",
    "error_range",
    "error_nominal_position",
)


def read_scalars(run_dir: str | Path) -> dict[str, tuple[list[float], list[float]]]:
    """Every logged metric of the run in ``run_dir``: name (``"reward_id"``,
    ``"go2/error_total_mass"``) -> (frames, values), frames increasing. Where a run was resumed
    from a checkpoint older than its last logged rows, the frame counts go back in the file; the
    rows logged after the resume replace the earlier ones from that frame count on (the curve of
    the run that went on).

    Raises:
        FileNotFoundError: When ``run_dir`` has no ``scalars`` folder (no CSV-logged run).
    """
    root = Path(run_dir) / "scalars"
    if Path(run_dir).is_file():
        raise FileNotFoundError(
            f"{run_dir} is a file; give the run's folder (the one that holds scalars/)"
        )
    if not root.is_dir():
        raise FileNotFoundError(f"{run_dir} holds no logged scalars ({root} is missing)")
    out = {}
    for path in sorted(root.rglob("*.csv")):
        frames, values = [], []
        with path.open(newline="") as f:
            for line, row in enumerate(csv.reader(f), 1):
                if len(row) != 2:
                    continue
                try:
                    frame, value = float(row[0]), float(row[1])
                except ValueError:
                    warnings.warn(
                        f"{path}:{line}: skipped the unreadable row {row!r} (a run cut off "
                        "while writing it?)",
                        stacklevel=2,
                    )
                    continue
                keep = bisect.bisect_left(frames, frame)
                del frames[keep:], values[keep:]
                frames.append(frame)
                values.append(value)
        out[path.relative_to(root).with_suffix("").as_posix()] = (frames, values)
    return out


def write_table(scalars: dict[str, tuple[list[float], list[float]]], path: str | Path) -> Path:
    """Write ``scalars`` as one CSV: a ``frames`` column, then a column per metric (empty where a
    metric has no value at that frame count). Returns the path."""
    names = sorted(n for n in scalars if n != "frames")  # the recipe logs frames as a metric too
    rows: dict[float, dict[str, float]] = {}
    for name in names:
        for frame, value in zip(*scalars[name], strict=True):
            rows.setdefault(frame, {})[name] = value
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["frames", *names])
        for frame in sorted(rows):
            writer.writerow([int(frame), *(rows[frame].get(n, "") for n in names)])
    return path


def first_nonfinite(scalars: dict[str, tuple[list[float], list[float]]]) -> dict[str, float]:
    """Metric -> the first frame count at which it was logged NaN or infinite (a diverged run:
    a plot leaves such points out without a trace), for the metrics that ever were."""
    return {
        name: next(f for f, v in zip(frames, values, strict=True) if not math.isfinite(v))
        for name, (frames, values) in scalars.items()
        if not all(math.isfinite(v) for v in values)
    }


def plot_run(
    scalars: dict[str, tuple[list[float], list[float]]],
    path: str | Path,
    panels: dict[str, tuple[str, ...]] | None = None,
) -> Path:
    """Draw ``panels`` (title -> metrics; default :data:`DEFAULT_PANELS` plus a panel per
    :data:`ROBOT_PANELS` metric with a line per robot) against env steps into a PNG at ``path``.
    Metrics the run did not log are left out. Points are marked, so that a curve of one
    finite point still shows; where a metric turned NaN or infinite, a dashed line marks the
    frame and its label says so, and the figure's title names the first such metric. Returns
    the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if panels is None:
        robots = sorted({n.split("/", 1)[0] for n in scalars if "/" in n})
        panels = dict(DEFAULT_PANELS)
        for metric in ROBOT_PANELS:
            panels[f"{metric} (physical units)"] = tuple(f"{r}/{metric}" for r in robots)
    panels = {t: [m for m in ms if m in scalars] for t, ms in panels.items()}
    panels = {t: ms for t, ms in panels.items() if ms}
    if not panels:
        raise ValueError("none of the metrics to plot were logged by this run")
    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.2 * rows), squeeze=False)
    bad = first_nonfinite(scalars)
    for ax, (title, metrics) in zip(axes.flat, panels.items(), strict=False):
        for metric in metrics:
            label = metric if metric not in bad else f"{metric} (non-finite from {bad[metric]:g})"
            (line,) = ax.plot(*scalars[metric], marker=".", markersize=3, label=label)
            if metric in bad:
                ax.axvline(bad[metric], color=line.get_color(), linestyle="--", linewidth=1)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("env steps")
        if all(m.split("/")[-1].startswith("error_") for m in metrics):
            ax.set_yscale("log")
        if len(metrics) > 1 or any(m in bad for m in metrics):
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    if bad:
        name = min(bad, key=lambda m: (bad[m], m))
        fig.suptitle(
            f"non-finite values logged: {name} from {bad[name]:g} env steps on "
            f"({len(bad)} metrics in all)",
            color="red",
        )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
