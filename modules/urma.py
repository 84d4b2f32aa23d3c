"""URMA networks: joint encoder, universal decoder, policy and critic, and their TorchRL wrappers.

URMA (Unified Robot Morphology Architecture; Bohlinger et al., "One Policy to Run Them All", CoRL
2024; URMAv2: Bohlinger and Peters, "Multi-Embodiment Locomotion at Scale with Extreme Embodiment
Randomization", arXiv:2509.02815) reads a variable number of joints, each with its
description and state, and pools them into a fixed-size latent:

* **Joint encoder** (:class:`JointEncoder`): per joint, an attention MLP (Linear -> LayerNorm -> ELU
  -> Linear -> tanh) on ``[description, state]`` (URMAv2: the state also enters the attention)
  gives logits over ``num_slots`` latent slots. A softmax over the *slots* (the feature axis, not
  the joints) with a learned temperature ``tau = exp(p) + tau_min`` (init 1) weights, by outer
  product, the joint's state latent (Linear -> ELU). The products are summed over the joints that
  exist (padded joints contribute exactly 0), which gives ``num_slots * latent_dim`` values for any
  number of joints.
* **Core** (:func:`mlp`): the pooled latent with the general state and general description,
  through Linear -> LayerNorm -> ELU -> Linear -> ELU -> ... -> Linear.
* **Universal decoder** (:class:`JointDecoder`): the URMA *v1* per-joint decoder. Each joint's
  description goes through an MLP ("description latent"); ``[core, stop_grad(state latent),
  description latent]`` goes through a shared MLP to that joint's output. We use v1 rather than the
  v2 dot product ``<core, attention_j>`` because the identifier needs ``Dj`` outputs per joint from
  the same kind of decoder (a dot product gives one scalar per core vector), and because the
  per-joint log-std head of PPO reads the description latent that only v1 has.

Because every per-joint computation is shared across joints and pooling is a sum, permuting the
joints together with their descriptions permutes the outputs (tested).

The policy's action distribution is a :class:`MaskedTanhNormal` (actions in ``[-1, 1]``, like the
env's action space) or a :class:`MaskedNormal` (the env must clip). Both sum the log-probability
over the real joints only and return exactly 0 at padded joints, so padding never changes the PPO
ratio or entropy.

Out of scope: feet encoders (the reference uses a second encoder for feet; our observation
contract has none yet), observation normalization, and anything env-specific. Modules read keys
given as configuration (:class:`URMAKeys`, defaults from :mod:`activeid.keys`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.utils import NestedKey
from torch import distributions as D
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import ProbabilisticActor, ValueOperator

from activeid import keys as K
from activeid.descriptions import GENERAL_DESCRIPTION_DIM, JOINT_DESCRIPTION_DIM

from .batching import run_joint_groups

__all__ = [
    "JointDecoder",
    "JointEncoder",
    "MaskedNormal",
    "MaskedTanhNormal",
    "URMA",
    "URMACritic",
    "URMAKeys",
    "make_urma_actor",
    "make_urma_critic",
    "mlp",
]


def _orthogonal_(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def _compact_repeats(x: torch.Tensor, trailing: int) -> torch.Tensor:
    """``x`` with each leading dimension along which it only repeats (stride 0: an expanded view,
    e.g. an episode's description over its time steps) narrowed to size 1; the last ``trailing``
    dimensions are kept. A row-wise function of the result, combined with per-step tensors by
    broadcasting, equals the function of ``x`` but is computed once per distinct row."""
    for dim in range(x.dim() - trailing):
        if x.stride(dim) == 0 and x.shape[dim] > 1:
            x = x.narrow(dim, 0, 1)
    return x


def mlp(
    in_dim: int,
    hidden_dims: Sequence[int],
    out_dim: int,
    *,
    out_gain: float = 1.0,
    out_activation: bool = False,
) -> nn.Sequential:
    """URMA-style MLP: Linear -> LayerNorm -> ELU, then Linear -> ELU per hidden layer, then Linear.

    LayerNorm only follows the first layer, as in the reference networks. Hidden layers use
    orthogonal init with gain sqrt(2); the output layer uses ``out_gain``.

    Args:
        in_dim: Input width.
        hidden_dims: Widths of the hidden layers (may be empty: a single Linear).
        out_dim: Output width.
        out_gain: Orthogonal init gain of the output layer.
        out_activation: Append an ELU after the output layer.

    Returns:
        The network, mapping ``(..., in_dim)`` to ``(..., out_dim)``.
    """
    layers: list[nn.Module] = []
    width = in_dim
    for i, hidden in enumerate(hidden_dims):
        layers.append(_orthogonal_(nn.Linear(width, hidden), math.sqrt(2.0)))
        if i == 0:
            layers.append(nn.LayerNorm(hidden))
        layers.append(nn.ELU())
        width = hidden
    layers.append(_orthogonal_(nn.Linear(width, out_dim), out_gain))
    if out_activation:
        layers.append(nn.ELU())
    return nn.Sequential(*layers)


def input_widths(
    joint_description_dim: int,
    joint_state_dim: int,
    general_state_dim: int,
    general_description_dim: int,
) -> dict[str, int]:
    """The last-dimension widths a URMA network was built for, by input (in its ``forward``'s
    order; the joint mask has none), for :func:`check_input_widths`."""
    return {
        "joint_description": joint_description_dim,
        "joint_state": joint_state_dim,
        "joint_mask": 0,
        "general_state": general_state_dim,
        "general_description": general_description_dim,
    }


def check_input_widths(
    owner: str, widths: dict[str, int], inputs: Sequence[torch.Tensor | None]
) -> None:
    """A ValueError naming the first input (of ``inputs``, in :func:`input_widths`' order) whose
    last dimension is not the width ``owner`` was built for, and the argument that sets it: a
    matrix-product shape error deep inside the network would name neither."""
    for (name, width), tensor in zip(widths.items(), inputs, strict=False):
        if width and tensor is not None and tensor.shape[-1] != width:
            arg = f"{name.removeprefix('true_')}_dim"  # the true descriptions share the widths
            raise ValueError(
                f"{owner} was built for {name} of width {width} ({arg}={width}), but its "
                f"{name} input has shape {tuple(tensor.shape)}: build it with "
                f"{arg}={tensor.shape[-1]}, or check which entry is read as {name}"
            )


class JointEncoder(nn.Module):
    """URMA joint encoder: attention over latent slots, pooled over the joints that exist.

    Args:
        description_dim: Width ``Dj`` of a joint description (all description inputs, concatenated).
        state_dim: Width ``Sj`` of a joint state.
        num_slots: Number of latent slots ``S`` (softmax width).
        latent_dim: Width ``L`` of a joint's state latent.
        hidden_dim: Hidden width of the attention MLP (default: ``num_slots``).
        state_in_attention: URMAv2 (True): the attention reads ``[description, state]``; URMAv1
            (False): the description only.
        tau_min: Lower bound of the softmax temperature.
        tau_init: Initial temperature (must exceed ``tau_min``).
    """

    def __init__(
        self,
        description_dim: int,
        state_dim: int,
        num_slots: int = 64,
        latent_dim: int = 4,
        hidden_dim: int | None = None,
        state_in_attention: bool = True,
        tau_min: float = 0.025,
        tau_init: float = 1.0,
    ) -> None:
        super().__init__()
        if tau_init <= tau_min:
            raise ValueError(f"tau_init ({tau_init}) must exceed tau_min ({tau_min}).")
        hidden_dim = num_slots if hidden_dim is None else hidden_dim
        self.state_in_attention = state_in_attention
        self.num_slots = num_slots
        self.latent_dim = latent_dim
        self.tau_min = tau_min
        attention_in = description_dim + (state_dim if state_in_attention else 0)
        self.attention = nn.Sequential(
            _orthogonal_(nn.Linear(attention_in, hidden_dim), math.sqrt(2.0)),
            nn.LayerNorm(hidden_dim),
            nn.ELU(),
            _orthogonal_(nn.Linear(hidden_dim, num_slots), 1.0),
            nn.Tanh(),
        )
        self.state_latent = nn.Sequential(
            _orthogonal_(nn.Linear(state_dim, latent_dim), math.sqrt(2.0)), nn.ELU()
        )
        self.log_tau = nn.Parameter(torch.tensor(math.log(tau_init - tau_min)))

    @property
    def output_dim(self) -> int:
        """Width ``S * L`` of the pooled latent."""
        return self.num_slots * self.latent_dim

    @property
    def temperature(self) -> torch.Tensor:
        """The softmax temperature ``exp(p) + tau_min`` (a 0-d tensor)."""
        return self.log_tau.exp() + self.tau_min

    def forward(
        self, description: torch.Tensor, state: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Encode and pool the joints.

        Args:
            description: ``(..., J, Dj)`` joint descriptions.
            state: ``(..., J, Sj)`` joint states.
            mask: ``(..., J)`` bool, True where the joint exists.

        Returns:
            ``pooled`` ``(..., S * L)``, ``attention`` ``(..., J, S)`` and ``state_latent``
            ``(..., J, L)``; the last two are exactly 0 at padded joints.
        """
        # Padded rows are zeroed on the way in and on the way out (torch.where, not a product): they
        # then contribute exactly 0, and even non-finite padding cannot leak NaN into gradients.
        joint_mask = _compact_repeats(mask, 1).unsqueeze(-1)
        description = torch.where(joint_mask, _compact_repeats(description, 2), 0.0)
        state = torch.where(joint_mask, state, 0.0)
        first = self.attention[0]
        if self.state_in_attention:
            # The first Linear on [description, state], as two products: the description's share
            # is computed once for descriptions that repeat over time (see _compact_repeats).
            width = description.shape[-1]
            hidden = F.linear(description, first.weight[:, :width]) + F.linear(
                state, first.weight[:, width:], first.bias
            )
        else:
            hidden = first(description)
        logits = self.attention[1:](hidden)  # in [-1, 1]: the MLP ends with a tanh
        attention = torch.softmax(logits / self.temperature, dim=-1)
        latent = torch.where(joint_mask, self.state_latent(state), 0.0)
        # Padded joints' latents are 0, so their (finite) attention adds exactly 0 to the pool; the
        # attention is zeroed there for the caller only, outside the pooled sum's autograd inputs.
        pooled = torch.einsum("...js,...jl->...sl", attention, latent).flatten(-2)
        attention = torch.where(joint_mask, attention, 0.0)
        return pooled, attention.expand(*latent.shape[:-1], attention.shape[-1]), latent


class JointDecoder(nn.Module):
    """URMA v1 universal decoder: one output vector per joint, from the core and its description.

    Args:
        core_dim: Width ``C`` of the core vector.
        description_dim: Width ``Dj`` of a joint description.
        out_dim: Output width per joint.
        state_latent_dim: Width ``L`` of the joint's state latent appended to the decoder input
            (with a stop-gradient, as in the reference); 0 disables it.
        hidden_dim: Width of the description latent and of the decoder's hidden layer.
        out_gain: Orthogonal init gain of the output layer (0.01 gives near-zero initial outputs).
    """

    def __init__(
        self,
        core_dim: int,
        description_dim: int,
        out_dim: int,
        state_latent_dim: int = 0,
        hidden_dim: int = 64,
        out_gain: float = 0.01,
    ) -> None:
        super().__init__()
        self.state_latent_dim = state_latent_dim
        self.description_latent = mlp(description_dim, (hidden_dim,), hidden_dim)
        # The first layer on [core, state latent, description latent] is split in two Linears: the
        # same function, but the core's share is computed once per env instead of once per joint
        # and the (..., J, C + L + H) concatenation is never materialized.
        self.core_in = _orthogonal_(nn.Linear(core_dim, hidden_dim), math.sqrt(2.0))
        self.joint_in = nn.Linear(state_latent_dim + hidden_dim, hidden_dim, bias=False)
        nn.init.orthogonal_(self.joint_in.weight, math.sqrt(2.0))
        self.head = nn.Sequential(
            nn.LayerNorm(hidden_dim),
            nn.ELU(),
            _orthogonal_(nn.Linear(hidden_dim, out_dim), out_gain),
        )

    def forward(
        self,
        core: torch.Tensor,
        description: torch.Tensor,
        mask: torch.Tensor,
        state_latent: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode one vector per joint.

        Args:
            core: ``(..., C)`` core vector.
            description: ``(..., J, Dj)`` joint descriptions.
            mask: ``(..., J)`` bool, True where the joint exists.
            state_latent: ``(..., J, L)`` joint state latents (required if ``state_latent_dim``
                is positive).

        Returns:
            ``out`` ``(..., J, out_dim)`` (0 at padded joints) and the description latent
            ``(..., J, hidden_dim)``.
        """
        # Descriptions that repeat over time (expanded views) go through the description MLP once
        # per distinct row; the sum below broadcasts them over the steps (see _compact_repeats).
        description = torch.where(
            _compact_repeats(mask, 1).unsqueeze(-1), _compact_repeats(description, 2), 0.0
        )
        desc_latent = self.description_latent(description)
        # joint_in on [stop_grad(state latent), description latent], as two products.
        width = self.state_latent_dim
        hidden = self.core_in(core).unsqueeze(-2) + F.linear(
            desc_latent, self.joint_in.weight[:, width:]
        )
        if width:
            if state_latent is None:
                raise ValueError(
                    "JointDecoder was built with state_latent_dim > 0: pass state_latent."
                )
            hidden = hidden + F.linear(state_latent.detach(), self.joint_in.weight[:, :width])
        out = self.head(hidden)
        out = torch.where(mask.unsqueeze(-1), out, 0.0)
        return out, desc_latent.expand(*out.shape[:-1], desc_latent.shape[-1])


class URMA(nn.Module):
    """URMA policy network: nominal descriptions and observations -> per-joint loc and scale.

    Defaults are sized for CPU work (64 slots x 4 latent = 256 pooled values, core 256-128-64,
    decoder 64); the reference policy uses 64 x 4 and a 512-256-128 core (URMAv1) or 256 x 4 and
    a 512-256-256-256-256 core (URMAv2).

    Args:
        joint_description_dim: ``Dj``.
        joint_state_dim: ``Sj``.
        general_state_dim: ``So``.
        general_description_dim: ``Dg``.
        num_slots: Encoder latent slots ``S``.
        latent_dim: Encoder state latent width ``L``.
        encoder_hidden: Hidden width of the encoder's attention MLP (default ``num_slots``).
        core_hidden: Hidden widths of the core MLP.
        core_dim: Width of the core output.
        decoder_hidden: Width of the decoder's description latent and hidden layer.
        state_in_attention: URMAv2 attention on ``[description, state]`` (True) or v1 (False).
        tau_min: Lower bound of the encoder's softmax temperature.
        init_std: Initial action std (the bias of the log-std head).
        std_bounds: ``(min, max)`` clip of the std.
        loc_clip: The action mean is clipped to ``[-loc_clip, loc_clip]`` (pre-tanh for
            :class:`MaskedTanhNormal`: tanh(5) = 0.99991).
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
        core_hidden: Sequence[int] = (256, 128),
        core_dim: int = 64,
        decoder_hidden: int = 64,
        state_in_attention: bool = True,
        tau_min: float = 0.025,
        init_std: float = 1.0,
        std_bounds: tuple[float, float] = (1e-3, 2.0),
        loc_clip: float = 5.0,
    ) -> None:
        super().__init__()
        self.encoder = JointEncoder(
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
        core_in = self.encoder.output_dim + general_state_dim + general_description_dim
        self.core = mlp(core_in, core_hidden, core_dim)
        self.decoder = JointDecoder(
            core_dim, joint_description_dim, 1, latent_dim, decoder_hidden, out_gain=0.01
        )
        self.log_std = _orthogonal_(nn.Linear(decoder_hidden, 1), 0.1)
        nn.init.constant_(self.log_std.bias, math.log(init_std))
        self.log_std_bounds = (math.log(std_bounds[0]), math.log(std_bounds[1]))
        self.loc_clip = loc_clip

    def forward(
        self,
        joint_description: torch.Tensor,
        joint_state: torch.Tensor,
        joint_mask: torch.Tensor,
        general_state: torch.Tensor,
        general_description: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-joint action distribution parameters.

        Args:
            joint_description: ``(..., J, Dj)`` nominal joint descriptions.
            joint_state: ``(..., J, Sj)`` joint states.
            joint_mask: ``(..., J)`` bool, True where the joint exists.
            general_state: ``(..., So)`` general state.
            general_description: ``(..., Dg)`` nominal general description.

        Returns:
            ``loc`` ``(..., J)`` (0 at padded joints) and ``scale`` ``(..., J)`` (1 at padded
            joints).
        """
        args = (joint_description, joint_state, joint_mask, general_state, general_description)
        check_input_widths("URMA", self.widths, args)
        grouped = run_joint_groups(self.forward, joint_mask, args, (0, 1, 2), (0.0, 1.0))
        if grouped is not None:
            return grouped
        pooled, _, latent = self.encoder(joint_description, joint_state, joint_mask)
        core = self.core(torch.cat([pooled, general_state, general_description], -1))
        loc, desc_latent = self.decoder(core, joint_description, joint_mask, latent)
        loc = loc.squeeze(-1).clamp(-self.loc_clip, self.loc_clip)
        # desc_latent may repeat over time (an expanded view): its head runs once per distinct row.
        log_std = self.log_std(_compact_repeats(desc_latent, 2)).squeeze(-1)
        log_std = log_std.clamp(*self.log_std_bounds)
        scale = torch.where(joint_mask, log_std.exp(), 1.0)
        return loc, scale


class URMACritic(nn.Module):
    """URMA value network: pooled joints plus general inputs -> a state value.

    With ``privileged=True`` it also reads the true (sampled) descriptions: the true joint
    description is concatenated to the nominal one per joint before the encoder, and the true
    general description joins the core input.

    Args:
        joint_description_dim: ``Dj``.
        joint_state_dim: ``Sj``.
        general_state_dim: ``So``.
        general_description_dim: ``Dg``.
        num_slots: Encoder latent slots ``S``.
        latent_dim: Encoder state latent width ``L``.
        encoder_hidden: Hidden width of the encoder's attention MLP (default ``num_slots``).
        core_hidden: Hidden widths of the value MLP.
        state_in_attention: URMAv2 attention on ``[description, state]`` (True) or v1 (False).
        tau_min: Lower bound of the encoder's softmax temperature.
        privileged: Also read the true descriptions.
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
        core_hidden: Sequence[int] = (256, 128),
        state_in_attention: bool = True,
        tau_min: float = 0.025,
        privileged: bool = False,
    ) -> None:
        super().__init__()
        self.privileged = privileged
        factor = 2 if privileged else 1
        self.encoder = JointEncoder(
            factor * joint_description_dim,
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
        # The true descriptions, when read, have the nominal ones' widths.
        self.widths["true_joint_description"] = joint_description_dim
        self.widths["true_general_description"] = general_description_dim
        core_in = self.encoder.output_dim + general_state_dim + factor * general_description_dim
        self.value = mlp(core_in, core_hidden, 1)

    def forward(
        self,
        joint_description: torch.Tensor,
        joint_state: torch.Tensor,
        joint_mask: torch.Tensor,
        general_state: torch.Tensor,
        general_description: torch.Tensor,
        true_joint_description: torch.Tensor | None = None,
        true_general_description: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """State value.

        Args:
            joint_description: ``(..., J, Dj)`` nominal joint descriptions.
            joint_state: ``(..., J, Sj)`` joint states.
            joint_mask: ``(..., J)`` bool, True where the joint exists.
            general_state: ``(..., So)`` general state.
            general_description: ``(..., Dg)`` nominal general description.
            true_joint_description: ``(..., J, Dj)`` true joint descriptions (privileged only).
            true_general_description: ``(..., Dg)`` true general description (privileged only).

        Returns:
            ``(..., 1)`` value.
        """
        args = (
            joint_description,
            joint_state,
            joint_mask,
            general_state,
            general_description,
            true_joint_description,
            true_general_description,
        )
        check_input_widths("URMACritic", self.widths, args)
        grouped = run_joint_groups(self.forward, joint_mask, args, (0, 1, 2, 5), (None,))
        if grouped is not None:
            return grouped
        if self.privileged:
            if true_joint_description is None or true_general_description is None:
                raise ValueError("A privileged URMACritic needs the true descriptions.")
            joint_description = torch.cat([joint_description, true_joint_description], -1)
            general_description = torch.cat([general_description, true_general_description], -1)
        pooled, _, _ = self.encoder(joint_description, joint_state, joint_mask)
        return self.value(torch.cat([pooled, general_state, general_description], -1))


class _MaskedJointDistribution(D.Distribution):
    """Independent per-joint distribution whose padded joints carry no probability mass.

    Batch shape ``(...)``, event shape ``(J,)`` (like ``Independent(..., 1)``). ``log_prob`` sums
    over the real joints only; samples are exactly 0 at padded joints.
    """

    arg_constraints: dict[str, Any] = {}
    has_rsample = True

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, mask: torch.Tensor) -> None:
        self.loc = loc
        self.scale = scale
        self.mask = mask.bool()
        super().__init__(loc.shape[:-1], loc.shape[-1:], validate_args=False)

    def _raw_rsample(self, sample_shape: torch.Size | Sequence[int]) -> torch.Tensor:
        shape = self._extended_shape(torch.Size(sample_shape))
        noise = torch.randn(shape, dtype=self.loc.dtype, device=self.loc.device)
        return self.loc + self.scale * noise

    def sample(self, sample_shape: torch.Size | Sequence[int] = ()) -> torch.Tensor:
        """Draw a sample without gradient (see :meth:`rsample`)."""
        with torch.no_grad():
            return self.rsample(sample_shape)

    def _masked_sum(self, per_joint: torch.Tensor) -> torch.Tensor:
        return torch.where(self.mask, per_joint, 0.0).sum(-1)

    def _masked_value(self, value: torch.Tensor) -> torch.Tensor:
        # Whatever is stored at padded joints (even NaN) is replaced before any arithmetic.
        return torch.where(self.mask, value, 0.0)


class MaskedNormal(_MaskedJointDistribution):
    """Per-joint Normal over real joints; padded joints are deterministic 0 with zero log-prob.

    Samples are not bounded: the env must clip actions to ``[-1, 1]`` (the log-prob is that of the
    unclipped sample, as in rsl_rl and the URMA reference).

    Args:
        loc: ``(..., J)`` means.
        scale: ``(..., J)`` standard deviations.
        mask: ``(..., J)`` bool, True where the joint exists.
    """

    def rsample(self, sample_shape: torch.Size | Sequence[int] = ()) -> torch.Tensor:
        """Reparameterized sample ``(*sample_shape, ..., J)``, 0 at padded joints."""
        return torch.where(self.mask, self._raw_rsample(sample_shape), 0.0)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Log-density ``(*sample_shape, ...)`` summed over the real joints."""
        value = self._masked_value(value)
        var = self.scale.pow(2)
        per_joint = (
            -((value - self.loc) ** 2) / (2 * var) - self.scale.log() - 0.5 * math.log(2 * math.pi)
        )
        return self._masked_sum(per_joint)

    def entropy(self) -> torch.Tensor:
        """Analytic entropy ``(...)`` summed over the real joints."""
        return self._masked_sum(0.5 + 0.5 * math.log(2 * math.pi) + self.scale.log())

    @property
    def mean(self) -> torch.Tensor:
        """``(..., J)`` mean, 0 at padded joints."""
        return torch.where(self.mask, self.loc, 0.0)

    @property
    def mode(self) -> torch.Tensor:
        """Same as :attr:`mean`."""
        return self.mean

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """Same as :attr:`mean` (TorchRL's ``DETERMINISTIC`` interaction type)."""
        return self.mean


class MaskedTanhNormal(_MaskedJointDistribution):
    """Per-joint tanh-squashed Normal on ``(-1, 1)``; padded joints are a fixed 0 with log-prob 0.

    ``log_prob`` inverts the stored action (clamped to ``±(1 - eps)``), so the value written at
    collection time and the value recomputed by the PPO loss come from the same function (we
    deliberately do not define TorchRL's ``rsample_and_log_prob``, which scores the exact pre-tanh
    draw: at saturation that differs from re-scoring the stored action and biases the PPO ratio).
    There is no closed-form entropy; TorchRL's losses then use a Monte-Carlo estimate.

    Args:
        loc: ``(..., J)`` pre-tanh means.
        scale: ``(..., J)`` pre-tanh standard deviations.
        mask: ``(..., J)`` bool, True where the joint exists.
        eps: Actions are clamped to ``±(1 - eps)`` before ``atanh``.
    """

    def __init__(
        self, loc: torch.Tensor, scale: torch.Tensor, mask: torch.Tensor, eps: float = 1e-6
    ) -> None:
        super().__init__(loc, scale, mask)
        self.eps = eps

    def rsample(self, sample_shape: torch.Size | Sequence[int] = ()) -> torch.Tensor:
        """Reparameterized sample ``(*sample_shape, ..., J)`` in ``(-1, 1)``, 0 at padded joints."""
        return torch.where(self.mask, torch.tanh(self._raw_rsample(sample_shape)), 0.0)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Log-density ``(*sample_shape, ...)`` of actions in ``(-1, 1)``, summed on real joints."""
        value = self._masked_value(value).clamp(-1.0 + self.eps, 1.0 - self.eps)
        pre = torch.atanh(value)
        normal = -((pre - self.loc) ** 2) / (2 * self.scale.pow(2)) - self.scale.log()
        normal = normal - 0.5 * math.log(2 * math.pi)
        # log |d tanh(x)/dx| = log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x)), stable in x.
        log_det = 2.0 * (math.log(2.0) - pre - nn.functional.softplus(-2.0 * pre))
        return self._masked_sum(normal - log_det)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """``tanh(loc)`` ``(..., J)``, 0 at padded joints (TorchRL's ``DETERMINISTIC`` type)."""
        return torch.where(self.mask, torch.tanh(self.loc), 0.0)

    @property
    def mode(self) -> torch.Tensor:
        """Approximated by :attr:`deterministic_sample` (exact for small scales)."""
        return self.deterministic_sample


_DISTRIBUTIONS: dict[str, type[_MaskedJointDistribution]] = {
    "tanh_normal": MaskedTanhNormal,
    "normal": MaskedNormal,
}


class KeySet:
    """Base of the modules' frozen key dataclasses: building them from defaults plus overrides."""

    @classmethod
    def make(cls, overrides: KeySet | Mapping[str, NestedKey] | None = None) -> Any:  # noqa: ANN401
        """Build keys from defaults plus overrides.

        Args:
            overrides: An instance, a mapping from field name to key, or None.

        Returns:
            The keys.

        Raises:
            ValueError: For an unknown field name (the message lists the valid ones).
        """
        if isinstance(overrides, cls):
            return overrides
        overrides = dict(overrides or {})
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = set(overrides) - valid
        if unknown:
            raise ValueError(
                f"Unknown {cls.__name__} key names {sorted(unknown)}; valid names: {sorted(valid)}."
            )
        return cls(**overrides)


@dataclass(frozen=True)
class URMAKeys(KeySet):
    """TensorDict keys read and written by the URMA actor and critic (defaults: ``activeid.keys``).

    Attributes:
        joint_description: ``(N, J, Dj)`` nominal joint descriptions.
        joint_state: ``(N, J, Sj)`` joint states.
        joint_mask: ``(N, J)`` bool joint mask.
        general_state: ``(N, So)`` general state.
        general_description: ``(N, Dg)`` nominal general description.
        true_joint_description: ``(N, J, Dj)`` true joint descriptions (privileged critic).
        true_general_description: ``(N, Dg)`` true general description (privileged critic).
        action: ``(N, J)`` action written by the actor.
        loc: ``(N, J)`` distribution location written by the actor.
        scale: ``(N, J)`` distribution scale written by the actor.
        value: ``(N, 1)`` state value written by the critic.
    """

    joint_description: NestedKey = K.NOMINAL_JOINT_DESCRIPTION
    joint_state: NestedKey = K.JOINT_STATE
    joint_mask: NestedKey = K.JOINT_MASK
    general_state: NestedKey = K.GENERAL_STATE
    general_description: NestedKey = K.NOMINAL_GENERAL_DESCRIPTION
    true_joint_description: NestedKey = K.TRUE_JOINT_DESCRIPTION
    true_general_description: NestedKey = K.TRUE_GENERAL_DESCRIPTION
    action: NestedKey = K.ACTION
    loc: NestedKey = "loc"
    scale: NestedKey = "scale"
    value: NestedKey = "state_value"

    def observation_keys(self) -> list[NestedKey]:
        """The five policy inputs, in the order of :meth:`URMA.forward`."""
        return [
            self.joint_description,
            self.joint_state,
            self.joint_mask,
            self.general_state,
            self.general_description,
        ]


def make_urma_actor(
    *,
    keys: URMAKeys | Mapping[str, NestedKey] | None = None,
    distribution: Literal["tanh_normal", "normal"] = "tanh_normal",
    action_spec: TensorSpec | None = None,
    network: URMA | None = None,
    **urma_kwargs: Any,
) -> ProbabilisticActor:
    """Build the URMA policy as a TorchRL :class:`~torchrl.modules.ProbabilisticActor`.

    The actor reads the five observation keys and writes ``loc``, ``scale``, ``action`` and the
    action's log-probability under ``action_log_prob`` (TorchRL 0.15 default with
    ``composite_lp_aggregate() == False``; for a nested action key ``(..., "action")`` it is
    ``(..., "action_log_prob")``). :class:`~torchrl.objectives.ClipPPOLoss` picks the key up from
    ``actor.log_prob_keys``. It samples by default (``InteractionType.RANDOM``); use
    ``set_interaction_type("deterministic")`` for evaluation.

    Args:
        keys: Key overrides (:class:`URMAKeys` or a mapping of its field names).
        distribution: ``"tanh_normal"`` (:class:`MaskedTanhNormal`, actions in ``(-1, 1)``) or
            ``"normal"`` (:class:`MaskedNormal`; the env must clip).
        action_spec: Optional action spec attached to the actor (not used to clip).
        network: A prebuilt :class:`URMA` (then ``urma_kwargs`` must be empty).
        **urma_kwargs: Arguments of :class:`URMA`.

    Returns:
        The actor.

    Raises:
        ValueError: For an unknown distribution name.
    """
    k = URMAKeys.make(keys)
    if distribution not in _DISTRIBUTIONS:
        raise ValueError(f"Unknown distribution {distribution!r}; valid: {sorted(_DISTRIBUTIONS)}.")
    if network is not None and urma_kwargs:
        raise ValueError("Pass either network or URMA keyword arguments, not both.")
    net = network if network is not None else URMA(**urma_kwargs)
    module = TensorDictModule(net, in_keys=k.observation_keys(), out_keys=[k.loc, k.scale])
    return ProbabilisticActor(
        module,
        in_keys={"loc": k.loc, "scale": k.scale, "mask": k.joint_mask},
        out_keys=[k.action],
        spec=action_spec,
        distribution_class=_DISTRIBUTIONS[distribution],
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


def make_urma_critic(
    *,
    keys: URMAKeys | Mapping[str, NestedKey] | None = None,
    privileged: bool = False,
    network: URMACritic | None = None,
    **critic_kwargs: Any,
) -> ValueOperator:
    """Build the URMA critic as a TorchRL :class:`~torchrl.modules.ValueOperator`.

    Args:
        keys: Key overrides (:class:`URMAKeys` or a mapping of its field names).
        privileged: Also read the true descriptions (``true_joint_description`` and
            ``true_general_description`` keys).
        network: A prebuilt :class:`URMACritic` (then ``critic_kwargs`` must be empty and its
            ``privileged`` flag is used).
        **critic_kwargs: Arguments of :class:`URMACritic` (except ``privileged``).

    Returns:
        The value operator, writing ``keys.value`` (default ``"state_value"``) of shape ``(N, 1)``.
    """
    k = URMAKeys.make(keys)
    if network is not None and critic_kwargs:
        raise ValueError("Pass either network or URMACritic keyword arguments, not both.")
    net = network if network is not None else URMACritic(privileged=privileged, **critic_kwargs)
    in_keys = k.observation_keys()
    if net.privileged:
        in_keys += [k.true_joint_description, k.true_general_description]
    return ValueOperator(net, in_keys=in_keys, out_keys=[k.value])
