"""Plot a training run's logged scalars and gather them into one table.

    python recipes/plot_run.py runs/ppo_active_id [out=DIR]

Writes ``training_curves.png`` (r_id, identification MSE, PPO losses, steps/s, resets and
non-finite actions, and per-robot errors against env steps; metrics that turned NaN are marked
and listed) and ``scalars.csv`` (a ``frames`` column and one column per metric) into ``out``
(default: the run folder).
"""

from __future__ import annotations

import sys
from pathlib import Path

from activeid.cli import one_line_warnings
from activeid.run_logs import first_nonfinite, plot_run, read_scalars, write_table


def main(argv: list[str]) -> int:
    options = dict(a.split("=", 1) for a in argv if "=" in a)
    folders = [a for a in argv if "=" not in a]
    if len(folders) != 1 or {"-h", "--help"} & set(argv) or set(options) - {"out"}:
        print(__doc__.strip(), file=sys.stderr)
        return 0 if {"-h", "--help"} & set(argv) else 2
    run = Path(folders[0])
    try:
        scalars = read_scalars(run)
        out = Path(options.get("out", run))
        out.mkdir(parents=True, exist_ok=True)
        table = write_table(scalars, out / "scalars.csv")
        figure = plot_run(scalars, out / "training_curves.png")
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {figure} and {table} ({len(scalars)} metrics)")
    bad = first_nonfinite(scalars)
    if bad:
        listed = ", ".join(f"{m} from {f:g}" for m, f in sorted(bad.items(), key=lambda x: x[1]))
        print(f"note: non-finite values logged (env steps): {listed}")
    return 0


if __name__ == "__main__":
    one_line_warnings()
    sys.exit(main(sys.argv[1:]))
