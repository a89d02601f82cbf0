"""Host syncs, counted on a CPU: the operators that would make the CPU wait for a GPU.

On a GPU, an operator whose *output shape* or *returned Python value* depends on tensor data
(``nonzero``, a boolean-mask index, ``.item()``/``float(t)``, ``unique``, ...) must copy that
data to the host, so the CPU waits until the GPU has caught up and the GPU's queue runs dry.
Those operators are the same on any device, so a :class:`~torch.utils._python_dispatch.
TorchDispatchMode` sees them on a CPU too: :func:`count_syncs` runs a function and counts them,
each attributed to the innermost frame of the ``decamp`` package that issued it.

Two kinds are left out, since they are no GPU sync: reads of the optimizer's step counters
(``torch.optim`` keeps them on the CPU unless ``capturable``), and reads of tensors that live
on the CPU by design when training runs on a GPU (the loader's packing indices are built
there; this module cannot tell those apart, so it counts per call site and the caller judges).
"""

from __future__ import annotations

import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

#: Operators that read tensor data on the host (a GPU sync), by their overload packet.
SYNC_OPS = frozenset(
    {
        "aten._local_scalar_dense",  # .item(), float(t), int(t), bool(t)
        "aten.is_nonzero",
        "aten.nonzero",
        "aten.argwhere",
        "aten.masked_select",
        "aten.unique_consecutive",
        "aten._unique2",
        "aten.unique_dim",
        "aten.repeat_interleave",  # a tensor of repeats without output_size
        "aten.equal",
        "aten.bincount",
    }
)
#: Operators that sync only when indexed by a boolean mask.
MASK_INDEX_OPS = frozenset({"aten.index", "aten.index_put", "aten.index_put_"})
PACKAGE_DIR = Path(__file__).resolve().parents[1]
OPTIMIZER_DIR = Path(torch.optim.__file__).resolve().parent


def _is_mask_index(args: tuple[Any, ...]) -> bool:
    indices = args[1] if len(args) > 1 else ()
    return any(
        isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8)
        for i in (indices or ())
    )


def _call_site() -> str | None:
    """``file:line`` of the innermost ``decamp`` frame, or None under ``torch.optim``."""
    site = None
    for frame in traceback.extract_stack()[:-3]:
        path = Path(frame.filename).resolve()
        if path.is_relative_to(OPTIMIZER_DIR):
            return None
        if path.is_relative_to(PACKAGE_DIR) and path.parent.name != "bench":
            site = f"{path.relative_to(PACKAGE_DIR.parent)}:{frame.lineno}"
    return site or "<torch>"


class SyncCounter(TorchDispatchMode):
    """Counts host-sync operators by (operator, call site) while active."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[tuple[str, str]] = Counter()

    def __torch_dispatch__(  # type: ignore[override]
        self,
        func: Any,
        types: Any,
        args: tuple[Any, ...] = (),
        kwargs: dict[str, Any] | None = None,
    ) -> Any:
        name = str(func.overloadpacket)
        if name in SYNC_OPS or (name in MASK_INDEX_OPS and _is_mask_index(args)):
            site = _call_site()
            if site is not None:
                self.counts[(name, site)] += 1
        return func(*args, **(kwargs or {}))


def count_syncs(fn: Callable[[], Any]) -> tuple[Any, Counter[tuple[str, str]]]:
    """Run ``fn()`` and count the host syncs it would issue on a GPU.

    Returns:
        ``fn``'s result and a Counter of (operator, ``decamp`` call site) → calls.
    """
    with SyncCounter() as counter:
        result = fn()
    return result, counter.counts


def training_step_syncs(task: Any, train: Any, steps: int = 2) -> Counter[tuple[str, str]]:
    """The host syncs of ``steps`` training steps of a stage's task, as :func:`fit` takes
    them between two reads of the losses: the loss under global-batch means, backward,
    gradient clipping, AdamW and the schedule, the device-side accumulation of the terms.

    Args:
        task: a :class:`~decamp.train.loop.TrainTask` (e.g. ``pretrain_task(...)``).
        train: its train params (``grad_clip``, ``lr``, ``weight_decay``).
        steps: steps counted (the loader's first batches).

    Returns:
        Counter of (operator, call site) → calls over the ``steps`` steps.
    """
    from torch import nn

    from decamp.distributed import global_batch_means
    from decamp.train.loop import LOSS_KEY, _Window, seed_everything
    from decamp.train.schedule import make_scheduler, param_groups

    device = torch.device("cpu")
    seed_everything(train.seed)
    model = task.build_model()
    optimizer = torch.optim.AdamW(param_groups(model, train.weight_decay, lr=train.lr))
    scheduler = make_scheduler(optimizer, steps, 0, train.min_lr_ratio)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    loader = iter(task.train_loader(0, 0, 1))
    batches = [next(loader) for _ in range(steps)]
    window: list[_Window] = []

    def run() -> None:
        for batch in batches:
            moved = task.move(batch, device)
            with global_batch_means():
                terms = task.loss(model, moved)
            if not window:
                window.append(_Window(sorted(terms), device))
            optimizer.zero_grad(set_to_none=True)
            terms[LOSS_KEY].backward()
            norm = nn.utils.clip_grad_norm_(params, train.grad_clip)
            optimizer.step()
            scheduler.step()
            window[0].add(terms, task.batch_size(moved), norm)

    return count_syncs(run)[1]
