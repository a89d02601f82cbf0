"""The shared training loop: schedule, weight-decay groups, checkpoints, exact resume, params
check, DDP on CPU (2 Gloo processes), dvclive output, and the torchrun launcher."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import math
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from decamp.distributed import DistributedError, batch_share, resolve_device, split_sizes
from decamp.params import TrainParams
from decamp.train import checkpoint as ckpt
from decamp.train.loop import TIMING_KEYS, FitResult, TrainLoopError, TrainTask, fit
from decamp.train.schedule import lr_at, make_scheduler, param_groups, warmup_steps_for

REPO = Path(__file__).resolve().parents[1]

# --- a toy task: an MLP with dropout regressing a fixed linear target -------------------------

FEATURES = 4
HIDDEN = 16
N_TRAIN = 64
N_VAL = 24
VAL_BATCH = 8
GLOBAL_BATCH = 16
STEPS_PER_EPOCH = N_TRAIN // GLOBAL_BATCH
DATA_SEED = 1234
NOISE = 0.1


def toy_data(n: int, offset: int) -> tuple[Tensor, Tensor]:
    """Inputs (n, F) and targets (n, 1) of a fixed linear map plus noise."""
    g = torch.Generator().manual_seed(DATA_SEED + offset)
    x = torch.randn(n, FEATURES, generator=g)
    w = torch.arange(1, FEATURES + 1, dtype=torch.float32).unsqueeze(1) / FEATURES
    return x, x @ w + NOISE * torch.randn(n, 1, generator=g)


class ToyTask(TrainTask):
    """:class:`TrainTask` over :func:`toy_data`; the order is a pure function of (seed, epoch).
    Every global batch is shared out as the stages' ``batch_scope=global`` shares it
    (``rank::world``), so a world of 2 or 3 takes the same steps as one process."""

    def __init__(self, seed: int = 0, dropout: float = 0.2, with_val: bool = True) -> None:
        self.seed = seed
        self.dropout = dropout
        self.with_val = with_val
        self.x, self.y = toy_data(N_TRAIN, 0)
        self.vx, self.vy = toy_data(N_VAL, 1)

    def build_model(self) -> nn.Module:
        return nn.Sequential(
            nn.Linear(FEATURES, HIDDEN),
            nn.LayerNorm(HIDDEN),
            nn.ReLU(),
            nn.Dropout(self.dropout),
            nn.Linear(HIDDEN, 1),
        )

    def loss(self, model: nn.Module, batch: tuple[Tensor, Tensor]) -> dict[str, Tensor]:
        x, y = batch
        err = model(x) - y
        return {"loss": err.pow(2).mean(), "l1": err.abs().mean().detach()}

    def steps_per_epoch(self, world: int) -> int:
        return STEPS_PER_EPOCH

    def train_loader(self, epoch: int, rank: int, world: int) -> Iterator[tuple[Tensor, Tensor]]:
        g = torch.Generator().manual_seed(self.seed * 1000 + epoch)
        order = torch.randperm(N_TRAIN, generator=g)
        for s in range(STEPS_PER_EPOCH):
            idx = order[s * GLOBAL_BATCH : (s + 1) * GLOBAL_BATCH][rank::world]
            yield self.x[idx], self.y[idx]

    def val_loader(self, rank: int, world: int) -> list[tuple[Tensor, Tensor]] | None:
        if not self.with_val:
            return None
        batches = [
            (self.vx[i : i + VAL_BATCH], self.vy[i : i + VAL_BATCH])
            for i in range(0, N_VAL, VAL_BATCH)
        ]
        return batches[rank::world]

    def batch_size(self, batch: tuple[Tensor, Tensor]) -> int:
        return int(batch[0].shape[0])

    def move(self, batch: tuple[Tensor, Tensor], device: torch.device) -> tuple[Tensor, Tensor]:
        return batch[0].to(device), batch[1].to(device)


def train_params(**changes: Any) -> TrainParams:
    base = TrainParams(
        epochs=3,
        batch_size=GLOBAL_BATCH,
        batch_scope="global",
        lr=0.01,
        weight_decay=0.01,
        warmup_epochs=1.0,
        min_lr_ratio=0.1,
        grad_clip=1.0,
        num_workers=0,
        pin_memory=False,
        prefetch=2,
        precision="fp32",
        seed=0,
        val_every=1,
        log_every=1,
        threads=1,
        compile=False,
        collective_timeout_s=60,
    )
    return dataclasses.replace(base, **changes)


def params_for(train: TrainParams, **model: Any) -> dict[str, Any]:
    """A params dict shaped like ``Params.to_dict()`` (only the sections the loop looks at)."""
    return {
        "model": {"dim": HIDDEN, "dropout": 0.2, **model},
        "pretrain": dataclasses.asdict(train),
        "eval": {"batch_size": VAL_BATCH},
    }


def run(
    root: Path, task: TrainTask | None = None, train: TrainParams | None = None, **kw: Any
) -> FitResult:
    train = train or train_params()
    params = kw.pop("params", None) or params_for(train)
    return fit(
        task or ToyTask(),
        train,
        out_dir=root / "ckpt",
        live_dir=root / "live",
        final_path=root / "model.pt",
        params_dict=params,
        device="cpu",
        progress=False,
        **kw,
    )


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # dvclive looks for a DVC/Git repo from the cwd (and may init one): keep it out of the repo.
    monkeypatch.chdir(tmp_path)


def tsv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


# --- schedule ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("step", "expected"),
    [
        pytest.param(0, 0.25, id="warmup-first"),
        pytest.param(1, 0.5, id="warmup-second"),
        pytest.param(3, 1.0, id="warmup-last-reaches-base"),
        pytest.param(4, 1.0, id="cosine-start"),
        pytest.param(7, 0.1 + 0.9 * 0.5, id="cosine-half"),
        pytest.param(10, 0.1, id="cosine-end-at-floor"),
        pytest.param(15, 0.1, id="after-end-stays-at-floor"),
    ],
)
def test_lr_at_values_by_hand(step: int, expected: float) -> None:
    # total 10 steps, 4 of warm-up, base 1, floor 0.1: cosine progress = (step - 4) / 6.
    assert lr_at(step, 10, 4, 1.0, 0.1) == pytest.approx(expected)


def test_lr_at_no_warmup_starts_at_base_and_scales_with_base() -> None:
    assert lr_at(0, 8, 0, 3e-3, 0.0) == pytest.approx(3e-3)
    assert lr_at(4, 8, 0, 3e-3, 0.0) == pytest.approx(3e-3 * 0.5)
    assert lr_at(8, 8, 0, 3e-3, 0.0) == pytest.approx(0.0)


@pytest.mark.parametrize(
    "args",
    [
        pytest.param((-1, 10, 2, 1.0, 0.1), id="negative-step"),
        pytest.param((0, 0, 0, 1.0, 0.1), id="no-steps"),
        pytest.param((0, 10, 11, 1.0, 0.1), id="warmup-longer-than-run"),
        pytest.param((0, 10, 2, 1.0, 1.5), id="floor-above-one"),
    ],
)
def test_lr_at_rejects_bad_arguments(args: tuple[int, int, int, float, float]) -> None:
    with pytest.raises(ValueError, match="lr_at"):
        lr_at(*args)


def test_scheduler_follows_lr_at_step_by_step() -> None:
    total, warmup, base, floor = 12, 3, 0.5, 0.2
    param = nn.Parameter(torch.zeros(2))
    opt = torch.optim.SGD([param], lr=base)
    sched = make_scheduler(opt, total, warmup, floor)
    seen = []
    for _ in range(total):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([lr_at(s, total, warmup, base, floor) for s in range(total)])
    assert opt.param_groups[0]["lr"] == pytest.approx(base * floor)


@pytest.mark.parametrize(
    ("warmup_epochs", "steps_per_epoch", "expected"),
    [
        pytest.param(1.0, 5, 5, id="one-epoch"),
        pytest.param(0.5, 5, 2, id="half-epoch-rounds-half-to-even"),
        pytest.param(0.0, 5, 0, id="none"),
        pytest.param(100.0, 5, 20, id="capped-at-run"),
    ],
)
def test_warmup_steps_for(warmup_epochs: float, steps_per_epoch: int, expected: int) -> None:
    assert warmup_steps_for(warmup_epochs, steps_per_epoch, total_steps=20) == expected


# --- weight-decay groups ----------------------------------------------------------------------


class Groups(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(3, 4)
        self.norm = nn.LayerNorm(4)
        self.embed = nn.Embedding(5, 4)
        self.frozen = nn.Linear(4, 4)
        self.frozen.requires_grad_(False)


def test_param_groups_decay_only_matrices() -> None:
    model = Groups()
    names = {id(p): n for n, p in model.named_parameters()}
    groups = param_groups(model, 0.05)
    got = {
        g["name"]: (g["weight_decay"], sorted(names[id(p)] for p in g["params"])) for g in groups
    }
    assert got == {
        "decay": (0.05, ["embed.weight", "linear.weight"]),
        "no_decay": (0.0, ["linear.bias", "norm.bias", "norm.weight"]),
    }


def test_adamw_with_groups_shrinks_only_decayed_params() -> None:
    # With zero gradients Adam's update is 0, so AdamW only applies p -= lr * wd * p.
    model = Groups()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    lr, wd = 0.1, 0.5
    opt = torch.optim.AdamW(param_groups(model, wd), lr=lr)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    for n, p in model.named_parameters():
        scale = 1 - lr * wd if n in ("embed.weight", "linear.weight") else 1.0
        assert torch.allclose(p, before[n] * scale), n


def test_param_groups_leave_out_an_empty_group() -> None:
    groups = param_groups(nn.LayerNorm(3), 0.1)
    assert [g["name"] for g in groups] == ["no_decay"]


# --- checkpoint files -------------------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    model = ToyTask().build_model()
    payload = {
        "format": ckpt.CHECKPOINT_FORMAT,
        "version": ckpt.FORMAT_VERSION,
        "model": model.state_dict(),
        "epoch": 2,
        "params": {"model": {"dim": HIDDEN}},
        "rng": ckpt.capture_rng(),
    }
    path = tmp_path / "ck" / "last.pt"
    ckpt.save_atomic(payload, path)
    loaded = ckpt.load_checkpoint(path)
    assert loaded["epoch"] == 2 and loaded["params"] == {"model": {"dim": HIDDEN}}
    for key, value in model.state_dict().items():
        assert torch.equal(loaded["model"][key], value), key
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]  # no temp file left


def test_rng_capture_restore_replays_every_generator() -> None:
    state = ckpt.capture_rng()

    def draw() -> tuple[float, float, list[float]]:
        return random.random(), float(np.random.rand()), torch.rand(3).tolist()

    first = draw()
    ckpt.restore_rng(state)
    assert draw() == first


def test_failed_save_keeps_the_previous_file(tmp_path: Path) -> None:
    path = tmp_path / "last.pt"
    kept = {"format": ckpt.CHECKPOINT_FORMAT, "version": ckpt.FORMAT_VERSION, "epoch": 1}
    ckpt.save_atomic({**kept, "model": {}, "params": {}}, path)
    with pytest.raises(Exception):  # noqa: B017 - pickling a lambda: the error type is torch's
        ckpt.save_atomic({"format": ckpt.CHECKPOINT_FORMAT, "fn": lambda: 0}, path)
    assert ckpt.load_checkpoint(path)["epoch"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        pytest.param(
            {"format": "other", "version": ckpt.FORMAT_VERSION},
            "expected a 'decamp-checkpoint'",
            id="format",
        ),
        pytest.param({"format": ckpt.CHECKPOINT_FORMAT, "version": 99}, "version 99", id="version"),
    ],
)
def test_load_checkpoint_rejects_foreign_files(
    tmp_path: Path, payload: dict[str, Any], message: str
) -> None:
    path = tmp_path / "x.pt"
    torch.save(payload, path)
    with pytest.raises(ckpt.CheckpointError, match=message):
        ckpt.load_checkpoint(path)


def test_params_differences_names_keys_and_ignores_worker_counts() -> None:
    old = {
        "model": {"dim": 64},
        "pretrain": {"lr": 0.1, "num_workers": 0},
        "eval": {"batch_size": 8},
    }
    new = {
        "model": {"dim": 32},
        "pretrain": {"lr": 0.1, "num_workers": 4},
        "eval": {"batch_size": 16},
    }
    assert ckpt.params_differences(old, new) == ["model.dim: 64 -> 32"]
    assert ckpt.params_differences(old, new, sections=("pretrain",)) == []


# --- the loop ---------------------------------------------------------------------------------


def test_fit_trains_and_writes_every_output(tmp_path: Path) -> None:
    result = run(tmp_path)
    assert (result.epochs_done, result.global_step, result.completed) == (
        3,
        3 * STEPS_PER_EPOCH,
        True,
    )
    assert result.resumed_from is None and result.best_metric == "val/loss"
    final = ckpt.load_model_file(tmp_path / "model.pt")
    last = ckpt.load_checkpoint(tmp_path / "ckpt" / "last.pt")
    best = ckpt.load_checkpoint(tmp_path / "ckpt" / "best.pt")
    assert final["source"] == "last" and final["epoch"] == 3
    for key, value in final["model"].items():
        assert torch.equal(value, last["model"][key]), key
    assert best["epoch"] == result.best_epoch
    assert best["metrics"]["val/loss"] == pytest.approx(result.best_value)
    assert last["best"] == {
        "metric": "val/loss",
        "value": result.best_value,
        "epoch": result.best_epoch,
    }
    assert last["params"] == params_for(train_params()) and last["train"] == dataclasses.asdict(
        train_params()
    )
    # it learned: val loss below the constant-zero predictor's mean square target.
    _, vy = toy_data(N_VAL, 1)
    assert result.metrics["val/loss"] < float(vy.pow(2).mean())


def test_validation_is_batch_weighted_over_the_whole_val_set(tmp_path: Path) -> None:
    result = run(tmp_path, train=train_params(epochs=1))
    model = ToyTask().build_model()
    model.load_state_dict(ckpt.load_model_file(tmp_path / "model.pt")["model"])
    model.eval()
    task = ToyTask()
    with torch.no_grad():
        err = model(task.vx) - task.vy
    assert result.metrics["val/loss"] == pytest.approx(float(err.pow(2).mean()), rel=1e-6)
    assert result.metrics["val/l1"] == pytest.approx(float(err.abs().mean()), rel=1e-6)


def test_without_val_best_follows_train_loss(tmp_path: Path) -> None:
    result = run(tmp_path, task=ToyTask(with_val=False), train=train_params(epochs=2))
    assert result.best_metric == "train/epoch/loss"
    assert not any(k.startswith("val/") for k in result.metrics)


def _timing(key: str) -> bool:
    return any(t in key for t in TIMING_KEYS)


def _weights(path: Path) -> dict[str, Tensor]:
    return ckpt.load_model_file(path)["model"]


def test_kill_and_resume_equals_an_uninterrupted_run(tmp_path: Path) -> None:
    whole = run(tmp_path / "whole")
    parts = tmp_path / "parts"
    first = run(parts, max_epochs_this_run=1)
    assert (first.epochs_done, first.completed, first.final_path) == (1, False, None)
    assert not (parts / "model.pt").exists()
    # a run killed mid-epoch 2 had logged a few steps past the checkpoint: they must go.
    loss_tsv = parts / "live" / "plots" / "metrics" / "train" / "loss.tsv"
    with loss_tsv.open("a", encoding="utf-8") as fh:
        fh.write(f"{STEPS_PER_EPOCH}\t123.0\n{STEPS_PER_EPOCH + 1}\t456.0\n")
    second = run(parts, max_epochs_this_run=1)
    third = run(parts)
    assert (second.resumed_from, third.resumed_from, third.epochs_done) == (1, 2, 3)
    assert third.global_step == whole.global_step
    got, want = _weights(parts / "model.pt"), _weights(tmp_path / "whole" / "model.pt")
    assert got.keys() == want.keys()
    for key in want:
        assert torch.equal(got[key], want[key]), key
    a = ckpt.load_checkpoint(parts / "ckpt" / "last.pt")["optimizer"]["state"]
    b = ckpt.load_checkpoint(tmp_path / "whole" / "ckpt" / "last.pt")["optimizer"]["state"]
    for i in b:
        assert torch.equal(a[i]["exp_avg_sq"], b[i]["exp_avg_sq"]), i
    assert third.metrics == pytest.approx(
        {k: v for k, v in whole.metrics.items() if not _timing(k)}
        | {k: v for k, v in third.metrics.items() if _timing(k)}
    )
    # the dvclive series continue: same steps and values as the uninterrupted run.
    rows = tsv_rows(loss_tsv)
    assert rows == tsv_rows(
        tmp_path / "whole" / "live" / "plots" / "metrics" / "train" / "loss.tsv"
    )
    assert [int(r["step"]) for r in rows] == list(range(3 * STEPS_PER_EPOCH))


def test_resume_of_a_finished_run_only_rewrites_the_model(tmp_path: Path) -> None:
    first = run(tmp_path)
    again = run(tmp_path)
    assert (again.resumed_from, again.global_step) == (3, first.global_step)
    assert again.best_value == first.best_value


@pytest.mark.parametrize(
    ("change", "named"),
    [
        pytest.param({"train": {"lr": 0.02}}, "pretrain.lr: 0.01 -> 0.02", id="train-lr"),
        pytest.param({"train": {"epochs": 4}}, "pretrain.epochs: 3 -> 4", id="train-epochs"),
        pytest.param({"model": {"dim": 8}}, "model.dim: 16 -> 8", id="model-dim"),
    ],
)
def test_resume_refuses_other_params(tmp_path: Path, change: dict[str, Any], named: str) -> None:
    run(tmp_path, max_epochs_this_run=1)
    train = train_params(**change.get("train", {}))
    with pytest.raises(ckpt.CheckpointError, match="cannot be resumed") as err:
        run(tmp_path, train=train, params=params_for(train, **change.get("model", {})))
    assert named in str(err.value) and str(tmp_path / "ckpt") in str(err.value)


def test_resume_ignores_worker_counts_and_eval(tmp_path: Path) -> None:
    run(tmp_path, max_epochs_this_run=1)
    train = train_params(num_workers=2)
    params = params_for(train) | {"eval": {"batch_size": 99}}
    assert run(tmp_path, train=train, params=params, max_epochs_this_run=1).resumed_from == 1


def test_restart_on_mismatch_trains_from_scratch(tmp_path: Path) -> None:
    run(tmp_path, max_epochs_this_run=1)
    train = train_params(lr=0.02)
    result = run(tmp_path, train=train, params=params_for(train), on_mismatch="restart")
    assert (result.resumed_from, result.epochs_done) == (None, 3)
    assert ckpt.load_checkpoint(tmp_path / "ckpt" / "best.pt")["train"]["lr"] == 0.02


def test_dvclive_logs_every_key(tmp_path: Path) -> None:
    run(tmp_path, train=train_params(epochs=2))
    live = tmp_path / "live"
    summary = json.loads((live / "metrics.json").read_text())
    assert set(summary["train"]) == {"loss", "l1", "epoch"}
    assert set(summary["train"]["epoch"]) == {
        "loss",
        "l1",
        "samples_per_s",
        "steps_per_s",
        "loader_wait_share",
    }
    assert 0 <= summary["train"]["epoch"]["loader_wait_share"] < 1
    assert set(summary["val"]) == {"loss", "l1"}
    assert {"lr", "samples_per_s", "grad_norm", "epoch", "best", "step"} <= set(summary)
    assert summary["step"] == 2 * STEPS_PER_EPOCH - 1 and summary["epoch"] == 2
    metrics = live / "plots" / "metrics"
    per_step = [int(r["step"]) for r in tsv_rows(metrics / "train" / "loss.tsv")]
    per_epoch = [int(r["step"]) for r in tsv_rows(metrics / "val" / "loss.tsv")]
    assert per_step == list(range(2 * STEPS_PER_EPOCH))
    assert per_epoch == [STEPS_PER_EPOCH - 1, 2 * STEPS_PER_EPOCH - 1]
    lrs = [float(r["lr"]) for r in tsv_rows(metrics / "lr.tsv")]
    total = 2 * STEPS_PER_EPOCH
    assert lrs == pytest.approx([lr_at(s, total, STEPS_PER_EPOCH, 0.01, 0.1) for s in range(total)])
    assert not (live / "dvc.yaml").exists()


def test_val_every_validates_on_schedule_and_after_the_last_epoch(tmp_path: Path) -> None:
    result = run(tmp_path, train=train_params(epochs=5, val_every=2))
    rows = tsv_rows(tmp_path / "live" / "plots" / "metrics" / "val" / "loss.tsv")
    validated = [int(r["step"]) // STEPS_PER_EPOCH + 1 for r in rows]
    assert validated == [2, 4, 5]
    assert "val/loss" in result.metrics and result.best_epoch in (2, 4, 5)


class WrongCount(ToyTask):
    def train_loader(self, epoch: int, rank: int, world: int) -> Iterator[tuple[Tensor, Tensor]]:
        yield from list(super().train_loader(epoch, rank, world))[:-1]


class NoLossKey(ToyTask):
    def loss(self, model: nn.Module, batch: tuple[Tensor, Tensor]) -> dict[str, Tensor]:
        return {"mse": super().loss(model, batch)["loss"]}


class Diverges(ToyTask):
    def loss(self, model: nn.Module, batch: tuple[Tensor, Tensor]) -> dict[str, Tensor]:
        return {"loss": super().loss(model, batch)["loss"] * math.inf}


@pytest.mark.parametrize(
    ("task", "message"),
    [
        pytest.param(
            WrongCount(), "yielded 3 batches, expected steps_per_epoch=4", id="batch-count"
        ),
        pytest.param(NoLossKey(), "lacks 'loss'", id="no-loss-key"),
        pytest.param(Diverges(), "non-finite loss", id="non-finite"),
    ],
)
def test_task_contract_errors(tmp_path: Path, task: TrainTask, message: str) -> None:
    with pytest.raises(TrainLoopError, match=message):
        run(tmp_path, task=task)


@pytest.mark.parametrize(
    ("batch", "scope", "world", "per_rank", "text"),
    [
        pytest.param(32, "rank", 1, (32,), "global batch 32 = 32 per rank x 1 rank", id="one"),
        pytest.param(32, "rank", 3, (32,) * 3, "global batch 96 = 32 per rank x 3", id="rank"),
        pytest.param(32, "global", 4, (8,) * 4, "global batch 32 = 8 per rank x 4", id="even"),
        pytest.param(
            10, "global", 3, (4, 3, 3), "global batch 10 over 3 ranks (4, 3, 3)", id="uneven"
        ),
    ],
)
def test_batch_share(
    batch: int, scope: str, world: int, per_rank: tuple[int, ...], text: str
) -> None:
    share = batch_share(batch, scope, world)
    assert share.per_rank == per_rank
    assert share.global_batch == sum(per_rank)
    assert share.describe().startswith(text)


def test_batch_share_errors_name_what_is_expected() -> None:
    with pytest.raises(DistributedError, match="cannot give each of the 3 ranks"):
        batch_share(2, "global", 3)
    with pytest.raises(DistributedError, match="expected one of rank, global"):
        batch_share(8, "per_gpu", 2)
    with pytest.raises(DistributedError, match="world size must be >= 1"):
        batch_share(8, "rank", 0)


@pytest.mark.parametrize(
    ("total", "world", "sizes"),
    [(10, 3, (4, 3, 3)), (9, 3, (3, 3, 3)), (2, 4, (1, 1, 0, 0)), (0, 2, (0, 0))],
)
def test_split_sizes_differ_by_at_most_one_and_match_a_stride(
    total: int, world: int, sizes: tuple[int, ...]
) -> None:
    assert split_sizes(total, world) == sizes
    assert sizes == tuple(len(range(total)[r::world]) for r in range(world))


def test_resolve_device_cpu_and_missing_cuda() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(DistributedError, match="no CUDA"):
            resolve_device("cuda")
    with pytest.raises(DistributedError, match="expected one of"):
        resolve_device("tpu")


# --- DDP: two Gloo processes on CPU -----------------------------------------------------------

WORLD = 2
DDP_TIMEOUT_S = 90


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _ddp_worker(rank: int, port: int, root: str) -> None:
    """One rank, with the environment torchrun would give it."""
    os.environ.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(WORLD),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    result = run(Path(root), task=ToyTask(dropout=0.0), train=train_params(epochs=2))
    (Path(root) / f"rank{rank}.json").write_text(json.dumps(result.metrics))


def test_two_process_gloo_run_matches_one_process(tmp_path: Path) -> None:
    # fork: the children reuse this process's imports (torch, dvclive), so the test is quick.
    root = tmp_path / "ddp"
    ctx = torch.multiprocessing.start_processes(
        _ddp_worker, args=(_free_port(), str(root)), nprocs=WORLD, join=False, start_method="fork"
    )
    deadline = time.monotonic() + DDP_TIMEOUT_S
    while not ctx.join(timeout=1):
        if time.monotonic() > deadline:
            for proc in ctx.processes:
                proc.kill()
            pytest.fail(f"the {WORLD}-process run did not finish in {DDP_TIMEOUT_S} s")
    last = ckpt.load_checkpoint(root / "ckpt" / "last.pt")
    assert (last["epoch"], last["world_size"], last["global_step"]) == (
        2,
        WORLD,
        2 * STEPS_PER_EPOCH,
    )
    # every rank reports the same all-reduced metrics
    rank_metrics = [json.loads((root / f"rank{r}.json").read_text()) for r in range(WORLD)]
    shared = [{k: v for k, v in m.items() if not _timing(k)} for m in rank_metrics]
    assert shared[0]["val/loss"] > 0 and all(m == shared[0] for m in shared)
    # without dropout, averaging gradients of two half batches is the full-batch gradient.
    single = run(tmp_path / "single", task=ToyTask(dropout=0.0), train=train_params(epochs=2))
    ddp_w, one_w = _weights(root / "model.pt"), _weights(tmp_path / "single" / "model.pt")
    for key in one_w:
        assert torch.allclose(ddp_w[key], one_w[key], atol=1e-5), key
    for key in ("val/loss", "val/l1", "train/epoch/loss"):
        assert last["metrics"][key] == pytest.approx(single.metrics[key], rel=1e-4), key
    per_step = tsv_rows(root / "live" / "plots" / "metrics" / "train" / "loss.tsv")
    assert [int(r["step"]) for r in per_step] == list(range(2 * STEPS_PER_EPOCH))


# --- the launcher -----------------------------------------------------------------------------


def _launcher() -> ModuleType:
    spec = importlib.util.spec_from_file_location("stages_train", REPO / "stages" / "train.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PY = "/venv/bin/python"
RUN = [PY, "-m", "torch.distributed.run"]
PROGRAM = ["-m", "decamp", "pretrain", "-S", "pretrain.lr=0.1"]


@pytest.mark.parametrize(
    ("env", "gpus", "expected"),
    [
        pytest.param({}, 0, [PY, *PROGRAM], id="cpu-plain"),
        pytest.param({}, 4, [*RUN, "--nproc_per_node=4", "--standalone", *PROGRAM], id="four-gpus"),
        pytest.param(
            {"DECAMP_NPROC": "2"},
            0,
            [*RUN, "--nproc_per_node=2", "--standalone", *PROGRAM],
            id="cpu-gloo-2",
        ),
        pytest.param({"DECAMP_NPROC": "0"}, 2, [PY, *PROGRAM], id="forced-plain"),
        pytest.param(
            {"NNODES": "1", "MASTER_ADDR": "h"},
            1,
            [*RUN, "--nproc_per_node=1", "--standalone", *PROGRAM],
            id="one-node",
        ),
        pytest.param(
            {"NNODES": "2", "NODE_RANK": "1", "MASTER_ADDR": "node0", "MASTER_PORT": "1234"},
            8,
            [
                *RUN,
                "--nproc_per_node=8",
                "--nnodes=2",
                "--node_rank=1",
                "--master_addr=node0",
                "--master_port=1234",
                *PROGRAM,
            ],
            id="two-nodes",
        ),
        pytest.param(
            {"NNODES": "3", "MASTER_ADDR": "node0"},
            2,
            [
                *RUN,
                "--nproc_per_node=2",
                "--nnodes=3",
                "--node_rank=0",
                "--master_addr=node0",
                "--master_port=29500",
                *PROGRAM,
            ],
            id="default-rank-and-port",
        ),
    ],
)
def test_launch_command(env: dict[str, str], gpus: int, expected: list[str]) -> None:
    assert _launcher().launch_command(PROGRAM[2:], env, gpus, python=PY) == expected


@pytest.mark.parametrize(
    ("argv", "env", "message"),
    [
        pytest.param([], {}, "usage", id="no-subcommand"),
        pytest.param(["--help"], {}, "usage", id="option-first"),
        pytest.param(["pretrain"], {"DECAMP_NPROC": "two"}, "DECAMP_NPROC='two'", id="bad-nproc"),
        pytest.param(["pretrain"], {"NNODES": "2"}, "set MASTER_ADDR", id="nodes-without-master"),
        pytest.param(
            ["pretrain"],
            {"NNODES": "2", "MASTER_ADDR": "h", "NODE_RANK": "2"},
            "NODE_RANK=2",
            id="rank-too-big",
        ),
    ],
)
def test_launch_command_errors(argv: list[str], env: dict[str, str], message: str) -> None:
    launcher = _launcher()
    with pytest.raises(launcher.LaunchError, match=message):
        launcher.launch_command(argv, env, 2, python=PY)


def test_visible_gpus_without_device_nodes_skips_torch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No device node matching: 0 GPUs, and torch is never imported (a broken torch proves it)."""
    launcher = _launcher()
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    assert launcher.visible_gpus((str(tmp_path / "nvidia[0-9]*"),)) == 0
    (tmp_path / "nvidia0").touch()
    with pytest.raises(ImportError):  # a node exists: torch is asked
        launcher.visible_gpus((str(tmp_path / "nvidia[0-9]*"),))


def test_launcher_execs_plain_python_when_forced() -> None:
    env = {k: v for k, v in os.environ.items() if k != "DECAMP_NPROC"} | {
        "CUDA_VISIBLE_DEVICES": ""
    }
    cmd = [sys.executable, str(REPO / "stages" / "train.py"), "mask", "--help"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"+ {sys.executable} -m decamp mask --help" in proc.stderr
    assert "mask" in proc.stdout  # decamp's own help text: the exec reached the CLI


def test_log_every_reads_window_means_and_changes_nothing_else(tmp_path: Path) -> None:
    """``log_every=3`` with 4 steps per epoch: a read after every third step and at every
    epoch's end, each the mean of the steps since the last read; the weights are those of a
    run that reads every step."""
    every = run(tmp_path / "every", train=train_params(epochs=2, log_every=1))
    sparse = run(tmp_path / "sparse", train=train_params(epochs=2, log_every=3))
    loss = Path("live") / "plots" / "metrics" / "train" / "loss.tsv"
    per_step = [float(r["loss"]) for r in tsv_rows(tmp_path / "every" / loss)]
    rows = tsv_rows(tmp_path / "sparse" / loss)
    # global steps 1..8; reads after steps 3, 4 (epoch end), 6, 8 (epoch end): rows 2, 3, 5, 7
    assert [int(r["step"]) for r in rows] == [2, 3, 5, 7]
    windows = [(0, 3), (3, 4), (4, 6), (6, 8)]
    expected = [sum(per_step[a:b]) / (b - a) for a, b in windows]
    assert [float(r["loss"]) for r in rows] == pytest.approx(expected, rel=1e-6)
    sparse_weights = _weights(tmp_path / "sparse" / "model.pt")
    for key, value in _weights(tmp_path / "every" / "model.pt").items():
        assert torch.equal(sparse_weights[key], value), key
    assert sparse.metrics["train/epoch/loss"] == pytest.approx(every.metrics["train/epoch/loss"])


def test_restart_starts_over_whatever_the_checkpoint_holds(tmp_path: Path) -> None:
    run(tmp_path, max_epochs_this_run=1)
    result = run(tmp_path, restart=True)
    assert (result.resumed_from, result.epochs_done) == (None, 3)


def test_a_checkpoint_of_another_world_size_is_refused(tmp_path: Path) -> None:
    """Params equal, world size not: an exact resume is impossible, so it is an error that
    names both sizes and the ways out (not a silent restart, not a silent resume)."""
    run(tmp_path, max_epochs_this_run=1)
    last = tmp_path / "ckpt" / "last.pt"
    payload = ckpt.load_checkpoint(last)
    ckpt.save_atomic({**payload, "world_size": 2}, last)
    with pytest.raises(ckpt.CheckpointError, match=r"world size 2 -> 1.*--restart"):
        run(tmp_path, on_mismatch="restart")
    ckpt.save_atomic({**payload, "steps_per_epoch": 7}, last)
    with pytest.raises(ckpt.CheckpointError, match="steps_per_epoch 7 -> 4"):
        run(tmp_path, on_mismatch="restart")
