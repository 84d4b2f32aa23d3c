"""The identifier's GRU alone: TorchRL ``GRUModule`` recurrent backends, one against another.

The update replays the GRU over whole env sequences with resets inside them. Its backend decides
whether the minibatch step can be one CUDA graph (``pad`` sizes cuDNN segments on the host;
``scan`` and ``triton`` do not) and what the first call costs (``triton`` compiles and autotunes
its kernels on first use, ``scan`` traces its loop). For each backend, on sequences of the
update's shape (``--envs`` sequences x ``--steps`` steps, ``--embed`` inputs, ``--hidden`` units,
an episode start with probability ``--reset-prob`` per step):

* ``first call s``: the first forward + backward (compilation, autotuning, cuDNN plans),
  synchronized;
* ``ms``: a forward + backward afterwards (mean of ``--iters``, after ``--warmup`` more calls),
  eager, and on CUDA also replayed as a CUDA graph (``tensordict.nn.CudaGraphModule``) for the
  backends that can be captured;
* ``max |out - pad|``: the largest difference of the outputs from the ``pad`` backend's on the
  same weights and inputs (the backends compute the same thing).

Each phase prints a line as it ends (flushed), so a run cut short still shows where the time went.
Every results table ends with one line per row:
``summary: card=<name> backend=<b> mode=<eager|graph> first_call_s=<x> ms=<y>``.

    python benchmarks/gru_backends.py                          # CUDA: pad, scan, triton
    python benchmarks/gru_backends.py --device cpu --envs 32   # CPU: pad, scan
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict
from timing import card_name, sync
from torchrl.modules import GRUModule, set_recurrent_mode

from activeid.keys import IS_INIT


def make_gru(backend: str, embed: int, hidden: int, device: torch.device) -> GRUModule:
    """A one-layer ``GRUModule`` reading ``embed``, ``hidden`` and ``is_init``."""
    return GRUModule(
        input_size=embed,
        hidden_size=hidden,
        recurrent_backend=backend,
        in_keys=["embed", "hidden", IS_INIT],
        out_keys=["out", ("next", "hidden")],
    ).to(device)


def make_batch(
    envs: int, steps: int, embed: int, hidden: int, reset_prob: float, device: torch.device
) -> TensorDict:
    """``(envs, steps)`` sequences: random inputs, a zero initial state, and episode starts at
    step 0 and with probability ``reset_prob`` at every later step."""
    g = torch.Generator().manual_seed(0)
    is_init = torch.rand(envs, steps, 1, generator=g) < reset_prob
    is_init[:, 0] = True
    return TensorDict(
        {
            "embed": torch.randn(envs, steps, embed, generator=g),
            "hidden": torch.zeros(envs, steps, 1, hidden),
            IS_INIT: is_init,
        },
        batch_size=[envs, steps],
    ).to(device)


def forward_backward(gru: GRUModule) -> Callable[[TensorDict], torch.Tensor]:
    """One forward + backward over the sequences (gradients accumulate in the module); returns
    the outputs, detached."""

    def step(td: TensorDict) -> torch.Tensor:
        with set_recurrent_mode(True):
            # A new structure over the inputs: the module writes its outputs (which require
            # grad) into it, not into ``td``, whose entries a graph replay copies.
            out = gru(td.select(*gru.in_keys))["out"]
        out.square().mean().backward()
        return out.detach()

    return step


def time_calls(
    fn: Callable[[TensorDict], torch.Tensor],
    td: TensorDict,
    warmup: int,
    iters: int,
    device: torch.device,
    label: str,
) -> tuple[float, float, torch.Tensor]:
    """Seconds of the first call, mean ms of ``iters`` calls after ``warmup`` more, and the
    first call's output. Prints each phase as it ends."""
    sync(device)
    t0 = time.perf_counter()
    out = fn(td)
    sync(device)
    first = time.perf_counter() - t0
    print(f"  {label}: first call {first:.2f} s", flush=True)
    for _ in range(warmup):
        fn(td)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn(td)
    sync(device)
    ms = 1e3 * (time.perf_counter() - t0) / iters
    print(f"  {label}: {ms:.2f} ms per forward + backward", flush=True)
    return first, ms, out


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the options, time every backend and print the table."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument(
        "--backends", nargs="+", default=None, help="default: pad scan (+ triton on CUDA)"
    )
    p.add_argument("--envs", type=int, default=256, help="sequences (the update's minibatch: 256)")
    p.add_argument("--steps", type=int, default=128, help="time steps per sequence")
    p.add_argument("--embed", type=int, default=256, help="GRU input width (identifier embedding)")
    p.add_argument("--hidden", type=int, default=256, help="GRU hidden width")
    p.add_argument("--reset-prob", type=float, default=0.01, help="episode starts per step")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--no-graph", action="store_true", help="skip the CUDA-graph replays")
    args = p.parse_args(argv)

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    backends = args.backends or ["pad", "scan", *(["triton"] if cuda else [])]
    card = card_name(device)
    print(
        f"card: {card} | torch {torch.__version__} | {args.envs} sequences x {args.steps} steps, "
        f"input {args.embed}, hidden {args.hidden}, reset probability {args.reset_prob}",
        flush=True,
    )
    td = make_batch(args.envs, args.steps, args.embed, args.hidden, args.reset_prob, device)
    torch.manual_seed(0)
    weights = make_gru("pad", args.embed, args.hidden, device).state_dict()
    reference: torch.Tensor | None = None
    rows: list[tuple[str, str, float, float, float]] = []
    for backend in backends:
        modes = ["eager"] + (["graph"] if cuda and not args.no_graph and backend != "pad" else [])
        for mode in modes:
            label = f"{backend} {mode}"
            try:
                gru = make_gru(backend, args.embed, args.hidden, device)
                gru.load_state_dict(weights)
                fn = forward_backward(gru)
                if mode == "graph":
                    from tensordict.nn import CudaGraphModule

                    fn = CudaGraphModule(fn, warmup=args.warmup)
                first, ms, out = time_calls(fn, td, args.warmup, args.iters, device, label)
            except Exception as err:  # a backend this machine cannot run (e.g. no triton)
                print(f"  {label} failed: {type(err).__name__}: {err}", flush=True)
                continue
            if reference is None and backend == "pad":
                reference = out
            diff = float((out - reference).abs().max()) if reference is not None else float("nan")
            rows.append((backend, mode, first, ms, diff))

    print("\n| backend | mode | first call s | ms per forward + backward | max abs diff to pad |")
    print("|---|---|---:|---:|---:|")
    for backend, mode, first, ms, diff in rows:
        print(f"| {backend} | {mode} | {first:.2f} | {ms:.2f} | {diff:.2e} |")
    print()
    card_id = "".join(card.split())
    for backend, mode, first, ms, _ in rows:
        print(
            f"summary: card={card_id} backend={backend} mode={mode} first_call_s={first:.2f} "
            f"ms={ms:.3f}"
        )


if __name__ == "__main__":
    main()
