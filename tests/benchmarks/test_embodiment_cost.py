"""The embodiment-cost benchmark runs end to end and its floor table is what it says it is."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import embodiment_cost  # noqa: E402


def _table_rows(text: str, header_start: str) -> list[list[str]]:
    """Cells of the rows of the markdown table whose header starts with ``header_start``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip().strip("*") for c in line.strip("|").split("|")])
    return rows


def test_floor_table_spreads_the_fixed_stages_cpu_time_over_the_cores(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The floor's last column is its set_const + ground_truth CPU time over the core count, and
    that CPU time is the sum of the two stages' CPU-time cells of the same run."""
    assert embodiment_cost.main(["--num", "256", "--repeat", "1", "--robots", "go2"]) == 0
    out = capsys.readouterr().out
    (cpu,) = _table_rows(out.split("wall-clock time")[0], "| robot | J |")
    stages = dict(zip(embodiment_cost.STAGES, map(float, cpu[2:-1]), strict=True))
    (floor,) = _table_rows(out, "| robot | mj_forward")
    forward, set_const, fixed, spread = map(float, floor[1:])
    assert floor[0] == "go2" and forward > 0 and set_const > 0
    assert fixed == pytest.approx(stages["set_const"] + stages["ground_truth"], abs=0.11)
    assert spread == pytest.approx(fixed / (os.cpu_count() or 1), abs=0.06)
