"""Training-step and inference benchmarks of the paper-sized models over a scene store.

``decamp bench pretrain-step|finetune-step`` time forward + backward + AdamW of the model and
loss that training builds (:class:`decamp.train.tasks.PretrainTask` / ``FinetuneTask``);
``decamp bench infer`` the latency of one-scene inference. Every size and setting (model
sizes, lr, weight decay, alpha, the loss switches, mask ratios, modes) comes from the params
the CLI reads with the paper preset applied (:func:`decamp.presets.preset_params`).
"""

from __future__ import annotations

import os
import statistics
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from decamp.bench import MIB, peak_rss_mb
from decamp.choices import StepKind
from decamp.data.batch import SceneBatch
from decamp.data.dataset import OnTheFlyMasks, SceneDataset
from decamp.model.forecast import MultiWorldForecaster
from decamp.params import Params, TrainParams
from decamp.train.schedule import param_groups
from decamp.train.tasks import FinetuneTask, PretrainTask, finetune_derive, pretrain_derive

#: The loss of one training step, forward included: ``(model, batch) -> {"loss": ...}`` (or
#: the loss tensor), as :meth:`decamp.train.tasks.PretrainTask.loss` computes it.
LossFn = Callable[[nn.Module, SceneBatch], "Mapping[str, Tensor] | Tensor"]
#: Operators listed per phase in the benchmark's ``calls``.
TOP_OPERATORS = 12
#: Prefix of every ATen operator name.
ATEN_PREFIX = "aten."


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_memory_mb(device: torch.device) -> float:
    """Peak GPU memory allocated on cuda, else the process's peak RSS (MiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / MIB
    return peak_rss_mb()


def _timed(fn: Callable[[], None], steps: int, warmup: int, device: torch.device) -> list[float]:
    times: list[float] = []
    for i in range(warmup + steps):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return times


class OpCounter(TorchDispatchMode):
    """Counts the operator calls that reach a backend (each a kernel launch on a GPU, or
    the host work of a view), by operator name (``aten.`` stripped)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: Counter[str] = Counter()

    def __torch_dispatch__(  # type: ignore[override]
        self, func: Any, types: Any, args: tuple[Any, ...] = (), kwargs: Any = None
    ) -> Any:
        self.calls[str(func.overloadpacket).removeprefix(ATEN_PREFIX)] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        """Calls counted so far."""
        return sum(self.calls.values())


@dataclass(frozen=True)
class StepCalls:
    """Operator calls of one training step, by phase.

    Attributes:
        forward: the model's forward with its loss (``loss_fn``).
        backward: ``loss.backward()``.
        optimizer: ``optimizer.step()``.
        top_forward / top_backward: the most frequent operators of each phase.
    """

    forward: int
    backward: int
    optimizer: int
    top_forward: list[tuple[str, int]]
    top_backward: list[tuple[str, int]]

    @property
    def model(self) -> int:
        """The model's own calls: forward + backward."""
        return self.forward + self.backward

    def as_dict(self) -> dict[str, Any]:
        """JSON-able: every phase, the model's total and each side's share of the step."""
        total = self.model + self.optimizer
        return {
            "forward": self.forward,
            "backward": self.backward,
            "model": self.model,
            "optimizer": self.optimizer,
            "model_share": self.model / total,
            "optimizer_share": self.optimizer / total,
            "top_forward": dict(self.top_forward),
            "top_backward": dict(self.top_backward),
        }


def count_step_calls(
    model: nn.Module,
    loss_fn: LossFn,
    batch: SceneBatch,
    optimizer: torch.optim.Optimizer,
    top: int = TOP_OPERATORS,
) -> StepCalls:
    """Count the operator calls of one training step (zero_grad, forward and loss,
    backward, optimizer step), phase by phase.

    An optimizer's first step also makes its state (a few calls per tensor more): count a
    later one. The optimizer decides the optimizer's count: ``torch.optim.AdamW(..., foreach=True)``
    (CUDA's default) is a few calls per parameter group and a few per tensor; the
    per-tensor loop (the CPU default) about ten per tensor; ``fused=True`` a handful.

    Args:
        model: in train mode, on the batch's device.
        loss_fn: ``(model, batch) -> {"loss": ...}`` (or the loss tensor).
        batch: on the model's device.
        optimizer: over ``model``'s parameters; it takes one step.
        top: operators listed per phase.
    """
    optimizer.zero_grad(set_to_none=True)
    forward, backward, step = OpCounter(), OpCounter(), OpCounter()
    with forward:
        result = loss_fn(model, batch)
    loss = result if isinstance(result, Tensor) else result["loss"]
    with backward:
        loss.backward()
    with step:
        optimizer.step()
    return StepCalls(
        forward.total,
        backward.total,
        step.total,
        forward.calls.most_common(top),
        backward.calls.most_common(top),
    )


def step_flops(step: Callable[[], None]) -> int:
    """FLOPs (torch's FlopCounterMode: matrix products, convolutions and attention) of one
    call of ``step``."""
    flops = FlopCounterMode(display=False)
    with flops:
        step()
    return int(flops.get_total_flops())


def benchmark_step(
    model: nn.Module,
    loss_fn: LossFn,
    batch: SceneBatch,
    optimizer: torch.optim.Optimizer,
    steps: int,
    warmup: int,
    threads: int | None = None,
) -> dict[str, Any]:
    """Time full training steps: zero_grad, forward, loss, backward, optimizer step.

    Args:
        model: on its target device, in train mode after the call.
        loss_fn: ``(model, batch) -> {"loss": ...}`` (or the loss tensor), forward included.
        batch: moved to the model's device first (not timed).
        optimizer: over ``model``'s parameters.
        steps: timed steps after ``warmup`` untimed ones.
        threads: ``torch.set_num_threads`` during the run (restored after); None = as is.

    Returns:
        ``gflop_per_step``; ``ops_per_step`` (operator calls: on a GPU, kernel launches or
        the host work of a view) and ``calls``, their split into the model's forward,
        backward and the optimizer (:class:`StepCalls`, counted with a foreach AdamW over
        the same parameter groups, the optimizer of a CUDA run, whatever ``optimizer``
        is); ``samples_per_s`` (batch size / median step time), ``step_s`` (median),
        ``step_s_all``, ``peak_memory_mb`` (RSS on CPU — process lifetime peak —,
        ``max_memory_allocated`` on cuda), ``threads``, ``batch_size``, ``device``,
        ``parameters``.
    """
    device = next(model.parameters()).device
    batch = batch.to(device)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    model.train()

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        result = loss_fn(model, batch)
        loss = result if isinstance(result, Tensor) else result["loss"]
        loss.backward()
        optimizer.step()

    try:
        times = _timed(step, steps, warmup, device)
        flops = step_flops(step)
        twin = _foreach_twin(optimizer)
        count_step_calls(model, loss_fn, batch, twin)  # its state made: a steady step next
        counted = count_step_calls(model, loss_fn, batch, twin)
    finally:
        torch.set_num_threads(previous)
    median = statistics.median(times)
    return {
        "gflop_per_step": flops / 1e9,
        "ops_per_step": counted.model + counted.optimizer,
        "calls": counted.as_dict(),
        "samples_per_s": batch.batch_size / median,
        "step_s": median,
        "step_s_all": times,
        "peak_memory_mb": _peak_memory_mb(device),
        "threads": torch.get_num_threads() if threads is None else threads,
        "batch_size": batch.batch_size,
        "device": str(device),
        "parameters": sum(p.numel() for p in model.parameters()),
    }


def _foreach_twin(optimizer: torch.optim.Optimizer) -> torch.optim.Optimizer:
    """An AdamW with ``foreach=True`` over ``optimizer``'s parameter groups and settings
    (fresh state): what CUDA's default AdamW runs, so the optimizer's count is a GPU
    run's whatever device the benchmark is on (the CPU default is the per-tensor loop)."""
    groups = [{k: v for k, v in g.items() if k != "foreach"} for g in optimizer.param_groups]
    return torch.optim.AdamW(groups, foreach=True)


def benchmark_inference(
    model: nn.Module, batch: SceneBatch, steps: int, warmup: int, threads: int | None = None
) -> dict[str, Any]:
    """Median forward latency in eval mode under ``torch.inference_mode``.

    Returns:
        ``latency_ms`` (median), ``latency_ms_all``, ``threads``, ``batch_size``, ``device``.
    """
    device = next(model.parameters()).device
    batch = batch.to(device)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    model.eval()

    def forward() -> None:
        with torch.inference_mode():
            model(batch)

    try:
        times = _timed(forward, steps, warmup, device)
    finally:
        torch.set_num_threads(previous)
    return {
        "latency_ms": statistics.median(times) * 1e3,
        "latency_ms_all": [x * 1e3 for x in times],
        "threads": torch.get_num_threads() if threads is None else threads,
        "batch_size": batch.batch_size,
        "device": str(device),
    }


def paper_masks(params: Params) -> OnTheFlyMasks:
    """Masks drawn per batch at ``mask.*``'s ratios (the paper's r1, r2, r3 under its preset)."""
    m = params.mask
    return OnTheFlyMasks(m.history, m.future, m.lane, seed=m.seed)


def first_scenes(dataset: SceneDataset, batch_size: int) -> SceneBatch:
    """The first ``batch_size`` scenes of a dataset as one batch (repeated when it holds
    fewer)."""
    idx = np.arange(batch_size) % len(dataset)
    return dataset.__getitems__(idx.tolist())


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is visible")
    return torch.device(name)


def bench_train_step(
    store: Path,
    kind: str,
    params: Params,
    batch_size: int = 32,
    threads: int = 1,
    steps: int = 10,
    warmup: int = 3,
    device: str = "cpu",
) -> dict[str, Any]:
    """Forward + backward + AdamW of the pre-training or fine-tuning model of ``params``.

    Args:
        store: a scene store dir; its first ``batch_size`` scenes are the batch (masked at
            ``mask.*``'s ratios for pre-training).
        kind: a :class:`StepKind` value.
        params: the run's params (the CLI applies the paper preset): the model and loss are
            the ones training builds from them, AdamW takes the stage's lr and weight decay.
        batch_size: scenes per step.
        threads: ``torch.set_num_threads`` during the run.
        steps: timed steps after ``warmup`` untimed ones.
        device: ``cpu`` or ``cuda``.

    Returns:
        :func:`benchmark_step`'s keys, plus ``benchmark``, ``store``, ``agents_max``,
        ``lanes_max``, ``model`` (``model.*``) and ``cpu_count``.
    """
    step = StepKind(kind)
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    dev = _device(device)
    masks = paper_masks(params) if step == StepKind.PRETRAIN else None
    derive = pretrain_derive() if step == StepKind.PRETRAIN else finetune_derive(params.finetune)
    # the batch as the training loader hands it over: its batch-only inputs derived
    dataset = SceneDataset(store, on_the_fly=masks, derive=derive)
    batch = first_scenes(dataset, batch_size)
    task: PretrainTask | FinetuneTask
    train: TrainParams
    scene_task: dict[str, Any] = {"train_set": dataset, "val_set": None, "scenes": None}
    if step == StepKind.PRETRAIN:
        train = params.pretrain
        task = PretrainTask(**scene_task, train=train, val_batch=batch_size, params=params)
    else:
        train = params.finetune
        task = FinetuneTask(**scene_task, train=train, val_batch=batch_size, params=params)
    model = task.build_model().to(dev).train()
    opt = torch.optim.AdamW(param_groups(model, train.weight_decay), lr=train.lr)
    result = benchmark_step(
        model, task.loss, batch, opt, steps=steps, warmup=warmup, threads=threads
    )
    return {
        "benchmark": f"{step}-step",
        "store": str(store),
        "agents_max": int(batch.agent_position.shape[1]),
        "lanes_max": int(batch.lane_points.shape[1]),
        "parameters": sum(p.numel() for p in model.parameters()),
        "model": asdict(params.model),
        "cpu_count": os.cpu_count(),
        **result,
    }


def bench_infer(
    store: Path,
    params: Params,
    threads: int = 1,
    steps: int = 20,
    warmup: int = 5,
    device: str = "cpu",
) -> dict[str, Any]:
    """Latency of one-scene inference of the multi-world model of ``params`` (``model.*``,
    ``finetune.*``; the paper's under the preset the CLI applies).

    Returns:
        :func:`benchmark_inference`'s keys, plus ``benchmark``, ``store``, ``agents``,
        ``lanes`` and ``parameters``.
    """
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    dev = _device(device)
    batch = first_scenes(SceneDataset(store), 1)
    model = MultiWorldForecaster.from_params(params.model, params.finetune).to(dev)
    result = benchmark_inference(model, batch, steps=steps, warmup=warmup, threads=threads)
    return {
        "benchmark": "infer",
        "store": str(store),
        "agents": int(batch.agent_position.shape[1]),
        "lanes": int(batch.lane_points.shape[1]),
        "parameters": sum(p.numel() for p in model.parameters()),
        **result,
    }
