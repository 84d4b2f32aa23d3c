"""Environments: :class:`LeggedEnv` over the physics backends of :mod:`activeid.backends`."""

from __future__ import annotations

from activeid.envs.legged_env import EnvCfg, LeggedEnv
from activeid.envs.transformed import LeggedTransformedEnv

__all__ = ["EnvCfg", "LeggedEnv", "LeggedTransformedEnv"]
