"""The scene encoder P_e with its embedders: the part pre-training hands to fine-tuning.

Both :class:`~decamp.model.pretrain.DecampPretrain` and
:class:`~decamp.model.forecast.MultiWorldForecaster` hold one :class:`SceneEncoder` as
their ``encoder`` attribute, so its state-dict keys (prefix ``encoder.``) are identical in
both and ``forecaster.encoder.load_state_dict(encoder_state(pretrain.state_dict()))`` is
strict-exact.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from decamp.constants import HISTORY_STEPS
from decamp.data.batch import SceneBatch, TokenRows
from decamp.params import ModelParams
from tests.reference_model.embedders import (
    LANE_FEATURES,
    TRAJECTORY_FEATURES,
    AnchorEmbedding,
    LanePointNet,
    TokenKind,
    TrajectoryFPN,
    TypeEmbedding,
    agent_anchor,
    lane_anchor,
    lane_features,
    trajectory_features,
)
from tests.reference_model.layers import TransformerStack, init_weights

ENCODER_PREFIX = "encoder."
#: Prefix DistributedDataParallel adds to a wrapped model's keys.
DDP_PREFIX = "module."
#: Default embedder widths as a fraction of ``model.dim`` (the FPN runs at every step of
#: every token, so it is the embedders' cost knob).
EMBEDDER_WIDTH_DIVISOR = 2


@dataclass(frozen=True)
class SceneAnchors:
    """Anchor poses of a batch's tokens (ego frame).

    Attributes:
        agent: (B, N, 2) agent anchor (pose at CURRENT_STEP, see ``agent_anchor``).
        agent_heading: (B, N).
        lane: (B, L, 2) middle of the centerline.
        lane_heading: (B, L).
    """

    agent: Tensor
    agent_heading: Tensor
    lane: Tensor
    lane_heading: Tensor


def scene_anchors(batch: SceneBatch) -> SceneAnchors:
    """Anchors of every agent and lane of ``batch``."""
    agent, agent_heading = agent_anchor(
        batch.agent_position, batch.agent_heading, batch.agent_valid
    )
    lane, lane_heading = lane_anchor(batch.lane_points)
    return SceneAnchors(agent, agent_heading, lane, lane_heading)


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

    def agent_prior(
        self, anchor: Tensor, heading: Tensor, agent_type: Tensor, kind: TokenKind
    ) -> Tensor:
        """PE(anchor) + type + kind of agent tokens: (B, N, 2), (B, N), (B, N) → (B, N, D)."""
        return self.anchor(anchor, heading) + self.types.agent(agent_type, kind)

    def lane_prior(self, anchor: Tensor, heading: Tensor, lane_type: Tensor) -> Tensor:
        """PE(anchor) + lane type + kind of lane tokens: → (B, L, D)."""
        return self.anchor(anchor, heading) + self.types.lane(lane_type)

    # -- content embedders ---------------------------------------------------------------

    def embed_trajectories(
        self, features: Tensor, valid: Tensor, rows: Tensor | None = None
    ) -> Tensor:
        """FPN of trajectory tokens: (B, N, T, F), (B, N, T), optional (R,) packing rows →
        (B, N, D)."""
        return _packed(self.trajectory, features, valid, self.dim, rows)

    def embed_lanes(self, features: Tensor, valid: Tensor, rows: Tensor | None = None) -> Tensor:
        """PointNet of lane tokens: (B, L, P, F), (B, L, P), optional (R,) packing rows →
        (B, L, D)."""
        return _packed(self.lane, features, valid, self.dim, rows)

    def encode(self, tokens: Tensor, key_valid: Tensor) -> Tensor:
        """P_e: (B, S, D) tokens, (B, S) bool attendable keys → (B, S, D)."""
        return self.transformer(tokens, key_valid)

    # -- fine-tuning / inference entry point ----------------------------------------------

    def forward(self, batch: SceneBatch) -> SceneEncoding:
        """Encode the history and lane tokens of ``batch`` (no future, no masks): eq. 13.

        Args:
            batch: padded scenes; only steps ``< HISTORY_STEPS`` of the agents are read.

        Returns:
            The scene encoding Z_e, agents first then lanes.
        """
        anchors = scene_anchors(batch)
        hist = slice(0, HISTORY_STEPS)
        valid_h = batch.agent_valid[:, :, hist] & batch.agent_present.unsqueeze(-1)
        feats_h = trajectory_features(
            batch.agent_position[:, :, hist],
            batch.agent_heading[:, :, hist],
            batch.agent_velocity[:, :, hist],
            valid_h,
            anchors.agent,
        )
        B, L, P, _ = batch.lane_points.shape
        valid_l = batch.lane_present.unsqueeze(-1).expand(B, L, P)
        feats_l = lane_features(
            batch.lane_points, batch.lane_width, batch.lane_intersection, valid_l, anchors.lane
        )
        agents = self.embed_trajectories(
            feats_h, valid_h, batch.packing(TokenRows.HISTORY)
        ) + self.agent_prior(
            anchors.agent, anchors.agent_heading, batch.agent_type, TokenKind.HISTORY
        )
        lanes = self.embed_lanes(feats_l, valid_l, batch.packing(TokenRows.LANE)) + self.lane_prior(
            anchors.lane, anchors.lane_heading, batch.lane_type
        )
        tokens = torch.cat([agents, lanes], dim=1)
        valid = torch.cat([valid_h.any(dim=-1), batch.lane_present], dim=1)
        return SceneEncoding(self.encode(tokens, valid), valid, anchors)


def _packed(
    embedder: nn.Module, features: Tensor, valid: Tensor, dim: int, rows: Tensor | None = None
) -> Tensor:
    """Run a token embedder on the tokens with at least one valid step only.

    Both embedders map a token without valid steps to zeros, so leaving the padding rows
    and empty views out (about a third of a padded batch) changes no value, only the cost.
    The rows come from the loader (:class:`~decamp.data.batch.TokenRows`, computed on the
    CPU), so packing costs no host sync; without them they are found here with one
    ``nonzero`` (a sync on a GPU).

    Args:
        embedder: ``(M, T, F), (M, T) → (M, D)``.
        features: (B, S, T, F).
        valid: (B, S, T) bool.
        rows: (R,) int64 ascending flat indices ``b * S + s`` of the tokens with a valid
            step, or None.

    Returns:
        (B, S, D).
    """
    B, S, T, Fe = features.shape
    flat_valid = valid.reshape(B * S, T)
    if rows is None:
        rows = flat_valid.any(dim=1).nonzero().squeeze(1)
    out = features.new_zeros(B * S, dim)
    if rows.numel():
        embedded = embedder(features.reshape(B * S, T, Fe)[rows], flat_valid[rows])
        out = out.index_copy(0, rows, embedded.to(out.dtype))
    return out.view(B, S, dim)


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
