"""What ``*.compile: true`` costs on CPU, side by side with eager in one process: the graphs
an epoch compiles (distinct bucketed shape pairs), the seconds of each compile, and the step
time once compiled against eager on the same batch.

The data is the default's (``params.yaml``: synthetic train scenes of seed 0, made here with
``decamp download``/``transform``), the model the default's or, with ``--preset paper``, the
paper's. The epoch's shapes come from a seeded permutation of the train scenes in full
batches of ``--batch-size`` (training drops the last partial batch). Then ``--pairs`` of the
most frequent shape pairs are compiled (inductor, as the training stage does) and timed: the
first compiled step of a pair is its compile, the next ``--repeats`` alternate with eager
steps on the same batch (median each). CPU figures only; a GPU's are estimates.

    python benchmarks/compile_ab.py --work /tmp/compile-ab --out metrics/bench/compile.json

Prints one JSON line for the epoch's shapes and one per compiled pair, and writes them, with
the commit and CPU, to ``--out``; ``make results`` renders docs/gpu.md's table from it.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from decamp.bench.model import paper_masks  # noqa: E402
from decamp.data.dataset import SceneDataset  # noqa: E402
from decamp.model.shapes import bucket_size  # noqa: E402
from decamp.params import load_params  # noqa: E402
from decamp.presets import preset_params  # noqa: E402
from decamp.train.schedule import param_groups  # noqa: E402
from decamp.train.tasks import PretrainTask  # noqa: E402
from tools.provenance import write_record  # noqa: E402

PARAMS_FILE = REPO / "params.yaml"
COMMAND = "python benchmarks/compile_ab.py --work /tmp/compile-ab --out metrics/bench/compile.json"


def make_store(work: Path, params: Path) -> Path:
    """The default's seed-0 train store, once."""
    store = work / "scenes" / "train"
    if (store / ".done").exists():
        return store
    raw = work / "raw" / "train"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for args in (
        ["download", "--split", "train", "--out", str(raw), "--seed", "0"],
        ["transform", "--split", "train", "--raw", str(raw), "--out", str(store)],
    ):
        cmd = [sys.executable, "-m", "decamp", *args, "--params", str(params), "--no-progress"]
        subprocess.run(cmd, cwd=work, env=env, check=True, capture_output=True)
    (store / ".done").touch()
    return store


def epoch_pairs(dataset: SceneDataset, batch_size: int, seed: int = 0) -> collections.Counter:
    """The bucketed (agents, lanes) pair of every full batch of one shuffled epoch."""
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))
    pairs: collections.Counter = collections.Counter()
    for start in range(0, len(order) - batch_size + 1, batch_size):
        batch = dataset.__getitems__(order[start : start + batch_size].tolist())
        N, L = batch.agent_position.shape[1], batch.lane_points.shape[1]
        pairs[(bucket_size(N), bucket_size(L))] += 1
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--preset", default=None, help="paper: the paper-sized model")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the stage's")
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="the JSON for make results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    store = make_store(args.work, PARAMS_FILE)
    p = preset_params(args.preset, PARAMS_FILE) if args.preset else load_params(PARAMS_FILE)
    batch_size = args.batch_size or p.pretrain.batch_size
    dataset = SceneDataset(store, on_the_fly=paper_masks(p))
    pairs = epoch_pairs(dataset, batch_size)
    epoch = {
        "batches": sum(pairs.values()),
        "graphs_per_epoch": len(pairs),
        "pairs": {f"{n}x{lanes}": c for (n, lanes), c in pairs.most_common()},
    }
    print(json.dumps(epoch), flush=True)

    scene_task: dict[str, Any] = {"train_set": dataset, "val_set": None, "scenes": None}
    tasks = {
        name: PretrainTask(
            **scene_task,
            train=replace(p.pretrain, compile=flag),
            val_batch=batch_size,
            params=p,
        )
        for name, flag in (("eager", False), ("compiled", True))
    }
    torch.manual_seed(0)
    model = tasks["eager"].build_model().train()
    opt = torch.optim.AdamW(param_groups(model, p.pretrain.weight_decay), lr=p.pretrain.lr)
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0)).tolist()
    wanted = [pair for pair, _ in pairs.most_common(args.pairs)]
    rows = []
    for start in range(0, len(order) - batch_size + 1, batch_size):
        if not wanted:
            break
        batch = dataset.__getitems__(order[start : start + batch_size])
        pair = (bucket_size(batch.agent_position.shape[1]), bucket_size(batch.lane_points.shape[1]))
        if pair not in wanted:
            continue
        wanted.remove(pair)

        def step(task: PretrainTask, batch: Any = batch) -> float:
            begin = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            task.loss(model, batch)["loss"].backward()
            opt.step()
            return time.perf_counter() - begin

        compile_s = step(tasks["compiled"])
        times: dict[str, list[float]] = {"eager": [], "compiled": []}
        step(tasks["eager"])  # warm
        for _ in range(args.repeats):
            for name in ("eager", "compiled"):
                times[name].append(step(tasks[name]))
        eager, compiled = (statistics.median(times[n]) for n in ("eager", "compiled"))
        row = {
            "pair": f"{pair[0]}x{pair[1]}",
            "first_compiled_step_s": round(compile_s, 1),
            "eager_step_s": round(eager, 4),
            "compiled_step_s": round(compiled, 4),
            "speedup": round(eager / compiled, 3),
            "batch_size": batch_size,
            "threads": args.threads,
            "model_dim": p.model.dim,
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.out is not None:
        write_record(args.out, COMMAND, REPO, epoch=epoch, rows=rows)


if __name__ == "__main__":
    main()
