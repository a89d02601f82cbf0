"""The training loader with and without the model's batch-only inputs (``SceneDataset(derive=)``,
decamp.model.inputs), side by side in one process: shuffled, bucketed ``drop_last`` epochs of
batch ``--batch`` over a store (with its masks: the pre-training loader; without: fine-tuning's),
the two settings alternating round by round, each round one epoch after an untimed one, per
worker count; scenes/s, median over ``--rounds``. Also the bytes a batch hands over, and
what one worker spends per window (its batches built, then packed into one buffer, as
``make_loader``'s workers do, without the shared memory; timed in this process, median over
the windows of ``--rounds`` epochs, in the 0-worker rows): the steady rate of one worker,
which the small store's epochs (a few windows each, the first one waited for) understate. Run by
hand, never by a test, on the default's store (``make repro`` made it), both loaders:

    python benchmarks/derive_ab.py --store data/s0/scenes/train --masks data/s0/masks \\
        --out metrics/bench/derive.json

``--out`` writes the rows of the pre-training (``--masks``) and the fine-tuning loader (the
same store without them); ``make results`` renders docs/gpu.md's table from it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from decamp.data.batch import SceneBatch  # noqa: E402
from decamp.data.dataset import RankShare, SceneDataset, make_loader, pack_batches  # noqa: E402
from decamp.model.inputs import derive_finetune, derive_pretrain  # noqa: E402
from tools.provenance import write_record  # noqa: E402


def _bytes(batch: SceneBatch) -> int:
    tensors = [v for v in vars(batch).values() if isinstance(v, torch.Tensor)]
    for mapping in (batch.rows, batch.derived):
        tensors += list((mapping or {}).values())
    return sum(t.numel() * t.element_size() for t in tensors)


COMMAND = (
    "python benchmarks/derive_ab.py --store data/s0/scenes/train --masks data/s0/masks "
    "--out metrics/bench/derive.json"
)


def worker_windows(
    store: Path, masks: Path | None, derive: Any, batch: int, rounds: int
) -> tuple[float, float]:
    """(median s per window, scenes/s) of one worker building and packing windows."""
    ds = SceneDataset(store, masks, derive=derive)
    loader = make_loader(ds, None, batch, share=RankShare.SLICE, shuffle=True, seed=0)
    times, scenes = [], 0
    for epoch in range(1, rounds + 1):
        start = time.perf_counter()
        for bundle in loader._stream.bundles(epoch, 0, 1):  # what each worker iterates
            pack_batches(bundle)
            times.append(time.perf_counter() - start)
            scenes += sum(b.batch_size for b in bundle)
            start = time.perf_counter()
    return statistics.median(times), scenes / sum(times)


def measure(
    store: Path, masks: Path | None, workers: int, batch: int, rounds: int
) -> dict[str, object]:
    """One row: both loaders of ``store`` (with ``masks``: pre-training's) at ``workers``."""
    derive = derive_pretrain if masks is not None else derive_finetune
    settings = {"without": None, "with": derive}
    common: dict[str, Any] = {"shuffle": True, "seed": 0, "drop_last": True, "bucket": True}
    loaders = {}
    for name, fn in settings.items():
        ds = SceneDataset(store, masks, derive=fn)
        loaders[name] = make_loader(
            ds, None, batch, share=RankShare.SLICE, num_workers=workers, **common
        )
    rates: dict[str, list[float]] = {name: [] for name in settings}
    sizes: dict[str, int] = {}
    for name, loader in loaders.items():  # untimed: start the workers, fill the caches
        sizes[name] = max(_bytes(b) for b in loader.epoch(0))
    for r in range(rounds):
        order = list(loaders) if r % 2 == 0 else list(loaders)[::-1]
        for name in order:
            start = time.perf_counter()
            scenes = sum(b.batch_size for b in loaders[name].epoch(r + 1))
            rates[name].append(scenes / (time.perf_counter() - start))
    window = {}
    if workers == 0:  # a worker's own cost does not depend on how many there are
        window = {n: worker_windows(store, masks, fn, batch, rounds) for n, fn in settings.items()}
    return {
        **{f"{n}_window_s": w[0] for n, w in window.items()},
        **{f"{n}_worker_scenes_per_s": w[1] for n, w in window.items()},
        "workers": workers,
        "batch": batch,
        "masks": masks is not None,
        **{f"{n}_scenes_per_s": statistics.median(v) for n, v in rates.items()},
        **{f"{n}_scenes_per_s_all": v for n, v in rates.items()},
        **{f"{n}_max_batch_mb": sizes[n] / 2**20 for n in settings},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", type=Path, required=True)
    parser.add_argument("--masks", type=Path, default=None)
    parser.add_argument("--workers", default="0,2")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="the JSON for make results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for masks in (args.masks, None) if args.out is not None else (args.masks,):
        for workers in (int(w) for w in args.workers.split(",")):
            row = measure(args.store, masks, workers, args.batch, args.rounds)
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out is not None:
        write_record(args.out, COMMAND, REPO, rows=rows)


if __name__ == "__main__":
    main()
