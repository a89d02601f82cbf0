"""Paired A/B of the training step: two checkouts, the same batches, interleaved rounds.

Each round runs one child process per checkout (``PYTHONPATH`` = that checkout, so each
imports its own ``decamp``), alternating the order, and each child times ``--steps``
pre-training and fine-tuning steps (forward, loss, backward, AdamW) of the default model on
the same scene indices of a store, after two warm-up steps, with ``--threads`` torch threads.
The medians over rounds are printed as one JSON line. Run by hand, never by a test:

    python benchmarks/step_ab.py --a /path/to/old/checkout --b . \\
        --store data/s0/scenes/train --masks data/s0/masks --rounds 3
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import ab  # benchmarks/ab.py, beside this script

#: What a child runs: the checkout's own params, model, losses and dataset.
CHILD = r"""
import json, sys, time
from pathlib import Path
import numpy as np, torch
from decamp.params import load_params
from decamp.data.dataset import SceneDataset
from decamp.model.pretrain import DecampPretrain, pretrain_losses
from decamp.model.forecast import MultiWorldForecaster, forecast_loss
store, masks = sys.argv[1], sys.argv[2]
steps, threads, batch = (int(a) for a in sys.argv[3:6])
torch.set_num_threads(threads)
p = load_params("params.yaml")
rng = np.random.default_rng(0)
out = {}
for stage in ("pretrain", "finetune"):
    ds = SceneDataset(Path(store), Path(masks) if stage == "pretrain" else None)
    idx = [np.sort(rng.choice(len(ds), batch, replace=False)) for _ in range(steps + 2)]
    batches = [ds.__getitems__(list(map(int, i))) for i in idx]
    torch.manual_seed(0)
    if stage == "pretrain":
        model = DecampPretrain(p.model, ds.lane_points)
        f = p.pretrain
        loss = lambda b: pretrain_losses(
            model(b), b, f.alpha, True, True, True, target_norm=f.target_norm
        )
    else:
        model = MultiWorldForecaster.from_params(p.model, p.finetune)
        f = p.finetune
        loss = lambda b: forecast_loss(model(b), b, f.huber_delta, winner=f.winner)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    times = []
    for i, b in enumerate(batches):
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss(b)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(list(model.parameters()), 5.0)
        opt.step()
        if i >= 2:
            times.append(time.perf_counter() - t)
    out[stage] = sorted(times)[len(times) // 2]
print(json.dumps(out))
"""


def child(checkout: Path, args: argparse.Namespace) -> dict[str, float]:
    argv = [args.store, args.masks, str(args.steps), str(args.threads), str(args.batch)]
    result: dict[str, float] = ab.run_child(checkout, CHILD, argv)
    return result


def main() -> None:
    parser = ab.parser(__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    args.store, args.masks = str(Path(args.store).resolve()), str(Path(args.masks).resolve())
    runs: dict[str, list[dict[str, float]]] = {"a": [], "b": []}
    for r in range(args.rounds):
        order = ("a", "b") if r % 2 == 0 else ("b", "a")
        for side in order:
            runs[side].append(child(getattr(args, side).resolve(), args))
    result = {
        side: {k: statistics.median(run[k] for run in rs) for k in rs[0]}
        for side, rs in runs.items()
    }
    ratio = {k: result["a"][k] / result["b"][k] for k in result["a"]}
    print(json.dumps({"step_s": result, "a_over_b": ratio, "rounds": args.rounds}))


if __name__ == "__main__":
    main()
