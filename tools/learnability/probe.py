"""Can the score head learn a choice that the scene shows?

Trains the real :class:`~decamp.model.forecast.MultiWorldForecaster` with the real
fine-tuning objective (:func:`~decamp.train.tasks.finetune_loss`, the ``finetune.*`` loss
and head options as given) on :mod:`tools.learnability.family` scenes, where the focal
vehicle's branch (straight or left) is visible in its history, then scores held-out scenes
of the family with :mod:`decamp.eval.metrics`. A head that reads the scene names the right
world (Top1Hit near 1, ScoreCE far under MarginalCE); a scene-blind one stays at the
marginal (Top1Hit = MajorityShare, ScoreCE ≥ MarginalCE).

The check is small on purpose (a test runs it on one thread): a tiny model
(:data:`CHECK_MODEL`), K = 2 worlds, a few hundred AdamW steps at ``finetune.lr`` with the
project's warm-up + cosine schedule and gradient clipping.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import nn

from decamp.constants import HISTORY_STEPS
from decamp.eval.metrics import aggregate_metrics, per_scene_metrics
from decamp.model.forecast import MultiWorldForecaster
from decamp.params import FinetuneParams, ModelParams
from decamp.train.schedule import make_scheduler, param_groups
from decamp.train.tasks import finetune_loss
from decamp.viz import save_figure
from tools.learnability.family import ChoiceScenes, Cue, choice_scenes, take

#: The check's model size: ``model.*`` keys replaced in the given ModelParams.
CHECK_MODEL = {"dim": 32, "heads": 2, "encoder_depth": 1, "dropout": 0.0}
#: Seed offset of the held-out scenes (never the training draw).
VAL_SEED_OFFSET = 1_000_003
#: Share of the steps spent warming up the lr.
WARMUP_SHARE = 0.1


@dataclass(frozen=True)
class CheckSetup:
    """Sizes of one learnability run.

    Attributes:
        cue: a :class:`~tools.learnability.family.Cue` value.
        modes: K worlds (2: one per real choice).
        train_scenes / val_scenes: scenes drawn for training / for the measurement.
        steps: optimizer steps.
        batch_size: scenes per step.
        seed: family draw, model init and batch order.
    """

    cue: str = Cue.DECELERATION
    modes: int = 2
    train_scenes: int = 512
    val_scenes: int = 256
    steps: int = 300
    batch_size: int = 32
    seed: int = 0


@dataclass(frozen=True)
class CheckResult:
    """What the held-out scenes say about the trained head.

    Attributes:
        metrics: :func:`~decamp.eval.metrics.aggregate_metrics` on them (Top1Hit, ScoreCE,
            MarginalCE, MajorityShare, WorldSpread, ...).
        turns: (S,) bool, the focal vehicle turns.
        cue: (S,) the visible cue's value.
        p_turn: (S,) the probability of a turn given the cue.
        prob: (S, K) the world probabilities.
        best_world: (S,) the metric's best world k*.
        turn_world: the world that wins most of the turning scenes.
        final_loss: the last step's training losses (``loss``, ``classification`` ...).
    """

    metrics: dict[str, float]
    turns: np.ndarray
    cue: np.ndarray
    p_turn: np.ndarray
    prob: np.ndarray
    best_world: np.ndarray
    turn_world: int
    final_loss: dict[str, float]


def check_model(model: ModelParams, finetune: FinetuneParams, modes: int) -> nn.Module:
    """The forecaster the check trains: ``model.*`` at :data:`CHECK_MODEL`'s size, the
    head and loss options of ``finetune.*``, ``modes`` worlds."""
    small = replace(model, **CHECK_MODEL)  # type: ignore[arg-type]
    return MultiWorldForecaster.from_params(small, replace(finetune, modes=modes))


def train_on_family(
    model: ModelParams, finetune: FinetuneParams, setup: CheckSetup = CheckSetup()
) -> CheckResult:
    """Train :func:`check_model` on the family and measure its scores on held-out scenes.

    Args:
        model: ``model.*`` (its size is replaced by :data:`CHECK_MODEL`).
        finetune: ``finetune.*``: lr, weight decay, min lr ratio, grad clip, the loss and
            score-head options.
        setup: the run's sizes.

    Raises:
        ValueError: a batch larger than the training scenes.
    """
    if not 1 <= setup.batch_size <= setup.train_scenes:
        raise ValueError(
            f"CheckSetup.batch_size: expected 1 .. train_scenes ({setup.train_scenes}), "
            f"got {setup.batch_size}"
        )
    torch.manual_seed(setup.seed)
    net = check_model(model, finetune, setup.modes)
    train = choice_scenes(setup.train_scenes, setup.seed, setup.cue)
    val = choice_scenes(setup.val_scenes, setup.seed + VAL_SEED_OFFSET, setup.cue)
    optimizer = torch.optim.AdamW(param_groups(net, finetune.weight_decay), lr=finetune.lr)
    warmup = round(WARMUP_SHARE * setup.steps)
    scheduler = make_scheduler(optimizer, setup.steps, warmup, finetune.min_lr_ratio)
    order = torch.Generator().manual_seed(setup.seed)
    per_epoch = setup.train_scenes // setup.batch_size
    net.train()
    out: dict[str, torch.Tensor] = {}
    for step in range(setup.steps):
        if step % per_epoch == 0:
            perm = torch.randperm(setup.train_scenes, generator=order)
        at = (step % per_epoch) * setup.batch_size
        batch = take(train.batch, perm[at : at + setup.batch_size])
        out = finetune_loss(net, batch, finetune)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        if finetune.grad_clip > 0:
            nn.utils.clip_grad_norm_(net.parameters(), finetune.grad_clip)
        optimizer.step()
        scheduler.step()
    return measure(net, val, {k: float(v.detach()) for k, v in out.items()})


@torch.no_grad()
def measure(net: nn.Module, scenes: ChoiceScenes, final_loss: dict[str, float]) -> CheckResult:
    """Score ``scenes`` with a trained forecaster (see :class:`CheckResult`)."""
    net.eval()
    batch = scenes.batch
    out = net(batch)
    prob = torch.softmax(out["logits"].float(), dim=-1).numpy()
    per_scene = per_scene_metrics(
        out["trajectory"].numpy(),
        prob,
        batch.agent_position[:, :, HISTORY_STEPS:].numpy(),
        batch.scored().numpy(),
        batch.focal_mask().numpy(),
    )
    metrics = aggregate_metrics(per_scene)
    turns = scenes.turns.numpy()
    best = per_scene["best_world"]
    K = prob.shape[1]
    turn_world = int(np.bincount(best[turns], minlength=K).argmax()) if turns.any() else 0
    return CheckResult(
        metrics,
        turns,
        scenes.cue.numpy(),
        scenes.p_turn.numpy(),
        prob,
        best,
        turn_world,
        final_loss,
    )


def learnability_figure(results: Mapping[str, CheckResult], cue: str, path: Path) -> Path:
    """The held-out scenes' score of the turning world against the visible cue, one panel
    per labelled result (:func:`plot_choice_scores`)."""

    panels = {
        label: ChoicePanel(r.cue, r.p_turn, r.prob[:, r.turn_world], r.turns, r.metrics)
        for label, r in results.items()
    }
    return plot_choice_scores(panels, path, CUE_LABELS[Cue(cue)])


#: Axis label of each cue's value (:attr:`ChoiceScenes.cue`).
CUE_LABELS = {
    Cue.LANE: "focal's lateral position at the current step (m)",
    Cue.DECELERATION: "focal's braking over the last 2 s of history (m/s²)",
}


@dataclass(frozen=True)
class ChoicePanel:
    """One model's scores on the choice family (a panel of :func:`plot_choice_scores`).

    Attributes:
        cue: (S,) the visible cue's value per scene.
        p_true: (S,) the probability of a turn given the cue (what the scene tells).
        p_world: (S,) the probability the model gives the world that turns.
        turns: (S,) bool, the focal vehicle does turn.
        metrics: the scenes' aggregates; Top1Hit, MajorityShare, ScoreCE and MarginalCE
            go into the title.
    """

    cue: np.ndarray
    p_true: np.ndarray
    p_world: np.ndarray
    turns: np.ndarray
    metrics: Mapping[str, float]


def plot_choice_scores(panels: Mapping[str, ChoicePanel], path: Path, cue_label: str) -> Path:
    """Scores against the visible cue on the learnability family, one panel per model:
    each scene's probability of the turning world (dots, by what the focal did) and the
    probability of a turn that the cue gives (line), which a head that reads the scene
    follows."""
    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.0 * len(panels), 4.0), squeeze=False, sharey=True
    )
    for ax, (label, panel) in zip(axes[0], panels.items(), strict=True):
        order = np.argsort(panel.cue)
        ax.plot(panel.cue[order], panel.p_true[order], c="k", lw=1.2, label="P(turn | cue)")
        for mask, what, color in (
            (panel.turns, "turns", "tab:orange"),
            (~panel.turns, "goes straight", "tab:blue"),
        ):
            ax.scatter(
                panel.cue[mask], panel.p_world[mask], s=9, alpha=0.7, c=color, label=f"focal {what}"
            )
        m = panel.metrics
        ax.set_title(
            f"{label}\ntop-1 hit {m['Top1Hit']:.2f} (majority {m['MajorityShare']:.2f}), "
            f"CE {m['ScoreCE']:.2f} (marginal {m['MarginalCE']:.2f})",
            fontsize=9,
        )
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlabel(cue_label, fontsize=8)
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("score of the turning world (probability)", fontsize=8)
    return save_figure(fig, path)
