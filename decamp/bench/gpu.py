"""``decamp bench gpu-smoke`` (``make gpu-smoke``): the paper-sized training path on every
visible GPU, in a few minutes, ending in one JSON line.

On the embedded synthetic data (``decamp download/transform/mask``, the default's 1,500 train
and 500 val scenes), with the paper preset (:data:`decamp.presets.PAPER`: the paper's model,
bf16, loader workers, pinned memory) and two epochs per stage:

1. pre-training through ``stages/train.py`` (``torchrun``, one rank per GPU), SIGKILLed in its
   second epoch (the launcher and every rank, as a node failure would) and run again, which
   must resume from its epoch-1 checkpoint;
2. fine-tuning from the pre-trained encoder, the same way, uninterrupted;
3. evaluation of the fine-tuned model on the GPU.

The JSON line gives, per stage, the last epoch's steps/s and scenes/s (over every rank), the
share of the epoch rank 0 spent waiting for its next batch, and the peak GPU memory of rank
0. Without CUDA it fails at once with :class:`GpuSmokeError`.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from decamp.params import read_raw
from decamp.presets import overrides

#: Epochs of each training stage.
SMOKE_EPOCHS = 2
#: Steps between reads of the losses (rows of the dvclive series the kill waits for).
SMOKE_LOG_EVERY = 5
#: Rows of the second epoch the kill waits for past the first epoch's.
KILL_AFTER_ROWS = 2
#: How often the progress of a run is looked at.
POLL_S = 0.05
#: The most a stage may take.
STAGE_TIMEOUT_S = 600
#: The repository root (stages/train.py lives there).
REPO = Path(__file__).resolve().parents[2]
SPLITS = ("train", "val")
#: Per-epoch metrics the JSON line reports, as dvclive names them.
REPORTED = {
    "steps_per_s": "train/epoch/steps_per_s",
    "scenes_per_s": "train/epoch/samples_per_s",
    "loader_wait_share": "train/epoch/loader_wait_share",
    "peak_gpu_memory_gb": "train/epoch/peak_memory_gb",
}


class GpuSmokeError(RuntimeError):
    """The smoke run cannot run here, or a stage of it failed."""


def kill_tree(pid: int) -> None:
    """SIGKILL ``pid`` and every process under it (``torchrun`` starts its ranks in sessions
    of their own, so a process-group kill would miss them)."""
    import psutil

    root = psutil.Process(pid)
    tree = [root, *root.children(recursive=True)]
    for proc in tree:
        try:
            proc.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            continue
    psutil.wait_procs(tree, timeout=30)


def series(live_dir: Path, name: str) -> list[dict[str, str]]:
    """Rows of one dvclive series (``train/loss`` → ``plots/metrics/train/loss.tsv``)."""
    path = live_dir / "plots" / "metrics" / f"{name}.tsv"
    if not path.is_file():
        return []
    with path.open(encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


def _run(cmd: Sequence[str], cwd: Path, env: Mapping[str, str], what: str) -> str:
    done = subprocess.run(
        list(cmd), cwd=cwd, env=dict(env), capture_output=True, text=True, timeout=STAGE_TIMEOUT_S
    )
    if done.returncode != 0:
        raise GpuSmokeError(
            f"{what} failed ({done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
        )
    return done.stdout + done.stderr


def _stage(stage: str, work: Path, extra: Sequence[str] = ()) -> list[str]:
    run = work / stage
    args = [
        sys.executable,
        str(REPO / "stages" / "train.py"),
        stage,
        *extra,
        "--params",
        str(work / "params.yaml"),
        "--scenes",
        str(work / "scenes" / "train"),
        "--val",
        str(work / "scenes" / "val"),
        "--checkpoints",
        str(run / "checkpoints"),
        "--live",
        str(run / "live"),
        "--out",
        str(run / "model.pt"),
        "--metrics",
        str(run / "metrics.json"),
        "--no-progress",
    ]
    if stage == "pretrain":
        args += ["--masks", str(work / "masks")]
    return args


def _last_epoch(live_dir: Path) -> dict[str, float]:
    out: dict[str, float] = {}
    for key, name in REPORTED.items():
        rows = series(live_dir, name)
        if rows:
            out[key] = float(rows[-1][name.rsplit("/", 1)[-1]])
    return out


def _kill_in_second_epoch(cmd: list[str], work: Path, env: Mapping[str, str]) -> None:
    """Start pre-training, SIGKILL it once its first epoch is checkpointed and the second is
    under way."""
    live = work / "pretrain" / "live"
    last = work / "pretrain" / "checkpoints" / "last.pt"
    proc = subprocess.Popen(
        cmd, cwd=work, env=dict(env), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + STAGE_TIMEOUT_S
    first_epoch_rows = 0
    while True:
        if proc.poll() is not None:
            raise GpuSmokeError(f"pre-training ended ({proc.returncode}) before it was killed")
        if time.monotonic() > deadline:
            kill_tree(proc.pid)
            raise GpuSmokeError("pre-training made no progress to kill")
        rows = len(series(live, "train/loss"))
        if last.exists() and not first_epoch_rows:
            first_epoch_rows = rows
        if first_epoch_rows and rows >= first_epoch_rows + KILL_AFTER_ROWS:
            break
        time.sleep(POLL_S)
    kill_tree(proc.pid)
    proc.wait()


def gpu_smoke(work: Path, params_file: Path) -> dict[str, Any]:
    """Run the smoke test in ``work`` (created) and return its JSON-able summary.

    Raises:
        GpuSmokeError: no CUDA device, or a stage failed (its output in the message).
    """
    import torch

    if not torch.cuda.is_available():
        raise GpuSmokeError(
            "gpu-smoke needs CUDA: no CUDA device is visible to torch "
            f"(torch {torch.__version__}, CUDA build {torch.version.cuda})"
        )
    gpus = torch.cuda.device_count()
    work = Path(work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    smoke = [
        *overrides("paper"),
        "data.source=synthetic",
        f"pretrain.epochs={SMOKE_EPOCHS}",
        f"finetune.epochs={SMOKE_EPOCHS}",
        f"pretrain.log_every={SMOKE_LOG_EVERY}",
        f"finetune.log_every={SMOKE_LOG_EVERY}",
    ]
    from decamp.params import apply_overrides, from_dict

    raw = apply_overrides(read_raw(params_file), smoke)
    from_dict(raw)  # validate before anything runs
    (work / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    env = {k: v for k, v in os.environ.items() if k != "DECAMP_NPROC"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    decamp = [sys.executable, "-m", "decamp"]
    common = ["--params", str(work / "params.yaml")]
    start = time.perf_counter()
    for split in SPLITS:
        raw_dir, scenes = work / "raw" / split, work / "scenes" / split
        _run(
            [
                *decamp,
                "download",
                "--split",
                split,
                "--out",
                str(raw_dir),
                "--no-progress",
                *common,
            ],
            work,
            env,
            f"download {split}",
        )
        _run(
            [
                *decamp,
                "transform",
                "--split",
                split,
                "--raw",
                str(raw_dir),
                "--out",
                str(scenes),
                "--no-progress",
                *common,
            ],
            work,
            env,
            f"transform {split}",
        )
    _run(
        [
            *decamp,
            "mask",
            "--scenes",
            str(work / "scenes" / "train"),
            "--out",
            str(work / "masks"),
            *common,
        ],
        work,
        env,
        "mask",
    )
    data_s = time.perf_counter() - start

    pretrain = _stage("pretrain", work)
    _kill_in_second_epoch(pretrain, work, env)
    resumed = _run(pretrain, work, env, "pre-training (resumed)")
    if "resuming from" not in resumed:
        raise GpuSmokeError(f"pre-training did not resume after the kill:\n{resumed[-2000:]}")
    finetune = _stage(
        "finetune",
        work,
        ["--init", "pretrained", "--pretrained", str(work / "pretrain" / "model.pt")],
    )
    _run(finetune, work, env, "fine-tuning")
    _run(
        [
            *decamp,
            "evaluate",
            "--scenes",
            str(work / "scenes" / "val"),
            "--model",
            f"pretrained={work / 'finetune' / 'model.pt'}",
            "--live",
            f"pretrained={work / 'finetune' / 'live'}",
            "--metrics",
            str(work / "eval.json"),
            "--detail",
            str(work / "eval_detail.json"),
            "--per-scene",
            str(work / "eval_scenes.parquet"),
            "--figures",
            str(work / "figures"),
            "--device",
            "auto",
            *common,
        ],
        work,
        env,
        "evaluation",
    )
    return {
        "benchmark": "gpu-smoke",
        "gpus": gpus,
        "device": torch.cuda.get_device_name(0),
        "torch": str(torch.__version__),
        "pretrain": _last_epoch(work / "pretrain" / "live"),
        "finetune": _last_epoch(work / "finetune" / "live"),
        "killed_and_resumed": True,
        "data_s": round(data_s, 1),
        "total_s": round(time.perf_counter() - start, 1),
    }
