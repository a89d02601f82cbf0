"""Learning-rate schedule (linear warm-up then cosine decay) and AdamW parameter groups.

The schedule is a pure function of the optimizer step, so a resumed run picks it up from the
step count alone; :func:`make_scheduler` wraps it in a ``LambdaLR`` whose state is saved in
the checkpoint as well.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

#: Parameters with at least this many dimensions (weight matrices, conv kernels, embeddings)
#: get weight decay; biases, norm scales and other vectors do not.
DECAY_MIN_DIM = 2


def lr_at(
    step: int, total_steps: int, warmup_steps: int, base_lr: float, min_lr_ratio: float
) -> float:
    """Learning rate of optimizer step ``step`` (0-based).

    Linear warm-up ``base_lr * (step + 1) / warmup_steps`` for the first ``warmup_steps``
    steps (so step 0 already moves, and step ``warmup_steps - 1`` reaches ``base_lr``), then
    a half cosine from ``base_lr`` at step ``warmup_steps`` down to ``base_lr * min_lr_ratio``
    at step ``total_steps`` (the value after the last step); later steps stay at the floor.

    Args:
        step: optimizer step, >= 0.
        total_steps: steps of the whole run (every epoch), >= 1.
        warmup_steps: warm-up steps, in [0, total_steps].
        base_lr: peak learning rate, > 0.
        min_lr_ratio: floor as a fraction of ``base_lr``, in [0, 1].

    Returns:
        The learning rate.

    Raises:
        ValueError: an argument out of its range.
    """
    if step < 0:
        raise ValueError(f"lr_at: step must be >= 0, got {step}")
    if total_steps < 1:
        raise ValueError(f"lr_at: total_steps must be >= 1, got {total_steps}")
    if not 0 <= warmup_steps <= total_steps:
        raise ValueError(f"lr_at: warmup_steps must be in [0, {total_steps}], got {warmup_steps}")
    if not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"lr_at: min_lr_ratio must be in [0, 1], got {min_lr_ratio}")
    if step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    decay_steps = max(total_steps - warmup_steps, 1)
    progress = min((step - warmup_steps) / decay_steps, 1.0)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    return base_lr * (min_lr_ratio + (1.0 - min_lr_ratio) * cosine)


def warmup_steps_for(warmup_epochs: float, steps_per_epoch: int, total_steps: int) -> int:
    """Warm-up length in steps: ``warmup_epochs`` epochs, rounded, at most the whole run."""
    return min(round(warmup_epochs * steps_per_epoch), total_steps)


def make_scheduler(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int, min_lr_ratio: float
) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` giving every group ``lr_at(step, ...)`` scaled by its initial lr.

    Call ``scheduler.step()`` once after every ``optimizer.step()``: the lr in force at step
    ``s`` is then ``lr_at(s, total_steps, warmup_steps, group_lr, min_lr_ratio)``.
    """
    lr_at(0, total_steps, warmup_steps, 1.0, min_lr_ratio)  # validate once, up front

    def factor(step: int) -> float:
        return lr_at(step, total_steps, warmup_steps, 1.0, min_lr_ratio)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def param_groups(
    model: nn.Module,
    weight_decay: float,
    lr: float | None = None,
    lr_scale: Callable[[str], float] | None = None,
) -> list[dict[str, Any]]:
    """AdamW groups: weight decay on trainable params with ``dim() >= 2``, none on the rest.

    Args:
        model: the (unwrapped) model.
        weight_decay: decay of the decayed groups.
        lr: base learning rate; with ``lr_scale`` every group gets ``lr * scale`` as its
            ``lr`` (the schedule then scales each group's own lr).
        lr_scale: parameter name → lr multiplier (e.g. a lower encoder lr in fine-tuning);
            None = one lr for everything.

    Returns:
        One group per (decay, scale) in first-seen order, ``decay`` before ``no_decay``, each
        with a ``name`` key for logging (``decay`` / ``no_decay``, suffixed ``@scale`` when a
        scale is not 1). Parameters with ``requires_grad=False`` are skipped.
    """
    buckets: dict[tuple[bool, float], list[nn.Parameter]] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        scale = 1.0 if lr_scale is None else float(lr_scale(name))
        buckets.setdefault((p.dim() >= DECAY_MIN_DIM, scale), []).append(p)
    groups: list[dict[str, Any]] = []
    for (decay, scale), params in sorted(buckets.items(), key=lambda kv: not kv[0][0]):
        name = ("decay" if decay else "no_decay") + ("" if scale == 1.0 else f"@{scale:g}")
        group: dict[str, Any] = {
            "name": name,
            "params": params,
            "weight_decay": weight_decay if decay else 0.0,
        }
        if lr is not None:
            group["lr"] = lr * scale
        groups.append(group)
    return groups
