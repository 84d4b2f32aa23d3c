"""End-to-end training throughput of the recipe, with its time split, against the physics limit.

For each env count: end-to-end env steps/s of ``ActiveIdTrainer.iteration_step`` (collect -> r_id
-> GAE -> PPO + identification epochs; un-instrumented pass), then an instrumented pass that splits
one iteration into physics (``LeggedEnv.step_physics``: every robot's decimated step), env glue
(the rest of the env step: observations, terminations, resets, TorchRL plumbing), policy +
identifier inference, r_id, GAE and the PPO/identifier update (synchronized timers), and the
physics-only steps/s of the same randomized models (``step_physics`` alone with the same
decimation, graph replay on CUDA). Prints a markdown table, the card's name, peak memory
(torch's, over the timed iterations: the warm-up's graph captures and the instrumented pass are
left out), the memory held after each timed iteration (on CUDA; "growth" is the last minus the
first, which a long ``--iterations`` run should keep at ~0), and the rollout's steps/s in the
un-instrumented pass (env and inference up to one synchronization at the rollout's end, without
the instrumented pass's per-piece ones: what asynchronous work gains shows there), what the
instrumented pass's rollout holds per frame (its largest entries), and one line per configuration:

    summary: card=<gpu name without spaces> envs=<N> \
end_to_end_steps_per_s=<x> env_over_physics=<ratio>

``env_over_physics`` is the env's throughput during collection (physics + glue) over physics-only.
An env count that runs out of device memory gets a row saying so, with what torch held at most
before the failed allocation (and ``out_of_memory=1`` in its summary line); the next count runs.

    python benchmarks/train_throughput.py --num-envs 4096 8192 16384            # on the GPU
    python benchmarks/train_throughput.py --backend mujoco --device cpu --num-envs 8 --iterations 1
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from timing import RECIPE_CONFIG, card_name, print_profile, sync

from activeid.actuation import joint_targets
from activeid.config import load_cfg
from activeid.training import ActiveIdTrainer, release_memory


class _Timer:
    """Accumulates synchronized wall time of wrapped calls."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.total = 0.0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            sync(self.device)
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            sync(self.device)
            self.total += time.perf_counter() - t
            return out

        return timed


def _phase(label: str, since: float) -> None:
    """Print how long a phase took (flushed: a run cut short still shows where it was)."""
    print(f"  {label} in {time.perf_counter() - since:.1f} s", flush=True)


def physics_only(trainer: ActiveIdTrainer, steps: int) -> float:
    """Control steps/s of the backends alone (same models, same decimation, random targets, the
    robots on the env's CUDA streams: ``LeggedEnv.step_physics`` without the rest of the step)."""
    env, dev = trainer.base_env, trainer.device
    action = 2 * torch.rand(env.num_envs, env.max_joints, device=dev) - 1
    target = joint_targets(action, env.q_nominal, env.action_scale)
    env.step_physics(target)  # warm-up (graph capture)
    sync(dev)
    t = time.perf_counter()
    for _ in range(steps):
        env.step_physics(target)
    sync(dev)
    return env.num_envs * steps / (time.perf_counter() - t)


def storage_per_frame(batch: TensorDictBase, top: int = 4) -> tuple[float, list[tuple[str, float]]]:
    """KB per frame that a ``(N, T)`` rollout holds (each storage counted once: stride-0 views
    and entries shared between the root and ``"next"`` cost what they hold), and its ``top``
    largest entries as ``(key, KB per frame)``."""
    frames = batch.numel()
    storages: dict[int, tuple[int, str]] = {}
    for key, value in batch.items(include_nested=True, leaves_only=True):
        storage = value.untyped_storage()
        name = "/".join(key) if isinstance(key, tuple) else key
        storages.setdefault(storage.data_ptr(), (storage.nbytes(), name))
    total = sum(nbytes for nbytes, _ in storages.values()) / frames / 1024
    largest = sorted(storages.values(), key=lambda entry: -entry[0])[:top]
    return total, [(name, nbytes / frames / 1024) for nbytes, name in largest]


def measure(cfg_args: list[str], iterations: int, physics_steps: int) -> dict[str, float]:
    """Benchmark one configuration; returns the figures of one table row."""
    start = time.perf_counter()
    cfg = load_cfg(RECIPE_CONFIG, cfg_args)
    if torch.device(cfg.device).type == "cuda":  # an out-of-memory row reports this count's peak
        torch.cuda.reset_peak_memory_stats(cfg.device)
    trainer = ActiveIdTrainer(cfg)
    dev = trainer.device
    _phase(f"envs={cfg.env.num_envs}: env and trainer built", start)
    t = time.perf_counter()
    trainer.iteration_step()  # warm-up: kernel compilation, graph capture, allocator
    sync(dev)
    _phase(f"envs={cfg.env.num_envs}: warm-up iteration", t)
    if dev.type == "cuda":  # the peak of what the recipe repeats: the timed iterations only
        torch.cuda.reset_peak_memory_stats(dev)
    t = time.perf_counter()
    allocated = []  # GiB held by tensors after each timed iteration (CUDA): growth = a leak
    collect_sps = []  # rollout steps/s (env + inference) of the un-instrumented iterations
    for _ in range(iterations):
        collect_sps.append(trainer.iteration_step()["collect_steps_per_s"])
        if dev.type == "cuda":
            allocated.append(torch.cuda.memory_allocated(dev) / 2**30)
    sync(dev)
    wall = time.perf_counter() - t
    if allocated:
        print(
            f"  envs={cfg.env.num_envs}: GiB allocated after each timed iteration: "
            + " ".join(f"{a:.2f}" for a in allocated),
            flush=True,
        )
    _phase(f"envs={cfg.env.num_envs}: {iterations} timed iteration(s)", t)
    frames = trainer.frames_per_iteration * iterations
    peak = torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else float("nan")

    # Instrumented iteration: wrap the pieces with synchronized timers.
    timers = {k: _Timer(dev) for k in ("physics", "env", "inference", "reward", "gae", "update")}
    # The whole decimated physics step of all robots (their streams overlap inside it).
    trainer.base_env.step_physics = timers["physics"].wrap(trainer.base_env.step_physics)
    trainer.env.step_and_maybe_reset = timers["env"].wrap(trainer.env.step_and_maybe_reset)
    trainer.rollout_policy = timers["inference"].wrap(trainer.rollout_policy)
    trainer.base_env.refresh_pools()
    peaks: dict[str, float] = {}

    def peak_of(name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)``, recording the most GiB torch held during it (CUDA)."""
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        out = fn(*args)
        if dev.type == "cuda":
            peaks[name] = torch.cuda.max_memory_allocated(dev) / 2**30
        return out

    batch = peak_of("collect", trainer.collect, cfg.collector.rollout_steps)
    kb, largest = storage_per_frame(batch)
    print(
        f"  envs={cfg.env.num_envs}: the rollout holds {kb:.1f} KB per frame "
        f"({kb * batch.numel() / 2**20:.2f} GiB); largest: "
        + ", ".join(f"{name} {size:.2f}" for name, size in largest),
        flush=True,
    )
    peak_of("reward", timers["reward"].wrap(trainer.reward), batch)
    peak_of("errors", trainer.robot_errors, batch)  # as iteration_step: then the estimates go
    batch.get("next").exclude(*trainer.prediction_keys(), inplace=True)
    # In place (update recomputes it): a clone would copy the stride-0 entries out T times.
    peak_of("gae", timers["gae"].wrap(trainer.advantages), batch)
    peak_of("update", timers["update"].wrap(trainer.update), batch)
    if peaks:
        print(
            f"  envs={cfg.env.num_envs}: torch peak GiB by phase of the instrumented iteration: "
            + ", ".join(f"{name} {gib:.2f}" for name, gib in peaks.items()),
            flush=True,
        )
    del trainer.base_env.step_physics  # physics-only runs without the timer's synchronizations
    phys = physics_only(trainer, physics_steps)
    split = {k: v.total for k, v in timers.items()}
    split["glue"] = split["env"] - split["physics"]
    collect_frames = trainer.frames_per_iteration
    env_sps = collect_frames / max(split["env"], 1e-9)
    mem = {}
    if dev.type == "cuda":
        free, total = torch.cuda.mem_get_info(dev)
        mem = {
            "torch_peak_gib": peak,
            "device_used_gib": (total - free) / 2**30,
            # One timed iteration has nothing to compare with: growth needs --iterations >= 2.
            "growth_gib": allocated[-1] - allocated[0] if len(allocated) > 1 else float("nan"),
        }
    return {
        "envs": cfg.env.num_envs,
        "end_to_end": frames / wall,
        "collect_sps": sum(collect_sps) / len(collect_sps),
        "env_sps": env_sps,
        "physics_sps": phys,
        **{f"t_{k}": v for k, v in split.items()},
        **mem,
    }


def is_out_of_memory(error: BaseException) -> bool:
    """Whether ``error`` is the device running out of memory: torch's, or warp's allocator (a
    ``RuntimeError`` "Failed to allocate N bytes on device ...")."""
    if isinstance(error, torch.OutOfMemoryError):
        return True
    return isinstance(error, RuntimeError) and "Failed to allocate" in str(error)


def out_of_memory_row(num_envs: int, device: torch.device, error: BaseException) -> dict[str, Any]:
    """A table row for an env count that did not fit: what torch held at most before the failed
    allocation, and the card's size (the row's other figures are missing)."""
    row: dict[str, Any] = {"envs": num_envs, "out_of_memory": str(error).splitlines()[0][:160]}
    if device.type == "cuda":
        row["torch_peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
        row["card_gib"] = torch.cuda.mem_get_info(device)[1] / 2**30
    return row


def profile_iteration(cfg_args: list[str], rows: int = 25) -> None:
    """Print the ops that take the most device (CUDA) or CPU time in one iteration, after a
    warm-up iteration."""
    trainer = ActiveIdTrainer(load_cfg(RECIPE_CONFIG, cfg_args))
    trainer.iteration_step()
    print_profile(
        trainer.iteration_step, trainer.device, f"iteration ({' '.join(cfg_args)})", rows=rows
    )


def main(argv: Sequence[str] | None = None) -> None:
    """Parse options, run the configurations, print the table and summary lines."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--backend", default="warp", choices=("mujoco", "warp"))
    p.add_argument("--device", default=None)
    p.add_argument("--num-envs", type=int, nargs="+", default=[4096, 8192, 16384])
    p.add_argument("--iterations", type=int, default=2, help="timed iterations (after one warm-up)")
    p.add_argument("--physics-steps", type=int, default=50)
    p.add_argument(
        "--minibatch-envs",
        type=int,
        default=None,
        help="env sequences per minibatch: loss.num_minibatches = envs / this, per env count "
        "(the paper's 4096 envs / 16 minibatches is 256); default: the recipe's num_minibatches",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="profile one iteration at the first env count (torch.profiler), print its top ops",
    )
    p.add_argument(
        "overrides", nargs="*", help="extra recipe key=value items (e.g. loss.ppo_epochs=5)"
    )
    args = p.parse_args(argv)
    device = args.device or ("cuda" if args.backend == "warp" else "cpu")
    card = card_name(device)
    print(f"card: {card} | backend: {args.backend} | torch {torch.__version__}")
    rows = []
    first_cfg_args: list[str] = []
    for n in args.num_envs:
        cfg_args = [
            f"backend={args.backend}",
            f"device={device}",
            f"env.num_envs={n}",
            "logger.backend=''",
            "logger.progress_bar=false",
            *(
                [f"loss.num_minibatches={max(1, n // args.minibatch_envs)}"]
                if args.minibatch_envs
                else []
            ),
            *args.overrides,
        ]
        first_cfg_args = first_cfg_args or cfg_args
        try:
            r = measure(cfg_args, args.iterations, args.physics_steps)
        except RuntimeError as error:  # torch.OutOfMemoryError is a RuntimeError too
            if not is_out_of_memory(error):
                raise
            r = out_of_memory_row(n, torch.device(device), error)
        rows.append(r)
        # The trainer just measured, out of memory or not, must not weigh on the next count's
        # peak. Freed here, not in the except block: while an exception is handled, its
        # traceback keeps the trainer alive.
        release_memory(device)
        if "out_of_memory" in r:  # a row saying so, and the next count still runs
            print(f"  envs={n}: out of memory ({r['out_of_memory']})", flush=True)
            continue
        print(f"  envs={n}: end-to-end {r['end_to_end']:,.0f} steps/s", flush=True)
    print(
        "\n| envs | end-to-end steps/s | rollout steps/s | env steps/s (collect) "
        "| physics-only steps/s | env/physics | physics s | glue s | inference s | r_id s "
        "| GAE s | update s (incl. GAE) | torch peak GiB | device used GiB | growth GiB |"
    )
    print("|" + " ---: |" * 15)
    for r in rows:
        if "out_of_memory" in r:
            print(
                f"| {r['envs']} | out of memory: torch held at most "
                f"{r.get('torch_peak_gib', float('nan')):.1f} GiB of the card's "
                f"{r.get('card_gib', float('nan')):.1f} before the failed allocation |" + " |" * 13
            )
            continue
        print(
            f"| {r['envs']} | {r['end_to_end']:,.0f} | {r['collect_sps']:,.0f} "
            f"| {r['env_sps']:,.0f} "
            f"| {r['physics_sps']:,.0f} | "
            f"{r['env_sps'] / r['physics_sps']:.2f} | {r['t_physics']:.2f} | {r['t_glue']:.2f} | "
            f"{r['t_inference']:.2f} | {r['t_reward']:.2f} | {r['t_gae']:.2f} "
            f"| {r['t_update']:.2f} | "
            f"{r.get('torch_peak_gib', float('nan')):.1f} "
            f"| {r.get('device_used_gib', float('nan')):.1f} "
            f"| {r.get('growth_gib', float('nan')):.2f} |"
        )
    print()
    card_id = "".join(card.split())
    for r in rows:
        if "out_of_memory" in r:
            print(f"summary: card={card_id} envs={r['envs']} out_of_memory=1")
            continue
        print(
            f"summary: card={card_id} envs={r['envs']} "
            f"end_to_end_steps_per_s={r['end_to_end']:.1f} "
            f"env_over_physics={r['env_sps'] / r['physics_sps']:.3f}"
        )
    if args.profile:
        profile_iteration(first_cfg_args)


if __name__ == "__main__":
    main()
