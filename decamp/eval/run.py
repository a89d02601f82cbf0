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

import numpy as np
import polars as pl
import torch

from decamp.constants import FOCAL_CATEGORY, FUTURE_STEPS, HISTORY_STEPS
from decamp.data.batch import SceneBatch
from decamp.data.dataset import SceneDataset, make_loader
from decamp.data.store import SceneStore
from decamp.eval.baselines import constant_velocity
from decamp.eval.metrics import aggregate_metrics, concat_per_scene, per_scene_metrics
from decamp.eval.submission import build_submission, scored_tracks_from_raw, write_submission
from decamp.model.forecast import MultiWorldForecaster
from decamp.params import from_dict
from decamp.train import checkpoint as ckpt

CONSTANT_VELOCITY = "constant_velocity"


def load_forecaster(path: Path, device: torch.device | str = "cpu") -> MultiWorldForecaster:
    """A fine-tuned model from its model file (sizes from the params stored in it)."""
    obj = ckpt.load_model_file(Path(path))
    params = from_dict(obj["params"])
    model = MultiWorldForecaster.from_params(params.model, params.finetune)
    model.load_state_dict(obj["model"], strict=True)
    return model.to(device).eval()


def scored_mask(batch: SceneBatch) -> torch.Tensor:
    """(B, N) bool: present SCORED ∪ FOCAL agents."""
    return batch.scored()


@torch.no_grad()
def forecast(
    model: MultiWorldForecaster, batch: SceneBatch, device: torch.device
) -> tuple[np.ndarray, np.ndarray]:
    """Worlds (B, K, N, FUTURE_STEPS, 2) in the ego frame and probabilities (B, K)."""
    out = model(batch.to(device))
    prob = torch.softmax(out["logits"].float(), dim=-1)
    return out["trajectory"].float().cpu().numpy(), prob.cpu().numpy()


@dataclass(frozen=True)
class Evaluation:
    """Aggregates per method and one per-scene table."""

    metrics: dict[str, dict[str, float]]
    per_scene: pl.DataFrame
    #: a few scenes' worlds for figures: method -> (indices, worlds, probs)
    examples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]


def _metrics_of(
    batch: SceneBatch, pred: np.ndarray, prob: np.ndarray, miss: float
) -> dict[str, np.ndarray]:
    gt = batch.agent_position[:, :, HISTORY_STEPS:].numpy()
    valid = batch.agent_valid[:, :, HISTORY_STEPS:].numpy()
    scored = scored_mask(batch).numpy()
    focal = (batch.agent_category == FOCAL_CATEGORY).numpy() & batch.agent_present.numpy()
    return per_scene_metrics(pred, prob, gt, scored, focal, miss, valid, invalid_policy="exclude")


def evaluate_models(
    scenes_dir: Path,
    models: Mapping[str, Path],
    *,
    modes: int,
    miss_threshold: float,
    batch_size: int,
    example_scenes: int = 0,
    device: str = "cpu",
) -> Evaluation:
    """Every model of ``models`` and constant velocity on one scene store.

    Args:
        scenes_dir: the val scene store.
        models: method name -> fine-tuned model file.
        modes: K of the constant-velocity baseline (``finetune.modes``).
        miss_threshold: metres (``eval.miss_threshold``).
        batch_size: scenes per inference batch.
        example_scenes: keep the worlds of the first this many scenes for figures.
        device: inference device.
    """
    dev = torch.device(device)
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
                parts[name].append(_metrics_of(batch, pred, prob, miss_threshold))
                if keep.any():
                    examples[name].append((idx[keep], pred[keep], prob[keep]))
    store = SceneStore(scenes_dir)
    ids = store.scenes_table().sort("scene")["scenario_id"]
    metrics: dict[str, dict[str, float]] = {}
    tables = []
    for name, chunks in parts.items():
        per_scene = concat_per_scene(chunks)
        metrics[name] = {k: float(v) for k, v in aggregate_metrics(per_scene).items()}
        cols = {k: v for k, v in per_scene.items() if v.ndim == 1}
        tables.append(pl.DataFrame({"method": name, "scenario_id": ids, **cols}))
    merged_examples = {name: _merge_examples(ex) for name, ex in examples.items() if ex}
    return Evaluation(metrics, pl.concat(tables, how="diagonal"), merged_examples)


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
    device: str = "cpu",
) -> tuple[Path, int, int]:
    """Forecast every test scene and write a validated AV2 multi-agent submission.

    Args:
        scenes_dir: the test scene store.
        raw_dir: the raw test split (the scored tracks every scenario must have).
        model_file: a fine-tuned model file.
        out_path: the parquet to write.

    Returns:
        (path, scenarios, rows written).

    Raises:
        SubmissionError: a scenario or scored track is missing, or av2 rejects the file.
    """
    dev = torch.device(device)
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
                prob,
                scenario_ids[idx].tolist(),
                [tracks[i] for i in idx],
                scored_mask(batch).numpy(),
                batch.origin.numpy(),
                batch.theta.numpy(),
            )
        )
    table = pl.concat(frames)
    expected = scored_tracks_from_raw(sorted(Path(raw_dir).glob("*/scenario_*.parquet")))
    path = write_submission(table, out_path, expected)
    return path, store.num_scenes, table.height
