"""Figures (PNG): the paper's Fig. 4 (reconstruction), Fig. 5 (K worlds), Fig. 3 (curves).

Pure functions of arrays / files in and a PNG path out; matplotlib's Agg backend, so they
run headless.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from decamp.atomic import atomic_file
from decamp.constants import HISTORY_STEPS
from decamp.data.batch import SceneBatch

if TYPE_CHECKING:
    from decamp.predict import Prediction

#: Half-width of the plotted window around the AV, metres.
VIEW_HALF_WIDTH = 60.0
#: One scene's figure (:func:`plot_prediction`): metres around what it draws, and the least
#: half-width of its window.
PREDICTION_MARGIN = 10.0
PREDICTION_MIN_HALF_WIDTH = 25.0
FIG_DPI = 110
FIG_FORMAT = "png"


def _panel_grid(count: int) -> tuple[plt.Figure, np.ndarray]:
    cols = min(count, 4)
    rows = int(np.ceil(count / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[count:]:
        ax.axis("off")
    return fig, axes


def _lane_lines(ax: plt.Axes, points: np.ndarray) -> None:
    """Centerlines (L, P, 2) in light grey, under everything else."""
    from matplotlib.collections import LineCollection

    ax.add_collection(LineCollection(list(points), colors="0.8", linewidths=0.8, zorder=0))


def _lanes(ax: plt.Axes, batch: SceneBatch, b: int, mask: np.ndarray | None = None) -> None:
    present = batch.lane_present[b].numpy()
    pts = batch.lane_points[b].numpy()[present]  # (L, P, 2)
    _lane_lines(ax, pts)
    if mask is not None:
        hidden = pts[mask[b][present]]
        ax.scatter(
            hidden[:, 0], hidden[:, 1], s=3, c="tab:orange", zorder=1, label="masked lane points"
        )


def _frame(ax: plt.Axes, title: str) -> None:
    ax.set_xlim(-VIEW_HALF_WIDTH, VIEW_HALF_WIDTH)
    ax.set_ylim(-VIEW_HALF_WIDTH, VIEW_HALF_WIDTH)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)


def save_figure(fig: plt.Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (:func:`decamp.atomic.atomic_file`)."""
    try:
        fig.tight_layout()
        with atomic_file(path) as tmp:
            fig.savefig(tmp, dpi=FIG_DPI, format=FIG_FORMAT)
    finally:
        plt.close(fig)
    return path


def plot_worlds(
    batch: SceneBatch,
    worlds: np.ndarray,
    probs: np.ndarray,
    scored: np.ndarray,
    path: Path,
    title: str = "",
) -> Path:
    """K scene-level worlds over the lanes, with history and ground truth (paper Fig. 5).

    Args:
        batch: B scenes (ego frame).
        worlds: (B, K, N, FUTURE_STEPS, 2).
        probs: (B, K).
        scored: (B, N) bool, the agents drawn with their worlds.
        path: PNG to write.
    """
    B, K, _N, _, _ = worlds.shape
    fig, axes = _panel_grid(B)
    colors = plt.get_cmap("tab10")(np.arange(K) % 10)
    pos = batch.agent_position.numpy()
    valid = batch.agent_valid.numpy()
    present = batch.agent_present.numpy()
    for b, ax in enumerate(axes.flat[:B]):
        _lanes(ax, batch, b)
        hist = np.where(valid[b, :, :HISTORY_STEPS, None], pos[b, :, :HISTORY_STEPS], np.nan)
        fut = np.where(valid[b, :, HISTORY_STEPS:, None], pos[b, :, HISTORY_STEPS:], np.nan)
        ax.plot(hist[present[b]].T[0], hist[present[b]].T[1], c="0.35", lw=1.0)
        ax.plot(fut[scored[b]].T[0], fut[scored[b]].T[1], c="k", lw=1.4, ls="--")
        for k in np.argsort(probs[b]):
            w = worlds[b, k][scored[b]]
            ax.plot(w.T[0], w.T[1], c=colors[k], lw=1.0, alpha=0.3 + 0.7 * float(probs[b, k]))
        ax.plot([], [], c="k", ls="--", label="ground truth")
        ax.plot(
            [],
            [],
            c=colors[int(np.argmax(probs[b]))],
            label=f"best-scored world p={probs[b].max():.2f}",
        )
        ax.legend(fontsize=6, loc="lower left")
        _frame(ax, f"{title} scene {int(batch.scene_index[b])}: {K} worlds")
    return save_figure(fig, path)


def _prediction_view(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (2,) and half-width of a square window around the finite rows of (R, 2)
    points (and the AV at the origin), ``PREDICTION_MARGIN`` m wide of them."""
    finite = np.concatenate([points[np.isfinite(points).all(axis=1)], np.zeros((1, 2))])
    lo, hi = finite.min(axis=0), finite.max(axis=0)
    half = max(float((hi - lo).max()) / 2 + PREDICTION_MARGIN, PREDICTION_MIN_HALF_WIDTH)
    return (lo + hi) / 2, half


def plot_prediction(pred: Prediction, path: Path) -> Path:
    """One scene's K worlds over its lanes, in its ego frame: all worlds together, then one
    panel per world from the most probable, each titled with its probability.

    Grey: the lanes and every agent's history; dashed black: the observed future of the
    drawn agents, where known; a colour per world, over the agents the forecast is judged on
    (:attr:`~decamp.predict.Prediction.scored`), the focal track thicker, each trajectory's
    end a dot; a black triangle: the AV now.

    Args:
        pred: a :class:`decamp.predict.Prediction`.
        path: PNG to write.
    """
    K, _N, _F, _ = pred.trajectory.shape
    order = pred.order
    shown = pred.scored
    colors = plt.get_cmap("tab10")(np.arange(K) % 10)
    hist = np.where(pred.history_valid[..., None], pred.history, np.nan)  # (N, H, 2)
    fut = np.where(pred.future_valid[..., None], pred.future, np.nan)[shown]  # (S, F, 2)
    worlds = pred.trajectory[:, shown]  # (K, S, F, 2)
    focal = pred.focal[shown]  # (S,)
    drawn = [hist[shown].reshape(-1, 2), fut.reshape(-1, 2), worlds.reshape(-1, 2)]
    centre, half = _prediction_view(np.concatenate(drawn))
    fig, axes = _panel_grid(K + 1)
    panels = [(axes.flat[0], order, f"all {K} worlds")]
    panels += [
        (axes.flat[i + 1], order[i : i + 1], f"world {k}: p = {pred.probability[k]:.2f}")
        for i, k in enumerate(order.tolist())
    ]
    for ax, ks, title in panels:
        _lane_lines(ax, pred.lane_points)
        ax.plot(hist.T[0], hist.T[1], c="0.55", lw=0.8)
        ax.plot(fut.T[0], fut.T[1], c="k", lw=1.0, ls="--", zorder=3)
        for k in ks[::-1]:  # the most probable world on top
            alpha = 0.35 + 0.65 * float(pred.probability[k]) if len(ks) > 1 else 1.0
            w = worlds[k]
            ax.plot(w.T[0], w.T[1], c=colors[k], lw=1.0, alpha=alpha)
            ax.plot(w[focal].T[0], w[focal].T[1], c=colors[k], lw=2.2, alpha=alpha)
            ax.scatter(w[:, -1, 0], w[:, -1, 1], s=6, color=colors[k], alpha=alpha, zorder=3)
        if len(ks) > 1:  # the legend lists the worlds from the most probable
            for k in ks:
                ax.plot([], [], c=colors[k], label=f"world {k}: p = {pred.probability[k]:.2f}")
        ax.scatter([0.0], [0.0], marker=">", s=30, c="k", zorder=4)
        ax.plot([], [], c="k", ls="--", label="observed future")
        ax.legend(fontsize=6, loc="lower left")
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].set_xlabel("x (m, ego frame)", fontsize=7)
    axes.flat[0].set_ylabel("y (m, ego frame)", fontsize=7)
    fig.suptitle(
        f"scenario {pred.scenario_id} ({pred.city}), {pred.task} model {pred.model.name}",
        fontsize=10,
    )
    return save_figure(fig, path)


def plot_reconstruction(batch: SceneBatch, out: Mapping[str, torch.Tensor], path: Path) -> Path:
    """Original, masked and reconstructed history/future and lanes (paper Fig. 4).

    Args:
        batch: B masked scenes (``history_mask`` etc. set).
        out: :class:`~decamp.model.pretrain.DecampPretrain` outputs with the spatial head:
            ``history_position`` / ``future_position`` (B, N, T, 2) relative to
            ``agent_anchor`` (B, N, 2), ``lane_position`` relative to ``lane_anchor``.
        path: PNG to write.
    """
    assert batch.history_mask is not None and batch.future_mask is not None
    assert batch.lane_mask is not None
    B = batch.batch_size
    fig, axes = _panel_grid(B)
    pos = batch.agent_position.numpy()
    valid = batch.agent_valid.numpy() & batch.agent_present.numpy()[..., None]
    masked = np.concatenate([batch.history_mask.numpy(), batch.future_mask.numpy()], axis=-1)
    anchor = out["agent_anchor"].detach().numpy()[:, :, None]
    rec = (
        np.concatenate(
            [out["history_position"].detach().numpy(), out["future_position"].detach().numpy()],
            axis=2,
        )
        + anchor
    )
    lane_rec = (
        out["lane_position"].detach().numpy() + out["lane_anchor"].detach().numpy()[:, :, None]
    )
    lane_mask = batch.lane_mask.numpy()
    for b, ax in enumerate(axes.flat[:B]):
        _lanes(ax, batch, b, lane_mask)
        shown = valid[b] & ~masked[b]
        hidden = valid[b] & masked[b]
        orig = np.where(valid[b][..., None], pos[b], np.nan)
        ax.plot(orig.T[0], orig.T[1], c="0.6", lw=0.8)
        ax.scatter(pos[b][shown][:, 0], pos[b][shown][:, 1], s=2, c="tab:blue", label="visible")
        ax.scatter(pos[b][hidden][:, 0], pos[b][hidden][:, 1], s=2, c="tab:orange", label="masked")
        ax.scatter(
            rec[b][hidden][:, 0], rec[b][hidden][:, 1], s=2, c="tab:green", label="reconstructed"
        )
        lm = lane_mask[b] & batch.lane_present[b].numpy()[:, None]
        ax.scatter(
            lane_rec[b][lm][:, 0], lane_rec[b][lm][:, 1], s=2, c="tab:olive", label="lane rec."
        )
        ax.legend(fontsize=6, loc="lower left", markerscale=3)
        _frame(ax, f"scene {int(batch.scene_index[b])}: masked reconstruction")
    return save_figure(fig, path)


def read_dvclive_series(live_dir: Path, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(step, value) of one dvclive metric, e.g. ``val/min_fde`` (empty when absent)."""
    tsv = Path(live_dir) / "plots" / "metrics" / f"{metric}.tsv"
    if not tsv.is_file():
        return np.empty(0), np.empty(0)
    with tsv.open() as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    name = metric.rsplit("/", 1)[-1]
    steps = np.array([float(r["step"]) for r in rows])
    values = np.array([float(r[name]) for r in rows])
    return steps, values


def plot_curves(
    runs: Mapping[str, Path], metrics: Mapping[str, str], path: Path, title: str = ""
) -> Path:
    """Training curves of several dvclive runs side by side (paper Fig. 3).

    Args:
        runs: label -> dvclive dir.
        metrics: panel title -> dvclive metric name (e.g. ``"val minFDE": "val/min_fde"``).
        path: PNG to write.
    """
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 3.6), squeeze=False)
    for ax, (panel, metric) in zip(axes[0], metrics.items(), strict=True):
        for label, live in runs.items():
            x, y = read_dvclive_series(live, metric)
            if len(x):
                ax.plot(x, y, marker="o", ms=3, label=label)
        ax.set_title(f"{title} {panel}".strip(), fontsize=9)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return save_figure(fig, path)
