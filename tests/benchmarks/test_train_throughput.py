"""The training benchmark's handling of an env count that does not fit in device memory."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import train_throughput  # noqa: E402


def _row(num_envs: int) -> dict[str, float]:
    figures = ("end_to_end", "collect_sps", "env_sps", "physics_sps")
    times = ("t_physics", "t_glue", "t_inference", "t_reward", "t_gae", "t_update")
    return {"envs": num_envs, **dict.fromkeys(figures + times, 1.0)}


def _fake_measure(failing: BaseException):
    def measure(cfg_args: list[str], iterations: int, physics_steps: int) -> dict[str, float]:
        n = int(next(a for a in cfg_args if a.startswith("env.num_envs=")).split("=")[1])
        if n == 16:
            raise failing
        return _row(n)

    return measure


@pytest.mark.parametrize(
    "error",
    [
        torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"),
        RuntimeError("Failed to allocate 1073741824 bytes on device 'cuda:0'"),
    ],
)
def test_out_of_memory_gives_a_row_and_the_next_count_runs(monkeypatch, capsys, error) -> None:
    monkeypatch.setattr(train_throughput, "measure", _fake_measure(error))
    train_throughput.main(["--backend", "mujoco", "--device", "cpu", "--num-envs", "16", "8"])
    out = capsys.readouterr().out
    assert "| 16 | out of memory" in out
    assert "summary: card=" in out and "envs=16 out_of_memory=1" in out
    assert "envs=8 end_to_end_steps_per_s=1.0" in out


def test_other_runtime_errors_propagate(monkeypatch) -> None:
    monkeypatch.setattr(train_throughput, "measure", _fake_measure(RuntimeError("bad config")))
    with pytest.raises(RuntimeError, match="bad config"):
        train_throughput.main(["--backend", "mujoco", "--device", "cpu", "--num-envs", "16"])
