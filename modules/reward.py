"""``IdentificationReward``: the identification reward r_id, computed on a rollout before GAE.

Following the paper (Sec. II-B)::

    r_id = 1/2 * [exp(-L_joint / tau) + exp(-L_general / tau)]

with ``L_joint`` and ``L_general`` the per-env, per-step normalized MSEs of
:func:`~activeid.modules.loss.identification_errors`, in ``(0, 1]``.

**Timing.** The reward of action ``a_t`` is scored from the identifier's estimate *after* it has
seen the observation ``o_{t+1}`` that the action produced, i.e. the prediction for the ``"next"``
entry of step ``t`` of a TorchRL rollout. Given the identifier, the module computes that
prediction itself: one single-step identifier call on ``rollout["next"]``, whose
``("next", IDENTIFIER_HIDDEN)`` is the state after ``o_t`` that the collector stored, under
``torch.no_grad()``. This is exact at episode
ends too (``("next", obs)`` is then the terminal observation of the old episode, while the root
entry of step ``t + 1`` already belongs to the new one). Without an identifier, the predictions are
read from ``("next", PRED_*)``.

**Temperature.** ``tau = 0.1`` by default: descriptions are normalized so that the randomization
ranges map to about ``[-1, 1]``, so predicting the prior mean of a uniform field costs an MSE of
about 1/3 (``exp(-3.3) = 0.04``), an MSE of 0.05 gives 0.61, and 0.01 gives 0.90: the reward keeps a
usable slope from a naive estimate down to a good one.

The reward goes to ``("next", ID_REWARD)`` ``(N, T, 1)``; with ``mode="add"`` or ``"replace"`` it is
also added to, or written into, ``("next", "reward")`` (scaled by ``coef``), which GAE reads.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode

from activeid import keys as K

from .batching import apply_in_chunks
from .loss import identification_errors

__all__ = ["IdentificationReward", "identification_reward"]


def identification_reward(
    l_joint: torch.Tensor, l_general: torch.Tensor, temperature: float = 0.1
) -> torch.Tensor:
    """``1/2 * [exp(-L_joint / tau) + exp(-L_general / tau)]``.

    Args:
        l_joint: ``(...)`` joint MSE.
        l_general: ``(...)`` general MSE.
        temperature: ``tau`` (> 0).

    Returns:
        ``(...)`` reward in ``(0, 1]``.
    """
    return 0.5 * (torch.exp(-l_joint / temperature) + torch.exp(-l_general / temperature))


#: Key fields whose ``"next"`` entry may be read from the root one (constant within an episode).
_EPISODE_CONSTANT_FIELDS = ("true_joint", "true_general", "joint_mask")


class IdentificationReward(TensorDictModuleBase):
    """Write r_id into a collected rollout (no gradient).

    Args:
        identifier: The identification network with a ``keys`` attribute
            (:class:`~activeid.modules.IdentificationNet`); it is used, not owned (not registered as
            a submodule, so it is not in this module's ``state_dict``); its predictions are
            written under ``("next", <its prediction key>)`` (the ``pred_*`` keys default to
            those). ``None``: read the predictions from the rollout.
        temperature: ``tau`` (> 0).
        mode: ``"separate"`` (only ``reward_id``), ``"add"`` (``reward += coef * r_id``) or
            ``"replace"`` (``reward = coef * r_id``).
        coef: Scale of r_id in ``reward`` for ``"add"`` and ``"replace"``.
        max_batch: At most this many samples (product of the batch dimensions) per identifier
            call and per error computation: the rollout is scored in chunks of whole
            leading-dimension rows, bounding the memory of the per-joint head and of the errors'
            temporaries on large rollouts. ``None``: one call.

    Raises:
        ValueError: For a non-positive temperature or an unknown mode.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with :meth:`set_keys`).

        A missing ``("next", ...)`` target or mask key is read from the root entry instead (they
        are constant within an episode); the predictions and the reward are not (a root
        prediction is the estimate after ``o_t``, one step early).

        Attributes:
            pred_joint: ``(N, T, J, Dj)`` normalized joint prediction after ``o_{t+1}``.
            pred_general: ``(N, T, Dg)`` normalized general prediction after ``o_{t+1}``.
            true_joint: ``(N, T, J, Dj)`` normalized true joint description.
            true_general: ``(N, T, Dg)`` normalized true general description.
            joint_mask: ``(N, T, J)`` bool joint mask.
            reward_id: ``(N, T, 1)`` output: r_id.
            reward: ``(N, T, 1)`` the reward GAE reads (``mode="add"`` / ``"replace"``).
        """

        pred_joint: NestedKey = unravel_key(("next", K.PRED_JOINT))
        pred_general: NestedKey = unravel_key(("next", K.PRED_GENERAL))
        true_joint: NestedKey = unravel_key(("next", K.TRUE_JOINT_DESCRIPTION))
        true_general: NestedKey = unravel_key(("next", K.TRUE_GENERAL_DESCRIPTION))
        joint_mask: NestedKey = unravel_key(("next", K.JOINT_MASK))
        reward_id: NestedKey = unravel_key(("next", K.ID_REWARD))
        reward: NestedKey = unravel_key(("next", K.REWARD))

    default_keys = _AcceptedKeys

    def __init__(
        self,
        identifier: TensorDictModuleBase | None = None,
        *,
        temperature: float = 0.1,
        mode: Literal["separate", "add", "replace"] = "separate",
        coef: float = 1.0,
        max_batch: int | None = None,
    ) -> None:
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        if mode not in ("separate", "add", "replace"):
            raise ValueError(f"Unknown mode {mode!r}; valid: 'separate', 'add', 'replace'.")
        # Bypass nn.Module registration: the identifier is trained and saved by its loss.
        object.__setattr__(self, "_identifier", identifier)
        self.temperature = temperature
        self.mode = mode
        self.coef = coef
        self.max_batch = max_batch
        self._tensor_keys = self._AcceptedKeys()
        id_keys = getattr(identifier, "keys", None)
        if id_keys is not None:  # where the identifier writes, as IdentificationLoss reads
            self.set_keys(
                pred_joint=unravel_key(("next", id_keys.pred_joint)),
                pred_general=unravel_key(("next", id_keys.pred_general)),
            )

    @property
    def identifier(self) -> TensorDictModuleBase | None:
        """The identifier used to score ``("next", ...)`` observations, if any."""
        return self._identifier

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The current keys."""
        return self._tensor_keys

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Override keys by field name of :class:`_AcceptedKeys` (``None`` restores the default).

        Args:
            **kwargs: Field name -> key.

        Raises:
            ValueError: For an unknown field name.
        """
        valid = {f.name for f in fields(self._AcceptedKeys)}
        for name, value in kwargs.items():
            if name not in valid:
                raise ValueError(f"{name} is not an accepted key; accepted keys: {sorted(valid)}.")
            setattr(
                self._tensor_keys,
                name,
                getattr(self.default_keys(), name) if value is None else value,
            )

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the rollout."""
        k = self.tensor_keys
        keys = [k.true_joint, k.true_general, k.joint_mask]
        if self.identifier is None:
            keys += [k.pred_joint, k.pred_general]
        else:
            keys += [unravel_key(("next", key)) for key in self.identifier.in_keys]
        if self.mode == "add":
            keys.append(k.reward)
        return keys

    @property
    def out_keys(self) -> list[NestedKey]:
        """Keys written into the rollout."""
        k = self.tensor_keys
        keys = [k.reward_id]
        if self.identifier is not None:
            keys += [k.pred_joint, k.pred_general]
        if self.mode != "separate":
            keys.append(k.reward)
        return keys

    @staticmethod
    def _get(
        tensordict: TensorDictBase, key: NestedKey, episode_constant: bool = False
    ) -> torch.Tensor:
        """``tensordict[key]``; an ``episode_constant`` ``("next", ...)`` key may come from the
        root entry."""
        value = tensordict.get(key, None)
        root = None
        if isinstance(key, tuple) and key[0] == "next":
            root = key[1:] if len(key) > 2 else key[1]
        if value is None and episode_constant and root is not None:
            value = tensordict.get(root, None)
        if value is None:
            hint = ""
            if root is not None and tensordict.get(root, None) is not None:
                hint = (
                    f" (the rollout has the root entry {root}, the estimate one step early: give "
                    "IdentificationReward the identifier, which scores the 'next' observations)"
                )
            raise KeyError(f"IdentificationReward: key {key} not found in the rollout{hint}")
        return value

    @torch.no_grad()
    def _predict_next(self, tensordict: TensorDictBase) -> None:
        identifier = self.identifier
        nxt = tensordict.get("next")
        inputs = nxt.select(*identifier.in_keys, strict=False)
        # Only the episode-start flag may be missing (no InitTracker: no episode starts here); a
        # missing recurrent state would silently restart the identifier from zeros.
        missing = [
            key
            for key in identifier.in_keys
            if key != K.IS_INIT and unravel_key(key) not in inputs.keys(True)
        ]
        if missing:
            raise KeyError(
                f"IdentificationReward: the rollout's 'next' lacks the identifier's inputs "
                f"{missing} (its recurrent state comes from the identifier's step in the "
                "collector, e.g. a TensorDictPrimer of identifier.make_tensordict_primer() and the "
                "identifier run on each step)"
            )
        if K.IS_INIT not in inputs.keys():
            inputs.set(
                K.IS_INIT,
                torch.zeros(*inputs.batch_size, 1, dtype=torch.bool, device=inputs.device),
            )
        with set_recurrent_mode(False):
            out = apply_in_chunks(
                identifier,
                inputs,
                self.max_batch,
                out_keys=[identifier.keys.pred_joint, identifier.keys.pred_general],
            )
        tensordict.set(self.tensor_keys.pred_joint, out.get(identifier.keys.pred_joint))
        tensordict.set(self.tensor_keys.pred_general, out.get(identifier.keys.pred_general))

    def _reward_of(self, inputs: TensorDictBase) -> TensorDictBase:
        """r_id of a chunk of :meth:`forward`'s inputs."""
        l_joint, l_general = identification_errors(
            inputs.get("pred_joint"),
            inputs.get("pred_general"),
            inputs.get("true_joint"),
            inputs.get("true_general"),
            inputs.get("joint_mask").bool(),
        )
        r_id = identification_reward(l_joint, l_general, self.temperature)
        return TensorDict({"reward_id": r_id}, batch_size=inputs.batch_size)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute r_id in place.

        Args:
            tensordict: A rollout, typically ``(N, T)``; with an identifier, its ``"next"`` entry
                holds the observations, ``is_init`` (optional) and the identifier's stored GRU
                state.

        Returns:
            The same tensordict with ``reward_id`` (and ``reward``, per ``mode``) written.
        """
        k = self.tensor_keys
        if self.identifier is not None:
            self._predict_next(tensordict)
        names = ("pred_joint", "pred_general", "true_joint", "true_general", "joint_mask")
        inputs = TensorDict(
            {
                name: self._get(tensordict, getattr(k, name), name in _EPISODE_CONSTANT_FIELDS)
                for name in names
            },
            batch_size=tensordict.batch_size,
        )
        # In chunks, like the predictions: the errors' temporaries are several (..., J, Dj)
        # tensors, as large as the rollout's targets each.
        r_id = apply_in_chunks(self._reward_of, inputs, self.max_batch).get("reward_id")
        tensordict.set(k.reward_id, r_id)
        if self.mode == "add":
            tensordict.set(k.reward, self._get(tensordict, k.reward) + self.coef * r_id)
        elif self.mode == "replace":
            tensordict.set(k.reward, self.coef * r_id)
        return tensordict
