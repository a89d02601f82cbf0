"""The two training stages as :class:`~decamp.train.loop.TrainTask` s, and their runners.

Pre-training reads the train scene store with the masking cache (view ``epoch mod V``) and
validates on the val store with deterministic on-the-fly masks. Fine-tuning reads a
deterministic ``finetune.label_fraction`` subset of the train scenes, without masks, and
starts its encoder from a pre-trained model file or from random initialisation (the scratch
baseline). Both go through the same :func:`~decamp.train.loop.fit`.
"""

from __future__ import annotations

import functools
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from decamp import atomic
from decamp.choices import BatchScope, CalibrationScenes, ScoreCalibration, Task
from decamp.data.batch import SceneBatch
from decamp.data.dataset import (
    EpochLoader,
    OnTheFlyMasks,
    RankShare,
    SceneDataset,
    make_loader,
)
from decamp.model.calibration import CALIBRATION_MAX_SCENES, calibrate
from decamp.model.embedders import upgrade_state_dict
from decamp.model.encoder import ENCODER_PREFIX, encoder_state
from decamp.model.forecast import MultiWorldForecaster, forecast_loss
from decamp.model.health import effective_rank, token_std
from decamp.model.inputs import derive_finetune, derive_pretrain
from decamp.model.pretrain import DecampPretrain, pretrain_losses
from decamp.model.shapes import bucketed
from decamp.params import FinetuneParams, Params, PretrainParams, TrainParams
from decamp.train import checkpoint as ckpt
from decamp.train.loop import FitResult, TrainLoopError, TrainTask, fit

#: A stage's loss function: (model, batch, its params section) -> loss terms.
S = TypeVar("S", bound=TrainParams)
Objective = Callable[[nn.Module, SceneBatch, S], dict[str, Tensor]]
#: Graphs ``torch.compile`` may build for the loss before it falls back to eager (dynamo's
#: default, 8, is below the bucket pairs of an epoch: decamp/model/shapes.py).
COMPILE_RECOMPILE_LIMIT = 64
#: The compiler of ``train.compile`` (a ``torch.compile`` backend: a name or a callable).
COMPILE_BACKEND: Any = "inductor"
#: Seed offset of the val masks of pre-training (never training's cache).
VAL_MASK_SEED_OFFSET = 1_000_003
#: Params sections a pre-training checkpoint must match to be resumed.
PRETRAIN_SECTIONS = ("data", "transform", "mask", "model", "pretrain")
FINETUNE_SECTIONS = ("data", "transform", "mask", "model", "pretrain", "finetune")

#: Metric names of the representation health (see :mod:`decamp.model.health`).
HEALTH_STD = "health/token_std"
HEALTH_STD_RATIO = "health/token_std_ratio"
HEALTH_RANK = "health/effective_rank"
#: The same std over the agent tokens alone, the ones the trajectory generator reads: over
#: every token the spread between agents and lanes alone holds HEALTH_STD up while the agents
#: fall onto one vector.
HEALTH_AGENT_STD = "health/agent_token_std"
HEALTH_AGENT_STD_RATIO = "health/agent_token_std_ratio"
#: The random encoder's figures, logged beside them for scale.
HEALTH_STD_INIT = "health/token_std_init"
HEALTH_RANK_INIT = "health/effective_rank_init"
HEALTH_AGENT_STD_INIT = "health/agent_token_std_init"
#: (std, its ratio to init, its init value) of every token std the health reports.
HEALTH_STD_RATIOS = (
    (HEALTH_STD, HEALTH_STD_RATIO, HEALTH_STD_INIT),
    (HEALTH_AGENT_STD, HEALTH_AGENT_STD_RATIO, HEALTH_AGENT_STD_INIT),
)
#: The epoch metric the collapse guard reads.
TARGET_STD_METRIC = "train/epoch/target_std"
#: What a training stage declares as its DVC metrics (``metrics/<stage>.json``): the last
#: epoch's headline figures. The rest (per-step losses, lr, grad norm, throughput) stays in
#: the dvclive plots.
PRETRAIN_HEADLINE = (
    "val/loss",
    "val/align",
    "val/spatial",
    "val/motion",
    "val/target_std",
    HEALTH_STD,
    HEALTH_STD_RATIO,
    HEALTH_RANK,
    HEALTH_RANK_INIT,
    HEALTH_AGENT_STD,
    HEALTH_AGENT_STD_RATIO,
)
#: What fine-tuning's score calibration reports after its last epoch (its fit scenes).
CALIBRATION_METRICS = (
    "calibration/temperature",
    "calibration/train_ce_before",
    "calibration/train_ce_after",
    "calibration/scenes",
    "calibration/held_out",  # 1: no fit scene was labelled
)
FINETUNE_HEADLINE = ("val/loss", "val/min_fde", "val/classification", *CALIBRATION_METRICS)


#: The training loader's rank share of each batch scope.
TRAIN_SHARE = {BatchScope.RANK: RankShare.SHARD, BatchScope.GLOBAL: RankShare.SLICE}


class InitError(RuntimeError):
    """A pre-trained model file that does not fit the fine-tuning model."""


class CollapseError(TrainLoopError):
    """Pre-training whose alignment target collapsed (every token alike)."""


def encoder_health(model: nn.Module, batch: SceneBatch) -> dict[str, float]:
    """Token std and effective rank of ``model.encoder`` on ``batch``'s fine-tuning view
    (history and lane tokens, no masks: what fine-tuning will read), valid tokens only, and
    the token std of the agent tokens alone."""
    encoder = model.encoder
    assert isinstance(encoder, nn.Module)
    encoding = encoder(batch)
    N = batch.agent_position.shape[1]
    tokens = encoding.tokens[encoding.valid].detach()
    agents = encoding.tokens[:, :N][encoding.valid[:, :N]].detach()
    return {
        HEALTH_STD: float(token_std(tokens)),
        HEALTH_RANK: float(effective_rank(tokens)),
        HEALTH_AGENT_STD: float(token_std(agents)),
    }


def label_subset(num_scenes: int, fraction: float, seed: int) -> npt.NDArray[np.int64]:
    """The deterministic, sorted subset of train scenes whose labels fine-tuning may use.

    Args:
        num_scenes: S.
        fraction: share in (0, 1]; at least one scene is kept.
        seed: ``finetune.seed``.

    Returns:
        (ceil(fraction * S),) sorted scene indices.
    """
    count = max(1, math.ceil(fraction * num_scenes))
    perm = np.random.default_rng([seed, num_scenes]).permutation(num_scenes)
    return np.sort(perm[:count]).astype(np.int64)


def calibration_subset(
    num_scenes: int, labelled: npt.NDArray[np.int64] | None, how: str
) -> npt.NDArray[np.int64]:
    """The sorted train scenes the score calibration is fitted on (at most
    :data:`~decamp.model.calibration.CALIBRATION_MAX_SCENES`).

    Args:
        num_scenes: S, the train store's scenes.
        labelled: the labelled scenes (:func:`label_subset`), or None: every scene.
        how: ``finetune.calibration_scenes``: ``unlabelled``, the scenes outside
            ``labelled`` (held out from the fit the scores came from), or ``labelled`` when
            every scene is labelled; ``labelled``, the labelled scenes.

    Returns:
        (C,) sorted scene indices.
    """
    every = np.arange(num_scenes, dtype=np.int64)
    chosen = every if labelled is None else np.sort(labelled).astype(np.int64)
    if CalibrationScenes(how) == CalibrationScenes.UNLABELLED:
        held_out = np.setdiff1d(every, chosen)
        chosen = held_out if len(held_out) else chosen
    return chosen[:CALIBRATION_MAX_SCENES]


@dataclass
class _SceneTask(TrainTask):
    """What both tasks share: loaders over a train scene subset and a val store.

    The loaders are built once per (rank, world) and kept: their worker processes persist
    from epoch to epoch. ``train.batch_scope`` picks the training share: ``rank``, every
    rank its own part of the scenes in batches of ``batch_size``
    (:attr:`~decamp.data.dataset.RankShare.SHARD`); ``global``, every rank a slice of every
    global batch of ``batch_size`` (:attr:`~decamp.data.dataset.RankShare.SLICE`).
    """

    train_set: SceneDataset
    val_set: SceneDataset | None
    scenes: npt.NDArray[np.int64] | None
    train: TrainParams
    val_batch: int
    _loaders: dict[tuple[str, int, int], EpochLoader] = field(
        default_factory=dict, init=False, repr=False
    )
    _compiled: Any = field(default=None, init=False, repr=False)

    def _loader(self, which: str, rank: int, world: int) -> EpochLoader:
        key = (which, rank, world)
        if key not in self._loaders:
            t = self.train
            pin = t.pin_memory and torch.cuda.is_available()
            if which == "train":
                self._loaders[key] = make_loader(
                    self.train_set,
                    self.scenes,
                    t.batch_size,
                    shuffle=True,
                    seed=t.seed,
                    rank=rank,
                    world=world,
                    share=TRAIN_SHARE[BatchScope(t.batch_scope)],
                    num_workers=t.num_workers,
                    pin_memory=pin,
                    prefetch=t.prefetch,
                    drop_last=True,
                    bucket=True,
                )
            else:
                assert self.val_set is not None
                self._loaders[key] = make_loader(
                    self.val_set,
                    None,
                    self.val_batch,
                    shuffle=False,
                    rank=rank,
                    world=world,
                    share=RankShare.DEAL,
                    num_workers=t.num_workers,
                    pin_memory=pin,
                    prefetch=t.prefetch,
                )
        return self._loaders[key]

    def steps_per_epoch(self, world: int) -> int:
        """Steps per epoch at ``world`` ranks (the same on every rank)."""
        return len(self._loader("train", 0, world))

    def train_loader(self, epoch: int, rank: int, world: int) -> Iterable[SceneBatch]:
        return self._loader("train", rank, world).epoch(epoch)

    def val_loader(self, rank: int, world: int) -> Iterable[SceneBatch] | None:
        if self.val_set is None:
            return None
        return self._loader("val", rank, world)

    def batch_size(self, batch: SceneBatch) -> int:
        return batch.batch_size

    def _objective(
        self, fn: Objective[S], model: nn.Module, batch: SceneBatch, settings: S
    ) -> dict[str, Tensor]:
        """``fn(model, batch, settings)``: eager, or, in a training step with
        ``train.compile`` on, ``torch.compile`` d and run on :func:`bucketed` shapes (one
        graph per shape pair; validation and health stay eager)."""
        if not (self.train.compile and model.training):
            return fn(model, batch, settings)
        if self._compiled is None:
            torch._dynamo.config.recompile_limit = max(
                torch._dynamo.config.recompile_limit, COMPILE_RECOMPILE_LIMIT
            )
            self._compiled = torch.compile(fn, backend=COMPILE_BACKEND, dynamic=False)
        return self._compiled(model, bucketed(batch), settings)

    def move(self, batch: SceneBatch, device: torch.device) -> SceneBatch:
        return batch.to(device, non_blocking=True)


@dataclass
class PretrainTask(_SceneTask):
    """DECAMP pre-training (paper section III-B), with representation health every epoch.

    ``health_batch`` (a few val scenes) is encoded at init and after every epoch: its token
    std (also as a ratio to init) and effective rank are epoch metrics. With the alignment
    term on, an epoch whose raw target std is under ``pretrain.min_target_std`` stops the
    run with :class:`CollapseError`.
    """

    params: Params | None = None
    health_batch: SceneBatch | None = None
    init_health: dict[str, float] | None = None

    def build_model(self) -> nn.Module:
        assert self.params is not None
        model = DecampPretrain(self.params.model, self.train_set.lane_points)
        if self.health_batch is not None:
            with torch.no_grad():
                model.eval()
                self.init_health = encoder_health(model, self.health_batch)
                model.train()
        return model

    def loss(self, model: nn.Module, batch: SceneBatch) -> Mapping[str, Tensor]:
        assert self.params is not None
        return self._objective(pretrain_objective, model, batch, self.params.pretrain)

    def unused_parameters(self) -> bool:
        """A switched-off decoder term leaves its decoder and heads without a gradient."""
        assert self.params is not None
        return not (self.params.pretrain.spatial and self.params.pretrain.motion)

    def epoch_end(
        self, model: nn.Module, epoch: int, metrics: Mapping[str, float], device: torch.device
    ) -> dict[str, float]:
        assert self.params is not None
        p = self.params.pretrain
        out: dict[str, float] = {}
        if self.health_batch is not None:
            out = encoder_health(model, self.health_batch.to(device))
            init = self.init_health or {}
            if init.get(HEALTH_STD, 0.0) > 0:
                out[HEALTH_RANK_INIT] = init[HEALTH_RANK]
            for std, ratio, at_init in HEALTH_STD_RATIOS:
                if init.get(std, 0.0) > 0:
                    out[ratio] = out[std] / init[std]
                    out[at_init] = init[std]
        target_std = metrics.get(TARGET_STD_METRIC)
        guarded = p.alignment and p.min_target_std > 0
        if guarded and target_std is not None and target_std < p.min_target_std:
            raise CollapseError(
                f"pre-training collapsed in epoch {epoch}: the alignment target E_m has a "
                f"per-feature std of {target_std:.4f} over its tokens, under "
                f"pretrain.min_target_std={p.min_target_std:g} (encoder token std "
                f"{out.get(HEALTH_STD, float('nan')):.4f}); the encoder maps every token "
                "alike. Try pretrain.target_norm=instance."
            )
        return out


@dataclass
class FinetuneTask(_SceneTask):
    """Multi-world fine-tuning (paper section III-C), from a pre-trained or random encoder."""

    params: Params | None = None
    pretrained: Path | None = None

    def build_model(self) -> nn.Module:
        assert self.params is not None
        model = MultiWorldForecaster.from_params(self.params.model, self.params.finetune)
        if self.pretrained is not None:
            keys = load_pretrained_encoder(model, self.pretrained)
            if os.environ.get("RANK", "0") == "0":
                prefixes = sorted({k.split(".")[0] for k in keys})
                print(
                    f"loaded {len(keys)} encoder tensors from {self.pretrained} "
                    f"(strict; modules {', '.join(prefixes)})",
                    file=sys.stderr,
                )
        return model

    def loss(self, model: nn.Module, batch: SceneBatch) -> Mapping[str, Tensor]:
        assert self.params is not None
        return self._objective(finetune_loss, model, batch, self.params.finetune)

    def epoch_end(
        self, model: nn.Module, epoch: int, metrics: Mapping[str, float], device: torch.device
    ) -> dict[str, float]:
        """After the last epoch, with ``finetune.score_calibration`` on: fit the scores'
        calibration on the train scenes ``finetune.calibration_scenes`` names (every rank
        the same scenes, so the same numbers) and report it (``calibration/*``)."""
        assert self.params is not None
        f = self.params.finetune
        off = ScoreCalibration(f.score_calibration) == ScoreCalibration.NONE
        if off or epoch != self.train.epochs:
            return {}
        chosen = calibration_subset(len(self.train_set), self.scenes, f.calibration_scenes)
        labelled = chosen if self.scenes is None else self.scenes
        held_out = not np.isin(chosen, labelled).any()
        loader = make_loader(self.train_set, chosen, self.val_batch, shuffle=False)
        assert isinstance(model, MultiWorldForecaster)
        fitted = calibrate(model, loader, device)
        if fitted is None:
            return {}
        return {
            CALIBRATION_METRICS[0]: fitted.temperature,
            CALIBRATION_METRICS[1]: fitted.ce_before,
            CALIBRATION_METRICS[2]: fitted.ce_after,
            CALIBRATION_METRICS[3]: float(fitted.scenes),
            CALIBRATION_METRICS[4]: float(held_out),
        }

    def lr_scale(self, name: str) -> float:
        """``finetune.encoder_lr_scale`` on a pre-trained encoder's parameters, 1 elsewhere.
        It protects what pre-training learnt; the scratch twin trains its random encoder at
        the full lr."""
        assert self.params is not None
        if self.pretrained is None or not name.startswith(ENCODER_PREFIX):
            return 1.0
        return self.params.finetune.encoder_lr_scale


def pretrain_objective(model: nn.Module, batch: SceneBatch, p: PretrainParams) -> dict[str, Tensor]:
    """The pre-training objective: :func:`pretrain_losses` of ``model(batch)`` with the
    switches and weights of ``pretrain.*``."""
    out = model(batch, alignment=p.alignment, spatial=p.spatial, motion=p.motion)
    return pretrain_losses(
        out, batch, p.alpha, p.alignment, p.spatial, p.motion, target_norm=p.target_norm
    )


def finetune_loss(model: nn.Module, batch: SceneBatch, f: FinetuneParams) -> dict[str, Tensor]:
    """The fine-tuning objective: :func:`forecast_loss` of ``model(batch)`` with the loss
    options of ``finetune.*``."""
    return forecast_loss(
        model(batch),
        batch,
        f.huber_delta,
        winner=f.winner,
        winner_agents=f.winner_agents,
        regress_agents=f.regress_agents,
        relax=f.relaxed_wta,
        score_target=f.score_target,
    )


def load_pretrained_encoder(model: MultiWorldForecaster, path: Path) -> list[str]:
    """Load exactly the encoder of a pre-training model file into ``model.encoder``.

    Returns:
        The loaded key names (prefix ``encoder.`` stripped).

    Raises:
        InitError: the file's encoder keys or shapes differ from the model's.
    """
    state = ckpt.load_model_file(path)["model"]
    # a file from before the embedders' conv layers holds their weights as 2-D Linears
    enc = upgrade_state_dict(encoder_state(state), model.encoder)
    expected = model.encoder.state_dict()
    missing = sorted(set(expected) - set(enc))
    unexpected = sorted(set(enc) - set(expected))
    if missing or unexpected:
        raise InitError(
            f"{path}: encoder keys do not match the fine-tuning model "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]}); "
            "were both trained with the same model.* params?"
        )
    bad = [k for k, v in enc.items() if v.shape != expected[k].shape]
    if bad:
        raise InitError(f"{path}: encoder shapes differ for {bad[:5]} (model.* params changed?)")
    model.encoder.load_state_dict(enc, strict=True)
    return sorted(enc)


@dataclass(frozen=True)
class StagePaths:
    """Where one training stage reads and writes."""

    scenes: Path
    val_scenes: Path | None
    checkpoints: Path
    live: Path
    model: Path
    masks: Path | None = None
    #: the stage's headline metrics JSON (a DVC metric), or None.
    metrics: Path | None = None


def headline_metrics(metrics: Mapping[str, float], keys: Iterable[str]) -> dict[str, Any]:
    """The ``keys`` of a run's last-epoch metrics, nested at ``/`` (``val/loss`` →
    ``{"val": {"loss": ...}}``); keys the run did not log are left out."""
    out: dict[str, Any] = {}
    for key in keys:
        if key not in metrics:
            continue
        node = out
        *parents, leaf = key.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = metrics[key]
    return out


def write_metrics(result: FitResult, keys: Iterable[str], path: Path | None) -> None:
    """Write :func:`headline_metrics` of a finished run to ``path`` (rank 0, atomically)."""
    if path is None or not result.completed or os.environ.get("RANK", "0") != "0":
        return
    atomic.write_json(path, headline_metrics(result.metrics, keys))


#: What a loader worker computes of each batch for the model (``SceneDataset(derive=...)``).
Derive = Callable[[SceneBatch], dict[str, Tensor]]


def pretrain_derive() -> Derive:
    """The pre-training model's batch-only inputs and the losses' targets
    (:mod:`decamp.model.inputs`), for the loader's workers to compute."""
    return derive_pretrain


def finetune_derive(f: FinetuneParams) -> Derive:
    """The fine-tuning model's batch-only inputs and (multi-world: the loss reads the
    batch's own rows) the loss's targets for ``finetune.*``'s options."""
    return functools.partial(
        derive_finetune,
        winner=f.winner,
        winner_agents=f.winner_agents,
        regress_agents=f.regress_agents,
        score_target=f.score_target,
        targets=Task(f.task) == Task.MULTI_WORLD,
    )


def pretrain_task(params: Params, paths: StagePaths) -> PretrainTask:
    """The pre-training task of ``decamp pretrain`` (stores opened, health batch read)."""
    p, m = params.pretrain, params.mask
    if paths.masks is None:
        raise ValueError("pre-training needs the masking cache (decamp mask)")
    derive = pretrain_derive()
    train_set = SceneDataset(paths.scenes, paths.masks, derive=derive)
    val_set = None
    if paths.val_scenes is not None:
        otf = OnTheFlyMasks(m.history, m.future, m.lane, m.seed + VAL_MASK_SEED_OFFSET)
        val_set = SceneDataset(paths.val_scenes, on_the_fly=otf, derive=derive)
    health_set = val_set if val_set is not None else train_set
    health_scenes = list(range(min(params.eval.batch_size, len(health_set))))
    return PretrainTask(
        train_set,
        val_set,
        None,
        p,
        params.eval.batch_size,
        params=params,
        health_batch=health_set.__getitems__(health_scenes),
    )


def finetune_task(params: Params, paths: StagePaths, pretrained: Path | None) -> FinetuneTask:
    """The fine-tuning task of ``decamp finetune`` from ``pretrained`` (None = scratch)."""
    f = params.finetune
    derive = finetune_derive(f)
    train_set = SceneDataset(paths.scenes, derive=derive)
    val_set = None
    if paths.val_scenes is not None:
        val_set = SceneDataset(paths.val_scenes, derive=derive)
    scenes = label_subset(len(train_set), f.label_fraction, f.seed)
    return FinetuneTask(
        train_set, val_set, scenes, f, params.eval.batch_size, params=params, pretrained=pretrained
    )


def run_pretrain(
    params: Params, paths: StagePaths, *, device: str, progress: bool, restart: bool = False
) -> FitResult:
    """``decamp pretrain``: DECAMP pre-training, resumable (``restart``: start over)."""
    task = pretrain_task(params, paths)
    result = _run(
        task, params, params.pretrain, paths, PRETRAIN_SECTIONS, device, progress, restart
    )
    write_metrics(result, PRETRAIN_HEADLINE, paths.metrics)
    return result


def run_finetune(
    params: Params,
    paths: StagePaths,
    pretrained: Path | None,
    *,
    device: str,
    progress: bool,
    restart: bool = False,
) -> FitResult:
    """``decamp finetune``: multi-world fine-tuning from ``pretrained`` (None = scratch),
    resumable (``restart``: start over)."""
    task = finetune_task(params, paths, pretrained)
    result = _run(
        task, params, params.finetune, paths, FINETUNE_SECTIONS, device, progress, restart
    )
    write_metrics(result, FINETUNE_HEADLINE, paths.metrics)
    return result


def _run(
    task: PretrainTask | FinetuneTask,
    params: Params,
    train: TrainParams,
    paths: StagePaths,
    sections: tuple[str, ...],
    device: str,
    progress: bool,
    restart: bool,
) -> FitResult:
    if task.steps_per_epoch(1) < 1:
        count = len(task.train_set) if task.scenes is None else len(task.scenes)
        raise ValueError(
            f"{count} training scenes make no full batch of {train.batch_size}; "
            "lower the batch_size or add scenes"
        )
    return fit(
        task,
        train,
        paths.checkpoints,
        paths.live,
        paths.model,
        params.to_dict(),
        device=device,
        progress=progress,
        match_sections=sections,
        on_mismatch="restart",
        restart_finished=True,
        restart=restart,
    )
