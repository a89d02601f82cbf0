"""Paired A/B of the training loader: two checkouts, the same store, interleaved rounds.

Each round runs one child process per checkout (``PYTHONPATH`` = that checkout) and worker
count, alternating the checkout order, and each child times whole shuffled, bucketed,
``drop_last`` epochs of batch ``--batch`` (the paper's 32) over the store with its masks,
after one untimed epoch, reporting scenes/s. A checkout whose ``make_loader`` still takes
``epoch=`` (the loader before the window bundles) is driven that way: a new DataLoader per
epoch, batches dealt round-robin to the workers. Run by hand, never by a test:

    python benchmarks/loader_ab.py --a /path/to/old/checkout --b . \\
        --store /path/to/store --masks /path/to/masks --workers 0,1,2 --rounds 2
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import ab  # benchmarks/ab.py, beside this script

CHILD = r"""
import inspect, json, sys, time
from pathlib import Path
import torch
from decamp.data.dataset import SceneDataset, make_loader
store, masks = sys.argv[1], sys.argv[2]
workers, batch, epochs = (int(a) for a in sys.argv[3:6])
torch.set_num_threads(1)
ds = SceneDataset(Path(store), Path(masks))
old = "epoch" in inspect.signature(make_loader).parameters
common = dict(shuffle=True, seed=0, num_workers=workers, drop_last=True, bucket=True)
if old:
    epoch_batches = lambda e: make_loader(ds, None, batch, epoch=e, **common)
else:
    from decamp.data.dataset import RankShare
    loader = make_loader(ds, None, batch, share=RankShare.SLICE, **common)
    epoch_batches = loader.epoch
rates = []
for e in range(epochs + 1):
    t = time.perf_counter()
    n = sum(b.batch_size for b in epoch_batches(e))
    if e:
        rates.append(n / (time.perf_counter() - t))
print(json.dumps(sorted(rates)[len(rates) // 2]))
"""


def child(checkout: Path, workers: int, args: argparse.Namespace) -> float:
    argv = [args.store, args.masks, str(workers), str(args.batch), str(args.epochs)]
    return float(ab.run_child(checkout, CHILD, argv))


def main() -> None:
    parser = ab.parser(__doc__.split("\n\n")[0])
    parser.add_argument("--workers", default="0,1,2")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    args.store, args.masks = str(Path(args.store).resolve()), str(Path(args.masks).resolve())
    counts = [int(w) for w in args.workers.split(",")]
    rates: dict[str, dict[int, list[float]]] = {"a": {}, "b": {}}
    for r in range(args.rounds):
        for w in counts:
            for side in ("a", "b") if r % 2 == 0 else ("b", "a"):
                rate = child(getattr(args, side).resolve(), w, args)
                rates[side].setdefault(w, []).append(rate)
    medians = {s: {w: statistics.median(v) for w, v in d.items()} for s, d in rates.items()}
    print(json.dumps({"scenes_per_s": medians, "all": rates, "batch": args.batch}))


if __name__ == "__main__":
    main()
