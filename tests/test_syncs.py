"""A training step issues no host sync: what would make a GPU wait for the CPU, counted on a
CPU by a dispatch mode (decamp.bench.syncs)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch

from decamp.bench.syncs import count_syncs, training_step_syncs
from decamp.params import load_params
from decamp.train.tasks import StagePaths, finetune_task, pretrain_task
from tests.conftest import PARAMS_FILE

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = ["model.dim=16", "model.heads=2", "pretrain.batch_size=4", "finetune.batch_size=4"]


def _task(stores: dict[str, Path], stage: str) -> tuple[Any, Any]:
    params = load_params(PARAMS_FILE, [*SMALL, "finetune.label_fraction=1.0"])
    paths = StagePaths(
        stores["train"], stores["val"], Path("-"), Path("-"), Path("-"), stores["masks"]
    )
    if stage == "pretrain":
        return pretrain_task(params, paths), params.pretrain
    return finetune_task(params, paths, None), params.finetune


@pytest.mark.parametrize("stage", ["pretrain", "finetune"])
def test_a_training_step_issues_no_host_sync(synthetic_stores: dict[str, Path], stage: str) -> None:
    """Loss, backward, clipping, AdamW, the schedule and the accumulation of the logged terms:
    none reads a tensor on the host (the losses are read every ``log_every`` steps only)."""
    task, train = _task(synthetic_stores, stage)
    assert training_step_syncs(task, train, steps=2) == {}


def test_the_counter_sees_the_syncs_packing_without_the_loader_s_rows_costs(
    synthetic_stores: dict[str, Path],
) -> None:
    """The counter is not blind: the model's own packing (a batch without the loader's
    rows and derived inputs) issues one ``nonzero`` per view and embedder (history and
    future tokens share the trajectory embedder's call), four in pre-training, and
    ``float(loss)`` is a scalar read."""
    task, _ = _task(synthetic_stores, "pretrain")
    model = task.build_model()
    batch = replace(next(iter(task.train_loader(0, 0, 1))), rows=None, derived=None)
    terms, counts = count_syncs(lambda: task.loss(model, batch))
    assert {op for op, _ in counts} == {"aten.nonzero"}
    assert sum(counts.values()) == 4
    _, read = count_syncs(lambda: float(terms["loss"].detach()))
    assert sum(n for (op, _), n in read.items() if op == "aten._local_scalar_dense") == 1
    assert torch.isfinite(terms["loss"])
