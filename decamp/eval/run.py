"""The evaluate and submit stages: batched inference over a scene store, metrics, submission.

``evaluate_models`` runs every fine-tuned model and the constant-velocity baseline over the
val store with the same loader, computes :mod:`decamp.eval.metrics` per batch (vectorised,
no per-scene loop), and returns the aggregates side by side plus one per-scene table.
``make_submission`` forecasts the test store, maps the worlds back to city coordinates and
writes an AV2 multi-agent parquet that av2's ``ChallengeSubmission`` has validated.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from decamp.choices import Probabilities
from decamp.constants import FUTURE_STEPS, HISTORY_STEPS
from decamp.data.batch import SceneBatch
from decamp.data.dataset import SceneDataset, make_loader
from decamp.data.store import SceneStore
from decamp.distributed import resolve_device
from decamp.eval.baselines import constant_velocity
from decamp.eval.metrics import (
    SCORE_KEYS,
    aggregate_metrics,
    concat_per_scene,
    per_scene_metrics,
    winner_shares,
)
from decamp.eval.probabilities import reported
from decamp.eval.submission import (
    build_submission,
    focal_tracks_from_raw,
    scored_tracks_from_raw,
    write_submission,
)
from decamp.eval.summary import CONSTANT_VELOCITY
from decamp.model.encoder import ENCODER_PREFIX
from decamp.model.forecast import MultiWorldForecaster, Task
from decamp.params import Params, ParamsError, from_stored
from decamp.train import checkpoint as ckpt


def stored_params(path: Path, obj: Mapping[str, Any]) -> Params:
    """The params stored in a loaded model file, validated as ``params.yaml`` is (finite
    numbers, seeds, the model's size: checked before any weight is built).

    Raises:
        CheckpointError: naming the file and the first bad param.
    """
    try:
        return from_stored(obj["params"])
    except ParamsError as exc:
        raise ckpt.CheckpointError(f"{path}: stored params: {exc}") from exc


def forecaster_of(path: Path, obj: Mapping[str, Any], params: Params) -> MultiWorldForecaster:
    """The fine-tuned model of a loaded model file ``obj`` with its ``params`` (in train mode,
    on the CPU).

    Raises:
        CheckpointError: in one line naming ``path``: the weights are a pre-training model's
            (no world generator or score head), or do not fit the stored params.
    """
    model = MultiWorldForecaster.from_params(params.model, params.finetune)
    state = obj["model"]
    expected, found = set(model.state_dict()), set(state)
    heads = sorted(k for k in expected - found if not k.startswith(ENCODER_PREFIX))
    if heads and found - expected:
        raise ckpt.CheckpointError(
            f"{path}: a pre-training model file, not a fine-tuned one (no {heads[0]!r}: it has "
            "no world generator or score head); pass a `decamp finetune` model file"
        )
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:  # torch's message spans lines: one per mismatched key
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise ckpt.CheckpointError(
            f"{path}: weights do not fit the stored params: {' '.join(lines[1:3])}"
        ) from exc
    return model


def load_forecaster(path: Path, device: torch.device | str = "cpu") -> MultiWorldForecaster:
    """A fine-tuned model from its model file (sizes from the params stored in it)."""
    obj = ckpt.load_model_file(Path(path))
    model = forecaster_of(Path(path), obj, stored_params(Path(path), obj))
    return model.to(device).eval()


@torch.no_grad()
def forecast(
    model: MultiWorldForecaster, batch: SceneBatch, device: torch.device
) -> tuple[np.ndarray, np.ndarray]:
    """Worlds (B, K, N, FUTURE_STEPS, 2) in the ego frame and probabilities (B, K).

    A single-agent model's K trajectories of the focal track are put on the focal row of
    the N rows; the other rows stay 0 (use :func:`forecast_mask` for the rows it covers).
    """
    out = model(batch.to(device))
    prob = torch.softmax(out["logits"].float(), dim=-1).cpu().numpy()
    pred = out["trajectory"].float().cpu().numpy()
    index = out.get("agent_index")
    if index is None:
        return pred, prob
    B, K, _, T, _ = pred.shape
    full = np.zeros((B, K, batch.agent_position.shape[1], T, 2), dtype=pred.dtype)
    full[np.arange(B), :, index.cpu().numpy()[:, 0]] = pred[:, :, 0]
    return full, prob


def forecast_mask(model: MultiWorldForecaster, batch: SceneBatch) -> torch.Tensor:
    """(B, N) bool: the agents a model's forecast is judged on — SCORED ∪ FOCAL for the
    multi-world task, the focal track alone for the single-agent one."""
    return batch.focal_mask() if model.task == Task.SINGLE_AGENT else batch.scored()


@dataclass(frozen=True)
class Evaluation:
    """Aggregates per method and one per-scene table."""

    metrics: dict[str, dict[str, float]]
    #: (K,) share of scenes each world wins, per learned model (never CV: its worlds tie).
    winner_shares: dict[str, np.ndarray]
    per_scene: pl.DataFrame
    #: a few scenes' worlds for figures: method -> (indices, worlds, probs)
    examples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]


def _metrics_of(
    batch: SceneBatch,
    pred: np.ndarray,
    beliefs: np.ndarray,
    miss: float,
    scored: torch.Tensor,
    probabilities: str,
) -> dict[str, np.ndarray]:
    """Per-scene metrics over the ``scored`` (B, N) rows; a single-agent model is scored on
    its focal row only, so its multi-world figures equal its single-agent ones. The Brier
    terms read the reported probabilities of ``beliefs`` (``eval.probabilities``), the
    score cross-entropy and top-1 the beliefs."""
    gt = batch.agent_position[:, :, HISTORY_STEPS:].numpy()
    valid = batch.agent_valid[:, :, HISTORY_STEPS:].numpy()
    focal = batch.focal_mask().numpy()
    return per_scene_metrics(
        pred,
        reported(beliefs, probabilities),
        gt,
        scored.numpy(),
        focal,
        miss,
        valid,
        invalid_policy="exclude",
        beliefs=beliefs,
    )


def evaluate_models(
    scenes_dir: Path,
    models: Mapping[str, Path],
    *,
    modes: int,
    miss_threshold: float,
    batch_size: int,
    example_scenes: int = 0,
    device: str = "auto",
    probabilities: str = Probabilities.BRIER,
) -> Evaluation:
    """Every model of ``models`` and constant velocity on one scene store.

    Args:
        scenes_dir: the val scene store.
        models: method name -> fine-tuned model file.
        modes: K of the constant-velocity baseline (``finetune.modes``).
        miss_threshold: metres (``eval.miss_threshold``).
        batch_size: scenes per inference batch.
        example_scenes: keep the worlds of the first this many scenes for figures.
        device: inference device: ``auto`` (CUDA when present), ``cpu``, ``cuda``, ``cuda:N``.
        probabilities: the probabilities the Brier metrics read (``eval.probabilities``);
            the example worlds keep the scores' softmax.
    """
    dev = resolve_device(device)
    dataset = SceneDataset(scenes_dir)
    nets = {name: load_forecaster(path, dev) for name, path in models.items()}
    parts: dict[str, list[dict[str, np.ndarray]]] = {
        name: [] for name in [*nets, CONSTANT_VELOCITY]
    }
    examples: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {k: [] for k in parts}
    loader = make_loader(dataset, None, batch_size, shuffle=False)
    with torch.no_grad():
        for batch in loader:
            preds = {name: forecast(net, batch, dev) for name, net in nets.items()}
            preds[CONSTANT_VELOCITY] = constant_velocity(
                batch.agent_position[:, :, :HISTORY_STEPS].numpy(),
                batch.agent_valid[:, :, :HISTORY_STEPS].numpy(),
                modes,
            )
            idx = batch.scene_index.numpy()
            keep = idx < example_scenes
            for name, (pred, prob) in preds.items():
                rows = forecast_mask(nets[name], batch) if name in nets else batch.scored()
                parts[name].append(
                    _metrics_of(batch, pred, prob, miss_threshold, rows, probabilities)
                )
                if keep.any():
                    examples[name].append((idx[keep], pred[keep], prob[keep]))
    store = SceneStore(scenes_dir)
    ids = store.scenes_table().sort("scene")["scenario_id"]
    metrics: dict[str, dict[str, float]] = {}
    shares: dict[str, np.ndarray] = {}
    tables = []
    for name, chunks in parts.items():
        per_scene = concat_per_scene(chunks)
        metrics[name] = {k: float(v) for k, v in aggregate_metrics(per_scene).items()}
        if name != CONSTANT_VELOCITY:
            shares[name] = winner_shares(per_scene)
        else:  # K identical worlds: the argmin always takes world 0, and so does argmax p
            for key in ("WinnerShareMin", *SCORE_KEYS):
                metrics[name][key] = float("nan")
        cols = {k: v for k, v in per_scene.items() if v.ndim == 1}
        tables.append(pl.DataFrame({"method": name, "scenario_id": ids, **cols}))
    merged_examples = {name: _merge_examples(ex) for name, ex in examples.items() if ex}
    return Evaluation(metrics, shares, pl.concat(tables, how="diagonal"), merged_examples)


def _merge_examples(
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate (indices, worlds (b, K, N, T, 2), probs) of batches padded to different N."""
    N = max(p[1].shape[2] for p in parts)
    worlds = [np.pad(w, [(0, 0), (0, 0), (0, N - w.shape[2]), (0, 0), (0, 0)]) for _, w, _ in parts]
    return (
        np.concatenate([p[0] for p in parts]),
        np.concatenate(worlds),
        np.concatenate([p[2] for p in parts]),
    )


def make_submission(
    scenes_dir: Path,
    raw_dir: Path,
    model_file: Path,
    out_path: Path,
    *,
    batch_size: int,
    device: str = "auto",
    probabilities: str = Probabilities.BRIER,
) -> tuple[Path, int, int]:
    """Forecast every test scene and write a validated AV2 submission: the multi-agent
    challenge's (every scored track) or, for a single-agent model, the single-agent
    challenge's (the focal track of every scenario).

    Args:
        scenes_dir: the test scene store.
        raw_dir: the raw test split (the scored tracks every scenario must have).
        model_file: a fine-tuned model file.
        out_path: the parquet to write.
        probabilities: the worlds' probabilities written (``eval.probabilities``).

    Returns:
        (path, scenarios, rows written).

    Raises:
        SubmissionError: a scenario or scored track is missing, or av2 rejects the file.
    """
    dev = resolve_device(device)
    model = load_forecaster(model_file, dev)
    store = SceneStore(scenes_dir)
    scenario_ids = store.scenes_table().sort("scene")["scenario_id"].to_numpy()
    # track ids per scene in store row order; every stored scene has at least the AV row
    per_scene = (
        store.agents_table()
        .sort("scene", "row")
        .group_by("scene", maintain_order=True)
        .agg("track_id")
    )
    if per_scene.height != store.num_scenes:
        raise ValueError(
            f"{scenes_dir}: agents table covers {per_scene.height} of {store.num_scenes} scenes"
        )
    tracks: list[list[str]] = per_scene["track_id"].to_list()
    single = model.task == Task.SINGLE_AGENT
    frames = []
    loader = make_loader(SceneDataset(scenes_dir), None, batch_size, shuffle=False)
    for batch in loader:
        pred, prob = forecast(model, batch, dev)
        idx = batch.scene_index.numpy()
        if pred.shape[3] != FUTURE_STEPS:
            raise ValueError(
                f"{model_file}: predicts {pred.shape[3]} steps, AV2 needs {FUTURE_STEPS}"
            )
        frames.append(
            build_submission(
                pred,
                reported(prob, probabilities),
                scenario_ids[idx].tolist(),
                [tracks[i] for i in idx],
                forecast_mask(model, batch).numpy(),
                batch.origin.numpy(),
                batch.theta.numpy(),
            )
        )
    table = pl.concat(frames)
    files = sorted(Path(raw_dir).glob("*/scenario_*.parquet"))
    expected = focal_tracks_from_raw(files) if single else scored_tracks_from_raw(files)
    path = write_submission(table, out_path, expected)
    return path, store.num_scenes, table.height
