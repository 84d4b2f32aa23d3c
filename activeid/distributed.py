"""Data-parallel training over processes with ``torch.distributed`` (one process per GPU, or CPU
processes with gloo), launched by ``torchrun``::

    torchrun --standalone --nproc_per_node=8 recipes/ppo_active_id.py backend=warp

Each rank runs its own :class:`~activeid.envs.LeggedEnv` over ``env.num_envs / world_size`` envs
(``env.num_envs`` is the *total*, so the batch per iteration and ``collector.total_frames`` mean
the same at any world size) with its own seed stream (:func:`rank_seed`), collects its own
rollouts and computes its losses on its own minibatches. After every ``backward`` the gradients
of all trained parameters are averaged over the ranks (:func:`all_reduce_grads`), so every rank
clips the same gradient and takes the same Adam step, and the parameters (broadcast from rank 0
once, :func:`broadcast_module`) stay identical without further communication.

Why an explicit all-reduce rather than ``DistributedDataParallel``: DDP wraps one ``nn.Module``
and hooks *its* ``forward``, but here three networks (policy, critic, identifier) are called from
inside TorchRL's ``ClipPPOLoss`` (with functional parameters), the identification loss and GAE
(an extra no-grad critic pass), so DDP's reducer would see none or the wrong calls. One flat
all-reduce per optimizer step of all gradients costs little: the three networks hold 0.2 M (CPU
default) to 1.2 M (paper scale, 5 MB of float32) parameters, small next to the simulation; it only
gives up DDP's overlap of communication with ``backward``.

Equivalence with one process: every rank holds the same number of envs, so minibatch ``k`` of an
epoch has the same size on every rank, and the average of the ranks' gradients of minibatch means
is the gradient of the mean over the union of their minibatches, i.e. exactly the single-process
update on the concatenated batch (no extra loss scaling is needed). That holds for every loss term
that is a plain mean over samples (PPO surrogate, critic L2, L_general); for the advantage
normalization (``loss.normalize_advantage``), because the trainer then standardizes with the mean
and std of the union (:func:`standardize`, one small all-reduce per step); and for the masked
joint mean L_joint when every rank's minibatch holds the same number of real joints (robots of
equal joint counts, e.g. go2 + anymal_c). It is not exact for L_joint over robots of different
joint counts (each rank's minibatch then weighs equally rather than per real joint), nor for a
sampled entropy estimate (``loss.entropy_coef > 0`` with the TanhNormal policy: each rank draws
its own samples).

Metrics are reduced over the ranks before they are logged (:func:`reduce_metrics`: means, counts
summed); only rank 0 logs, prints and writes checkpoints, into which every rank's env state is
gathered (:func:`gather_to_main`). Resuming restores networks, optimizer, iteration and frames at
any world size; the per-rank env state, rollout carry and RNG streams only at the world size (and
on the kind of device and with the backend) that wrote the checkpoint (otherwise fresh envs, with
a warning; see :meth:`activeid.training.ActiveIdTrainer.load_state_dict`).

Outside ``torchrun`` (``WORLD_SIZE`` unset or 1) no process group exists, every collective here
returns the local value and :func:`world_size` is 1, so single-process runs are unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from activeid.config import ConfigError

#: Set (``os.environ.setdefault``) before NCCL starts: NVLink multicast (NVLS / symmetric-memory
#: multicast) stays off in NCCL, PyTorch and NVSHMEM. The shared multi-GPU hosts require it (a
#: program using multicast can take the host's GPUs out of service), and all-reduces of this size
#: gain nothing from it.
NCCL_ENV = {
    "NCCL_NVLS_ENABLE": "0",
    "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1",
    "NVSHMEM_DISABLE_NVLS": "1",
}
#: Seed offset between ranks (a prime much larger than any seed sweep), see :func:`rank_seed`.
RANK_SEED_STRIDE = 1_000_003
#: Metrics that are counts: summed over ranks (all others are averaged).
SUMMED_METRICS = ("nan_resets", "overflow_resets", "nonfinite_actions")

_device: torch.device | None = None


# ------------------------------------------------------------------------------- rank information
def is_distributed() -> bool:
    """True inside an initialized process group of more than one process."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    """Number of processes (1 outside ``torchrun``)."""
    return dist.get_world_size() if is_distributed() else 1


def rank() -> int:
    """This process's global rank (0 outside ``torchrun``)."""
    return dist.get_rank() if is_distributed() else 0


def local_rank() -> int:
    """This process's rank on its host (``LOCAL_RANK`` from ``torchrun``; 0 outside it)."""
    return int(os.environ.get("LOCAL_RANK", "0")) if is_distributed() else 0


def is_main() -> bool:
    """True on rank 0, the only rank that logs, prints and writes checkpoints (also before
    :func:`init`, from ``torchrun``'s ``RANK`` where ``WORLD_SIZE > 1``)."""
    if not is_distributed() and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return int(os.environ.get("RANK", "0")) == 0
    return rank() == 0


def rank_seed(seed: int, rank_: int | None = None) -> int:
    """Seed of a rank's env and sampling streams: ``seed + RANK_SEED_STRIDE * rank`` (rank 0 keeps
    ``seed``, so a one-process run is unchanged)."""
    return int(seed) + RANK_SEED_STRIDE * (rank() if rank_ is None else rank_)


def device(name: str | torch.device) -> torch.device:
    """The torch device of this rank: ``cuda:{local_rank}`` for a CUDA device when distributed,
    else ``name`` as given."""
    dev = torch.device(name)
    if dev.type == "cuda" and is_distributed():
        return torch.device("cuda", local_rank())
    return dev


def local_num_envs(total: int, num_robots: int) -> int:
    """Envs of this rank: ``total / world_size``.

    Raises:
        ConfigError: ``total`` is not divisible by the world size, a rank would hold fewer envs
            than there are robots (every rank runs every robot), or the ranks' splits of their
            envs among the robots would add up to another mix than one process's split of
            ``total`` (``env.num_envs`` must mean the same at any process count).
    """
    world = world_size()
    if total % world:
        raise ConfigError(
            f"env.num_envs={total} (the total over all processes) must be divisible by the "
            f"number of processes ({world})"
        )
    if total // world < num_robots:
        raise ConfigError(
            f"env.num_envs={total} over {world} processes leaves {total // world} envs per "
            f"process, fewer than the {num_robots} robots"
        )
    from activeid.envs.legged_env import robot_split

    local = total // world
    one_process, per_rank = robot_split(total, num_robots), robot_split(local, num_robots)
    if [world * n for n in per_rank] != one_process:
        raise ConfigError(
            f"env.num_envs={total} over {world} processes gives each {local} envs, split "
            f"{per_rank} among the robots: {[world * n for n in per_rank]} in all, not the "
            f"{one_process} of one process; make env.num_envs / {world} a multiple of "
            f"{num_robots}"
        )
    return local


# ---------------------------------------------------------------------------- set-up and teardown
def init(device_name: str = "cpu", timeout_s: float = 1800.0) -> torch.device:
    """Join the process group described by ``torchrun``'s environment (``WORLD_SIZE``, ``RANK``,
    ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``) when ``WORLD_SIZE > 1``: NCCL for a CUDA
    device (after :data:`NCCL_ENV` and ``torch.cuda.set_device(local_rank)``), else gloo.

    Returns:
        This rank's device (:func:`device`).
    """
    global _device
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        cuda = torch.device(device_name).type == "cuda"
        if cuda:
            for key, value in NCCL_ENV.items():
                os.environ.setdefault(key, value)
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if cuda else "gloo", timeout=timedelta(seconds=timeout_s))
    _device = device(device_name)
    return _device


def teardown() -> None:
    """Leave the process group (a no-op outside one)."""
    global _device
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    _device = None


def _comm_device() -> torch.device:
    """Where small collective buffers live: the rank's GPU under NCCL, else the CPU."""
    if dist.get_backend() != "nccl":
        return torch.device("cpu")
    if _device is not None and _device.type == "cuda":
        return _device
    return torch.device("cuda", torch.cuda.current_device())


# ---------------------------------------------------------------------------------- collectives
@torch.no_grad()
def broadcast_module(*modules: nn.Module, src: int = 0) -> None:
    """Overwrite every parameter and buffer of ``modules`` (in place) with rank ``src``'s."""
    if not is_distributed():
        return
    for module in modules:
        for tensor in module.state_dict(keep_vars=True).values():
            if isinstance(tensor, torch.Tensor):
                dist.broadcast(tensor.data, src=src)


@torch.no_grad()
def all_reduce_grads(params: Iterable[torch.Tensor]) -> None:
    """Average ``.grad`` of ``params`` over the ranks, in place (call after ``backward`` and before
    clipping). One flat all-reduce per dtype; a missing gradient counts as zeros on that rank (so a
    parameter unused on every rank gets a zero gradient instead of none)."""
    if not is_distributed():
        return
    params = list(params)
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    world = world_size()
    for dtype in dict.fromkeys(p.grad.dtype for p in params):
        grads = [p.grad for p in params if p.grad.dtype == dtype]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)  # gloo has no AVG
        flat.div_(world)
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()


def reduce_metrics(
    metrics: Mapping[str, float], summed: Iterable[str] = SUMMED_METRICS
) -> dict[str, float]:
    """Metrics over all ranks: the mean of each rank's value, the sum for the counts in ``summed``.
    A key missing on some ranks is reduced over the ranks that have it. Collective."""
    if not is_distributed():
        return dict(metrics)
    gathered: list[Any] = [None] * world_size()
    dist.all_gather_object(gathered, {k: float(v) for k, v in metrics.items()})
    summed = set(summed)
    out: dict[str, float] = {}
    for key in dict.fromkeys(k for m in gathered for k in m):
        values = [m[key] for m in gathered if key in m]
        out[key] = sum(values) if key in summed else sum(values) / len(values)
    return out


def standardize(x: torch.Tensor, eps: float = torch.finfo(torch.float).resolution) -> torch.Tensor:
    """``(x - mean) / std`` with the mean and (unbiased) std over the union of every rank's ``x``,
    as TorchRL's advantage normalization computes them over one process's ``x``. Collective."""
    if not is_distributed():
        return (x - x.mean()) / x.std().clamp_min(eps)
    xd = x.detach().double()
    stats = torch.stack(
        [
            # A fill, not a host -> device copy: this runs inside the captured update step.
            xd.new_full((), float(x.numel())),
            xd.sum(),
            xd.square().sum(),
        ]
    )
    dist.all_reduce(stats, op=dist.ReduceOp.SUM)
    n, total, squares = stats.unbind()
    mean = total / n
    std = ((squares - n * mean * mean) / (n - 1).clamp_min(1)).clamp_min(0).sqrt()
    return (x - mean.to(x.dtype)) / std.to(x.dtype).clamp_min(eps)


def barrier() -> None:
    """Wait until every rank gets here (e.g. rank 0's checkpoint write done). Collective."""
    if is_distributed():
        dist.barrier()


def any_rank(flag: bool) -> bool:
    """True on every rank if ``flag`` is True on any rank (e.g. a stop request seen by one rank, so
    that all leave the training loop at the same iteration). Collective."""
    if not is_distributed():
        return bool(flag)
    t = torch.tensor([1.0 if flag else 0.0], device=_comm_device())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, Mapping):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def gather_to_main(obj: Any) -> list[Any] | None:
    """Every rank's ``obj`` (tensors moved to the CPU), as a list by rank on rank 0 and ``None``
    elsewhere (``[obj]`` outside a process group). Collective."""
    obj = _to_cpu(obj)
    if not is_distributed():
        return [obj]
    out: list[Any] | None = [None] * world_size() if is_main() else None
    dist.gather_object(obj, out, dst=0)
    return out
