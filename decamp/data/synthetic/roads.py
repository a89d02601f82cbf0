"""The road network: a town intersection and its lane graph (local frame).

Three or four arms (straight or curved, one or two lanes per direction, sometimes a bike or a
bus lane) are cut into lane segments with boundaries, paint, neighbours and successors;
connector lanes (cubic Bézier curves) join them for the straight, left and right turns; each
arm may have a pedestrian crossing; drivable areas cover the arms and the intersection box.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from decamp.constants import LaneMarkType
from decamp.data.synthetic.arrays import FloatArray, IntArray
from decamp.data.synthetic.constants import (
    AREA_EVERY,
    ARM_ANGLE_JITTER,
    ARM_LENGTH_RANGE_M,
    ARM_STEP_M,
    ARM_STRAIGHT_RANGE_M,
    BEZIER_ARM_SHARE,
    BIKE_LANE,
    BIKE_LANE_WIDTH_M,
    BOUNDARY_EVERY,
    BUS_LANE,
    CENTERLINE_EVERY,
    CONNECTOR_POINTS,
    CROSSWALK_U_RANGE_M,
    CROSSWALK_WIDTH_M,
    FOUR_WAY_ARMS,
    INTERSECTION_MARGIN_RANGE_M,
    INTERSECTION_RADIUS_FACTOR,
    LANE_WIDTH_RANGE_M,
    MAX_ARM_CURVATURE,
    MEDIAN_RANGE_M,
    P_BIKE_LANE,
    P_BUS_LANE,
    P_CROSSWALK,
    P_CURVED_ARM,
    P_FOUR_ARMS,
    P_MEDIAN,
    P_TWO_LANES,
    SEGMENT_LENGTH_RANGE_M,
    SHOULDER_M,
    SIDEWALK_OFFSET_RANGE_M,
    STRAIGHT_TURN_LIMIT,
    VEHICLE_LANE,
)


@dataclass(frozen=True)
class Arm:
    """One road arm, from the intersection outwards (local frame).

    Lanes sit at lateral offsets along the left normal: outgoing lanes (travelling outwards) at
    negative offsets, incoming lanes at positive ones; slot 0 is the innermost vehicle lane,
    slot ``n_lanes`` the bike lane.
    """

    ref: FloatArray  # (U, 2) reference line (road centre), ARM_STEP_M apart
    heading: FloatArray  # (U,)
    normal: FloatArray  # (U, 2) left normal
    n_lanes: int
    has_bike: bool
    bus_outer: bool
    median: float
    lane_width: float
    breaks: IntArray  # (n_seg + 1,) segment ends, indices into ref
    crosswalk_u: int  # index into ref, -1 for none
    sidewalk: float  # |lateral offset| of the sidewalks

    @property
    def angle(self) -> float:
        return float(self.heading[0])

    def slot_offset(self, slot: int) -> float:
        """|lateral offset| of a lane slot's centerline."""
        inner = self.median / 2.0 + slot * self.lane_width
        width = self.lane_width if slot < self.n_lanes else BIKE_LANE_WIDTH_M
        return inner + width / 2.0

    @property
    def paved_half_width(self) -> float:
        bike = BIKE_LANE_WIDTH_M if self.has_bike else 0.0
        return self.median / 2.0 + self.n_lanes * self.lane_width + bike + SHOULDER_M

    def mouth(self, offset: float) -> FloatArray:
        """(2,) the point at a lateral offset where the arm meets the intersection."""
        return self.ref[0] + offset * self.normal[0]

    def line(self, offset: float) -> FloatArray:
        """(U, 2) the line at a lateral offset, outwards."""
        return self.ref + offset * self.normal


@dataclass
class Lanes:
    """Lane segments (columnar; polylines ragged, local frame)."""

    centerline: list[FloatArray]
    left: list[FloatArray]
    right: list[FloatArray]
    lane_type: list[int]
    is_intersection: list[bool]
    left_mark: list[str]
    right_mark: list[str]
    left_neighbor: list[int]  # lane index, -1 for none
    right_neighbor: list[int]
    successors: list[list[int]]

    def add(
        self,
        lines: tuple[FloatArray, FloatArray, FloatArray],
        lane_type: int,
        intersection: bool,
        marks: tuple[str, str],
    ) -> int:
        """Append a lane of (centerline, left, right) polylines; return its index."""
        self.centerline.append(lines[0])
        self.left.append(lines[1])
        self.right.append(lines[2])
        self.lane_type.append(lane_type)
        self.is_intersection.append(intersection)
        self.left_mark.append(marks[0])
        self.right_mark.append(marks[1])
        self.left_neighbor.append(-1)
        self.right_neighbor.append(-1)
        self.successors.append([])
        return len(self.centerline) - 1


@dataclass(frozen=True)
class Connector:
    """An intersection lane: arm ``arm_in`` slot ``slot_in`` → arm ``arm_out`` ``slot_out``."""

    arm_in: int
    slot_in: int
    arm_out: int
    slot_out: int
    points: FloatArray  # (CONNECTOR_POINTS, 2)
    length: float
    bike: bool


@dataclass(frozen=True)
class Road:
    arms: list[Arm]
    lanes: Lanes
    connectors: list[Connector]
    crossings: FloatArray  # (C, 2, 2, 2): crossing, edge, end, xy
    areas: list[FloatArray]  # polygons (n, 2)


def sample_road(rng: np.random.Generator) -> Road:
    """Sample an intersection and its lane graph (local frame, centred at the origin)."""
    n_arms = FOUR_WAY_ARMS if rng.random() < P_FOUR_ARMS else FOUR_WAY_ARMS - 1
    slots = np.sort(rng.permutation(FOUR_WAY_ARMS)[:n_arms])
    angles = rng.uniform(-np.pi, np.pi) + slots * (2.0 * np.pi / FOUR_WAY_ARMS)
    angles = angles + rng.uniform(-ARM_ANGLE_JITTER, ARM_ANGLE_JITTER, size=n_arms)
    n_lanes = np.where(rng.random(n_arms) < P_TWO_LANES, 2, 1)
    has_bike = rng.random(n_arms) < P_BIKE_LANE
    bus_outer = (n_lanes > 1) & (rng.random(n_arms) < P_BUS_LANE)
    median = np.where(rng.random(n_arms) < P_MEDIAN, rng.uniform(*MEDIAN_RANGE_M, n_arms), 0.0)
    lane_width = float(rng.uniform(*LANE_WIDTH_RANGE_M))
    half = median / 2.0 + n_lanes * lane_width + has_bike * BIKE_LANE_WIDTH_M + SHOULDER_M
    radius = INTERSECTION_RADIUS_FACTOR * half.max() + rng.uniform(*INTERSECTION_MARGIN_RANGE_M)
    length = rng.uniform(*ARM_LENGTH_RANGE_M, n_arms)
    straight = rng.uniform(*ARM_STRAIGHT_RANGE_M, n_arms)
    curved = rng.random(n_arms) < P_CURVED_ARM
    curvature = curved * rng.uniform(-MAX_ARM_CURVATURE, MAX_ARM_CURVATURE, n_arms)
    seg_len = rng.uniform(*SEGMENT_LENGTH_RANGE_M, n_arms)
    crosswalk = rng.random(n_arms) < P_CROSSWALK
    crosswalk_u = np.round(rng.uniform(*CROSSWALK_U_RANGE_M, n_arms) / ARM_STEP_M)
    sidewalk = half + rng.uniform(*SIDEWALK_OFFSET_RANGE_M, n_arms)
    # Reference lines of all arms on one grid (n_arms, U_max), each cut to its length below.
    U = (length / ARM_STEP_M).astype(np.int64) + 1
    u = np.arange(int(U.max())) * ARM_STEP_M
    theta = angles[:, None] + curvature[:, None] * np.maximum(u[None, :] - straight[:, None], 0.0)
    mid = 0.5 * (theta[:, :-1] + theta[:, 1:])
    step = np.zeros((n_arms, len(u), 2))
    step[:, 1:, 0], step[:, 1:, 1] = ARM_STEP_M * np.cos(mid), ARM_STEP_M * np.sin(mid)
    start = radius * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    ref = start[:, None, :] + np.cumsum(step, axis=1)
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    n_seg = np.maximum(np.round((U - 1) * ARM_STEP_M / seg_len), 1).astype(np.int64)
    arms = []
    for a in range(n_arms):  # ≤ 4 arms
        end = int(U[a])
        arms.append(
            Arm(
                ref=ref[a, :end],
                heading=theta[a, :end],
                normal=normal[a, :end],
                n_lanes=int(n_lanes[a]),
                has_bike=bool(has_bike[a]),
                bus_outer=bool(bus_outer[a]),
                median=float(median[a]),
                lane_width=lane_width,
                breaks=np.round(np.linspace(0, end - 1, n_seg[a] + 1)).astype(np.int64),
                crosswalk_u=int(crosswalk_u[a]) if crosswalk[a] else -1,
                sidewalk=float(sidewalk[a]),
            )
        )
    lanes = Lanes([], [], [], [], [], [], [], [], [], [])
    ends = [_arm_lanes(lanes, arm) for arm in arms]
    connectors = _connectors(lanes, arms, ends)
    return Road(arms, lanes, connectors, _crossings(arms), _drivable_areas(arms))


#: (direction, slot) → (first, last) lane index of that lane along its travel direction.
_ArmEnds = dict[tuple[int, int], tuple[int, int]]
_OUT, _IN = 1, -1


def _arm_lanes(lanes: Lanes, arm: Arm) -> _ArmEnds:
    """Add an arm's lane segments (every slot, both directions) to ``lanes``.

    Lanes are added stretch by stretch (segment ``seg`` of every slot), outgoing slots first:
    lane ``base + seg * 2K + k`` is slot ``k % K`` of direction ``k // K`` on stretch ``seg``.
    The few slots and stretches are handled as Python lists; polylines as arrays.
    """
    slots = list(range(arm.n_lanes)) + ([arm.n_lanes] if arm.has_bike else [])
    K = len(slots)
    direction = [_OUT] * K + [_IN] * K
    slot = slots + slots
    width = [arm.lane_width if k < arm.n_lanes else BIKE_LANE_WIDTH_M for k in slot]
    offset = [-d * arm.slot_offset(k) for d, k in zip(direction, slot, strict=True)]
    rows = np.array(
        [
            offset,
            [o + d * w / 2.0 for o, d, w in zip(offset, direction, width, strict=True)],
            [o - d * w / 2.0 for o, d, w in zip(offset, direction, width, strict=True)],
        ]
    )
    lines = arm.ref[None, None] + rows[..., None, None] * arm.normal[None, None]  # (3, 2K, U, 2)
    lane_type = [
        BIKE_LANE if k == arm.n_lanes else (BUS_LANE if arm.bus_outer and k == 1 else VEHICLE_LANE)
        for k in slot
    ]
    marks = [_lane_marks(k, arm) for k in slot]
    n_seg = len(arm.breaks) - 1
    base = len(lanes.centerline)
    breaks = arm.breaks.tolist()
    for seg in range(n_seg):  # ≤ 5 stretches
        lo, hi = breaks[seg], breaks[seg + 1]
        for i, (every, polylines) in enumerate(
            zip(_POLYLINE_EVERY, (lanes.centerline, lanes.left, lanes.right), strict=True)
        ):
            cut = lines[i][:, _every(lo, hi, every)]
            cut[K:] = cut[K:, ::-1].copy()  # incoming lanes run inwards
            polylines.extend(cut)
    n = 2 * K * n_seg
    lanes.lane_type.extend(lane_type * n_seg)
    lanes.is_intersection.extend([False] * n)
    lanes.left_mark.extend([m[0] for m in marks] * n_seg)
    lanes.right_mark.extend([m[1] for m in marks] * n_seg)
    # Same-direction neighbours: slot k + 1 is on the right of slot k.
    right = [base + j + 1 if j % K < K - 1 else -1 for j in range(2 * K)]
    left = [base + j - 1 if j % K > 0 else -1 for j in range(2 * K)]
    for seg in range(n_seg):
        lanes.right_neighbor.extend(r + seg * 2 * K if r >= 0 else -1 for r in right)
        lanes.left_neighbor.extend(v + seg * 2 * K if v >= 0 else -1 for v in left)
    # Successors along the travel direction.
    successors: list[list[int]] = [[] for _ in range(n)]
    ends: _ArmEnds = {}
    for k in range(2 * K):
        chain = [base + seg * 2 * K + k for seg in range(n_seg)]
        if direction[k] == _IN:
            chain.reverse()
        for a, b in itertools.pairwise(chain):
            successors[a - base].append(b)
        ends[direction[k], slot[k]] = (chain[0], chain[-1])
    lanes.successors.extend(successors)
    return ends


_POLYLINE_EVERY = (CENTERLINE_EVERY, BOUNDARY_EVERY, BOUNDARY_EVERY)


def _every(lo: int, hi: int, every: int) -> list[int]:
    """Indices lo, lo+every, ..., hi (hi always included)."""
    return [*range(lo, hi, every), hi]


def _lane_marks(slot: int, arm: Arm) -> tuple[str, str]:
    """(left, right) paint of an arm lane slot."""
    if slot == arm.n_lanes:  # bike lane
        return LaneMarkType.SOLID_WHITE.value, LaneMarkType.NONE.value
    if slot > 0:
        left = LaneMarkType.DASHED_WHITE
    elif arm.median == 0.0:
        left = LaneMarkType.DOUBLE_SOLID_YELLOW
    else:
        left = LaneMarkType.SOLID_YELLOW
    right = LaneMarkType.SOLID_WHITE if slot == arm.n_lanes - 1 else LaneMarkType.DASHED_WHITE
    return left.value, right.value


def _connectors(lanes: Lanes, arms: list[Arm], ends: list[_ArmEnds]) -> list[Connector]:
    """Add the intersection lanes (straight, left, right; bike straight) and link them."""
    pairs: list[tuple[int, int, int, int, bool]] = []
    for a, arm_a in enumerate(arms):  # ≤ 4 × 3 arm pairs
        for b, arm_b in enumerate(arms):
            if a == b:
                continue
            turn = math.remainder(arm_b.angle - arm_a.angle - math.pi, math.tau)
            na, nb = arm_a.n_lanes, arm_b.n_lanes
            if abs(turn) < STRAIGHT_TURN_LIMIT:
                pairs += [(a, i, b, min(i, nb - 1), False) for i in range(na)]
                if arm_a.has_bike and arm_b.has_bike:
                    pairs.append((a, na, b, nb, True))
            elif turn > 0:
                pairs.append((a, 0, b, 0, False))
            else:
                pairs.append((a, na - 1, b, nb - 1, False))
    p0 = np.array([arms[a].mouth(arms[a].slot_offset(i)) for a, i, *_ in pairs])
    p3 = np.array([arms[b].mouth(-arms[b].slot_offset(j)) for _, _, b, j, _ in pairs])
    h0 = np.array([arms[a].angle + np.pi for a, *_ in pairs])
    h3 = np.array([arms[b].angle for _, _, b, _, _ in pairs])
    width = np.array([BIKE_LANE_WIDTH_M if bike else arms[a].lane_width for a, *_, bike in pairs])
    center, normal = _bezier(p0, h0, p3, h3)
    half = (width / 2.0)[:, None, None]
    left, right = center + half * normal, center - half * normal
    length = np.linalg.norm(np.diff(center, axis=1), axis=2).sum(axis=1).tolist()
    none = (LaneMarkType.NONE.value, LaneMarkType.NONE.value)
    out = []
    for k, (a, i, b, j, bike) in enumerate(pairs):  # ≤ ~20 connectors
        index = lanes.add(
            (center[k], left[k], right[k]), BIKE_LANE if bike else VEHICLE_LANE, True, none
        )
        lanes.successors[ends[a][_IN, i][1]].append(index)
        lanes.successors[index].append(ends[b][_OUT, j][0])
        out.append(Connector(a, i, b, j, center[k], length[k], bike))
    return out


def _bezier(
    p0: FloatArray, h0: FloatArray, p3: FloatArray, h3: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Cubic Bézier curves between poses, sampled.

    Args:
        p0, p3: (C, 2) start and end points; h0, h3: (C,) start and end headings.

    Returns:
        (C, CONNECTOR_POINTS, 2) points and (C, CONNECTOR_POINTS, 2) unit left normals.
    """
    arm = np.linalg.norm(p3 - p0, axis=1, keepdims=True) * BEZIER_ARM_SHARE
    p1 = p0 + arm * np.column_stack([np.cos(h0), np.sin(h0)])
    p2 = p3 - arm * np.column_stack([np.cos(h3), np.sin(h3)])
    t = np.linspace(0.0, 1.0, CONNECTOR_POINTS)[None, :, None]
    u = 1.0 - t
    c0, c1, c2, c3 = (p[:, None] for p in (p0, p1, p2, p3))
    pts = u**3 * c0 + 3 * u**2 * t * c1 + 3 * u * t**2 * c2 + t**3 * c3
    deriv = u**2 * (c1 - c0) + 2 * u * t * (c2 - c1) + t**2 * (c3 - c2)
    deriv = deriv / np.linalg.norm(deriv, axis=-1, keepdims=True)
    return pts, np.stack([-deriv[..., 1], deriv[..., 0]], axis=-1)


def _crossings(arms: list[Arm]) -> FloatArray:
    """(C, 2, 2, 2) pedestrian crossings: two edges across the road of each marked arm."""
    edges = []
    for arm in arms:  # ≤ 4
        if arm.crosswalk_u < 0:
            continue
        u = np.array([arm.crosswalk_u, arm.crosswalk_u + round(CROSSWALK_WIDTH_M / ARM_STEP_M)])
        across = arm.paved_half_width * arm.normal[u]
        edges.append(np.stack([arm.ref[u] - across, arm.ref[u] + across], axis=1))
    return np.array(edges).reshape(-1, 2, 2, 2)


def _drivable_areas(arms: list[Arm]) -> list[FloatArray]:
    """Polygons: one along each arm, and the intersection box joining the arms' mouths."""
    areas = []
    box = []
    for arm in sorted(arms, key=lambda arm: arm.angle % (2 * np.pi)):  # ≤ 4, CCW order
        keep = _every(0, len(arm.ref) - 1, AREA_EVERY)
        left = arm.line(arm.paved_half_width)[keep]
        right = arm.line(-arm.paved_half_width)[keep]
        areas.append(np.vstack([right, left[::-1]]))
        box += [right[0], left[0]]
    return [*areas, np.array(box)]
