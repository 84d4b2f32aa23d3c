"""`LeggedEnv`: the TorchRL env of active embodiment identification, over any physics backend.

One env holds one or several robots (``robots=("go2", "anymal_c", "g1", "t1")``), its envs split
among them in contiguous blocks, because URMA trains one set of weights across morphologies.
Joint-wise tensors are zero-padded to the largest joint count ``J`` and come with a joint mask;
each robot has its own simulator (:mod:`activeid.backends`) holding its block of envs.

Every episode starts with a freshly sampled embodiment: a reset (TorchRL's ``"_reset"`` mask)
re-samples only the reset rows, writes their model fields, computes their ground truth (Pinocchio)
and descriptions, and places the robot at its nominal pose just above the floor. Episodes last
``episode_length_s`` (truncation) unless the robot falls (termination: trunk below a fraction of
its standing height, or tilted past a limit) or its simulation goes bad: a non-finite or exploding
state, or an overflow of the simulator's buffers, terminates only that env, is counted under
``("info", ...)`` and never leaks a NaN into an observation.

The env's reward is an optional alive bonus (0 by default): the identification reward is computed
outside the env (:mod:`activeid.modules`). Keys and shapes: :mod:`activeid.keys`.
"""

from __future__ import annotations

import contextlib
import functools
import math
import numbers
import os
import random
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from activeid import keys
from activeid.actuation import joint_targets, torque_speed_limits
from activeid.descriptions import (
    GENERAL_DESCRIPTION_DIM,
    GENERAL_NORMALIZER,
    JOINT_DESCRIPTION_DIM,
    JOINT_NORMALIZER,
    StartHeight,
    describe,
)
from activeid.envs.graph import current_cuda_stream, recover_from_failed_capture
from activeid.envs.observations import general_state, joint_state, trunk_height_and_up
from activeid.ground_truth import GroundTruth
from activeid.pool import EmbodimentPool, embodiment_targets, entry_model_fields
from activeid.randomization import EmbodimentSampler, RandomizationCfg
from activeid.robots import RobotSpec, get_robot
from activeid.robots.builder import CONTROL_DT, SUBSTEPS
from activeid.robots.model import RobotModel, load_robot_model
from activeid.tensors import foreach_clone, masked_write, where_rows


def robot_split(num_envs: int, num_robots: int) -> list[int]:
    """Envs per robot when :class:`LeggedEnv` splits ``num_envs`` among ``num_robots`` robots: as
    equal as possible, the first robots taking one more (rows in that order)."""
    return [num_envs // num_robots + (k < num_envs % num_robots) for k in range(num_robots)]


@dataclass
class EnvOptions:
    """The env's scalar options (the recipe's ``env`` section is this dataclass).

    Attributes:
        num_envs: Total number of envs N, split among the robots.
        episode_length_s: Episode length before truncation (s); 20 s = 1000 control steps.
        alive_reward: Reward per step while not terminated (0: the env gives no reward).
        init_joint_noise: Uniform noise (rad) added to the nominal joint positions at reset (clipped
            to the joint range); the trunk then starts just above the floor at that pose. At 0
            (the default) an episode starts at its embodiment's nominal pose, so its first joint
            observations (``q - q_nom`` of the nominal robot) read the nominal-position offsets
            exactly; noise hides them there. On CUDA with a pool, a positive value adds the start
            pose's forward kinematics (a few small kernels per joint) to every pool reset.
        max_joint_velocity: A state with any |qvel| above this (rad/s, m/s) counts as exploded.
        pool_size: Embodiments pre-sampled per robot (:class:`~activeid.pool.EmbodimentPool`);
            resets then draw from the pool on the device, with no host work or synchronization.
            0: sample every reset's embodiment afresh (exact, CPU-bound; the default).
        pool_refresh: Pool entries replaced by fresh samples per :meth:`LeggedEnv.refresh_pools`
            call (the trainer calls it once per iteration).
        graph_resets: On CUDA with a pool, replay each robot's pool reset (gather the drawn
            entries, write the env targets and model fields of the reset rows, build their
            nominal state) as one CUDA graph (``tensordict.nn.CudaGraphModule``) instead of some
            400 kernel launches; the entry indices and joint noise are drawn outside the graph,
            from the same generator, so the results are those of the eager reset. Ignored on CPU.
        auto_reset: Reset the done envs inside the step (TorchRL's native auto-reset): then
            ``step_and_maybe_reset`` reads no done flag on the host, so on CUDA the host queues the
            next steps while the GPU runs this one. As without it, the step's ``"next"`` holds the
            terminal observation (the env puts it back where TorchRL's native auto-reset leaves
            NaN, also the floating-point entries of transforms) and the next root the reset one,
            with ``is_init`` set (through ``step_and_maybe_reset`` and ``rollout``: a bare
            ``step`` has already reset, and its ``"next"`` holds the reset observation in done
            rows). The data equal those of TorchRL's resets but, on CUDA, for the
            device generator's draws: pool resets then draw at every step, not only at steps
            where an env is done. Pays on CUDA with a pool; on the CPU it only adds copies.
            Transforms that rewrite observations (``ObservationNorm``, ``CatTensors``, ...):
            wrap the env in :class:`~activeid.envs.LeggedTransformedEnv`, which transforms the
            terminal observation too; in a plain ``TransformedEnv`` the done rows of the entries
            they rewrite hold the env's untransformed terminal observation.
        deterministic_physics: MuJoCo-Warp: ask for run-to-run bitwise repeatable stepping
            (mujoco_warp's ``opt.deterministic``, every ``DeterminismType`` bit; slower). On CUDA
            the contact order and floating-point atomics vary between runs, so trajectories
            drift apart after a few steps. mujoco_warp 4.0.0 implements the atomics part only
            (its contact sort and canonical constraint-row order are stubs), and each joint's
            friction is a constraint row, so the env's robots do not repeat bit for bit even in
            the air; only motion without constraint rows can. CPU MuJoCo is deterministic either
            way.
        graph_step: Replay the whole step (actions to torque limits and targets, physics,
            observations, terminations, the auto-reset from the pool) as one CUDA graph
            (:class:`~activeid.envs.graph.GraphedCall`), so that the host launches one graph
            per step instead of some 200 kernels and the TensorDict work around them. Needs
            ``auto_reset`` and a pool; the pool draws (entries, joint noise) are made outside the
            graph, from the same generator, at every step. With several robots the step is two
            graphs, before and after the physics, and the robots' simulators run between them
            on their own streams, overlapping (:meth:`LeggedEnv._make_step_graph`). On the CPU
            the same step functions run eagerly (what the CPU tests check). A capture that fails
            warns and steps eagerly.
        compile_step: Compile the step's tensor work between simulator calls with
            ``torch.compile`` (:class:`~activeid.envs.compiled.CompiledOrEager`): the action to
            targets and torque limits, the state gather, observations and terminations, each
            robot's pool reset writes and the reset rows' observation. Inductor fuses their
            ~150 small kernels per step into a few; with ``graph_step`` the fused kernels are what
            the graph replays. The first step compiles (tens of seconds); a function that cannot
            be compiled warns and runs eagerly.
        compile_backend: The ``torch.compile`` backend of ``compile_step`` (``"inductor"``;
            ``"aot_eager"`` traces without generating kernels: a quick check on the CPU).
    """

    num_envs: int = 4
    episode_length_s: float = 20.0
    alive_reward: float = 0.0
    init_joint_noise: float = 0.0
    max_joint_velocity: float = 1000.0
    pool_size: int = 0
    pool_refresh: int = 0
    graph_resets: bool = False
    auto_reset: bool = False
    deterministic_physics: bool = False
    graph_step: bool = False
    compile_step: bool = False
    compile_backend: str = "inductor"

    def check(self) -> None:
        """Raise ``TypeError`` for an option of the wrong type and ``ValueError`` naming the
        first option outside its range (``env.<name>``)."""
        kinds = {"float": numbers.Real, "int": numbers.Integral, "bool": bool, "str": str}
        for f in fields(EnvOptions):
            value, kind = getattr(self, f.name), kinds.get(str(f.type))
            wrong_bool = isinstance(value, bool) and kind is not bool
            if kind is not None and (not isinstance(value, kind) or wrong_bool):
                raise TypeError(f"env.{f.name}={value!r} must be of type {f.type}")
        bounds = {
            "num_envs": (self.num_envs >= 1, ">= 1"),
            "episode_length_s": (self.episode_length_s >= CONTROL_DT, f">= {CONTROL_DT} s"),
            "init_joint_noise": (self.init_joint_noise >= 0, ">= 0"),
            "max_joint_velocity": (self.max_joint_velocity > 0, "> 0"),
            "pool_size": (self.pool_size >= 0, ">= 0 (0: no pool)"),
            "pool_refresh": (self.pool_refresh >= 0, ">= 0"),
        }
        for name, (ok, bound) in bounds.items():
            if not ok:  # also false for NaN
                raise ValueError(f"env.{name}={getattr(self, name)} must be {bound}")


@dataclass
class EnvCfg(EnvOptions):
    """Configuration of :class:`LeggedEnv`: the :class:`EnvOptions` plus the robots and the
    randomization (top-level sections of the recipe's configuration).

    Attributes:
        robots: Registered robot names, MJCF paths or :class:`~activeid.robots.RobotSpec` objects
            (:func:`~activeid.robots.get_robot` with the options an MJCF file needs), or one
            of them alone.
        randomization: Embodiment randomization ranges.
    """

    robots: str | os.PathLike | RobotSpec | Sequence[str | os.PathLike | RobotSpec] = ("go2",)
    randomization: RandomizationCfg = field(default_factory=RandomizationCfg)


@dataclass(eq=False)
class _RobotBlock:
    """One robot of the env: its rows, model, sampler, ground truth and backend."""

    model: RobotModel
    sampler: EmbodimentSampler
    truth: GroundTruth
    backend: object
    rows: slice
    pool: EmbodimentPool | None = None
    #: With ``init_joint_noise``: the height of a start pose away from the nominal one.
    start_height: StartHeight | None = None
    #: The robot's hinge ``qpos`` addresses on the backend's device (built once: a host ->
    #: device copy inside the step would wait for the GPU queue).
    qpos_index: torch.Tensor = field(init=False)
    #: Columns of ``[qpos, qvel, actuator_force, 0]`` that form the env's state row
    #: ``[root (7), root velocity (6), q, qd, tau (J_max each)]``; padded joints read the zero.
    state_index: torch.Tensor = field(init=False)
    #: The zero column those padded joints read (the backend's dtype and device).
    zero_column: torch.Tensor = field(init=False)

    def __post_init__(self) -> None:
        device = self.backend.device
        self.qpos_index = torch.as_tensor(self.model.qpos_adr, dtype=torch.long, device=device)

    def set_state_index(self, max_joints: int) -> None:
        """Build :attr:`state_index` for the env's ``max_joints``."""
        sim = self.backend
        nq, nv, nu = sim.nq, sim.nv, sim.nu
        pad = [nq + nv + nu] * (max_joints - self.model.num_joints)
        columns = [
            *range(7),
            *range(nq, nq + 6),
            *self.model.qpos_adr,
            *pad,
            *(nq + a for a in self.model.dof_adr),
            *pad,
            *range(nq + nv, nq + nv + nu),
            *pad,
        ]
        self.state_index = torch.tensor(columns, dtype=torch.long, device=sim.device)
        self.zero_column = sim.qpos.new_zeros(sim.num_envs, 1)


class LeggedEnv(EnvBase):
    """Active embodiment identification env (see the module docstring).

    Args:
        cfg: The env configuration.
        backend: ``"mujoco"`` (CPU MuJoCo) or ``"warp"`` (MuJoCo-Warp).
        device: Torch device of the env and its backend (``"cuda"`` for warp on GPU).
        seed: Seed of the env's generator (embodiments and initial states); None draws a fresh
            one from the operating system (a run that cannot be repeated).
        backend_options: Extra keyword arguments for the backend constructor.
    """

    batch_locked = True
    #: Entries whose tensor is the same env buffer at every step and is never modified in place
    #: (consumers may store them once per rollout instead of once per step), and the attribute
    #: names of those buffers.
    _CONSTANT_BUFFERS: dict = {
        keys.JOINT_MASK: "joint_mask",
        keys.NOMINAL_JOINT_DESCRIPTION: "nominal_joint_desc",
        keys.NOMINAL_GENERAL_DESCRIPTION: "nominal_general_desc",
        keys.ROBOT_ID: "robot_id",
    }
    constant_keys: tuple = tuple(_CONSTANT_BUFFERS)
    #: Entries whose ``"next"`` value equals the root value of the same step: they change only at
    #: resets, which act after the step's ``"next"`` is built (the embodiment's targets and ground
    #: truth). A rollout may store them once for both sides.
    episode_constant_keys: tuple = (keys.TARGET, keys.GROUND_TRUTH)

    def __init__(
        self,
        cfg: EnvCfg | None = None,
        backend: str = "mujoco",
        device: str | torch.device = "cpu",
        seed: int | None = 0,
        backend_options: dict | None = None,
    ) -> None:
        from activeid.backends import get_backend

        cfg = cfg or EnvCfg()
        try:
            torch_device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(
                f"device={device!r} is not a torch device: use 'cpu' or 'cuda'"
            ) from err
        if seed is not None and not isinstance(seed, numbers.Integral):
            raise TypeError(f"seed={seed!r} must be an int (or None: a fresh seed)")
        if torch_device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(
                f"device={device!r} was asked for but CUDA is not available (torch "
                f"{torch.__version__}); use device='cpu' (backend='warp' also runs on warp's "
                "CPU device)"
            )
        cfg.check()
        # One name, path or spec alone is one robot (list("go2") would be three).
        single = isinstance(cfg.robots, (str, os.PathLike, RobotSpec))
        robots = [cfg.robots] if single else list(cfg.robots)
        robots = [os.fspath(r) if isinstance(r, os.PathLike) else r for r in robots]
        if not robots:
            raise ValueError("env.robots must name at least one robot")
        if cfg.num_envs < len(robots):
            raise ValueError(
                f"env.num_envs={cfg.num_envs} is smaller than the number of robots ({len(robots)})"
            )
        if cfg.graph_step and not (cfg.auto_reset and cfg.pool_size > 0):
            raise ValueError(
                "env.graph_step=true needs env.auto_reset=true and env.pool_size > 0 (a graphed "
                "step resets its done envs itself, from the device pool); got "
                f"auto_reset={cfg.auto_reset}, pool_size={cfg.pool_size}"
            )
        super().__init__(device=torch_device, batch_size=torch.Size([cfg.num_envs]))
        self.cfg = cfg
        self.num_envs = cfg.num_envs
        self.backend_name = backend
        backend_cls = get_backend(backend)
        counts = robot_split(cfg.num_envs, len(robots))
        self.blocks: list[_RobotBlock] = []
        start = 0
        for name, count in zip(robots, counts, strict=True):
            model = load_robot_model(name if isinstance(name, RobotSpec) else get_robot(name))
            sim = backend_cls(
                model.mjmodel,
                count,
                device=self.device,
                **{"deterministic": cfg.deterministic_physics, **(backend_options or {})},
            )
            self.blocks.append(
                _RobotBlock(
                    model,
                    EmbodimentSampler(model, cfg.randomization),
                    GroundTruth(model),
                    sim,
                    slice(start, start + count),
                    start_height=(
                        StartHeight(model, self.device) if cfg.init_joint_noise > 0 else None
                    ),
                )
            )
            start += count
        self.max_joints = max(b.model.num_joints for b in self.blocks)
        for b in self.blocks:
            b.set_state_index(self.max_joints)
        self._side_streams: list[torch.cuda.Stream] | None = None
        #: Per robot block: the device part of its pool reset (a CUDA graph with graph_resets).
        self._pool_writers: dict[int, Callable[..., tuple[torch.Tensor, torch.Tensor]]] = {}
        #: Pool resets of the reset rows only (:meth:`_reset_pool_rows_on_cpu`) instead of the
        #: full-batch masked path that CUDA graphs need (and compile_step compiles, so that the
        #: CPU tests cover what CUDA runs); the same values either way.
        self._row_pool_resets = self.device.type == "cpu" and not cfg.compile_step
        #: With graph_step: the step function, replayed as a CUDA graph on CUDA (built at the
        #: first step).
        self._step_graph: Callable[..., tuple[TensorDictBase, TensorDictBase]] | None = None
        #: The GraphedCalls that step is made of (none on the CPU).
        self._step_graph_parts: list = []
        #: With compile_step: the compiled step functions, by name (made at first use).
        self._compiled_fns: dict[str, Callable] = {}
        self.max_episode_steps = round(cfg.episode_length_s / CONTROL_DT)
        self.robot_names = tuple(b.model.name for b in self.blocks)
        #: Per robot, its env rows and joint count (what :func:`activeid.training.robot_minibatches`
        #: stratifies by).
        self.robot_rows = tuple((b.rows, b.model.num_joints) for b in self.blocks)
        self._init_buffers()
        self._make_specs()
        self._set_seed(seed)
        #: The last step's observation entries before :meth:`_auto_reset` (put back into its
        #: ``"next"`` by :meth:`_post_step_mdp_hooks`).
        self._terminal: TensorDictBase | None = None
        #: That step's ``"next"``, until :meth:`_reset_on_native_autoreset` has completed it.
        self._pending_next: TensorDictBase | None = None
        self._pending_terminal: TensorDictBase | None = None
        #: The step's own tensors of the terminal's entries (:meth:`_post_step_mdp_hooks`).
        self._step_out: dict[NestedKey, torch.Tensor] | None = None
        self._constant_key_set = frozenset(map(unravel_key, self.constant_keys))
        #: The env's own output entries (the rest of a step's "next" belongs to transforms).
        self._own_keys = frozenset(
            (*self.observation_spec.keys(True, True), *self.reward_keys, *self.done_keys)
        )
        if cfg.auto_reset:
            # The flag TorchRL (and TransformedEnv, which copies it) reads for native auto-reset.
            self._torchrl_native_autoreset = True

    # ----------------------------------------------------------------------------------- setup
    def _init_buffers(self) -> None:
        n, j, dev = self.num_envs, self.max_joints, self.device
        f32 = torch.float32
        self.robot_id = torch.zeros(n, dtype=torch.int64, device=dev)
        self.joint_mask = torch.zeros(n, j, dtype=torch.bool, device=dev)
        self.nominal_joint_desc = torch.zeros(n, j, JOINT_DESCRIPTION_DIM, dtype=f32, device=dev)
        self.nominal_general_desc = torch.zeros(n, GENERAL_DESCRIPTION_DIM, dtype=f32, device=dev)
        for k, b in enumerate(self.blocks):
            nom = b.sampler.nominal(1)
            d = describe(b.model, nom, b.truth.compute(nom))
            jr = b.model.num_joints
            self.robot_id[b.rows] = k
            self.joint_mask[b.rows, :jr] = True
            self.nominal_joint_desc[b.rows, :jr] = JOINT_NORMALIZER.normalize(d.joint[0]).to(
                dev, f32
            )
            self.nominal_general_desc[b.rows] = GENERAL_NORMALIZER.normalize(d.general[0]).to(
                dev, f32
            )
        self.true_joint_phys = torch.zeros(n, j, JOINT_DESCRIPTION_DIM, dtype=f32, device=dev)
        self.true_general_phys = torch.zeros(n, GENERAL_DESCRIPTION_DIM, dtype=f32, device=dev)
        self.true_joint_norm = torch.zeros_like(self.true_joint_phys)
        self.true_general_norm = torch.zeros_like(self.true_general_phys)
        self.gt_total_mass = torch.zeros(n, 1, dtype=f32, device=dev)
        self.gt_com = torch.zeros(n, 3, dtype=f32, device=dev)
        self.gt_inertia = torch.zeros(n, 3, 3, dtype=f32, device=dev)
        # Per-env actuation parameters of the current embodiment (padded joints: harmless values).
        self.q_nominal = torch.zeros(n, j, dtype=f32, device=dev)
        self.action_scale = torch.ones(n, dtype=f32, device=dev)
        self.max_torque = torch.ones(n, j, dtype=f32, device=dev)
        self.max_velocity = torch.ones(n, j, dtype=f32, device=dev)
        # The nominal robot's joint positions and torque limits: the observation's references
        # (the sampled ones above drive the actuation; they are identification targets).
        self.nominal_q_nominal = torch.zeros(n, j, dtype=f32, device=dev)
        self.nominal_max_torque = torch.ones(n, j, dtype=f32, device=dev)
        self.spawn_height = torch.ones(n, dtype=f32, device=dev)
        self.prev_action = torch.zeros(n, j, dtype=f32, device=dev)
        self._last_qd = torch.zeros(n, j, dtype=f32, device=dev)
        self.step_count = torch.zeros(n, 1, dtype=torch.int64, device=dev)
        for b in self.blocks:
            jr = b.model.num_joints
            self.nominal_q_nominal[b.rows, :jr] = b.model.nominal["home"].to(dev, f32)
            self.nominal_max_torque[b.rows, :jr] = b.model.nominal["max_torque"].to(dev, f32)
        # Per-env fall thresholds of each env's robot.
        self.min_height_fraction = torch.zeros(n, dtype=f32, device=dev)
        self.min_up_z = torch.zeros(n, dtype=f32, device=dev)
        for b in self.blocks:
            self.min_height_fraction[b.rows] = b.model.spec.min_height_fraction
            self.min_up_z[b.rows] = math.cos(b.model.spec.max_tilt)

    def _make_specs(self) -> None:
        n, j, dev = self.num_envs, self.max_joints, self.device
        dj, dg = JOINT_DESCRIPTION_DIM, GENERAL_DESCRIPTION_DIM
        u = lambda *shape: Unbounded(shape=(n, *shape), dtype=torch.float32, device=dev)  # noqa: E731

        def clipped(*shape: int) -> Bounded:  # the observation terms are clipped to +-10
            return Bounded(-10.0, 10.0, shape=(n, *shape), dtype=torch.float32, device=dev)

        self.observation_spec = Composite(
            {
                keys.OBS: Composite(
                    {
                        "joint_state": clipped(j, keys.JOINT_STATE_DIM),
                        "general_state": clipped(keys.GENERAL_STATE_DIM),
                        "joint_mask": Binary(n=j, shape=(n, j), dtype=torch.bool, device=dev),
                        "joint_description": u(j, dj),
                        "general_description": u(dg),
                    },
                    shape=(n,),
                ),
                keys.TARGET: Composite(
                    {
                        "joint": u(j, dj),
                        "general": u(dg),
                        "joint_physical": u(j, dj),
                        "general_physical": u(dg),
                    },
                    shape=(n,),
                ),
                keys.GROUND_TRUTH: Composite(
                    {"total_mass": u(1), "com": u(3), "inertia": u(3, 3)}, shape=(n,)
                ),
                keys.INFO: Composite(
                    {
                        "nan_resets": Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
                        "overflow_resets": Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
                    },
                    shape=(n,),
                ),
                keys.ROBOT_ID: Categorical(
                    n=len(self.blocks), shape=(n,), dtype=torch.int64, device=dev
                ),
                keys.STEP_COUNT: Bounded(
                    0, self.max_episode_steps, shape=(n, 1), dtype=torch.int64, device=dev
                ),
            },
            shape=(n,),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, j), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        self.full_done_spec = Composite(
            {
                keys.DONE: Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
                keys.TERMINATED: Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
                keys.TRUNCATED: Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            },
            shape=(n,),
        )

    def _set_seed(self, seed: int | None) -> None:
        """Seed the env's generators (host and device) and, with a pool, draw new pools from
        them; ``None`` seeds them from the operating system's entropy."""
        seed = int(seed) if seed is not None else random.SystemRandom().getrandbits(63)
        self.rng = torch.Generator().manual_seed(seed)
        self.device_rng = torch.Generator(device=self.device).manual_seed(seed)
        if self.cfg.pool_size > 0:
            # New pools are new tensors, which a captured pool reset or step would not read.
            self._pool_writers.clear()
            self._step_graph = None
            for b in self.blocks:
                b.pool = EmbodimentPool(
                    b.model,
                    b.sampler,
                    b.truth,
                    self.cfg.pool_size,
                    self.rng,
                    self.device,
                    b.backend.dtype,
                    b.backend.derived_fields,
                    start_geometry=b.start_height is not None,
                )

    def refresh_pools(self, count: int | None = None) -> None:
        """Replace ``count`` (default ``cfg.pool_refresh``) entries of every robot's pool with fresh
        samples. A no-op without pools. Call it between rollouts."""
        count = self.cfg.pool_refresh if count is None else count
        for b in self.blocks:
            if b.pool is not None:
                b.pool.refresh(count, self.rng)

    # ----------------------------------------------------------------------------------- reset
    #: Entry of :func:`activeid.pool.embodiment_targets` -> env buffer (joint-wise buffers are
    #: padded: the robot's joints are the first ``J_r`` columns).
    _TARGET_BUFFERS: tuple[tuple[str, str, bool], ...] = (
        ("joint_phys", "true_joint_phys", True),
        ("general_phys", "true_general_phys", False),
        ("joint_norm", "true_joint_norm", True),
        ("general_norm", "true_general_norm", False),
        ("total_mass", "gt_total_mass", False),
        ("com", "gt_com", False),
        ("inertia", "gt_inertia", False),
        ("q_nominal", "q_nominal", True),
        ("action_scale", "action_scale", False),
        ("max_torque", "max_torque", True),
        ("max_velocity", "max_velocity", True),
        ("spawn_height", "spawn_height", False),
    )

    def _store_targets(
        self,
        block: _RobotBlock,
        e: dict[str, torch.Tensor],
        local: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Write embodiment targets into the env buffers of ``block``: rows ``local`` (``e`` holds
        those rows), or the rows where ``mask`` is set (``e`` is full-block; ``torch.where``)."""
        rows, jr = block.rows, block.model.num_joints
        for key, name, joint_wise in self._TARGET_BUFFERS:
            buf = getattr(self, name)
            value = e[key].to(self.device, buf.dtype)
            if local is not None:
                index = local.to(self.device) + rows.start
                buf[(index, slice(0, jr)) if joint_wise else index] = value
            else:
                view = buf[rows, :jr] if joint_wise else buf[rows]
                m = mask.view(-1, *([1] * (value.dim() - 1)))
                masked_write(view, m, value)

    def _joint_noise(self, q_joint: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Uniform [0, 1) draws for :meth:`_nominal_state`'s joint noise (shape of ``q_joint``);
        an empty tensor when ``init_joint_noise`` is 0 (nothing is drawn)."""
        if self.cfg.init_joint_noise <= 0:
            return q_joint.new_empty(0)
        return torch.rand(
            q_joint.shape, generator=generator, dtype=q_joint.dtype, device=q_joint.device
        )

    def _nominal_state(
        self,
        block: _RobotBlock,
        ids: torch.Tensor | None,
        e: dict[str, torch.Tensor],
        noise: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Full-batch ``qpos``, ``qvel`` of ``block``'s simulator with rows ``ids`` (None: every
        row) at the nominal pose of the embodiments ``e`` (:func:`embodiment_targets` or a pool
        gather, one row per reset row): joints at their nominal positions plus ``noise`` scaled
        by ``init_joint_noise``, clipped to the joint range, and the trunk 5 mm above the floor
        at that pose (:class:`~activeid.descriptions.StartHeight`; at the nominal pose's height
        from a pool loaded without collision geometry); the other rows are zeros."""
        sim = block.backend
        q_joint, spawn_height = e["q_nominal"], e["spawn_height"]
        if noise.numel():
            jnt_range = e["jnt_range"]
            start = torch.minimum(
                torch.maximum(
                    q_joint + (2 * noise - 1) * self.cfg.init_joint_noise, jnt_range[..., 0]
                ),
                jnt_range[..., 1],
            )
            if block.start_height is not None and (block.pool is None or block.pool.start_geometry):
                spawn_height = block.start_height(e, start - q_joint)
            q_joint = start
        qpos = torch.zeros(sim.num_envs, sim.nq, dtype=sim.dtype, device=sim.device)
        height = (spawn_height + 0.005).to(sim.device, sim.dtype)
        q_joint = q_joint.to(sim.device, sim.dtype)
        if ids is None:  # slices and one index_copy_: fewer kernels than index assignments
            qpos[:, 2] = height
            qpos[:, 3] = 1.0
            qpos.index_copy_(1, block.qpos_index, q_joint)
        else:
            ids = ids.to(sim.device)
            qpos[ids, 2] = height
            qpos[ids, 3] = 1.0
            qpos[ids[:, None], block.qpos_index] = q_joint
        qvel = torch.zeros(sim.num_envs, sim.nv, dtype=sim.dtype, device=sim.device)
        return qpos, qvel

    def _resample(self, block: _RobotBlock, local: torch.Tensor) -> None:
        """Draw new embodiments for the block's ``local`` rows and place them at the nominal
        pose."""
        if local.numel() == 0:
            return
        sample = block.sampler.sample(local.numel(), self.rng)
        e = embodiment_targets(
            block.model, sample, block.truth, start_geometry=block.start_height is not None
        )
        sim = block.backend
        sim.write_fields(
            sample.model_fields(block.model), env_ids=local.to(sim.device), recompute=True
        )
        self._start_rows(block, local, e, self._joint_noise(e["q_nominal"], self.rng))

    def _start_rows(
        self,
        block: _RobotBlock,
        local: torch.Tensor,
        e: dict[str, torch.Tensor],
        noise: torch.Tensor,
    ) -> None:
        """Give ``block``'s ``local`` rows (``(k,)`` int64) the targets of their new embodiments
        ``e`` (``k`` rows, model fields already written) and reset their simulation at the
        nominal pose with joint noise ``noise`` (:meth:`_joint_noise`, ``k`` rows)."""
        self._store_targets(block, e, local=local)
        sim = block.backend
        qpos, qvel = self._nominal_state(block, local, e, noise)
        mask = torch.zeros(sim.num_envs, dtype=torch.bool, device=sim.device)
        mask[local.to(sim.device)] = True
        sim.reset(mask, qpos, qvel)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).to(self.device)
        else:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._reset_rows(mask)
        bad = torch.zeros(self.num_envs, 1, dtype=torch.int64, device=self.device)
        return self._observe(bad, bad.clone())

    def _pool_draw(self, block: _RobotBlock) -> tuple[torch.Tensor, torch.Tensor]:
        """A pool reset's random draws for every row of ``block``: entry indices ``(n_r,)`` and
        joint noise (:meth:`_joint_noise`), from the device generator."""
        pool, n_r = block.pool, block.rows.stop - block.rows.start
        index = torch.randint(pool.size, (n_r,), generator=self.device_rng, device=self.device)
        jr = block.model.num_joints
        noise = self._joint_noise(pool.entries["q_nominal"].new_empty(n_r, jr), self.device_rng)
        return index, noise

    def _reset_from_pool(
        self,
        block: _RobotBlock,
        mask: torch.Tensor,
        draw: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        """Give the masked rows of ``block`` (``mask``: ``(n_r,)`` bool) pool embodiments and put
        them at their nominal pose: full-batch gathers and ``torch.where``, no host sync (one
        CUDA-graph replay with ``graph_resets``); on the CPU, :meth:`_reset_pool_rows_on_cpu`
        instead. ``draw``: :meth:`_pool_draw`'s values, made beforehand by a caller that is
        itself being captured (``graph_step``); None: drawn here."""
        index, noise = draw if draw is not None else self._pool_draw(block)
        if self._row_pool_resets:
            self._reset_pool_rows_on_cpu(block, mask.nonzero().flatten(), index, noise)
            return
        plain = self._pool_rows_writer(block)
        # Inside the step's own capture (draws given), the reset gets no graph of its own.
        write = plain if draw is not None else self._pool_writers.get(id(block))
        if write is None:
            write = plain
            if self.cfg.graph_resets and self.device.type == "cuda":
                from tensordict.nn import CudaGraphModule

                write = CudaGraphModule(write, warmup=2)
            self._pool_writers[id(block)] = write
        stream = current_cuda_stream(self.device)
        try:
            qpos, qvel = write(mask, index, noise)
        except RuntimeError as err:
            if write is plain or isinstance(write, functools.partial):
                raise  # the reset itself failed, not a graph of it: nothing to fall back to
            recover_from_failed_capture(self.device, stream)
            warnings.warn(
                f"CUDA-graph capture of the pool reset failed ({err}); resetting eagerly",
                stacklevel=2,
            )
            write = self._pool_writers[id(block)] = plain
            qpos, qvel = write(mask, index, noise)
        block.backend.reset(mask.to(block.backend.device), qpos, qvel)

    def _reset_pool_rows_on_cpu(
        self, block: _RobotBlock, local: torch.Tensor, index: torch.Tensor, noise: torch.Tensor
    ) -> None:
        """:meth:`_reset_from_pool` on the CPU, where reading the mask costs nothing: only the
        ``local`` rows (``(k,)`` int64) are gathered, stored and written, with their share of the
        full-block draws ``index``, ``noise``, so the values equal the full-batch path's (a
        5-row reset of 256 t1 envs: 3.7 -> 1.8 ms; the full-batch gathers and masked writes
        touch every row)."""
        if local.numel() == 0:
            return
        e = block.pool.gather(index[local])
        sim = block.backend
        sim.write_fields(entry_model_fields(e), env_ids=local.to(sim.device), recompute=False)
        self._start_rows(block, local, e, noise[local] if noise.numel() else noise)

    def _pool_rows_writer(self, block: _RobotBlock) -> Callable[..., tuple[torch.Tensor, ...]]:
        """:meth:`_write_pool_rows` of ``block``. With ``compile_step`` it is compiled whole where
        the backend's masked writes are traceable (device tensors only), otherwise only its
        tensor part (:meth:`_pool_rows_tensors`)."""
        name = f"pool_rows_{self.blocks.index(block)}"
        if block.backend.traceable_writes:
            return self._maybe_compiled(name, functools.partial(self._write_pool_rows, block))
        tensors = self._maybe_compiled(name, functools.partial(self._pool_rows_tensors, block))
        return functools.partial(self._write_pool_rows, block, pool_tensors=tensors)

    def _write_pool_rows(
        self,
        block: _RobotBlock,
        mask: torch.Tensor,
        index: torch.Tensor,
        noise: torch.Tensor,
        pool_tensors: Callable | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The device part of a pool reset: pool entries ``index`` (one per row of ``block``)
        become the env targets and model fields of the ``mask`` rows; returns their nominal
        ``qpos``, ``qvel`` (full batch). ``pool_tensors``: :meth:`_pool_rows_tensors` of
        ``block`` (e.g. compiled; None: called as it is)."""
        pool_tensors = pool_tensors or functools.partial(self._pool_rows_tensors, block)
        fields, qpos, qvel = pool_tensors(mask, index, noise)
        block.backend.write_fields(fields, mask=mask.to(block.backend.device), recompute=False)
        return qpos, qvel

    def _pool_rows_tensors(
        self, block: _RobotBlock, mask: torch.Tensor, index: torch.Tensor, noise: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        """:meth:`_write_pool_rows` but for the model fields: writes the env targets of the
        ``mask`` rows and returns the gathered model fields (full block) and nominal state."""
        e = block.pool.gather(index)
        self._store_targets(block, e, mask=mask)
        fields = entry_model_fields(e)
        qpos, qvel = self._nominal_state(block, None, e, noise)
        return fields, qpos, qvel

    def _reset_rows(
        self, mask: torch.Tensor, draws: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None
    ) -> None:
        """Reset the ``mask`` rows; ``draws``: per robot, the :meth:`_pool_draw` to use."""
        for k, b in enumerate(self.blocks):
            if b.pool is not None:
                self._reset_from_pool(b, mask[b.rows], None if draws is None else draws[k])
            else:
                self._resample(b, mask[b.rows].nonzero().flatten().cpu())
        self.prev_action.masked_fill_(mask[:, None], 0.0)
        self.step_count.masked_fill_(mask[:, None], 0)

    # ------------------------------------------------------------------------ state snapshots
    #: Per-env buffers that evolve: every embodiment target, plus the step state.
    _STATE_BUFFERS = (
        *(name for _, name, _ in _TARGET_BUFFERS),
        "prev_action",
        "step_count",
        "_last_qd",
    )

    def get_state(self) -> dict:
        """A snapshot of everything that evolves: per-env buffers, the generator, every backend's
        simulation state and model fields. With :meth:`set_state` it lets a run resume exactly."""
        return {
            "buffers": {name: getattr(self, name).clone().cpu() for name in self._STATE_BUFFERS},
            "rng": self.rng.get_state(),
            "device_rng": self.device_rng.get_state(),
            "backends": [b.backend.get_state() for b in self.blocks],
            "pools": [b.pool.state_dict() if b.pool is not None else {} for b in self.blocks],
        }

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` snapshot (same robots and number of envs)."""
        for name, value in state["buffers"].items():
            getattr(self, name).copy_(value.to(self.device))
        self.rng.set_state(state["rng"])
        self.device_rng.set_state(state["device_rng"])
        for b, s, p in zip(self.blocks, state["backends"], state["pools"], strict=True):
            b.backend.set_state(s)
            if b.pool is not None:
                b.pool.load_state_dict(p)

    # ------------------------------------------------------------------------------------ step
    def _gather_state(self) -> torch.Tensor:
        """Padded state rows over all robots, ``(N, 13 + 3 J)`` float32 on the env device:
        ``[root (7), root velocity (6), joint positions, velocities, torques (J each)]``, two
        kernels per robot (:meth:`_split_state` names the parts)."""
        full = torch.empty(self.num_envs, 13 + 3 * self.max_joints, device=self.device)
        for b in self.blocks:
            sim = b.backend
            src = torch.cat([sim.qpos, sim.qvel, sim.actuator_force, b.zero_column], -1)
            rows = src.index_select(1, b.state_index)
            full[b.rows] = rows.to(self.device, torch.float32)
        return full

    def _split_state(
        self, full: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Views of :meth:`_gather_state`'s rows: root ``(N, 7)``, root velocity ``(N, 6)``,
        joint positions, velocities and torques ``(N, J)``."""
        j = self.max_joints
        return tuple(full.split([7, 6, j, j, j], dim=-1))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION, None)
        if action is None:
            raise KeyError(
                f"the step's input has no {keys.ACTION!r} entry ((N, J) actions in [-1, 1]); "
                f"it holds {sorted(map(str, tensordict.keys()))}"
            )
        if action.shape != (self.num_envs, self.max_joints):
            raise ValueError(
                f"the step's {keys.ACTION!r} has shape {tuple(action.shape)}; expected "
                f"({self.num_envs}, {self.max_joints}): (envs, joints padded to the largest "
                "robot's count), in [-1, 1]"
            )
        action = action.to(self.device, torch.float32)
        if not self.cfg.graph_step:
            out, self._terminal = self._advance(action)
        else:
            if self._step_graph is None:
                self._step_graph = self._make_step_graph()
            draws = [t for b in self.blocks for t in self._pool_draw(b)]
            out, self._terminal = self._step_graph(action, *draws)
            out.update(self._constant_buffers())
        if self._terminal is not None:  # to tell the entries a transform replaces
            self._step_out = {k: out.get(k) for k in self._terminal.keys(True, True)}
        return out

    def _make_step_graph(self) -> Callable[..., tuple[TensorDictBase, TensorDictBase]]:
        """The step ``graph_step`` runs, ``(action, *draws) -> (out, terminal)`` (``draws``: every
        robot's :meth:`_pool_draw`, in order; outputs without the constant entries).

        One robot: :meth:`_graphable_step` as one CUDA graph. Several robots: the step split
        around the physics, the work before it (:meth:`_actuate`) and after it
        (:meth:`_graphable_outcome`) each one graph, and the robots' simulators between them on
        their own CUDA streams (:meth:`step_physics`: each robot's physics is a graph of its own),
        so that they overlap; captured inside one graph, side streams invalidated the capture
        (H100, ninth session), and the robots then ran one after the other. On the CPU the same
        functions run eagerly. The graphs are kept in :attr:`_step_graph_parts`."""
        cuda = self.device.type == "cuda"
        self._step_graph_parts = []

        def graphed(fn: Callable, name: str) -> Callable:
            if not cuda:
                return fn
            from activeid.envs.graph import GraphedCall

            call = GraphedCall(fn, name=name)
            self._step_graph_parts.append(call)
            return call

        if len(self.blocks) == 1:
            return graphed(self._graphable_step, "the env step")
        before = graphed(self._maybe_compiled("actuate", self._actuate), "the env step's actuation")
        after = graphed(self._graphable_outcome, "the env step's outcome")

        def split_step(action: torch.Tensor, *draws: torch.Tensor) -> tuple:
            target, limits = before(action)
            self.step_physics(target, limits)
            return after(*draws)

        return split_step

    def _graphable_step(
        self, action: torch.Tensor, *draws: torch.Tensor
    ) -> tuple[TensorDictBase, TensorDictBase]:
        """:meth:`_advance` with every robot's pool draws given (``index, noise`` per robot, in
        order), its outputs without the constant entries (env buffers, which a graph's cloned
        outputs would not be): the one-robot step ``graph_step`` replays."""
        self._drive(action)
        return self._graphable_outcome(*draws)

    def _graphable_outcome(self, *draws: torch.Tensor) -> tuple[TensorDictBase, TensorDictBase]:
        """:meth:`_outcome` with the pool draws given as in :meth:`_graphable_step`, its outputs
        without the constant entries."""
        pairs = list(zip(draws[0::2], draws[1::2], strict=True))
        out, terminal = self._outcome(pairs)
        return out.exclude(*self.constant_keys), terminal.exclude(*self.constant_keys)

    def _advance(
        self,
        action: torch.Tensor,
        draws: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> tuple[TensorDictBase, TensorDictBase | None]:
        """The step's work on the device: physics, observation, terminations and (``auto_reset``)
        the resets of the done envs, with ``draws`` (per robot, see :meth:`_reset_rows`) or
        drawing itself. Env buffers are only updated in place (what a CUDA-graph replay needs).
        Returns the step's output and :meth:`_auto_reset`'s terminal observation."""
        self._drive(action)
        return self._outcome(draws)

    def _drive(self, action: torch.Tensor) -> None:
        """The step up to and including the physics: :meth:`_actuate`, then every robot's
        simulator (:meth:`step_physics`)."""
        self.step_physics(*self._maybe_compiled("actuate", self._actuate)(action))

    def _outcome(
        self, draws: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None
    ) -> tuple[TensorDictBase, TensorDictBase | None]:
        """The step's work after the physics: observation, terminations and (``auto_reset``) the
        resets of the done envs (``draws`` as in :meth:`_advance`)."""
        js, gs, nan_resets, overflow_resets, terminated, truncated, reward = self._maybe_compiled(
            "step_terms", self._step_terms
        )()
        out = self._observe(nan_resets, overflow_resets, (js, gs))
        done = terminated | truncated
        out.set(keys.REWARD, reward)
        out.set(keys.TERMINATED, terminated)
        out.set(keys.TRUNCATED, truncated)
        out.set(keys.DONE, done)
        terminal = None
        if self.cfg.auto_reset:
            terminal = self._auto_reset(out, done.squeeze(-1), draws)
        return out, terminal

    def _actuate(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The step's tensor work before the physics: clean the actions (non-finite -> 0, clipped
        to [-1, 1], padded joints 0) and keep them as :attr:`prev_action`, count the step, and
        return the PD targets ``(N, J)`` and torque-speed limits ``(N, J, 2)``."""
        action = torch.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0).clamp(-1.0, 1.0)
        action = torch.where(self.joint_mask, action, torch.zeros_like(action))
        target = joint_targets(action, self.q_nominal, self.action_scale)
        # Joint velocities at the start of the step: the ones the last observation was built from.
        limits = torque_speed_limits(self._last_qd, self.max_torque, self.max_velocity)
        self.prev_action.copy_(action)
        self.step_count += 1
        return target, limits

    def _step_terms(self) -> tuple[torch.Tensor, ...]:
        """The step's tensor work after the physics: the observation terms (:meth:`_fresh_terms`
        without the gather twice), the NaN/explosion and overflow flags ``(N, 1)`` int64, and
        ``terminated``, ``truncated`` ``(N, 1)`` bool and the reward ``(N, 1)``."""
        overflow = torch.cat([b.backend.overflow.to(self.device) for b in self.blocks])
        full = self._gather_state()
        root, root_vel, q, qd, tau = self._split_state(full)
        state = full[:, : -self.max_joints]  # all but the torques
        exploded = ~torch.isfinite(state).all(-1) | (
            root_vel.abs().amax(-1) > self.cfg.max_joint_velocity
        )
        exploded = exploded | (qd.abs().amax(-1) > self.cfg.max_joint_velocity)
        exploded = exploded & ~overflow
        height, up_z = trunk_height_and_up(root)
        fell = (height < self.min_height_fraction * self.spawn_height) | (up_z < self.min_up_z)
        terminated = (fell | exploded | overflow)[:, None]
        truncated = (self.step_count >= self.max_episode_steps) & ~terminated
        js, gs = self._observation_terms(full)
        reward = self.cfg.alive_reward * (~terminated).float()
        return (
            js,
            gs,
            exploded[:, None].long(),
            overflow[:, None].long(),
            terminated,
            truncated,
            reward,
        )

    def _maybe_compiled(self, name: str, fn: Callable) -> Callable:
        """``fn``, or with ``compile_step`` its :class:`~activeid.envs.compiled.CompiledOrEager`
        (made once per ``name``)."""
        if not self.cfg.compile_step:
            return fn
        wrapped = self._compiled_fns.get(name)
        if wrapped is None:
            from activeid.envs.compiled import CompiledOrEager

            wrapped = CompiledOrEager(fn, backend=self.cfg.compile_backend, name=name)
            self._compiled_fns[name] = wrapped
        return wrapped

    def _constant_buffers(self) -> dict:
        """The :attr:`constant_keys` entries and the env buffers they hold."""
        return {key: getattr(self, name) for key, name in self._CONSTANT_BUFFERS.items()}

    def _auto_reset(
        self,
        out: TensorDictBase,
        done: torch.Tensor,
        draws: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> TensorDictBase | None:
        """Reset the ``done`` rows now (``auto_reset``; pool ``draws`` as in :meth:`_reset_rows`)
        and write their reset observation into ``out`` (in place). Returns ``out``'s terminal
        observation entries (for :meth:`_post_step_mdp_hooks`), or None when nothing was reset.
        Full-batch ``torch.where``: no host read with a pool (on the CPU, where reading the flags
        costs nothing, a step without a done env and without given draws skips it)."""
        if draws is None and self.device.type == "cpu" and not done.any():
            return None
        # A new structure over the same tensors: out's nested entries are replaced below.
        terminal = out.select(*self.observation_spec.keys()).clone(recurse=False)
        self._reset_rows(done, draws)
        obs, info = out.get(keys.OBS), out.get(keys.INFO)
        js, gs, nan_resets, overflow_resets = self._maybe_compiled(
            "reset_terms", self._reset_terms
        )(
            done,
            obs.get("joint_state"),
            obs.get("general_state"),
            info.get("nan_resets"),
            info.get("overflow_resets"),
        )
        out.set((keys.OBS, "joint_state"), js)
        out.set((keys.OBS, "general_state"), gs)
        out.set((keys.INFO, "nan_resets"), nan_resets)
        out.set((keys.INFO, "overflow_resets"), overflow_resets)
        # Copies of env buffers (targets, ground truth, step count) hold the new values in the
        # reset rows only, so they are taken as they are.
        out.update(self._buffer_copies())
        return terminal

    def _reset_terms(
        self,
        done: torch.Tensor,
        joint_state: torch.Tensor,
        general_state: torch.Tensor,
        nan_resets: torch.Tensor,
        overflow_resets: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """After an auto-reset: the step's observation terms and reset counts with the ``done``
        rows replaced by those of the reset state (counts 0)."""
        js, gs = self._fresh_terms()
        rows = done[:, None]
        return (
            torch.where(rows[..., None], js, joint_state),
            torch.where(rows, gs, general_state),
            nan_resets.masked_fill(rows, 0),
            overflow_resets.masked_fill(rows, 0),
        )

    def _native_autoreset_set_invalid_next_observation(
        self, tensordict: TensorDictBase
    ) -> dict[NestedKey, torch.Tensor]:
        """With ``auto_reset``, stepped directly (not inside a ``TransformedEnv``): fill and copy
        nothing. TorchRL NaN-fills the done rows of every ``"next"`` observation and keeps copies
        of the step's values for the next root; here the step's values already hold the reset
        observation in done rows (the next root's), and :meth:`_post_step_mdp_hooks` puts the
        terminal observation back into ``"next"``, so the fill and the copies (two to three
        kernels per observation entry and step) would only be undone."""
        return {}

    def _post_step_mdp_hooks(
        self, tensordict: TensorDictBase, tensordict_: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase]:
        """With ``auto_reset``: put the step's terminal observation back into its ``"next"``,
        where the done rows hold the reset observation (stepped directly) or TorchRL's NaN-fill
        (inside a ``TransformedEnv``).

        An entry a transform has rewritten (e.g. normalized in place) gets the terminal in its
        done rows only, untransformed: :class:`~activeid.envs.LeggedTransformedEnv` then runs
        the transforms on it (:meth:`LeggedTransformedEnv._reset_on_native_autoreset`)."""
        if self.cfg.auto_reset:
            # A rollout that stops at the first done step never completes its "next".
            self._pending_next = self._pending_terminal = None
            nxt = tensordict.get("next")
            terminal, self._terminal = self._terminal, None
            if terminal is not None:
                done = nxt.get(keys.DONE)
                for key, value in terminal.items(True, True):
                    if key in self._constant_key_set:  # the buffers, set below
                        continue
                    current = nxt.get(key, None)
                    if current is not self._step_out.get(key):
                        if current is None or current.shape != value.shape:
                            continue  # removed or reshaped by a transform: not the env's any more
                        value = where_rows(done, value, current)
                    nxt.set(key, value)
                self._pending_next, self._pending_terminal = nxt, terminal
            self._step_out = None
            nxt.update(self._constant_buffers())  # a TransformedEnv's fill made copies
        return tensordict, tensordict_

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """With ``auto_reset``, once TorchRL has built the next root: the floating-point entries
        of transforms (e.g. a recurrent state, an episode return) go back into the step's
        ``"next"`` too, from the copies TorchRL kept in the root before NaN-filling them (integer
        and boolean ones stay zero in done rows: ``is_init`` is false there, as it should be); the
        root's constant entries become the env buffers again (TorchRL hands out clones), so that
        consumers may keep storing them once."""
        nxt, self._pending_next, self._pending_terminal = self._pending_next, None, None
        if nxt is not None:
            for key in nxt.keys(True, True):
                if key in self._own_keys:
                    continue
                value = tensordict_reset.get(key, None)
                if value is not None and value.is_floating_point():
                    # A copy: the transforms' own reset hooks run on the root next.
                    nxt.set(key, value.clone())
        for key, buffer in self._constant_buffers().items():
            tensordict_reset.set(key, buffer)
        return tensordict_reset

    def step_physics(self, target: torch.Tensor, limits: torch.Tensor | None = None) -> None:
        """Advance every robot's simulator by one control step (``SUBSTEPS`` physics steps).

        On CUDA with several robots, each robot's (small, latency-bound) simulator runs on its own
        CUDA stream, so the robots' graphs overlap instead of queueing one after the other: the
        side streams wait for the work queued so far on the current stream, and the current
        stream waits for all of them before returning (tensors of the current stream are only
        freed after that, so no ``record_stream`` is needed).

        Args:
            target: ``(N, J_max)`` joint position targets (padded columns are ignored).
            limits: ``(N, J_max)`` actuator torque limits to write first, or None to keep them.
        """
        streams = self._side_streams_for_step()
        try:
            for b, stream in zip(self.blocks, streams, strict=True):
                with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
                    sim, jr = b.backend, b.model.num_joints
                    if limits is not None:
                        sim.write_fields(
                            {"actuator_forcerange": limits[b.rows, :jr].to(sim.device, sim.dtype)},
                            recompute=False,
                        )
                    sim.step(target[b.rows, :jr].to(sim.device, sim.dtype), SUBSTEPS)
        finally:
            if streams[0] is not None:
                main = torch.cuda.current_stream(self.device)
                for stream in streams:
                    main.wait_stream(stream)

    def _side_streams_for_step(self) -> list[torch.cuda.Stream | None]:
        """One CUDA stream per robot, each made to wait for the current stream (CUDA with several
        robots); otherwise ``None`` per robot (run on the current stream).

        While the current stream is capturing a CUDA graph, the robots run one after the other
        on it: with side streams, the capture of a two-robot step was invalidated (H100, torch
        2.11, warp 1.19, ninth session). ``graph_step`` therefore leaves the physics of several
        robots out of its graphs."""
        if (
            self.device.type != "cuda"
            or len(self.blocks) == 1
            or torch.cuda.is_current_stream_capturing()
        ):
            return [None] * len(self.blocks)
        if self._side_streams is None:
            self._side_streams = [torch.cuda.Stream(self.device) for _ in self.blocks]
        main = torch.cuda.current_stream(self.device)
        for stream in self._side_streams:
            stream.wait_stream(main)
        return list(self._side_streams)

    def _observation_terms(self, full_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint ``(N, J, 4)`` and general ``(N, 6)`` observation terms of :meth:`_gather_state`'s
        rows (padded joints 0, non-finite values 0, clipped to +-10); keeps the joint velocities
        for the next step's torque limits."""
        root, root_vel, q, qd, tau = self._split_state(full_state)
        torch.nan_to_num(qd, nan=0.0, posinf=0.0, neginf=0.0, out=self._last_qd)
        js = joint_state(
            q, qd, tau, self.nominal_q_nominal, self.prev_action, self.nominal_max_torque
        )
        gs = general_state(root, root_vel)
        js = torch.where(self.joint_mask[..., None], js, torch.zeros_like(js))
        js = torch.nan_to_num(js, nan=0.0, posinf=0.0, neginf=0.0).clamp(-10.0, 10.0)
        gs = torch.nan_to_num(gs, nan=0.0, posinf=0.0, neginf=0.0).clamp(-10.0, 10.0)
        return js, gs

    def _fresh_terms(self) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_observation_terms` of the simulators' current state."""
        return self._observation_terms(self._gather_state())

    #: Env buffers that :meth:`_buffer_copies` copies, and where they go in an observation.
    _COPIED_BUFFERS: tuple[tuple[NestedKey, str], ...] = (
        ((keys.TARGET, "joint"), "true_joint_norm"),
        ((keys.TARGET, "general"), "true_general_norm"),
        ((keys.TARGET, "joint_physical"), "true_joint_phys"),
        ((keys.TARGET, "general_physical"), "true_general_phys"),
        ((keys.GROUND_TRUTH, "total_mass"), "gt_total_mass"),
        ((keys.GROUND_TRUTH, "com"), "gt_com"),
        ((keys.GROUND_TRUTH, "inertia"), "gt_inertia"),
        (keys.STEP_COUNT, "step_count"),
    )

    def _buffer_copies(self) -> TensorDict:
        """Copies of the env buffers an observation carries (targets, ground truth, step count),
        made by one multi-tensor copy (a kernel per dtype on CUDA)."""
        copies = foreach_clone([getattr(self, name) for _, name in self._COPIED_BUFFERS])
        out = TensorDict({}, batch_size=[self.num_envs], device=self.device)
        for (key, _), value in zip(self._COPIED_BUFFERS, copies, strict=True):
            out.set(key, value)
        return out

    def _observe(
        self,
        nan_resets: torch.Tensor,
        overflow_resets: torch.Tensor,
        terms: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> TensorDictBase:
        """The observation entries: ``terms`` (joint and general observation terms; None: those
        of the current state), the reset counts, copies of the env buffers and the constant
        buffers."""
        if terms is None:
            terms = self._maybe_compiled("fresh_terms", self._fresh_terms)()
        js, gs = terms
        out = self._buffer_copies()
        out.set(keys.OBS, {"joint_state": js, "general_state": gs})
        out.set(keys.INFO, {"nan_resets": nan_resets, "overflow_resets": overflow_resets})
        # Never modified in place, so shared rather than copied every step.
        out.update(self._constant_buffers())
        return out
