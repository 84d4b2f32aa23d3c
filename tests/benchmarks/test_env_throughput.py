"""The env benchmark's TorchRL bound: a machinery-only env with the env's specs, and the ratio."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from torchrl.envs.utils import check_env_specs

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import env_throughput  # noqa: E402

from activeid.factory import make_env  # noqa: E402


def test_machinery_only_env_has_the_envs_specs_and_never_ends() -> None:
    """It passes TorchRL's spec check with exactly the env's specs, and its random-action loop
    runs without an episode end (so no reset is timed)."""
    env = make_env(backend="mujoco", robots=("go2",), num_envs=3, pool_size=4, auto_reset=True)
    bare = env_throughput.MachineryOnlyEnv(env)
    check_env_specs(bare, seed=None)
    for name in ("full_observation_spec", "full_action_spec", "full_reward_spec"):
        assert getattr(bare, name) == getattr(env, name), name
    assert bare.full_done_spec == env.full_done_spec
    rollout = bare.rollout(5, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([3, 5])
    assert not rollout["next", "done"].any()


def test_machinery_bound_is_raw_time_over_raw_plus_machinery_time() -> None:
    """Slow physics leaves the machinery a small share (bound near 1), fast physics a large one;
    with the machinery's time t and raw's time r per control step, the bound is r / (r + t)."""
    env = make_env(backend="mujoco", robots=("go2",), num_envs=2)
    slow = env_throughput.machinery_bound(env, raw_steps_per_s=1e-3, steps=5, warmup=1)
    fast = env_throughput.machinery_bound(env, raw_steps_per_s=1e9, steps=5, warmup=1)
    assert 0.999 < slow < 1.0
    assert 0.0 < fast < 0.01
    # One raw step per 2 envs / 2000 per s = 1 ms: the bound gives back the machinery's time.
    bound = env_throughput.machinery_bound(env, raw_steps_per_s=2000.0, steps=20, warmup=2)
    machinery_s = 1e-3 * (1 - bound) / bound
    assert 1e-6 < machinery_s < 0.1
