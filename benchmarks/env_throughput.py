"""Env throughput vs raw simulator stepping, per robot and number of envs (a markdown table).

For each robot and ``N``:

* **env**: ``LeggedEnv`` control steps per second (summed over envs) in a ``rand_action`` +
  ``step_and_maybe_reset`` loop: random actions, torque-speed limits, observations, terminations,
  resets with re-randomization (sampling, ground truth, descriptions, ``set_const``) included;
* **raw**: ``backend.step(ctrl, SUBSTEPS)`` only, on the same backend (the same randomized
  models, started from a fresh reset), with random PD targets of the env loop's distribution;
* **env/raw**: the fraction of raw simulator speed the env keeps. Env and raw runs alternate
  (``--repeats`` pairs) and the ratio is the median of the pairs' ratios, so that a shared
  machine's load, which drifts over seconds, slows both sides of a pair alike; the steps/s
  columns are the best runs;
* **physics share**: the fraction of the env loop's time spent in the simulators' ``step`` calls
  (a separate, instrumented run: :func:`physics_share`). It differs from env/raw where the env's
  own states cost the simulator more or less than raw's fresh-reset ones (random actions topple
  robots: more contacts), so it is the one that isolates the env's overhead;
* **TorchRL bound**: the env/raw an env that does no work of its own would reach, raw's time per
  control step over raw's plus TorchRL's own step machinery (spec handling, done flags,
  ``step_mdp``; :class:`MachineryOnlyEnv`, the same specs, timed in the same loop). Where it is
  near or under a target, no ``EnvBase`` reaches that target there.

On the CPU (``--backend mujoco``) a second table compares ways of raw-stepping the same per-env
models: the backend's Python loop of ``mj_step`` per env, and ``mujoco.rollout`` (its C++
thread pool, ``--nthread`` threads, one ``MjModel`` per env, ``nstep = SUBSTEPS``) called once per
control step. Warp on CUDA is timed with ``torch.cuda.synchronize`` around each timer, after
``--warmup`` steps (which also capture the CUDA graphs).

Every results table ends with one line per row::

    summary: card=<name> backend=<b> robot=<r> envs=<N> env_steps_per_s=<x> ...
        ... raw_steps_per_s=<y> env_over_raw=<ratio> physics_share=<share> torchrl_bound=<b>

(one line in the output, wrapped here; the card name without spaces), and the CPU rollout table
with ``rollout_summary: card=... robot=... envs=... nthread=... loop_steps_per_s=...
rollout_steps_per_s=... rollout_over_loop=...`` lines.

Usage::

    python benchmarks/env_throughput.py --num-envs 16 64 256 --steps 100
    python benchmarks/env_throughput.py --backend warp --device cuda --num-envs 4096 8192 16384
    python benchmarks/env_throughput.py --robots go2 --num-envs 64 --profile  # cProfile the env
    python benchmarks/env_throughput.py --backend warp --robots go2 --num-envs 4096 \\
        --pool-size 4096 --auto-reset 1 --graph-step 1 --kernel-profile  # where device time goes
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from timing import card_name, print_profile, sync
from torchrl.envs import EnvBase

from activeid.envs import LeggedEnv
from activeid.factory import make_env
from activeid.robots import ROBOT_NAMES
from activeid.robots.builder import SUBSTEPS


@dataclass
class Row:
    """One measurement: env and raw control steps per second (summed over envs; best runs) and
    the env/raw ratio (median over alternating env/raw pairs of runs)."""

    robot: str
    num_envs: int
    env_steps_per_s: float
    raw_steps_per_s: float
    resets_per_step: float
    ratio: float
    physics_share: float
    machinery_bound: float


def _timed(
    fn: Callable[[], None],
    steps: int,
    warmup: int,
    device: torch.device,
    repeats: int = 1,
    setup: Callable[[], None] | None = None,
) -> float:
    """Best (smallest) seconds over ``repeats`` runs of ``steps`` calls of ``fn``.

    Each run calls ``setup`` (if given), then ``fn`` ``warmup`` times untimed, then times ``steps``
    calls, synchronizing CUDA around the timer. The best of several runs filters out the noise of
    a shared machine.
    """
    best = float("inf")
    for _ in range(repeats):
        if setup is not None:
            setup()
        for _ in range(warmup):
            fn()
        sync(device)
        start = time.perf_counter()
        for _ in range(steps):
            fn()
        sync(device)
        best = min(best, time.perf_counter() - start)
    return best


def _random_action_loop(
    env: EnvBase, on_step: Callable[[TensorDictBase], None] | None = None
) -> Callable[[], None]:
    """A function whose every call is one random-action ``step_and_maybe_reset`` of ``env``,
    continuing from a fresh reset; ``on_step`` sees each step's output."""
    state = {"td": env.reset()}

    def one() -> None:
        out, state["td"] = env.step_and_maybe_reset(env.rand_action(state["td"]))
        if on_step is not None:
            on_step(out)

    return one


def run_reset_path_once(env: LeggedEnv) -> None:
    """One random-action step at which every env's episode ends (truncation), from a fresh reset:
    the reset path then has run before any timing. With ``compile_step`` on the CPU, where a step
    without a done env skips it, its functions are otherwise compiled (seconds) inside the first
    timed steps that end an episode."""
    td = env.reset()
    env.step_count.fill_(env.max_episode_steps - 1)
    env.step_and_maybe_reset(env.rand_action(td))


def bench_env(env: LeggedEnv, steps: int, warmup: int, repeats: int) -> tuple[float, float]:
    """Env control steps per second, and episode ends per env step, of a random-action loop."""
    # Episode ends are summed on the device, so that counting them adds no host synchronization.
    ends = torch.zeros((), dtype=torch.int64, device=env.device)
    calls = [0]

    def count(out: TensorDictBase) -> None:
        ends.add_(out["next", "done"].sum())
        calls[0] += 1

    seconds = _timed(_random_action_loop(env, count), steps, warmup, env.device, repeats)
    return env.num_envs * steps / seconds, int(ends) / (env.num_envs * calls[0])


def physics_share(env: LeggedEnv, steps: int, warmup: int) -> float:
    """Fraction of the env loop's time spent in the simulators' ``step`` calls.

    Unlike ``raw``, this physics is exactly the work the env loop asked for (the states its
    random actions and resets led to, e.g. robots lying on the floor with many contacts). Each
    backend's ``step`` is timed with CUDA synchronized around it, which serializes the robots'
    streams and the host's launches, so this is a separate run from the env measurement. NaN
    for a CUDA env with ``graph_step``: its physics runs inside the step's graph replay, where
    it cannot be timed apart.
    """
    if env.cfg.graph_step and env.device.type == "cuda":
        return float("nan")
    physics = [0.0]
    wrapped = []
    for b in env.blocks:
        step = b.backend.step

        def timed(ctrl: torch.Tensor, n_substeps: int, step: Callable = step) -> None:
            sync(env.device)
            start = time.perf_counter()
            step(ctrl, n_substeps)
            sync(env.device)
            physics[0] += time.perf_counter() - start

        wrapped.append(b.backend)
        b.backend.step = timed
    try:
        one = _random_action_loop(env)
        for _ in range(warmup):
            one()
        physics[0] = 0.0
        seconds = _timed(one, steps, 0, env.device)
    finally:
        for backend in wrapped:
            del backend.step  # the instance attribute; the class's method shows through again
    return physics[0] / seconds


def _random_targets(env: LeggedEnv, num: int) -> torch.Tensor:
    """``(num, N, nu)`` PD targets of uniform random actions, as the env's random loop sends."""
    sim = env.blocks[0].backend
    g = torch.Generator().manual_seed(0)
    a = 2 * torch.rand(num, env.num_envs, sim.nu, generator=g) - 1
    q = env.q_nominal[:, : sim.nu].cpu() + env.action_scale[:, None].cpu() * a
    return q.to(sim.device, sim.dtype)


def bench_raw(env: LeggedEnv, steps: int, warmup: int, repeats: int) -> float:
    """Raw ``backend.step`` control steps per second on the env's (randomized) backend.

    The controls are random PD targets of the same distribution as the env loop's (one per
    control step, precomputed), so that both loops see similar contact and solver work; every
    run restarts from the same reset state.
    """
    env.reset()
    sim = env.blocks[0].backend
    qpos0, qvel0 = sim.qpos.clone(), sim.qvel.clone()
    everyone = torch.ones(sim.num_envs, dtype=torch.bool, device=sim.device)
    targets = _random_targets(env, steps + warmup)
    k = [0]

    def setup() -> None:
        sim.reset(everyone, qpos0, qvel0)
        k[0] = 0

    def one() -> None:
        sim.step(targets[k[0]], SUBSTEPS)
        k[0] += 1

    seconds = _timed(one, steps, warmup, env.device, repeats, setup)
    return env.num_envs * steps / seconds


class MachineryOnlyEnv(EnvBase):
    """An env with ``env``'s specs whose ``_step`` and ``_reset`` only hand back a copy of one
    prebuilt output (zeros, never done): what a random-action step costs in TorchRL's own
    machinery, with no simulation and no env work.

    Args:
        env: The env whose specs, batch size and device it takes.
    """

    def __init__(self, env: LeggedEnv) -> None:
        super().__init__(batch_size=env.batch_size, device=env.device)
        self.full_observation_spec = env.full_observation_spec.clone()
        self.full_action_spec = env.full_action_spec.clone()
        self.full_reward_spec = env.full_reward_spec.clone()
        self.full_done_spec = env.full_done_spec.clone()
        self._obs = self.full_observation_spec.zero().update(self.full_done_spec.zero())
        self._out = self._obs.clone().update(self.full_reward_spec.zero())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._out.copy()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        return self._obs.copy()

    def _set_seed(self, seed: int | None) -> None:
        pass


def machinery_bound(env: LeggedEnv, raw_steps_per_s: float, steps: int, warmup: int) -> float:
    """The env/raw ratio of :class:`MachineryOnlyEnv` over ``env``'s raw physics: raw's seconds
    per control step over those plus the machinery's (best of 3 runs)."""
    bare = MachineryOnlyEnv(env)
    machinery = _timed(_random_action_loop(bare), steps, warmup, env.device, repeats=3) / steps
    raw = env.num_envs / raw_steps_per_s
    return raw / (raw + machinery)


def bench_cpu_rollout(
    env: LeggedEnv, steps: int, nthread: int, repeats: int
) -> tuple[float, float]:
    """CPU raw stepping: per-env ``mj_step`` loop vs ``mujoco.rollout`` with ``nthread`` threads.

    Both step the backend's per-env randomized models from the same reset state with the same
    random PD targets (:func:`bench_raw`), ``SUBSTEPS`` physics steps per control step.
    ``rollout`` is called once per control step (as an env would), from the full physics state
    its previous call returned; it starts each call from a zero warm start (``initial_warmstart``
    is not carried over), the only difference in work.

    Returns:
        Control steps per second (summed over envs) of the loop and of ``rollout``.
    """
    from mujoco import rollout

    env.reset()
    sim = env.blocks[0].backend
    models = sim.models
    n = len(models)
    targets = _random_targets(env, steps + 2).double().numpy()
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(models[0], spec)
    state0 = np.empty((n, nstate))
    for i, (m, d) in enumerate(zip(models, sim.datas, strict=True)):
        mujoco.mj_getState(m, d, state0[i], spec)
    loop_datas = [mujoco.MjData(m) for m in models]
    k = [0]

    def setup_loop() -> None:
        for m, d, s in zip(models, loop_datas, state0, strict=True):
            mujoco.mj_resetData(m, d)
            mujoco.mj_setState(m, d, s, spec)
        k[0] = 0

    def loop() -> None:
        ctrl = targets[k[0]]
        for i, (m, d) in enumerate(zip(models, loop_datas, strict=True)):
            d.ctrl[:] = ctrl[i]
            mujoco.mj_step(m, d, SUBSTEPS)
        k[0] += 1

    t_loop = _timed(loop, steps, 2, torch.device("cpu"), repeats, setup_loop)

    thread_datas = [mujoco.MjData(models[0]) for _ in range(nthread)]
    out = np.empty((n, SUBSTEPS, nstate))
    current = {"state": state0.copy()}
    # One chunk per thread: the default (nbatch / (10 nthread)) makes tiny tasks for 4 substeps.
    chunk = max(1, -(-n // nthread))

    def setup_roll() -> None:
        current["state"] = state0.copy()
        k[0] = 0

    with rollout.Rollout(nthread=nthread) as pool:

        def roll() -> None:
            control = np.repeat(targets[k[0]][:, None, :], SUBSTEPS, axis=1)
            pool.rollout(
                models,
                thread_datas,
                current["state"],
                control,
                nstep=SUBSTEPS,
                state=out,
                skip_checks=True,
                chunk_size=chunk,
            )
            current["state"] = out[:, -1].copy()
            k[0] += 1

        t_roll = _timed(roll, steps, 2, torch.device("cpu"), repeats, setup_roll)
    return n * steps / t_loop, n * steps / t_roll


def profile_env(env: LeggedEnv, steps: int, top: int = 25) -> str:
    """Profile ``steps`` env steps with cProfile (cumulative time), as text."""
    one = _random_action_loop(env)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        one()
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf).sort_stats("tottime")
    stats.print_stats(top)
    return buf.getvalue()


#: ATen operations that launch no kernel (views, metadata, allocation).
_NO_KERNEL_OPS = frozenset(
    "view _unsafe_view slice select split split_with_sizes expand unsqueeze squeeze t transpose "
    "as_strided alias detach unbind permute reshape _reshape_alias lift_fresh empty new_empty "
    "empty_like empty_strided".split()
)


def count_step_ops(env: LeggedEnv, steps: int) -> tuple[float, float]:
    """Kernel-launching ATen operations per random-action ``step_and_maybe_reset`` of ``env``
    (a ``TorchDispatchMode`` count over ``steps`` steps, after one step): all of them, and those
    inside the step function that ``env.graph_step`` replays as one CUDA graph (0 without it).
    Views and allocations are not counted; on CUDA each counted operation is one launch."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class _Count(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.total, self.inside, self.in_step = 0, 0, False

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
            if func.__name__.split(".")[0] not in _NO_KERNEL_OPS:
                self.total += 1
                self.inside += self.in_step
            return func(*args, **(kwargs or {}))

    counter = _Count()
    graphable = env._graphable_step

    def marked(*args: torch.Tensor) -> tuple:
        counter.in_step = True
        try:
            return graphable(*args)
        finally:
            counter.in_step = False

    one = _random_action_loop(env)
    one()
    env._step_graph = marked if env.cfg.graph_step else None
    with counter:
        for _ in range(steps):
            one()
    env._step_graph = None  # the next step builds the real one again
    return counter.total / steps, counter.inside / steps


def _fmt(x: float) -> str:
    return f"{x:,.0f}"


def print_table(rows: Sequence[Row], card: str, backend: str) -> None:
    """The env-vs-raw markdown table, ending with one ``summary:`` line per row."""
    print(f"\n### Env vs raw simulator throughput ({backend}, {card})\n")
    print(
        "| robot | envs | env steps/s | raw steps/s | env/raw | physics share of the env loop "
        "| episode ends per env step | TorchRL bound |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(
            f"| {r.robot} | {r.num_envs} | {_fmt(r.env_steps_per_s)} | {_fmt(r.raw_steps_per_s)} "
            f"| {r.ratio:.2f} | {'-' if np.isnan(r.physics_share) else f'{r.physics_share:.2f}'} "
            f"| {r.resets_per_step:.3f} | {r.machinery_bound:.2f} |"
        )
    print()
    card_id = card.replace(" ", "")
    for r in rows:
        print(
            f"summary: card={card_id} backend={backend} robot={r.robot} envs={r.num_envs} "
            f"env_steps_per_s={r.env_steps_per_s:.1f} raw_steps_per_s={r.raw_steps_per_s:.1f} "
            f"env_over_raw={r.ratio:.3f} physics_share={r.physics_share:.3f} "
            f"torchrl_bound={r.machinery_bound:.3f}"
        )


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the options, run the benchmarks and print the tables."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--backend", default="mujoco", choices=("mujoco", "warp"))
    p.add_argument("--device", default=None, help="torch device (default: cpu, cuda for warp)")
    p.add_argument("--robots", nargs="+", default=list(ROBOT_NAMES))
    p.add_argument("--num-envs", nargs="+", type=int, default=[16, 64, 256])
    p.add_argument("--steps", type=int, default=100, help="timed control steps per measurement")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps first (5 CPU, 50 CUDA)")
    p.add_argument("--episode-length-s", type=float, default=20.0)
    p.add_argument("--nthread", type=int, default=2, help="mujoco.rollout threads (CPU table)")
    p.add_argument("--no-rollout", action="store_true", help="skip the CPU mj_step/rollout table")
    p.add_argument("--profile", action="store_true", help="cProfile the env loop of the first case")
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="alternating env/raw pairs of runs per measurement (best steps/s, median ratio)",
    )
    p.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch intra-op threads (0: leave torch's default). The env's tensors are small; "
        "with more threads than free cores, OpenMP barriers make each op milliseconds slow",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--kernel-profile",
        action="store_true",
        help="first print a torch.profiler table of --steps env steps of each configuration "
        "(on CUDA: the kernels with the most device time, those inside CUDA graphs included)",
    )
    p.add_argument(
        "--count-ops",
        action="store_true",
        help="first print the kernel-launching torch operations per step of each configuration "
        "(all, and inside the step function that env.graph_step replays as one graph)",
    )
    p.add_argument(
        "--pool-size",
        type=int,
        nargs="+",
        default=[0],
        help="embodiment pool sizes to compare (0: fresh sampling at every reset; N>0: resets draw "
        "from a device-resident pool of N pre-sampled embodiments)",
    )
    p.add_argument(
        "--nconmax",
        type=int,
        nargs="+",
        default=[0],
        help="warp: contact pool sizes per world to compare (0: the backend's default, 48 for "
        "these robots; benchmarks/contact_alloc.py measures what the motion needs)",
    )
    p.add_argument(
        "--init-joint-noise",
        type=float,
        nargs="+",
        default=[0.0],
        help="start-pose joint noises to compare (rad; env option init_joint_noise: a positive "
        "value adds the start pose's kinematics to every reset, on CUDA with a pool to every "
        "graphed step)",
    )
    switches = {
        "--graph-resets": "compare the pool reset eager (0) and replayed as a CUDA graph (1; env "
        "option graph_resets; CUDA with a pool only)",
        "--auto-reset": "compare TorchRL's resets after the step (0) with the env resetting done "
        "envs inside the step (1; env option auto_reset: no host read of the done flags)",
        "--deterministic-physics": "compare MuJoCo-Warp's default stepping (0) with its bitwise "
        "run-to-run reproducible mode (1; env option deterministic_physics)",
        "--graph-step": "compare the step launched op by op (0) with the whole step replayed as "
        "one CUDA graph (1; env option graph_step; needs --auto-reset 1 and a pool)",
        "--compile-step": "compare the step's tensor work eager (0) with torch.compile'd (1; env "
        "option compile_step: inductor fuses its small kernels)",
    }
    for flag, text in switches.items():
        p.add_argument(flag, nargs="+", type=int, default=[0], choices=(0, 1), help=text)
    args = p.parse_args(argv)

    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device or ("cuda" if args.backend == "warp" else "cpu"))
    warmup = args.warmup if args.warmup is not None else (50 if device.type == "cuda" else 5)
    card = card_name(device)
    print(
        f"device: {card} | backend: {args.backend} | torch {torch.__version__} | "
        f"mujoco {mujoco.__version__} | torch threads {torch.get_num_threads()} | "
        f"steps {args.steps} (+{warmup} warm-up) | substeps {SUBSTEPS}"
    )

    rows: list[Row] = []
    rollout_rows: list[tuple[str, int, float, float]] = []
    cases = [
        (r, n, p, g, a, d, s, c, k, q)
        for r in args.robots
        for n in args.num_envs
        for p in args.pool_size
        for g in args.graph_resets
        for a in args.auto_reset
        for d in args.deterministic_physics
        for s in args.graph_step
        for c in args.compile_step
        for k in args.nconmax
        for q in args.init_joint_noise
        if not (g and p == 0) and not (s and (p == 0 or not a))
    ]
    for robot, n, pool, graph, auto, det, whole, comp, ncon, noise in cases:
        env = make_env(
            backend=args.backend,
            robots=(robot,),
            num_envs=n,
            device=str(device),
            seed=args.seed,
            episode_length_s=args.episode_length_s,
            pool_size=pool,
            graph_resets=bool(graph),
            auto_reset=bool(auto),
            deterministic_physics=bool(det),
            graph_step=bool(whole),
            compile_step=bool(comp),
            init_joint_noise=noise,
            backend_options={"nconmax": ncon} if ncon else None,
        )
        if comp:
            run_reset_path_once(env)
        if args.count_ops and comp:
            print("  ops per step: not counted with compile_step (compiled code is not seen)")
        elif args.count_ops:
            total, inside = count_step_ops(env, 10)
            print(
                f"  ops per step: {total:.0f} kernel-launching torch operations, {inside:.0f} of "
                "them inside the step function graph_step replays"
            )
        if args.kernel_profile:
            one = _random_action_loop(env)
            for _ in range(warmup):
                one()
            print_profile(
                lambda one=one: [one() for _ in range(args.steps)],
                device,
                f"{robot} env steps (graph_step={whole}, compile_step={comp})",
                calls=args.steps,
                rows=40,
            )
        if args.profile and not rows:
            print(f"\n### cProfile: {robot}, {n} envs, {args.steps} steps (by own time)\n")
            print("```\n" + profile_env(env, args.steps) + "```")
        pairs = [
            (bench_env(env, args.steps, warmup, 1), bench_raw(env, args.steps, warmup, 1))
            for _ in range(args.repeats)
        ]
        env_sps = max(e for (e, _), _ in pairs)
        raw_sps = max(r for _, r in pairs)
        resets = float(np.mean([ends for (_, ends), _ in pairs]))
        ratio = float(np.median([e / r for (e, _), r in pairs]))
        share = physics_share(env, args.steps, warmup)
        bound = machinery_bound(env, raw_sps, args.steps, warmup)
        label = robot if pool == 0 else f"{robot}+pool{pool}" + ("+graph" if graph else "")
        label += ("+auto_reset" if auto else "") + ("+deterministic" if det else "")
        label += ("+graph_step" if whole else "") + ("+compile_step" if comp else "")
        label += f"+nconmax{ncon}" if ncon else ""
        label += f"+noise{noise:g}" if noise else ""
        rows.append(Row(label, n, env_sps, raw_sps, resets, ratio, share, bound))
        if args.backend == "mujoco" and not args.no_rollout:
            rollout_rows.append(
                (robot, n, *bench_cpu_rollout(env, args.steps, args.nthread, args.repeats))
            )
        print(
            f"  {robot} N={n} pool={pool} graph={graph} auto_reset={auto} deterministic={det} "
            f"graph_step={whole} compile_step={comp} init_joint_noise={noise:g}: "
            f"env {_fmt(env_sps)}/s raw {_fmt(raw_sps)}/s",
            flush=True,
        )
        del env

    print_table(rows, card, args.backend)
    if rollout_rows:
        print(
            f"\n### CPU raw stepping: per-env mj_step loop vs mujoco.rollout "
            f"(nthread={args.nthread}, {card})\n"
        )
        print("| robot | envs | mj_step loop steps/s | rollout steps/s | rollout/loop |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for robot, n, loop_sps, roll_sps in rollout_rows:
            speedup = roll_sps / loop_sps
            print(f"| {robot} | {n} | {_fmt(loop_sps)} | {_fmt(roll_sps)} | {speedup:.2f} |")
        print()
        for robot, n, loop_sps, roll_sps in rollout_rows:
            print(
                f"rollout_summary: card={card.replace(' ', '')} robot={robot} envs={n} "
                f"nthread={args.nthread} loop_steps_per_s={loop_sps:.1f} "
                f"rollout_steps_per_s={roll_sps:.1f} rollout_over_loop={roll_sps / loop_sps:.3f}"
            )


if __name__ == "__main__":
    main()
