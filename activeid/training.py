"""Building blocks of the active-identification PPO recipe, kept out of the script itself.

:class:`ActiveIdTrainer` owns the env, the three networks (URMA policy, URMA critic, GRU
identifier), the losses (TorchRL ``ClipPPOLoss`` + :class:`~activeid.modules.IdentificationLoss`),
the optimizer and the rollout state, and exposes one :meth:`ActiveIdTrainer.iteration` (collect ->
r_id -> GAE -> PPO epochs) plus a complete :meth:`~ActiveIdTrainer.state_dict` so a run resumes
bit for bit.

Per iteration:

1. Collect ``T`` steps of all ``N`` envs with ``TensorDictSequential(identifier encoder + GRU,
   actor)``: the identifier's GRU state is carried every step (reset where ``is_init``) and
   stored; its heads are left out (step 2 evaluates them once, batched).
2. r_id for action a_t from the identifier's estimate *after* it has seen o_{t+1}
   (:class:`~activeid.modules.IdentificationReward` steps the identifier once more on the
   ``"next"`` observations from the stored state), added to the env's reward.
3. GAE (TorchRL): ``terminated`` cuts the bootstrap, truncation bootstraps from V(o_{t+1}).
4. ``ppo_epochs`` epochs over ``num_minibatches`` groups of whole env sequences: ClipPPOLoss on the
   flattened group, IdentificationLoss on the ``(n, T)`` sequences (truncated BPTT from the stored
   start state), summed ``loss_*`` entries, one backward, each network's gradient clipped by its
   own norm, one Adam step.

Under ``torchrun`` (:mod:`activeid.distributed`) every process runs this loop on its own
``env.num_envs / world_size`` envs and seed stream; the gradients are averaged over the processes
after each backward (before clipping), the metrics are reduced before they are returned, and
:meth:`~ActiveIdTrainer.state_dict` gathers every rank's env state to rank 0.
"""

from __future__ import annotations

import gc
import math
import time
import warnings
import weakref
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictSequential
from tensordict.utils import NestedKey
from torch.nn.utils import get_total_norm
from torchrl.envs import Compose, InitTracker
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from activeid import distributed, keys
from activeid.envs.graph import current_cuda_stream, recover_from_failed_capture
from activeid.envs.legged_env import EnvCfg, LeggedEnv
from activeid.envs.transformed import LeggedTransformedEnv
from activeid.randomization import RandomizationCfg
from activeid.robots.builder import CONTROL_DT

if TYPE_CHECKING:
    from activeid.modules.batching import JointLayout

#: Samples per network call when a whole rollout is scored at once (r_id, values for GAE). The
#: per-joint activations are ~15 KB a sample at paper network sizes (one (samples, 29 joints, 128)
#: float32 tensor alone is 15 KB a sample): 2**16 keeps a call to ~1 GiB per such tensor, where
#: 2**18 made a 4096-env H100 iteration peak at 29 GiB and 8192 envs run out of memory.
INFERENCE_BATCH = 2**16


def make_env_from_cfg(
    cfg: DictConfig,
    seed: int | None = None,
    robots: Sequence[str] | None = None,
    num_envs: int | None = None,
    device: str | torch.device | None = None,
) -> LeggedEnv:
    """The recipe's env: ``cfg.env`` + ``cfg.robots`` + ``cfg.randomization`` on ``cfg.backend``
    (``seed``, ``robots``, ``num_envs`` and ``device`` override ``cfg``)."""
    env_kwargs = OmegaConf.to_container(cfg.env, resolve=True)
    if num_envs is not None:
        env_kwargs["num_envs"] = num_envs
    env_cfg = EnvCfg(
        robots=tuple(_robot_spec(cfg, r) for r in (robots if robots is not None else cfg.robots)),
        randomization=RandomizationCfg(**OmegaConf.to_container(cfg.randomization, resolve=True)),
        **env_kwargs,
    )
    return LeggedEnv(
        env_cfg,
        backend=cfg.backend,
        device=cfg.device if device is None else device,
        seed=cfg.seed if seed is None else seed,
    )


#: Adam's options that say how it runs, not what it computes: a resumed run keeps its own.
_OPTIMIZER_FLAGS = ("capturable", "fused", "foreach", "differentiable")


def release_memory(device: str | torch.device) -> None:
    """Free what trainers and envs that are no longer referenced still hold: their CUDA graphs
    and the callbacks those capture refer back to them, so only the cycle collector frees them
    (call it between trainers built one after another: benchmark rows, evaluated methods),
    then hand torch's cached CUDA blocks back to the device."""
    gc.collect()
    if torch.device(device).type == "cuda":
        torch.cuda.empty_cache()


def restores_rank_state(
    state: dict[str, Any],
    world_size: int,
    device: str | torch.device | None = None,
    backend: str | None = None,
) -> bool:
    """Whether resuming ``state`` (an :meth:`ActiveIdTrainer.state_dict`) on ``world_size``
    processes restores its per-rank part (env state, rollout carry, RNG streams), or starts
    those fresh from the seed: a portable checkpoint has none, one written by another number
    of processes has a part per process it ran on, and one written on another kind of device
    (``device``: the resuming run's, e.g. a CPU run resumed on CUDA) or with another simulator
    ``backend`` holds generator states and simulator snapshots of the other kind (None: not
    compared). Checkpoints from before multi-process training hold one rank's part at the top
    level."""
    ranks = state["ranks"] if "ranks" in state else [None]
    saved_world = int(state.get("world_size", 1))
    if not (ranks and saved_world == world_size and len(ranks) == world_size):
        return False
    saved = state.get("config", {})
    if device is not None and "device" in saved:
        if torch.device(saved["device"]).type != torch.device(device).type:
            return False
    return backend is None or saved.get("backend", backend) == backend


def chirp_phase(t: torch.Tensor, base_hz: float, duration_s: float) -> torch.Tensor:
    """Phase (rad) at times ``t`` (s) of the ``sine`` baseline's chirp, whose frequency sweeps
    linearly from 0.2 to 2 x ``base_hz`` over ``duration_s``: the integral of
    ``2 pi base_hz (0.2 + 1.8 t / duration_s)``."""
    duration_s = max(duration_s, 1e-6)
    return math.tau * base_hz * (0.2 * t + 0.9 * t * t / duration_s)


def _robot_spec(cfg: DictConfig, robot: str) -> Any:  # noqa: ANN401
    """A robot of ``cfg.robots`` as :class:`~activeid.envs.legged_env.LeggedEnv` takes it: the
    name, or an MJCF file's :class:`~activeid.robots.RobotSpec` with its ``cfg.mjcf`` options."""
    from pathlib import Path

    from activeid.robots import get_robot

    options = None
    if str(robot).endswith(".xml"):
        options = cfg.get("mjcf", {}).get(Path(str(robot)).stem)
    if options is None:
        return robot
    options = OmegaConf.to_container(options, resolve=True)
    options["trunk"] = options["trunk"] or None
    options["foot_geoms"] = tuple(options["foot_geoms"])
    return get_robot(robot, **options)


def make_networks(cfg: DictConfig) -> tuple[Any, Any, Any]:
    """URMA actor, URMA critic and GRU identifier sized by ``cfg.policy`` / ``cfg.identifier``."""
    from activeid.modules import make_identifier, make_urma_actor, make_urma_critic

    p, i = cfg.policy, cfg.identifier
    actor = make_urma_actor(
        num_slots=p.num_slots,
        latent_dim=p.joint_latent_dim,
        core_hidden=tuple(p.core_hidden),
        decoder_hidden=p.decoder_hidden,
        init_std=p.init_std,
    )
    critic = make_urma_critic(
        privileged=p.critic_privileged,
        num_slots=p.num_slots,
        latent_dim=p.joint_latent_dim,
        core_hidden=tuple(p.core_hidden),
    )
    identifier = make_identifier(
        num_slots=i.num_slots,
        latent_dim=i.joint_latent_dim,
        embed_dim=i.encoder_hidden,
        hidden_size=i.gru_hidden,
        decoder_hidden=i.decoder_hidden,
        recurrent_backend=i.get("recurrent_backend", "pad"),
    )
    return actor, critic, identifier


def _network_bodies(actor: Any, critic: Any, identifier: Any) -> list[torch.nn.Module]:
    """The plain ``nn.Module`` networks inside the TorchRL wrappers (the identifier's GRU aside):
    URMA actor, URMA critic, identifier encoder, identifier heads."""
    return [
        actor.module[0].module,
        critic.module,
        identifier.module[0].module,
        identifier.module[3].module,
    ]


def autocast_networks(actor: Any, critic: Any, identifier: Any) -> None:
    """bfloat16 autocast for the networks inside the TorchRL wrappers, in place
    (:func:`activeid.modules.precision.autocast_module`; parameter names are unchanged)."""
    from activeid.modules.precision import autocast_module

    for body in _network_bodies(actor, critic, identifier):
        autocast_module(body)


def compile_networks(actor: Any, critic: Any, identifier: Any) -> None:
    """``torch.compile`` the networks inside the TorchRL wrappers, in place (``nn.Module.compile``
    keeps parameter names, so checkpoints are unaffected). The identifier's GRU stays eager
    (cuDNN); its per-step encoder and heads are compiled."""
    for body in _network_bodies(actor, critic, identifier):
        body.compile()


_PPO_DIAGNOSTICS = ("kl_approx", "clip_fraction", "entropy")
"""ClipPPOLoss outputs logged beside its ``loss_*`` entries (the explained variance is the
trainer's own, see ``_minibatch_losses``)."""


def _same_tensor(a: torch.Tensor, b: torch.Tensor) -> bool:
    return (
        a.data_ptr() == b.data_ptr()
        and a.shape == b.shape
        and a.stride() == b.stride()
        and a.dtype == b.dtype
    )


def _constant_entries(td: TensorDictBase, candidates: Sequence) -> dict:
    """Of the ``candidates`` (keys an env promises never to modify in place), those a step holds
    as one tensor on both sides (root and ``"next"``): env buffers handed out at every step."""
    out = {}
    for key in candidates:
        full = unravel_key(("next", key))
        root, nxt = td.get(key, None), td.get(full, None)
        if root is not None and nxt is not None and _same_tensor(root, nxt):
            out[key] = out[full] = nxt
    return out


def _over_time(value: torch.Tensor, steps: int) -> torch.Tensor:
    """``(N, ...)`` -> an ``(N, steps, ...)`` view repeating it at every step (stride 0)."""
    return value.unsqueeze(1).expand(-1, steps, *value.shape[1:])


def _explained_variance(target: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """``1 - Var(target - value) / Var(target)`` over every sample (0-d)."""
    target, value = target.detach(), value.detach()
    eps = torch.finfo(target.dtype).eps
    residual = torch.var(target - value, correction=0)
    return 1.0 - residual / (torch.var(target, correction=0) + eps)


def split_repeated(batch: TensorDictBase) -> TensorDictBase:
    """A ``(N, T)`` rollout as a ``(N,)`` tensordict: ``"steps"`` holds the per-step entries
    ``(N, T)``, ``"first"`` the first step of the entries that only repeat over time (a stride-0
    time dimension: what :meth:`ActiveIdTrainer.collect` stores for the env's constant keys,
    e.g. the nominal descriptions). :func:`join_repeated` undoes it."""
    repeated = [
        key
        for key, value in batch.items(include_nested=True, leaves_only=True)
        if value.dim() > 1 and value.shape[1] > 1 and value.stride(1) == 0
    ]
    first = batch.select(*repeated).apply(lambda v: v[:, 0], batch_size=batch.shape[:1])
    return TensorDict(
        {"steps": batch.exclude(*repeated), "first": first}, batch_size=batch.shape[:1]
    )


def join_repeated(packed: TensorDictBase) -> TensorDictBase:
    """The ``(N, T)`` rollout of :func:`split_repeated`, the repeated entries as expanded views
    of their first step (no copy)."""
    steps = packed.get("steps")
    out = steps.copy()
    for key, value in packed.get("first").items(include_nested=True, leaves_only=True):
        out.set(key, _over_time(value, steps.shape[1]))
    return out


def select_rows(batch: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    """``batch[index]`` for a ``(N, T)`` rollout (env rows), except that entries which only repeat
    over time (see :func:`split_repeated`) stay expanded views of their indexed first step.
    Plain indexing would copy them out ``T`` times; kept as views, the URMA networks compute
    their description-only layers once per sequence instead of once per step."""
    return join_repeated(split_repeated(batch)[index])


def robot_minibatches(
    perm: torch.Tensor, robots: Sequence[tuple[slice, int]], groups: int
) -> list[tuple[torch.Tensor, JointLayout]]:
    """``groups`` minibatches of env rows, stratified by robot and sorted by it.

    Each robot's rows, in the order ``perm`` visits them, are split into ``groups`` near-equal
    parts; minibatch ``k`` is the ``k``-th part of every robot, robot after robot. Returns, per
    minibatch, its row index and its layout for :func:`activeid.modules.batching.joint_groups`
    (``(rows, joints)`` per robot that has rows in it). With fewer rows per robot than
    ``groups``, the minibatches that would be empty are left out.

    Args:
        perm: ``(N,)`` permutation of the env rows.
        robots: Per robot, its rows (a slice of ``0..N``) and its joint count.
        groups: Minibatches per epoch.
    """
    parts = []
    for rows, joints in robots:
        mine = perm[(perm >= rows.start) & (perm < rows.stop)]
        parts.append([(p, joints) for p in torch.tensor_split(mine, groups)])
    out = []
    for k in range(groups):
        blocks = [parts[r][k] for r in range(len(robots)) if parts[r][k][0].numel() > 0]
        if not blocks:
            continue
        index = torch.cat([p for p, _ in blocks])
        out.append((index, tuple((p.numel(), j) for p, j in blocks)))
    return out


def physical_targets(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """The true joint and general descriptions of ``td`` (e.g. a rollout's ``"next"`` side) in
    physical units: the stored ones where ``td`` holds them (an env's step), else the normalized
    targets denormalized (a trainer's rollout, which leaves the physical copies out; the two agree
    to float32 rounding, and values within 1e-9 of 0 in log-normalized fields come back as 1e-9)."""
    if keys.TRUE_JOINT_PHYSICAL in td.keys(True, True):
        return td.get(keys.TRUE_JOINT_PHYSICAL), td.get(keys.TRUE_GENERAL_PHYSICAL)
    from activeid.modules.identifier import predictions_to_physical

    return predictions_to_physical(
        td.get(keys.TRUE_JOINT_DESCRIPTION),
        td.get(keys.TRUE_GENERAL_DESCRIPTION),
        td.get(keys.JOINT_MASK),  # padded joints 0, as the env writes them
    )


def rollout_field_errors(
    td: TensorDictBase,
    max_batch: int | None = None,
    prediction_keys: Sequence = (keys.PRED_JOINT, keys.PRED_GENERAL),
) -> dict[str, torch.Tensor]:
    """Per-sample absolute identification error of every description field, in physical units
    (:func:`~activeid.modules.loss.physical_field_errors`), of the predictions (under
    ``prediction_keys``: joint, general) and the targets of ``td`` (a rollout's ``"next"`` side
    after r_id), over chunks of at most ``max_batch`` samples (whole leading-dimension rows;
    ``None``: one chunk). Each chunk's temporaries (predictions and
    targets in physical units, their differences) are each as large as its targets, so a
    whole paper-scale rollout at once would need several times the rollout's memory.

    Returns:
        Field name -> ``td.batch_size`` error.
    """
    from activeid.modules.batching import apply_in_chunks
    from activeid.modules.loss import physical_field_errors

    def errors(part: TensorDictBase) -> TensorDictBase:
        fields = physical_field_errors(
            *(part.get(key) for key in prediction_keys),
            *physical_targets(part),
            part.get(keys.JOINT_MASK),
        )
        return TensorDict(fields, batch_size=part.batch_size)

    return apply_in_chunks(errors, td, max_batch).to_dict()


def _under_next(key: NestedKey) -> NestedKey:
    """``key`` relative to the ``"next"`` entry: ``("next", "a", "b")`` -> ``("a", "b")``."""
    key = unravel_key(key)
    if not (isinstance(key, tuple) and key[0] == "next"):
        raise ValueError(f"{key} is not a key under 'next'.")
    return key[1] if len(key) == 2 else key[1:]


def _empty_rollout(step: TensorDictBase, steps: int) -> TensorDictBase:
    """An uninitialized ``(N, steps)`` tensordict with the entries of one ``(N,)`` step."""
    n = step.batch_size[0]
    return step.apply(lambda v: v.new_empty((n, steps, *v.shape[1:])), batch_size=[n, steps])


def _chain_over_time(
    buffer: TensorDictBase, key: NestedKey, first: TensorDictBase, steps: int
) -> None:
    """Store ``key`` and ``("next", key)`` of an ``(N, steps)`` rollout as two views of one
    ``(N, steps + 1)`` tensor, shifted by one step, its first row ``first``'s ``key``: what
    ``step_mdp`` does to a recurrent state (the ``"next"`` value of step ``t`` becomes the root
    value of step ``t + 1``; reset rows excepted), stored once instead of twice."""
    value = first.get(key)
    chain = value.new_empty((value.shape[0], steps + 1, *value.shape[1:]))
    chain[:, 0] = value
    buffer.set(key, chain[:, :-1])
    buffer.set(unravel_key(("next", key)), chain[:, 1:])


def _flat(td: TensorDictBase) -> dict[str, torch.Tensor]:
    return {k: v.cpu() for k, v in td.flatten_keys("/").items()}


def _unflat(
    d: dict[str, torch.Tensor], batch: Sequence[int], device: torch.device
) -> TensorDictBase:
    return TensorDict(dict(d), batch_size=list(batch)).unflatten_keys("/").to(device)


class ActiveIdTrainer:
    """Active embodiment identification with PPO (see the module docstring).

    Args:
        cfg: The validated recipe configuration (:func:`activeid.config.load_cfg`).
        env: The env (default: built from ``cfg``; under ``torchrun``, this rank's
            ``env.num_envs / world_size`` envs seeded with :func:`~activeid.distributed.rank_seed`).
        actions: ``"policy"`` (active identification) or a passive excitation used by the
            baselines (``"hold"``, ``"random"``, ``"sine"``); passive runs train the identifier
            only.
    """

    rollout_exclude: tuple = (keys.TRUE_JOINT_PHYSICAL, keys.TRUE_GENERAL_PHYSICAL)
    """Step entries :meth:`collect` leaves out of the rollout (root and ``"next"``)."""

    def __init__(
        self, cfg: DictConfig, env: LeggedEnv | None = None, actions: str = "policy"
    ) -> None:
        from activeid.modules import IdentificationLoss, IdentificationReward

        torch.manual_seed(cfg.seed)
        self.cfg = cfg
        self._warned_nonfinite_actions = False
        self.rank, self.world_size = distributed.rank(), distributed.world_size()
        self.device = distributed.device(cfg.device)
        if self.device.type == "cuda":
            torch.set_float32_matmul_precision("high" if cfg.tf32 else "highest")
        if env is None:
            n_local = distributed.local_num_envs(cfg.env.num_envs, len(cfg.robots))
            seed = distributed.rank_seed(cfg.seed)
            env = make_env_from_cfg(cfg, seed=seed, num_envs=n_local, device=self.device)
        self.base_env = env
        self.actor, self.critic, self.identifier = (m.to(self.device) for m in make_networks(cfg))
        # The same weights on every rank; then each rank its own action-noise and minibatch stream
        # (rank 0 keeps the one-process stream).
        distributed.broadcast_module(self.actor, self.critic, self.identifier)
        if self.rank > 0:
            torch.manual_seed(distributed.rank_seed(cfg.seed))
        if cfg.amp:
            autocast_networks(self.actor, self.critic, self.identifier)
        if cfg.compile:
            compile_networks(self.actor, self.critic, self.identifier)
        self.use_env(self.base_env, reset=False)
        self.actions = actions
        # The rollout only carries the identifier's GRU state: r_id recomputes the predictions.
        self.policy = TensorDictSequential(self.identifier.state_update_module(), self.actor)
        self.rollout_policy = self.policy
        if cfg.cudagraph_policy and self.device.type == "cuda":
            from tensordict.nn import CudaGraphModule

            self.rollout_policy = CudaGraphModule(self.policy, warmup=3)
        self.ppo_loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=cfg.loss.clip_epsilon,
            entropy_bonus=cfg.loss.entropy_coef > 0,
            entropy_coeff=cfg.loss.entropy_coef,
            critic_coeff=cfg.loss.critic_coef,
            loss_critic_type="l2",
            # Several processes: the trainer normalizes over all ranks' minibatches instead.
            normalize_advantage=cfg.loss.normalize_advantage and self.world_size == 1,
            # TorchRL takes the variances over the first dimension only, which on an (n, T)
            # minibatch is per time step: the trainer computes it over the minibatch instead.
            log_explained_variance=False,
        )
        self._critic_values: list[torch.Tensor] | None = None  # a list while the PPO loss runs
        # Through a weak reference: a bound method would keep the trainer alive in a cycle.
        owner = weakref.ref(self)

        def keep_critic_value(module: Any, args: Any, output: TensorDictBase) -> None:
            """While the PPO loss runs, keep the critic's value estimate (detached) for the
            explained variance."""
            trainer = owner()
            if trainer is not None and trainer._critic_values is not None:
                trainer._critic_values.append(
                    output.get(trainer.ppo_loss.tensor_keys.value).detach()
                )

        self.ppo_loss.critic_network.register_forward_hook(keep_critic_value)
        # Values come from values() (chunked critic passes), so GAE runs without a network.
        self.gae = GAE(
            gamma=cfg.loss.gamma, lmbda=cfg.loss.lmbda, value_network=None, average_gae=False
        )
        self.id_loss = IdentificationLoss(self.identifier)
        self.reward = IdentificationReward(
            self.identifier,
            temperature=cfg.reward.temperature,
            mode="add",
            max_batch=INFERENCE_BATCH,
        )
        # Each network's gradient is clipped by its own norm, as separate optimizers would: under
        # one global norm the critic's (often 10x the others) shrinks the identifier's and the
        # actor's steps by a factor that changes from minibatch to minibatch.
        self.clip_groups = {"identifier": list(self.identifier.parameters())}
        if actions == "policy":
            self.clip_groups["actor"] = list(self.actor.parameters())
            self.clip_groups["critic"] = list(self.critic.parameters())
        params = [p for group in self.clip_groups.values() for p in group]
        if len({id(p) for p in params}) != len(params):
            raise AssertionError("the identifier, actor and critic must not share parameters")
        self.params = params
        cuda = self.device.type == "cuda"
        # A captured step reads the learning rate from a device tensor, so annealing needs no
        # recapture; Adam must then keep its step counts on the device too (capturable).
        graph_update = bool(cfg.update_cudagraph and cuda)
        lr = torch.tensor(cfg.optim.lr, device=self.device) if graph_update else cfg.optim.lr
        # One fused kernel for the whole Adam step on CUDA (same update as the per-tensor loop).
        self.optimizer = torch.optim.Adam(params, lr=lr, fused=cuda, capturable=graph_update)
        self._graph_step = None
        if graph_update:
            from tensordict.nn import CudaGraphModule

            # The step reads the minibatch split (split_repeated): a graph copies its inputs
            # into static buffers, which would turn the time-repeated views into full copies.
            self._graph_step = CudaGraphModule(
                lambda packed: self._minibatch_losses(join_repeated(packed), self._graph_layout),
                warmup=3,
            )
        #: The joint layout the graph step is (to be) captured with; False until the first step.
        self._graph_layout: JointLayout | None | bool = False
        self._graph_batch: torch.Size | None = None  # the minibatch shape the graph holds
        n, t = cfg.env.num_envs, cfg.collector.rollout_steps
        self.frames_per_iteration = n * t  # over all ranks: env.num_envs is the total
        self.total_iterations = max(1, cfg.collector.total_frames // self.frames_per_iteration)
        self.iteration = 0
        self.frames = 0
        self.carry = self.env.reset()
        # Drawn on the CPU (the env's generator), kept on the device: copied at every step, it
        # would make each step of the sine baseline wait for the GPU.
        self._sine_phase = (
            torch.rand(self.base_env.max_joints, generator=self.base_env.rng) * math.tau
        ).to(self.device)

    # ----------------------------------------------------------------------------- collection
    def _passive_action(self, td: TensorDictBase) -> torch.Tensor:
        n, j = self.base_env.num_envs, self.base_env.max_joints
        if self.actions == "hold":
            return torch.zeros(n, j, device=self.device)
        if self.actions == "random":
            return torch.rand(n, j, generator=self.base_env.rng).to(self.device) * 2 - 1
        if self.actions == "sine":
            t = td.get(keys.STEP_COUNT).float() * CONTROL_DT  # (N, 1) seconds
            phase = chirp_phase(t, self.cfg.eval.sine_frequency_hz, self.cfg.env.episode_length_s)
            return 0.5 * torch.sin(phase + self._sine_phase)
        raise ValueError(
            f"unknown action source {self.actions!r}; choose policy, hold, random or sine"
        )

    def use_env(self, env: LeggedEnv, reset: bool = True) -> None:
        """Collect from ``env`` from now on (e.g. held-out embodiments), wrapped with the
        ``InitTracker`` and the identifier's recurrent-state primer.

        Args:
            env: The env to collect from.
            reset: Reset it and start the rollout from there.
        """
        self.base_env = env
        self.env = LeggedTransformedEnv(
            env, Compose(InitTracker(), self.identifier.make_tensordict_primer())
        )
        if reset:
            self.carry = self.env.reset()

    def _run_rollout_policy(self, td: TensorDictBase) -> TensorDictBase:
        if self.rollout_policy is self.policy:
            return self.policy(td)
        stream = current_cuda_stream(self.device)
        try:
            return self.rollout_policy(td)
        except RuntimeError as err:  # the capture failed: stay eager from now on
            recover_from_failed_capture(self.device, stream)
            warnings.warn(
                f"CUDA-graph capture of the rollout policy failed ({err}); running it eagerly",
                stacklevel=2,
            )
            self.rollout_policy = self.policy
            return self.policy(td)

    @torch.no_grad()
    def collect(
        self, steps: int, progress: Callable[[int], object] | None = None
    ) -> TensorDictBase:
        """Roll the env ``steps`` control steps from the carried state; returns ``(N, T)``.
        ``progress``, if given, is called with 1 after each step (e.g. a tqdm bar's ``update``).

        Steps are written into one preallocated ``(N, T)`` buffer as they come (no second copy
        of the rollout at the end). Entries the env hands out as the same tensor at every step
        (the env's ``constant_keys``: joint mask, nominal descriptions, robot id) are stored
        once, as expanded views; entries whose ``"next"`` value equals the root one (the env's
        ``episode_constant_keys``: targets, ground truth) are stored once per step, the ``"next"``
        side being the same tensors as the root side. The entries of :attr:`rollout_exclude`
        (the targets in physical units, which nothing of the update reads: ~30 % of what a
        frame holds) are not stored; :func:`physical_targets` gives them back from the
        normalized targets. The identifier's GRU state is stored once per step
        (:func:`_chain_over_time`): the root value of step ``t + 1`` is a view of the ``"next"``
        value of step ``t``, so at the first step of an episode it holds the previous episode's
        last state instead of zeros; the identifier zeroes its state wherever ``is_init`` is set,
        so no loss or reward reads it there.
        """
        buffer: TensorDictBase | None = None
        shared: dict = {}
        mirrored = [("next", k) for k in getattr(self.base_env, "episode_constant_keys", ())]
        constant = [
            k if isinstance(k, tuple) else (k,) for k in getattr(self.base_env, "constant_keys", ())
        ]
        skipped = [*mirrored, *self.rollout_exclude, *(("next", k) for k in self.rollout_exclude)]
        td = self.carry
        with set_exploration_type(ExplorationType.RANDOM):
            for t in range(steps):
                if self.actions == "policy":
                    td = self._run_rollout_policy(td)
                else:
                    td = self.policy[0](td)
                    td.set(keys.ACTION, self._passive_action(td))
                td, td_next = self.env.step_and_maybe_reset(td)
                if buffer is None:
                    shared = _constant_entries(td, constant)
                    chained = [k for k in self._recurrent_keys() if k in td.keys(True)]
                    nexts = [unravel_key(("next", k)) for k in chained]
                    buffer = _empty_rollout(td.exclude(*shared, *skipped, *chained, *nexts), steps)
                    for key in chained:
                        _chain_over_time(buffer, key, td, steps)
                    skipped += chained
                for key, value in list(shared.items()):
                    if not _same_tensor(td.get(key), value):  # not shared after all: per step
                        buffer.set(key, _over_time(value, steps).clone())
                        del shared[key]
                buffer[:, t] = td.exclude(*shared, *skipped)
                # TorchRL merges a partial reset into the carried step by copying every entry
                # (torch.where(~reset, step, reset)). Where this step's "next" value was still
                # the env's buffer, both sides of that merge are the buffer, so the copy holds
                # its values: carry the buffer itself instead, and it stays shared.
                for key in constant:
                    if ("next", *key) in shared:
                        td_next.set(key, shared[("next", *key)])
                td = td_next
                if progress is not None:
                    progress(1)
        self.carry = td
        for key, value in shared.items():
            buffer.set(key, _over_time(value, steps))
        for _, key in mirrored:
            root = buffer.get(key, None)
            if root is not None:
                for leaf, value in root.items(include_nested=True, leaves_only=True):
                    leaf = leaf if isinstance(leaf, tuple) else (leaf,)
                    buffer.set(("next", key, *leaf), value)
        return buffer

    # --------------------------------------------------------------------------------- update
    def _lr(self) -> float:
        if not self.cfg.optim.anneal_lr:
            return self.cfg.optim.lr
        return self.cfg.optim.lr * max(0.0, 1.0 - self.iteration / self.total_iterations)

    @torch.no_grad()
    def advantages(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE on a ``(N, T)`` rollout, in place: the critic's values of ``o_t`` and ``o_{t+1}``
        in chunks of at most :data:`INFERENCE_BATCH` samples, then TorchRL's ``GAE``."""
        from activeid.modules.batching import apply_in_chunks

        value_key = self.gae.tensor_keys.value
        for prefix in ((), ("next",)):
            part = batch.get(prefix) if prefix else batch
            out = apply_in_chunks(
                self.critic,
                part.select(*self.critic.in_keys),
                INFERENCE_BATCH,
                out_keys=[value_key],
            )
            batch.set((*prefix, value_key), out.get(value_key))
        return self.gae(batch)

    def update(
        self, batch: TensorDictBase, perms: Sequence[torch.Tensor] | None = None
    ) -> dict[str, float]:
        """PPO + identification epochs over ``batch`` ``(N, T)``; returns this rank's mean loss
        diagnostics. ``perms``: one permutation of the ``N`` env rows per epoch (default: drawn
        with ``torch.randperm``); minibatch ``k`` is chunk ``k`` of it, on every rank."""
        cfg = self.cfg
        self._set_lr(self._lr())
        batch = self.update_batch(batch)
        n = batch.shape[0]
        groups = min(cfg.loss.num_minibatches, n)
        # Summed on the device and read once at the end: a host read per minibatch would stall
        # the GPU queue 160 times per paper-scale iteration.
        sums: dict[str, torch.Tensor] = {}
        count = 0
        for epoch in range(cfg.loss.ppo_epochs):
            if perms is None:
                perm = torch.randperm(n, device=self.device)
            else:
                perm = perms[epoch].to(self.device)
            for idx, layout in self.minibatch_indices(perm, groups):
                losses = self.minibatch_step(select_rows(batch, idx), layout)
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
        values = torch.stack(list(sums.values())).div(count).tolist()
        return dict(zip(sums, values, strict=True))

    def update_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """What :meth:`update` cuts its minibatches from: GAE on the ``(N, T)`` rollout (in
        place; policy actions only), then only the :meth:`update_keys` entries."""
        if self.actions == "policy":
            self.advantages(batch)
        # Only what the losses read goes into the minibatches: the rollout also holds the
        # "next" step, physical targets and ground truth, several times the size.
        return batch.select(*self.update_keys(), strict=False)

    def _set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            if isinstance(group["lr"], torch.Tensor):
                group["lr"].fill_(lr)  # in place: a captured update reads this tensor
            else:
                group["lr"] = lr

    def minibatch_indices(
        self, perm: torch.Tensor, groups: int
    ) -> list[tuple[torch.Tensor, JointLayout | None]]:
        """One epoch's minibatches from the permutation ``perm`` of the env rows: their row index
        and joint layout (:meth:`minibatch_step`). Chunks of ``perm`` (layout None) or, with
        ``loss.robot_groups`` and robots of different joint counts, :func:`robot_minibatches`."""
        robots = self.base_env.robot_rows
        if not self.cfg.loss.robot_groups or len({j for _, j in robots}) < 2:
            return [(idx, None) for idx in perm.chunk(groups)]
        return robot_minibatches(perm, robots, groups)

    def minibatch_step(
        self, sub: TensorDictBase, layout: JointLayout | None = None
    ) -> dict[str, torch.Tensor]:
        """One gradient step on a minibatch of whole env sequences ``(n, T)`` (holding the
        :meth:`update_keys` entries, advantages included); returns its detached 0-d loss
        diagnostics, left on the device.

        ``layout`` (from :meth:`minibatch_indices`): the minibatch's rows are sorted by robot,
        ``(rows, joints)`` per robot, and the networks run each robot's rows on its own joints
        (:func:`activeid.modules.batching.joint_groups`); the losses are those of the padded
        minibatch. With ``update_cudagraph`` the step is a CUDA-graph replay (after three eager
        warm-up steps) of the first layout it met; a step of another shape or layout runs eagerly,
        and a failed capture falls back to eager steps with a warning."""
        if self._graph_step is not None:
            if self._graph_layout is False:
                self._graph_layout, self._graph_batch = layout, sub.batch_size
            # Uneven minibatches (num_envs not a multiple of num_minibatches) run eagerly.
            if layout == self._graph_layout and sub.batch_size == self._graph_batch:
                stream = current_cuda_stream(self.device)
                try:
                    return dict(self._graph_step(split_repeated(sub)).items())
                except (RuntimeError, ValueError) as err:  # the capture failed
                    recover_from_failed_capture(self.device, stream)
                    warnings.warn(
                        f"CUDA-graph capture of the update step failed ({err}); running it eagerly",
                        stacklevel=2,
                    )
                    self._graph_step = None
        return dict(self._minibatch_losses(sub, layout).items())

    def _minibatch_losses(
        self, sub: TensorDictBase, layout: JointLayout | None = None
    ) -> TensorDictBase:
        from activeid.modules.batching import joint_groups

        with joint_groups(layout):
            return self._grouped_minibatch_losses(sub)

    def _grouped_minibatch_losses(self, sub: TensorDictBase) -> TensorDictBase:
        cfg = self.cfg
        losses = self.id_loss(sub)
        total = cfg.loss.identification_coef * losses["loss_identification"]
        if self.actions == "policy":
            # On the (n, T) minibatch as it is: flattening would copy the time-repeated entries
            # (see select_rows) out T times.
            if cfg.loss.normalize_advantage and self.world_size > 1:
                adv = self.ppo_loss.tensor_keys.advantage
                sub = sub.clone(recurse=False)
                sub.set(adv, distributed.standardize(sub.get(adv)))
            self._critic_values = []
            try:
                ppo = self.ppo_loss(sub)
            finally:
                values, self._critic_values = self._critic_values, None
            total = total + sum(v for k, v in ppo.items() if k.startswith("loss_"))
            kept = [k for k in ppo.keys() if k.startswith("loss_") or k in _PPO_DIAGNOSTICS]
            losses.update(ppo.select(*kept))
            if values:
                target = sub.get(self.ppo_loss.tensor_keys.value_target)
                losses["explained_variance"] = _explained_variance(target, values[-1])
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        distributed.all_reduce_grads(self.params)  # mean over ranks (no-op in one process)
        norms = {name: self._clip(group) for name, group in self.clip_groups.items()}
        self.optimizer.step()
        out = {k: v.detach().float().mean() for k, v in losses.items()}
        out["grad_norm"] = torch.linalg.vector_norm(torch.stack(list(norms.values())))
        out.update({f"grad_norm_{name}": norm for name, norm in norms.items()})
        return TensorDict(out, batch_size=[], device=self.device)

    def _clip(self, group: list[torch.nn.Parameter]) -> torch.Tensor:
        """Clip the gradients of one network's parameters to ``optim.max_grad_norm``; returns
        their norm before clipping (float32, on the trainer's device). A network the loss does not
        reach (the critic with ``loss.critic_coef=0``) has no gradients: its norm is a zero made
        on the device, where ``clip_grad_norm_`` would return a CPU tensor (that cannot be stacked
        with CUDA ones, nor copied inside a CUDA-graph capture)."""
        grads = [p for p in group if p.grad is not None]
        if not grads:
            return torch.zeros((), device=self.device)
        norm = torch.nn.utils.clip_grad_norm_(grads, self.cfg.optim.max_grad_norm)
        return norm.detach().float()

    def _recurrent_keys(self) -> list:
        """Root keys of recurrent states whose ``"next"`` value becomes the next step's root
        value (the identifier's GRU state)."""
        return [self.identifier.keys.hidden]

    def update_keys(self) -> list:
        """Rollout keys the PPO and identification losses read once GAE has run."""
        wanted = list(self.id_loss.in_keys)
        if self.actions == "policy":
            tk = self.ppo_loss.tensor_keys
            wanted += [*self.ppo_loss.in_keys, tk.advantage, tk.value_target]
        # "next" entries only serve GAE, which has already run.
        unique = dict.fromkeys(k for k in wanted if not (isinstance(k, tuple) and k[0] == "next"))
        return list(unique)

    def prediction_keys(self) -> list:
        """Keys, under a rollout's ``"next"`` side, of the joint and general estimates r_id
        writes there (its ``pred_*`` keys, whatever they are set to)."""
        k = self.reward.tensor_keys
        return [_under_next(k.pred_joint), _under_next(k.pred_general)]

    @torch.no_grad()
    def robot_errors(self, batch: TensorDictBase) -> dict[str, float]:
        """Mean absolute identification error per robot and field (physical units), from the
        estimates after o_{t+1} over the batch."""
        errors = rollout_field_errors(batch.get("next"), INFERENCE_BATCH, self.prediction_keys())
        rid = batch.get(keys.ROBOT_ID).flatten()
        names = self.base_env.robot_names
        # Per-robot sums on the device and one host read (not one per robot and field).
        table = torch.stack(
            [
                torch.ones_like(rid, dtype=torch.float64),
                *(e.flatten().double() for e in errors.values()),
            ],
            -1,
        )
        sums = table.new_zeros(len(names), table.shape[-1]).index_add_(0, rid, table).tolist()
        out = {}
        for name, (count, *totals) in zip(names, sums, strict=True):
            if count:
                for field, total in zip(errors, totals, strict=True):
                    out[f"{name}/error_{field}"] = total / count
        return out

    def iteration_step(self) -> dict[str, float]:
        """One iteration: collect, r_id, GAE, update. Returns the metrics to log."""
        t0 = time.perf_counter()
        self.base_env.refresh_pools()
        batch = self.collect(self.cfg.collector.rollout_steps)
        if self.device.type == "cuda":
            # The rollout makes no host synchronization of its own: without this one,
            # collect_steps_per_s would time how fast the host queues the work, not the GPU.
            torch.cuda.synchronize(self.device)
        t_collect = time.perf_counter() - t0
        self.reward(batch)
        errors = self.robot_errors(batch)
        # The estimates r_id left in the rollout serve only those errors: free them for the update.
        batch.get("next").exclude(*self.prediction_keys(), inplace=True)
        lr = self._lr()  # the rate this update steps with (update() sets it)
        metrics = self.update(batch)
        t_end = time.perf_counter()
        self.iteration += 1
        self.frames += self.frames_per_iteration
        nxt = batch.get("next")
        metrics.update(
            {
                "reward_id": float(nxt.get(keys.ID_REWARD).mean()),
                "reward": float(nxt.get(keys.REWARD).mean()),
                "done_fraction": float(nxt.get(keys.DONE).float().mean()),
                "terminated_fraction": float(nxt.get(keys.TERMINATED).float().mean()),
                "nan_resets": float(nxt.get(keys.NAN_RESETS).sum()),
                "overflow_resets": float(nxt.get(keys.OVERFLOW_RESETS).sum()),
                # The env zeroes non-finite actions (the run goes on): a diverged policy shows.
                "nonfinite_actions": float((~torch.isfinite(batch.get(keys.ACTION))).sum()),
                "lr": lr,
                # The whole iteration: collection, r_id and the errors, update.
                "steps_per_s": self.frames_per_iteration / max(t_end - t0, 1e-9),
                "collect_steps_per_s": self.frames_per_iteration / max(t_collect, 1e-9),
                "frames": float(self.frames),
            }
        )
        metrics.update(errors)
        if metrics["nonfinite_actions"] and not self._warned_nonfinite_actions:
            self._warned_nonfinite_actions = True
            warnings.warn(
                f"iteration {self.iteration}: the policy gave {metrics['nonfinite_actions']:.0f} "
                "non-finite action entries, which the env replaced by 0: its parameters or inputs "
                "may have diverged (metric nonfinite_actions; this warning is shown once)",
                stacklevel=2,
            )
        if self.device.type == "cuda":  # to plot: memory must stay flat over a long run
            metrics["gpu_memory_gib"] = torch.cuda.memory_allocated(self.device) / 2**30
            metrics["gpu_peak_memory_gib"] = torch.cuda.max_memory_allocated(self.device) / 2**30
        return distributed.reduce_metrics(metrics)  # mean over ranks, counts summed

    def nonfinite_networks(self) -> list[str]:
        """The networks (of ``actor``, ``critic``, ``identifier``) with a NaN or infinite
        parameter: a diverged update, which no later one undoes. One norm reduction each."""
        nets = {"actor": self.actor, "critic": self.critic, "identifier": self.identifier}
        return [
            name
            for name, net in nets.items()
            if not torch.isfinite(get_total_norm([p.detach() for p in net.parameters()]))
        ]

    # ---------------------------------------------------------------------------- checkpoints
    def state_dict(self, env_state: bool = True) -> dict[str, Any]:
        """Everything a resumed run needs to continue exactly (plain tensors and values).

        With ``env_state=False`` the per-rank part is left out (``"ranks": []``): a small,
        portable checkpoint whose resume starts fresh envs. Not collective then.

        The networks, optimizer, iteration and frames are the same on every rank; the per-rank
        part (env state, rollout carry, RNG states) is a list by rank under ``"ranks"``, beside
        ``"world_size"``. Under ``torchrun`` this is collective (every rank must call it) and only
        rank 0's return value holds ``"ranks"`` (``None`` elsewhere): rank 0 writes the file.
        """
        return {
            "config": OmegaConf.to_container(self.cfg, resolve=True),
            "actions": self.actions,
            "iteration": self.iteration,
            "frames": self.frames,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "identifier": self.identifier.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "world_size": self.world_size,
            "ranks": distributed.gather_to_main(self._rank_state()) if env_state else [],
        }

    def _rank_state(self) -> dict[str, Any]:
        cuda = self.device.type == "cuda"
        return {
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": [torch.cuda.get_rng_state(self.device)] if cuda else [],
            "env": self.base_env.get_state(),
            "carry": _flat(self.carry),
        }

    def load_state_dict(self, state: dict[str, Any], networks_only: bool = False) -> None:
        """Restore :meth:`state_dict` (``networks_only``: weights only, for evaluation).

        On every rank: networks, optimizer, iteration and frames. The rank's env state, carry and
        RNG states only when the checkpoint was written by as many processes as now run, on the
        same kind of device and with the same backend (:func:`restores_rank_state`); otherwise
        the envs start fresh (seeded from ``seed + iteration`` and the rank), with a warning, and
        the run goes on from the restored networks.
        """
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.identifier.load_state_dict(state["identifier"])
        if networks_only:
            return
        own_groups = [dict(g) for g in self.optimizer.param_groups]
        self.optimizer.load_state_dict(state["optimizer"])
        # The learning rate and the implementation flags keep this run's form whatever the
        # checkpoint's (load_state_dict takes the saved groups' flags): the lr tensor that a
        # captured update reads, or a float; capturable (a graphed update needs it) and fused.
        for group, own in zip(self.optimizer.param_groups, own_groups, strict=True):
            value = float(group["lr"])
            group["lr"] = own["lr"].fill_(value) if isinstance(own["lr"], torch.Tensor) else value
            for flag in _OPTIMIZER_FLAGS:
                if flag in own:
                    group[flag] = own[flag]
            on_device = group.get("capturable") or group.get("fused")
            for param in group["params"]:
                step = self.optimizer.state.get(param, {}).get("step")
                if isinstance(step, torch.Tensor):  # where Adam keeps it for these flags
                    device = param.device if on_device else "cpu"
                    self.optimizer.state[param]["step"] = step.to(device, torch.float32)
        self.iteration, self.frames = int(state["iteration"]), int(state["frames"])
        # Checkpoints from before multi-process training hold one rank's part at the top level.
        legacy = ("torch_rng", "cuda_rng", "env", "carry")
        ranks = state["ranks"] if "ranks" in state else [{k: state[k] for k in legacy}]
        if not restores_rank_state(state, self.world_size, self.device, self.cfg.backend):
            if not ranks and distributed.is_main():
                print("portable checkpoint (no env state): envs and RNG streams start fresh")
            elif distributed.is_main():
                saved = state.get("config", {})
                warnings.warn(
                    f"checkpoint written by {int(state.get('world_size', 1))} process(es) on "
                    f"{saved.get('device', '?')} ({saved.get('backend', '?')}), resumed on "
                    f"{self.world_size} on {self.device} ({self.cfg.backend}): networks, "
                    "optimizer, iteration and frames restored; envs, rollout carry and RNG "
                    "streams start fresh",
                    stacklevel=2,
                )
            seed = distributed.rank_seed(self.cfg.seed + self.iteration)
            torch.manual_seed(seed)
            self.env.set_seed(seed)
            self.carry = self.env.reset()
            return
        mine = ranks[self.rank]
        torch.set_rng_state(mine["torch_rng"])
        if mine["cuda_rng"] and self.device.type == "cuda":
            # One state per device; a legacy one-process checkpoint stored every visible device's.
            cuda_rng = mine["cuda_rng"]
            one = cuda_rng[0] if len(cuda_rng) == 1 else cuda_rng[self.device.index or 0]
            torch.cuda.set_rng_state(one, self.device)
        self.base_env.set_state(mine["env"])
        carry = _unflat(mine["carry"], self.carry.batch_size, self.device)
        # The env's constant entries are carried as its own buffers (as in an uninterrupted run,
        # see collect), not as the checkpoint's copies of them: the rollouts then store them the
        # same way, and the update computes the same floats.
        for key in getattr(self.base_env, "constant_keys", ()):
            if key in self.carry.keys(include_nested=True):
                carry.set(key, self.carry.get(key))
        self.carry = carry
