"""The scene encoder P_e with its embedders: the part pre-training hands to fine-tuning.

Both :class:`~decamp.model.pretrain.DecampPretrain` and
:class:`~decamp.model.forecast.MultiWorldForecaster` hold one :class:`SceneEncoder` as
their ``encoder`` attribute, so its state-dict keys (prefix ``encoder.``) are identical in
both and ``forecaster.encoder.load_state_dict(encoder_state(pretrain.state_dict()))`` is
strict-exact.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from decamp.data.batch import SceneBatch
from decamp.model.embedders import (
    LANE_FEATURES,
    TRAJECTORY_FEATURES,
    AnchorEmbedding,
    LanePointNet,
    TokenKind,
    TrajectoryFPN,
    TypeEmbedding,
)
from decamp.model.inputs import EncoderInputs, PackedTokens, SceneAnchors, encoder_inputs
from decamp.model.layers import TransformerStack, cast_bias, init_weights
from decamp.params import ModelParams

ENCODER_PREFIX = "encoder."
#: Prefix DistributedDataParallel adds to a wrapped model's keys.
DDP_PREFIX = "module."
#: Default embedder widths as a fraction of ``model.dim`` (the FPN runs at every step of
#: every token, so it is the embedders' cost knob).
EMBEDDER_WIDTH_DIVISOR = 2


@dataclass(frozen=True)
class SceneEncoding:
    """Output of :meth:`SceneEncoder.forward` (history and lane tokens, fine-tuning order).

    Attributes:
        tokens: (B, N + L, D) Z_e; agents first, then lanes.
        valid: (B, N + L) bool, the token is present and has at least one valid step.
        anchors: the tokens' anchor poses.
    """

    tokens: Tensor
    valid: Tensor
    anchors: SceneAnchors


class SceneEncoder(nn.Module):
    """Embedders (trajectory FPN, lane PointNet, anchor PE, type) + transformer stack P_e.

    Args:
        params: model sizes (``model.*``).
        trajectory_width: channels of the trajectory FPN; default ``dim // 2``.
        lane_width: channels of the lane PointNet; default ``dim // 2``.
    """

    def __init__(
        self,
        params: ModelParams,
        trajectory_width: int | None = None,
        lane_width: int | None = None,
    ):
        super().__init__()
        D = params.dim
        default_width = max(D // EMBEDDER_WIDTH_DIVISOR, 1)
        self.dim = D
        self.trajectory = TrajectoryFPN(TRAJECTORY_FEATURES, trajectory_width or default_width, D)
        self.lane = LanePointNet(LANE_FEATURES, lane_width or default_width, D)
        self.anchor = AnchorEmbedding(D)
        self.types = TypeEmbedding(D)
        self.transformer = TransformerStack(
            D, params.heads, params.encoder_depth, params.mlp_ratio, params.dropout
        )
        self.apply(init_weights)

    # -- priors: what every token (and every mask query) knows of itself -----------------

    def priors(
        self,
        pose: Tensor,
        agent_type: Tensor,
        lane_type: Tensor,
        agent_kinds: tuple[TokenKind, ...] = (TokenKind.HISTORY,),
    ) -> Tensor:
        """PE(anchor) + type + kind of every token: the agents once per kind of
        ``agent_kinds`` (history, or history then future), then the lanes.

        Args:
            pose: (B · (N + L), ANCHOR_FEATURES) the anchors' pose features, agents then
                lanes (:func:`~decamp.model.embedders.anchor_pose`).
            agent_type: (B, N) int64 codes into OBJECT_TYPES.
            lane_type: (B, L) int64 codes into LANE_TYPES.
            agent_kinds: the agent token kinds, in sequence order.

        Returns:
            (B, len(agent_kinds) · N + L, D).
        """
        B, N = agent_type.shape
        L = lane_type.shape[1]
        pe = self.anchor(pose).view(B, N + L, self.dim)  # one embedder call for every anchor
        kind = self.types.kind.weight
        agents = pe[:, :N] + self.types.object_type(agent_type)
        parts = [agents + kind[k] for k in agent_kinds]
        parts.append(pe[:, N:] + self.types.lane_type(lane_type) + kind[TokenKind.LANE])
        return torch.cat(parts, dim=1)

    # -- content embedders ---------------------------------------------------------------

    def embed_trajectories(self, tokens: PackedTokens, lead: tuple[int, ...]) -> Tensor:
        """FPN of the packed trajectory tokens of a ``lead``-shaped token axis → (*lead, D)."""
        return _packed(self.trajectory, tokens, lead, self.dim)

    def embed_lanes(self, tokens: PackedTokens, lead: tuple[int, ...]) -> Tensor:
        """PointNet of the packed lane tokens of a ``lead``-shaped token axis → (*lead, D)."""
        return _packed(self.lane, tokens, lead, self.dim)

    def _content(self, inputs: EncoderInputs, B: int, N: int, L: int) -> Tensor:
        """(B, N + L, D) content embeddings of the history and lane tokens.

        The packed tokens of both are written straight into one zero token sequence at
        their ``sequence_rows``: the values of :func:`_packed` of each and a ``cat``, in
        fewer calls. Without ``sequence_rows`` (a compiled step's unpacked tokens), that
        ``cat``.
        """
        history, lanes = inputs.history, inputs.lanes
        if history.sequence_rows is None or lanes.sequence_rows is None:
            agents = self.embed_trajectories(history, (B, N))
            return torch.cat([agents, self.embed_lanes(lanes, (B, L))], dim=1)
        out = history.features.new_zeros(B * (N + L), self.dim)
        out = _embed_into(out, self.trajectory, history, history.sequence_rows)
        out = _embed_into(out, self.lane, lanes, lanes.sequence_rows)
        return out.view(B, N + L, self.dim)

    def encode(self, tokens: Tensor, key_valid: Tensor, bias: Tensor | None = None) -> Tensor:
        """P_e: (B, S, D) tokens, (B, S) bool attendable keys (optional (B, 1, 1, S) bias of
        them, :func:`~decamp.model.layers.attention_bias`) → (B, S, D)."""
        return self.transformer(tokens, key_valid, bias)

    # -- fine-tuning / inference entry point ----------------------------------------------

    def forward(self, batch: SceneBatch) -> SceneEncoding:
        """Encode the history and lane tokens of ``batch`` (no future, no masks): eq. 13.

        Args:
            batch: padded scenes; only steps ``< HISTORY_STEPS`` of the agents are read,
                through :func:`~decamp.model.inputs.encoder_inputs` (the loader's when the
                batch carries them).

        Returns:
            The scene encoding Z_e, agents first then lanes.
        """
        B, N = batch.agent_type.shape
        L = batch.lane_type.shape[1]
        inputs = encoder_inputs(batch)
        priors = self.priors(inputs.pose, batch.agent_type, batch.lane_type)
        tokens = self._content(inputs, B, N, L) + priors
        bias = cast_bias(inputs.bias, tokens)
        return SceneEncoding(self.encode(tokens, inputs.valid, bias), inputs.valid, inputs.anchors)


def _packed(embedder: nn.Module, tokens: PackedTokens, lead: tuple[int, ...], dim: int) -> Tensor:
    """Run a token embedder on the tokens with at least one valid step only.

    Both embedders map a token without valid steps to zeros, so leaving the padding rows
    and empty views out (about a third of a padded batch) changes no value, only the cost.
    The rows come from the loader (:func:`~decamp.model.inputs.pack_tokens`); a compiled
    step's tokens have no rows and are embedded all.

    Args:
        embedder: ``(R, F, T), (R, T) → (R, D)``.
        tokens: the packed tokens of a token axis of shape ``lead``.

    Returns:
        (*lead, D).
    """
    if tokens.rows is None:
        return embedder(tokens.features, tokens.valid).view(*lead, dim)
    out = tokens.features.new_zeros(math.prod(lead), dim)
    return _embed_into(out, embedder, tokens, tokens.rows).view(*lead, dim)


def _embed_into(out: Tensor, embedder: nn.Module, tokens: PackedTokens, rows: Tensor) -> Tensor:
    """``out`` (M, D) with the embedder's output of the packed ``tokens`` at ``rows`` (R,).

    Packed tokens have a valid step each, so the embedders' guards of empty tokens, which
    are identities then, are left out (``all_valid``).
    """
    if not tokens.valid.shape[0]:
        return out
    embedded = embedder(tokens.features, tokens.valid, all_valid=True)
    return out.index_copy(0, rows, embedded.to(out.dtype))


def encoder_state(model_state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The :class:`SceneEncoder` part of a model's state dict, prefix stripped.

    Accepts the state dict of a DecampPretrain or a MultiWorldForecaster, bare or wrapped by
    DistributedDataParallel (keys ``module.encoder.*``).

    Raises:
        KeyError: no ``encoder.`` key in the state dict.
    """
    out: dict[str, Tensor] = {}
    for key, value in model_state_dict.items():
        bare = key.removeprefix(DDP_PREFIX)
        if bare.startswith(ENCODER_PREFIX):
            out[bare.removeprefix(ENCODER_PREFIX)] = value
    if not out:
        raise KeyError(
            f"state dict has no '{ENCODER_PREFIX}*' keys (first keys: {list(model_state_dict)[:3]})"
        )
    return out
