"""Bucketed batch shapes for a compiled training step (``train.compile``).

``torch.compile`` specialises a graph to its input shapes, and a CUDA graph
(``mode="reduce-overhead"``) replays one recording per shape. A batch's shapes are its agent
count N and lane count L (the scene count B is fixed in training: full batches only) and,
when the embedders pack their tokens, the packed row counts, which vary from batch to batch
independently of N and L. :func:`bucketed` pads N and L up to :func:`bucket_size` (at most
:data:`BUCKETS_PER_OCTAVE` sizes per doubling, so at most 1 / BUCKETS_PER_OCTAVE of padding)
and drops the packing rows (the embedders then run on every token) and the loader's derived
inputs (the compiled step computes them itself), so a batch's shapes are
(B, bucket(N), bucket(L)) and an epoch compiles one graph per distinct pair.

Padding changes no loss: padded agents and lanes are absent (``*_present`` False, every
step invalid, unmasked), which every attention, mean and loss leaves out, and an embedder
maps a token with no valid step to zeros.
"""

from __future__ import annotations

from dataclasses import fields, replace

import torch.nn.functional as F
from torch import Tensor

from decamp.data.batch import SceneBatch

#: Bucket sizes per doubling of a count: 4 gives ..., 16, 20, 24, 28, 32, 40, 48, ...
BUCKETS_PER_OCTAVE = 4
#: The smallest bucket.
MIN_BUCKET = BUCKETS_PER_OCTAVE
#: Batch fields with an agent axis (dim 1) and with a lane axis (dim 1).
AGENT_FIELDS = (
    "agent_position",
    "agent_heading",
    "agent_velocity",
    "agent_valid",
    "agent_type",
    "agent_category",
    "agent_present",
    "history_mask",
    "future_mask",
)
LANE_FIELDS = (
    "lane_points",
    "lane_type",
    "lane_width",
    "lane_intersection",
    "lane_present",
    "lane_mask",
)


def bucket_size(count: int) -> int:
    """The smallest bucket >= ``count``: a multiple of 2^(⌊log2 count⌋ − 2), so 4 buckets
    per doubling (20 → 20, 25 → 28, 71 → 80, 1000 → 1024) and at most 25 % padding."""
    if count <= MIN_BUCKET:
        return MIN_BUCKET
    step = 1 << max(count.bit_length() - 1 - (BUCKETS_PER_OCTAVE.bit_length() - 1), 0)
    return -(-count // step) * step


def _pad_axis1(x: Tensor, size: int) -> Tensor:
    """Zero- (False-) pad dim 1 of ``x`` up to ``size``."""
    extra = size - x.shape[1]
    if extra == 0:
        return x
    return F.pad(x, (0, 0) * (x.dim() - 2) + (0, extra))


def bucketed(batch: SceneBatch) -> SceneBatch:
    """``batch`` with its agent and lane axes padded to :func:`bucket_size`, no packing rows
    and no derived inputs (see the module docstring); the padding is absent everywhere.

    Args:
        batch: any batch (B, N agents, L lanes), on any device.

    Returns:
        The same scenes as a (B, bucket(N), bucket(L)) batch.
    """
    N, L = batch.agent_position.shape[1], batch.lane_points.shape[1]
    sizes = {
        **dict.fromkeys(AGENT_FIELDS, bucket_size(N)),
        **dict.fromkeys(LANE_FIELDS, bucket_size(L)),
    }
    # the packing rows and the loader's derived inputs are of the unpadded shapes
    changed: dict[str, object] = {"rows": None, "derived": None}
    for f in fields(batch):
        value = getattr(batch, f.name)
        if f.name in sizes and isinstance(value, Tensor):
            changed[f.name] = _pad_axis1(value, sizes[f.name])
    return replace(batch, **changed)  # type: ignore[arg-type]
