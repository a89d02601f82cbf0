"""The model tests' tiny model and small random SceneBatch factories (padding rows, empty
views), shared by every model test module."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import torch
from torch import Tensor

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
from decamp.params import ModelParams

#: The model tests' model: two encoder blocks of width 32, seconds to train on a batch.
TINY_MODEL = ModelParams(
    dim=32,
    heads=4,
    encoder_depth=2,
    regressor_depth=1,
    spatial_decoder_depth=1,
    motion_decoder_depth=1,
    dropout=0.1,
    mlp_ratio=2.0,
)
#: Points per lane of the test batches (the lane heads' width).
LANE_POINTS = 8
#: Worlds (K) of the test forecasters.
MODES = 3
#: Every pre-training term on (the paper's objective).
ALL_ON: dict[str, bool] = {"alignment": True, "spatial": True, "motion": True}

SPEED = 8.0  # m/s, the largest random speed
SPREAD = 30.0  # m, the half-size of the random scene
LANE_LENGTH = 20.0  # m
LANE_WIDTH = 3.5  # m
TURN_RATE = 0.1  # rad/s, the largest random turn rate
LANE_CURVATURE = 0.05  # rad/m, the largest random lane curvature
INTERSECTION_SHARE = 0.3
MASK_RATIOS = (0.3, 0.7, 0.5)  # history, future, lane: the paper's
#: Row layout of the agents of every scene (see :func:`make_batch`).
SINGLE_STEP_AGENT = 1  # observed at one history step only: both masked views empty
NO_CURRENT_AGENT = 2  # not observed at CURRENT_STEP (anchor falls back)
NO_FUTURE_AGENT = 3  # observed in history only: empty future views
UNMASKED_LANE = 0  # a lane with no masked point: empty masked view
SINGLE_STEP = CURRENT_STEP - 10  # the one observed step of SINGLE_STEP_AGENT
UNOBSERVED_BEFORE_CURRENT = 4  # NO_CURRENT_AGENT misses CURRENT_STEP-4 .. CURRENT_STEP
#: Earliest history step that defines some agent's anchor (see :func:`make_batch`).
EARLIEST_ANCHOR_STEP = SINGLE_STEP


def make_batch(
    batch_size: int = 2,
    agents: int = 6,
    lanes: int = 5,
    lane_points: int = 8,
    seed: int = 0,
    masked: bool = True,
    absent_agents: int = 1,
    absent_lanes: int = 1,
) -> SceneBatch:
    """A random padded batch with every awkward case in it.

    Per scene (rows that exist for ``agents``): agent 0 is fully observed; agent
    SINGLE_STEP_AGENT is observed at SINGLE_STEP only (so its masked views are empty);
    agent NO_CURRENT_AGENT misses steps CURRENT_STEP-4..CURRENT_STEP; agent
    NO_FUTURE_AGENT has no future; the others are fully observed. Scene b > 0 has
    ``absent_agents`` / ``absent_lanes`` padding rows at the end (zero content, not
    present); lane UNMASKED_LANE has an empty masked view.
    """
    g = torch.Generator().manual_seed(seed)
    B, N, L, P, T = batch_size, agents, lanes, lane_points, TOTAL_STEPS
    t = torch.arange(T, dtype=torch.float32) * DT

    def uni(*shape: int, lo: float = 0.0, hi: float = 1.0) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    turn = uni(B, N, 1, lo=-TURN_RATE, hi=TURN_RATE)
    psi = uni(B, N, 1, lo=-math.pi, hi=math.pi) + turn * t
    velocity = uni(B, N, 1, 1, hi=SPEED) * torch.stack([psi.cos(), psi.sin()], dim=-1)
    position = uni(B, N, 1, 2, lo=-SPREAD, hi=SPREAD) + torch.cumsum(velocity * DT, dim=2)
    valid = torch.ones(B, N, T, dtype=torch.bool)
    if N > SINGLE_STEP_AGENT:
        valid[:, SINGLE_STEP_AGENT] = False
        valid[:, SINGLE_STEP_AGENT, SINGLE_STEP] = True
    if N > NO_CURRENT_AGENT:
        valid[:, NO_CURRENT_AGENT, CURRENT_STEP - UNOBSERVED_BEFORE_CURRENT : HISTORY_STEPS] = False
    if N > NO_FUTURE_AGENT:
        valid[:, NO_FUTURE_AGENT, HISTORY_STEPS:] = False
    present = torch.ones(B, N, dtype=torch.bool)
    lane_present = torch.ones(B, L, dtype=torch.bool)
    if B > 1:
        present[1:, N - absent_agents :] = False
        lane_present[1:, L - absent_lanes :] = False
    valid &= present.unsqueeze(-1)
    w = valid.unsqueeze(-1).float()

    s = torch.linspace(0.0, LANE_LENGTH, P)
    bend = uni(B, L, 1, lo=-LANE_CURVATURE, hi=LANE_CURVATURE)
    lane_psi = uni(B, L, 1, lo=-math.pi, hi=math.pi) + bend * s
    step = LANE_LENGTH / (P - 1)
    points = uni(B, L, 1, 2, lo=-SPREAD, hi=SPREAD) + torch.cumsum(
        torch.stack([lane_psi.cos(), lane_psi.sin()], dim=-1) * step, dim=2
    )
    points = points * lane_present.view(B, L, 1, 1)

    masks: dict[str, Tensor | None] = {"history_mask": None, "future_mask": None, "lane_mask": None}
    if masked:
        r_h, r_f, r_l = MASK_RATIOS
        h = (uni(B, N, HISTORY_STEPS) < r_h) & valid[:, :, :HISTORY_STEPS]
        if N > SINGLE_STEP_AGENT:
            h[:, SINGLE_STEP_AGENT] = False  # a single observation is never hidden
        h[:, 0, 0] = valid[:, 0, 0]  # at least one masked history step in every scene
        f = (uni(B, N, FUTURE_STEPS) < r_f) & valid[:, :, HISTORY_STEPS:]
        f[:, 0, 0] = valid[:, 0, HISTORY_STEPS]
        lm = (uni(B, L, P) < r_l) & lane_present.unsqueeze(-1)
        lm[:, UNMASKED_LANE] = False
        lm[:, -1, 0] = lane_present[:, -1]
        masks = {"history_mask": h, "future_mask": f, "lane_mask": lm}
    return SceneBatch(
        agent_position=position * w,
        agent_heading=torch.atan2(psi.sin(), psi.cos()) * valid,
        agent_velocity=velocity.expand(B, N, T, 2) * w,
        agent_valid=valid,
        agent_type=torch.randint(0, len(OBJECT_TYPES), (B, N), generator=g) * present,
        agent_category=torch.randint(0, len(TRACK_CATEGORY_CODE), (B, N), generator=g) * present,
        agent_present=present,
        lane_points=points,
        lane_type=torch.randint(0, len(LANE_TYPES), (B, L), generator=g) * lane_present,
        lane_width=torch.full((B, L), LANE_WIDTH) * lane_present,
        lane_intersection=(uni(B, L) < INTERSECTION_SHARE) & lane_present,
        lane_present=lane_present,
        scene_index=torch.arange(B),
        origin=torch.zeros(B, 2, dtype=torch.float64),
        theta=torch.zeros(B, dtype=torch.float64),
        **masks,
    )


_AGENT_FIELDS = ("history_mask", "future_mask")
_LANE_FIELDS = ("lane_mask",)


def pad_batch(batch: SceneBatch, extra_agents: int, extra_lanes: int) -> SceneBatch:
    """``batch`` with ``extra_agents`` / ``extra_lanes`` zero padding rows appended."""
    changes: dict[str, Tensor] = {}
    for f in fields(batch):
        value = getattr(batch, f.name)
        if not isinstance(value, Tensor):
            continue
        if f.name.startswith("agent_") or f.name in _AGENT_FIELDS:
            extra = extra_agents
        elif f.name.startswith("lane_") or f.name in _LANE_FIELDS:
            extra = extra_lanes
        else:
            continue
        pad = torch.zeros((value.shape[0], extra, *value.shape[2:]), dtype=value.dtype)
        changes[f.name] = torch.cat([value, pad], dim=1)
    return replace(batch, **changes)


def gt_batch(final_valid: list[bool]) -> SceneBatch:
    """One unmasked scene whose agents are all present and observed over the whole future,
    except at the final step, which agent i is observed at iff ``final_valid[i]``."""
    batch = make_batch(batch_size=1, agents=len(final_valid), masked=False)
    valid = batch.agent_valid.clone()
    valid[0, :, HISTORY_STEPS:] = True
    valid[0, :, -1] = torch.tensor(final_valid)
    present = torch.ones(1, len(final_valid), dtype=torch.bool)
    return replace(batch, agent_valid=valid, agent_present=present)
