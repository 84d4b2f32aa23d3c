"""Typed configuration of the training recipe, loaded through OmegaConf structured configs.

``load_cfg(yaml_path, argv)`` merges, in order: the dataclass schema (:class:`ExperimentCfg`), the
recipe YAML, an optional per-backend overlay (``<yaml stem>.<backend>.yaml`` beside it, e.g. the
paper-scale settings for ``backend=warp``) and the command-line dotlist
(``backend=warp robots=[go2,g1] env.num_envs=4096 loss.clip_epsilon=0.1``). Unknown keys, wrong
types and bad values raise :class:`ConfigError` with a one-line message.
"""

from __future__ import annotations

import difflib
import importlib.util
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from activeid.envs.legged_env import EnvOptions
from activeid.randomization import RandomizationCfg

BACKENDS = ("mujoco", "warp")
RECURRENT_BACKENDS = ("pad", "triton", "scan", "auto")


class ConfigError(ValueError):
    """A configuration is invalid (unknown key, wrong type, bad value)."""


@dataclass
class EnvSectionCfg(EnvOptions):
    """``env``: the environment's options (:class:`activeid.envs.legged_env.EnvOptions`)."""

    num_envs: int = 8
    """The TOTAL number of envs over all processes. Under ``torchrun --nproc_per_node=P`` each
    process runs ``num_envs / P`` of them (it must divide, and leave every process at least one env
    per robot), so an iteration collects ``num_envs x collector.rollout_steps`` frames and
    ``collector.total_frames`` means the same at any process count (:mod:`activeid.distributed`)."""


@dataclass
class PolicyCfg:
    """``policy``: URMA policy and critic sizes."""

    num_slots: int = 64
    joint_latent_dim: int = 4
    core_hidden: list[int] = field(default_factory=lambda: [256, 128])
    decoder_hidden: int = 64
    init_std: float = 1.0
    critic_privileged: bool = False


@dataclass
class IdentifierCfg:
    """``identifier``: GRU identification network sizes."""

    num_slots: int = 64
    joint_latent_dim: int = 4
    encoder_hidden: int = 256
    """Width of the embedding between the joint encoder and the GRU (the GRU's input;
    ``IdentificationNet(embed_dim=...)``). The encoder's attention MLP is ``num_slots`` wide, as
    in URMA."""
    gru_hidden: int = 256
    decoder_hidden: int = 128
    recurrent_backend: str = "pad"
    """TorchRL ``GRUModule`` backend for the update's sequence replay: ``pad`` (cuDNN over
    segments split at resets; waits for the GPU once per minibatch to size them), ``triton``
    (CUDA only: one kernel that resets in place, no host wait), ``scan`` or ``auto``."""


@dataclass
class RewardCfg:
    """``reward``: identification reward r_id = (exp(-L_joint/tau) + exp(-L_general/tau)) / 2."""

    temperature: float = 0.1


@dataclass
class LossCfg:
    """``loss``: PPO and identification loss settings (authors' PPO defaults)."""

    gamma: float = 0.99
    lmbda: float = 0.9
    clip_epsilon: float = 0.1
    entropy_coef: float = 0.0
    critic_coef: float = 1.0
    identification_coef: float = 1.0
    ppo_epochs: int = 10
    num_minibatches: int = 4
    """Optimizer steps per epoch (4 suits the schema's 8 envs; the authors' 16 comes with the
    warp overlay's 4096). Each step's minibatch is ``1/num_minibatches`` of the envs; with
    several processes every process takes that share of its own envs and the gradients are averaged,
    so one step sees the union (``num_envs / num_minibatches`` envs in all) at any process count.
    At most ``env.num_envs``; under ``torchrun`` capped at the envs per process."""
    normalize_advantage: bool = True
    """Standardize the advantage per minibatch (with several processes: with the mean and std over
    the union of the processes' minibatches)."""
    robot_groups: bool = False
    """Stratify each minibatch by robot (every robot contributes ``1/num_minibatches`` of its envs)
    and run the networks over each robot's rows on its own joints instead of all rows padded to
    the largest robot's: the same losses and gradients (up to float rounding) for less per-joint
    work (four robots of 12, 12, 29 and 23 joints: 76 joint slots for 116). The minibatches then
    are stratified draws instead of uniform ones. No effect with one robot."""


@dataclass
class CollectorCfg:
    """``collector``: rollout length and budget."""

    rollout_steps: int = 32
    total_frames: int = 200_000
    run_iterations: int = 0
    """Stop after this many iterations in this invocation (0: run to ``total_frames``); splits a
    run into resumable chunks (e.g. one per 10-minute device call)."""


@dataclass
class OptimCfg:
    """``optim``: Adam with a linearly annealed learning rate and gradient clipping."""

    lr: float = 4e-4
    anneal_lr: bool = True
    max_grad_norm: float = 5.0
    """Largest gradient norm of each network (identifier, actor, critic: clipped one by one)."""


@dataclass
class LoggerCfg:
    """``logger``: TorchRL logger (``csv``, ``tensorboard`` or empty for none) and run folder."""

    backend: str = "csv"
    log_dir: str = "runs"
    exp_name: str = "ppo_active_id"
    progress_bar: bool = True


@dataclass
class CheckpointCfg:
    """``checkpoint``: every ``every`` iterations and on SIGINT/SIGTERM (atomic writes).

    ``checkpoint.pt`` holds everything (networks, optimizer, counters, RNG, env and rollout
    state) and resumes bit for bit. With ``portable``, a ``weights.pt`` beside it holds only the
    networks, optimizer and counters: small enough to move a run between machines (e.g. GPU
    calls); resuming from it starts fresh envs.
    """

    every: int = 10
    portable: bool = False


@dataclass
class EvalCfg:
    """``eval``: held-out evaluation (``recipes/evaluate.py``)."""

    num_embodiments: int = 8
    seed: int = 10_000
    baseline_iterations: int = 20
    sine_frequency_hz: float = 1.0


@dataclass
class MjcfRobotCfg:
    """``mjcf.<name>``: what a user's MJCF robot (``robots=[path/to/<name>.xml]``) cannot say
    itself (:func:`activeid.robots.get_robot`'s arguments)."""

    trunk: str = ""
    """The free-floating root body ('': the body of the file's only free joint)."""
    foot_geoms: list[str] = field(default_factory=list)
    """Names of the foot collision geoms (optional: marked as feet for terms of one's own; the
    env's terms do not read them)."""
    kp: float = 40.0
    kd: float = 1.0
    action_scale: float = 0.5
    max_velocity: float = 20.0
    max_torque: float | None = None
    """Torque limit (N m) of joints whose file gives none (None: such joints are an error)."""


@dataclass
class ExperimentCfg:
    """The whole recipe configuration."""

    backend: str = "mujoco"
    device: str = "cpu"
    seed: int = 0
    robots: list[str] = field(default_factory=lambda: ["go2", "anymal_c", "g1", "t1"])
    mjcf: dict[str, MjcfRobotCfg] = field(default_factory=dict)
    """Options of the MJCF robots in ``robots``, by file name without ``.xml``:
    ``robots=[go2,path/to/my_robot.xml] mjcf.my_robot.foot_geoms=[FL,FR,RL,RR]``."""
    resume: str = ""
    checkpoint_path: str = ""
    compile: bool = False
    """``torch.compile`` the networks (URMA actor, critic, the identifier's encoder and heads)."""
    amp: bool = False
    """Run the URMA actor and critic and the identifier's encoder and heads under bfloat16
    autocast (outputs, parameters, gradients and optimizer state stay float32; the GRU stays
    float32). For CUDA; on CPU it is slower than float32."""
    cudagraph_policy: bool = False
    """On CUDA, replay the rollout policy (identifier encoder + GRU step, URMA actor, action
    sampling) as one CUDA graph per step (``tensordict.nn.CudaGraphModule``): one launch instead of
    hundreds. Ignored on CPU."""
    update_cudagraph: bool = False
    """On CUDA, replay each PPO + identification minibatch step (losses, backward, gradient
    clipping, Adam) as one CUDA graph (``tensordict.nn.CudaGraphModule``; Adam runs with
    ``capturable=True`` and a tensor learning rate). Needs a GRU backend that sizes nothing on the
    host (``identifier.recurrent_backend=triton`` or ``scan``). Ignored on CPU."""
    tf32: bool = True
    """On CUDA, let float32 matrix products use TensorFloat-32 tensor cores (10-bit mantissa
    inputs, float32 accumulation; ``torch.set_float32_matmul_precision("high")``). No effect on
    CPU."""
    env: EnvSectionCfg = field(default_factory=EnvSectionCfg)
    randomization: RandomizationCfg = field(default_factory=RandomizationCfg)
    policy: PolicyCfg = field(default_factory=PolicyCfg)
    identifier: IdentifierCfg = field(default_factory=IdentifierCfg)
    reward: RewardCfg = field(default_factory=RewardCfg)
    loss: LossCfg = field(default_factory=LossCfg)
    collector: CollectorCfg = field(default_factory=CollectorCfg)
    optim: OptimCfg = field(default_factory=OptimCfg)
    logger: LoggerCfg = field(default_factory=LoggerCfg)
    checkpoint: CheckpointCfg = field(default_factory=CheckpointCfg)
    eval: EvalCfg = field(default_factory=EvalCfg)


_EMPTY_YAML_STRING = "''"


def _dotlist(argv: list[str]) -> DictConfig:
    """``key=value`` items as a config; ``robots=go2`` or ``robots=go2,g1`` (no brackets) read as
    the list they mean, and ``key=`` (nothing after the ``=``) as the empty string (``key=null``
    is None).

    Raises:
        ConfigError: For an item without ``=`` or a value that is not YAML (a list split by the
            shell at a space: ``robots=[go2,`` and ``g1]``).
    """
    parts = []
    for item in argv:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ConfigError(
                f"{item!r} is not a key=value item (a shell splits at spaces: write a list as "
                "robots=[go2,g1], or quote the item)"
            )
        if key == "robots" and value and not value.startswith("["):
            value = f"[{value}]"
        try:
            parts.append(OmegaConf.from_dotlist([f"{key}={value or _EMPTY_YAML_STRING}"]))
        except yaml.YAMLError as err:
            first_line = " ".join(str(err).splitlines()[0].split())
            raise ConfigError(
                f"{item}: not a value ({first_line}); a shell splits at spaces: write a list as "
                "robots=[go2,g1], or quote the item"
            ) from err
    return OmegaConf.merge(*parts) if parts else OmegaConf.create()


def _one_line(err: Exception) -> str:
    message = " ".join(str(err).split("\n")[0].split())
    key = getattr(err, "full_key", None)
    return f"{key}: {message}" if key and key not in message else message


#: Settings for which infinity means something (no gradient clipping).
_INFINITE_ALLOWED = ("optim.max_grad_norm",)


def _non_finite(node: Any, prefix: str = "") -> str | None:  # noqa: ANN401
    """The first ``key=value`` of ``node`` (a config container) whose value is a NaN, or an
    infinite float outside :data:`_INFINITE_ALLOWED`, or None."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for key, value in items:
        name = f"{prefix}.{key}" if isinstance(node, dict) else f"{prefix}[{key}]"
        if isinstance(value, (dict, list)):
            found = _non_finite(value, name.lstrip("."))
            if found:
                return found
        elif isinstance(value, float) and not math.isfinite(value):
            if math.isinf(value) and name.lstrip(".") in _INFINITE_ALLOWED:
                continue
            return f"{name.lstrip('.')}={value}"
    return None


def validate(cfg: DictConfig) -> None:
    """Check values that types alone cannot (raises :class:`ConfigError`)."""
    from activeid.robots import ROBOT_NAMES

    # A NaN or infinite setting (NaN rewards, an infinite temperature) would not stop a run: it
    # would only train nothing.
    bad = _non_finite(OmegaConf.to_container(cfg, resolve=True))
    if bad:
        raise ConfigError(f"{bad} must be a finite number")

    if cfg.backend not in BACKENDS:
        raise ConfigError(
            f"backend={cfg.backend!r} is not valid; choose one of: {', '.join(BACKENDS)}"
        )
    import torch

    try:
        device = torch.device(cfg.device)
    except RuntimeError as err:
        raise ConfigError(
            f"device={cfg.device!r} is not a torch device: use cpu, cuda or cuda:N"
        ) from err
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device={cfg.device} is not supported: use cpu, cuda or cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"device={cfg.device} but CUDA is not available here; pass device=cpu "
                "(backend=warp then runs on warp's CPU device, slowly)"
            )
    if not cfg.robots:
        raise ConfigError("robots must name at least one robot")
    for r in cfg.robots:
        if r not in ROBOT_NAMES and not str(r).endswith(".xml"):
            close = difflib.get_close_matches(str(r).lower(), ROBOT_NAMES, n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise ConfigError(
                f"unknown robot {r!r}; {hint}known robots: {', '.join(ROBOT_NAMES)} "
                "(or an MJCF .xml path)"
            )
    if cfg.env.num_envs < len(cfg.robots):
        raise ConfigError(
            f"env.num_envs={cfg.env.num_envs} must be at least the number of robots "
            f"({len(cfg.robots)})"
        )
    if cfg.loss.num_minibatches > cfg.env.num_envs:
        raise ConfigError(
            f"loss.num_minibatches={cfg.loss.num_minibatches} must not exceed "
            f"env.num_envs={cfg.env.num_envs} (minibatches are groups of envs): lower it"
        )
    # A robot's name: the registered one, or an MJCF file's stem.
    named = [(Path(str(r)).stem if str(r).endswith(".xml") else str(r), str(r)) for r in cfg.robots]
    names = [name for name, _ in named]
    for name in sorted(set(names)):
        entries = [entry for n, entry in named if n == name]
        if len(set(entries)) < len(entries):
            raise ConfigError(f"robots lists {entries[0]} more than once")
        if len(entries) > 1:
            raise ConfigError(
                f"robots has two robots named {name} (an MJCF robot is named by its file): "
                "rename one file"
            )
    stems = {name for name, entry in named if entry.endswith(".xml")}
    for name in cfg.mjcf:
        if name not in stems:
            raise ConfigError(
                f"mjcf.{name}: robots has no MJCF file {name}.xml "
                f"(MJCF robots: {', '.join(sorted(stems)) or 'none'})"
            )
    try:
        EnvOptions(**{f.name: cfg.env[f.name] for f in fields(EnvOptions)}).check()
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err)) from err
    ranges = {
        "loss.gamma": (0 < cfg.loss.gamma <= 1, "in (0, 1]"),
        "loss.lmbda": (0 <= cfg.loss.lmbda <= 1, "in [0, 1]"),
        "loss.clip_epsilon": (cfg.loss.clip_epsilon > 0, "> 0"),
        "loss.entropy_coef": (cfg.loss.entropy_coef >= 0, ">= 0"),
        "loss.critic_coef": (cfg.loss.critic_coef >= 0, ">= 0"),
        "loss.identification_coef": (cfg.loss.identification_coef >= 0, ">= 0"),
        "optim.max_grad_norm": (cfg.optim.max_grad_norm > 0, "> 0"),
        "collector.run_iterations": (cfg.collector.run_iterations >= 0, ">= 0 (0: no limit)"),
        "eval.baseline_iterations": (
            cfg.eval.baseline_iterations >= 0,
            ">= 0 (0: as many as the evaluated run's)",
        ),
    }
    for name in (
        "collector.rollout_steps",
        "collector.total_frames",
        "loss.ppo_epochs",
        "loss.num_minibatches",
        "optim.lr",
        "reward.temperature",
        "checkpoint.every",
        "eval.num_embodiments",
        "eval.sine_frequency_hz",
    ):
        ranges[name] = (OmegaConf.select(cfg, name) > 0, "> 0")
    for name, (ok, bound) in ranges.items():
        if not ok:  # also false for NaN
            raise ConfigError(f"{name}={OmegaConf.select(cfg, name)} must be {bound}")
    if cfg.identifier.recurrent_backend not in RECURRENT_BACKENDS:
        raise ConfigError(
            f"identifier.recurrent_backend={cfg.identifier.recurrent_backend!r}; choose one of: "
            f"{', '.join(RECURRENT_BACKENDS)}"
        )
    if cfg.update_cudagraph and cfg.identifier.recurrent_backend in ("pad", "auto"):
        raise ConfigError(
            "update_cudagraph=true needs identifier.recurrent_backend=triton or scan: the pad "
            "backend splits the sequences at resets with shapes read on the host, which a CUDA "
            "graph cannot replay"
        )
    if cfg.logger.backend not in ("csv", "tensorboard", ""):
        raise ConfigError(
            f"logger.backend={cfg.logger.backend!r}; choose csv, tensorboard or '' (none)"
        )
    if cfg.logger.backend == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
        raise ConfigError(
            "logger.backend=tensorboard needs the tensorboard package (pip install tensorboard); "
            "logger.backend=csv needs nothing"
        )
    try:
        RandomizationCfg(**OmegaConf.to_container(cfg.randomization, resolve=True))
    except ValueError as err:
        raise ConfigError(_one_line(err)) from err


#: Keys that say where a run is, not what it computes: not reported as changed on resume.
_WHERE_KEYS = ("resume", "checkpoint_path", "logger", "checkpoint", "eval")


def changed_keys(saved: dict[str, Any] | DictConfig, cfg: DictConfig) -> list[str]:
    """``key (saved -> now)`` for every setting of ``cfg`` that differs from ``saved`` (a
    checkpoint's configuration), bookkeeping keys (folders, logging, checkpointing) left out."""
    old = OmegaConf.to_container(OmegaConf.create(saved), resolve=True)
    new = OmegaConf.to_container(cfg, resolve=True)

    def walk(a: Any, b: Any, prefix: str) -> list[str]:  # noqa: ANN401
        if isinstance(a, dict) and isinstance(b, dict):
            return [
                change
                for key in sorted(set(a) | set(b), key=str)
                if not (not prefix and key in _WHERE_KEYS)
                for change in walk(a.get(key), b.get(key), f"{prefix}{key}.")
            ]
        return [] if a == b else [f"{prefix[:-1]} ({a} -> {b})"]

    return walk(old, new, "")


def saved_cfg(saved: dict[str, Any], argv: list[str] | None = None) -> DictConfig:
    """The configuration stored in a checkpoint, on the current schema, plus ``key=value`` items.

    Keys the schema no longer has (a checkpoint from an older version) are dropped with a note
    instead of failing; new keys take their defaults.

    Raises:
        ConfigError: For a bad override or an invalid value.
    """
    schema = OmegaConf.structured(ExperimentCfg)

    def known(node: Any, data: dict[str, Any], prefix: str) -> dict[str, Any]:
        out = {}
        for key, value in data.items():
            if key not in node:
                print(f"note: checkpoint config key {prefix}{key} is no longer used; ignored")
            elif isinstance(value, dict) and OmegaConf.get_type(node[key]) is dict:
                out[key] = value  # a mapping of free keys (mjcf.<name>): the merge checks them
            elif isinstance(value, dict) and OmegaConf.is_dict(node[key]):
                out[key] = known(node[key], value, f"{prefix}{key}.")
            else:
                out[key] = value
        return out

    try:
        cfg = OmegaConf.merge(schema, known(schema, saved, ""), _dotlist(argv or []))
    except OmegaConfBaseException as err:
        raise ConfigError(_one_line(err)) from err
    validate(cfg)
    return cfg


def load_cfg(yaml_path: str | Path | None, argv: list[str] | None = None) -> DictConfig:
    """Load the recipe configuration: schema <- YAML <- backend overlay <- CLI dotlist.

    Args:
        yaml_path: The recipe YAML (None: schema defaults only).
        argv: Command-line ``key=value`` items.

    Raises:
        ConfigError: Unknown key, wrong type or invalid value (one-line message).
    """
    argv = list(argv or [])
    try:
        cfg = OmegaConf.structured(ExperimentCfg)
        cli = _dotlist(argv)
        layers: list[Any] = []
        if yaml_path is not None:
            layers.append(OmegaConf.load(yaml_path))
        backend = cli.get("backend", layers[0].get("backend") if layers else None) or cfg.backend
        if yaml_path is not None:
            overlay = Path(yaml_path).with_suffix(f".{backend}.yaml")
            if overlay.is_file():
                layers.append(OmegaConf.load(overlay))
        cfg = OmegaConf.merge(cfg, *layers, cli)
    except OmegaConfBaseException as err:
        raise ConfigError(_one_line(err)) from err
    validate(cfg)
    OmegaConf.set_readonly(cfg, True)
    return cfg
