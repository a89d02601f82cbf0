"""The lr rule for AdamW when the batch grows: pre-training at batch 32 against batch 128 at
lr × 1, × 2 (the square-root rule) and × 4 (the linear rule), the val loss after equal epochs.

Everything else is the default of ``params.yaml`` (3,000 synthetic train scenes, D = 64, 3
epochs, warm-up of one epoch, which the schedule converts to steps at each batch). For every
seed the data is generated once (``decamp download``/``transform``/``mask`` with ``--seed``),
then the four runs go one after another, one process each (``decamp pretrain --seed``, one
rank: the batch is the global batch). Each run's ``metrics.json`` is kept, so a second call
skips the runs already done. Run by hand, never by a test (12 runs of minutes each):

    python benchmarks/lr_batch.py --work /tmp/lr-batch --seeds 0,1,2

It prints one JSON line per run and writes them, with the commit and the CPU, to ``--out``;
``make results`` renders docs/gpu.md's table from that file (mean ± std of ``val/loss`` over
the seeds; tools/results/bench.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools.provenance import write_record  # noqa: E402

COMMAND = "python benchmarks/lr_batch.py --work /tmp/lr-batch --out metrics/bench/lr_batch.json"
#: The default batch and lr (params.yaml), and the grown batch.
BASE_BATCH, BASE_LR = 32, 3e-3
BIG_BATCH = 128
#: (name, batch, lr): the baseline, then batch 128 at lr x1, x2 (sqrt), x4 (linear).
RUNS = (
    ("b32 lr x1", BASE_BATCH, BASE_LR),
    ("b128 lr x1", BIG_BATCH, BASE_LR),
    ("b128 lr x2 (sqrt)", BIG_BATCH, 2 * BASE_LR),
    ("b128 lr x4 (linear)", BIG_BATCH, 4 * BASE_LR),
)
SPLITS = ("train", "val")


def decamp(*args: str, cwd: Path) -> None:
    """``python -m decamp <args>`` in ``cwd``, failing loudly."""
    cmd = [sys.executable, "-m", "decamp", *args]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}")


def make_data(root: Path, seed: int, params: Path) -> Path:
    """The seed's train and val stores and the masks, once."""
    data = root / f"s{seed}"
    done = data / "masks" / ".done"
    if done.exists():
        return data
    common = ["--params", str(params), "--seed", str(seed)]  # transform has no seed
    for split in SPLITS:
        raw = data / "raw" / split
        decamp("download", "--split", split, "--out", str(raw), "--no-progress", *common, cwd=root)
        decamp(
            "transform", "--split", split, "--raw", str(raw), "--out",
            str(data / "scenes" / split), "--no-progress", "--params", str(params), cwd=root,
        )  # fmt: skip
    decamp(
        "mask", "--scenes", str(data / "scenes" / "train"), "--out", str(data / "masks"),
        *common, cwd=root,
    )  # fmt: skip
    done.touch()
    return data


def pretrain(root: Path, data: Path, seed: int, batch: int, lr: float, params: Path) -> dict:
    """One pre-training run (kept in ``root/runs``); its val loss and wall time."""
    run = root / "runs" / f"s{seed}-b{batch}-lr{lr:g}"
    result = run / "result.json"
    if result.exists():
        return dict(json.loads(result.read_text()))
    start = time.perf_counter()
    decamp(
        "pretrain", "--params", str(params), "--seed", str(seed),
        "-S", f"pretrain.batch_size={batch}", "-S", f"pretrain.lr={lr}",
        "--scenes", str(data / "scenes" / "train"), "--masks", str(data / "masks"),
        "--val", str(data / "scenes" / "val"), "--checkpoints", str(run / "checkpoints"),
        "--live", str(run / "live"), "--out", str(run / "model.pt"),
        "--metrics", str(run / "metrics.json"), "--no-progress", "--restart", cwd=root,
    )  # fmt: skip
    metrics = json.loads((run / "metrics.json").read_text())
    out = {
        "seed": seed,
        "batch": batch,
        "lr": lr,
        "val_loss": metrics["val"]["loss"],
        "wall_s": round(time.perf_counter() - start, 1),
    }
    result.write_text(json.dumps(out))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True, help="scratch dir (data and runs)")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--params", type=Path, default=REPO / "params.yaml")
    parser.add_argument("--out", type=Path, default=None, help="the JSON for make results")
    parser.add_argument(
        "--commit",
        default=None,
        help="the decamp commit run (default: this checkout)",
    )
    args = parser.parse_args()
    root = args.work.resolve()
    root.mkdir(parents=True, exist_ok=True)
    params = args.params.resolve()
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        data = make_data(root, seed, params)
        for _, batch, lr in RUNS:
            row = pretrain(root, data, seed, batch, lr, params)
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out is not None:
        write_record(args.out, COMMAND, REPO, commit=args.commit, rows=rows)


if __name__ == "__main__":
    main()
