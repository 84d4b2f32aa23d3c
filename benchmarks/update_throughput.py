"""Cost of one PPO + identification minibatch step, variant against variant, on one rollout.

At paper settings the update (10 epochs x 16 minibatches of 256 whole env sequences x 128 steps)
takes most of an iteration, so this benchmark looks at it alone. It builds the env once, collects
one rollout with the plain trainer (r_id and GAE included), then, for each variant (recipe
``key=value`` items, e.g. ``amp=true compile=true``), builds a trainer on the same env and times
``ActiveIdTrainer.minibatch_step`` (losses, backward, gradient clipping, Adam) on the same
minibatches, after warm-up steps (compilation, autotuning, allocator):

* ``wall ms``: synchronized time per minibatch;
* ``host ms``: time until the Python calls return, before the final synchronization. When it is
  close to ``wall ms`` the GPU waits for the host (launch overhead or a host synchronization inside
  the step); when it is much smaller, the GPU is the limit;
* ``update s/iter``: ``wall ms`` x epochs x minibatches of the configuration, and the end-to-end
  steps/s that an iteration could reach if collection took no time (``frames / update s``);
* peak memory of the variant's steps and the mean identification loss (same data for every
  variant, so the column shows that the variants compute the same thing).

A variant with ``cudagraph_policy=true`` first collects a few steps, so that its rollout policy's
CUDA graph exists while its update is timed, as in training.

    python benchmarks/update_throughput.py                                    # GPU, warp, 4096 envs
    python benchmarks/update_throughput.py --variants "" "amp=true" --profile
    python benchmarks/update_throughput.py --backend mujoco --device cpu --num-envs 16 \\
        --rollout-steps 128 --steps 1 --warmup 0 --variants "" --count <paper network sizes...>
    python benchmarks/update_throughput.py --backend mujoco --device cpu --num-envs 8 \\
        --rollout-steps 16 --steps 2 --warmup 1 --variants "" "identifier.recurrent_backend=scan"

Each results file ends with one line per variant:
``summary: card=<gpu> envs=<N> variant=<items> minibatch_ms=<x> host_ms=<y>``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import torch
from timing import RECIPE_CONFIG, card_name, print_profile, sync

from activeid.config import load_cfg
from activeid.modules.batching import joint_groups
from activeid.training import (
    ActiveIdTrainer,
    make_env_from_cfg,
    release_memory,
    robot_minibatches,
    select_rows,
)

#: Variants name every option they rely on, so that they mean the same whatever the recipe's
#: defaults (``backend=warp`` itself turns on the graphed update step with the scan GRU); every
#: trainer here is built with ``compile=false`` (see ``main``) unless a variant turns it on.
EAGER = "update_cudagraph=false identifier.recurrent_backend=pad"
GRAPH = "update_cudagraph=true identifier.recurrent_backend=scan"
DEFAULT_VARIANTS = (
    EAGER,
    GRAPH,
    f"{GRAPH} loss.robot_groups=true",
    f"{EAGER} loss.robot_groups=true",
    f"{GRAPH} compile=true",
    f"{EAGER} compile=true",
    f"{GRAPH} amp=true",
    "update_cudagraph=false identifier.recurrent_backend=scan",
    # The triton GRU compiles and autotunes its kernels on first use; on the H100 its first runs
    # had not finished warming up after ~120-200 s (see results/update_throughput_h100_*): last.
    "update_cudagraph=false identifier.recurrent_backend=triton",
    "update_cudagraph=true identifier.recurrent_backend=triton",
)


def _minibatches(batch, robots, groups: int, count: int, seed: int) -> list:
    """``count`` (minibatch, joint layout) pairs of whole env sequences, cut as the update with
    ``loss.robot_groups`` cuts them (:func:`robot_minibatches` of a permutation of the env rows;
    further epochs' permutations when ``count`` exceeds one epoch). Every variant steps on these,
    so that all compute on the same data; only ``robot_groups`` variants use the layouts."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    while len(out) < count:
        perm = torch.randperm(batch.shape[0], generator=gen).to(batch.device)
        out += [(select_rows(batch, i), lay) for i, lay in robot_minibatches(perm, robots, groups)]
    return out[:count]


def _fresh(sub):
    """A copy of minibatch ``sub`` for one step (a step may write into it), with its
    time-repeated entries kept as expanded views, as the update hands them over."""
    return select_rows(sub, torch.arange(sub.shape[0], device=sub.device))


def time_variant(
    cfg_args: list[str], env, minibatches: list, warmup: int, profile: bool
) -> dict[str, float]:
    """Build a trainer for ``cfg_args`` on ``env`` and time its minibatch steps. The seconds of
    each warm-up step are printed as it ends (compilation, autotuning and graph capture happen
    there), so that a run cut short shows which step took the time."""
    trainer = ActiveIdTrainer(load_cfg(RECIPE_CONFIG, cfg_args), env=env)
    dev = trainer.device
    if trainer.cfg.cudagraph_policy:
        # In training the rollout policy's graph (and its memory pool) exists while the update
        # runs: capture it first (3 warm-up calls, then the capture), so that the variant
        # measures the update beside it (the eighth session saw the update 20 % slower there).
        trainer.collect(6)
    grouped = trainer.cfg.loss.robot_groups
    warm_s = []
    for sub, layout in minibatches[:warmup]:
        t0 = time.perf_counter()
        trainer.minibatch_step(_fresh(sub), layout if grouped else None)
        sync(dev)
        warm_s.append(time.perf_counter() - t0)
        print(f"    warm-up step {len(warm_s)}: {warm_s[-1]:.2f} s", flush=True)
    timed = [(_fresh(sub), layout if grouped else None) for sub, layout in minibatches[warmup:]]
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    losses = []
    t0 = time.perf_counter()
    for sub, layout in timed:
        losses.append(trainer.minibatch_step(sub, layout)["loss_identification"])
    host = time.perf_counter() - t0
    sync(dev)
    wall = time.perf_counter() - t0
    if profile:
        profiled = timed[: min(4, len(timed))]
        print_profile(
            lambda: [trainer.minibatch_step(sub, layout) for sub, layout in profiled],
            dev,
            "minibatch steps",
            calls=len(profiled),
            rows=30,
        )
    cfg = trainer.cfg
    steps_per_update = cfg.loss.ppo_epochs * cfg.loss.num_minibatches
    return {
        "wall_ms": 1e3 * wall / len(timed),
        "host_ms": 1e3 * host / len(timed),
        "update_s": wall / len(timed) * steps_per_update,
        "frames": cfg.env.num_envs * cfg.collector.rollout_steps,
        "peak_gib": torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else 0.0,
        "loss_id": float(torch.stack(losses).mean()),
    }


def count_costs(trainer: ActiveIdTrainer, sub, layout=None) -> dict[str, float]:
    """Matrix-product FLOP (``torch.profiler`` ``with_flops``) of the identification loss and of
    the PPO loss, forward + backward, and the bytes autograd saves for backward, on minibatch
    ``sub`` (with the networks run by robot on their own joints when ``layout`` is given)."""
    with joint_groups(layout):
        return _count_costs(trainer, sub)


def _count_costs(trainer: ActiveIdTrainer, sub) -> dict[str, float]:
    from torch.autograd.graph import saved_tensors_hooks
    from torch.profiler import ProfilerActivity, profile

    def flops(fn) -> float:
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
            fn()
        return float(sum(e.flops for e in prof.key_averages() if e.flops))

    def identification() -> None:
        trainer.id_loss(_fresh(sub))["loss_identification"].backward()

    def ppo() -> None:
        out = trainer.ppo_loss(_fresh(sub))
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()

    saved = [0]

    def pack(t: torch.Tensor) -> torch.Tensor:
        saved[0] += t.numel() * t.element_size()
        return t

    costs = {"identifier_flop": flops(identification), "ppo_flop": flops(ppo)}
    with saved_tensors_hooks(pack, lambda t: t):
        trainer.id_loss(_fresh(sub))
        trainer.ppo_loss(_fresh(sub))
    trainer.optimizer.zero_grad(set_to_none=True)
    costs["saved_bytes"] = float(saved[0])
    return costs


def main(argv: Sequence[str] | None = None) -> None:
    """Parse options, run the variants, print the table and summary lines."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--backend", default="warp", choices=("mujoco", "warp"))
    p.add_argument("--device", default=None)
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--rollout-steps", type=int, default=None, help="default: the recipe's")
    p.add_argument("--steps", type=int, default=16, help="timed minibatch steps per variant")
    p.add_argument("--warmup", type=int, default=4, help="untimed minibatch steps first")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    p.add_argument("--profile", action="store_true", help="torch.profiler table per variant")
    p.add_argument(
        "--count",
        action="store_true",
        help="first print the matrix-product FLOP and saved-for-backward bytes of one minibatch",
    )
    p.add_argument("overrides", nargs="*", help="recipe key=value items for every variant")
    args = p.parse_args(argv)
    device = args.device or ("cuda" if args.backend == "warp" else "cpu")
    card = card_name(device)
    print(f"card: {card} | backend: {args.backend} | torch {torch.__version__}")
    base = [
        f"backend={args.backend}",
        f"device={device}",
        f"env.num_envs={args.num_envs}",
        "logger.backend=''",
        "logger.progress_bar=false",
        "compile=false",  # every trainer here, the collecting one too; a variant may turn it on
        *([f"collector.rollout_steps={args.rollout_steps}"] if args.rollout_steps else []),
        *args.overrides,
    ]
    cfg = load_cfg(RECIPE_CONFIG, base)
    env = make_env_from_cfg(cfg)
    collector = ActiveIdTrainer(cfg, env=env)
    batch = collector.collect(cfg.collector.rollout_steps)
    collector.reward(batch)
    batch = collector.update_batch(batch)
    groups = min(cfg.loss.num_minibatches, batch.shape[0])
    minibatches = _minibatches(batch, env.robot_rows, groups, args.warmup + args.steps, cfg.seed)
    first, layout = minibatches[0]
    print(
        f"minibatch: {first.shape[0]} env sequences x {batch.shape[1]} steps "
        f"((envs, joints) per robot: {layout}); {cfg.loss.ppo_epochs} epochs x {groups} "
        "minibatches per update"
    )
    if args.count:
        n = first.numel()
        for name, lay in (("padded", None), ("by robot (loss.robot_groups)", layout)):
            c = count_costs(collector, first, lay)
            print(
                f"{name}, per sample, forward + backward: identifier "
                f"{c['identifier_flop'] / n / 1e6:.2f} MFLOP, policy + critic "
                f"{c['ppo_flop'] / n / 1e6:.2f} MFLOP (matrix products); saved for backward "
                f"{c['saved_bytes'] / n / 1e3:.1f} KB. Per minibatch of {n} samples: "
                f"{(c['identifier_flop'] + c['ppo_flop']) / 1e9:.1f} GFLOP, "
                f"{c['saved_bytes'] / 1e9:.2f} GB saved"
            )
    del collector
    release_memory(device)
    rows = []
    for variant in args.variants:
        items = variant.split()
        print(f"  {variant or 'recipe defaults'}: building and warming up", flush=True)
        try:
            r = time_variant(base + items, env, minibatches, args.warmup, args.profile)
        except Exception as err:  # a variant this machine cannot run (e.g. no triton)
            print(f"  variant {variant or 'recipe defaults'!r} failed: {type(err).__name__}: {err}")
            r = None
        release_memory(device)  # the variant's trainer, before the next one is built
        if r is None:
            continue
        rows.append((variant or "recipe defaults", r))
        print(f"  {variant or 'recipe defaults'}: {r['wall_ms']:.1f} ms per minibatch", flush=True)
    print(
        "\n| variant | wall ms / minibatch | host ms / minibatch | update s / iteration "
        "| steps/s bound by the update | peak GiB | mean loss_identification |"
    )
    print("|---|" + " ---: |" * 6)
    for name, r in rows:
        print(
            f"| {name} | {r['wall_ms']:.1f} | {r['host_ms']:.1f} | {r['update_s']:.2f} "
            f"| {r['frames'] / r['update_s']:,.0f} | {r['peak_gib']:.1f} | {r['loss_id']:.5f} |"
        )
    print()
    card_id = "".join(card.split())
    for name, r in rows:
        print(
            f"summary: card={card_id} envs={args.num_envs} variant={name.replace(' ', ',')} "
            f"minibatch_ms={r['wall_ms']:.2f} host_ms={r['host_ms']:.2f}"
        )


if __name__ == "__main__":
    main()
