"""The model's inputs that are functions of the batch alone, computed by the loader's workers.

A training step on a GPU is bound by its operator launches (docs/gpu.md), and about a
quarter of the forward's calls read nothing but the batch: the step features, the anchors
and their pose features, the views' validity, the attention biases, the embedders' packed
rows, and the losses' targets and weights. :func:`derive_finetune` and
:func:`derive_pretrain` compute them where a batch is built (``SceneDataset(derive=...)``,
in a loader worker, on the CPU) into ``SceneBatch.derived``. The model reads them from there
(:func:`encoder_inputs`, :func:`pretrain_inputs`, :func:`pretrain_targets`,
:func:`forecast_targets`) and computes them itself, with the same functions, when the batch
has none (a batch built by hand, a compiled step's bucketed batch, a single-agent loss's
focal rows). Either way the values are equal: the same operators on the same tensors.

In ``SceneBatch.derived`` an input is a flat ``name -> tensor`` mapping: the fields of these
dataclasses, nested ones joined by :data:`KEY_SEP`, under one prefix per group
(:class:`InputGroup`); a field that is None is left out.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, TypeVar

import torch
from torch import Tensor

from decamp.choices import AgentSet, ScoreTarget, Winner
from decamp.constants import FUTURE_STEPS, HISTORY_STEPS
from decamp.data.batch import SceneBatch, TokenRows
from decamp.model.embedders import (
    agent_anchor,
    anchor_pose,
    lane_anchor,
    lane_features,
    trajectory_features,
)
from decamp.model.layers import key_padding_bias

#: Joins a group prefix and (nested) field names into a key of ``SceneBatch.derived``.
KEY_SEP = "."
#: The dtype of the derived float weights (the losses' errors are float32: the regression
#: heads are Float32Linear).
WEIGHT_DTYPE = torch.float32
#: The two views of every pre-training token, in the order of the stacked view axis.
VISIBLE, MASKED = 0, 1
VIEWS = 2

T = TypeVar("T")


class InputGroup(StrEnum):
    """Prefixes of the groups in ``SceneBatch.derived``."""

    ENCODER = "encoder"
    PRETRAIN = "pretrain"
    PRETRAIN_TARGETS = "pretrain_targets"
    FORECAST_TARGETS = "forecast_targets"


# --------------------------------------------------------------------------- flat form


def flatten(obj: Any, prefix: str) -> dict[str, Tensor]:
    """The tensors of a (nested) dataclass of tensors as ``{prefix.field[.field]: tensor}``;
    None fields are left out."""
    out: dict[str, Tensor] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}{KEY_SEP}{f.name}"
        if isinstance(value, Tensor):
            out[key] = value
        elif dataclasses.is_dataclass(value):
            out.update(flatten(value, key))
    return out


@functools.cache
def _field_kinds(cls: Any) -> tuple[tuple[str, Any, bool], ...]:
    """(name, nested dataclass or None, optional) of every field of ``cls``."""
    hints = typing.get_type_hints(cls)
    out: list[tuple[str, Any, bool]] = []
    for f in dataclasses.fields(cls):
        options = typing.get_args(hints[f.name]) or (hints[f.name],)
        nested = next((o for o in options if dataclasses.is_dataclass(o)), None)
        out.append((f.name, nested, type(None) in options))
    return tuple(out)


def unflatten(cls: type[T], mapping: Mapping[str, Tensor], prefix: str) -> T | None:
    """The ``cls`` instance :func:`flatten` wrote under ``prefix``, or None when the mapping
    has none of it (a required tensor field missing)."""
    values: dict[str, Any] = {}
    for name, nested, optional in _field_kinds(cls):  # type: ignore[arg-type]
        key = f"{prefix}{KEY_SEP}{name}"
        value = mapping.get(key) if nested is None else unflatten(nested, mapping, key)
        if value is None and not optional:
            return None
        values[name] = value
    return cls(**values)


def _cached(
    batch: SceneBatch, cls: type[T], prefix: str, field: str, shape: tuple[int, ...]
) -> T | None:
    """The ``cls`` group of ``batch.derived`` (None when it has none), checked against the
    batch: its tensor ``field`` must have ``shape``.

    Raises:
        ValueError: the derived tensors are of another batch (its fields changed, e.g.
            padded or restricted to rows, and the derived inputs were kept).
    """
    cached = None if batch.derived is None else unflatten(cls, batch.derived, prefix)
    if cached is None:
        return None
    value: Any = cached
    for name in field.split(KEY_SEP):
        value = getattr(value, name)
    if tuple(value.shape) != shape:
        raise ValueError(
            f"batch.derived['{prefix}{KEY_SEP}{field}']: expected shape {shape} for this "
            f"batch, got {tuple(value.shape)}: the derived inputs are of another batch "
            "(drop them, replace(batch, derived=None), when changing its fields)"
        )
    return cached


# --------------------------------------------------------------------------- packing


@dataclass(frozen=True)
class PackedTokens:
    """An embedder's input: the tokens of a view with at least one valid step.

    Attributes:
        features: (R, F, T) channel-first features of the packed tokens; of every token
            (M, F, T) when ``rows`` is None.
        valid: (R, T) bool (or (M, T)).
        rows: (R,) int64 flat indices of the packed tokens among the M, or None.
        sequence_rows: (R,) int64 flat indices of the same tokens in the scene's token
            sequence (B · (N + L), agents then lanes), where the fine-tuning encoder writes
            them; None elsewhere.
    """

    features: Tensor
    valid: Tensor
    rows: Tensor | None = None
    sequence_rows: Tensor | None = None


def pack_tokens(features: Tensor, valid: Tensor, rows: Tensor | None) -> PackedTokens:
    """The tokens of ``features`` (..., F, T) / ``valid`` (..., T) an embedder runs on.

    With the loader's ``rows`` (:class:`~decamp.data.batch.TokenRows`) those rows; without
    them the rows are found with one ``nonzero`` (a host sync on a GPU), except in a compiled
    step, which embeds every token (its shapes must not depend on the data).
    """
    *_, Fe, Ts = features.shape
    flat_valid = valid.reshape(-1, Ts)
    if rows is None and torch.compiler.is_compiling():
        return PackedTokens(features.reshape(-1, Fe, Ts), flat_valid)
    if rows is None:
        rows = flat_valid.any(dim=1).nonzero().squeeze(1)
    return PackedTokens(features.reshape(-1, Fe, Ts)[rows], flat_valid[rows], rows)


# --------------------------------------------------------------------------- anchors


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


def _token_pose(anchors: SceneAnchors) -> Tensor:
    """(B · (N + L), ANCHOR_FEATURES): the anchor pose features of every agent then lane."""
    return anchor_pose(
        torch.cat([anchors.agent, anchors.lane], dim=1),
        torch.cat([anchors.agent_heading, anchors.lane_heading], dim=1),
    )


# --------------------------------------------------------------------------- fine-tuning


@dataclass(frozen=True)
class EncoderInputs:
    """What :meth:`~decamp.model.encoder.SceneEncoder.forward` reads of a batch (history
    and lane tokens).

    Attributes:
        anchors: the tokens' anchor poses.
        pose: (B · (N + L), ANCHOR_FEATURES) their pose features (agents, then lanes).
        history: the history tokens' packed features (of the (B, N) token axis).
        lanes: the lane tokens' packed features (of the (B, L) token axis).
        valid: (B, N + L) bool, the token is present and has a valid step.
        bias: (B, 1, 1, N + L) float32 :func:`~decamp.model.layers.key_padding_bias` of it.
    """

    anchors: SceneAnchors
    pose: Tensor
    history: PackedTokens
    lanes: PackedTokens
    valid: Tensor
    bias: Tensor


def encoder_inputs(batch: SceneBatch) -> EncoderInputs:
    """The batch's :class:`EncoderInputs`: the loader's, or computed here."""
    B, N = batch.agent_type.shape
    B, L, P, _ = batch.lane_points.shape
    cached = _cached(batch, EncoderInputs, InputGroup.ENCODER, "valid", (B, N + L))
    if cached is not None:
        return cached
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
    valid_l = batch.lane_present.unsqueeze(-1).expand(B, L, P)
    feats_l = lane_features(
        batch.lane_points, batch.lane_width, batch.lane_intersection, valid_l, anchors.lane
    )
    valid = torch.cat([valid_h.any(dim=-1), batch.lane_present], dim=1)
    history = pack_tokens(feats_h, valid_h, batch.packing(TokenRows.HISTORY))
    lanes = pack_tokens(feats_l, valid_l, batch.packing(TokenRows.LANE))
    if history.rows is not None and lanes.rows is not None:
        # where they sit in the (B · (N + L)) token sequence: agent b·N + n at b·(N + L) + n,
        # lane b·L + l at b·(N + L) + N + l
        history = dataclasses.replace(history, sequence_rows=history.rows + history.rows // N * L)
        lanes = dataclasses.replace(lanes, sequence_rows=lanes.rows + (lanes.rows // L + 1) * N)
    return EncoderInputs(
        anchors=anchors,
        pose=_token_pose(anchors),
        history=history,
        lanes=lanes,
        valid=valid,
        bias=key_padding_bias(valid),
    )


@dataclass(frozen=True)
class WinnerWeights:
    """The batch-only part of :func:`~decamp.model.forecast.winner_errors`: which agents
    (and steps) a world's scene error averages over.

    Attributes:
        weight: (B, 1, N) the agents that count (1.0) and those that do not (0.0).
        denominator: (B, 1) their count, at least 1.
        ok: (B,) bool, the scene has an agent that counts.
        steps: (B, 1, N, T) the valid steps of the counted agents (``ade`` only).
        step_count: (B, 1, N) their count per agent, at least 1 (``ade`` only).
    """

    weight: Tensor
    denominator: Tensor
    ok: Tensor
    steps: Tensor | None = None
    step_count: Tensor | None = None


def winner_weights(
    valid: Tensor, agents: Tensor, winner: str, dtype: torch.dtype = WEIGHT_DTYPE
) -> WinnerWeights:
    """:class:`WinnerWeights` of ``valid`` (B, N, T) future steps and ``agents`` (B, N)
    bool, for ``winner`` (a :class:`~decamp.choices.Winner` value)."""
    if Winner(winner) == Winner.FDE:
        counted = (valid[:, :, -1] & agents).to(dtype)  # (B, N)
        steps = step_count = None
    else:
        per_step = (valid & agents.unsqueeze(-1)).to(dtype)  # (B, N, T)
        count = per_step.sum(-1)  # (B, N)
        steps, step_count = per_step.unsqueeze(1), count.clamp(min=1.0).unsqueeze(1)
        counted = (count > 0).to(dtype)
    w = counted.unsqueeze(1)  # (B, 1, N)
    return WinnerWeights(w, w.sum(-1).clamp(min=1.0), counted.sum(-1) > 0, steps, step_count)


def agent_set(batch: SceneBatch, which: str) -> Tensor:
    """(B, N) bool: the agents ``which`` (an :class:`~decamp.choices.AgentSet` value) names."""
    if AgentSet(which) == AgentSet.SCORED:
        return batch.scored()
    return batch.agent_present


@dataclass(frozen=True)
class ForecastTargets:
    """What :func:`~decamp.model.forecast.forecast_loss` reads of a batch, for one setting
    of its options.

    Attributes:
        target: (B, N, Tf, 2) the future positions (ego frame).
        valid: (B, N, Tf) bool, valid future steps of present agents.
        winner: the weights that pick k* (``finetune.winner`` over ``winner_agents``).
        scene_ok: (B,) float, the scene has a k*.
        scene_count: () the number of such scenes.
        regressed: (B, N, Tf) float, the steps the Huber term covers (``regress_agents``
            of the scenes with a k*).
        regressed_count: () their number.
        fde: the weights of the logged min FDE (every present agent, FDE).
        fde_ok: (B,) float, the scene has an agent valid at its final step.
        fde_count: () the number of such scenes.
        metric: the weights of the metric's k* (``score_target="metric"`` only).
    """

    target: Tensor
    valid: Tensor
    winner: WinnerWeights
    scene_ok: Tensor
    scene_count: Tensor
    regressed: Tensor
    regressed_count: Tensor
    fde: WinnerWeights
    fde_ok: Tensor
    fde_count: Tensor
    metric: WinnerWeights | None = None


def _forecast_options(options: Mapping[str, str]) -> dict[str, str]:
    """The loss options that decide the targets (:func:`_forecast_prefix`'s), each from
    ``options`` or else :func:`forecast_targets`' own default."""
    defaults = inspect.signature(forecast_targets).parameters
    return {
        key: str(options.get(key, defaults[key].default))
        for key in inspect.signature(_forecast_prefix).parameters
    }


def _forecast_prefix(
    winner: str, winner_agents: str, regress_agents: str, score_target: str
) -> str:
    """The group prefix of one setting of the loss options (a batch may carry several)."""
    options = "-".join(map(str, (winner, winner_agents, regress_agents, score_target)))
    return f"{InputGroup.FORECAST_TARGETS}[{options}]"


def forecast_targets(
    batch: SceneBatch,
    *,
    winner: str = Winner.FDE,
    winner_agents: str = AgentSet.ALL,
    regress_agents: str = AgentSet.ALL,
    score_target: str = ScoreTarget.WINNER,
    future_steps: int = FUTURE_STEPS,
) -> ForecastTargets:
    """The batch's :class:`ForecastTargets` for these options: the loader's, or computed.

    Raises:
        ValueError: the batch's steps are not ``HISTORY_STEPS + future_steps``.
    """
    B, N, _, _ = batch.agent_position.shape
    prefix = _forecast_prefix(winner, winner_agents, regress_agents, score_target)
    cached = _cached(batch, ForecastTargets, prefix, "valid", (B, N, future_steps))
    if cached is not None:
        return cached
    target = batch.agent_position[:, :, HISTORY_STEPS:]
    if target.shape[2] != future_steps:
        raise ValueError(
            f"batch.agent_position: expected {HISTORY_STEPS + future_steps} steps (history + "
            f"forecast), got {batch.agent_position.shape[2]}"
        )
    valid = batch.agent_valid[:, :, HISTORY_STEPS:] & batch.agent_present.unsqueeze(-1)
    weights = winner_weights(valid, agent_set(batch, winner_agents), winner)
    scene_ok = weights.ok.to(WEIGHT_DTYPE)
    regressed = valid & agent_set(batch, regress_agents).unsqueeze(-1)
    sel = regressed.to(WEIGHT_DTYPE) * scene_ok.view(B, 1, 1)  # (B, N, T)
    metric = None
    if ScoreTarget(score_target) == ScoreTarget.METRIC:
        metric = winner_weights(valid, batch.scored(), Winner.FDE)
    fde = winner_weights(valid, batch.agent_present, Winner.FDE)
    fde_ok = fde.ok.to(WEIGHT_DTYPE)
    return ForecastTargets(
        target=target,
        valid=valid,
        winner=weights,
        scene_ok=scene_ok,
        scene_count=scene_ok.sum(),
        regressed=sel,
        regressed_count=sel.sum(),
        fde=fde,
        fde_ok=fde_ok,
        fde_count=fde_ok.sum(),
        metric=metric,
    )


def derive_finetune(batch: SceneBatch, targets: bool = True, **options: str) -> dict[str, Tensor]:
    """``SceneBatch.derived`` of a fine-tuning or inference batch: the encoder's inputs and
    (``targets``, a batch with futures) the loss's targets for ``options`` (the keywords of
    :func:`forecast_targets`: ``winner``, ``winner_agents``, ``regress_agents``,
    ``score_target``)."""
    out = flatten(encoder_inputs(batch), InputGroup.ENCODER)
    if targets:
        t = forecast_targets(batch, **options)  # type: ignore[arg-type]
        out.update(flatten(t, _forecast_prefix(**_forecast_options(options))))
    return out


# --------------------------------------------------------------------------- pre-training


@dataclass(frozen=True)
class PretrainInputs:
    """What :meth:`~decamp.model.pretrain.DecampPretrain.forward` reads of a masked batch.

    Token order S = 2N + L: history tokens, future tokens, lanes. The trajectory tokens of
    a view are packed from the joint (B, 2, N) axis of history and future tokens.

    Attributes:
        anchors: the tokens' anchor poses.
        pose: (B · (N + L), ANCHOR_FEATURES) their pose features (agents, then lanes).
        keys: (VIEWS, B, S) bool, the tokens with a valid step in each view.
        token_present: (B, S) bool, the present tokens.
        bias: (VIEWS + 1, B, 1, 1, S) float32 key-padding biases of the visible view, the
            masked view and the present tokens.
        visible_tokens / visible_lanes: the visible view's packed trajectory / lane tokens.
        masked_tokens / masked_lanes: the masked view's.
    """

    anchors: SceneAnchors
    pose: Tensor
    keys: Tensor
    token_present: Tensor
    bias: Tensor
    visible_tokens: PackedTokens
    visible_lanes: PackedTokens
    masked_tokens: PackedTokens
    masked_lanes: PackedTokens

    def view_tokens(self, view: int) -> tuple[PackedTokens, PackedTokens]:
        """(trajectory, lane) tokens of ``view`` (VISIBLE or MASKED)."""
        if view == VISIBLE:
            return self.visible_tokens, self.visible_lanes
        return self.masked_tokens, self.masked_lanes


def checked_masks(batch: SceneBatch, lane_points: int) -> tuple[Tensor, Tensor, Tensor]:
    """The three masks of a pre-training batch, shape-checked (no device sync).

    Raises:
        ValueError: a mask is missing or has the wrong shape, or the steps or lane points
            differ from the model's.
    """
    B, N, Ts, _ = batch.agent_position.shape
    B, L, P, _ = batch.lane_points.shape
    if Ts - HISTORY_STEPS != FUTURE_STEPS:
        raise ValueError(
            f"batch.agent_position: expected {HISTORY_STEPS + FUTURE_STEPS} steps, got {Ts}"
        )
    if lane_points != P:
        raise ValueError(
            f"batch.lane_points: expected {lane_points} points per lane "
            f"(transform.lane_points), got {P}"
        )
    expected = {
        "history_mask": (batch.history_mask, (B, N, HISTORY_STEPS)),
        "future_mask": (batch.future_mask, (B, N, Ts - HISTORY_STEPS)),
        "lane_mask": (batch.lane_mask, (B, L, P)),
    }
    out = []
    for name, (mask, shape) in expected.items():
        if mask is None:
            raise ValueError(f"batch.{name}: pre-training needs masks, got None")
        if tuple(mask.shape) != shape or mask.dtype != torch.bool:
            raise ValueError(
                f"batch.{name}: expected bool {shape}, got {mask.dtype} {tuple(mask.shape)}"
            )
        out.append(mask)
    return out[0], out[1], out[2]


def _token_steps(x: Tensor, kind_dim: int) -> Tensor:
    """Split the TOTAL_STEPS step axis (last) into a history and a future token of
    FUTURE_STEPS steps each, stacked at ``kind_dim``; the history is zero-padded (invalid
    steps) at its end, which no embedder reads.

    (..., T) → (..., 2 at kind_dim, ..., FUTURE_STEPS), e.g. (V, B, N, F, T) with
    ``kind_dim=2`` → (V, B, 2, N, F, FUTURE_STEPS).
    """
    history = torch.nn.functional.pad(x[..., :HISTORY_STEPS], (0, FUTURE_STEPS - HISTORY_STEPS))
    return torch.stack([history, x[..., HISTORY_STEPS:]], dim=kind_dim)


def _kind_rows(history: Tensor | None, future: Tensor | None, N: int) -> Tensor | None:
    """The loader's packing rows of one view's history and future tokens (``b·N + n``) as
    rows of the joint (B, 2, N) token axis (``b·2N + kind·N + n``)."""
    if history is None or future is None:
        return None
    h = history + history.div(N, rounding_mode="floor") * N
    f = future + future.div(N, rounding_mode="floor") * N + N
    return torch.cat([h, f])


def _view_rows(batch: SceneBatch, N: int) -> tuple[tuple[Tensor | None, Tensor | None], ...]:
    """(trajectory rows, lane rows) of the visible and the masked view (None: none given)."""
    return (
        (
            _kind_rows(
                batch.packing(TokenRows.VISIBLE_HISTORY),
                batch.packing(TokenRows.VISIBLE_FUTURE),
                N,
            ),
            batch.packing(TokenRows.VISIBLE_LANE),
        ),
        (
            _kind_rows(
                batch.packing(TokenRows.MASKED_HISTORY), batch.packing(TokenRows.MASKED_FUTURE), N
            ),
            batch.packing(TokenRows.MASKED_LANE),
        ),
    )


def pretrain_inputs(batch: SceneBatch, lane_points: int) -> PretrainInputs:
    """The masked batch's :class:`PretrainInputs`: the loader's, or computed here.

    Raises:
        ValueError: as :func:`checked_masks`.
    """
    history_mask, future_mask, lane_mask = checked_masks(batch, lane_points)
    B, N, _, _ = batch.agent_position.shape
    L = batch.lane_points.shape[1]
    cached = _cached(batch, PretrainInputs, InputGroup.PRETRAIN, "keys", (VIEWS, B, 2 * N + L))
    if cached is not None:
        return cached
    anchors = scene_anchors(batch)
    # every view's validity at once: (V, ...) with V = (visible, masked)
    valid = batch.agent_valid & batch.agent_present.unsqueeze(-1)
    hidden = torch.cat([history_mask, future_mask], dim=-1)
    steps = torch.stack([valid & ~hidden, valid & hidden])  # (V, B, N, T)
    present_l = batch.lane_present.unsqueeze(-1)
    points = torch.stack([present_l & ~lane_mask, present_l & lane_mask])  # (V, B, L, P)
    # history and future tokens as one (B, 2, N) token axis of FUTURE_STEPS steps each
    tok_valid = _token_steps(steps, kind_dim=2)  # (V, B, 2, N, Tf)
    tok_feats = _token_steps(
        trajectory_features(
            batch.agent_position,
            batch.agent_heading,
            batch.agent_velocity,
            steps,
            anchors.agent,
            token_starts=(HISTORY_STEPS,),
        ),
        kind_dim=2,
    )  # (V, B, 2, N, F, Tf)
    lane_feats = lane_features(
        batch.lane_points, batch.lane_width, batch.lane_intersection, points, anchors.lane
    )  # (V, B, L, F, P)
    keys = torch.cat([tok_valid.any(dim=-1).view(VIEWS, B, 2 * N), points.any(dim=-1)], -1)
    token_present = torch.cat([batch.agent_present, batch.agent_present, batch.lane_present], 1)
    bias = key_padding_bias(torch.cat([keys.view(VIEWS * B, -1), token_present]))
    rows = _view_rows(batch, N)
    packed = [
        (
            pack_tokens(tok_feats[view], tok_valid[view], rows[view][0]),
            pack_tokens(lane_feats[view], points[view], rows[view][1]),
        )
        for view in (VISIBLE, MASKED)
    ]
    return PretrainInputs(
        anchors=anchors,
        pose=_token_pose(anchors),
        keys=keys,
        token_present=token_present,
        bias=bias.view(VIEWS + 1, B, *bias.shape[1:]),
        visible_tokens=packed[VISIBLE][0],
        visible_lanes=packed[VISIBLE][1],
        masked_tokens=packed[MASKED][0],
        masked_lanes=packed[MASKED][1],
    )


@dataclass(frozen=True)
class PretrainTargets:
    """What :func:`~decamp.model.pretrain.pretrain_losses` reads of a masked batch.

    Attributes:
        step_weight: (B, N, T) float, the masked valid steps of present agents.
        history_count / future_count: () their number among the history / future steps.
        position: (B, N, T, 2) every step's position relative to the agent's anchor.
        speed: (B, N, T) every step's speed |velocity|.
        lane_position: (B, L, P, 2) every lane point relative to the lane's anchor.
        lane_weight: (B, L, P) float, the masked points of present lanes.
        lane_count: () their number.
    """

    step_weight: Tensor
    history_count: Tensor
    future_count: Tensor
    position: Tensor
    speed: Tensor
    lane_position: Tensor
    lane_weight: Tensor
    lane_count: Tensor


def pretrain_targets(
    batch: SceneBatch, agent_anchor: Tensor | None = None, lane_anchor: Tensor | None = None
) -> PretrainTargets:
    """The masked batch's :class:`PretrainTargets`: the loader's, or computed here (relative
    to ``agent_anchor`` (B, N, 2) and ``lane_anchor`` (B, L, 2) when given, the batch's
    :func:`scene_anchors` otherwise).

    Raises:
        ValueError: as :func:`checked_masks`.
    """
    history_mask, future_mask, lane_mask = checked_masks(batch, batch.lane_points.shape[2])
    B, N, Ts, _ = batch.agent_position.shape
    group = InputGroup.PRETRAIN_TARGETS
    cached = _cached(batch, PretrainTargets, group, "step_weight", (B, N, Ts))
    if cached is not None:
        return cached
    if agent_anchor is None or lane_anchor is None:
        anchors = scene_anchors(batch)
        agent_anchor, lane_anchor = anchors.agent, anchors.lane
    present = batch.agent_present.unsqueeze(-1)
    hidden = torch.cat([history_mask, future_mask], dim=-1)
    w = (hidden & batch.agent_valid & present).to(WEIGHT_DTYPE)  # (B, N, T)
    w_h, w_f = (part.sum() for part in w.split([HISTORY_STEPS, FUTURE_STEPS], dim=-1))
    w_l = (lane_mask & batch.lane_present.unsqueeze(-1)).to(WEIGHT_DTYPE)
    return PretrainTargets(
        step_weight=w,
        history_count=w_h,
        future_count=w_f,
        position=batch.agent_position - agent_anchor.unsqueeze(2),
        speed=torch.linalg.vector_norm(batch.agent_velocity, dim=-1),
        lane_position=batch.lane_points - lane_anchor.unsqueeze(2),
        lane_weight=w_l,
        lane_count=w_l.sum(),
    )


def derive_pretrain(batch: SceneBatch) -> dict[str, Tensor]:
    """``SceneBatch.derived`` of a masked pre-training batch: the model's inputs and the
    losses' targets."""
    lane_points = batch.lane_points.shape[2]
    inputs = pretrain_inputs(batch, lane_points)
    return {
        **flatten(inputs, InputGroup.PRETRAIN),
        **flatten(
            pretrain_targets(batch, inputs.anchors.agent, inputs.anchors.lane),
            InputGroup.PRETRAIN_TARGETS,
        ),
    }
