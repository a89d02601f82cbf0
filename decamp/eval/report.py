"""Evaluation outputs: metrics JSON, per-scene table, figures."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from decamp.atomic import atomic_dir, atomic_files, json_text
from decamp.data.batch import SceneBatch
from decamp.data.dataset import OnTheFlyMasks, SceneDataset
from decamp.eval.run import CONSTANT_VELOCITY, Evaluation, evaluate_models, stored_params
from decamp.eval.summary import EVAL_HEADLINE, SINGLE_AGENT_HEADLINE
from decamp.model.forecast import Task
from decamp.model.pretrain import DecampPretrain
from decamp.params import Params
from decamp.train import checkpoint as ckpt
from decamp.viz import plot_curves, plot_reconstruction, plot_worlds

#: Fine-tuning curves drawn for pre-trained vs scratch (dvclive metric names).
CURVE_METRICS = {
    "val minFDE (m)": "val/min_fde",
    "val loss": "val/loss",
    "train loss": "train/epoch/loss",
}


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def write_evaluation(
    params: Params,
    scenes: Path,
    models: Mapping[str, Path],
    lives: Mapping[str, Path],
    *,
    metrics_path: Path,
    detail_path: Path,
    per_scene_path: Path,
    figure_dir: Path,
    device: str,
) -> str:
    """Run :func:`evaluate_models` and write its outputs; returns a summary line.

    ``metrics_path`` gets :data:`EVAL_HEADLINE` per method (the DVC metrics); ``detail_path``
    every aggregate (the score figures of :data:`~decamp.eval.metrics.SCORE_KEYS` and the
    worlds' spread and diversity gain included) plus each model's winner histogram
    (``winner_share``, K shares).

    The outputs land together (:mod:`decamp.atomic`): every file and the figure dir are
    written under unique temporary names first; then the figure dir is swapped in and the
    files are renamed: the per-scene table, the detail, ``metrics_path`` last. An error on the
    way leaves every output as it was and no temporary name behind.
    """
    e = params.eval
    result = evaluate_models(
        scenes,
        models,
        modes=params.finetune.modes,
        miss_threshold=e.miss_threshold,
        batch_size=e.batch_size,
        example_scenes=e.figure_scenes,
        device=device,
        probabilities=e.probabilities,
    )
    clean = {m: {k: _finite(v) for k, v in vals.items()} for m, vals in result.metrics.items()}
    single = params.finetune.task == Task.SINGLE_AGENT
    headline = SINGLE_AGENT_HEADLINE if single else EVAL_HEADLINE
    detail: dict[str, dict[str, Any]] = {m: dict(v) for m, v in clean.items()}
    for method, shares in result.winner_shares.items():
        detail[method]["winner_share"] = [_finite(float(x)) for x in shares]
    with atomic_files([per_scene_path, detail_path, metrics_path]) as temps:
        per_scene_tmp, detail_tmp, metrics_tmp = temps
        metrics_tmp.write_text(
            json_text({m: {k: v[k] for k in headline} for m, v in clean.items()})
        )
        detail_tmp.write_text(json_text(detail))
        result.per_scene.write_parquet(per_scene_tmp)
        with atomic_dir(figure_dir) as figures:
            _write_figures(scenes, result, lives, figures, single, e.figure_scenes)
    parts = [
        f"{name}: AvgMinFDE {vals['AvgMinFDE']:.3f} AvgMinADE {vals['AvgMinADE']:.3f} "
        f"ActorMR {vals['ActorMR']:.3f}"
        for name, vals in result.metrics.items()
    ]
    return "evaluate: " + "; ".join(parts) + f" -> {metrics_path}"


def _write_figures(
    scenes: Path,
    result: Evaluation,
    lives: Mapping[str, Path],
    figure_dir: Path,
    single: bool,
    figure_scenes: int,
) -> None:
    """The example worlds of every method and the fine-tuning curves, into ``figure_dir``."""
    if figure_scenes and result.examples:
        dataset = SceneDataset(scenes)
        for name, (idx, worlds, probs) in result.examples.items():
            batch = dataset.__getitems__(idx.tolist())
            plot_worlds(
                batch,
                worlds[:, :, : batch.agent_position.shape[1]],
                probs,
                _shown_rows(batch, name, single).numpy(),
                figure_dir / f"worlds_{name}.png",
                title=name,
            )
    runs = {name: path for name, path in lives.items() if path.is_dir()}
    if runs:
        plot_curves(runs, CURVE_METRICS, figure_dir / "finetune_curves.png", title="fine-tuning:")


def _shown_rows(batch: SceneBatch, method: str, single_agent: bool) -> torch.Tensor:
    """(B, N) agents a method's figure draws: the focal track of a single-agent model,
    else the scored agents."""
    if single_agent and method != CONSTANT_VELOCITY:
        return batch.focal_mask()
    return batch.scored()


def load_pretrain_model(path: Path, lane_points: int) -> DecampPretrain:
    """A pre-training model from its model file."""
    obj = ckpt.load_model_file(path)
    stored = stored_params(path, obj)
    model = DecampPretrain(stored.model, lane_points)
    model.load_state_dict(obj["model"], strict=True)
    return model.eval()


@torch.no_grad()
def reconstruction_figure(
    params: Params, model_file: Path, scenes: Path, out: Path, count: int
) -> Path:
    """The paper's Fig. 4 on the first ``count`` scenes of ``scenes`` (deterministic masks)."""
    m = params.mask
    dataset = SceneDataset(scenes, on_the_fly=OnTheFlyMasks(m.history, m.future, m.lane, m.seed))
    model = load_pretrain_model(model_file, dataset.lane_points)
    batch = dataset.__getitems__(list(range(min(count, len(dataset)))))
    out_tensors = model(batch, alignment=False, spatial=True, motion=False)
    return plot_reconstruction(batch, out_tensors, out)


__all__ = [
    "load_pretrain_model",
    "reconstruction_figure",
    "write_evaluation",
]
