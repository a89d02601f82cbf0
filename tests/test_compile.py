"""``train.compile``: the compiled training step (``torch.compile`` of the stage's loss
function on bucketed shapes) computes the eager step's losses, step after step, and compiles
one set of graphs per bucketed shape pair, never more.

The compiler here is ``aot_eager`` (dynamo's capture and AOTAutograd's joint forward +
backward graph, run by eager kernels): what decides the graphs, their count and their
semantics, in seconds. Inductor's own kernels take minutes to compile on a CPU
(docs/gpu.md measures them); the training stage uses inductor.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import fx

from decamp.data.batch import SceneBatch
from decamp.model.shapes import bucket_size
from decamp.params import Params, from_dict
from decamp.train import tasks
from decamp.train.loop import seed_everything
from decamp.train.schedule import param_groups
from decamp.train.tasks import FinetuneTask, PretrainTask, StagePaths
from tests.conftest import tiny_params

#: Training steps compared (several epochs of the synthetic store, several shape pairs).
STEPS = 20
#: The issue's bar: the compiled step's losses against eager's, every step.
LOSS_TOL = 1e-4
BATCH = 4
LR = 3e-3

pytestmark = pytest.mark.usefixtures("one_thread")


@dataclass
class CountingBackend:
    """A ``torch.compile`` backend that counts the graphs it is given (one per captured
    region and shape), then compiles them with ``aot_eager``."""

    graphs: int = 0

    def __call__(self, gm: fx.GraphModule, example_inputs: list[Any]) -> Callable[..., Any]:
        from torch._dynamo.backends.debugging import aot_eager

        self.graphs += 1
        return aot_eager(gm, example_inputs)  # type: ignore[no-any-return]


@pytest.fixture
def backend(monkeypatch: pytest.MonkeyPatch) -> Iterator[CountingBackend]:
    counting = CountingBackend()
    monkeypatch.setattr(tasks, "COMPILE_BACKEND", counting)
    torch._dynamo.reset()
    yield counting
    torch._dynamo.reset()


def _params(compile_on: bool) -> Params:
    stage = {"batch_size": BATCH, "lr": LR, "compile": compile_on}
    over = {"model": {"dropout": 0.0}, "pretrain": stage, "finetune": stage}
    return from_dict(tiny_params(over))


def _task(kind: str, stores: dict[str, Path], compile_on: bool) -> PretrainTask | FinetuneTask:
    paths = StagePaths(
        scenes=stores["train"],
        val_scenes=None,
        checkpoints=Path("unused"),
        live=Path("unused"),
        model=Path("unused"),
        masks=stores["masks"],
    )
    params = _params(compile_on)
    if kind == "pretrain":
        return tasks.pretrain_task(params, paths)
    return tasks.finetune_task(params, replace(paths, masks=None), pretrained=None)


def _batches(task: PretrainTask | FinetuneTask) -> list[SceneBatch]:
    out: list[SceneBatch] = []
    epoch = 0
    while len(out) < STEPS:
        out.extend(task.train_loader(epoch, 0, 1))
        epoch += 1
    return out[:STEPS]


def _train(task: PretrainTask | FinetuneTask, batches: list[SceneBatch]) -> list[float]:
    seed_everything(0)
    model = task.build_model().train()
    optimizer = torch.optim.AdamW(param_groups(model, 0.01), lr=LR)
    losses = []
    for batch in batches:
        optimizer.zero_grad(set_to_none=True)
        loss = task.loss(model, batch)["loss"]
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return losses


def _pair(batch: SceneBatch) -> tuple[int, int]:
    return bucket_size(batch.agent_position.shape[1]), bucket_size(batch.lane_points.shape[1])


def _compiled_graphs(
    kind: str, stores: dict[str, Path], batches: list[SceneBatch], backend: CountingBackend
) -> tuple[list[float], int]:
    """The losses of a fresh compiled run over ``batches`` and the graphs it compiled."""
    torch._dynamo.reset()
    before = backend.graphs
    losses = _train(_task(kind, stores, compile_on=True), batches)
    return losses, backend.graphs - before


@pytest.mark.parametrize("kind", ["pretrain", "finetune"])
def test_compiled_steps_match_eager_and_compile_once_per_shape_pair(
    kind: str, synthetic_stores: dict[str, Path], backend: CountingBackend
) -> None:
    """20 steps (over 4 epochs of the store): the losses agree to 1e-4 at every step, and
    the run compiles exactly the graphs of one step per bucketed (agents, lanes) pair."""
    eager_task = _task(kind, synthetic_stores, compile_on=False)
    batches = _batches(eager_task)
    eager = _train(eager_task, batches)
    assert backend.graphs == 0  # compile off: eager
    compiled, graphs = _compiled_graphs(kind, synthetic_stores, batches, backend)
    for step, (a, b) in enumerate(zip(eager, compiled, strict=True)):
        assert abs(a - b) <= LOSS_TOL * max(1.0, abs(a)), (step, a, b)
    first_of_each = list({_pair(b): b for b in reversed(batches)}.values())
    assert len(first_of_each) >= 2  # the store's batches exercise recompiles
    _, once = _compiled_graphs(kind, synthetic_stores, first_of_each, backend)
    assert once >= len(first_of_each)
    assert graphs == once  # no recompile for a shape pair seen before


def test_validation_and_eval_mode_stay_eager(
    synthetic_stores: dict[str, Path], backend: CountingBackend
) -> None:
    task = _task("finetune", synthetic_stores, compile_on=True)
    model = task.build_model().eval()
    batch = next(iter(task.train_loader(0, 0, 1)))
    with torch.no_grad():
        task.loss(model, batch)
    assert backend.graphs == 0
