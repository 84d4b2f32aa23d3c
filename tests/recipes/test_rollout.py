"""The trainer's rollout buffer: the same data as stacking the steps, constants stored once."""

from __future__ import annotations

from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from activeid import keys
from activeid.config import load_cfg
from activeid.training import ActiveIdTrainer

CONFIG = Path(__file__).resolve().parents[2] / "recipes" / "configs" / "ppo_active_id.yaml"
TINY = [
    "robots=[go2,t1]",
    "env.num_envs=4",
    "env.pool_size=8",
    "policy.num_slots=8",
    "policy.core_hidden=[32]",
    "policy.decoder_hidden=16",
    "identifier.num_slots=8",
    "identifier.encoder_hidden=32",
    "identifier.gru_hidden=32",
    "identifier.decoder_hidden=16",
    "logger.backend=''",
    "env.episode_length_s=0.2",  # 10 steps: resets inside the rollout
]


def test_collect_equals_stacked_steps_and_shares_constants():
    trainer = ActiveIdTrainer(load_cfg(CONFIG, TINY))
    env_state, carry = trainer.base_env.get_state(), trainer.carry.clone()
    torch.manual_seed(1)
    batch = trainer.collect(24)

    trainer.base_env.set_state(env_state)
    td = carry
    torch.manual_seed(1)
    steps = []
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        for _ in range(24):
            step, td = trainer.env.step_and_maybe_reset(trainer.policy(td))
            steps.append(step)
    reference = torch.stack(steps, dim=1)

    assert batch.batch_size == reference.batch_size == torch.Size([4, 24])
    assert set(batch.keys(True, True)) == set(reference.keys(True, True))
    for key in reference.keys(True, True):
        assert torch.equal(batch.get(key), reference.get(key)), key
    assert reference.get(("next", keys.DONE)).any()  # the rollout crossed episode ends
    for key in (keys.JOINT_MASK, keys.NOMINAL_JOINT_DESCRIPTION, ("next", *keys.JOINT_MASK)):
        assert batch.get(key).stride(1) == 0, key  # one copy for all steps
    assert batch.get(keys.JOINT_STATE).stride(1) != 0
