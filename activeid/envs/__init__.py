"""Environments: :class:`LeggedEnv` over the physics backends of :mod:`activeid.backends`."""

from __future__ import annotations

from activeid.envs.legged_env import EnvCfg, LeggedEnv

__all__ = ["EnvCfg", "LeggedEnv"]
