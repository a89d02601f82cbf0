"""The collated batch every model consumes: padded scenes with key-padding masks.

Shapes: B scenes, N = the batch's max agents, L = its max lanes, T = TOTAL_STEPS,
P = lane points per lane. Padding rows are zero and marked absent by ``agent_present`` /
``lane_present`` (True = a real token). Masks follow "True = masked" (hidden from the
visible view); they are ``None`` outside pre-training.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from decamp.constants import FOCAL_CATEGORY, SCORED_CATEGORIES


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

    def to(self, device: torch.device | str, non_blocking: bool = False) -> SceneBatch:
        """Move every tensor (float64 origin/theta included) to ``device``."""
        moved = {
            f.name: (v.to(device, non_blocking=non_blocking) if isinstance(v, Tensor) else v)
            for f in fields(self)
            for v in [getattr(self, f.name)]
        }
        return replace(self, **moved)

    def pin_memory(self) -> SceneBatch:
        """Pinned copy, for DataLoader(pin_memory=True)."""
        pinned = {
            f.name: (v.pin_memory() if isinstance(v, Tensor) else v)
            for f in fields(self)
            for v in [getattr(self, f.name)]
        }
        return replace(self, **pinned)
