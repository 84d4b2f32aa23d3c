"""The CPU MuJoCo backend's threads: chunks of envs stepped and recomputed in parallel give the
one-thread results."""

from __future__ import annotations

import pytest
import torch

from activeid.backends import mujoco_cpu
from activeid.backends.mujoco_cpu import MujocoCpuBackend, run_in_chunks
from activeid.robots import get_robot
from activeid.robots.model import load_robot_model


def test_run_in_chunks_covers_every_row_once_and_reraises() -> None:
    seen = []
    run_in_chunks(lambda rows, k: seen.extend((i, k) for i in rows), 300, threads=3)
    assert sorted(i for i, _ in seen) == list(range(300))
    assert {k for _, k in seen} == {0, 1, 2}

    def fail(rows: range, k: int) -> None:
        if k == 1:
            raise ValueError("chunk 1")

    with pytest.raises(ValueError, match="chunk 1"):
        run_in_chunks(fail, 300, threads=3)


@pytest.mark.parametrize(
    ("value", "expected"), [("3", 3), (" 2 ", 2), ("0", 1), ("", None), ("four", None)]
)
def test_default_threads_follows_omp_num_threads(
    monkeypatch, value: str, expected: int | None
) -> None:
    """OMP_NUM_THREADS, at least 1, where it holds a count; the CPU count where it does not."""
    monkeypatch.setattr(mujoco_cpu, "_CPU_COUNT", 7)
    monkeypatch.setenv("OMP_NUM_THREADS", value)
    assert mujoco_cpu.default_threads() == (7 if expected is None else expected)
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert mujoco_cpu.default_threads() == 7


def test_threaded_steps_equal_one_thread(monkeypatch) -> None:
    """20 control steps of 12 envs under random targets, bitwise the same in one thread and in
    three (12 envs, at least 4 per thread; the CPU count is set to 6, so that a machine with fewer
    cores runs the same chunks)."""
    robot = load_robot_model(get_robot("go2"))
    gen = torch.Generator().manual_seed(0)
    ctrls = [
        torch.rand(12, robot.mjmodel.nu, generator=gen, dtype=torch.float64) for _ in range(20)
    ]
    runs = []
    for cores in (1, 6):
        monkeypatch.setattr(mujoco_cpu, "default_threads", lambda cores=cores: cores)
        monkeypatch.setattr(mujoco_cpu, "_CPU_COUNT", 6)
        backend = MujocoCpuBackend(robot.mjmodel, 12)
        states = []
        for ctrl in ctrls:
            backend.step(ctrl, 4)
            states.append(torch.cat([backend.qpos, backend.qvel, backend.actuator_force], -1))
        runs.append(torch.stack(states))
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0][0], runs[0][-1])


def test_a_diverged_env_reads_nan_until_its_reset() -> None:
    """An env whose step raised MuJoCo's bad-state warning reads NaN positions at that step and
    every later one (MuJoCo itself quietly puts it back at the model's default pose), until the
    env is reset; the other env stays finite; a snapshot keeps the flag."""
    robot = load_robot_model(get_robot("go2"))
    backend = MujocoCpuBackend(robot.mjmodel, 2)
    qpos = backend.qpos.clone()
    qpos[:, 2], qpos[:, 3] = 0.4, 1.0
    qvel = torch.zeros(2, backend.nv, dtype=torch.float64)
    qvel[0] = 1e12
    everyone = torch.ones(2, dtype=torch.bool)
    backend.reset(everyone, qpos, qvel)
    ctrl = torch.zeros(2, backend.nu, dtype=torch.float64)
    for _ in range(3):
        backend.step(ctrl, 4)
        assert backend.qpos[0].isnan().all() and backend.qpos[1].isfinite().all()
    snapshot = backend.get_state()
    backend.reset(everyone, qpos, torch.zeros_like(qvel))
    backend.step(ctrl, 4)
    assert backend.qpos.isfinite().all()
    backend.set_state(snapshot)
    assert backend.qpos[0].isnan().all() and backend.qpos[1].isfinite().all()
