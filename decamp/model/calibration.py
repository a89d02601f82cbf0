"""Post-fit calibration of the world scores (``finetune.score_calibration``).

The world AV2's multi-world metrics pick in a scene, k* (least mean FDE over SCORED ∪ FOCAL,
the world whose probability avgBrierMinFDE reads), is what the scores should predict. On the
default the fine-tuned score head is over-confident: its cross-entropy against k* is worse
than a scene-blind constant's (docs/findings.md, the world scores). A temperature T and a
per-world bias b, ``logits / T + b``, fitted by cross-entropy on train scenes after the last
epoch, pull the scores towards what the scene does support: T > 1 flattens
a confidence the data do not back, b moves them towards the worlds' win shares. One
pseudo-scene per world (zero logits, that world the winner) is added to the fit, the
add-one of the shares, so a world that never wins on the fit scenes keeps a finite bias.

The fit scenes (``finetune.calibration_scenes``, :func:`decamp.train.tasks.calibration_subset`)
are by default the train scenes fine-tuning did not label: held out from the fit the scores
came from, where the labelled ones are in-sample. With 300 labelled scenes the fitted
constant part (b) is mostly the labelled scenes' win shares, which miss the val shares by
sampling noise alone (docs/findings.md, the world scores).

The fit is K + 1 numbers by L-BFGS on (S, K) logits: milliseconds; the cost is one
inference pass over at most :data:`CALIBRATION_MAX_SCENES` scenes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from decamp.constants import HISTORY_STEPS
from decamp.data.batch import SceneBatch
from decamp.model.forecast import MultiWorldForecaster, Winner, forecast_rows, winner_errors

#: The train scenes a calibration reads at most (the first ones, in store order).
CALIBRATION_MAX_SCENES = 20_000
#: L-BFGS iterations of the fit (it converges in a few dozen on K + 1 parameters).
FIT_ITERATIONS = 200


@dataclass(frozen=True)
class Calibration:
    """A fitted calibration and what it did on its fit scenes."""

    temperature: float
    bias: Tensor  # (K,)
    scenes: int
    ce_before: float
    ce_after: float


def metric_winner(out: dict[str, Tensor], batch: SceneBatch) -> tuple[Tensor, Tensor]:
    """The world AV2's multi-world metrics pick per scene, and which scenes have one.

    Args:
        out: :meth:`MultiWorldForecaster.forward` output (``trajectory`` (B, K, M, T, 2)).
        batch: the batch, with future steps.

    Returns:
        ``best`` (B,) int64 k*, and ``ok`` (B,) bool: a scored agent is valid at the last step.
    """
    rows = forecast_rows(out, batch)
    target = rows.agent_position[:, :, HISTORY_STEPS:]
    valid = rows.agent_valid[:, :, HISTORY_STEPS:] & rows.agent_present.unsqueeze(-1)
    dist = torch.linalg.vector_norm(out["trajectory"] - target.unsqueeze(1), dim=-1)
    error, ok = winner_errors(dist, valid, rows.scored(), Winner.FDE)
    return error.argmin(-1), ok


@torch.no_grad()
def collect_scores(
    model: nn.Module, batches: Iterable[SceneBatch], device: torch.device
) -> tuple[Tensor, Tensor]:
    """The model's raw (uncalibrated) logits and k* over ``batches``, in eval mode.

    Returns:
        ``logits`` (S, K) float64 and ``best`` (S,) of the S scenes that have a k*.
    """
    was_training = model.training
    model.eval()
    parts: list[tuple[Tensor, Tensor]] = []
    try:
        for batch in batches:
            batch = batch.to(device)
            out = model(batch, calibrated=False)
            best, ok = metric_winner(out, batch)
            parts.append((out["logits"][ok].double().cpu(), best[ok].cpu()))
    finally:
        model.train(was_training)
    if not parts:
        return torch.zeros(0, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.int64)
    logits, best = (torch.cat(p) for p in zip(*parts, strict=True))
    return logits, best


def fit_temperature_bias(logits: Tensor, best: Tensor, bias: bool = True) -> tuple[float, Tensor]:
    """``logits / T (+ b)`` minimising the cross-entropy against ``best``, by L-BFGS.

    Args:
        logits: (S, K) raw logits.
        best: (S,) k* of each scene.
        bias: fit the per-world bias too (with one pseudo-scene per world, see the module).

    Returns:
        ``T`` and ``b`` (K,) float64 (zeros without ``bias``).
    """
    _, K = logits.shape  # (S, K)
    x, y = logits.double(), best.long()
    if bias:
        x = torch.cat([x, torch.zeros(K, K, dtype=x.dtype)])
        y = torch.cat([y, torch.arange(K)])
    log_t = torch.zeros((), dtype=torch.float64, requires_grad=True)
    b = torch.zeros(K, dtype=torch.float64, requires_grad=bias)
    params = [log_t, b] if bias else [log_t]
    opt = torch.optim.LBFGS(params, max_iter=FIT_ITERATIONS, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(x / log_t.exp() + b, y)
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    return float(log_t.detach().exp()), b.detach()


def calibrate(
    model: MultiWorldForecaster, batches: Iterable[SceneBatch], device: torch.device
) -> Calibration | None:
    """Fit the model's score calibration on ``batches`` and set it; None (nothing set) when
    no scene of them has a k*."""
    logits, best = collect_scores(model, batches, device)
    if len(best) == 0:
        return None
    temperature, bias = fit_temperature_bias(logits, best)
    model.set_score_calibration(temperature, bias)
    after = logits / temperature + bias
    return Calibration(
        temperature=temperature,
        bias=bias,
        scenes=len(best),
        ce_before=float(F.cross_entropy(logits, best)),
        ce_after=float(F.cross_entropy(after, best)),
    )
