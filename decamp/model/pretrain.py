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
from decamp.data.batch import SceneBatch
from decamp.distributed import weighted_mean
from decamp.model.embedders import TokenKind
from decamp.model.encoder import SceneEncoder
from decamp.model.health import token_std
from decamp.model.inputs import MASKED, VISIBLE, pretrain_inputs, pretrain_targets
from decamp.model.layers import (
    CrossAttentionStack,
    Float32Linear,
    TransformerStack,
    cast_bias,
    init_tensor,
    init_weights,
)
from decamp.params import ModelParams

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
        B, N, _, _ = batch.agent_position.shape
        B, L, P, _ = batch.lane_points.shape
        D = self.mask_query.shape[1]
        enc = self.encoder
        inputs = pretrain_inputs(batch, self.lane_points)
        anchors, keys, token_present = inputs.anchors, inputs.keys, inputs.token_present
        bias_v, bias_m, bias_p = cast_bias(inputs.bias, inputs.bias).unbind(0)
        priors = enc.priors(
            inputs.pose, batch.agent_type, batch.lane_type, (TokenKind.HISTORY, TokenKind.FUTURE)
        )

        def embed(view: int) -> Tensor:
            traj_tokens, lane_tokens = inputs.view_tokens(view)
            traj = enc.embed_trajectories(traj_tokens, (B, 2 * N))
            lanes = enc.embed_lanes(lane_tokens, (B, L))
            return torch.cat([traj, lanes], dim=1) + priors

        encoded_v = enc.encode(embed(VISIBLE), keys[VISIBLE], bias_v)
        out: dict[str, Tensor] = {"agent_anchor": anchors.agent, "lane_anchor": anchors.lane}
        if alignment:
            with torch.no_grad(), _eval_mode(enc):
                out["target"] = enc.encode(embed(MASKED), keys[MASKED], bias_m).detach()
        out["target_valid"] = keys[MASKED]
        query = self.mask_query
        kinds = (TokenKind.HISTORY, TokenKind.FUTURE)
        queries = priors + torch.cat(
            [query[k].expand(N, D) for k in kinds] + [query[TokenKind.LANE].expand(L, D)]
        )
        regressed = self.regressor(queries, encoded_v, keys[VISIBLE], bias_v)
        out["regressed"] = regressed
        if spatial:
            s = self.spatial_decoder(regressed, token_present, bias_p)
            out["history_position"] = self.history_position_head(s[:, :N]).view(
                B, N, HISTORY_STEPS, XY
            )
            out["future_position"] = self.future_position_head(s[:, N : 2 * N]).view(
                B, N, FUTURE_STEPS, XY
            )
            out["lane_position"] = self.lane_position_head(s[:, 2 * N :]).view(B, L, P, XY)
        if motion:
            m = self.motion_decoder(regressed, token_present, bias_p)
            out["history_speed"] = self.history_speed_head(m[:, :N])
            out["future_speed"] = self.future_speed_head(m[:, N : 2 * N])
        return out


# --------------------------------------------------------------------------- losses


def _step_error(history: Tensor, future: Tensor, target: Tensor) -> Tensor:
    """|prediction − target| at every agent step, averaged over a trailing coordinate axis.

    Args:
        history: (B, N, HISTORY_STEPS[, C]) predictions of the history tokens.
        future: (B, N, FUTURE_STEPS[, C]) predictions of the future tokens.
        target: (B, N, TOTAL_STEPS[, C]).

    Returns:
        (B, N, TOTAL_STEPS) float32.
    """
    err = (torch.cat([history, future], dim=2).float() - target.float()).abs()
    return err.mean(dim=-1) if err.dim() == 4 else err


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
    ``pretrain.spatial``, ``pretrain.motion``). Every mean is a part of one
    :func:`~decamp.distributed.weighted_mean` over the stacked sums and weights (one call,
    one all-reduce under DDP); the agent errors of both terms and both token kinds are
    computed over whole (B, N, TOTAL_STEPS) tensors.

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
    zero = torch.zeros((), device=out["regressed"].device)
    parts: dict[str, tuple[Tensor, Tensor]] = {}  # part -> (weighted sum, weight)
    extra: dict[str, Tensor] = {}
    if alignment:
        target = _require(out, "target", "alignment").detach()
        valid = out["target_valid"]
        goal = normalise_target(target, valid, target_norm)
        per_token = F.mse_loss(out["regressed"].float(), goal, reduction="none").mean(-1)
        w = valid.to(per_token.dtype)
        parts["align"] = ((per_token * w).sum(), w.sum())
        extra["target_std"] = token_std(target.float(), valid)
    if spatial or motion:
        targets = pretrain_targets(batch, out["agent_anchor"], out["lane_anchor"])
        w = targets.step_weight  # (B, N, T)
        errors = {}
        if spatial:
            errors["spatial"] = _step_error(
                _require(out, "history_position", "spatial"),
                _require(out, "future_position", "spatial"),
                targets.position,
            )
        if motion:
            errors["motion"] = _step_error(
                _require(out, "history_speed", "motion"),
                _require(out, "future_speed", "motion"),
                targets.speed,
            )
        # (E, B, N, T) -> per term and token kind: sums over the history and future steps
        kinds = [HISTORY_STEPS, FUTURE_STEPS]
        err_h, err_f = (torch.stack(list(errors.values())) * w).split(kinds, dim=-1)
        sums_h, sums_f = err_h.sum(dim=(1, 2, 3)), err_f.sum(dim=(1, 2, 3))
        for i, term in enumerate(errors):
            parts[f"{term}/history"] = (sums_h[i], targets.history_count)
            parts[f"{term}/future"] = (sums_f[i], targets.future_count)
    if spatial:
        lane_err = (_require(out, "lane_position", "spatial").float() - targets.lane_position).abs()
        w_l = targets.lane_weight
        parts["spatial/lane"] = ((lane_err.mean(dim=-1) * w_l).sum(), targets.lane_count)
    sums, weights = (torch.stack(x) for x in zip(*parts.values(), strict=True))
    means = dict(zip(parts, weighted_mean(sums, weights).unbind(), strict=True))
    terms = {
        term: sum((m for part, m in means.items() if part.split("/")[0] == term), zero)
        for term in ("align", "spatial", "motion")
    }
    loss = alpha * terms["align"] + terms["spatial"] + terms["motion"]
    return {"loss": loss, **terms, **extra}


def _require(out: dict[str, Tensor], key: str, switch: str) -> Tensor:
    if key not in out:
        raise ValueError(
            f"pretrain.{switch} is on but the model output has no '{key}': "
            f"call the model with {switch}=True"
        )
    return out[key]
