"""Forward + backward throughput of the URMA policy, the URMA critic and the identifier.

For each joint count ``J`` (all joints real, batch padded to ``J``) it times one training-style
step per module: policy ``log_prob`` of a stored action (what PPO differentiates), critic value,
and the identifier's :class:`~activeid.modules.IdentificationLoss` over an ``(N, T)`` sequence in
recurrent mode (truncated BPTT, a few mid-sequence resets). Timers synchronize CUDA; every case has
warm-up iterations (which also absorb ``torch.compile`` compilation). Prints a markdown table.

Examples::

    python benchmarks/modules_throughput.py                       # CPU, 4096 envs
    python benchmarks/modules_throughput.py --num-envs 512 --iters 5
    python benchmarks/modules_throughput.py --device cuda --compile
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from timing import card_name, sync

from activeid import keys as K
from activeid.descriptions import GENERAL_DESCRIPTION_DIM, JOINT_DESCRIPTION_DIM
from activeid.modules import URMA, IdentificationLoss, MaskedTanhNormal, URMACritic, make_identifier


def _time(step: Callable[[], None], device: torch.device, warmup: int, iters: int) -> float:
    """Median wall time of ``step`` in milliseconds."""
    for _ in range(warmup):
        step()
    sync(device)
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        step()
        sync(device)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _observations(n: int, j: int, batch: tuple[int, ...], device: torch.device) -> TensorDict:
    g = torch.Generator(device="cpu").manual_seed(0)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g).to(device)

    return TensorDict(
        {
            K.NOMINAL_JOINT_DESCRIPTION: rand(*batch, j, JOINT_DESCRIPTION_DIM),
            K.JOINT_STATE: rand(*batch, j, K.JOINT_STATE_DIM),
            K.JOINT_MASK: torch.ones(*batch, j, dtype=torch.bool, device=device),
            K.GENERAL_STATE: rand(*batch, K.GENERAL_STATE_DIM),
            K.NOMINAL_GENERAL_DESCRIPTION: rand(*batch, GENERAL_DESCRIPTION_DIM),
            K.TRUE_JOINT_DESCRIPTION: rand(*batch, j, JOINT_DESCRIPTION_DIM),
            K.TRUE_GENERAL_DESCRIPTION: rand(*batch, GENERAL_DESCRIPTION_DIM),
        },
        batch_size=batch,
        device=device,
    )


def _obs_tensors(td: TensorDict) -> list[torch.Tensor]:
    return [
        td[K.NOMINAL_JOINT_DESCRIPTION],
        td[K.JOINT_STATE],
        td[K.JOINT_MASK],
        td[K.GENERAL_STATE],
        td[K.NOMINAL_GENERAL_DESCRIPTION],
    ]


def bench_policy(
    n: int, j: int, device: torch.device, compile_: bool, args: argparse.Namespace
) -> float:
    """Policy forward + log-prob + backward, ms."""
    net = URMA().to(device)
    fwd = torch.compile(net) if compile_ else net
    obs = _obs_tensors(_observations(n, j, (n,), device))
    action = torch.rand(n, j, device=device) * 1.8 - 0.9

    def step() -> None:
        net.zero_grad(set_to_none=True)
        loc, scale = fwd(*obs)
        MaskedTanhNormal(loc, scale, obs[2]).log_prob(action).mean().backward()

    return _time(step, device, args.warmup, args.iters)


def bench_critic(
    n: int, j: int, device: torch.device, compile_: bool, args: argparse.Namespace
) -> float:
    """Critic forward + backward, ms."""
    net = URMACritic().to(device)
    fwd = torch.compile(net) if compile_ else net
    obs = _obs_tensors(_observations(n, j, (n,), device))

    def step() -> None:
        net.zero_grad(set_to_none=True)
        fwd(*obs).pow(2).mean().backward()

    return _time(step, device, args.warmup, args.iters)


def bench_identifier(
    n: int, j: int, device: torch.device, compile_: bool, args: argparse.Namespace
) -> float:
    """IdentificationLoss (recurrent identifier over (N, T)) forward + backward, ms."""
    identifier = make_identifier().to(device)
    if compile_:
        # The per-step encoder and heads are compiled; the GRU stays on cuDNN / ATen.
        identifier.module[0].module.compile()
        identifier.module[3].module.compile()
    loss = IdentificationLoss(identifier, diagnostics=False)
    t = args.seq_len
    seq = _observations(n, j, (n, t), device)
    g = torch.Generator(device="cpu").manual_seed(1)
    is_init = torch.rand(n, t, 1, generator=g) < args.reset_prob
    seq[K.IS_INIT] = is_init.to(device)
    seq[K.IDENTIFIER_HIDDEN] = torch.zeros(
        n, t, identifier.num_layers, identifier.hidden_size, device=device
    )

    def step() -> None:
        identifier.zero_grad(set_to_none=True)
        loss(seq)["loss_identification"].backward()

    return _time(step, device, args.warmup, args.iters)


def main() -> None:
    """Run the benchmark and print a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--joints", type=int, nargs="+", default=[12, 23, 29])
    parser.add_argument("--seq-len", type=int, default=16, help="identifier sequence length T")
    parser.add_argument("--reset-prob", type=float, default=1e-3, help="is_init rate per step")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--modules", nargs="+", default=["policy", "critic", "identifier"])
    args = parser.parse_args()
    device = torch.device(args.device)
    benches = {"policy": bench_policy, "critic": bench_critic, "identifier": bench_identifier}
    n = args.num_envs

    print(
        f"Device: {card_name(device)} ({torch.get_num_threads()} torch threads); "
        f"torch {torch.__version__}; N = {n}, T = {args.seq_len}"
    )
    print()
    header = "| module | J | samples | eager ms | eager samples/s |"
    sep = "|---|---|---|---|---|"
    if args.compile:
        header += " compiled ms | compiled samples/s | speedup |"
        sep += "---|---|---|"
    print(header)
    print(sep)
    for name in args.modules:
        for j in args.joints:
            samples = n * (args.seq_len if name == "identifier" else 1)
            eager = benches[name](n, j, device, False, args)
            row = f"| {name} | {j} | {samples} | {eager:.1f} | {samples / eager * 1e3:,.0f} |"
            if args.compile:
                torch._dynamo.reset()
                comp = benches[name](n, j, device, True, args)
                row += f" {comp:.1f} | {samples / comp * 1e3:,.0f} | {eager / comp:.2f}x |"
            print(row, flush=True)


if __name__ == "__main__":
    main()
