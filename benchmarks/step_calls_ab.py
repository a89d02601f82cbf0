"""The training step's operator calls and GFLOP before and after the operator-count rewrite,
side by side in one process: the frozen model of ``adb1424`` (``tests/reference_model``,
with its own losses) against ``decamp.model``, at the paper's size (the paper preset of
``params.yaml``), on the same batch, the same seeded weights and a foreach AdamW (CUDA's
default optimizer) over the same parameter groups.

The batch is the real AV2 sample scene of ``tests/data/av2-sample`` (its ego-centric
transform), ``--batch-size`` copies of it, masked at the preset's ratios for pre-training.
Calls are counted with :func:`decamp.bench.model.count_step_calls` (a ``TorchDispatchMode``:
every operator that reaches a backend, views included) on a step after the optimizer made
its state, in float32 and again under bf16 autocast (the paper preset's precision); GFLOP
with torch's ``FlopCounterMode``. The step times (median of ``--repeats``,
the two models alternating) are CPU times at ``--threads`` and say nothing of a GPU.

    python benchmarks/step_calls_ab.py --out metrics/bench/step_calls.json

Prints one JSON line per stage and writes them, with the commit and CPU, to ``--out``;
``make results`` renders docs/gpu.md's table from that file (tools/results/bench.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from decamp.bench.model import (  # noqa: E402
    OpCounter,
    count_step_calls,
    first_scenes,
    paper_masks,
    step_flops,
)
from decamp.data.batch import SceneBatch  # noqa: E402
from decamp.data.dataset import SceneDataset  # noqa: E402
from decamp.data.transform import transform_with_params  # noqa: E402
from decamp.model.forecast import MultiWorldForecaster  # noqa: E402
from decamp.model.pretrain import DecampPretrain  # noqa: E402
from decamp.params import Params  # noqa: E402
from decamp.presets import preset_params  # noqa: E402
from decamp.train.schedule import param_groups  # noqa: E402
from decamp.train.tasks import (  # noqa: E402
    finetune_derive,
    finetune_loss,
    pretrain_derive,
    pretrain_objective,
)
from tests.reference_model import forecast as ref_forecast  # noqa: E402
from tests.reference_model import pretrain as ref_pretrain  # noqa: E402
from tools.provenance import write_record  # noqa: E402

SAMPLE_SPLIT = REPO / "tests" / "data" / "av2-sample" / "train"
PARAMS_FILE = REPO / "params.yaml"
COMMAND = "python benchmarks/step_calls_ab.py --out metrics/bench/step_calls.json"
LossFn = Callable[[nn.Module, SceneBatch], Mapping[str, Tensor]]


def _ref_pretrain_loss(p: Params) -> LossFn:
    q = p.pretrain

    def loss(model: nn.Module, batch: SceneBatch) -> Mapping[str, Tensor]:
        out = model(batch, alignment=q.alignment, spatial=q.spatial, motion=q.motion)
        return ref_pretrain.pretrain_losses(
            out, batch, q.alpha, q.alignment, q.spatial, q.motion, target_norm=q.target_norm
        )

    return loss


def _ref_finetune_loss(p: Params) -> LossFn:
    f = p.finetune

    def loss(model: nn.Module, batch: SceneBatch) -> Mapping[str, Tensor]:
        return ref_forecast.forecast_loss(
            model(batch),
            batch,
            f.huber_delta,
            winner=f.winner,
            winner_agents=f.winner_agents,
            regress_agents=f.regress_agents,
            relax=f.relaxed_wta,
            score_target=f.score_target,
        )

    return loss


def _models(stage: str, p: Params, lane_points: int) -> dict[str, tuple[nn.Module, LossFn]]:
    """``before`` (adb1424) and ``after`` (this commit), each built from the same seed."""
    f = p.finetune
    torch.manual_seed(0)
    if stage == "pretrain":
        before: nn.Module = ref_pretrain.DecampPretrain(p.model, lane_points)
        torch.manual_seed(0)
        after: nn.Module = DecampPretrain(p.model, lane_points)
        return {
            "before": (before, _ref_pretrain_loss(p)),
            "after": (after, lambda m, b: pretrain_objective(m, b, p.pretrain)),
        }
    before = ref_forecast.MultiWorldForecaster.from_params(p.model, f)
    torch.manual_seed(0)
    after = MultiWorldForecaster.from_params(p.model, f)
    return {
        "before": (before, _ref_finetune_loss(p)),
        "after": (after, lambda m, b: finetune_loss(m, b, f)),
    }


def measure(stage: str, p: Params, store: Path, batch_size: int, repeats: int) -> dict[str, Any]:
    """Calls by phase, GFLOP and the median CPU step time of both models of one stage."""
    masks = paper_masks(p) if stage == "pretrain" else None
    derive = pretrain_derive() if stage == "pretrain" else finetune_derive(p.finetune)
    # the batch as the training loader hands it over: its batch-only inputs derived by the
    # loader's worker (decamp.model.inputs); the frozen model reads none of them
    dataset = SceneDataset(store, on_the_fly=masks, derive=derive)
    derived = first_scenes(dataset, batch_size)
    plain = replace(derived, derived=None)
    counter = OpCounter()
    with counter:
        derive(plain)
    loader_calls = counter.total
    train = p.pretrain if stage == "pretrain" else p.finetune
    runs: dict[str, Any] = {}
    steps: dict[str, Callable[[], None]] = {}
    for name, (model, loss_fn) in _models(stage, p, dataset.lane_points).items():
        model.train()
        batch = plain if name == "before" else derived
        opt = torch.optim.AdamW(param_groups(model, train.weight_decay), lr=train.lr, foreach=True)

        def step(
            model: nn.Module = model,
            loss_fn: LossFn = loss_fn,
            opt: Any = opt,
            batch: SceneBatch = batch,
        ) -> None:
            opt.zero_grad(set_to_none=True)
            loss_fn(model, batch)["loss"].backward()
            opt.step()

        count_step_calls(model, loss_fn, batch, opt)  # the optimizer's state made
        calls = count_step_calls(model, loss_fn, batch, opt)
        bf16 = count_step_calls(model, _autocast(loss_fn), batch, opt)
        runs[name] = {
            "calls": calls.as_dict(),
            "model_calls": calls.model,
            "model_calls_bf16": bf16.model,
            "gflop": step_flops(step) / 1e9,
            "batch_tensors": _batch_tensors(batch),
            "step_s": [],
        }
        steps[name] = step
    for _ in range(repeats):  # alternate, so that drift in the machine hits both
        for name, run_step in steps.items():
            start = time.perf_counter()
            run_step()
            runs[name]["step_s"].append(time.perf_counter() - start)
    for run in runs.values():
        run["step_s_median"] = statistics.median(run["step_s"])
    before, after = runs["before"], runs["after"]
    return {
        "stage": stage,
        "batch_size": batch_size,
        "agents": int(batch.agent_position.shape[1]),
        "lanes": int(batch.lane_points.shape[1]),
        "threads": torch.get_num_threads(),
        "before": before,
        "after": after,
        "model_calls_ratio": before["model_calls"] / after["model_calls"],
        "model_calls_ratio_bf16": before["model_calls_bf16"] / after["model_calls_bf16"],
        "loader_calls": loader_calls,
        "gflop_change": after["gflop"] / before["gflop"] - 1.0,
    }


def _autocast(loss_fn: LossFn) -> LossFn:
    """``loss_fn`` under bf16 autocast (the paper preset's ``precision: bf16``), on the CPU's
    autocast: each Linear then casts its weight and bias every step."""

    def loss(model: nn.Module, batch: SceneBatch) -> Mapping[str, Tensor]:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return loss_fn(model, batch)

    return loss


def _batch_tensors(batch: SceneBatch) -> int:
    """Tensors of a batch (each its own host-to-device copy under ``SceneBatch.to``)."""
    count = sum(isinstance(getattr(batch, f.name), Tensor) for f in fields(batch))
    return count + sum(len(m or {}) for m in (batch.rows, batch.derived))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="the JSON for make results")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    p = preset_params("paper", PARAMS_FILE)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "store"
        transform_with_params(SAMPLE_SPLIT, store, p.transform, split="train", strict=True)
        for stage in ("pretrain", "finetune"):
            row = measure(stage, p, store, args.batch_size, args.repeats)
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out is not None:
        write_record(args.out, COMMAND, REPO, rows=rows)


if __name__ == "__main__":
    main()
