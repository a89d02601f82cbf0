"""Figures (PNG): the paper's Fig. 4 (reconstruction), Fig. 5 (K worlds), Fig. 3 (curves).

Pure functions of arrays / files in and a PNG path out; matplotlib's Agg backend, so they
run headless.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from decamp.atomic import atomic_file
from decamp.constants import HISTORY_STEPS
from decamp.data.batch import SceneBatch

#: Half-width of the plotted window around the AV, metres.
VIEW_HALF_WIDTH = 60.0
FIG_DPI = 110
FIG_FORMAT = "png"


def _panel_grid(count: int) -> tuple[plt.Figure, np.ndarray]:
    cols = min(count, 4)
    rows = int(np.ceil(count / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[count:]:
        ax.axis("off")
    return fig, axes


def _lanes(ax: plt.Axes, batch: SceneBatch, b: int, mask: np.ndarray | None = None) -> None:
    present = batch.lane_present[b].numpy()
    pts = batch.lane_points[b].numpy()[present]  # (L, P, 2)
    segs = np.concatenate([pts[:, :-1, None], pts[:, 1:, None]], axis=2).reshape(-1, 2, 2)
    from matplotlib.collections import LineCollection

    ax.add_collection(LineCollection(list(segs), colors="0.8", linewidths=0.8, zorder=0))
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
