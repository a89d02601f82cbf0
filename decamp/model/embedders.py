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
from collections.abc import Mapping
from enum import IntEnum
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from decamp.constants import CURRENT_STEP, LANE_TYPES, OBJECT_TYPES
from decamp.model.layers import Float32Linear, Linear, ReLU, relu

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


def _shifted_pair(valid: Tensor, later: bool) -> Tensor:
    """(..., T) bool: the step and its previous (``later=False``) or next (``later=True``)
    step are both valid; False at the edge that has no such step."""
    if later:
        return valid & F.pad(valid[..., 1:], (0, 1))
    return valid & F.pad(valid[..., :-1], (1, 0))


def trajectory_features(
    position: Tensor,
    heading: Tensor,
    velocity: Tensor,
    valid: Tensor,
    anchor: Tensor,
    token_starts: tuple[int, ...] = (),
) -> Tensor:
    """Step features of trajectory tokens (see the module table), channel-first, for every
    view at once.

    Args:
        position: (B, N, T, 2) the tokens' steps.
        heading: (B, N, T).
        velocity: (B, N, T, 2).
        valid: (..., B, N, T) bool, the steps valid *in each view* (leading view axes).
        anchor: (B, N, 2).
        token_starts: steps > 0 where a new token begins (``HISTORY_STEPS`` when the steps
            span history and future): their displacement is 0, as at step 0.

    Returns:
        (..., B, N, TRAJECTORY_FEATURES, T), zero at steps not valid in the view.
    """
    delta = F.pad(position[:, :, 1:] - position[:, :, :-1], (0, 0, 1, 0))
    for step in token_starts:
        delta[:, :, step] = 0.0
    base = torch.cat(
        [
            (position - anchor.unsqueeze(2)).transpose(-1, -2),
            delta.transpose(-1, -2),
            velocity.transpose(-1, -2),
            torch.stack([torch.cos(heading), torch.sin(heading), torch.ones_like(heading)], -2),
        ],
        dim=-2,
    )  # (B, N, F, T)
    feats = base * valid.unsqueeze(-2)
    feats[..., _DELTA, :] *= _shifted_pair(valid, later=False).unsqueeze(-2)
    return feats


def lane_features(
    points: Tensor, width: Tensor, intersection: Tensor, valid: Tensor, anchor: Tensor
) -> Tensor:
    """Point features of lane tokens (see the module table), channel-first, for every view.

    Args:
        points: (B, L, P, 2).
        width: (B, L) metres.
        intersection: (B, L) bool.
        valid: (..., B, L, P) bool, the points valid *in each view* (leading view axes).
        anchor: (B, L, 2).

    Returns:
        (..., B, L, LANE_FEATURES, P), zero at points not valid in the view.
    """
    B, L, P, _ = points.shape
    delta = F.pad(points[:, :, 1:] - points[:, :, :-1], (0, 0, 0, 1))
    attributes = torch.stack([width, intersection.to(points.dtype), torch.ones_like(width)], -1)
    base = torch.cat(
        [
            (points - anchor.unsqueeze(2)).transpose(-1, -2),
            delta.transpose(-1, -2),
            attributes.unsqueeze(-1).expand(B, L, LANE_ATTRIBUTES, P),
        ],
        dim=-2,
    )  # (B, L, F, P)
    feats = base * valid.unsqueeze(-2)
    feats[..., _DELTA, :] *= _shifted_pair(valid, later=True).unsqueeze(-2)
    return feats


#: The displacement channels of both feature tables.
_DELTA = slice(2, 4)
#: Lane channels constant along the lane: width, intersection flag, validity.
LANE_ATTRIBUTES = 3


# --------------------------------------------------------------------------- conv layers


def linear_to_conv_weight(weight: Tensor, kernel: int) -> Tensor:
    """A step layer's weight stored as a Linear over ``kernel`` concatenated steps
    (out, kernel · in), step-major as the embedders before their convolution form wrote it,
    in ``nn.Conv1d`` layout (out, in, kernel): the same map."""
    out, _ = weight.shape
    return weight.view(out, kernel, -1).permute(0, 2, 1).contiguous()


class StepConv(nn.Conv1d):
    """A 1-D convolution over the step axis of channel-first tokens (M, C, T).

    Loads the weights of a model file written when the layer was a Linear over
    concatenated steps (a 2-D weight, :func:`linear_to_conv_weight`): older pre-trained and
    fine-tuned models load unchanged.
    """

    def _load_from_state_dict(self, state_dict: Any, prefix: str, *args: Any) -> None:
        key = prefix + "weight"
        weight = state_dict.get(key)
        if isinstance(weight, Tensor) and weight.dim() == 2:
            state_dict[key] = linear_to_conv_weight(weight, self.kernel_size[0])
        super()._load_from_state_dict(state_dict, prefix, *args)


class Float32StepConv(StepConv):
    """A :class:`StepConv` that always runs in float32 (it reads metres)."""

    def forward(self, x: Tensor) -> Tensor:
        """(M, in, T) any float dtype → (M, out, T') float32."""
        with torch.autocast(device_type=x.device.type, enabled=False):
            bias = None if self.bias is None else self.bias.float()
            return self._conv_forward(x.float(), self.weight.float(), bias)


def upgrade_state_dict(state: Mapping[str, Tensor], model: nn.Module) -> dict[str, Tensor]:
    """``state`` (of ``model``, prefix-free) with every :class:`StepConv` weight of the
    Linear layout converted, as ``model.load_state_dict`` would convert it; for callers that
    compare shapes before loading."""
    out = dict(state)
    for name, module in model.named_modules():
        key = f"{name}.weight"
        if isinstance(module, StepConv) and key in out and out[key].dim() == 2:
            out[key] = linear_to_conv_weight(out[key], module.kernel_size[0])
    return out


# --------------------------------------------------------------------------- pooling


def _masked_max(x: Tensor, invalid: Tensor) -> Tensor:
    """Max over the last axis of (M, C, T) ``x`` where ``invalid`` (M, 1, T) is False; −inf
    for a row without such a step. ``max`` (its backward sends the gradient to one
    arg-max: one call) rather than ``amax`` (which shares it among ties: six): the values
    are the same, and steps that tie exactly hold the same activations (a parked agent's
    identical steps), so either way the parameters get the same gradient."""
    return x.masked_fill(invalid, float("-inf")).max(dim=-1).values


def masked_max_mean(x: Tensor, valid: Tensor, all_valid: bool = False) -> Tensor:
    """Max- and mean-pool over the step axis of the valid steps only.

    Args:
        x: (M, C, T).
        valid: (M, T) bool.
        all_valid: every row has a valid step (packed tokens): the guard of the rows
            without one, an identity then, is left out.

    Returns:
        (M, 2C): [max, mean]; zeros for a row without valid steps.
    """
    v = valid.unsqueeze(1)
    peak = _masked_max(x, ~v)
    count = v.sum(dim=-1)
    if not all_valid:
        peak = torch.where(valid.any(dim=1, keepdim=True), peak, 0.0)
        count = count.clamp(min=1)
    count = count.to(x.dtype)
    mean = (x * v).sum(dim=-1) / count
    return torch.cat([peak, mean], dim=-1)


# --------------------------------------------------------------------------- FPN


class TemporalConv(nn.Module):
    """Kernel-3 temporal convolution over (x_{t−1}, x_t, x_{t+1}), zero-padded, then ReLU."""

    def __init__(self, width: int):
        super().__init__()
        self.proj = StepConv(width, width, FPN_KERNEL, padding=FPN_KERNEL // 2)

    def forward(self, x: Tensor) -> Tensor:
        """(M, C, T), zero at invalid steps → (M, C, T) (not yet re-masked)."""
        return relu(self.proj(x))


class TemporalMerge(nn.Module):
    """Stride-2 down-sampling: merge step pairs (zero-pad an odd length), project, ReLU."""

    def __init__(self, in_width: int, out_width: int):
        super().__init__()
        self.proj = StepConv(in_width, out_width, FPN_STRIDE, stride=FPN_STRIDE)

    def forward(self, x: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """(M, C, T), (M, 1, T) float 0/1 → (M, C', ⌈T/2⌉), (M, 1, ⌈T/2⌉) (any step of the
        pair), re-masked."""
        M, _, T = x.shape
        pad = (-T) % FPN_STRIDE
        if pad:
            x = F.pad(x, (0, pad))
            valid = F.pad(valid, (0, pad))
        v = valid.view(M, 1, (T + pad) // FPN_STRIDE, FPN_STRIDE).amax(dim=-1)
        return relu(self.proj(x)) * v, v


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

    Every layer is a convolution over the step axis of channel-first tokens: one operator
    call forward and one backward, where a Linear over concatenated steps is a dozen.
    """

    def __init__(self, in_features: int, width: int, dim: int):
        super().__init__()
        widths = fpn_level_widths(width)
        # reads metres (positions relative to the anchor): fp32 under bf16 autocast
        self.stem = Float32StepConv(in_features, widths[0], 1)
        self.convs = nn.ModuleList(TemporalConv(w) for w in widths)
        self.merges = nn.ModuleList(TemporalMerge(a, b) for a, b in itertools.pairwise(widths))
        self.laterals = nn.ModuleList(StepConv(w, width, 1) for w in widths)
        self.out = Linear(2 * width, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, features: Tensor, valid: Tensor, all_valid: bool = False) -> Tensor:
        """Embed trajectory tokens.

        Args:
            features: (M, TRAJECTORY_FEATURES, T), zero at invalid steps.
            valid: (M, T) bool.
            all_valid: every token has a valid step (packed tokens): the zeroing of the
                tokens without one, an identity then, is left out.

        Returns:
            (M, D); zero for a token without valid steps.
        """
        v = valid.unsqueeze(1).to(features.dtype)
        x = relu(self.stem(features)) * v
        x = x + self.convs[0](x) * v
        pyramid = [x]
        for merge, conv in zip(self.merges, self.convs[1:], strict=True):
            x, v = merge(x, v)
            x = x + conv(x) * v
            pyramid.append(x)
        top = self.laterals[-1](pyramid[-1])
        for level in range(FPN_LEVELS - 2, -1, -1):
            fine = pyramid[level]
            up = F.interpolate(top, scale_factor=float(FPN_STRIDE), mode="nearest")
            if up.shape[-1] != fine.shape[-1]:
                up = up[..., : fine.shape[-1]]
            top = self.laterals[level](fine) + up
        pooled = masked_max_mean(top, valid, all_valid)
        out: Tensor = self.norm(self.out(pooled))
        return out if all_valid else out * valid.any(dim=1, keepdim=True)


# --------------------------------------------------------------------------- PointNet


class LanePointNet(nn.Module):
    """PointNet over lane points: shared point MLP, max-pool, a second point MLP on
    [point ⊕ global feature], max-pool again, linear to D. Only valid points count.

    The point MLPs are kernel-1 convolutions over channel-first points (PointNet's own
    form), one operator call each way.
    """

    def __init__(self, in_features: int, width: int, dim: int):
        super().__init__()
        # the first layer reads metres (points relative to the anchor): fp32 under autocast
        self.point1 = nn.Sequential(
            Float32StepConv(in_features, width, 1), ReLU(), StepConv(width, width, 1)
        )
        self.point2 = nn.Sequential(StepConv(2 * width, width, 1), ReLU())
        self.out = Linear(width, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, features: Tensor, valid: Tensor, all_valid: bool = False) -> Tensor:
        """Embed lane tokens.

        Args:
            features: (M, LANE_FEATURES, P), zero at invalid points.
            valid: (M, P) bool.
            all_valid: every lane has a valid point (packed tokens): the guards of the
                lanes without one, identities then, are left out.

        Returns:
            (M, D); zero for a lane without valid points.
        """
        invalid = ~valid.unsqueeze(1)
        any_valid = None if all_valid else valid.any(dim=1, keepdim=True)

        def pool(x: Tensor) -> Tensor:  # (M, W, P) → (M, W)
            peak = _masked_max(x, invalid)
            return peak if any_valid is None else torch.where(any_valid, peak, 0.0)

        x = self.point1(features)
        glob = pool(x)
        x = self.point2(torch.cat([x, glob.unsqueeze(-1).expand_as(x)], dim=1))
        out: Tensor = self.norm(self.out(pool(x)))
        return out if any_valid is None else out * any_valid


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
        self.fc2 = Linear(dim, dim)

    def forward(self, pose: Tensor) -> Tensor:
        """(M, ANCHOR_FEATURES) :func:`anchor_pose` features → (M, D)."""
        return self.fc2(F.gelu(self.fc1(pose)))


def anchor_pose(anchor: Tensor, heading: Tensor) -> Tensor:
    """The pose features :class:`AnchorEmbedding` reads: (..., 2) position (m) and (...)
    heading → (prod(...), ANCHOR_FEATURES) rows of (x, y, cos ψ, sin ψ)."""
    pose = torch.cat([anchor, torch.stack([torch.cos(heading), torch.sin(heading)], -1)], -1)
    return pose.reshape(-1, ANCHOR_FEATURES)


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
