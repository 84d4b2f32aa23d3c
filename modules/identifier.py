"""The embodiment identification network: a history-augmented URMA with a GRU core.

Per time step, a URMA :class:`~activeid.modules.urma.JointEncoder` pools the joints (nominal
description and joint state) into a fixed-size latent, which joins the general state and nominal
general description in an embedding MLP. A TorchRL :class:`~torchrl.modules.GRUModule` integrates
the embeddings over the episode (reset where ``is_init`` is set). Two heads read the GRU output:

* a per-joint head built like URMA's v1 decoder (:class:`~activeid.modules.urma.JointDecoder`),
  one vector of width ``Dj`` per joint, exactly 0 at padded joints;
* an MLP head for the ``Dg`` general parameters.

By default (``residual=True``) both heads predict a correction to the nominal description, so an
untrained identifier already predicts the nominal robot and fields that are not randomized are
learned trivially. Predictions are in normalized units (:mod:`activeid.descriptions`);
:func:`predictions_to_physical` converts them.

Wiring with an env (TorchRL's recurrent pattern): the env needs an ``InitTracker`` and the
identifier's primer, ``env.append_transform(identifier.make_tensordict_primer())``, and the
collector's policy must run the identifier each step (e.g. ``TensorDictSequential(identifier,
actor)``) so that its recurrent state travels under ``("next", IDENTIFIER_HIDDEN)`` and is stored in
the rollout. :class:`~activeid.modules.loss.IdentificationLoss` replays a stored ``(N, T)``
sequence in recurrent mode from the stored start state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.modules import GRUModule

from activeid import keys as K
from activeid.descriptions import (
    GENERAL_DESCRIPTION_DIM,
    GENERAL_NORMALIZER,
    JOINT_DESCRIPTION_DIM,
    JOINT_NORMALIZER,
)

from .batching import run_joint_groups
from .urma import (
    JointDecoder,
    JointEncoder,
    KeySet,
    check_input_widths,
    input_widths,
    mlp,
)

__all__ = [
    "IdentificationNet",
    "IdentifierKeys",
    "make_identifier",
    "predictions_to_physical",
]


@dataclass(frozen=True)
class IdentifierKeys(KeySet):
    """TensorDict keys read and written by :class:`IdentificationNet` (defaults: ``activeid.keys``).

    Attributes:
        joint_description: ``(N, J, Dj)`` nominal joint descriptions (input).
        joint_state: ``(N, J, Sj)`` joint states (input).
        joint_mask: ``(N, J)`` bool joint mask (input).
        general_state: ``(N, So)`` general state (input).
        general_description: ``(N, Dg)`` nominal general description (input).
        hidden: ``(N, L, H)`` GRU state (input; the output goes to ``("next", hidden)``).
        pred_joint: ``(N, J, Dj)`` normalized joint prediction (output).
        pred_general: ``(N, Dg)`` normalized general prediction (output).
        embedding: Intermediate GRU input (not kept in the output).
        joint_latent: Intermediate per-joint state latent (not kept in the output).
        core: Intermediate GRU output (not kept in the output).
    """

    joint_description: NestedKey = K.NOMINAL_JOINT_DESCRIPTION
    joint_state: NestedKey = K.JOINT_STATE
    joint_mask: NestedKey = K.JOINT_MASK
    general_state: NestedKey = K.GENERAL_STATE
    general_description: NestedKey = K.NOMINAL_GENERAL_DESCRIPTION
    hidden: NestedKey = K.IDENTIFIER_HIDDEN
    pred_joint: NestedKey = K.PRED_JOINT
    pred_general: NestedKey = K.PRED_GENERAL
    # Top-level private keys: an intermediate nested under "identifier" would be carried into the
    # output with the whole sub-tensordict of the prediction keys.
    embedding: NestedKey = "_identifier_embedding"
    joint_latent: NestedKey = "_identifier_joint_latent"
    core: NestedKey = "_identifier_core"


class _Encoder(nn.Module):
    """Per-step URMA encoder: pooled joints plus general inputs -> GRU input embedding."""

    def __init__(
        self,
        joint_description_dim: int,
        joint_state_dim: int,
        general_state_dim: int,
        general_description_dim: int,
        num_slots: int,
        latent_dim: int,
        encoder_hidden: int | None,
        embed_dim: int,
        state_in_attention: bool,
        tau_min: float,
    ) -> None:
        super().__init__()
        self.joints = JointEncoder(
            joint_description_dim,
            joint_state_dim,
            num_slots,
            latent_dim,
            encoder_hidden,
            state_in_attention,
            tau_min,
        )
        self.widths = input_widths(
            joint_description_dim, joint_state_dim, general_state_dim, general_description_dim
        )
        in_dim = self.joints.output_dim + general_state_dim + general_description_dim
        # Linear -> LayerNorm -> ELU, as the GRU input layer of the author's PPO-GRU.
        self.embed = mlp(in_dim, (), embed_dim, out_gain=2.0**0.5)
        self.embed_norm = nn.Sequential(nn.LayerNorm(embed_dim), nn.ELU())

    def forward(
        self,
        joint_description: torch.Tensor,
        joint_state: torch.Tensor,
        joint_mask: torch.Tensor,
        general_state: torch.Tensor,
        general_description: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        args = (joint_description, joint_state, joint_mask, general_state, general_description)
        check_input_widths("IdentificationNet", self.widths, args)
        grouped = run_joint_groups(self.forward, joint_mask, args, (0, 1, 2), (None, 0.0))
        if grouped is not None:
            return grouped
        pooled, _, latent = self.joints(joint_description, joint_state, joint_mask)
        x = self.embed(torch.cat([pooled, general_state, general_description], -1))
        return self.embed_norm(x), latent


class _Heads(nn.Module):
    """GRU output -> normalized joint (URMA decoder) and general (MLP) predictions."""

    def __init__(
        self,
        hidden_size: int,
        joint_description_dim: int,
        general_description_dim: int,
        latent_dim: int,
        decoder_hidden: int,
        general_hidden: Sequence[int],
        residual: bool,
    ) -> None:
        super().__init__()
        self.residual = residual
        self.core_norm = nn.Sequential(nn.LayerNorm(hidden_size), nn.ELU())
        self.joint = JointDecoder(
            hidden_size,
            joint_description_dim,
            joint_description_dim,
            latent_dim,
            decoder_hidden,
            out_gain=0.01,
        )
        self.general = mlp(hidden_size, general_hidden, general_description_dim, out_gain=0.01)

    def forward(
        self,
        core: torch.Tensor,
        joint_description: torch.Tensor,
        joint_mask: torch.Tensor,
        joint_latent: torch.Tensor,
        general_description: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        args = (core, joint_description, joint_mask, joint_latent, general_description)
        grouped = run_joint_groups(self.forward, joint_mask, args, (1, 2, 3), (0.0, None))
        if grouped is not None:
            return grouped
        core = self.core_norm(core)
        pred_joint, _ = self.joint(core, joint_description, joint_mask, joint_latent)
        pred_general = self.general(core)
        if self.residual:
            pred_joint = pred_joint + torch.where(joint_mask.unsqueeze(-1), joint_description, 0.0)
            pred_general = pred_general + general_description
        return pred_joint, pred_general


class _ResetHidden(TensorDictModuleBase):
    """Zero the stored GRU state where ``is_init`` is set, in every mode.

    TorchRL's ``GRUModule`` zeroes it in single-step mode but, in recurrent mode, restarts each
    trajectory segment from the state *stored* at its ``is_init`` step. Collected data stores zeros
    there (the primer resets them), but zeroing here makes both modes agree on any data.
    """

    def __init__(self, hidden_key: NestedKey) -> None:
        super().__init__()
        self.hidden_key = hidden_key
        self.in_keys = [hidden_key, K.IS_INIT]
        self.out_keys = [hidden_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        hidden = tensordict.get(self.hidden_key, None)
        is_init = tensordict.get(K.IS_INIT, None)
        if is_init is None:  # the GRU needs it too: say how to get it
            raise KeyError(
                f"the identifier's input has no {K.IS_INIT!r} entry, which says where episodes "
                "start (the GRU state restarts there): step the env inside a TransformedEnv with "
                "torchrl.envs.InitTracker() and the identifier's make_tensordict_primer(); the "
                f"input holds {sorted(map(str, tensordict.keys()))}"
            )
        if hidden is not None:
            reset = is_init.reshape(*is_init.shape[:-1], 1, 1)
            tensordict.set(self.hidden_key, torch.where(reset, 0.0, hidden))
        return tensordict


class IdentificationNet(TensorDictSequential):
    """History-augmented URMA that predicts the true embodiment (normalized descriptions).

    A :class:`~tensordict.nn.TensorDictSequential` of encoder -> ``GRUModule`` -> heads. It reads
    the observation keys, ``is_init`` and the GRU state ``keys.hidden``; it writes
    ``keys.pred_joint`` ``(..., J, Dj)``, ``keys.pred_general`` ``(..., Dg)`` and
    ``("next", keys.hidden)`` ``(..., L, H)``. Single-step by default; inside
    ``torchrl.modules.set_recurrent_mode(True)`` (which every TorchRL ``LossModule.forward`` sets)
    it runs over the last batch dimension as time.

    Args:
        joint_description_dim: ``Dj``.
        joint_state_dim: ``Sj``.
        general_state_dim: ``So``.
        general_description_dim: ``Dg``.
        num_slots: Encoder latent slots ``S``.
        latent_dim: Encoder state latent width ``L``.
        encoder_hidden: Hidden width of the encoder's attention MLP (default ``num_slots``).
        embed_dim: GRU input width.
        hidden_size: GRU hidden width ``H``.
        num_layers: GRU layers.
        decoder_hidden: Width of the joint head's description latent and hidden layer.
        general_hidden: Hidden widths of the general head MLP.
        state_in_attention: URMAv2 attention on ``[description, state]`` (True) or v1 (False).
        tau_min: Lower bound of the encoder's softmax temperature.
        residual: Predict a correction to the nominal description (True) or the description itself.
        recurrent_backend: ``GRUModule`` backend in recurrent mode (``"pad"``, ``"scan"`` or
            ``"auto"``).
        keys: Key overrides (:class:`IdentifierKeys` or a mapping of its field names).
    """

    def __init__(
        self,
        *,
        joint_description_dim: int = JOINT_DESCRIPTION_DIM,
        joint_state_dim: int = K.JOINT_STATE_DIM,
        general_state_dim: int = K.GENERAL_STATE_DIM,
        general_description_dim: int = GENERAL_DESCRIPTION_DIM,
        num_slots: int = 64,
        latent_dim: int = 4,
        encoder_hidden: int | None = None,
        embed_dim: int = 128,
        hidden_size: int = 128,
        num_layers: int = 1,
        decoder_hidden: int = 64,
        general_hidden: Sequence[int] = (128,),
        state_in_attention: bool = True,
        tau_min: float = 0.025,
        residual: bool = True,
        recurrent_backend: Literal["auto", "pad", "scan"] = "pad",
        keys: IdentifierKeys | Mapping[str, NestedKey] | None = None,
    ) -> None:
        k = IdentifierKeys.make(keys)
        observations = [
            k.joint_description,
            k.joint_state,
            k.joint_mask,
            k.general_state,
            k.general_description,
        ]
        encoder = TensorDictModule(
            _Encoder(
                joint_description_dim,
                joint_state_dim,
                general_state_dim,
                general_description_dim,
                num_slots,
                latent_dim,
                encoder_hidden,
                embed_dim,
                state_in_attention,
                tau_min,
            ),
            in_keys=observations,
            out_keys=[k.embedding, k.joint_latent],
        )
        gru = GRUModule(
            input_size=embed_dim,
            hidden_size=hidden_size,
            num_layers=num_layers,
            recurrent_backend=recurrent_backend,
            in_keys=[k.embedding, k.hidden, K.IS_INIT],
            out_keys=[k.core, unravel_key(("next", k.hidden))],
        )
        heads = TensorDictModule(
            _Heads(
                hidden_size,
                joint_description_dim,
                general_description_dim,
                latent_dim,
                decoder_hidden,
                general_hidden,
                residual,
            ),
            in_keys=[
                k.core,
                k.joint_description,
                k.joint_mask,
                k.joint_latent,
                k.general_description,
            ],
            out_keys=[k.pred_joint, k.pred_general],
        )
        super().__init__(
            encoder,
            _ResetHidden(k.hidden),
            gru,
            heads,
            selected_out_keys=[k.pred_joint, k.pred_general, unravel_key(("next", k.hidden))],
        )
        self.keys = k
        self.hidden_size = hidden_size
        self.num_layers = num_layers

    @property
    def gru(self) -> GRUModule:
        """The wrapped :class:`~torchrl.modules.GRUModule`."""
        return self.module[2]

    def state_update_module(self) -> TensorDictSequential:
        """The encoder and GRU of this net without its heads, sharing its parameters.

        It reads the same inputs and writes only ``("next", keys.hidden)``: the module to run at
        every rollout step when the predictions are recomputed afterwards (e.g. by
        :class:`~activeid.modules.IdentificationReward`, which steps the identifier once more on the
        ``"next"`` observations from the stored state), so that the per-joint head, the costliest
        part of a step, is not evaluated twice.
        """
        return TensorDictSequential(
            *self.module[:3], selected_out_keys=[unravel_key(("next", self.keys.hidden))]
        )

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The env transform that adds (and resets to zero) the GRU state ``keys.hidden``.

        Returns:
            A :class:`HiddenStatePrimer` for ``(L, H)`` per env.
        """
        shape = (self.num_layers, self.hidden_size)
        return HiddenStatePrimer({self.keys.hidden: Unbounded(shape=shape)}, expand_specs=True)


class HiddenStatePrimer(TensorDictPrimer):
    """The identifier's GRU-state primer: zeroes the state at ``reset()``, but leaves it as it is
    at an env's own resets (TorchRL's native auto-reset, e.g. ``LeggedEnv`` with ``auto_reset``).

    The identifier zeroes the state wherever ``is_init`` is set, which the auto-reset sets, so
    the primer's zeroing is not needed there; TorchRL's would read the reset mask on the host at
    every step.
    """

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return tensordict_reset


def predictions_to_physical(
    pred_joint: torch.Tensor,
    pred_general: torch.Tensor,
    joint_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Convert normalized predictions to physical (SI) units.

    Args:
        pred_joint: ``(..., J, Dj)`` normalized joint prediction.
        pred_general: ``(..., Dg)`` normalized general prediction.
        joint_mask: ``(..., J)`` bool; padded joints are set to 0 when given.

    Returns:
        ``(..., J, Dj)`` and ``(..., Dg)`` in the units of :data:`activeid.descriptions.JOINT_UNITS`
        and :data:`activeid.descriptions.GENERAL_UNITS`.
    """
    joint = JOINT_NORMALIZER.denormalize(pred_joint)
    if joint_mask is not None:
        joint = torch.where(joint_mask.unsqueeze(-1), joint, 0.0)
    return joint, GENERAL_NORMALIZER.denormalize(pred_general)


def make_identifier(
    *, keys: IdentifierKeys | Mapping[str, NestedKey] | None = None, **kwargs: Any
) -> IdentificationNet:
    """Build an :class:`IdentificationNet`.

    Args:
        keys: Key overrides (:class:`IdentifierKeys` or a mapping of its field names).
        **kwargs: Other arguments of :class:`IdentificationNet`.

    Returns:
        The identifier (single-step mode; see :class:`IdentificationNet` for recurrent use).
    """
    return IdentificationNet(keys=keys, **kwargs)
