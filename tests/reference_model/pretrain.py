"""DECAMP pre-training (paper section III-B): siamese encoder, context regressor, dual decoder.

Token order of every pre-training sequence: N history tokens, N future tokens, L lane
tokens (S = 2N + L). For each token the batch's mask splits its valid steps into a
*visible* view (``valid & ~mask``) and a *masked* view (``valid & mask``); both views go
through the same embedders and encoder P_e:

- ``E_v = P_e(visible views)`` with gradient;
- ``E_m = P_e(masked views)`` under ``torch.no_grad()`` and with dropout off (the
  encoder is put in eval mode for that pass only): the alignment target, never a path
  for gradient.

The alignment loss compares ``R_m`` with ``E_m`` after :func:`normalise_target`: the paper's
literal MSE (``none``), a parameter-free LayerNorm per token (``layer``, I-JEPA), or each
feature normalised over the scene's target tokens (``instance``, data2vec), which removes
the one direction a collapsing encoder can hide in: every token alike.

The context regressor (cross-attention blocks) turns learnable mask queries plus each
token's anchor/type prior into ``R_m`` by attending to ``E_v``; the spatial and motion
decoders read ``R_m`` only. Losses live in :func:`pretrain_losses`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from decamp.choices import TargetNorm
from decamp.constants import FUTURE_STEPS, HISTORY_STEPS
from decamp.data.batch import SceneBatch, TokenRows
from decamp.distributed import weighted_mean
from decamp.model.health import token_std
from decamp.params import ModelParams
from tests.reference_model.embedders import TokenKind, lane_features, trajectory_features
from tests.reference_model.encoder import SceneEncoder, scene_anchors
from tests.reference_model.layers import (
    CrossAttentionStack,
    Float32Linear,
    TransformerStack,
    init_tensor,
    init_weights,
)

#: Coordinates per reconstructed point.
XY = 2
#: Variance floor of the instance-normalised target (as F.instance_norm's eps).
TARGET_NORM_EPS = 1e-5


def normalise_target(target: Tensor, valid: Tensor, how: str) -> Tensor:
    """E_m in the space the alignment loss compares it in.

    Args:
        target: (B, S, D) E_m.
        valid: (B, S) bool, the tokens with a masked view (the ones the loss covers).
        how: a :class:`TargetNorm` value.

    Returns:
        (B, S, D) float32: unchanged (``none``); LayerNorm over D without affine
        (``layer``); or every feature minus its mean over the scene's valid tokens, over
        its std there (``instance``).
    """
    t = target.float()
    norm = TargetNorm(how)
    if norm == TargetNorm.NONE:
        return t
    if norm == TargetNorm.LAYER:
        return F.layer_norm(t, (t.shape[-1],))
    w = valid.to(t.dtype).unsqueeze(-1)  # (B, S, 1)
    n = w.sum(dim=1, keepdim=True).clamp(min=1.0)
    mean = (t * w).sum(dim=1, keepdim=True) / n
    var = ((t - mean).square() * w).sum(dim=1, keepdim=True) / n
    return (t - mean) / torch.sqrt(var + TARGET_NORM_EPS)


@contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    """Temporarily switch ``module`` to eval mode (no dropout), restoring its mode after."""
    was_training = module.training
    module.train(False)
    try:
        yield
    finally:
        module.train(was_training)


class DecampPretrain(nn.Module):
    """The pre-training model: SceneEncoder + context regressor + spatial/motion decoders.

    Args:
        params: model sizes (``model.*``).
        lane_points: points per lane (``transform.lane_points``), the lane head's width.
        trajectory_width / lane_width: embedder widths (see :class:`SceneEncoder`).
    """

    def __init__(
        self,
        params: ModelParams,
        lane_points: int,
        trajectory_width: int | None = None,
        lane_width: int | None = None,
    ):
        super().__init__()
        D = params.dim
        self.lane_points = lane_points
        self.encoder = SceneEncoder(params, trajectory_width, lane_width)
        self.mask_query = nn.Parameter(torch.empty(len(TokenKind), D))
        self.regressor = CrossAttentionStack(
            D, params.heads, params.regressor_depth, params.mlp_ratio, params.dropout
        )
        self.spatial_decoder = TransformerStack(
            D, params.heads, params.spatial_decoder_depth, params.mlp_ratio, params.dropout
        )
        self.history_position_head = Float32Linear(D, HISTORY_STEPS * XY)
        self.future_position_head = Float32Linear(D, FUTURE_STEPS * XY)
        self.lane_position_head = Float32Linear(D, lane_points * XY)
        self.motion_decoder = TransformerStack(
            D, params.heads, params.motion_decoder_depth, params.mlp_ratio, params.dropout
        )
        self.history_speed_head = Float32Linear(D, HISTORY_STEPS)
        self.future_speed_head = Float32Linear(D, FUTURE_STEPS)
        for name, child in self.named_children():
            if name != "encoder":  # the encoder initialised itself
                child.apply(init_weights)
        init_tensor(self.mask_query)

    def forward(
        self,
        batch: SceneBatch,
        alignment: bool = True,
        spatial: bool = True,
        motion: bool = True,
    ) -> dict[str, Tensor]:
        """Run the pre-training model on a masked batch.

        Args:
            batch: padded scenes with ``history_mask``, ``future_mask`` and ``lane_mask``.
            alignment: compute the target ``E_m`` (the masked-view encoder pass).
            spatial: run the spatial decoder.
            motion: run the motion decoder.

        Returns:
            A dict of tensors (S = 2N + L tokens, history, future, lanes in that order):

            - ``regressed`` (B, S, D): R_m.
            - ``target`` (B, S, D): E_m, detached (only when ``alignment``).
            - ``target_valid`` (B, S) bool: present tokens with a non-empty masked view.
            - ``agent_anchor`` (B, N, 2), ``lane_anchor`` (B, L, 2).
            - ``history_position`` (B, N, HISTORY_STEPS, 2), ``future_position``
              (B, N, FUTURE_STEPS, 2), ``lane_position`` (B, L, P, 2): coordinates
              relative to the token's anchor at every step (only when ``spatial``).
            - ``history_speed`` (B, N, HISTORY_STEPS), ``future_speed`` (B, N,
              FUTURE_STEPS): speed at every step (only when ``motion``).

        Raises:
            ValueError: a mask is missing or has the wrong shape, or the lane count per
                token differs from ``lane_points``.
        """
        B, N, T, _ = batch.agent_position.shape
        B, L, P, _ = batch.lane_points.shape
        history_mask, future_mask, lane_mask = _checked_masks(batch, self.lane_points)
        anchors = scene_anchors(batch)
        present = batch.agent_present.unsqueeze(-1)
        hist, fut = slice(0, HISTORY_STEPS), slice(HISTORY_STEPS, T)
        valid_h = batch.agent_valid[:, :, hist] & present
        valid_f = batch.agent_valid[:, :, fut] & present
        valid_l = batch.lane_present.unsqueeze(-1).expand(B, L, P)
        views = {
            "visible": (valid_h & ~history_mask, valid_f & ~future_mask, valid_l & ~lane_mask),
            "masked": (valid_h & history_mask, valid_f & future_mask, valid_l & lane_mask),
        }
        view_rows = {
            "visible": (
                batch.packing(TokenRows.VISIBLE_HISTORY),
                batch.packing(TokenRows.VISIBLE_FUTURE),
                batch.packing(TokenRows.VISIBLE_LANE),
            ),
            "masked": (
                batch.packing(TokenRows.MASKED_HISTORY),
                batch.packing(TokenRows.MASKED_FUTURE),
                batch.packing(TokenRows.MASKED_LANE),
            ),
        }
        enc = self.encoder
        priors = torch.cat(
            [
                enc.agent_prior(
                    anchors.agent, anchors.agent_heading, batch.agent_type, TokenKind.HISTORY
                ),
                enc.agent_prior(
                    anchors.agent, anchors.agent_heading, batch.agent_type, TokenKind.FUTURE
                ),
                enc.lane_prior(anchors.lane, anchors.lane_heading, batch.lane_type),
            ],
            dim=1,
        )

        def embed(view: str) -> tuple[Tensor, Tensor]:
            vh, vf, vl = views[view]
            rh, rf, rl = view_rows[view]
            parts = [
                enc.embed_trajectories(_agent_features(batch, hist, vh, anchors.agent), vh, rh),
                enc.embed_trajectories(_agent_features(batch, fut, vf, anchors.agent), vf, rf),
                enc.embed_lanes(
                    lane_features(
                        batch.lane_points,
                        batch.lane_width,
                        batch.lane_intersection,
                        vl,
                        anchors.lane,
                    ),
                    vl,
                    rl,
                ),
            ]
            keys = torch.cat([vh.any(-1), vf.any(-1), vl.any(-1)], dim=1)
            return torch.cat(parts, dim=1) + priors, keys

        tokens_v, keys_v = embed("visible")
        encoded_v = enc.encode(tokens_v, keys_v)
        out: dict[str, Tensor] = {"agent_anchor": anchors.agent, "lane_anchor": anchors.lane}
        if alignment:
            with torch.no_grad(), _eval_mode(enc):
                tokens_m, keys_m = embed("masked")
                out["target"] = enc.encode(tokens_m, keys_m).detach()
        else:
            keys_m = torch.cat([v.any(-1) for v in views["masked"]], dim=1)
        out["target_valid"] = keys_m
        kinds = torch.cat(
            [
                torch.full((N,), int(TokenKind.HISTORY), dtype=torch.long, device=priors.device),
                torch.full((N,), int(TokenKind.FUTURE), dtype=torch.long, device=priors.device),
                torch.full((L,), int(TokenKind.LANE), dtype=torch.long, device=priors.device),
            ]
        )
        queries = self.mask_query[kinds].unsqueeze(0) + priors
        regressed = self.regressor(queries, encoded_v, keys_v)
        out["regressed"] = regressed
        token_present = torch.cat(
            [batch.agent_present, batch.agent_present, batch.lane_present], dim=1
        )
        if spatial:
            s = self.spatial_decoder(regressed, token_present)
            out["history_position"] = self.history_position_head(s[:, :N]).view(
                B, N, HISTORY_STEPS, XY
            )
            out["future_position"] = self.future_position_head(s[:, N : 2 * N]).view(
                B, N, FUTURE_STEPS, XY
            )
            out["lane_position"] = self.lane_position_head(s[:, 2 * N :]).view(B, L, P, XY)
        if motion:
            m = self.motion_decoder(regressed, token_present)
            out["history_speed"] = self.history_speed_head(m[:, :N])
            out["future_speed"] = self.future_speed_head(m[:, N : 2 * N])
        return out


def _agent_features(batch: SceneBatch, steps: slice, valid: Tensor, anchor: Tensor) -> Tensor:
    """Trajectory features of one token kind (history or future slice) in one view."""
    return trajectory_features(
        batch.agent_position[:, :, steps],
        batch.agent_heading[:, :, steps],
        batch.agent_velocity[:, :, steps],
        valid,
        anchor,
    )


def _checked_masks(batch: SceneBatch, lane_points: int) -> tuple[Tensor, Tensor, Tensor]:
    """The three masks of a pre-training batch, shape-checked (no device sync)."""
    B, N, T, _ = batch.agent_position.shape
    B, L, P, _ = batch.lane_points.shape
    if T - HISTORY_STEPS != FUTURE_STEPS:
        raise ValueError(
            f"batch.agent_position: expected {HISTORY_STEPS + FUTURE_STEPS} steps, got {T}"
        )
    if lane_points != P:
        raise ValueError(
            f"batch.lane_points: expected {lane_points} points per lane "
            f"(transform.lane_points), got {P}"
        )
    expected = {
        "history_mask": (batch.history_mask, (B, N, HISTORY_STEPS)),
        "future_mask": (batch.future_mask, (B, N, T - HISTORY_STEPS)),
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


# --------------------------------------------------------------------------- losses


def _masked_l1(pred: Tensor, target: Tensor, select: Tensor) -> Tensor:
    """Mean |pred − target| over the selected steps (every coordinate); 0 if none.

    Args:
        pred, target: (..., T) or (..., T, C).
        select: (..., T) bool.
    """
    err = (pred.float() - target.float()).abs()
    w = select.to(err.dtype)
    if err.dim() == w.dim() + 1:
        err = err.sum(dim=-1) / err.shape[-1]
    return weighted_mean((err * w).sum(), w.sum())


def pretrain_losses(
    out: dict[str, Tensor],
    batch: SceneBatch,
    alpha: float,
    alignment: bool,
    spatial: bool,
    motion: bool,
    target_norm: str = TargetNorm.NONE,
) -> dict[str, Tensor]:
    """The pre-training objective ``alpha * L_a + L_s + L_m`` (paper eq. 8, 10–12).

    - ``L_a``: MSE(R_m, stopgrad normalise(E_m)) (:func:`normalise_target` with
      ``target_norm``), mean over the feature axis and over the present tokens with a
      non-empty masked view. With it comes ``target_std`` (detached, not in the loss): the
      per-feature std of the raw E_m over those tokens, averaged over features; a collapsing
      encoder drives it to 0.
    - ``L_s``: L1 of the coordinates (relative to each token's anchor) over masked, valid
      steps, one mean per token kind (history, future, lane), summed.
    - ``L_m``: L1 of the speed ``|velocity|`` over masked, valid steps, history + future.

    A switched-off term is exactly 0 and not computed (``pretrain.alignment``,
    ``pretrain.spatial``, ``pretrain.motion``).

    Args:
        out: :meth:`DecampPretrain.forward` output (run with the same switches).
        batch: the batch it was computed on.
        alpha: weight of L_a (``pretrain.alpha``).

    Returns:
        ``{"loss", "align", "spatial", "motion"}`` (+ ``target_std`` with alignment), scalar
        tensors.

    Raises:
        ValueError: every term is off, or a term is on but its outputs are missing.
    """
    if not (alignment or spatial or motion):
        raise ValueError("pretrain.alignment/spatial/motion: at least one term must be on")
    device = out["regressed"].device
    zero = torch.zeros((), device=device)
    terms = {"align": zero, "spatial": zero, "motion": zero}
    T = batch.agent_position.shape[2]
    hist, fut = slice(0, HISTORY_STEPS), slice(HISTORY_STEPS, T)
    present = batch.agent_present.unsqueeze(-1)
    extra: dict[str, Tensor] = {}
    if alignment:
        target = _require(out, "target", "alignment").detach()
        valid = out["target_valid"]
        regressed = out["regressed"].float()
        goal = normalise_target(target, valid, target_norm)
        per_token = F.mse_loss(regressed, goal, reduction="none").mean(-1)
        w = valid.to(per_token.dtype)
        terms["align"] = weighted_mean((per_token * w).sum(), w.sum())
        extra["target_std"] = token_std(target.float(), valid)
    if spatial or motion:
        history_mask, future_mask, lane_mask = _checked_masks(batch, batch.lane_points.shape[2])
        sel_h = history_mask & batch.agent_valid[:, :, hist] & present
        sel_f = future_mask & batch.agent_valid[:, :, fut] & present
    if spatial:
        anchor = out["agent_anchor"].unsqueeze(2)
        sel_l = lane_mask & batch.lane_present.unsqueeze(-1)
        terms["spatial"] = (
            _masked_l1(
                _require(out, "history_position", "spatial"),
                batch.agent_position[:, :, hist] - anchor,
                sel_h,
            )
            + _masked_l1(
                _require(out, "future_position", "spatial"),
                batch.agent_position[:, :, fut] - anchor,
                sel_f,
            )
            + _masked_l1(
                _require(out, "lane_position", "spatial"),
                batch.lane_points - out["lane_anchor"].unsqueeze(2),
                sel_l,
            )
        )
    if motion:
        speed = torch.linalg.vector_norm(batch.agent_velocity, dim=-1)
        terms["motion"] = _masked_l1(
            _require(out, "history_speed", "motion"), speed[:, :, hist], sel_h
        ) + _masked_l1(_require(out, "future_speed", "motion"), speed[:, :, fut], sel_f)
    loss = alpha * terms["align"] + terms["spatial"] + terms["motion"]
    return {"loss": loss, **terms, **extra}


def _require(out: dict[str, Tensor], key: str, switch: str) -> Tensor:
    if key not in out:
        raise ValueError(
            f"pretrain.{switch} is on but the model output has no '{key}': "
            f"call the model with {switch}=True"
        )
    return out[key]
