"""Training-step and inference benchmarks of the models, on random padded batches.

``python -m decamp.model.bench`` measures the paper-sized models (D=128, 8 heads, depths
4/2/4/2, dropout 0.1) on one thread: pre-training step, fine-tuning step (forward +
backward + AdamW) and single-scene inference latency, and prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from typing import Any

import torch
from torch import Tensor, nn

from decamp.constants import (
    CURRENT_STEP,
    DT,
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_TYPES,
    OBJECT_TYPES,
    TOTAL_STEPS,
    TRACK_CATEGORY_CODE,
)
from decamp.data.batch import SceneBatch
from decamp.model.forecast import MultiWorldForecaster, forecast_loss
from decamp.model.pretrain import DecampPretrain, pretrain_losses
from decamp.params import ModelParams
from decamp.train.schedule import param_groups

#: The paper's model size (section IV) — what the issue's targets are stated for.
PAPER_MODEL = ModelParams(
    dim=128,
    heads=8,
    encoder_depth=4,
    regressor_depth=2,
    spatial_decoder_depth=4,
    motion_decoder_depth=2,
    dropout=0.1,
    mlp_ratio=4.0,
    linear_init="xavier",
    anchor_scale=1.0,
)
#: Paper mask ratios (r1, r2, r3) and optimiser settings.
PAPER_MASK_RATIOS = (0.3, 0.7, 0.5)
PAPER_LR = 3e-3
PAPER_WEIGHT_DECAY = 1e-2
PAPER_ALPHA = 2.0
PAPER_MODES = 6
HUBER_DELTA = 1.0
#: Benchmark scene sizes (padded): agents, lanes, points per lane, scenes per batch.
BENCH_AGENTS = 40
BENCH_LANES = 70
BENCH_LANE_POINTS = 20
BENCH_BATCH = 32
#: Random-scene geometry: speeds up to this (m/s), lanes this long (m), spread (m).
MAX_SPEED = 15.0
LANE_LENGTH = 30.0
SCENE_SPREAD = 60.0
#: Largest turn rate of a random track (rad/s) and curvature of a random lane (rad/m).
MAX_TURN_RATE = 0.1
MAX_LANE_CURVATURE = 0.02
#: Random lane widths (m) and share of lanes in an intersection.
LANE_WIDTH_RANGE = (3.0, 4.5)
INTERSECTION_SHARE = 0.2
#: Share of agents observed over only part of the 110 steps.
PARTIAL_TRACK_SHARE = 0.3
KIB = 1024
MIB = KIB * KIB


def random_scene_batch(
    batch_size: int,
    agents: int,
    lanes: int,
    lane_points: int,
    seed: int = 0,
    mask_ratios: tuple[float, float, float] | None = PAPER_MASK_RATIOS,
) -> SceneBatch:
    """A random, fully populated padded batch with smooth tracks (for benchmarks).

    Every agent moves at a constant random velocity with a small turn rate; a share
    PARTIAL_TRACK_SHARE of them is observed over a random sub-window only. Masks (when
    ``mask_ratios`` = (history, future, lane) is given) are Bernoulli over valid steps.

    Returns:
        A :class:`SceneBatch` of shapes (batch_size, agents, TOTAL_STEPS, ...) and
        (batch_size, lanes, lane_points, ...).
    """
    g = torch.Generator().manual_seed(seed)
    B, N, L, P, T = batch_size, agents, lanes, lane_points, TOTAL_STEPS

    def uniform(*shape: int, lo: float = 0.0, hi: float = 1.0) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    t = torch.arange(T, dtype=torch.float32) * DT
    start = uniform(B, N, 2, lo=-SCENE_SPREAD, hi=SCENE_SPREAD)
    speed = uniform(B, N, 1, hi=MAX_SPEED)
    psi0 = uniform(B, N, 1, lo=-math.pi, hi=math.pi)
    turn = uniform(B, N, 1, lo=-MAX_TURN_RATE, hi=MAX_TURN_RATE)
    psi = psi0 + turn * t  # (B, N, T)
    velocity = speed.unsqueeze(-1) * torch.stack([torch.cos(psi), torch.sin(psi)], dim=-1)
    position = start.unsqueeze(2) + torch.cumsum(velocity * DT, dim=2)
    first = torch.randint(0, HISTORY_STEPS, (B, N, 1), generator=g)
    last = torch.randint(HISTORY_STEPS, T, (B, N, 1), generator=g)
    partial_track = uniform(B, N, 1) < PARTIAL_TRACK_SHARE
    steps = torch.arange(T)
    valid = ~partial_track | ((steps >= first) & (steps <= last))
    valid = valid.clone()
    valid[:, :, CURRENT_STEP] = True  # every agent observed at the current step
    w = valid.unsqueeze(-1).to(torch.float32)

    s = torch.linspace(0.0, LANE_LENGTH, P)
    lane_start = uniform(B, L, 1, 2, lo=-SCENE_SPREAD, hi=SCENE_SPREAD)
    curvature = uniform(B, L, 1, lo=-MAX_LANE_CURVATURE, hi=MAX_LANE_CURVATURE)
    lane_psi = uniform(B, L, 1, lo=-math.pi, hi=math.pi) + curvature * s
    lane_points_xy = lane_start + torch.cumsum(
        torch.stack([torch.cos(lane_psi), torch.sin(lane_psi)], dim=-1) * (LANE_LENGTH / (P - 1)),
        dim=2,
    )
    masks: dict[str, Tensor | None] = {"history_mask": None, "future_mask": None, "lane_mask": None}
    if mask_ratios is not None:
        r_h, r_f, r_l = mask_ratios
        masks["history_mask"] = (uniform(B, N, HISTORY_STEPS) < r_h) & valid[:, :, :HISTORY_STEPS]
        masks["future_mask"] = (uniform(B, N, FUTURE_STEPS) < r_f) & valid[:, :, HISTORY_STEPS:]
        masks["lane_mask"] = uniform(B, L, P) < r_l
    return SceneBatch(
        agent_position=position * w,
        agent_heading=torch.atan2(torch.sin(psi), torch.cos(psi)) * valid,
        agent_velocity=velocity * w,
        agent_valid=valid,
        agent_type=torch.randint(0, len(OBJECT_TYPES), (B, N), generator=g),
        agent_category=torch.randint(0, len(TRACK_CATEGORY_CODE), (B, N), generator=g),
        agent_present=torch.ones(B, N, dtype=torch.bool),
        lane_points=lane_points_xy,
        lane_type=torch.randint(0, len(LANE_TYPES), (B, L), generator=g),
        lane_width=uniform(B, L, lo=LANE_WIDTH_RANGE[0], hi=LANE_WIDTH_RANGE[1]),
        lane_intersection=uniform(B, L) < INTERSECTION_SHARE,
        lane_present=torch.ones(B, L, dtype=torch.bool),
        scene_index=torch.arange(B),
        origin=torch.zeros(B, 2, dtype=torch.float64),
        theta=torch.zeros(B, dtype=torch.float64),
        **masks,
    )


LossFn = Callable[[dict[str, Tensor], SceneBatch], "dict[str, Tensor] | Tensor"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_memory_mb(device: torch.device) -> float:
    """Peak GPU memory allocated on cuda, else the process's peak RSS (MiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / MIB
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return rss_kib / KIB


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
        loss_fn: ``(model(batch), batch) -> {"loss": ...}`` (or the loss tensor).
        batch: moved to the model's device first (not timed).
        optimizer: over ``model``'s parameters.
        steps: timed steps after ``warmup`` untimed ones.
        threads: ``torch.set_num_threads`` during the run (restored after); None = as is.

    Returns:
        ``samples_per_s`` (batch size / median step time), ``step_s`` (median),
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
        result = loss_fn(model(batch), batch)
        loss = result["loss"] if isinstance(result, dict) else result
        loss.backward()
        optimizer.step()

    try:
        times = _timed(step, steps, warmup, device)
    finally:
        torch.set_num_threads(previous)
    median = statistics.median(times)
    return {
        "samples_per_s": batch.batch_size / median,
        "step_s": median,
        "step_s_all": times,
        "peak_memory_mb": _peak_memory_mb(device),
        "threads": torch.get_num_threads() if threads is None else threads,
        "batch_size": batch.batch_size,
        "device": str(device),
        "parameters": sum(p.numel() for p in model.parameters()),
    }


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


def run_paper_benchmark(
    threads: int = 1,
    steps: int = 5,
    warmup: int = 2,
    params: ModelParams = PAPER_MODEL,
    device: str = "cpu",
) -> dict[str, Any]:
    """Pre-training and fine-tuning steps on BENCH_BATCH scenes of BENCH_AGENTS agents and
    BENCH_LANES lanes, and the inference latency of one such scene, at ``params`` size."""
    torch.manual_seed(0)
    results: dict[str, Any] = {"model": asdict(params)}
    batch = random_scene_batch(BENCH_BATCH, BENCH_AGENTS, BENCH_LANES, BENCH_LANE_POINTS)
    pretrain = DecampPretrain(params, BENCH_LANE_POINTS).to(device)
    opt = torch.optim.AdamW(param_groups(pretrain, PAPER_WEIGHT_DECAY), lr=PAPER_LR)
    loss = partial(pretrain_losses, alpha=PAPER_ALPHA, alignment=True, spatial=True, motion=True)
    results["pretrain"] = benchmark_step(pretrain, loss, batch, opt, steps, warmup, threads)
    del pretrain, opt
    forecaster = MultiWorldForecaster(params, PAPER_MODES).to(device)
    opt = torch.optim.AdamW(param_groups(forecaster, PAPER_WEIGHT_DECAY), lr=PAPER_LR)
    loss = partial(forecast_loss, huber_delta=HUBER_DELTA)
    results["finetune"] = benchmark_step(forecaster, loss, batch, opt, steps, warmup, threads)
    one = random_scene_batch(1, BENCH_AGENTS, BENCH_LANES, BENCH_LANE_POINTS, mask_ratios=None)
    results["inference"] = benchmark_inference(forecaster, one, 10 * steps, warmup, threads)
    return results


def main(argv: list[str] | None = None) -> None:
    """CLI: ``python -m decamp.model.bench [--threads 1] [--steps 5] [--warmup 2]``."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    out = run_paper_benchmark(args.threads, args.steps, args.warmup, device=args.device)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
