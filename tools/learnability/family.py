"""A synthetic scene family whose winning world is a function of the scene.

Every scene is one intersection ahead of the AV, in the ego frame (the AV at the origin,
heading +x). The focal vehicle approaches it along +x and, in its future, either goes
straight or turns left. Its history shows which, by the ``cue``:

- ``deceleration``: it approaches in the straight lane, braking at a rate drawn from
  BRAKING over the last DECEL_SECONDS of its history (negative: speeding up); it turns
  with probability ``sigmoid((braking − BRAKING_MID) / BRAKING_SCALE)``: a hard brake
  means a turn, an even speed straight on, with an ambiguous band in between;
- ``lane``: it approaches in the left-turn lane (y = 2 lane widths) or in the straight
  lane (y = 1 lane width), a fair coin, at an even speed; it turns with probability
  LANE_RELIABILITY from the turn lane and 1 − LANE_RELIABILITY from the straight lane.

The cue is strong but not certain, so the future stays two-modal in every scene (a model
cannot fold the choice into one trajectory and must keep one world per branch) while the
scene says which world wins: a score head that reads the scene reaches a top-1 hit rate
near E[max(p, 1 − p)] (about 0.9), one that does not stays at the share of the more
frequent branch (about 0.5).

The lanes are the same set in every scene (up to where the stop line is): both approach
lanes, a straight and a left connector from each, the exits of all four, and the oncoming
lane. So the map alone never tells the branch: only the focal track's history does.

Agents (rows): 0 the AV, parked at the origin (UNSCORED); 1 the focal vehicle (FOCAL);
2 an oncoming vehicle at constant speed (SCORED; no choice to make). A left turn slows to
TURN_SPEED and follows a quarter circle; going straight keeps the current speed. A turn
ends 18–62 m from where going straight on would have, so the best world k* of a model
whose worlds split is the one that took the focal's branch.

Scenes come out as a :class:`~decamp.data.batch.SceneBatch` directly (no AV2 files, no
store), all observed at every step, and are a pure function of (count, seed, cue).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from enum import StrEnum
from typing import Any

import torch
from torch import Tensor

from decamp.constants import CURRENT_STEP, DT, LANE_TYPE_CODE, OBJECT_TYPE_CODE, TOTAL_STEPS
from decamp.data.batch import SceneBatch

#: Lane width, metres; the straight lane's centre is one width left of the AV, the
#: left-turn lane's two widths, the oncoming lane's three.
LANE_WIDTH = 3.5
STRAIGHT_LANE_Y = LANE_WIDTH
TURN_LANE_Y = 2 * LANE_WIDTH
ONCOMING_LANE_Y = 3 * LANE_WIDTH
#: Range of the stop line's x (m) and of the focal's distance to it at the current step.
STOP_X = (8.0, 14.0)
DISTANCE_TO_STOP = (5.0, 20.0)
#: Range of the focal's speed at the current step, m/s.
SPEED = (8.0, 12.0)
#: Braking over the last DECEL_SECONDS of history, m/s² (negative: speeding up); with the
#: deceleration cue P(turn) = sigmoid((braking − BRAKING_MID) / BRAKING_SCALE), and with
#: the lane cue the speed drifts by at most DRIFT m/s² instead.
BRAKING = (-0.5, 3.0)
BRAKING_MID = 1.25
BRAKING_SCALE = 0.25
DECEL_SECONDS = 2.0
DRIFT = 0.3
#: Lane cue: P(turn) from the left-turn lane (1 − this from the straight lane).
LANE_RELIABILITY = 0.9
#: A left turn brakes at TURN_BRAKING m/s² down to TURN_SPEED m/s, on a quarter circle of
#: radius TURN_RADIUS (m) from the left-turn lane, one lane width more from the straight lane.
TURN_BRAKING = 2.0
TURN_SPEED = 5.0
TURN_RADIUS = 12.0
#: Oncoming vehicle: its x at the current step (m) and its speed (m/s).
ONCOMING_X = (25.0, 60.0)
ONCOMING_SPEED = (6.0, 12.0)
#: Where the approach lanes start, how long the straight connectors and every exit are (m).
APPROACH_START_X = -60.0
STRAIGHT_CONNECTOR = 2 * TURN_RADIUS
EXIT_LENGTH = 60.0
#: Points per lane polyline (``transform.lane_points``'s default).
LANE_POINTS = 20
#: Share of scenes whose focal vehicle approaches in the left-turn lane (lane cue).
TURN_LANE_SHARE = 0.5
#: Agent rows.
AV_ROW, FOCAL_ROW, ONCOMING_ROW = 0, 1, 2
AGENTS = 3
#: av2 track categories of the rows (UNSCORED, FOCAL, SCORED).
CATEGORIES = (1, 3, 2)


class Cue(StrEnum):
    """What in the focal vehicle's history shows its branch."""

    LANE = "lane"
    DECELERATION = "deceleration"


@dataclass(frozen=True)
class ChoiceScenes:
    """One draw of the family.

    Attributes:
        batch: S scenes, N = AGENTS agents, L = 11 lanes of LANE_POINTS points, every step
            valid.
        turns: (S,) bool, the focal vehicle turns left.
        cue: (S,) float32, the visible cue's value: the focal's lateral position at the
            current step (m, ``lane``) or its braking over the last DECEL_SECONDS of history
            (m/s², ``deceleration``).
        p_turn: (S,) float32, the probability of a turn given the cue (what the scene
            tells; ``turns`` is its draw).
    """

    batch: SceneBatch
    turns: Tensor
    cue: Tensor
    p_turn: Tensor


def _uniform(g: torch.Generator, count: int, bounds: tuple[float, float]) -> Tensor:
    lo, hi = bounds
    return lo + (hi - lo) * torch.rand(count, generator=g, dtype=torch.float64)


def _arc_length(speed: Tensor, distance: Tensor) -> Tensor:
    """Distance travelled along the path (trapezoid rule), 0 at the stop line.

    Args:
        speed: (S, T) m/s at every step.
        distance: (S,) distance to the stop line at CURRENT_STEP, m.

    Returns:
        (S, T) arc length s, equal to −distance at CURRENT_STEP.
    """
    step = DT * 0.5 * (speed[:, 1:] + speed[:, :-1])
    travelled = torch.cat([torch.zeros_like(speed[:, :1]), torch.cumsum(step, dim=1)], dim=1)
    return travelled - travelled[:, CURRENT_STEP : CURRENT_STEP + 1] - distance.unsqueeze(1)


def _along_path(
    s: Tensor, stop: Tensor, lane_y: Tensor, radius: Tensor, turns: Tensor
) -> tuple[Tensor, Tensor]:
    """Pose at arc length ``s`` on the straight or the left-turn path of a lane.

    Args:
        s: (S, T) arc length from the stop line.
        stop, lane_y, radius: (S,) stop line x, the lane's y, the turn's radius.
        turns: (S,) bool, the path turns left at the stop line.

    Returns:
        position (S, T, 2) and heading (S, T).
    """
    x0, y0, r = stop.unsqueeze(1), lane_y.unsqueeze(1), radius.unsqueeze(1)
    quarter = 0.5 * math.pi * r
    phi = (s / r).clamp(0.0, 0.5 * math.pi)
    beyond = (s - quarter).clamp(min=0.0)
    turn_x = torch.where(s < 0, x0 + s, x0 + r * torch.sin(phi))
    turn_y = torch.where(s < 0, y0, y0 + r * (1 - torch.cos(phi)) + beyond)
    straight_x, straight_y = x0 + s, y0.expand_as(s)
    t = turns.unsqueeze(1)
    position = torch.stack(
        [torch.where(t, turn_x, straight_x), torch.where(t, turn_y, straight_y)], dim=-1
    )
    heading = torch.where(t, phi, torch.zeros_like(phi))
    return position, heading


def _polyline(start: Tensor, end: Tensor) -> Tensor:
    """(S, 2), (S, 2) → (S, LANE_POINTS, 2) evenly spaced points from start to end."""
    u = torch.linspace(0.0, 1.0, LANE_POINTS, dtype=start.dtype).view(1, -1, 1)
    return start.unsqueeze(1) + u * (end - start).unsqueeze(1)


def _quarter_circle(stop: Tensor, lane_y: float, radius: float) -> Tensor:
    """(S,) stop line x → (S, LANE_POINTS, 2), the left turn from the lane at ``lane_y``."""
    phi = torch.linspace(0.0, 0.5 * math.pi, LANE_POINTS, dtype=stop.dtype).view(1, -1)
    x = stop.unsqueeze(1) + radius * torch.sin(phi)
    y = lane_y + radius * (1 - torch.cos(phi)).expand_as(x)
    return torch.stack([x, y], dim=-1)


def _lanes(stop: Tensor) -> tuple[Tensor, Tensor]:
    """Every scene's lanes: (S, L, LANE_POINTS, 2) points and (S, L) bool intersection."""
    S = stop.shape[0]

    def at(x: Tensor | float, y: float) -> Tensor:
        return torch.stack(
            [torch.as_tensor(x, dtype=stop.dtype).expand(S), stop.new_full((S,), y)], -1
        )

    lanes, inside = [], []
    for lane_y, radius in ((STRAIGHT_LANE_Y, TURN_RADIUS + LANE_WIDTH), (TURN_LANE_Y, TURN_RADIUS)):
        through = stop + STRAIGHT_CONNECTOR
        out_x = stop + radius
        lanes += [
            _polyline(at(APPROACH_START_X, lane_y), at(stop, lane_y)),
            _polyline(at(stop, lane_y), at(through, lane_y)),
            _polyline(at(through, lane_y), at(through + EXIT_LENGTH, lane_y)),
            _quarter_circle(stop, lane_y, radius),
            _polyline(
                torch.stack([out_x, stop.new_full((S,), lane_y + radius)], -1),
                torch.stack([out_x, stop.new_full((S,), lane_y + radius + EXIT_LENGTH)], -1),
            ),
        ]
        inside += [False, True, False, True, False]
    far = stop + STRAIGHT_CONNECTOR + EXIT_LENGTH
    lanes.append(_polyline(at(far, ONCOMING_LANE_Y), at(APPROACH_START_X, ONCOMING_LANE_Y)))
    inside.append(False)
    points = torch.stack(lanes, dim=1)
    return points, torch.tensor(inside).expand(S, len(inside))


def choice_scenes(count: int, seed: int, cue: str = Cue.DECELERATION) -> ChoiceScenes:
    """``count`` scenes of the family, a pure function of (count, seed, cue).

    Args:
        count: S, scenes to draw (>= 1).
        seed: the generator's seed.
        cue: a :class:`Cue` value, what in the focal's history shows its branch.

    Raises:
        ValueError: ``count`` < 1 or an unknown cue.
    """
    if count < 1:
        raise ValueError(f"choice_scenes: count must be >= 1, got {count}")
    which = Cue(cue)
    S, T = count, TOTAL_STEPS
    g = torch.Generator().manual_seed(seed)
    stop = _uniform(g, S, STOP_X)
    distance = _uniform(g, S, DISTANCE_TO_STOP)
    speed_now = _uniform(g, S, SPEED)
    drift = _uniform(g, S, (-DRIFT, DRIFT))
    braking = _uniform(g, S, BRAKING)
    in_turn_lane = torch.rand(S, generator=g, dtype=torch.float64) < TURN_LANE_SHARE
    draw = torch.rand(S, generator=g, dtype=torch.float64)
    onc_x, onc_speed = _uniform(g, S, ONCOMING_X), _uniform(g, S, ONCOMING_SPEED)
    if which == Cue.DECELERATION:
        in_turn_lane = torch.zeros_like(in_turn_lane)
        rate = braking
        p_turn = torch.sigmoid((braking - BRAKING_MID) / BRAKING_SCALE)
        shown = braking
    else:
        rate = drift
        p_turn = torch.where(in_turn_lane, LANE_RELIABILITY, 1.0 - LANE_RELIABILITY)
        p_turn = p_turn.to(torch.float64)
        shown = torch.where(in_turn_lane, TURN_LANE_Y, STRAIGHT_LANE_Y).to(torch.float64)
    turns = draw < p_turn

    t = (torch.arange(T, dtype=torch.float64) - CURRENT_STEP) * DT  # (T,) s from now
    before = (-t).clamp(0.0, DECEL_SECONDS)  # (T,) seconds of the cue window before now
    future = t.clamp(min=0.0)
    speed_h = speed_now.unsqueeze(1) + rate.unsqueeze(1) * before
    slowed = (speed_now.unsqueeze(1) - TURN_BRAKING * future).clamp(min=TURN_SPEED)
    speed_f = torch.where(turns.unsqueeze(1), slowed, speed_now.unsqueeze(1))
    speed = torch.where(t <= 0, speed_h, speed_f)  # (S, T)

    lane_y = torch.where(in_turn_lane, TURN_LANE_Y, STRAIGHT_LANE_Y).to(torch.float64)
    radius = torch.where(in_turn_lane, TURN_RADIUS, TURN_RADIUS + LANE_WIDTH).to(torch.float64)
    focal_xy, focal_psi = _along_path(_arc_length(speed, distance), stop, lane_y, radius, turns)
    focal_v = speed.unsqueeze(-1) * torch.stack([focal_psi.cos(), focal_psi.sin()], dim=-1)

    onc_xy = torch.stack(
        [
            onc_x.unsqueeze(1) - onc_speed.unsqueeze(1) * t,
            torch.full((S, T), ONCOMING_LANE_Y, dtype=torch.float64),
        ],
        dim=-1,
    )
    onc_v = (
        torch.stack([-onc_speed, torch.zeros(S, dtype=torch.float64)], -1)
        .view(S, 1, 2)
        .expand(S, T, 2)
    )
    zeros = torch.zeros(S, T, 2, dtype=torch.float64)
    position = torch.stack([zeros, focal_xy, onc_xy], dim=1).float()  # (S, N, T, 2)
    velocity = torch.stack([zeros, focal_v, onc_v], dim=1).float()
    heading = torch.stack(
        [
            torch.zeros(S, T, dtype=torch.float64),
            focal_psi,
            torch.full((S, T), math.pi, dtype=torch.float64),
        ],
        dim=1,
    ).float()
    points, intersection = _lanes(stop)
    L = points.shape[1]
    vehicle = OBJECT_TYPE_CODE["vehicle"]
    batch = SceneBatch(
        agent_position=position,
        agent_heading=heading,
        agent_velocity=velocity,
        agent_valid=torch.ones(S, AGENTS, T, dtype=torch.bool),
        agent_type=torch.full((S, AGENTS), vehicle, dtype=torch.int64),
        agent_category=torch.tensor(CATEGORIES, dtype=torch.int64).expand(S, AGENTS).clone(),
        agent_present=torch.ones(S, AGENTS, dtype=torch.bool),
        lane_points=points.float(),
        lane_type=torch.full((S, L), LANE_TYPE_CODE["VEHICLE"], dtype=torch.int64),
        lane_width=torch.full((S, L), LANE_WIDTH),
        lane_intersection=intersection.clone(),
        lane_present=torch.ones(S, L, dtype=torch.bool),
        scene_index=torch.arange(S),
        origin=torch.zeros(S, 2, dtype=torch.float64),
        theta=torch.zeros(S, dtype=torch.float64),
    )
    return ChoiceScenes(batch, turns, shown.float(), p_turn.float())


def take(batch: SceneBatch, index: Tensor) -> SceneBatch:
    """The scenes ``index`` (M,) int64 of ``batch``: every per-scene tensor indexed on its
    leading axis, the masks that are None kept so; the loader's packing indices (``rows``,
    flat over the whole batch) are dropped, so the model finds the rows itself."""
    changed: dict[str, Any] = {
        f.name: value[index]
        for f in fields(batch)
        if isinstance(value := getattr(batch, f.name), Tensor)
    }
    return replace(batch, **changed, rows=None)
