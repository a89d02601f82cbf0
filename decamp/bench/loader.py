"""Benchmark of the loader: scenes/s of training batches over a whole scene store, against the
number of loader workers.

What a GPU needs from its loader is a steady rate of whole padded batches (masks and packing
indices included) while the training process does nothing else. Per worker count, one
:class:`~decamp.data.dataset.EpochLoader` is built as training builds it (shuffled, bucketed,
``drop_last``, persistent workers); a first epoch starts the workers and is not timed; then
``repeats`` epochs are timed whole, from the first request to the last batch, and the median
rate is reported. Each epoch visits the windows in a new order, so the workers decode the
store's chunks again (a worker keeps only its current window's chunks).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from decamp.bench import peak_rss_mb
from decamp.data.dataset import RankShare, SceneDataset, make_loader
from decamp.model.inputs import derive_finetune, derive_pretrain

#: Worker counts swept unless told.
DEFAULT_WORKERS = (0, 1, 2)


def _epoch_rate(loader: Any, epoch: int) -> tuple[float, int]:
    start = time.perf_counter()
    scenes = sum(batch.batch_size for batch in loader.epoch(epoch))
    seconds = time.perf_counter() - start
    return scenes / seconds if seconds > 0 else float("nan"), scenes


def bench_loader(
    store: Path,
    batch_size: int = 32,
    repeats: int = 3,
    threads: int = 1,
    masks: Path | None = None,
    workers: Sequence[int] = DEFAULT_WORKERS,
) -> dict[str, Any]:
    """Scenes/s of training batches over a whole store, per loader worker count.

    Args:
        store: a scene store dir.
        batch_size: scenes per (global) batch; the paper's is 32.
        repeats: epochs timed per worker count (after one untimed epoch); the median rate is
            reported.
        threads: ``torch.set_num_threads`` of this process.
        masks: a masking cache of the store to gather too (pre-training), or None.
        workers: the worker counts to measure (0: batches built in this process).

    Returns:
        ``scenes_per_s`` (worker count → median), ``scenes_per_s_all`` (every epoch's),
        ``scenes_per_epoch``, ``batch_size``, ``threads``, ``with_masks``, ``peak_rss_mb`` and
        the ``store``.
    """
    torch.set_num_threads(threads)
    medians: dict[str, float] = {}
    every: dict[str, list[float]] = {}
    scenes = 0
    for count in workers:
        # with the model's batch-only inputs, as the training loaders build them
        derive = derive_finetune if masks is None else derive_pretrain
        dataset = SceneDataset(store, masks, derive=derive)
        loader = make_loader(
            dataset,
            None,
            batch_size,
            shuffle=True,
            seed=0,
            share=RankShare.SLICE,
            num_workers=count,
            drop_last=True,
            bucket=True,
        )
        _epoch_rate(loader, 0)  # starts the workers
        rates = []
        for epoch in range(1, repeats + 1):
            rate, scenes = _epoch_rate(loader, epoch)
            rates.append(rate)
        medians[str(count)] = statistics.median(rates)
        every[str(count)] = rates
        del loader  # its workers exit
    return {
        "benchmark": "loader",
        "store": str(store),
        "scenes_per_s": medians,
        "scenes_per_s_all": every,
        "scenes_per_epoch": scenes,
        "batch_size": batch_size,
        "threads": threads,
        "with_masks": masks is not None,
        "peak_rss_mb": peak_rss_mb(),
    }
