"""The collated batch every model consumes: padded scenes with key-padding masks.

Shapes: B scenes, N = the batch's max agents, L = its max lanes, T = TOTAL_STEPS,
P = lane points per lane. Padding rows are zero and marked absent by ``agent_present`` /
``lane_present`` (True = a real token). Masks follow "True = masked" (hidden from the
visible view); they are ``None`` outside pre-training.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from enum import StrEnum
from typing import Any

import torch
from torch import Tensor

from decamp.constants import FOCAL_CATEGORY, SCORED_CATEGORIES


class TokenRows(StrEnum):
    """Keys of :attr:`SceneBatch.rows`: which tokens of a view have at least one valid step.

    Each value is an int64 index into the flattened token axis (``b * N + n`` for agents,
    ``b * L + l`` for lanes), ascending. The loader computes them on the CPU so the model's
    embedders pack their tokens without a ``nonzero`` (a host sync on a GPU).
    """

    #: fine-tuning and inference: history tokens and lane tokens
    HISTORY = "history"
    LANE = "lane"
    #: pre-training: the visible and the masked view of each token kind
    VISIBLE_HISTORY = "visible_history"
    VISIBLE_FUTURE = "visible_future"
    VISIBLE_LANE = "visible_lane"
    MASKED_HISTORY = "masked_history"
    MASKED_FUTURE = "masked_future"
    MASKED_LANE = "masked_lane"


@dataclass
class SceneBatch:
    """A batch of ego-frame scenes.

    Attributes:
        agent_position: (B, N, T, 2) float32, ego frame; zero where not valid.
        agent_heading: (B, N, T) float32, radians in (−π, π].
        agent_velocity: (B, N, T, 2) float32, ego frame.
        agent_valid: (B, N, T) bool, the track is observed at the step.
        agent_type: (B, N) int64, index into ``constants.OBJECT_TYPES``.
        agent_category: (B, N) int64, av2 ``TrackCategory`` value.
        agent_present: (B, N) bool, False for padding rows.
        lane_points: (B, L, P, 2) float32, resampled centerline, ego frame.
        lane_type: (B, L) int64, index into ``constants.LANE_TYPES``.
        lane_width: (B, L) float32, metres.
        lane_intersection: (B, L) bool.
        lane_present: (B, L) bool, False for padding rows.
        scene_index: (B,) int64, row of the scene in its store.
        origin: (B, 2) float64, AV city position at the current step.
        theta: (B,) float64, AV city heading at the current step.
        history_mask: (B, N, HISTORY_STEPS) bool or None; True = masked.
        future_mask: (B, N, FUTURE_STEPS) bool or None; True = masked.
        lane_mask: (B, L, P) bool or None; True = masked.
        rows: :class:`TokenRows` -> (R,) int64 packing indices, or None (the model then
            finds the rows itself).
        derived: the model's inputs that are functions of the batch alone (features,
            anchors, validity, attention biases, loss weights), computed by the loader's
            workers (:mod:`decamp.model.inputs`), or None (the model then computes them).
    """

    agent_position: Tensor
    agent_heading: Tensor
    agent_velocity: Tensor
    agent_valid: Tensor
    agent_type: Tensor
    agent_category: Tensor
    agent_present: Tensor
    lane_points: Tensor
    lane_type: Tensor
    lane_width: Tensor
    lane_intersection: Tensor
    lane_present: Tensor
    scene_index: Tensor
    origin: Tensor
    theta: Tensor
    history_mask: Tensor | None = None
    future_mask: Tensor | None = None
    lane_mask: Tensor | None = None
    rows: Mapping[str, Tensor] | None = None
    derived: Mapping[str, Tensor] | None = None

    @property
    def batch_size(self) -> int:
        return int(self.agent_position.shape[0])

    def focal(self) -> tuple[Tensor, Tensor]:
        """The focal track of every scene: its row (B,) int64 (0 where there is none) and
        whether the scene has one (B,) bool. AV2 has exactly one FOCAL track per scene."""
        is_focal = self.focal_mask()
        return is_focal.to(torch.int64).argmax(dim=1), is_focal.any(dim=1)

    def focal_mask(self) -> Tensor:
        """(B, N) bool: the focal track's row of every scene that has one."""
        return self.agent_present & (self.agent_category == FOCAL_CATEGORY)

    def scored(self) -> Tensor:
        """(B, N) bool: present agents of AV2's scored categories (SCORED ∪ FOCAL)."""
        codes = torch.tensor(
            SCORED_CATEGORIES, dtype=self.agent_category.dtype, device=self.agent_category.device
        )
        return self.agent_present & torch.isin(self.agent_category, codes)

    def packing(self, key: TokenRows) -> Tensor | None:
        """The loader's packing indices of ``key``, or None when the batch has none."""
        return None if self.rows is None else self.rows.get(key)

    def _map(self, fn: Callable[[Tensor], Tensor]) -> SceneBatch:
        """A copy with ``fn`` applied to every tensor (those in ``rows`` and ``derived``
        included)."""
        changed: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                changed[f.name] = fn(value)
            elif isinstance(value, Mapping):
                changed[f.name] = {k: fn(v) for k, v in value.items()}
        return replace(self, **changed)  # type: ignore[arg-type]

    def to(self, device: torch.device | str, non_blocking: bool = False) -> SceneBatch:
        """Move every tensor (float64 origin/theta and the packing indices included) to
        ``device``; ``non_blocking`` overlaps the copy with compute when the batch is pinned."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> SceneBatch:
        """Pinned copy, for DataLoader(pin_memory=True)."""
        return self._map(lambda t: t.pin_memory())

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled as one buffer when every tensor is on the CPU: the tensors (``rows``
        included) copied into one uint8 tensor and rebuilt as views of it.

        A loader worker hands its batches to the training process by pickling them, and
        torch passes every tensor storage through its own shared-memory segment (and, by
        default, file descriptor): ~0.5 ms per storage, ~26 storages per batch. Measured on a
        32-batch window of the bench store: 0.35 s to pickle and 0.45 s to unpickle as
        separate tensors, 0.08 s and 0.04 s as one buffer.
        """
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        tensors = [(name, None, v) for name, v in values.items() if isinstance(v, Tensor)]
        for name in MAPPING_FIELDS:
            tensors += [(name, key, v) for key, v in (values[name] or {}).items()]
        if any(t.device.type != "cpu" for _, _, t in tensors):
            return (_batch_of_fields, (values,))
        layout = []
        offset = 0
        for name, key, t in tensors:
            nbytes = t.numel() * t.element_size()
            layout.append((name, key, t.dtype, tuple(t.shape), offset, nbytes))
            offset += -(-nbytes // _PACK_ALIGN) * _PACK_ALIGN
        buffer = torch.empty(offset, dtype=torch.uint8)
        for (_, _, t), (_, _, dtype, shape, start, nbytes) in zip(tensors, layout, strict=True):
            buffer[start : start + nbytes].view(dtype).view(shape).copy_(t)
        others = {
            k: v for k, v in values.items() if k not in MAPPING_FIELDS and not isinstance(v, Tensor)
        }
        present = tuple(name for name in MAPPING_FIELDS if values[name] is not None)
        return (_batch_of_buffer, (buffer, layout, others, present))


#: Byte alignment of each tensor in a pickled batch's buffer (the largest item size, float64).
_PACK_ALIGN = 8
#: The fields of :class:`SceneBatch` that map names to tensors (or are None).
MAPPING_FIELDS = ("rows", "derived")


def _batch_of_fields(values: dict[str, Any]) -> SceneBatch:
    """Unpickle a batch pickled field by field (tensors not on the CPU)."""
    return SceneBatch(**values)


def _batch_of_buffer(
    buffer: Tensor,
    layout: list[tuple[str, str | None, torch.dtype, tuple[int, ...], int, int]],
    others: dict[str, Any],
    present: tuple[str, ...],
) -> SceneBatch:
    """Unpickle a batch pickled as one buffer (:meth:`SceneBatch.__reduce__`): each tensor a
    view of ``buffer``; ``present`` names the mapping fields that are not None."""
    values = dict(others)
    mappings: dict[str, dict[str, Tensor]] = {name: {} for name in present}
    for name, key, dtype, shape, start, nbytes in layout:
        view = buffer[start : start + nbytes].view(dtype).view(shape)
        if key is None:
            values[name] = view
        else:
            mappings[name][key] = view
    for name in MAPPING_FIELDS:
        values[name] = mappings.get(name)
    return SceneBatch(**values)
