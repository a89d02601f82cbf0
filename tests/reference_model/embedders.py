"""Token embedders of DECAMP (paper eq. 2–3): step features, FPN, PointNet, anchor and type.

Every token is a fixed-length sequence of steps with a validity mask *of its view* (the
visible or the masked view in pre-training, the plain history in fine-tuning). Invalid
steps are zeroed before any layer, re-zeroed after every layer, and excluded from pooling,
so nothing of a step hidden from a view reaches that view's embedding; a token with no
valid step embeds to zeros (its anchor/type prior is added by the encoder).

Agent step features (:data:`TRAJECTORY_FEATURES` channels), relative to the token's anchor
(the agent's position at ``CURRENT_STEP``, or its last valid history step):

====  =====================================================================
0–1   position − anchor (m, ego-frame axes)
2–3   displacement from the previous step of the same token (m); 0 when the
      previous step is not valid in this view
4–5   velocity (m/s, ego frame)
6–7   cos ψ, sin ψ of the heading
8     1 (validity channel)
====  =====================================================================

Lane point features (:data:`LANE_FEATURES` channels), relative to the centerline's middle:

====  =====================================================================
0–1   point − anchor (m)
2–3   vector to the next point (m); 0 at the last point or when the next
      point is not valid in this view
4     lane width (m)
5     intersection flag
6     1 (validity channel)
====  =====================================================================
"""

from __future__ import annotations

import itertools
from enum import IntEnum

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from decamp.constants import CURRENT_STEP, LANE_TYPES, OBJECT_TYPES
from tests.reference_model.layers import Float32Linear

TRAJECTORY_FEATURES = 9
LANE_FEATURES = 7
#: Anchor pose features of the position embedding: (x, y, cos ψ, sin ψ).
ANCHOR_FEATURES = 4
#: Temporal scales of the trajectory FPN (T, ⌈T/2⌉, ⌈T/4⌉).
FPN_LEVELS = 3
#: Temporal kernel of the FPN convolutions (previous, current, next step).
FPN_KERNEL = 3
#: Steps merged by each FPN down-sampling (stride).
FPN_STRIDE = 2


class TokenKind(IntEnum):
    """Kind of a token, embedded so the encoder can tell history, future and lane apart."""

    HISTORY = 0
    FUTURE = 1
    LANE = 2


# --------------------------------------------------------------------------- features


def anchor_step(valid: Tensor) -> Tensor:
    """The step every agent is anchored at: ``CURRENT_STEP`` if observed there, else its
    last valid history step, else its first valid future step (T − 1 for padding rows).

    Args:
        valid: (B, N, T) bool.

    Returns:
        (B, N) int64 step indices.
    """
    T = valid.shape[-1]
    steps = torch.arange(T, device=valid.device)
    in_history = steps <= CURRENT_STEP
    last_history = torch.where(valid & in_history, steps, -1).amax(dim=-1)
    first_any = torch.where(valid, steps, T - 1).amin(dim=-1)
    return torch.where(last_history >= 0, last_history, first_any)


def agent_anchor(position: Tensor, heading: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Anchor pose of every agent: its pose at :func:`anchor_step`, zeros for padding rows.

    Args:
        position: (B, N, T, 2) ego frame, T = TOTAL_STEPS.
        heading: (B, N, T) radians.
        valid: (B, N, T) bool.

    Returns:
        anchor (B, N, 2) and anchor heading (B, N).
    """
    B, N, _, _ = position.shape
    index = anchor_step(valid)
    has_any = valid.any(dim=-1)
    pos = position.gather(2, index.view(B, N, 1, 1).expand(B, N, 1, 2)).squeeze(2)
    psi = heading.gather(2, index.view(B, N, 1)).squeeze(2)
    return pos * has_any.unsqueeze(-1), psi * has_any


def lane_anchor(points: Tensor) -> tuple[Tensor, Tensor]:
    """Anchor pose of every lane: the midpoint and direction of its middle segment.

    Args:
        points: (B, L, P, 2) resampled centerline, P >= 2.

    Returns:
        anchor (B, L, 2) and heading (B, L) (atan2 of the middle segment; 0 for padding).
    """
    _, _, P, _ = points.shape
    lo = (P - 1) // 2
    a, b = points[:, :, lo], points[:, :, lo + 1]
    d = b - a
    return 0.5 * (a + b), torch.atan2(d[..., 1], d[..., 0])


def _previous_delta(x: Tensor, valid: Tensor) -> Tensor:
    """x_t − x_{t−1} where both steps are valid, else 0; (..., T, 2) → (..., T, 2)."""
    delta = x[..., 1:, :] - x[..., :-1, :]
    pair = (valid[..., 1:] & valid[..., :-1]).unsqueeze(-1)
    return F.pad(delta * pair, (0, 0, 1, 0))


def _next_delta(x: Tensor, valid: Tensor) -> Tensor:
    """x_{t+1} − x_t where both steps are valid, else 0; (..., T, 2) → (..., T, 2)."""
    delta = x[..., 1:, :] - x[..., :-1, :]
    pair = (valid[..., 1:] & valid[..., :-1]).unsqueeze(-1)
    return F.pad(delta * pair, (0, 0, 0, 1))


def trajectory_features(
    position: Tensor, heading: Tensor, velocity: Tensor, valid: Tensor, anchor: Tensor
) -> Tensor:
    """Step features of trajectory tokens in one view (see the module table).

    Args:
        position: (B, N, T, 2) the token's steps (history or future slice).
        heading: (B, N, T).
        velocity: (B, N, T, 2).
        valid: (B, N, T) bool, the steps valid *in this view*.
        anchor: (B, N, 2).

    Returns:
        (B, N, T, TRAJECTORY_FEATURES), zero at steps not valid in the view.
    """
    w = valid.unsqueeze(-1).to(position.dtype)
    feats = torch.cat(
        [
            position - anchor.unsqueeze(2),
            _previous_delta(position, valid),
            velocity,
            torch.cos(heading).unsqueeze(-1),
            torch.sin(heading).unsqueeze(-1),
            torch.ones_like(w),
        ],
        dim=-1,
    )
    return feats * w


def lane_features(
    points: Tensor, width: Tensor, intersection: Tensor, valid: Tensor, anchor: Tensor
) -> Tensor:
    """Point features of lane tokens in one view (see the module table).

    Args:
        points: (B, L, P, 2).
        width: (B, L) metres.
        intersection: (B, L) bool.
        valid: (B, L, P) bool, the points valid *in this view*.
        anchor: (B, L, 2).

    Returns:
        (B, L, P, LANE_FEATURES), zero at points not valid in the view.
    """
    B, L, _, _ = points.shape
    w = valid.unsqueeze(-1).to(points.dtype)
    ones = torch.ones_like(w)
    feats = torch.cat(
        [
            points - anchor.unsqueeze(2),
            _next_delta(points, valid),
            width.view(B, L, 1, 1) * ones,
            intersection.to(points.dtype).view(B, L, 1, 1) * ones,
            ones,
        ],
        dim=-1,
    )
    return feats * w


# --------------------------------------------------------------------------- pooling


def masked_max_mean(x: Tensor, valid: Tensor) -> Tensor:
    """Max- and mean-pool over the step axis of the valid steps only.

    Args:
        x: (M, T, C).
        valid: (M, T) bool.

    Returns:
        (M, 2C): [max, mean]; zeros for a row without valid steps.
    """
    any_valid = valid.any(dim=1, keepdim=True)
    v = valid.unsqueeze(-1)
    peak = x.masked_fill(~v, float("-inf")).amax(dim=1)
    peak = torch.where(any_valid, peak, torch.zeros_like(peak))
    count = v.sum(dim=1).clamp(min=1).to(x.dtype)
    mean = (x * v).sum(dim=1) / count
    return torch.cat([peak, mean], dim=-1)


# --------------------------------------------------------------------------- FPN


class TemporalConv(nn.Module):
    """Kernel-3 temporal convolution as one GEMM over [x_{t−1}, x_t, x_{t+1}], then ReLU."""

    def __init__(self, width: int):
        super().__init__()
        self.proj = nn.Linear(FPN_KERNEL * width, width)

    def forward(self, x: Tensor) -> Tensor:
        """(M, T, C), zero at invalid steps → (M, T, C) (not yet re-masked)."""
        prev = F.pad(x[:, :-1], (0, 0, 1, 0))
        nxt = F.pad(x[:, 1:], (0, 0, 0, 1))
        return F.relu(self.proj(torch.cat([prev, x, nxt], dim=-1)))


class TemporalMerge(nn.Module):
    """Stride-2 down-sampling: concatenate step pairs (zero-pad an odd length), project, ReLU."""

    def __init__(self, in_width: int, out_width: int):
        super().__init__()
        self.proj = nn.Linear(FPN_STRIDE * in_width, out_width)

    def forward(self, x: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """(M, T, C), (M, T) bool → (M, ⌈T/2⌉, C'), (M, ⌈T/2⌉) bool (any step of the pair)."""
        M, T, C = x.shape
        pad = (-T) % FPN_STRIDE
        if pad:
            x = F.pad(x, (0, 0, 0, pad))
            valid = F.pad(valid, (0, pad))
        T2 = (T + pad) // FPN_STRIDE
        v = valid.view(M, T2, FPN_STRIDE).any(dim=-1)
        y = F.relu(self.proj(x.reshape(M, T2, FPN_STRIDE * C)))
        return y * v.unsqueeze(-1), v


def fpn_level_widths(width: int) -> tuple[int, ...]:
    """Channels of each FPN scale: half ``width`` at full resolution, ``width`` below."""
    return (max(width // FPN_STRIDE, 1),) + (width,) * (FPN_LEVELS - 1)


class TrajectoryFPN(nn.Module):
    """1-D feature pyramid over time, pooled to one vector per trajectory token.

    Bottom-up: a per-step stem, then at each of FPN_LEVELS scales (T, ⌈T/2⌉, ⌈T/4⌉) a
    residual kernel-3 temporal convolution, with stride-2 merges between scales; widths
    from :func:`fpn_level_widths` (the full-resolution scale is the narrow one, it is
    the costly one). Top-down: a lateral linear map of every scale to ``width``, each
    coarser map up-sampled (repeat) and added to the finer one. The finest fused map is
    max- and mean-pooled over the valid steps, projected to D and layer-normalised.
    """

    def __init__(self, in_features: int, width: int, dim: int):
        super().__init__()
        widths = fpn_level_widths(width)
        # reads metres (positions relative to the anchor): fp32 under bf16 autocast
        self.stem = Float32Linear(in_features, widths[0])
        self.convs = nn.ModuleList(TemporalConv(w) for w in widths)
        self.merges = nn.ModuleList(TemporalMerge(a, b) for a, b in itertools.pairwise(widths))
        self.laterals = nn.ModuleList(nn.Linear(w, width) for w in widths)
        self.out = nn.Linear(2 * width, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, features: Tensor, valid: Tensor) -> Tensor:
        """Embed trajectory tokens.

        Args:
            features: (M, T, TRAJECTORY_FEATURES), zero at invalid steps.
            valid: (M, T) bool.

        Returns:
            (M, D); zero for a token without valid steps.
        """
        v = valid.unsqueeze(-1).to(features.dtype)
        x = F.relu(self.stem(features)) * v
        x = x + self.convs[0](x) * v
        pyramid = [(x, valid)]
        for merge, conv in zip(self.merges, self.convs[1:], strict=True):
            x, lvl_valid = merge(x, pyramid[-1][1])
            x = x + conv(x) * lvl_valid.unsqueeze(-1)
            pyramid.append((x, lvl_valid))
        top = self.laterals[-1](pyramid[-1][0])
        for level in range(FPN_LEVELS - 2, -1, -1):
            fine = pyramid[level][0]
            up = top.repeat_interleave(FPN_STRIDE, dim=1)[:, : fine.shape[1]]
            top = self.laterals[level](fine) + up
        pooled = masked_max_mean(top, valid)
        return self.norm(self.out(pooled)) * valid.any(dim=1, keepdim=True)


# --------------------------------------------------------------------------- PointNet


class LanePointNet(nn.Module):
    """PointNet over lane points: shared point MLP, max-pool, a second point MLP on
    [point ⊕ global feature], max-pool again, linear to D. Only valid points count."""

    def __init__(self, in_features: int, width: int, dim: int):
        super().__init__()
        # the first layer reads metres (points relative to the anchor): fp32 under autocast
        self.point1 = nn.Sequential(
            Float32Linear(in_features, width), nn.ReLU(), nn.Linear(width, width)
        )
        self.point2 = nn.Sequential(nn.Linear(2 * width, width), nn.ReLU())
        self.out = nn.Linear(width, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, features: Tensor, valid: Tensor) -> Tensor:
        """Embed lane tokens.

        Args:
            features: (M, P, LANE_FEATURES), zero at invalid points.
            valid: (M, P) bool.

        Returns:
            (M, D); zero for a lane without valid points.
        """
        M, P, _ = features.shape
        v = valid.unsqueeze(-1)
        any_valid = valid.any(dim=1, keepdim=True)
        x = self.point1(features)
        glob = x.masked_fill(~v, float("-inf")).amax(dim=1, keepdim=True)
        glob = torch.where(any_valid.unsqueeze(-1), glob, torch.zeros_like(glob))
        x = self.point2(torch.cat([x, glob.expand(M, P, -1)], dim=-1))
        pooled = x.masked_fill(~v, float("-inf")).amax(dim=1)
        pooled = torch.where(any_valid, pooled, torch.zeros_like(pooled))
        return self.norm(self.out(pooled)) * any_valid


# --------------------------------------------------------------------------- priors


class AnchorEmbedding(nn.Module):
    """Position embedding PE of a token's anchor pose: MLP of (x, y, cos ψ, sin ψ), the
    position in raw metres (as Forecast-MAE reads it).

    Args:
        dim: D.
    """

    def __init__(self, dim: int):
        super().__init__()
        # reads the anchor in metres (up to the transform radius): fp32 under autocast, where
        # bf16 would round a position past 64 m to 0.5 m
        self.fc1 = Float32Linear(ANCHOR_FEATURES, dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, anchor: Tensor, heading: Tensor) -> Tensor:
        """(..., 2) position (m) and (...) heading → (..., D)."""
        pose = torch.cat(
            [
                anchor,
                torch.cos(heading).unsqueeze(-1),
                torch.sin(heading).unsqueeze(-1),
            ],
            dim=-1,
        )
        return self.fc2(F.gelu(self.fc1(pose)))


class TypeEmbedding(nn.Module):
    """Type embedding: the object type (agents) or lane type (lanes), plus the token kind."""

    def __init__(self, dim: int):
        super().__init__()
        self.object_type = nn.Embedding(len(OBJECT_TYPES), dim)
        self.lane_type = nn.Embedding(len(LANE_TYPES), dim)
        self.kind = nn.Embedding(len(TokenKind), dim)

    def agent(self, agent_type: Tensor, kind: TokenKind) -> Tensor:
        """(B, N) int64 codes into OBJECT_TYPES → (B, N, D) for HISTORY or FUTURE tokens."""
        return self.object_type(agent_type) + self.kind.weight[kind]

    def lane(self, lane_type: Tensor) -> Tensor:
        """(B, L) int64 codes into LANE_TYPES → (B, L, D)."""
        return self.lane_type(lane_type) + self.kind.weight[TokenKind.LANE]
