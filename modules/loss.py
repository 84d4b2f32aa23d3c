"""``IdentificationLoss``: the supervised loss of the embodiment identifier (a TorchRL LossModule).

The loss replays the identifier over a stored ``(N, T)`` sequence in recurrent mode (truncated BPTT
from the stored start state; TorchRL's ``LossModule.forward`` sets ``set_recurrent_mode(True)``)
and takes the MSE between its normalized predictions and the true embodiment:

* ``L_joint``: mean over every real joint (``joint_mask``), field column and time step;
* ``L_general``: mean over the general columns and time steps;
* ``loss_identification = joint_coef * L_joint + general_coef * L_general``.

Detached diagnostics: ``mse_joint``, ``mse_general`` (normalized units) and, per description field
``f`` (:mod:`activeid.descriptions`), ``error_<f>``: the mean absolute error in physical units
(joint fields averaged over real joints and the field's columns). Only ``loss_identification``
starts with ``loss_``, so a recipe composes it with PPO by summing the ``loss_*`` entries::

    td_ppo = ppo_loss(minibatch)            # flat (B,) samples
    td_id = id_loss(sequence_batch)         # (N', T) whole env sequences, with start hidden state
    loss = sum(v for k, v in {**td_ppo, **td_id}.items() if k.startswith("loss_"))
    loss.backward()
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from activeid import keys as K
from activeid.descriptions import (
    GENERAL_FIELDS,
    GENERAL_NORMALIZER,
    GENERAL_SLICES,
    JOINT_FIELDS,
    JOINT_NORMALIZER,
    JOINT_SLICES,
)

from .identifier import predictions_to_physical

__all__ = ["IdentificationLoss", "identification_errors", "physical_field_errors"]

_JOINT_NAMES = [f[0] for f in JOINT_FIELDS]
_GENERAL_NAMES = [f[0] for f in GENERAL_FIELDS]
if set(_JOINT_NAMES) & set(_GENERAL_NAMES):  # diagnostics are keyed by bare field name
    raise RuntimeError(
        f"Joint and general field names overlap: {set(_JOINT_NAMES) & set(_GENERAL_NAMES)}"
    )


def identification_errors(
    pred_joint: torch.Tensor,
    pred_general: torch.Tensor,
    true_joint: torch.Tensor,
    true_general: torch.Tensor,
    joint_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample normalized MSEs ``L_joint`` and ``L_general``.

    Args:
        pred_joint: ``(..., J, Dj)`` normalized joint prediction.
        pred_general: ``(..., Dg)`` normalized general prediction.
        true_joint: ``(..., J, Dj)`` normalized true joint description.
        true_general: ``(..., Dg)`` normalized true general description.
        joint_mask: ``(..., J)`` bool, True where the joint exists.

    Returns:
        ``L_joint`` ``(..., 1)``: mean squared error over the real joints and all fields (0 for an
        env without joints), and ``L_general`` ``(..., 1)``: mean over the general fields.
    """
    sq = torch.where(joint_mask.unsqueeze(-1), (pred_joint - true_joint).pow(2), 0.0)
    count = joint_mask.sum(-1, keepdim=True).to(sq.dtype) * sq.shape[-1]
    l_joint = sq.sum((-1, -2)).unsqueeze(-1) / count.clamp_min(1.0)
    l_general = (pred_general - true_general).pow(2).mean(-1, keepdim=True)
    return l_joint, l_general


@torch.no_grad()
def physical_field_errors(
    pred_joint: torch.Tensor,
    pred_general: torch.Tensor,
    true_joint_physical: torch.Tensor,
    true_general_physical: torch.Tensor,
    joint_mask: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Per-sample absolute identification error of every description field, in physical units.

    Args:
        pred_joint: ``(..., J, Dj)`` normalized joint prediction.
        pred_general: ``(..., Dg)`` normalized general prediction.
        true_joint_physical: ``(..., J, Dj)`` true joint description in physical units.
        true_general_physical: ``(..., Dg)`` true general description in physical units.
        joint_mask: ``(..., J)`` bool, True where the joint exists.

    Returns:
        Field name -> ``(...)`` error: joint fields averaged over the real joints and the field's
        columns, general fields over their columns.
    """
    present = joint_mask.unsqueeze(-1)
    mask = present.to(pred_joint.dtype)
    phys_joint, phys_general = predictions_to_physical(pred_joint, pred_general)
    joint_abs = torch.where(present, (phys_joint - true_joint_physical).abs(), 0.0)
    general_abs = (phys_general - true_general_physical).abs()
    errors = {}
    for name, sl in JOINT_SLICES.items():
        width = sl.stop - sl.start
        errors[name] = joint_abs[..., sl].sum((-1, -2)) / (mask.sum((-1, -2)) * width).clamp_min(1)
    for name, sl in GENERAL_SLICES.items():
        errors[name] = general_abs[..., sl].mean(-1)
    return errors


class IdentificationLoss(LossModule):
    """MSE of the identifier's predictions against the true embodiment (normalized units).

    Args:
        identifier: The identification network (e.g. :class:`~activeid.modules.IdentificationNet`).
            It is run on the input in recurrent mode, so the input must be an ``(N, T)`` sequence
            holding the observation keys, ``is_init`` and the stored GRU state (only its first step
            per trajectory is used). ``None``: the predictions are read from the input as they are.
        joint_coef: Weight of ``L_joint``.
        general_coef: Weight of ``L_general``.
        diagnostics: Also return the per-field physical errors.

    The prediction keys default to the identifier's own output keys when it has ``keys``
    (:class:`~activeid.modules.IdentificationNet`), else to :mod:`activeid.keys`.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            pred_joint: ``(N, T, J, Dj)`` normalized joint prediction.
            pred_general: ``(N, T, Dg)`` normalized general prediction.
            true_joint: ``(N, T, J, Dj)`` normalized true joint description.
            true_general: ``(N, T, Dg)`` normalized true general description.
            joint_mask: ``(N, T, J)`` bool joint mask.
            step_mask: ``(N, T)`` bool, optional: False at steps that are padding, not data
                (TorchRL's ``Collector(split_trajs=True)`` writes it); such steps are left out
                of every mean. Absent: every step counts.
        """

        pred_joint: NestedKey = K.PRED_JOINT
        pred_general: NestedKey = K.PRED_GENERAL
        true_joint: NestedKey = K.TRUE_JOINT_DESCRIPTION
        true_general: NestedKey = K.TRUE_GENERAL_DESCRIPTION
        joint_mask: NestedKey = K.JOINT_MASK
        step_mask: NestedKey = ("collector", "mask")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        identifier: TensorDictModuleBase | None,
        *,
        joint_coef: float = 1.0,
        general_coef: float = 1.0,
        diagnostics: bool = True,
    ) -> None:
        super().__init__()
        self.identifier_network = identifier
        self.joint_coef = joint_coef
        self.general_coef = general_coef
        self.diagnostics = diagnostics
        id_keys = getattr(identifier, "keys", None)
        if id_keys is not None:
            self.set_keys(pred_joint=id_keys.pred_joint, pred_general=id_keys.pred_general)

    def _forward_value_estimator_keys(self, **kwargs: NestedKey) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input."""
        k = self.tensor_keys
        own = [k.true_joint, k.true_general, k.joint_mask]
        if self.identifier_network is None:
            return [k.pred_joint, k.pred_general, *own]
        return list(dict.fromkeys([*self.identifier_network.in_keys, *own]))

    @property
    def out_keys(self) -> list[NestedKey]:
        """Keys of the output TensorDict."""
        out = ["loss_identification", "mse_joint", "mse_general"]
        if self.diagnostics:
            out += [f"error_{name}" for name in _JOINT_NAMES + _GENERAL_NAMES]
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute the loss.

        Args:
            tensordict: ``(N, T)`` sequences (or any batch shape when ``identifier`` is None).

        Returns:
            A TensorDict with batch size ``[]``: ``loss_identification`` (differentiable), the
            detached ``mse_joint``, ``mse_general`` and ``error_<field>`` entries.

        Raises:
            ValueError: With an identifier, for a batch of fewer than two dimensions (a
                flattened batch would be replayed as one sequence across env rows).
        """
        k = self.tensor_keys
        present = set(tensordict.keys(True))
        missing = [key for key in self.in_keys if unravel_key(key) not in present]
        if missing:
            # A missing recurrent state would silently restart mid-episode slices from zeros.
            raise KeyError(
                f"IdentificationLoss: the batch lacks {missing} (targets and the joint mask come "
                "from the env; the identifier's stored GRU state from its "
                "make_tensordict_primer() and its step in the collector; set_keys() renames)"
            )
        if self.identifier_network is not None:
            if tensordict.batch_dims < 2:
                raise ValueError(
                    "IdentificationLoss replays the identifier over time: it needs (N, T) "
                    "sequences (whole env rows, time last), got batch size "
                    f"{tuple(tensordict.batch_size)}"
                )
            # A shallow copy: the identifier's outputs must not land in the caller's batch.
            data = self.identifier_network(tensordict.copy())
        else:
            data = tensordict
        pred_joint = data.get(k.pred_joint)
        pred_general = data.get(k.pred_general)
        true_joint = tensordict.get(k.true_joint)
        true_general = tensordict.get(k.true_general)
        mask = tensordict.get(k.joint_mask).bool()
        steps = tensordict.get(k.step_mask, None)
        if steps is not None:
            steps = steps.bool().reshape(pred_general.shape[:-1])
            mask = mask & steps.unsqueeze(-1)

        sq = torch.where(mask.unsqueeze(-1), (pred_joint - true_joint).pow(2), 0.0)
        num_entries = (mask.sum() * sq.shape[-1]).clamp_min(1)
        l_joint = sq.sum() / num_entries
        sq_general = (pred_general - true_general).pow(2)
        if steps is None:
            l_general = sq_general.mean()
        else:
            sq_general = torch.where(steps.unsqueeze(-1), sq_general, 0.0)
            l_general = sq_general.sum() / (steps.sum() * sq_general.shape[-1]).clamp_min(1)
        out = {
            "loss_identification": self.joint_coef * l_joint + self.general_coef * l_general,
            "mse_joint": l_joint.detach(),
            "mse_general": l_general.detach(),
        }
        if self.diagnostics:
            out.update(
                _field_errors(pred_joint, pred_general, true_joint, true_general, mask, steps)
            )
        return TensorDict(out, batch_size=[])


@torch.no_grad()
def _field_errors(
    pred_joint: torch.Tensor,
    pred_general: torch.Tensor,
    true_joint: torch.Tensor,
    true_general: torch.Tensor,
    mask: torch.Tensor,
    steps: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Mean absolute error per field in physical units, ``error_<field>`` -> 0-d tensor, over
    the joints in ``mask`` and the steps in ``steps`` (None: all)."""
    joint_abs = (
        JOINT_NORMALIZER.denormalize(pred_joint) - JOINT_NORMALIZER.denormalize(true_joint)
    ).abs()
    joint_cols = torch.where(mask.unsqueeze(-1), joint_abs, 0.0).flatten(0, -2).sum(0)  # (Dj,)
    num_joints = mask.sum().clamp_min(1)
    general_abs = (
        GENERAL_NORMALIZER.denormalize(pred_general) - GENERAL_NORMALIZER.denormalize(true_general)
    ).abs()
    if steps is None:
        general_cols = general_abs.flatten(0, -2).mean(0)  # (Dg,)
    else:
        valid = steps.unsqueeze(-1)
        general_cols = torch.where(valid, general_abs, 0.0).flatten(0, -2).sum(0)
        general_cols = general_cols / steps.sum().clamp_min(1)
    errors = {}
    for name, sl in JOINT_SLICES.items():
        errors[f"error_{name}"] = joint_cols[sl].sum() / (num_joints * (sl.stop - sl.start))
    for name, sl in GENERAL_SLICES.items():
        errors[f"error_{name}"] = general_cols[sl].mean()
    return errors
