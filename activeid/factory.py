"""Factories: the one place that turns configuration into envs (and, lazily, backends)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from activeid.envs.legged_env import EnvCfg, LeggedEnv
from activeid.randomization import RandomizationCfg
from activeid.robots import RobotSpec


def make_env(
    backend: str = "mujoco",
    robots: str | Path | RobotSpec | Sequence[str | Path | RobotSpec] = ("go2",),
    num_envs: int = 4,
    device: str = "cpu",
    seed: int | None = 0,
    randomization: RandomizationCfg | dict | None = None,
    backend_options: dict | None = None,
    **env_options: Any,
) -> LeggedEnv:
    """Build a :class:`LeggedEnv` in one line.

    The keyword arguments mirror the recipe's ``env`` configuration section (:class:`EnvCfg`).

    Args:
        backend: ``"mujoco"`` (CPU MuJoCo) or ``"warp"`` (MuJoCo-Warp).
        robots: Registered robot names, MJCF paths or :class:`~activeid.robots.RobotSpec` objects
            (``get_robot(path, max_torque=...)``: an MJCF file with its options), or one of them;
            envs are split among them. Several robots belong in one env: its joint-wise tensors
            are padded to the largest robot's joint count (with the joint mask), while envs of
            one robot each have different shapes, which TorchRL's ``SerialEnv``/``ParallelEnv``
            and ``torch.cat`` cannot stack.
        num_envs: Total number of envs.
        device: Torch device (``"cuda"`` for warp on a GPU).
        seed: Seed of the env's generator (None: a fresh one from the operating system). Envs
            built with the same seed sample the same embodiments: inside a ``SerialEnv`` or
            ``ParallelEnv``, call the batched env's ``set_seed`` (TorchRL gives each worker its
            own seed) before building a collector on it, as a collector resets its env when it
            is built (its first episodes keep the seed the env had then).
        randomization: Randomization ranges (a :class:`RandomizationCfg` or a dict of its fields).
        backend_options: Extra keyword arguments for the backend constructor.
        **env_options: Other :class:`EnvCfg` fields (``episode_length_s``, ``alive_reward``, ...).

    Raises:
        TypeError: For an unknown option (the message lists the valid ones).
    """
    valid = {f.name for f in fields(EnvCfg)} - {"num_envs", "robots", "randomization"}
    unknown = set(env_options) - valid
    if unknown:
        raise TypeError(f"unknown env option(s) {sorted(unknown)}; valid: {sorted(valid)}")
    if isinstance(randomization, dict):
        randomization = RandomizationCfg(**randomization)
    cfg = EnvCfg(
        num_envs=num_envs,
        robots=robots,
        randomization=randomization or RandomizationCfg(),
        **env_options,
    )
    return LeggedEnv(
        cfg, backend=backend, device=device, seed=seed, backend_options=backend_options
    )
