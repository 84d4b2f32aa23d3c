"""Fixtures for the module tests: tiny network sizes, synthetic observations and a dummy env."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from activeid import keys as K
from activeid.descriptions import GENERAL_DESCRIPTION_DIM as DG
from activeid.descriptions import JOINT_DESCRIPTION_DIM as DJ

#: Small network sizes shared by URMA actor and critic in tests.
URMA_SMALL = {
    "num_slots": 8,
    "latent_dim": 4,
    "core_hidden": (32,),
    "core_dim": 32,
    "decoder_hidden": 32,
}
CRITIC_SMALL = {"num_slots": 8, "latent_dim": 4, "core_hidden": (32,)}
#: Small identifier sizes.
ID_SMALL = {
    "num_slots": 8,
    "latent_dim": 4,
    "embed_dim": 32,
    "hidden_size": 32,
    "decoder_hidden": 32,
    "general_hidden": (32,),
}


def make_obs(
    num_joints: Sequence[int],
    max_joints: int,
    *,
    time: int | None = None,
    padding_value: float = 0.0,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Random observations and targets, one env per ``num_joints`` entry, padded to ``max_joints``.

    Args:
        num_joints: Real joint count per env.
        max_joints: Padded joint count ``J``.
        time: Optional time dimension ``T`` (batch ``(N, T)``).
        padding_value: Value written into padded joint rows (NaN to check they have no influence).
        generator: Random generator.

    Returns:
        A TensorDict with the observation, target and ``is_init`` keys.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    n = len(num_joints)
    batch = (n,) if time is None else (n, time)
    mask = torch.zeros(n, max_joints, dtype=torch.bool)
    for i, nj in enumerate(num_joints):
        mask[i, :nj] = True
    mask = mask.view(n, *([1] * (len(batch) - 1)), max_joints).expand(*batch, max_joints).clone()

    def joint(width: int) -> torch.Tensor:
        x = torch.randn(*batch, max_joints, width, generator=g)
        return torch.where(mask.unsqueeze(-1), x, padding_value)

    return TensorDict(
        {
            K.NOMINAL_JOINT_DESCRIPTION: joint(DJ),
            K.JOINT_STATE: joint(K.JOINT_STATE_DIM),
            K.JOINT_MASK: mask,
            K.GENERAL_STATE: torch.randn(*batch, K.GENERAL_STATE_DIM, generator=g),
            K.NOMINAL_GENERAL_DESCRIPTION: torch.randn(*batch, DG, generator=g),
            K.TRUE_JOINT_DESCRIPTION: joint(DJ),
            K.TRUE_GENERAL_DESCRIPTION: torch.randn(*batch, DG, generator=g),
            K.IS_INIT: torch.zeros(*batch, 1, dtype=torch.bool),
        },
        batch_size=batch,
    )


class DummyLeggedEnv(EnvBase):
    """A tiny env with the activeid observation contract: padded joints, truncated episodes."""

    batch_locked = True

    def __init__(
        self, num_joints: Sequence[int] = (3, 5), max_joints: int = 5, episode_len: int = 3
    ) -> None:
        n = len(num_joints)
        super().__init__(batch_size=torch.Size([n]))
        self.episode_len = episode_len
        self.rng = torch.Generator().manual_seed(0)
        self.mask = torch.zeros(n, max_joints, dtype=torch.bool)
        for i, nj in enumerate(num_joints):
            self.mask[i, :nj] = True
        j = max_joints
        obs = Composite(
            joint_state=Unbounded((n, j, K.JOINT_STATE_DIM)),
            general_state=Unbounded((n, K.GENERAL_STATE_DIM)),
            joint_mask=Categorical(2, (n, j), dtype=torch.bool),
            joint_description=Unbounded((n, j, DJ)),
            general_description=Unbounded((n, DG)),
            shape=(n,),
        )
        target = Composite(joint=Unbounded((n, j, DJ)), general=Unbounded((n, DG)), shape=(n,))
        self.observation_spec = Composite(obs=obs, target=target, shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, (n, j))
        self.reward_spec = Unbounded((n, 1))
        flag = Categorical(2, (n, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,)
        )
        m = self.mask.unsqueeze(-1)
        self._desc = torch.randn(n, j, DJ, generator=self.rng) * m
        self._gdesc = torch.randn(n, DG, generator=self.rng)
        self._true = self._desc + 0.3 * torch.randn(n, j, DJ, generator=self.rng) * m
        self._gtrue = self._gdesc + 0.3 * torch.randn(n, DG, generator=self.rng)
        self._q = torch.zeros(n, j, K.JOINT_STATE_DIM)
        self._count = torch.zeros(n, 1, dtype=torch.int64)

    def _obs(self) -> TensorDict:
        n = self.batch_size[0]
        return TensorDict(
            {
                K.JOINT_STATE: self._q * self.mask.unsqueeze(-1),
                K.GENERAL_STATE: self._q[..., 0]
                .mean(-1, keepdim=True)
                .expand(n, K.GENERAL_STATE_DIM)
                .clone(),
                K.JOINT_MASK: self.mask.clone(),
                K.NOMINAL_JOINT_DESCRIPTION: self._desc.clone(),
                K.NOMINAL_GENERAL_DESCRIPTION: self._gdesc.clone(),
                K.TRUE_JOINT_DESCRIPTION: self._true.clone(),
                K.TRUE_GENERAL_DESCRIPTION: self._gtrue.clone(),
            },
            self.batch_size,
        )

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDict:
        n = self.batch_size[0]
        reset = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            reset = tensordict["_reset"].reshape(n)
        self._q[reset] = torch.randn(int(reset.sum()), *self._q.shape[1:], generator=self.rng)
        self._count[reset] = 0
        out = self._obs()
        for key in ("done", "terminated", "truncated"):
            out[key] = torch.zeros(n, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = tensordict[K.ACTION]
        self._q = self._q.clone()
        self._q[..., 0] = 0.9 * self._q[..., 0] + action
        self._q[..., 1] = torch.sin(self._q[..., 0]) * (1.0 + self._true[..., 0])
        self._count += 1
        out = self._obs()
        out["reward"] = torch.zeros(self.batch_size[0], 1)
        out["terminated"] = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        out["truncated"] = self._count >= self.episode_len
        out["done"] = out["truncated"].clone()
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else seed)


@pytest.fixture
def obs_factory() -> Callable[..., TensorDict]:
    """:func:`make_obs`."""
    return make_obs


def repeat_over_time(td: TensorDict) -> TensorDict:
    """``(N, T)`` observations whose nominal descriptions and joint mask are their first step
    expanded over time (stride 0), as the trainer's rollouts hold the env's constant entries."""
    out = td.clone()
    for key in (K.NOMINAL_JOINT_DESCRIPTION, K.JOINT_MASK, K.NOMINAL_GENERAL_DESCRIPTION):
        first = td.get(key)[:, :1]
        out.set(key, first.expand(-1, td.shape[1], *first.shape[2:]))
    return out


@pytest.fixture
def repeated_obs() -> Callable[[TensorDict], TensorDict]:
    """:func:`repeat_over_time`."""
    return repeat_over_time


@pytest.fixture
def env_factory() -> Callable[..., TransformedEnv]:
    """Build a :class:`DummyLeggedEnv` with ``InitTracker`` and optional extra transforms."""

    def build(*transforms: object, **kwargs: object) -> TransformedEnv:
        env = TransformedEnv(DummyLeggedEnv(**kwargs), InitTracker())
        for t in transforms:
            env.append_transform(t)
        return env

    return build


@pytest.fixture
def sizes() -> dict[str, dict[str, object]]:
    """Small constructor arguments: ``{"actor": ..., "critic": ..., "identifier": ...}``."""
    return {"actor": dict(URMA_SMALL), "critic": dict(CRITIC_SMALL), "identifier": dict(ID_SMALL)}
