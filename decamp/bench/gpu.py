"""``decamp bench gpu-smoke`` (``make gpu-smoke``): the paper-sized training path on the visible
GPUs in minutes, ending in one JSON line: its steady-state speed on 1 GPU and on all of them,
the scaling efficiency, and a kill and a resume.

In a fresh work dir (:func:`fresh_work_dir`: one it made before is wiped, any other that is
not empty is refused), on synthetic data sized to give every rank at least
``warmup_steps + timed_steps`` steps of one epoch, with the paper preset
(:data:`decamp.presets.PAPER`: the paper's model, 32 scenes per GPU, bf16, loader workers,
pinned memory):

1. **Throughput.** One pre-training epoch through ``stages/train.py`` on 1 GPU, then one on
   all N visible GPUs (``torchrun``, one rank per GPU, NCCL). The losses are read every
   :data:`SMOKE_LOG_EVERY` steps, and each read logs its window's steps/s; the first
   ``warmup_steps`` steps (CUDA context, allocator, first windows of the loaders) are left
   out, and the rest, at least ``timed_steps``, give the steady-state steps/s
   (:func:`steady_rate`). With the batch per GPU fixed, the scaling efficiency is
   ``steps/s on N / steps/s on 1`` (1.0: N GPUs train N times the scenes per second). With
   fewer than 2 GPUs visible the JSON says so (``"scaling": null`` and a ``note``), and so
   does stderr: no NCCL traffic was exercised.
2. **Kill and resume.** Pre-training for 2 epochs on N GPUs, SIGKILLed in its second epoch
   (the launcher and every rank, as a node failure would), then run again, which must
   resume from its epoch-1 checkpoint.
3. Fine-tuning from the pre-trained encoder on N GPUs, and evaluation on the GPU.

Every stage runs in its own session under a timeout; a stage past it is killed with every
process under it (``torchrun``'s ranks included, :func:`kill_tree`), and any failure raises
:class:`GpuSmokeError` with the stage's output (the CLI exits non-zero). Without CUDA it
fails at once, unless asked for a dry run on CPU (``cpu_ranks``: Gloo ranks in place of
GPUs, e.g. with a tiny model), which tests the sequence on a machine without a GPU; its
figures are CPU figures, not GPU ones.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from decamp.params import apply_overrides, from_dict, read_raw
from decamp.presets import overrides

#: Epochs of each stage in the kill-and-resume part.
SMOKE_EPOCHS = 2
#: Steps between reads of the losses: one steps/s figure per read.
SMOKE_LOG_EVERY = 10
#: Steps left out of the throughput at the start of its epoch, and steps timed at least.
WARMUP_STEPS = 20
TIMED_STEPS = 100
#: Synthetic train scenes beyond the steps' need (window leftovers sit an epoch out).
SCENE_MARGIN = 1.15
#: Val scenes of the smoke data.
VAL_SCENES = 256
#: Rows of the second epoch the kill waits for past the first epoch's.
KILL_AFTER_ROWS = 2
#: How often the progress of a run is looked at.
POLL_S = 0.05
#: The most a stage may take.
STAGE_TIMEOUT_S = 900
#: The file that marks a work dir as made by the smoke run (so a rerun may wipe it).
MARKER = ".decamp-gpu-smoke"
#: The repository root (stages/train.py lives there).
REPO = Path(__file__).resolve().parents[2]
SPLITS = ("train", "val")
#: The per-read throughput series of the training loop (dvclive name).
STEPS_SERIES = "steps_per_s"
#: Per-epoch metrics the JSON line reports, as dvclive names them.
REPORTED = {
    "steps_per_s": "train/epoch/steps_per_s",
    "scenes_per_s": "train/epoch/samples_per_s",
    "loader_wait_share": "train/epoch/loader_wait_share",
    "peak_gpu_memory_gb": "train/epoch/peak_memory_gb",
}
FEW_GPUS_NOTE = (
    "fewer than 2 GPUs visible: no multi-GPU scaling was measured and no NCCL collective "
    "crossed GPUs; run it on a node with 2 or more GPUs"
)


class GpuSmokeError(RuntimeError):
    """The smoke run cannot run here, or a stage of it failed."""


@dataclass(frozen=True)
class SmokePlan:
    """What one smoke run does.

    Attributes:
        work: the work dir (fresh, see :func:`fresh_work_dir`).
        params_file: the params the preset is laid on.
        ranks: GPUs (or CPU ranks) of the N-rank runs.
        cpu: a dry run on CPU Gloo ranks (no CUDA needed).
        extra: more ``key=value`` overrides after the preset (a dry run's tiny model).
        warmup_steps: steps left out of the throughput.
        timed_steps: steps the throughput times at least.
        val_scenes: synthetic val scenes (validation and evaluation).
        timeout_s: the most each stage may take.
    """

    work: Path
    params_file: Path
    ranks: int
    cpu: bool = False
    extra: tuple[str, ...] = ()
    warmup_steps: int = WARMUP_STEPS
    timed_steps: int = TIMED_STEPS
    val_scenes: int = VAL_SCENES
    timeout_s: float = STAGE_TIMEOUT_S


@dataclass(frozen=True)
class Rate:
    """Steady-state speed of a run: ``steps`` timed over ``seconds``."""

    steps: int
    seconds: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else math.nan


def kill_tree(pid: int) -> None:
    """SIGKILL ``pid`` and every process under it (``torchrun`` starts its ranks in sessions
    of their own, so a process-group kill would miss them)."""
    import psutil

    try:
        root = psutil.Process(pid)
        tree = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return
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


def fresh_work_dir(work: Path) -> Path:
    """``work`` resolved, empty but for :data:`MARKER`: created, or wiped if a smoke run made
    it (its marker is there).

    Raises:
        GpuSmokeError: ``work`` is a file, or a non-empty dir without the marker (another
            run's files: nothing of them is read or deleted).
    """
    work = Path(work).resolve()
    if work.exists() and not work.is_dir():
        raise GpuSmokeError(f"--work {work}: a file, expected a directory")
    if work.is_dir() and any(work.iterdir()):
        if not (work / MARKER).is_file():
            raise GpuSmokeError(
                f"--work {work} is not empty and was not made by gpu-smoke (no {MARKER}): "
                "refusing to read or delete it; pass a new or empty directory"
            )
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    (work / MARKER).write_text("made by decamp bench gpu-smoke; a rerun deletes this dir\n")
    return work


def run_stage(
    cmd: Sequence[str], cwd: Path, env: Mapping[str, str], what: str, timeout_s: float
) -> str:
    """Run ``cmd`` in a session of its own; its output.

    Raises:
        GpuSmokeError: it failed (its output in the message), or ran past ``timeout_s``, when
            it and every process under it are killed first.
    """
    proc = subprocess.Popen(
        list(cmd),
        cwd=cwd,
        env=dict(env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        kill_tree(proc.pid)
        out, _ = proc.communicate()
        raise GpuSmokeError(
            f"{what}: still running after {timeout_s:g} s; killed it and every process "
            f"under it:\n{out[-4000:]}"
        ) from None
    if proc.returncode != 0:
        raise GpuSmokeError(f"{what} failed (exit {proc.returncode}):\n{out[-6000:]}")
    return out


def steady_rate(rows: Sequence[Mapping[str, str]], warmup_steps: int) -> Rate:
    """The steady-state speed from the per-read ``steps_per_s`` rows of one epoch.

    Each row is one read: ``step`` is the last step it covers (0-based), and it covers the
    steps since the previous row. Reads whose window starts before ``warmup_steps`` are
    left out; the rest add up to ``Rate(steps, seconds)``.
    """
    steps = seconds = 0.0
    previous = -1
    for row in rows:
        last = int(row["step"])
        count = last - previous
        if previous + 1 >= warmup_steps and count > 0:
            steps += count
            seconds += count / float(row[STEPS_SERIES])
        previous = last
    return Rate(int(steps), seconds)


def scaling(one: Rate, many: Rate | None, ranks: int) -> dict[str, Any]:
    """Steps/s on 1 and on ``ranks`` ranks and the efficiency; a note under 2 ranks."""
    out: dict[str, Any] = {"1": {"steps_per_s": one.steps_per_s, "timed_steps": one.steps}}
    if many is None or ranks < 2:
        return {**out, "efficiency": None, "note": FEW_GPUS_NOTE}
    out[str(ranks)] = {"steps_per_s": many.steps_per_s, "timed_steps": many.steps}
    return {**out, "efficiency": many.steps_per_s / one.steps_per_s}


def smoke_train_scenes(per_rank: int, ranks: int, plan: SmokePlan) -> int:
    """Synthetic train scenes for one epoch of at least ``warmup + timed`` steps (and two
    more reads) on ``ranks`` ranks of ``per_rank`` scenes."""
    steps = plan.warmup_steps + plan.timed_steps + 2 * SMOKE_LOG_EVERY
    return math.ceil(steps * per_rank * ranks * SCENE_MARGIN)


def _stage(stage: str, work: Path, run: Path, device: str, extra: Sequence[str] = ()) -> list[str]:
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
        "--device",
        device,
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


def _kill_in_second_epoch(
    cmd: list[str], run: Path, env: Mapping[str, str], plan: SmokePlan
) -> None:
    """Start pre-training, SIGKILL it once its first epoch is checkpointed and the second is
    under way."""
    live, last = run / "live", run / "checkpoints" / "last.pt"
    proc = subprocess.Popen(
        cmd,
        cwd=plan.work,
        env=dict(env),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + plan.timeout_s
    first_epoch_rows = 0
    try:
        while True:
            if proc.poll() is not None:
                raise GpuSmokeError(f"pre-training ended ({proc.returncode}) before it was killed")
            if time.monotonic() > deadline:
                raise GpuSmokeError("pre-training made no progress to kill")
            rows = len(series(live, "train/loss"))
            if last.exists() and not first_epoch_rows:
                first_epoch_rows = rows
            if first_epoch_rows and rows >= first_epoch_rows + KILL_AFTER_ROWS:
                break
            time.sleep(POLL_S)
    finally:
        kill_tree(proc.pid)
        proc.wait()


class _Smoke:
    """One smoke run's environment and commands."""

    def __init__(self, plan: SmokePlan) -> None:
        self.plan = plan
        self.work = plan.work
        self.device = "cpu" if plan.cpu else "cuda"
        env = {k: v for k, v in os.environ.items() if k != "DECAMP_NPROC"}
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        if plan.cpu:
            env["CUDA_VISIBLE_DEVICES"] = ""
        self.env = env

    def ranks_env(self, ranks: int) -> dict[str, str]:
        """The environment of a training launch on ``ranks`` GPUs (or CPU ranks)."""
        env = dict(self.env)
        if self.plan.cpu:
            env["DECAMP_NPROC"] = str(ranks)
        elif ranks == 1:
            visible = env.get("CUDA_VISIBLE_DEVICES", "").split(",")[0].strip()
            env["CUDA_VISIBLE_DEVICES"] = visible or "0"
        return env

    def decamp(self, what: str, *args: str) -> str:
        cmd = [sys.executable, "-m", "decamp", *args, "--params", str(self.work / "params.yaml")]
        return run_stage(cmd, self.work, self.env, what, self.plan.timeout_s)

    def data(self) -> None:
        for split in SPLITS:
            raw, scenes = self.work / "raw" / split, self.work / "scenes" / split
            self.decamp(
                f"download {split}",
                "download",
                "--split",
                split,
                "--out",
                str(raw),
                "--no-progress",
            )
            self.decamp(
                f"transform {split}",
                "transform",
                "--split",
                split,
                "--raw",
                str(raw),
                "--out",
                str(scenes),
                "--no-progress",
            )
        self.decamp(
            "mask",
            "mask",
            "--scenes",
            str(self.work / "scenes" / "train"),
            "--out",
            str(self.work / "masks"),
        )

    def throughput(self, ranks: int) -> Rate:
        """Steady-state steps/s of one pre-training epoch on ``ranks`` ranks."""
        run = self.work / f"throughput-{ranks}"
        cmd = _stage("pretrain", self.work, run, self.device, ["-S", "pretrain.epochs=1"])
        run_stage(
            cmd, self.work, self.ranks_env(ranks), f"throughput on {ranks}", self.plan.timeout_s
        )
        rate = steady_rate(series(run / "live", STEPS_SERIES), self.plan.warmup_steps)
        if rate.steps < self.plan.timed_steps:
            raise GpuSmokeError(
                f"throughput on {ranks}: {rate.steps} steps timed after the warm-up, expected "
                f"at least {self.plan.timed_steps} (too few train scenes?)"
            )
        return rate


def gpu_smoke(plan: SmokePlan) -> dict[str, Any]:
    """Run the smoke test of ``plan`` and return its JSON-able summary.

    Raises:
        GpuSmokeError: no CUDA device (unless a CPU dry run), a work dir it may not use, or a
            stage that failed or ran past its timeout (its output in the message).
    """
    import torch

    if not plan.cpu and not torch.cuda.is_available():
        raise GpuSmokeError(
            "gpu-smoke needs CUDA: no CUDA device is visible to torch "
            f"(torch {torch.__version__}, CUDA build {torch.version.cuda})"
        )
    if plan.ranks < 1:
        raise GpuSmokeError(f"gpu-smoke needs at least one rank, got {plan.ranks}")
    start = time.perf_counter()
    work = fresh_work_dir(plan.work)
    plan = dataclasses.replace(plan, work=work)
    smoke = [
        *overrides("paper"),
        "data.source=synthetic",
        *plan.extra,
        f"pretrain.log_every={SMOKE_LOG_EVERY}",
        f"finetune.log_every={SMOKE_LOG_EVERY}",
        f"pretrain.epochs={SMOKE_EPOCHS}",
        f"finetune.epochs={SMOKE_EPOCHS}",
    ]
    raw = apply_overrides(read_raw(plan.params_file), smoke)
    per_rank = int(from_dict(raw).pretrain.batch_size)
    counts = [
        f"data.synthetic.train={smoke_train_scenes(per_rank, plan.ranks, plan)}",
        f"data.synthetic.val={plan.val_scenes}",
    ]
    raw = apply_overrides(raw, counts)
    params = from_dict(raw)  # validate before anything runs
    if params.pretrain.batch_scope != "rank":
        raise GpuSmokeError("gpu-smoke measures scaling at a fixed batch per GPU: batch_scope=rank")
    (work / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    run = _Smoke(plan)
    run.data()
    data_s = time.perf_counter() - start

    one = run.throughput(1)
    many = run.throughput(plan.ranks) if plan.ranks >= 2 else None
    speed = scaling(one, many, plan.ranks)
    if many is None:
        print(f"gpu-smoke: {FEW_GPUS_NOTE}", file=sys.stderr, flush=True)

    pre = work / "pretrain"
    pretrain = _stage("pretrain", work, pre, run.device)
    env = run.ranks_env(plan.ranks)
    _kill_in_second_epoch(pretrain, pre, env, plan)
    resumed = run_stage(pretrain, work, env, "pre-training (resumed)", plan.timeout_s)
    if "resuming from" not in resumed:
        raise GpuSmokeError(f"pre-training did not resume after the kill:\n{resumed[-2000:]}")
    fine = work / "finetune"
    init = ["--init", "pretrained", "--pretrained", str(pre / "model.pt")]
    run_stage(
        _stage("finetune", work, fine, run.device, init), work, env, "fine-tuning", plan.timeout_s
    )
    run.decamp(
        "evaluation",
        "evaluate",
        "--scenes",
        str(work / "scenes" / "val"),
        "--model",
        f"pretrained={fine / 'model.pt'}",
        "--live",
        f"pretrained={fine / 'live'}",
        "--metrics",
        str(work / "eval.json"),
        "--detail",
        str(work / "eval_detail.json"),
        "--per-scene",
        str(work / "eval_scenes.parquet"),
        "--figures",
        str(work / "figures"),
        "--device",
        "cpu" if plan.cpu else "auto",
    )
    return {
        "benchmark": "gpu-smoke",
        "device": "cpu (dry run)" if plan.cpu else torch.cuda.get_device_name(0),
        "gpus": 0 if plan.cpu else plan.ranks,
        "ranks": plan.ranks,
        "torch": str(torch.__version__),
        "batch": {"per_rank": per_rank, "global_on_all": per_rank * plan.ranks},
        "throughput_steps_per_s": speed,
        "scaling": speed["efficiency"],
        "pretrain": _last_epoch(pre / "live"),
        "finetune": _last_epoch(fine / "live"),
        "killed_and_resumed": True,
        "data_s": round(data_s, 1),
        "total_s": round(time.perf_counter() - start, 1),
    }
