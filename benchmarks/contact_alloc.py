"""How many constraint rows and contacts MuJoCo-Warp's fixed buffers must hold, per robot (a table).

MuJoCo-Warp allocates its constraint rows per world (``njmax``, a hard cap: rows beyond it are
dropped and the world is flagged) and its contacts in one pool shared by all worlds
(``naconmax = N * nconmax``). :class:`~activeid.backends.mujoco_warp.MujocoWarpBackend` sizes them
from the model (``njmax = max(mujoco_warp's default, 6 nv)`` rounded up to 16, ``nconmax`` from
mujoco_warp's heuristic). This benchmark measures what the env's own motion needs: random actions
under the default extreme randomization, falls and resets included (auto-reset from a pool, short
episodes so that many embodiments are seen), and prints per robot:

* the largest number of constraint rows any world had after a control step (``Data.nefc``, the
  last substep's), its 99.9th percentile over worlds and steps, and ``njmax`` with the headroom
  ``njmax / max``;
* the largest contact count of all worlds together (``Data.nacon``) divided by the number of
  worlds, against ``nconmax`` (the pool per world);
* the overflow resets the env counted (any is a buffer too small for that motion).

It runs on warp's CPU device by default (the counts do not depend on the device; CUDA is faster).
Rows and contacts are read after each control step, so a peak inside the substeps can be missed;
the headroom covers that.

Usage::

    python benchmarks/contact_alloc.py --robots go2 g1 --num-envs 32 --steps 200
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import torch
import warp as wp
from timing import card_name

from activeid import keys
from activeid.factory import make_env
from activeid.robots import ROBOT_NAMES


def measure(robot: str, num_envs: int, steps: int, device: str, seed: int) -> dict[str, float]:
    """Constraint-row and contact counts of ``steps`` random-action control steps of ``robot``."""
    env = make_env(
        backend="warp",
        robots=(robot,),
        num_envs=num_envs,
        device=device,
        seed=seed,
        pool_size=max(num_envs, 16),
        auto_reset=True,
        episode_length_s=1.0,
    )
    sim = env.blocks[0].backend
    td = env.reset()
    rows, contacts, overflow, ends = [], [], 0, 0
    for _ in range(steps):
        td = env.rand_action(td)
        step, td = env.step_and_maybe_reset(td)
        rows.append(sim.nefc.clone())
        contacts.append(int(wp.to_torch(sim.data.nacon)[0]))
        overflow += int(step["next", keys.INFO, "overflow_resets"].sum())
        ends += int(step["next", keys.DONE].sum())
    rows_all = torch.stack(rows).flatten().float()
    return {
        "nefc_max": float(rows_all.max()),
        "nefc_p999": float(torch.quantile(rows_all, 0.999)),
        "njmax": float(sim.njmax),
        "contacts_per_world_max": max(contacts) / num_envs,
        "nconmax": sim.naconmax / num_envs,
        "overflow_resets": float(overflow),
        "episode_ends": float(ends),
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the options, measure every robot and print the table."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--robots", nargs="+", default=list(ROBOT_NAMES))
    p.add_argument("--num-envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=200, help="control steps per robot")
    p.add_argument("--device", default="cpu", help="torch/warp device (cpu, cuda)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    card = card_name(torch.device(args.device))
    print(f"device: {card} | {args.num_envs} worlds x {args.steps} control steps per robot\n")
    print(
        "| robot | constraint rows, max | rows, 99.9th pct | njmax | headroom "
        "| contacts per world, max | nconmax | overflow resets | episode ends |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for robot in args.robots:
        r = measure(robot, args.num_envs, args.steps, args.device, args.seed)
        print(
            f"| {robot} | {r['nefc_max']:.0f} | {r['nefc_p999']:.0f} | {r['njmax']:.0f} | "
            f"{r['njmax'] / max(r['nefc_max'], 1):.1f}x | {r['contacts_per_world_max']:.1f} | "
            f"{r['nconmax']:.0f} | {r['overflow_resets']:.0f} | {r['episode_ends']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
