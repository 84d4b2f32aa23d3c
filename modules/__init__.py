"""Learnable modules for active embodiment identification, reusable from any TorchRL project.

* :class:`URMA` / :func:`make_urma_actor`: the URMA policy as a ``ProbabilisticActor``.
* :class:`URMACritic` / :func:`make_urma_critic`: the URMA value network as a ``ValueOperator``.
* :class:`IdentificationNet` / :func:`make_identifier`: the history-augmented URMA identifier (GRU).
* :class:`IdentificationLoss`: its supervised ``LossModule``.
* :class:`IdentificationReward`: the identification reward r_id, computed on a rollout before GAE.

Modules read and write the TensorDict keys of :mod:`activeid.keys` by default; every key is
configurable. This package depends on :mod:`activeid.keys` and :mod:`activeid.descriptions` only.
"""

from __future__ import annotations

from activeid.modules.identifier import (
    HiddenStatePrimer,
    IdentificationNet,
    IdentifierKeys,
    make_identifier,
    predictions_to_physical,
)
from activeid.modules.loss import (
    IdentificationLoss,
    identification_errors,
    physical_field_errors,
)
from activeid.modules.reward import IdentificationReward, identification_reward
from activeid.modules.urma import (
    URMA,
    JointDecoder,
    JointEncoder,
    MaskedNormal,
    MaskedTanhNormal,
    URMACritic,
    URMAKeys,
    make_urma_actor,
    make_urma_critic,
)

__all__ = [
    "URMA",
    "HiddenStatePrimer",
    "IdentificationLoss",
    "IdentificationNet",
    "IdentificationReward",
    "IdentifierKeys",
    "JointDecoder",
    "JointEncoder",
    "MaskedNormal",
    "MaskedTanhNormal",
    "URMACritic",
    "URMAKeys",
    "identification_errors",
    "identification_reward",
    "make_identifier",
    "make_urma_actor",
    "make_urma_critic",
    "physical_field_errors",
    "predictions_to_physical",
]
