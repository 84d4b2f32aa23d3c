"""Reading a run's logged scalars back (activeid.run_logs)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from activeid.run_logs import first_nonfinite, plot_run, read_scalars, write_table


def test_a_resume_from_an_older_checkpoint_replaces_the_rows_it_logs_again(
    tmp_path: Path,
) -> None:
    """Frames 16..64 logged, then a resume from the checkpoint at 32 logs 48 and 64 again: the
    curve read back is the continued run's, one value per frame count, frames increasing."""
    scalars = tmp_path / "scalars" / "go2"
    scalars.mkdir(parents=True)
    rows = [(16, 1.0), (32, 2.0), (48, 3.0), (64, 4.0), (48, 30.0), (64, 40.0), (80, 50.0)]
    (scalars / "error_range.csv").write_text("".join(f"{f},{v}\n" for f, v in rows))
    (tmp_path / "scalars" / "reward_id.csv").write_text("16,0.5\n32,0.6\n")
    read = read_scalars(tmp_path)
    assert read["go2/error_range"] == ([16, 32, 48, 64, 80], [1.0, 2.0, 30.0, 40.0, 50.0])
    assert read["reward_id"] == ([16, 32], [0.5, 0.6])
    table = write_table(read, tmp_path / "table.csv").read_text().splitlines()
    assert table[0] == "frames,go2/error_range,reward_id"
    assert table[3] == "48,30.0,"


def test_a_folder_without_scalars_or_a_file_is_named_in_the_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="holds no logged scalars"):
        read_scalars(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"")  # the run's checkpoint given for its folder
    with pytest.raises(FileNotFoundError, match="is a file; give the run's folder"):
        read_scalars(tmp_path / "checkpoint.pt")


def test_a_row_cut_off_while_written_is_skipped_with_a_warning_naming_it(tmp_path: Path) -> None:
    """A run killed mid-write leaves a last row like ``96,``: reading the run warns, naming the
    file and line, and keeps every complete row."""
    (tmp_path / "scalars").mkdir()
    (tmp_path / "scalars" / "reward_id.csv").write_text("32,0.5\n64,0.6\n96,\n")
    with pytest.warns(UserWarning, match=r"reward_id.csv:3: skipped the unreadable row"):
        read = read_scalars(tmp_path)
    assert read["reward_id"] == ([32, 64], [0.5, 0.6])
    # plot_run.py shows it as one line, like the training and evaluation recipes.
    script = Path(__file__).resolve().parents[2] / "recipes" / "plot_run.py"
    res = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    lines = res.stderr.splitlines()
    assert any(ln.startswith("warning: ") and "reward_id.csv:3" in ln for ln in lines), lines
    assert "UserWarning" not in res.stderr


def test_a_diverged_run_is_marked_where_its_metrics_turned_non_finite(tmp_path: Path) -> None:
    """NaN or infinite values read back as such; ``first_nonfinite`` gives each such metric's
    first bad frame (plot_run draws a dashed line there and names it in the title), and a run
    whose curves hold one finite point each still plots."""
    (tmp_path / "scalars").mkdir()
    (tmp_path / "scalars" / "reward_id.csv").write_text("16,0.5\n32,nan\n48,nan\n")
    (tmp_path / "scalars" / "loss_critic.csv").write_text("16,1.0\n32,2.0\n48,inf\n")
    (tmp_path / "scalars" / "nan_resets.csv").write_text("16,0\n32,3\n48,0\n")
    read = read_scalars(tmp_path)
    assert first_nonfinite(read) == {"reward_id": 32, "loss_critic": 48}
    figure = plot_run(read, tmp_path / "curves.png")
    assert figure.stat().st_size > 10_000
