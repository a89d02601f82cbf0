"""Do the world scores read the scene, and could they? A probe of k* on frozen features.

For a fine-tuned multi-world model, over its labelled train scenes, the train scenes it did
not label (at most :data:`UNLABELLED_MAX_SCENES`) and the val scenes:

- k*, the metric's world (least mean FDE over SCORED ∪ FOCAL, as the evaluation picks it);
- the model's score cross-entropy on k* and top-1 hit, against the scene-blind constants:
  the val winners' own shares (in-sample marginal, and leave-one-out as the evaluation
  reports it), and the shares of the labelled and of the unlabelled train scenes' winners
  (add-one), which a pipeline could learn;
- calibrations of the model's logits: a temperature and a per-world bias fitted on the
  labelled or on the unlabelled train scenes (what a pipeline could do), and the
  temperature fitted on val itself (an oracle: the most a temperature can give);
- a probe: multinomial logistic regression of k* from the frozen features (the pooled scene
  token, the mode embedding and each world's mean generator features), trained on the
  labelled or on the unlabelled train scenes and scored on val, and 5-fold cross-validated
  on val. If none beats the constants, the scenes carry no cue of the winning world that
  these features hold.

    python -m tools.score_probe --model models/s0/finetune-pretrained.pt \\
        --train data/s0/scenes/train --val data/s0/scenes/val [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from decamp.data.batch import SceneBatch
from decamp.data.dataset import SceneDataset, make_loader
from decamp.eval.metrics import loo_marginal_cross_entropy, marginal_cross_entropy
from decamp.eval.probabilities import BELIEF_FLOOR, brier_optimal
from decamp.eval.run import load_forecaster, stored_params
from decamp.model import calibration
from decamp.model.forecast import MultiWorldForecaster
from decamp.model.layers import masked_mean
from decamp.train import checkpoint as ckpt
from decamp.train.tasks import label_subset
from tools.provenance import write_record

#: Folds of the cross-validated probe on val.
FOLDS = 5
#: L2 penalties tried for the probe (chosen by an inner split of its training scenes).
PENALTIES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
#: Scenes per inference batch.
BATCH = 64
#: The unlabelled train scenes the probe reads at most (the first ones, in store order).
UNLABELLED_MAX_SCENES = 5_000


@dataclass(frozen=True)
class Scenes:
    """One split's model outputs: (S, K) logits, (S,) k*, (S, F) probe features."""

    logits: np.ndarray
    best: np.ndarray
    features: np.ndarray


@torch.no_grad()
def _outputs(model: MultiWorldForecaster, batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor]:
    """(B, K) logits, (B,) k* (−1 where no scored agent is valid at the last step), and
    (B, K, F) features: pooled scene token ⊕ mode embedding ⊕ the world's mean hidden."""
    B, N, _, _ = batch.agent_position.shape
    out = model(batch, calibrated=False)  # the raw scores; the stored calibration apart
    scene = model.encoder(batch)
    context = masked_mean(scene.tokens, scene.valid)  # (B, D)
    K = model.modes
    _, hidden = model.generator(scene.tokens[:, :N], model.mode_embedding)  # (B, K, N, H)
    w = scene.valid[:, :N].to(hidden.dtype).view(B, 1, N, 1)
    world = (hidden * w).sum(2) / w.sum(2).clamp(min=1.0)  # (B, K, H)
    features = torch.cat(
        [context.unsqueeze(1).expand(B, K, -1), model.mode_embedding.expand(B, K, -1), world], -1
    )
    best, ok = calibration.metric_winner(out, batch)
    best = torch.where(ok, best, -1)
    return out["logits"].float(), best, features.float()


def collect(model: MultiWorldForecaster, store: Path, scenes: np.ndarray | None) -> Scenes:
    """The model's outputs over ``scenes`` of ``store`` (all when None), scenes with a k*."""
    parts: list[tuple[Tensor, Tensor, Tensor]] = []
    for batch in make_loader(SceneDataset(store), scenes, BATCH, shuffle=False):
        parts.append(_outputs(model, batch))
    logits, best, feats = (torch.cat(p) for p in zip(*parts, strict=True))
    keep = best >= 0
    return Scenes(logits[keep].numpy(), best[keep].numpy(), feats[keep].numpy())


def cross_entropy(logits: np.ndarray, best: np.ndarray) -> float:
    """Mean −log softmax(logits)[k*]: (S, K), (S,)."""
    return float(F.cross_entropy(torch.from_numpy(logits), torch.from_numpy(best)).item())


def brier_penalty(logits: np.ndarray, best: np.ndarray) -> float:
    """Mean (1 − p_k*)², what avgBrierMinFDE adds to AvgMinFDE: (S, K), (S,)."""
    p = torch.softmax(torch.from_numpy(np.ascontiguousarray(logits)).double(), -1).numpy()
    return float(((1.0 - p[np.arange(len(best)), best]) ** 2).mean())


def softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(-1, keepdims=True))
    return z / z.sum(-1, keepdims=True)


def top1(logits: np.ndarray, best: np.ndarray) -> float:
    return float((logits.argmax(-1) == best).mean())


def shares(best: np.ndarray, K: int, add: float = 0.0) -> np.ndarray:
    """(K,) winner shares, with ``add`` pseudo-counts per world."""
    counts = np.bincount(best, minlength=K).astype(np.float64) + add
    return counts / counts.sum()


def fit_temperature_bias(
    logits: np.ndarray, best: np.ndarray, bias: bool
) -> tuple[float, np.ndarray]:
    """:func:`decamp.model.calibration.fit_temperature_bias` on numpy arrays."""
    t, b = calibration.fit_temperature_bias(torch.from_numpy(logits), torch.from_numpy(best), bias)
    return t, b.numpy()


def _standardise(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both (S, K, F) feature sets standardised by ``train``'s per-feature mean and std."""
    train, test = train.astype(np.float64), test.astype(np.float64)
    mean, std = train.mean((0, 1)), train.std((0, 1)) + 1e-6
    return (train - mean) / std, (test - mean) / std


def _fit_probe(x: np.ndarray, y: np.ndarray, penalty: float) -> tuple[Tensor, Tensor]:
    """A shared linear score w·f(scene, k) + b_k over (S, K, F) features, L2 ``penalty``."""
    X, Y = torch.from_numpy(x).double(), torch.from_numpy(y)
    _, K, F_ = X.shape
    w = torch.zeros(F_, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(K, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=300, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(X @ w + b, Y) + penalty * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach(), b.detach()


def probe_logits(train: Scenes, test: Scenes, seed: int = 0) -> np.ndarray:
    """The probe trained on ``train`` (penalty by a 4:1 inner split), applied to ``test``."""
    xtr, xte = _standardise(train.features, test.features)
    order = np.random.default_rng(seed).permutation(len(train.best))
    cut = len(order) * 4 // 5
    fit, hold = order[:cut], order[cut:]
    scores = []
    for penalty in PENALTIES:
        w, b = _fit_probe(xtr[fit], train.best[fit], penalty)
        held = (torch.from_numpy(xtr[hold]) @ w + b).numpy()
        scores.append(cross_entropy(held, train.best[hold]))
    w, b = _fit_probe(xtr, train.best, PENALTIES[int(np.argmin(scores))])
    return (torch.from_numpy(xte) @ w + b).numpy()


def cross_validated_probe(val: Scenes, folds: int = FOLDS, seed: int = 0) -> np.ndarray:
    """Out-of-fold probe logits on val: each fold scored by a probe trained on the others."""
    order = np.random.default_rng(seed).permutation(len(val.best))
    out = np.zeros_like(val.logits)
    for f in range(folds):
        test = order[f::folds]
        train = np.setdiff1d(order, test)
        part = lambda idx: Scenes(val.logits[idx], val.best[idx], val.features[idx])  # noqa: E731
        out[test] = probe_logits(part(train), part(test), seed)
    return out


def report(model_path: Path, train_store: Path, val_store: Path) -> dict[str, float]:
    """Every figure of the module docstring for one model."""
    obj = ckpt.load_model_file(model_path)
    f = stored_params(model_path, obj).finetune
    model = load_forecaster(model_path)
    K = model.modes
    num_train = len(SceneDataset(train_store))
    labelled = label_subset(num_train, f.label_fraction, f.seed)
    unlabelled = np.setdiff1d(np.arange(num_train), labelled)[:UNLABELLED_MAX_SCENES]
    train = collect(model, train_store, labelled)
    val = collect(model, val_store, None)
    counts = np.bincount(val.best, minlength=K).astype(np.float64)

    def constant(fit: Scenes) -> np.ndarray:
        """The fit scenes' add-one winner shares, as (S_val, K) logits."""
        logits = np.broadcast_to(np.log(shares(fit.best, K, add=1.0)), val.logits.shape)
        return np.ascontiguousarray(logits)

    t_fit, b_fit = fit_temperature_bias(train.logits, train.best, bias=True)
    stored_t = float(model.score_temperature)
    stored_b = model.score_bias.double().numpy()
    t_only, _ = fit_temperature_bias(train.logits, train.best, bias=False)
    t_oracle, _ = fit_temperature_bias(val.logits, val.best, bias=False)
    probe = probe_logits(train, val)
    probe_cv = cross_validated_probe(val)
    loo = _loo_logits(val.best, K)
    variants = {
        "model": val.logits,
        "train_shares": constant(train),
        "temperature_train": val.logits / t_only,
        "temperature_bias_train": val.logits / t_fit + b_fit,
        "stored_calibration": val.logits / stored_t + stored_b,
        "temperature_oracle": val.logits / t_oracle,
        "probe": probe,
        "probe_cv": probe_cv,
        "marginal_loo": loo,
    }
    if len(unlabelled):
        pool = collect(model, train_store, unlabelled)
        t_pool, b_pool = fit_temperature_bias(pool.logits, pool.best, bias=True)
        variants.update(
            unlabelled_shares=constant(pool),
            temperature_bias_unlabelled=val.logits / t_pool + b_pool,
            probe_unlabelled=probe_logits(pool, val),
        )
    out = {
        "val_scenes": float(len(val.best)),
        "train_scenes": float(len(train.best)),
        "unlabelled_scenes": float(len(unlabelled)),
        "model_train_ce": cross_entropy(train.logits, train.best),
        "marginal_ce": marginal_cross_entropy(counts / counts.sum()),
        "marginal_ce_loo": loo_marginal_cross_entropy(counts),
        "majority_share": float(counts.max() / counts.sum()),
        "uniform_ce": math.log(K),
        "uniform_brier": (1.0 - 1.0 / K) ** 2,
        "temperature_train": t_only,
        "temperature_oracle": t_oracle,
    }
    for name, logits in variants.items():
        out[f"{name}_ce"] = cross_entropy(logits, val.best)
        out[f"{name}_top1"] = top1(logits, val.best)
        out[f"{name}_brier"] = brier_penalty(logits, val.best)
        sharp = np.log(np.clip(brier_optimal(softmax(logits)), BELIEF_FLOOR, None))
        out[f"{name}_brier_optimal"] = brier_penalty(sharp, val.best)
    return out


def _loo_logits(best: np.ndarray, K: int) -> np.ndarray:
    """(S, K) log of each scene's leave-one-out add-one shares (the evaluation's
    MarginalCE_LOO scores each scene so)."""
    counts = np.bincount(best, minlength=K).astype(np.float64)
    own = np.eye(K)[best]  # (S, K)
    return np.log((counts - own + 1.0) / (len(best) - 1.0 + K))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.score_probe", description=__doc__)
    parser.add_argument("--model", type=Path, required=True, action="append")
    parser.add_argument("--train", type=Path, required=True, action="append")
    parser.add_argument("--val", type=Path, required=True, action="append")
    parser.add_argument("--json", type=Path, help="write every model's figures here")
    args = parser.parse_args(argv)
    if not len(args.model) == len(args.train) == len(args.val):
        print("error: give one --train and one --val per --model", file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    rows = {}
    for model, train, val in zip(args.model, args.train, args.val, strict=True):
        rows[str(model)] = report(model, train, val)
        print(json.dumps({"model": str(model), **rows[str(model)]}))
    if args.json is not None:
        write_record(args.json, "make score-probe", models=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
