"""The one training loop of pre-training and fine-tuning: DDP, exact resume, dvclive.

A stage describes its model, data and loss as a :class:`TrainTask` and calls :func:`fit`.
``fit`` runs as one plain process, or one process per GPU under ``torchrun`` (see
:mod:`decamp.distributed`), and

- optimises with AdamW (decay on ``dim() >= 2`` params only) under a warm-up + cosine
  schedule (:mod:`decamp.train.schedule`), gradient clipping, and ``train.precision``
  (``bf16`` autocast or ``fp32``);
- takes ``train.batch_size`` scenes per rank (``batch_scope=rank``: the global batch grows
  with the ranks) or per step (``batch_scope=global``: the same global batches at any world
  size, shared out over the ranks, which differ by at most one scene); either way its loss
  terms are means over the global batch (:func:`decamp.distributed.weighted_mean`), so the
  gradient of a step is the global batch's whatever each rank's share;
- keeps the step free of host syncs: the loss terms and the gradient norm accumulate on the
  device and are read (one all-reduce, one copy) every ``train.log_every`` steps and at the
  end of every epoch, where a non-finite loss stops the run before anything is written;
- validates every ``train.val_every`` epochs and after the last one (batch-size-weighted
  mean of every loss term over the whole val set, each rank its share of the batches,
  all-reduced);
- checkpoints every epoch to ``out_dir/last.pt`` and, when the epoch is the best so far by
  ``val/loss`` (``train/epoch/loss`` without val), ``out_dir/best.pt`` — atomically, rank 0;
- resumes from ``out_dir/last.pt`` when it exists. Rank 0 alone reads it (to the CPU),
  decides, and broadcasts the decision and the states, so ranks on node-local disks agree.
  A checkpoint of other params is refused (``error``) or replaced (``restart``, what the DVC
  stages use: changed params are a new run); one written by another world size (so another
  batch share: the checkpoint records the world size, the per-rank and the global batch) or
  with another step count is always refused with an error naming both, since it cannot be
  resumed exactly (``restart=True``, the stages' ``--restart``, starts over on purpose);
- fails as one job: a rank that raises logs it, aborts the process group without waiting
  for its peers (:func:`decamp.distributed.abort`) and raises on, so the launcher ends the
  other ranks; a collective that waits longer than ``train.collective_timeout_s`` raises;
- logs to dvclive (rank 0): per read ``train/<term>``, ``lr``, ``samples_per_s``,
  ``steps_per_s``, ``grad_norm`` (means over the steps read); per epoch ``train/epoch/<term>``,
  ``train/epoch/samples_per_s``, ``val/<term>``, ``epoch`` and the ``best/*`` summary; the
  dvclive step is the optimizer step;
- writes ``final_path`` at the end: the weights of the **last** epoch (not the best): the
  schedule ends at its floor lr so the last weights are the converged ones, and choosing by
  val loss would select on the split the evaluation stage reports on. ``best.pt`` stays in
  ``out_dir`` for whoever wants it.

Deterministic algorithms (``torch.use_deterministic_algorithms``) are on for CPU runs only,
where a run at a fixed thread count repeats its bits and the flag costs little. On CUDA it
stays off: in a launch-bound step its extra work (a NaN fill of every new allocation, the
slower deterministic kernels) is pure cost, and a GPU run would still not repeat its bits
(bf16 autocast, cuBLAS' split reductions and atomic adds in scatter/index backward order
their sums by timing). What that gives up: two GPU runs of the same params differ in the
last bits and drift apart over the epochs; a resumed GPU run continues from the exact saved
state but is not bit-equal to an uninterrupted one.

Exact resume: every epoch starts by seeding python ``random``, numpy and torch from
``(seed, epoch, rank)``, and the task's ``train_loader(epoch, ...)`` is a pure function of
``(seed, epoch)``, so a run killed after epoch ``e`` and resumed gives, on CPU, the weights of
an uninterrupted run bit for bit. Only epoch boundaries are checkpointed: a run killed
mid-epoch redoes that epoch, and the dvclive series are cut back to the checkpoint's step so
they continue without duplicate steps.

Host syncs left in a training step: none on the loop's side; every ``log_every`` steps one
all-reduce of the accumulated terms and its copy to the host. Per epoch: the validation
read, the task's ``epoch_end`` hook (representation health), the checkpoint.
"""

from __future__ import annotations

import abc
import contextlib
import csv
import dataclasses
import math
import os
import random
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
import torch.distributed as dist
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from torch import Tensor, nn

from decamp import atomic
from decamp.choices import Precision
from decamp.distributed import (
    BatchShare,
    DistInfo,
    abort,
    all_reduce_sum,
    barrier,
    batch_share,
    global_batch_means,
    init_distributed,
    teardown,
)
from decamp.params import TrainParams
from decamp.train import checkpoint as ckpt
from decamp.train.schedule import make_scheduler, param_groups, warmup_steps_for

if TYPE_CHECKING:
    from dvclive import Live

LAST_NAME = "last.pt"
#: Logged throughput metrics contain this; they are timings, not results.
THROUGHPUT_KEY = "samples_per_s"
#: Per-epoch facts of the machine, not results (left out of checkpoints, like throughput):
#: optimizer steps per second, the share of the epoch's wall time the training process
#: spent waiting for its next batch, and the peak GPU memory of this rank.
STEPS_KEY = "steps_per_s"
LOADER_WAIT_KEY = "loader_wait_share"
PEAK_MEMORY_KEY = "peak_memory_gb"
TIMING_KEYS = (THROUGHPUT_KEY, STEPS_KEY, LOADER_WAIT_KEY, PEAK_MEMORY_KEY)
GIB = 2**30
BEST_NAME = "best.pt"
#: The loss term every task must return; it is the one back-propagated.
LOSS_KEY = "loss"
#: The model file's ``source``: which checkpoint the final weights come from.
FINAL_SOURCE = "last"
OnMismatch = Literal["error", "restart"]


class TrainLoopError(RuntimeError):
    """A task or argument that breaks the loop's contract (wrong batch count, bad loss, ...)."""


class TrainTask(abc.ABC):
    """What a stage provides to :func:`fit`: the abstract methods, and the hooks, whose
    defaults do nothing (override those the task needs).

    ``loss`` receives the model as :func:`fit` runs it: during training a
    ``DistributedDataParallel`` wrapper under torchrun, so call it through ``forward``
    (``model(...)``) — a method reached through ``.module`` bypasses gradient sync. In
    validation it receives the unwrapped model, in ``eval()`` mode, under ``no_grad``.
    """

    @abc.abstractmethod
    def build_model(self) -> nn.Module:
        """The model on CPU, deterministic from the (already seeded) RNG."""

    @abc.abstractmethod
    def loss(self, model: nn.Module, batch: Any) -> Mapping[str, Tensor]:
        """Scalar loss terms of one batch; ``"loss"`` is optimised, every term is logged.
        Means should go through :func:`decamp.distributed.weighted_mean` (global under DDP)."""

    @abc.abstractmethod
    def steps_per_epoch(self, world: int) -> int:
        """Batches every rank's ``train_loader`` yields per epoch at this world size."""

    @abc.abstractmethod
    def train_loader(self, epoch: int, rank: int, world: int) -> Iterable[Any]:
        """This rank's batches of ``epoch`` (its share of the global batches), a pure
        function of (seed, epoch, rank, world); exactly ``steps_per_epoch(world)`` batches."""

    @abc.abstractmethod
    def val_loader(self, rank: int, world: int) -> Iterable[Any] | None:
        """This rank's share of the val batches (all of them over the ranks), or None."""

    @abc.abstractmethod
    def batch_size(self, batch: Any) -> int:
        """Samples in ``batch`` (loss weighting and throughput)."""

    @abc.abstractmethod
    def move(self, batch: Any, device: torch.device) -> Any:
        """``batch`` on ``device``."""

    def lr_scale(self, name: str) -> float:
        """lr multiplier of the parameter ``name``."""
        return 1.0

    def epoch_end(
        self, model: nn.Module, epoch: int, metrics: Mapping[str, float], device: torch.device
    ) -> dict[str, float]:
        """Extra metrics of epoch ``epoch`` (1-based), after its validation, on every rank,
        with the unwrapped model in eval mode under ``no_grad`` (e.g. representation
        health); may raise to stop a run that went wrong before its checkpoint is written."""
        return {}

    def unused_parameters(self) -> bool:
        """The loss leaves some parameters without a gradient (a switched-off term's
        decoder), so DDP must look for them (``find_unused_parameters``, a graph traversal
        per step)."""
        return False


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit` did."""

    #: epochs completed in total (over every run resumed into this one).
    epochs_done: int
    global_step: int
    #: every epoch is done and ``final_path`` written.
    completed: bool
    #: epoch count of the checkpoint this run resumed from; None for a fresh start.
    resumed_from: int | None
    best_metric: str
    best_value: float
    best_epoch: int
    #: the last completed epoch's metrics (``train/epoch/<term>``, ``val/<term>``, ...).
    metrics: dict[str, float]
    final_path: Path | None


@dataclass(frozen=True)
class _Paths:
    out_dir: Path
    live_dir: Path
    final_path: Path


@dataclass(frozen=True)
class _Options:
    max_epochs_this_run: int | None
    progress: bool
    match_sections: tuple[str, ...] | None
    on_mismatch: OnMismatch
    restart_finished: bool
    restart: bool


@dataclass
class _State:
    epoch: int = 0
    global_step: int = 0
    best_value: float = math.inf
    best_epoch: int = 0
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)


class _Action(StrEnum):
    """What rank 0 decided to do with ``last.pt``."""

    FRESH = "fresh"
    RESUME = "resume"
    RESTART = "restart"
    ERROR = "error"


@dataclass(frozen=True)
class _Resume:
    """Rank 0's decision on ``last.pt``, broadcast to every rank."""

    action: _Action
    message: str = ""
    #: the checkpoint (CPU tensors) when resuming
    stored: dict[str, Any] | None = None


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """A 32-bit seed, a pure function of (seed, epoch, rank)."""
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(1)[0])


def seed_everything(seed: int) -> None:
    """Seed python ``random``, numpy's global generator and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _say(info: DistInfo, console: Console, message: str) -> None:
    if info.is_main:
        console.print(message, highlight=False, soft_wrap=True)


def _state_dict_cpu(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().cpu() for k, v in model.state_dict().items()}


def _train_dict(train: TrainParams) -> dict[str, Any]:
    return dataclasses.asdict(train)


def _params_differences(
    stored: Mapping[str, Any],
    params_dict: Mapping[str, Any],
    train: TrainParams,
    sections: Iterable[str] | None,
) -> list[str]:
    diffs = ckpt.params_differences(stored["params"], params_dict, sections)
    train_dict = _train_dict(train)
    if not any(section == train_dict for section in params_dict.values()):
        diffs += ckpt.params_differences(
            {"train": stored["train"]}, {"train": train_dict}, ("train",)
        )
    return diffs


def _run_differences(
    stored: Mapping[str, Any], share: BatchShare, steps_per_epoch: int
) -> list[str]:
    """What makes an exact resume impossible although the params agree."""
    diffs = []
    if stored["world_size"] != share.world:
        then = stored.get("batch")
        before = f"global batch {then['global']}" if isinstance(then, Mapping) else "?"
        diffs.append(
            f"world size {stored['world_size']} -> {share.world} ({before} -> {share.describe()})"
        )
    if stored["steps_per_epoch"] != steps_per_epoch:
        diffs.append(
            f"steps_per_epoch {stored['steps_per_epoch']} -> {steps_per_epoch} (the data changed)"
        )
    return diffs


def _decide(
    last_path: Path,
    params_dict: Mapping[str, Any],
    train: TrainParams,
    steps_per_epoch: int,
    share: BatchShare,
    opts: _Options,
) -> _Resume:
    """Rank 0's decision on ``last.pt`` (read to the CPU)."""
    if not last_path.exists():
        return _Resume(_Action.FRESH)
    if opts.restart:
        return _Resume(_Action.RESTART, f"{last_path}: restart asked for; training from scratch")
    stored = ckpt.load_checkpoint(last_path, map_location="cpu")
    diffs = _params_differences(stored, params_dict, train, opts.match_sections)
    if diffs and opts.on_mismatch == "error":
        return _Resume(_Action.ERROR, ckpt.describe_differences(last_path, diffs))
    if diffs:
        changed = "; ".join(diffs)
        return _Resume(
            _Action.RESTART, f"{last_path}: params changed ({changed}); training from scratch"
        )
    if opts.restart_finished and int(stored["epoch"]) >= train.epochs:
        # a finished run is not a crash to resume: the stage was re-run on purpose
        return _Resume(
            _Action.RESTART,
            f"{last_path}: its run finished ({stored['epoch']} epochs); training from scratch",
        )
    run_diffs = _run_differences(stored, share, steps_per_epoch)
    if run_diffs:
        return _Resume(
            _Action.ERROR,
            f"{last_path} cannot be resumed exactly: {'; '.join(run_diffs)}. Resume with "
            f"the run's world size, or start over on purpose: pass --restart (or set "
            f"DECAMP_RESTART=1 for dvc repro), or delete {last_path.parent}.",
        )
    return _Resume(_Action.RESUME, stored=stored)


def _broadcast(decision: _Resume | None, info: DistInfo) -> _Resume:
    """Rank 0's decision on every rank (the states travel with it)."""
    if not info.distributed or not dist.is_initialized():
        assert decision is not None
        return decision
    box: list[Any] = [decision]
    dist.broadcast_object_list(box, src=0)
    received = box[0]
    assert isinstance(received, _Resume)
    return received


def _trim_live(live_dir: Path, step: int) -> None:
    """Drop dvclive rows logged at ``step`` or later (a run killed mid-epoch logged them)."""
    for tsv in sorted((live_dir / "plots" / "metrics").rglob("*.tsv")):
        with tsv.open(encoding="utf-8", newline="") as fh:
            rows = list(csv.DictReader(fh, delimiter="\t"))
            fields = list(rows[0]) if rows else []
        kept = [r for r in rows if int(r["step"]) < step]
        if len(kept) == len(rows):
            continue
        with atomic.atomic_file(tsv) as tmp, tmp.open("w", encoding="utf-8", newline="") as fh:
            writer = csv.DictWriter(fh, fields, delimiter="\t", lineterminator=os.linesep)
            writer.writeheader()
            writer.writerows(kept)


def _open_live(live_dir: Path, resume: bool, step: int) -> Live:
    from dvclive import Live

    if resume:
        _trim_live(live_dir, step)
    live = Live(str(live_dir), resume=resume, save_dvc_exp=False, dvcyaml=None, report=None)
    live.step = step
    return live


def _scalar_terms(terms: Mapping[str, Tensor], where: str) -> dict[str, Tensor]:
    if LOSS_KEY not in terms:
        raise TrainLoopError(
            f"{where}: task.loss returned {sorted(terms)}, which lacks {LOSS_KEY!r}"
        )
    out = {}
    for key, value in terms.items():
        if not isinstance(value, Tensor) or value.numel() != 1:
            raise TrainLoopError(
                f"{where}: loss term {key!r} must be a scalar tensor, got {value!r}"
            )
        out[key] = value
    return out


def _gather_keys(keys: set[str], info: DistInfo) -> list[str]:
    if not (info.distributed and dist.is_initialized()):
        return sorted(keys)
    every: list[set[str] | None] = [None] * info.world_size
    dist.all_gather_object(every, keys)
    return sorted(set().union(*(k for k in every if k)))


def _validate(
    task: TrainTask,
    model: nn.Module,
    info: DistInfo,
    autocast: contextlib.AbstractContextManager[Any],
) -> dict[str, float] | None:
    """Batch-size-weighted mean of every loss term over the val set (all ranks together)."""
    loader = task.val_loader(info.rank, info.world_size)
    if loader is None:
        return None
    sums: dict[str, Tensor] = {}
    weights: dict[str, Tensor] = {}
    model.eval()
    try:
        with torch.no_grad():
            for batch in loader:
                n = task.batch_size(batch)
                with autocast:
                    terms = _scalar_terms(
                        task.loss(model, task.move(batch, info.device)), "validation"
                    )
                for key, value in terms.items():
                    zero = torch.zeros((), dtype=torch.float64, device=info.device)
                    sums[key] = sums.get(key, zero) + value.detach().to(torch.float64) * n
                    weights[key] = weights.get(key, zero) + n
    finally:
        model.train()
    keys = _gather_keys(set(sums), info)
    if not keys:
        return None
    zero = torch.zeros((), dtype=torch.float64, device=info.device)
    packed = torch.stack(
        [torch.stack([sums.get(k, zero), weights.get(k, zero)]) for k in keys]
    )  # (K, 2)
    packed = all_reduce_sum(packed).cpu()
    return {f"val/{k}": float(s / w) for k, (s, w) in zip(keys, packed.tolist(), strict=True) if w}


def _progress(show: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}"),
        TextColumn("lr {task.fields[lr]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not show,
    )


class _Waits:
    """Seconds the training process spent waiting for its next batch."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def timed(self, loader: Iterable[Any]) -> Iterator[Any]:
        it = iter(loader)
        while True:
            start = time.perf_counter()
            try:
                batch = next(it)
            except StopIteration:
                return
            finally:
                self.seconds += time.perf_counter() - start
            yield batch


def _batches(loader: Iterable[Any], steps_per_epoch: int, epoch: int) -> Iterator[Any]:
    count = 0
    for batch in loader:
        if count == steps_per_epoch:
            raise TrainLoopError(
                f"epoch {epoch + 1}: train_loader yields more than "
                f"steps_per_epoch={steps_per_epoch} batches"
            )
        count += 1
        yield batch
    if count != steps_per_epoch:
        raise TrainLoopError(
            f"epoch {epoch + 1}: train_loader yielded {count} batches, "
            f"expected steps_per_epoch={steps_per_epoch}"
        )


class _Window:
    """Loss terms and gradient norms of the steps since the last read, on the device.

    Layout of the accumulator: ``[steps, samples, grad_norm, term_0, term_1, ...]`` (float64),
    so one all-reduce and one copy read everything.
    """

    STEPS, SAMPLES, GRAD_NORM, TERMS = 0, 1, 2, 3

    def __init__(self, keys: list[str], device: torch.device) -> None:
        self.keys = keys
        self.device = device
        self.acc = torch.zeros(self.TERMS + len(keys), dtype=torch.float64, device=device)
        self.host_samples = 0
        self.host_steps = 0
        self.started = time.perf_counter()

    def add(self, terms: Mapping[str, Tensor], samples: int, grad_norm: Tensor | None) -> None:
        vals = torch.stack([terms[k].detach().reshape(()).to(torch.float64) for k in self.keys])
        self.acc[self.TERMS :] += vals
        self.acc[self.STEPS] += 1.0
        self.acc[self.SAMPLES] += samples
        if grad_norm is not None:
            self.acc[self.GRAD_NORM] += grad_norm.detach().to(torch.float64)
        self.host_steps += 1
        self.host_samples += samples

    def read(self, world: int) -> tuple[dict[str, float], float, float, float]:
        """Every rank: (term means, grad-norm mean, global samples, seconds) since the last
        read; resets the window."""
        packed = all_reduce_sum(self.acc.clone()).cpu()
        steps = float(packed[self.STEPS]) / world
        means = {
            k: float(v) / world / steps
            for k, v in zip(self.keys, packed[self.TERMS :].tolist(), strict=True)
        }
        grad_norm = float(packed[self.GRAD_NORM]) / world / steps
        samples = float(packed[self.SAMPLES])
        now = time.perf_counter()
        seconds = now - self.started
        self.acc.zero_()
        self.host_steps, self.host_samples, self.started = 0, 0, now
        return means, grad_norm, samples, seconds


def fit(
    task: TrainTask,
    train: TrainParams,
    out_dir: Path,
    live_dir: Path,
    final_path: Path,
    params_dict: Mapping[str, Any],
    device: str = "auto",
    max_epochs_this_run: int | None = None,
    progress: bool = True,
    *,
    match_sections: Iterable[str] | None = None,
    on_mismatch: OnMismatch = "error",
    restart_finished: bool = False,
    restart: bool = False,
) -> FitResult:
    """Train ``task`` for ``train.epochs`` epochs, resuming from ``out_dir/last.pt`` if present.

    Args:
        task: model, data and loss (see :class:`TrainTask`).
        train: optimisation params (``epochs``, ``batch_size`` and ``batch_scope``, ``lr``,
            ``precision``, ``log_every``, ``collective_timeout_s``, ...).
        out_dir: checkpoint dir (``last.pt``, ``best.pt``); a DVC ``persist`` output.
        live_dir: dvclive dir.
        final_path: the stage's model file (``decamp-model`` format, last epoch's weights).
        params_dict: the whole params of the run, stored in checkpoints and compared on resume.
        device: ``auto``, ``cpu``, ``cuda`` (→ ``cuda:LOCAL_RANK``) or ``cuda:N``.
        max_epochs_this_run: stop after this many epochs in this call, without writing
            ``final_path`` (tests simulate a crash with it); None = run to the end.
        progress: show a progress bar (rank 0).
        match_sections: params sections that must equal the checkpoint's to resume;
            None = every section but ``eval`` (worker counts are never compared).
        on_mismatch: ``error`` refuses a checkpoint written with other params;
            ``restart`` deletes it and trains from scratch.
        restart_finished: a ``last.pt`` whose run already finished is not resumed but
            restarted (a DVC stage re-run because its code or data changed).
        restart: delete ``last.pt`` and train from scratch whatever it holds.

    Returns:
        A :class:`FitResult`.

    Raises:
        CheckpointError: ``last.pt`` unreadable, written with other params (``error``), or by
            another world size or step count (every rank raises it).
        DistributedError: a global batch too small for the ranks, a bad device.
        TrainLoopError: a task breaking its contract, or a non-finite loss.
    """
    if max_epochs_this_run is not None and max_epochs_this_run < 1:
        raise TrainLoopError(f"max_epochs_this_run must be >= 1 or None, got {max_epochs_this_run}")
    if on_mismatch not in ("error", "restart"):
        raise TrainLoopError(f"on_mismatch: expected 'error' or 'restart', got {on_mismatch!r}")
    opts = _Options(
        max_epochs_this_run=max_epochs_this_run,
        progress=progress,
        match_sections=None if match_sections is None else tuple(match_sections),
        on_mismatch=on_mismatch,
        restart_finished=restart_finished,
        restart=restart,
    )
    paths = _Paths(Path(out_dir), Path(live_dir), Path(final_path))
    info = init_distributed(device, timeout_s=train.collective_timeout_s)
    try:
        with deterministic(train.threads, info):
            run = _start_or_resume(task, train, paths, dict(params_dict), info, opts)
            with _progress(opts.progress and info.is_main) as bar:
                run.bar = bar
                run.bar_task = bar.add_task(
                    "train",
                    total=(run.end_epoch - run.state.epoch) * run.steps_per_epoch,
                    loss="-",
                    lr="-",
                )
                for epoch in range(run.state.epoch, run.end_epoch):
                    metrics = _train_epoch(run, epoch)
                    _end_epoch(run, epoch, metrics)
            result = _finish(run)
    except BaseException as exc:
        if info.distributed:
            print(
                f"rank {info.rank}/{info.world_size}: {type(exc).__name__}: {exc}; leaving the "
                "process group",
                file=sys.stderr,
                flush=True,
            )
        abort(info)
        raise
    teardown(info)
    return result


@contextlib.contextmanager
def deterministic(threads: int, info: DistInfo) -> Iterator[None]:
    """Run with this rank's share of ``threads`` torch threads and, on CPU, deterministic
    algorithms (see the module text for CUDA), restoring both.

    The share is ``threads // LOCAL_WORLD_SIZE`` (at least 1), so a node runs ``threads``
    threads whatever its rank count; a fixed count gives the same float sums in the same
    order on every run.
    """
    local_world = info.local_world_size if info.distributed else 1
    before = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(max(1, threads // local_world))
    if info.device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        torch.use_deterministic_algorithms(before[1])


def _autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    if Precision(precision) == Precision.BF16:
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@dataclass
class _Run:
    """Everything one call of :func:`fit` trains with, from :func:`_start_or_resume`."""

    task: TrainTask
    train: TrainParams
    paths: _Paths
    params_dict: dict[str, Any]
    info: DistInfo
    share: BatchShare
    steps_per_epoch: int
    model: nn.Module
    #: the model as the step runs it (DDP wrapper under torchrun)
    net: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    state: _State
    resumed_from: int | None
    best_metric: str
    end_epoch: int
    live: Live | None
    console: Console
    bar: Progress | None = None
    bar_task: Any = None

    @property
    def last_path(self) -> Path:
        return self.paths.out_dir / LAST_NAME

    @property
    def best_path(self) -> Path:
        return self.paths.out_dir / BEST_NAME


def _start_or_resume(
    task: TrainTask,
    train: TrainParams,
    paths: _Paths,
    params_dict: dict[str, Any],
    info: DistInfo,
    opts: _Options,
) -> _Run:
    """Build the model, optimizer and schedule, then resume ``last.pt``, restart, or start
    fresh as rank 0 decides (every rank gets its decision)."""
    console = Console()
    share = batch_share(train.batch_size, train.batch_scope, info.world_size)
    steps_per_epoch = task.steps_per_epoch(info.world_size)
    if steps_per_epoch < 1:
        raise TrainLoopError(
            f"steps_per_epoch must be >= 1, got {steps_per_epoch}: too few training scenes "
            f"for a {share.describe()}"
        )
    if info.world_size > 1:
        _say(info, console, f"{share.describe()} (batch_scope={train.batch_scope})")
    total_steps = train.epochs * steps_per_epoch
    warmup = warmup_steps_for(train.warmup_epochs, steps_per_epoch, total_steps)

    seed_everything(train.seed)
    model = task.build_model().to(info.device)
    groups = param_groups(model, train.weight_decay, lr=train.lr, lr_scale=task.lr_scale)
    optimizer = torch.optim.AdamW(groups, lr=train.lr)
    scheduler = make_scheduler(optimizer, total_steps, warmup, train.min_lr_ratio)
    state = _State()
    last_path, best_path = paths.out_dir / LAST_NAME, paths.out_dir / BEST_NAME
    has_val = task.val_loader(info.rank, info.world_size) is not None
    best_metric = f"val/{LOSS_KEY}" if has_val else f"train/epoch/{LOSS_KEY}"

    decision = None
    if info.is_main:
        try:
            decision = _decide(last_path, params_dict, train, steps_per_epoch, share, opts)
        except ckpt.CheckpointError as exc:
            # every rank must hear of it (the others wait at the broadcast), then all raise
            decision = _Resume(_Action.ERROR, str(exc))
        except (KeyError, TypeError, ValueError) as exc:
            decision = _Resume(_Action.ERROR, f"{last_path}: cannot be resumed ({exc!r})")
    decision = _broadcast(decision, info)
    resumed_from: int | None = None
    if decision.action == _Action.ERROR:
        raise ckpt.CheckpointError(decision.message)
    if decision.action == _Action.RESTART:
        _say(info, console, decision.message)
        if info.is_main:
            last_path.unlink(missing_ok=True)
            best_path.unlink(missing_ok=True)
    if decision.action == _Action.RESUME:
        stored = decision.stored
        assert stored is not None
        model.load_state_dict(stored["model"])  # copies the CPU tensors onto the device
        optimizer.load_state_dict(stored["optimizer"])  # casts the states to the params' device
        scheduler.load_state_dict(stored["scheduler"])
        ckpt.restore_rng(stored["rng"])
        best = stored["best"]
        state = _State(
            stored["epoch"], stored["global_step"], best["value"], best["epoch"], stored["metrics"]
        )
        resumed_from = state.epoch
        _say(
            info,
            console,
            f"resuming from {last_path}: epoch {state.epoch}/{train.epochs}, "
            f"step {state.global_step}",
        )
    del decision
    barrier()

    net: nn.Module = model
    if info.distributed:
        net = nn.parallel.DistributedDataParallel(
            model,
            device_ids=[info.device.index] if info.device.type == "cuda" else None,
            find_unused_parameters=task.unused_parameters(),
        )
    live = None
    if info.is_main:
        live = _open_live(paths.live_dir, resumed_from is not None, state.global_step)
    end_epoch = train.epochs
    if opts.max_epochs_this_run is not None:
        end_epoch = min(end_epoch, state.epoch + opts.max_epochs_this_run)
    return _Run(
        task=task,
        train=train,
        paths=paths,
        params_dict=params_dict,
        info=info,
        share=share,
        steps_per_epoch=steps_per_epoch,
        model=model,
        net=net,
        optimizer=optimizer,
        scheduler=scheduler,
        state=state,
        resumed_from=resumed_from,
        best_metric=best_metric,
        end_epoch=end_epoch,
        live=live,
        console=console,
    )


def _train_epoch(run: _Run, epoch: int) -> dict[str, float]:
    """One epoch of optimizer steps; its ``train/epoch/*`` metrics (every rank)."""
    task, train, info, state = run.task, run.train, run.info, run.state
    dev = info.device
    seed_everything(epoch_seed(train.seed, epoch, info.rank))
    if run.bar is not None:
        run.bar.update(run.bar_task, description=f"epoch {epoch + 1}/{train.epochs}")
    run.net.train()
    keys: list[str] | None = None
    window: _Window | None = None
    epoch_sums: dict[str, float] = {}
    epoch_samples, epoch_reads_steps = 0.0, 0
    epoch_start = time.perf_counter()
    waits = _Waits()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    params_to_clip = [p for g in run.optimizer.param_groups for p in g["params"]]
    loader = waits.timed(task.train_loader(epoch, info.rank, info.world_size))
    for i, batch in enumerate(_batches(loader, run.steps_per_epoch, epoch)):
        where = f"epoch {epoch + 1}, step {state.global_step}"
        n = task.batch_size(batch)
        with global_batch_means(), _autocast(train.precision, dev):
            terms = _scalar_terms(task.loss(run.net, task.move(batch, dev)), where)
        if keys is None:
            keys = sorted(terms)
            window = _Window(keys, dev)
        elif sorted(terms) != keys:
            raise TrainLoopError(f"{where}: loss terms {sorted(terms)} differ from {keys}")
        assert window is not None
        run.optimizer.zero_grad(set_to_none=True)
        terms[LOSS_KEY].backward()
        grad_norm = (
            nn.utils.clip_grad_norm_(params_to_clip, train.grad_clip)
            if train.grad_clip > 0
            else None
        )
        lr = max(g["lr"] for g in run.optimizer.param_groups)
        run.optimizer.step()
        run.scheduler.step()
        window.add(terms, n, grad_norm)
        state.global_step += 1
        last_of_epoch = i == run.steps_per_epoch - 1
        if state.global_step % train.log_every and not last_of_epoch:
            continue
        steps_read = window.host_steps
        means, gnorm, samples, seconds = window.read(info.world_size)
        if not math.isfinite(means[LOSS_KEY]):
            raise TrainLoopError(
                f"{where}: non-finite loss in the last {steps_read} steps ({means})"
            )
        for k, v in means.items():
            epoch_sums[k] = epoch_sums.get(k, 0.0) + v * steps_read
        epoch_samples += samples
        epoch_reads_steps += steps_read
        if run.live is not None:
            run.live.step = state.global_step - 1
            for k, v in means.items():
                run.live.log_metric(f"train/{k}", v)
            run.live.log_metric("lr", lr)
            run.live.log_metric(THROUGHPUT_KEY, samples / max(seconds, 1e-9))
            run.live.log_metric(STEPS_KEY, steps_read / max(seconds, 1e-9))
            if grad_norm is not None:
                run.live.log_metric("grad_norm", gnorm)
        if run.bar is not None:
            run.bar.update(
                run.bar_task, advance=steps_read, loss=f"{means[LOSS_KEY]:.4f}", lr=f"{lr:.2e}"
            )
    assert keys is not None  # steps_per_epoch >= 1
    train_secs = time.perf_counter() - epoch_start
    metrics = {f"train/epoch/{k}": epoch_sums[k] / epoch_reads_steps for k in keys}
    metrics[f"train/epoch/{THROUGHPUT_KEY}"] = epoch_samples / max(train_secs, 1e-9)
    metrics[f"train/epoch/{STEPS_KEY}"] = run.steps_per_epoch / max(train_secs, 1e-9)
    metrics[f"train/epoch/{LOADER_WAIT_KEY}"] = waits.seconds / max(train_secs, 1e-9)
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated(dev) / GIB
        metrics[f"train/epoch/{PEAK_MEMORY_KEY}"] = peak
    return metrics


def _end_epoch(run: _Run, epoch: int, metrics: dict[str, float]) -> None:
    """Validate (on schedule), run the task's ``epoch_end``, track the best epoch, and
    checkpoint (rank 0); every rank leaves together."""
    task, train, info, state = run.task, run.train, run.info, run.state
    dev = info.device
    validate_now = (epoch + 1) % train.val_every == 0 or epoch + 1 == train.epochs
    if validate_now:
        metrics.update(_validate(task, run.model, info, _autocast(train.precision, dev)) or {})
    run.model.eval()
    try:
        with torch.no_grad():
            metrics.update(task.epoch_end(run.model, epoch + 1, metrics, dev))
    finally:
        run.model.train()
    best_metric = run.best_metric
    validated = best_metric in metrics
    if not validated and (validate_now or not best_metric.startswith("val/")):
        raise TrainLoopError(f"epoch {epoch + 1}: no {best_metric!r} in {sorted(metrics)}")
    state.epoch = epoch + 1
    state.metrics = metrics
    improved = validated and metrics[best_metric] < state.best_value
    if improved:
        state.best_value, state.best_epoch = metrics[best_metric], state.epoch
    if info.is_main:
        _log_epoch(run.live, metrics, state, best_metric)
        payload = _checkpoint(
            run.model, run.optimizer, run.scheduler, state, run.params_dict, train
        )
        payload.update(
            steps_per_epoch=run.steps_per_epoch,
            best=_best(state, best_metric),
            world_size=info.world_size,
            batch=run.share.as_dict(),
        )
        ckpt.save_atomic(payload, run.last_path)
        if improved:
            ckpt.copy_atomic(run.last_path, run.best_path)
        shown = "  ".join(f"{k} {v:.4g}" for k, v in metrics.items())
        _say(info, run.console, f"epoch {state.epoch}/{train.epochs}  {shown}")
    barrier()


def _finish(run: _Run) -> FitResult:
    """Write the model file when every epoch is done (rank 0) and close the log."""
    state, info = run.state, run.info
    completed = state.epoch == run.train.epochs
    if completed and info.is_main:
        ckpt.save_atomic(
            _model_file(run.model, state, run.params_dict, run.train, run.best_metric),
            run.paths.final_path,
        )
        _say(
            info,
            run.console,
            f"wrote {run.paths.final_path} (weights of epoch {state.epoch}, the last)",
        )
    barrier()
    if run.live is not None:
        run.live.end()
    return FitResult(
        epochs_done=state.epoch,
        global_step=state.global_step,
        completed=completed,
        resumed_from=run.resumed_from,
        best_metric=run.best_metric,
        best_value=state.best_value,
        best_epoch=state.best_epoch,
        metrics=dict(state.metrics),
        final_path=run.paths.final_path if completed else None,
    )


def _log_epoch(
    live: Live | None, metrics: Mapping[str, float], state: _State, best_metric: str
) -> None:
    """Epoch metrics at the epoch's last step."""
    if live is None:
        return
    live.step = state.global_step - 1
    for k, v in metrics.items():
        live.log_metric(k, v)
    live.log_metric("epoch", state.epoch)
    live.log_metric(f"best/{best_metric}", state.best_value, plot=False)
    live.log_metric("best/epoch", state.best_epoch, plot=False)
    live.make_summary()


def _results_only(metrics: Mapping[str, float]) -> dict[str, float]:
    """The metrics without the timings (:data:`TIMING_KEYS`), so that a rerun on the same
    machine writes the same bytes."""
    return {k: v for k, v in metrics.items() if not any(t in k for t in TIMING_KEYS)}


def _best(state: _State, best_metric: str) -> dict[str, Any]:
    return {"metric": best_metric, "value": state.best_value, "epoch": state.best_epoch}


def _checkpoint(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    state: _State,
    params_dict: Mapping[str, Any],
    train: TrainParams,
) -> dict[str, Any]:
    """The checkpoint's model/optimizer/progress part; :func:`_fit` adds run facts."""
    return {
        "format": ckpt.CHECKPOINT_FORMAT,
        "version": ckpt.FORMAT_VERSION,
        "model": _state_dict_cpu(model),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "epoch": state.epoch,
        "global_step": state.global_step,
        "rng": ckpt.capture_rng(),
        "params": dict(params_dict),
        "train": _train_dict(train),
        "metrics": _results_only(state.metrics),
        "torch": str(torch.__version__),
    }


def _model_file(
    model: nn.Module,
    state: _State,
    params_dict: Mapping[str, Any],
    train: TrainParams,
    best_metric: str,
) -> dict[str, Any]:
    return {
        "format": ckpt.MODEL_FORMAT,
        "version": ckpt.FORMAT_VERSION,
        "model": _state_dict_cpu(model),
        "params": dict(params_dict),
        "train": _train_dict(train),
        "epoch": state.epoch,
        "global_step": state.global_step,
        "source": FINAL_SOURCE,
        "best": _best(state, best_metric),
        "metrics": _results_only(state.metrics),
        "torch": str(torch.__version__),
    }


__all__ = [
    "FitResult",
    "Precision",
    "TrainLoopError",
    "TrainTask",
    "epoch_seed",
    "fit",
    "seed_everything",
]
