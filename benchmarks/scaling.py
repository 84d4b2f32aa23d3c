"""Multi-GPU scaling of the training recipe under torchrun: env steps/s at 1, 2, 4 and 8 GPUs.

For each process count P (one process per GPU, NCCL; or CPU processes with gloo) it runs, for a
fixed number of iterations,

    torchrun --standalone --nproc_per_node=P recipes/ppo_active_id.py backend=warp \\
        env.num_envs=<P x envs_per_gpu> collector.run_iterations=<K> ...

reads the per-iteration ``steps_per_s`` the recipe logged (CSV: frames of all ranks per iteration
over the iteration's collect + update time, averaged over the ranks), drops the first ``--warmup``
iterations (kernel compilation, graph capture, allocator) and prints a markdown table and one line
per process count:

    summary: card=<name> procs=<P> envs=<total> steps_per_s=<x> speedup=<x/x1> efficiency=<x/(P*x1)>

Weak scaling by default (``--envs-per-gpu`` envs on every GPU, the paper's 4096); ``--total-envs``
keeps the total fixed instead (strong scaling). The efficiency needs the one-process figure: run
P=1 in the same call, or pass ``--baseline`` measured earlier on the same card.

    python benchmarks/scaling.py                               # P = 1 2 4 8 (up to the GPU count)
    python benchmarks/scaling.py --procs 4 8 --baseline 23600  # 1-GPU steps/s of an earlier call
    python benchmarks/scaling.py --backend mujoco --device cpu --procs 1 2 --envs-per-gpu 4 \\
        --iterations 3 collector.rollout_steps=16               # CPU / gloo smoke run

Every run gets ``OMP_NUM_THREADS=1`` unless it is set (torchrun sets it only for P > 1, which
would make the one-process baseline differ), and the NCCL variables of
:data:`activeid.distributed.NCCL_ENV`.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

from activeid.distributed import NCCL_ENV

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "ppo_active_id.py"


def run(procs: int, args: argparse.Namespace) -> dict:
    """One torchrun of the recipe; returns steps/s (mean over the measured iterations)."""
    envs = args.total_envs or procs * args.envs_per_gpu
    name = f"scaling_{procs}"
    shutil.rmtree(Path(args.log_dir) / name, ignore_errors=True)
    overrides = [
        f"backend={args.backend}",
        f"device={args.device}",
        f"env.num_envs={envs}",
        f"collector.run_iterations={args.iterations}",
        f"checkpoint.every={args.iterations + 1}",
        "logger.backend=csv",
        f"logger.log_dir={args.log_dir}",
        f"logger.exp_name={name}",
        "logger.progress_bar=false",
        *args.overrides,
    ]
    launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}"]
    cmd = [sys.executable, *launcher, str(RECIPE), *overrides]
    env = dict(os.environ)
    for key, value in {**NCCL_ENV, "OMP_NUM_THREADS": "1"}.items():
        env.setdefault(key, value)
    t0 = time.perf_counter()
    res = subprocess.run(
        cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=args.timeout
    )
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        tail = f"{res.stdout[-2000:]}\n{res.stderr[-4000:]}"
        raise RuntimeError(f"procs={procs} failed (exit {res.returncode}):\n{tail}")
    rows = (Path(args.log_dir) / name / "scalars" / "steps_per_s.csv").read_text().split()
    values = [float(r.split(",")[1]) for r in rows if r and r[0].isdigit()]
    measured = values[args.warmup :] or values[-1:]
    return {
        "procs": procs,
        "envs": envs,
        "steps_per_s": sum(measured) / len(measured),
        "iterations": len(measured),
        "wall_s": wall,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--procs", type=int, nargs="+", default=[1, 2, 4, 8], help="process (GPU) counts"
    )
    p.add_argument(
        "--envs-per-gpu", type=int, default=4096, help="weak scaling: envs on every process"
    )
    p.add_argument(
        "--total-envs", type=int, default=0, help="strong scaling: this many envs in total"
    )
    p.add_argument(
        "--iterations", type=int, default=3, help="iterations per run (including warm-up)"
    )
    p.add_argument("--warmup", type=int, default=1, help="first iterations left out of the mean")
    p.add_argument(
        "--baseline", type=float, default=0.0, help="1-process steps/s from an earlier call"
    )
    p.add_argument("--backend", default="warp")
    p.add_argument("--device", default="cuda")
    p.add_argument("--log-dir", default="/tmp/activeid_scaling")
    p.add_argument("--timeout", type=int, default=540, help="seconds per run")
    p.add_argument("overrides", nargs="*", help="extra recipe key=value items")
    args = p.parse_args()

    card = "cpu"
    procs = sorted(set(args.procs))
    if args.device.startswith("cuda"):
        card = torch.cuda.get_device_name(0).replace(" ", "")
        available = torch.cuda.device_count()
        skipped = [n for n in procs if n > available]
        procs = [n for n in procs if n <= available]
        if skipped:
            print(f"skipping procs={skipped}: only {available} GPU(s)")
    results = []
    for n in procs:
        r = run(n, args)
        results.append(r)
        print(
            f"procs={n}: {r['steps_per_s']:.1f} steps/s over {r['iterations']} iteration(s), "
            f"{r['wall_s']:.0f} s with start-up",
            flush=True,
        )
    base = next((r["steps_per_s"] for r in results if r["procs"] == 1), args.baseline)
    mode = "strong" if args.total_envs else "weak"
    print(
        f"\n{mode} scaling, card {card}, backend {args.backend}, {args.iterations} iterations "
        f"({args.warmup} warm-up) per run, overrides: {' '.join(args.overrides) or 'none'}\n"
    )
    print("| procs | envs (total) | steps/s | speedup | efficiency |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    for r in results:
        speedup = r["steps_per_s"] / base if base else float("nan")
        r["speedup"], r["efficiency"] = speedup, speedup / r["procs"]
        print(
            f"| {r['procs']} | {r['envs']} | {r['steps_per_s']:.1f} | {speedup:.2f} "
            f"| {r['efficiency']:.2f} |"
        )
    print()
    for r in results:
        print(
            f"summary: card={card} procs={r['procs']} envs={r['envs']} "
            f"steps_per_s={r['steps_per_s']:.1f} speedup={r['speedup']:.3f} "
            f"efficiency={r['efficiency']:.3f}"
        )


if __name__ == "__main__":
    main()
