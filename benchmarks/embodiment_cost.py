"""Cost of one randomized embodiment on the CPU, per stage, for every registered robot.

Stages (each timed over a batch of ``--num`` embodiments and reported per embodiment):

* ``sample``: :meth:`EmbodimentSampler.sample` (torch, batched);
* ``model_fields``: :meth:`EmbodimentSample.model_fields` (torch, batched);
* ``apply`` = ``write`` + ``set_const``: the CPU backend's ``write_fields`` (one torch -> numpy
  conversion per batch, then :func:`write_model_fields` into each env's own ``MjModel``), then
  ``MujocoCpuBackend.recompute_constants`` (``mj_setConst`` over the envs in one thread per
  core; MuJoCo releases the GIL);
* ``ground_truth``: :meth:`GroundTruth.compute` (Pinocchio, a loop over embodiments);
* ``describe``: :func:`activeid.descriptions.describe` (torch, batched).

A last table gives the floor the prescribed tools set: ``mj_setConst`` and ``mj_forward`` of the
nominal model in one thread, and the CPU time of the two stages that cannot shrink without dropping
``mj_setConst`` or Pinocchio (``set_const`` + ``ground_truth``) spread over every core, the least
wall-clock time they can take together.

Usage::

    python benchmarks/embodiment_cost.py --num 4096 [--robots go2 g1] [--repeat 3] [--profile]

The tables are markdown, in CPU time of this (single-threaded) process and in wall-clock time;
the best of ``--repeat`` runs is reported for each stage. On a shared machine the CPU time is the
fairer figure (wall-clock time also counts the time other processes held the cores).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import time
from collections.abc import Callable
from typing import Any

import mujoco
import torch

from activeid.backends.mujoco_cpu import MujocoCpuBackend
from activeid.descriptions import describe
from activeid.ground_truth import GroundTruth
from activeid.randomization import EmbodimentSampler
from activeid.robots import ROBOT_NAMES, get_robot
from activeid.robots.model import RobotModel, load_robot_model

STAGES = ("sample", "model_fields", "write", "set_const", "ground_truth", "describe")
TARGET_US = 100.0


def _timed(fn: Callable[[], Any]) -> tuple[tuple[float, float], Any]:
    """((wall, cpu) seconds, result) of ``fn()``; cpu is this process's CPU time."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return (time.perf_counter() - t, time.process_time() - c), out


def _write(backend: MujocoCpuBackend, fields: dict[str, torch.Tensor]) -> None:
    backend.write_fields(fields, recompute=False)


def bench_robot(
    robot: RobotModel, num: int, repeat: int, profile: bool
) -> dict[str, tuple[float, float]]:
    """(wall, cpu) seconds per embodiment of each stage (best of ``repeat``) for one robot."""
    sampler = EmbodimentSampler(robot)
    gt = GroundTruth(robot)
    backend = MujocoCpuBackend(robot.mjmodel, num)
    best: dict[str, tuple[float, float]] = {}
    for r in range(repeat):
        gen = torch.Generator().manual_seed(r)
        times: dict[str, tuple[float, float]] = {}
        times["sample"], sample = _timed(lambda gen=gen: sampler.sample(num, gen))
        times["model_fields"], fields = _timed(lambda sample=sample: sample.model_fields(robot))
        times["write"], _ = _timed(lambda fields=fields: _write(backend, fields))
        times["set_const"], _ = _timed(backend.recompute_constants)
        times["ground_truth"], truth = _timed(lambda sample=sample: gt.compute(sample))
        times["describe"], _ = _timed(
            lambda sample=sample, truth=truth: describe(robot, sample, truth)
        )
        for k, (wall, cpu) in times.items():
            old = best.get(k, (float("inf"), float("inf")))
            best[k] = (min(old[0], wall / num), min(old[1], cpu / num))
    if profile:
        sample = sampler.sample(num, torch.Generator().manual_seed(0))
        fields = sample.model_fields(robot)
        for stage, fn in (
            ("write", lambda: _write(backend, fields)),
            ("ground_truth", lambda: gt.compute(sample)),
        ):
            prof = cProfile.Profile()
            prof.runcall(fn)
            print(f"\n### profile of {stage} ({robot.name}, N={num}): top by total time\n")
            pstats.Stats(prof).sort_stats("tottime").print_stats(8)
    return best


def mujoco_call_us(robot: RobotModel, repeat: int = 2000) -> dict[str, float]:
    """Microseconds per call of ``mj_setConst`` and ``mj_forward`` on ``robot``'s nominal model,
    in this thread (best of three runs of ``repeat`` calls)."""
    m = robot.mjmodel
    d = mujoco.MjData(m)
    out = {}
    for name, fn in (("set_const", mujoco.mj_setConst), ("forward", mujoco.mj_forward)):
        fn(m, d)
        runs = []
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(repeat):
                fn(m, d)
            runs.append((time.perf_counter() - t) / repeat * 1e6)
        out[name] = min(runs)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the markdown table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=4096, help="embodiments per batch (default 4096)")
    p.add_argument("--robots", nargs="+", default=list(ROBOT_NAMES), choices=ROBOT_NAMES)
    p.add_argument("--repeat", type=int, default=3, help="runs per robot; the best is reported")
    # One intra-op thread: on a 2-core box shared with the simulator, torch's thread pool costs
    # more in synchronization than it gains on these small (N x B x 3) tensors.
    p.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (default 1; 0: torch's)"
    )
    p.add_argument(
        "--profile", action="store_true", help="print a cProfile of write and ground_truth"
    )
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    rows = []
    for name in args.robots:
        robot = load_robot_model(get_robot(name))
        rows.append((robot, bench_robot(robot, args.num, args.repeat, args.profile)))

    print(
        f"\nMachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"(torch threads {torch.get_num_threads()}), {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, torch {torch.__version__}, "
        f"mujoco {mujoco.__version__}"
    )
    print(
        f"N = {args.num} per batch, best of {args.repeat} per stage; load average "
        f"{os.getloadavg()[0]:.1f} (other processes share the CPUs: CPU time is the fairer)\n"
    )
    for col, title in ((1, "CPU time"), (0, "wall-clock time")):
        print(f"{title}, microseconds per embodiment:\n")
        print("| robot | J | " + " | ".join(STAGES) + " | **total** |")
        print("|---|---:|" + "---:|" * (len(STAGES) + 1))
        for robot, t in rows:
            total = sum(t[s][col] for s in STAGES) * 1e6
            cells = " | ".join(f"{t[s][col] * 1e6:.1f}" for s in STAGES)
            flag = "" if total <= TARGET_US else " (over)"
            print(f"| {robot.name} | {robot.num_joints} | {cells} | **{total:.1f}**{flag} |")
        print()
    cores = os.cpu_count() or 1
    print(f"Floor of the prescribed tools, microseconds ({cores} cores):\n")
    print(
        "| robot | mj_forward (nominal, 1 thread) | mj_setConst (nominal, 1 thread) "
        f"| set_const + ground_truth CPU time | the same over {cores} cores |"
    )
    print("|---|---:|---:|---:|---:|")
    for robot, t in rows:
        calls = mujoco_call_us(robot)
        fixed = (t["set_const"][1] + t["ground_truth"][1]) * 1e6
        print(
            f"| {robot.name} | {calls['forward']:.1f} | {calls['set_const']:.1f} | {fixed:.1f} "
            f"| {fixed / cores:.1f} |"
        )
    print(f"\nTarget: {TARGET_US:.0f} us per embodiment in total.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
