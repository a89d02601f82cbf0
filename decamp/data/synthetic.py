"""Synthetic AV2 scenarios: a pure function of (seed, split, index), in AV2's own files.

Each scenario is a town intersection laid at a random city offset and rotation: three or four
arms (straight or curved, one or two lanes per direction, sometimes a bike or a bus lane) cut
into lane segments with boundaries, paint, neighbours, successors and predecessors; connector
lanes for the straight, left and right turns (Bézier curves); pedestrian crossings; drivable
areas. Agents live on it:

- vehicles, buses, motorcyclists and cyclists follow *routes* (incoming lane → connector →
  outgoing lane) under a car-following model (IDM) against the nearest agent ahead in their
  corridor, with curvature speed limits, a two-phase traffic light, smooth changes of desired
  speed and lane changes (into the route's lane before the intersection, or out of it after);
  the connector chosen at the intersection makes futures multi-modal;
- pedestrians walk the sidewalks and cross at the crossings (some stand still);
- parked vehicles and static objects (static, background, construction, riderless bicycle,
  unknown) stand beside the road.

Tracks are categorised as in AV2: the AV (track ``AV``, category UNSCORED as in the real
data) is observed at every step; the FOCAL track and the SCORED tracks are fully observed,
dynamic, moving and near the AV at the current step; other fully observed tracks are
UNSCORED; partially observed ones are TRACK_FRAGMENTs. The test split keeps only the observed
steps (``timestep < HISTORY_STEPS``; ``num_timestamps = HISTORY_STEPS``).

Speed: the simulation is vectorised over agents, the one Python loop in the hot path is over
(coarse, ``SIM_DT``) time steps; the 10 Hz tracks are the exact constant-acceleration
interpolation of it. The map JSON needs one dict per point and per element: those are built by
comprehensions over already-transformed coordinate lists.
"""

from __future__ import annotations

import io
import itertools
import json
import math
import multiprocessing
import os
import uuid
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory
from av2.map.lane_segment import LaneMarkType, LaneType

from decamp.constants import (
    AV_TRACK_ID,
    CURRENT_STEP,
    DT,
    DYNAMIC_OBJECT_TYPES,
    HISTORY_STEPS,
    SPLITS,
    TOTAL_STEPS,
    Split,
    scenario_filenames,
)
from decamp.geometry import wrap_angle

try:  # ~20x faster; writes exactly the bytes of json.dumps(..., separators=(",", ":")) here.
    import orjson

    def _dump_json(obj: Any) -> bytes:
        return orjson.dumps(obj)

except ImportError:  # pragma: no cover - depends on the environment

    def _dump_json(obj: Any) -> bytes:
        return json.dumps(obj, separators=(",", ":")).encode()


FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
StrArray = npt.NDArray[np.str_]

# ---------------------------------------------------------------------------------------------
# Format
# ---------------------------------------------------------------------------------------------

#: Namespace of the synthetic scenario and slice UUIDs (uuid5).
SYNTHETIC_NAMESPACE = uuid.UUID("5d1f0c7e-2b9a-4f3e-9c61-decab0000001")
#: AV2's city names as its ``city`` column spells them.
AV2_CITY_NAMES = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
#: AV2's scenario table: columns in order, with their Arrow types (as the real files hold).
SCENARIO_ARROW_SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
        ("map_id", pa.uint64()),
        ("slice_id", pa.string()),
    ]
)
_STRING_COLUMNS = [f.name for f in SCENARIO_ARROW_SCHEMA if f.type == pa.string()]
NS_PER_S = 1_000_000_000
STEP_NS = round(DT * NS_PER_S)
#: Scenario start times, ns (AV2's logs start around 3.1e17..3.2e17).
START_NS_RANGE = (310_000_000_000_000_000, 320_000_000_000_000_000)
MAP_ID_RANGE = (1_000, 100_000)
#: Numeric track ids: a random start, then increasing by 1..TRACK_ID_MAX_GAP.
TRACK_ID_RANGE = (100_000, 800_000)
TRACK_ID_MAX_GAP = 50
#: Map element ids: a random start, then increasing by 1..MAP_ID_MAX_GAP.
LANE_ID_RANGE = (100_000_000, 400_000_000)
AREA_ID_RANGE = (1_000_000, 20_000_000)
MAP_ID_MAX_GAP = 40
#: Map coordinates are written in cm, as AV2's maps.
MAP_DECIMALS = 2

# ---------------------------------------------------------------------------------------------
# Road network
# ---------------------------------------------------------------------------------------------

#: Half-extent of the random city offset, m.
CITY_OFFSET_RANGE_M = 4000.0
#: Ground height at the intersection (m) and its largest slope (m/m).
GROUND_Z_RANGE_M = (-20.0, 250.0)
GROUND_SLOPE_MAX = 0.02
P_FOUR_ARMS = 0.65
FOUR_WAY_ARMS = 4
#: Random deviation of an arm's direction from its 90° slot, rad.
ARM_ANGLE_JITTER = 0.2
#: Probability that an arm has two vehicle lanes per direction (else one).
P_TWO_LANES = 0.45
P_BIKE_LANE = 0.35
#: Probability that the outer lane of a two-lane arm is a bus lane.
P_BUS_LANE = 0.15
P_MEDIAN = 0.3
MEDIAN_RANGE_M = (0.5, 3.0)
LANE_WIDTH_RANGE_M = (3.2, 3.8)
BIKE_LANE_WIDTH_M = 1.6
#: Paved width beyond the outer lane's boundary.
SHOULDER_M = 0.5
ARM_LENGTH_RANGE_M = (60.0, 90.0)
#: Arms run straight for this long from the intersection, then bend (or not).
ARM_STRAIGHT_RANGE_M = (10.0, 30.0)
P_CURVED_ARM = 0.5
MAX_ARM_CURVATURE = 1.0 / 60.0
#: Grid step of an arm's reference line.
ARM_STEP_M = 1.0
#: Target length of one lane segment along an arm.
SEGMENT_LENGTH_RANGE_M = (18.0, 32.0)
#: Arms start at this multiple of the widest paved half-width from the centre, plus a margin.
INTERSECTION_RADIUS_FACTOR = 1.5
INTERSECTION_MARGIN_RANGE_M = (2.0, 5.0)
#: |turn angle| below this is "straight"; above it "left" (> 0) or "right".
STRAIGHT_TURN_LIMIT = np.pi / 4
#: Points of a connector (intersection lane) curve.
CONNECTOR_POINTS = 16
#: Control-arm length of a connector's cubic Bézier, as a share of its chord.
BEZIER_ARM_SHARE = 0.4
#: Arm lanes keep a centerline point every CENTERLINE_EVERY grid steps, a boundary point every
#: BOUNDARY_EVERY, a drivable-area outline point every AREA_EVERY (ends always kept).
CENTERLINE_EVERY = 2
BOUNDARY_EVERY = 5
AREA_EVERY = 5
P_CROSSWALK = 0.75
CROSSWALK_U_RANGE_M = (1.5, 3.5)
CROSSWALK_WIDTH_M = 3.5
#: Pedestrians cross along the middle of the crossing.
CROSSWALK_MIDDLE_STEPS = round(CROSSWALK_WIDTH_M / 2.0 / ARM_STEP_M)
#: Sidewalk centre beyond the road's paved edge.
SIDEWALK_OFFSET_RANGE_M = (1.5, 3.0)
LIGHT_GROUPS = 2

# ---------------------------------------------------------------------------------------------
# Routes and agents
# ---------------------------------------------------------------------------------------------

#: Arc-length step of resampled routes; ids of routes are offset by ROUTE_STRIDE_M in the
#: flattened interpolation (longer than any route).
ROUTE_STEP_M = 1.0
ROUTE_STRIDE_M = 1.0e4
#: Lateral acceleration allowed in curves, and the cap of the curvature speed limit.
LATERAL_ACCEL = 2.0
CURVE_SPEED_CAP = 30.0
#: The simulation steps at SIM_DT (SUBSTEPS recorded steps each); BURN_IN_SIM_STEPS run
#: before the recorded window so its history starts settled.
SUBSTEPS = 3
SIM_DT = SUBSTEPS * DT
BURN_IN_SIM_STEPS = 7
BURN_IN_STEPS = BURN_IN_SIM_STEPS * SUBSTEPS
SIM_STEPS = BURN_IN_SIM_STEPS + -(-TOTAL_STEPS // SUBSTEPS)
#: Recorded-rate steps from the simulation start to the end of the recorded window.
FINE_STEPS = BURN_IN_STEPS + TOTAL_STEPS
#: The corridor search (who is ahead) runs every LEADER_EVERY simulation steps (a reaction
#: time); gaps are integrated in between.
LEADER_EVERY = 2
LEADER_LOOKAHEAD_M = 60.0
#: Extra lateral clearance of the corridor in which an agent counts as ahead.
CORRIDOR_MARGIN_M = 0.3
#: Agents whose heading differs by more than ~107° (oncoming) are not followed.
HEAD_ON_COS = -0.3
BIG_GAP_M = 1.0e6
GAP_FLOOR_M = 0.1
#: IDM.
MIN_GAP_M = 2.0
COMFORT_DECEL = 2.0
MAX_DECEL = 6.0
ACCEL_RANGE = (1.0, 2.0)
HEADWAY_RANGE_S = (1.0, 1.8)
#: Stop line this far before the connector starts.
STOP_LINE_SETBACK_M = 5.0
P_UNSIGNALISED = 0.25
GREEN_PHASE_RANGE_S = (6.0, 15.0)
#: Desired speeds, m/s.
VEHICLE_SPEED_RANGE = (7.0, 15.0)
AV_SPEED_RANGE = (5.0, 13.0)
CYCLIST_SPEED_RANGE = (3.0, 7.0)
BUS_SPEED_RANGE = (6.0, 11.0)
#: One smooth desired-speed change per agent: new/old ratio, ramp time.
SPEED_CHANGE_RATIO = (0.6, 1.3)
SPEED_RAMP_S = 3.0
INITIAL_SPEED_SHARE = (0.7, 1.0)
VEHICLE_COUNT_RANGE = (12, 30)
P_BUS = 0.05
P_MOTORCYCLIST = 0.04
CYCLIST_COUNT_RANGE = (0, 4)
P_CYCLIST_ON_BIKE_LANE = 0.7
#: A share of candidates starts up to this far before its route (and appears later).
ENTRY_BACKLOG_M = 50.0
P_BACKLOG = 0.3
#: Anchored agents (AV, focal seed) stay this far from their route's end at the last step.
ANCHOR_END_MARGIN_M = 5.0
ANCHOR_TRIES = 8
P_LANE_CHANGE = 0.3
LANE_CHANGE_LENGTH_RANGE_M = (25.0, 45.0)
#: A lane change ends this far before the stop line; one after the connector starts this far
#: (range) after it.
LANE_CHANGE_CLEARANCE_M = (5.0, 40.0)
#: Cyclists on vehicle lanes ride this far left of the lane's right boundary.
CYCLIST_EDGE_CLEARANCE_M = 0.8
PEDESTRIAN_COUNT_RANGE = (0, 12)
P_STANDING_PEDESTRIAN = 0.2
PEDESTRIAN_SPEED_RANGE = (0.8, 1.7)
PEDESTRIAN_SWAY_M = 0.25
PEDESTRIAN_SWAY_PERIOD_RANGE_S = (4.0, 10.0)
PEDESTRIAN_SPEED_WOBBLE = 0.15
PEDESTRIAN_LATERAL_M = 1.0
#: Below this speed a pedestrian's heading is its path's, not its motion's.
PEDESTRIAN_HEADING_MIN_SPEED = 0.3
PARKED_COUNT_RANGE = (0, 5)
#: Parked vehicles stand this far beyond the paved edge (plus their half width).
PARKED_OFFSET_M = 0.6
STATIC_COUNT_RANGE = (0, 8)
STATIC_OFFSET_RANGE_M = (0.5, 4.0)
STATIC_TYPES = (
    ObjectType.STATIC,
    ObjectType.BACKGROUND,
    ObjectType.CONSTRUCTION,
    ObjectType.RIDERLESS_BICYCLE,
    ObjectType.UNKNOWN,
)
STATIC_TYPE_WEIGHTS = (0.35, 0.25, 0.15, 0.15, 0.1)
#: (half length, half width) of agents, m.
HALF_SIZE_M: dict[ObjectType, tuple[float, float]] = {
    ObjectType.VEHICLE: (2.3, 1.0),
    ObjectType.BUS: (6.0, 1.3),
    ObjectType.MOTORCYCLIST: (1.1, 0.5),
    ObjectType.CYCLIST: (0.9, 0.4),
    ObjectType.PEDESTRIAN: (0.3, 0.3),
}
#: Shortest track kept, in observed rows; a fragment's visible window is at least this long.
MIN_TRACK_STEPS = 5
P_FRAGMENT_DYNAMIC = 0.3
P_FRAGMENT_STATIC = 0.7
#: Scored tracks moved at least this far and are this near the AV at the current step.
SCORED_MIN_PATH_M = 5.0
SCORED_RADIUS_M = 40.0

_LANE_TYPES = (LaneType.VEHICLE, LaneType.BIKE, LaneType.BUS)
_VEHICLE, _BIKE, _BUS = range(len(_LANE_TYPES))
_SMOOTHSTEP = (3.0, 2.0, 6.0)  # x²(3 − 2x), derivative 6x(1 − x)


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticScenario:
    """One synthetic scenario, ready to be written in AV2's format.

    Attributes:
        scenario_id: UUID-format id, a pure function of (seed, split, index).
        city: one of :data:`AV2_CITY_NAMES`.
        tracks: AV2's scenario table, one row per observed (track, timestep), sorted by track
            id then timestep; the columns and dtypes of :data:`SCENARIO_ARROW_SCHEMA`.
        map_json: AV2's log-map archive (``drivable_areas``, ``lane_segments``,
            ``pedestrian_crossings``), as ``ArgoverseStaticMap.from_json`` reads it.
    """

    scenario_id: str
    city: str
    tracks: pl.DataFrame
    map_json: dict[str, Any]


def synthetic_scenario_id(seed: int, split: str, index: int) -> str:
    """The scenario id of (seed, split, index): a deterministic UUID5 string."""
    _check_triple(seed, split, index)
    return str(uuid.uuid5(SYNTHETIC_NAMESPACE, f"scenario/{seed}/{split}/{index}"))


def generate_scenario(seed: int, split: str, index: int) -> SyntheticScenario:
    """Generate one scenario, a pure function of its arguments.

    Args:
        seed: non-negative base seed (``data.seed``).
        split: one of :data:`decamp.constants.SPLITS`; ``test`` keeps only observed steps.
        index: non-negative index of the scenario within the split.

    Returns:
        The scenario: tracks table and map JSON, in city coordinates.
    """
    split_code = _check_triple(seed, split, index)
    rng = np.random.default_rng([seed, split_code, index])
    scenario_id = synthetic_scenario_id(seed, split, index)
    city = AV2_CITY_NAMES[int(rng.integers(len(AV2_CITY_NAMES)))]
    frame = _CityFrame.sample(rng)
    road = _sample_road(rng)
    agents = _simulate(rng, road)
    steps = HISTORY_STEPS if split == "test" else TOTAL_STEPS
    tracks = _tracks_table(rng, agents, frame, scenario_id, city, steps)
    return SyntheticScenario(scenario_id, city, tracks, _map_json(rng, road, frame))


def write_scenario(scenario: SyntheticScenario, split_dir: Path) -> Path:
    """Write one scenario in AV2's layout: ``<split_dir>/<id>/`` with its parquet and map JSON.

    Each file is written under a temporary name in the scenario directory, then renamed, so a
    killed run never leaves a truncated file under a final name.

    Args:
        scenario: from :func:`generate_scenario`.
        split_dir: the split's raw directory (created if missing).

    Returns:
        The scenario directory.
    """
    scenario_dir = Path(split_dir) / scenario.scenario_id
    scenario_dir.mkdir(parents=True, exist_ok=True)
    parquet_name, map_name = scenario_filenames(scenario.scenario_id)
    buffer = io.BytesIO()
    # Without the Arrow schema in the footer, readers see AV2's types (string, not polars'
    # large_string); dictionaries only for the repetitive strings, no statistics: fastest.
    pq.write_table(
        scenario.tracks.to_arrow(),
        buffer,
        store_schema=False,
        use_dictionary=_STRING_COLUMNS,
        write_statistics=False,
    )
    _write_atomic(scenario_dir / parquet_name, buffer.getvalue())
    _write_atomic(scenario_dir / map_name, _dump_json(scenario.map_json))
    return scenario_dir


#: Scenarios one worker process generates per task (amortises the hand-over).
SYNTHETIC_CHUNK = 64


def _write_range(split_dir: Path, split: str, seed: int, start: int, stop: int) -> list[str]:
    """Generate and write scenarios ``start..stop-1``; their ids in index order."""
    ids = []
    for index in range(start, stop):
        scenario = generate_scenario(seed, split, index)
        write_scenario(scenario, split_dir)
        ids.append(scenario.scenario_id)
    return ids


def write_synthetic_split(
    split_dir: Path,
    split: str,
    count: int,
    seed: int,
    on_written: Callable[[str], None] | None = None,
    workers: int = 1,
) -> list[str]:
    """Generate and write scenarios ``0..count-1`` of one split.

    Every scenario is a pure function of (seed, split, index), so the files are the same
    bytes for any number of ``workers``.

    Args:
        split_dir: the split's raw directory (created if missing).
        split: one of :data:`decamp.constants.SPLITS`.
        count: number of scenarios (>= 0).
        seed: non-negative base seed.
        on_written: called with each scenario id once its files are in place.
        workers: processes generating scenarios (chunks of :data:`SYNTHETIC_CHUNK`).

    Returns:
        The scenario ids, in index order.
    """
    _check_triple(seed, split, 0)
    if count < 0:
        raise ValueError(f"synthetic {split} split: count must be >= 0, got {count}")
    if workers < 1:
        raise ValueError(f"synthetic {split} split: workers must be >= 1, got {workers}")
    ranges = [(i, min(i + SYNTHETIC_CHUNK, count)) for i in range(0, count, SYNTHETIC_CHUNK)]
    ids: list[str] = []

    def done(chunk: list[str]) -> None:
        ids.extend(chunk)
        if on_written is not None:
            for scenario_id in chunk:
                on_written(scenario_id)

    if workers == 1 or len(ranges) < 2:
        for start, stop in ranges:
            done(_write_range(split_dir, split, seed, start, stop))
        return ids
    # spawn: polars' thread pool does not survive fork()
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(ranges)), mp_context=context) as pool:
        futures = [pool.submit(_write_range, split_dir, split, seed, a, b) for a, b in ranges]
        for future in futures:  # in index order
            done(future.result())
    return ids


def _check_triple(seed: int, split: str, index: int) -> int:
    """Validate (seed, split, index); return the split's code."""
    if split not in SPLITS:
        raise ValueError(f"synthetic scenario: split must be one of {SPLITS}, got {split!r}")
    if seed < 0:
        raise ValueError(f"synthetic {split} scenario: seed must be >= 0, got {seed}")
    if index < 0:
        raise ValueError(f"synthetic {split} scenario: index must be >= 0, got {index}")
    return int(Split[split.upper()])


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# City frame
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _CityFrame:
    """Rigid transform from the generator's local frame to city coordinates, and the ground."""

    theta: float
    offset: FloatArray  # (2,)
    z0: float
    slope: FloatArray  # (2,) dz/dx, dz/dy in the local frame

    @staticmethod
    def sample(rng: np.random.Generator) -> _CityFrame:
        return _CityFrame(
            theta=float(rng.uniform(-np.pi, np.pi)),
            offset=rng.uniform(-CITY_OFFSET_RANGE_M, CITY_OFFSET_RANGE_M, size=2),
            z0=float(rng.uniform(*GROUND_Z_RANGE_M)),
            slope=rng.uniform(-GROUND_SLOPE_MAX, GROUND_SLOPE_MAX, size=2),
        )

    def vectors(self, v: FloatArray) -> FloatArray:
        """(..., 2) local → (..., 2) city, rotation only."""
        c, s = np.cos(self.theta), np.sin(self.theta)
        return v @ np.array([[c, s], [-s, c]])

    def points(self, p: FloatArray) -> FloatArray:
        """(..., 2) local → (..., 2) city."""
        return self.vectors(p) + self.offset


# ---------------------------------------------------------------------------------------------
# Road network
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Arm:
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
class _Lanes:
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
class _Connector:
    """An intersection lane: arm ``arm_in`` slot ``slot_in`` → arm ``arm_out`` ``slot_out``."""

    arm_in: int
    slot_in: int
    arm_out: int
    slot_out: int
    points: FloatArray  # (CONNECTOR_POINTS, 2)
    length: float
    bike: bool


@dataclass(frozen=True)
class _Road:
    arms: list[_Arm]
    lanes: _Lanes
    connectors: list[_Connector]
    crossings: FloatArray  # (C, 2, 2, 2): crossing, edge, end, xy
    areas: list[FloatArray]  # polygons (n, 2)


def _sample_road(rng: np.random.Generator) -> _Road:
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
            _Arm(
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
    lanes = _Lanes([], [], [], [], [], [], [], [], [], [])
    ends = [_arm_lanes(lanes, arm) for arm in arms]
    connectors = _connectors(lanes, arms, ends)
    return _Road(arms, lanes, connectors, _crossings(arms), _drivable_areas(arms))


#: (direction, slot) → (first, last) lane index of that lane along its travel direction.
_ArmEnds = dict[tuple[int, int], tuple[int, int]]
_OUT, _IN = 1, -1


def _arm_lanes(lanes: _Lanes, arm: _Arm) -> _ArmEnds:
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
        _BIKE if k == arm.n_lanes else (_BUS if arm.bus_outer and k == 1 else _VEHICLE)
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


def _lane_marks(slot: int, arm: _Arm) -> tuple[str, str]:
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


def _connectors(lanes: _Lanes, arms: list[_Arm], ends: list[_ArmEnds]) -> list[_Connector]:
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
        index = lanes.add((center[k], left[k], right[k]), _BIKE if bike else _VEHICLE, True, none)
        lanes.successors[ends[a][_IN, i][1]].append(index)
        lanes.successors[index].append(ends[b][_OUT, j][0])
        out.append(_Connector(a, i, b, j, center[k], length[k], bike))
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


def _crossings(arms: list[_Arm]) -> FloatArray:
    """(C, 2, 2, 2) pedestrian crossings: two edges across the road of each marked arm."""
    edges = []
    for arm in arms:  # ≤ 4
        if arm.crosswalk_u < 0:
            continue
        u = np.array([arm.crosswalk_u, arm.crosswalk_u + round(CROSSWALK_WIDTH_M / ARM_STEP_M)])
        across = arm.paved_half_width * arm.normal[u]
        edges.append(np.stack([arm.ref[u] - across, arm.ref[u] + across], axis=1))
    return np.array(edges).reshape(-1, 2, 2, 2)


def _drivable_areas(arms: list[_Arm]) -> list[FloatArray]:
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


# ---------------------------------------------------------------------------------------------
# Routes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Routes:
    """R paths resampled every ~ROUTE_STEP_M, padded to P points, flattened row-major.

    Attributes:
        points: (R * P, 2); heading: (R * P,) unwrapped along each route;
        v_safe: (R * P,) curvature speed limit that brakes in time for the curves ahead;
        count: (R,) real points; spacing: (R,) m between them; length: (R,) m; width: P;
        entry, exit_: (R,) arc length where the connector starts and ends (inf: none);
        light: (R,) light group of the entry arm; bike: (R,) a bike-lane route;
        lc_left_in, lc_right_in, lc_left_out, lc_right_out: (R,) a vehicle lane of the same
            direction lies on that side of the route before / after the intersection.
    """

    points: FloatArray
    heading: FloatArray
    v_safe: FloatArray
    count: IntArray
    spacing: FloatArray
    length: FloatArray
    width: int
    entry: FloatArray
    exit_: FloatArray
    light: IntArray
    bike: BoolArray
    lc_left_in: BoolArray
    lc_right_in: BoolArray
    lc_left_out: BoolArray
    lc_right_out: BoolArray

    @property
    def n(self) -> int:
        return len(self.count)


def _vehicle_routes(road: _Road) -> _Routes:
    """Routes through every connector: incoming lane, connector, outgoing lane."""
    polylines = []
    meta = []
    lines: dict[tuple[int, int], FloatArray] = {}  # (arm, ±(slot + 1)) → lane line, outwards

    def line(arm: int, signed_slot: int) -> FloatArray:
        if (arm, signed_slot) not in lines:
            a = road.arms[arm]
            sign = 1.0 if signed_slot > 0 else -1.0
            lines[arm, signed_slot] = a.line(sign * a.slot_offset(abs(signed_slot) - 1))
        return lines[arm, signed_slot]

    for c in road.connectors:  # ≤ ~20 connectors
        arm_a, arm_b = road.arms[c.arm_in], road.arms[c.arm_out]
        incoming = line(c.arm_in, c.slot_in + 1)[::-1]
        outgoing = line(c.arm_out, -(c.slot_out + 1))
        entry = (len(incoming) - 1) * ARM_STEP_M
        exit_ = entry + c.length
        polylines.append(np.concatenate([incoming, c.points[1:-1], outgoing]))
        vehicle = not c.bike
        meta.append(
            (
                entry,
                exit_,
                c.arm_in % LIGHT_GROUPS,
                c.bike,
                vehicle and c.slot_in > 0,
                vehicle and c.slot_in < arm_a.n_lanes - 1,
                vehicle and c.slot_out > 0,
                vehicle and c.slot_out < arm_b.n_lanes - 1,
            )
        )
    return _route_bank(polylines, np.array(meta, dtype=np.float64))


def _pedestrian_routes(road: _Road) -> _Routes:
    """Sidewalk walks: inwards, across the crossing (where there is one), outwards; reversed."""
    polylines = []
    for arm in road.arms:  # ≤ 4
        for side in (1.0, -1.0):
            near = arm.line(side * arm.sidewalk)[::-1]
            if arm.crosswalk_u >= 0:
                cross = min(arm.crosswalk_u + CROSSWALK_MIDDLE_STEPS, len(arm.ref) - 1)
                far = arm.line(-side * arm.sidewalk)
                walk = np.vstack([near[: len(near) - cross], far[cross:]])
            else:
                walk = near
            polylines += [walk, walk[::-1]]
    meta = np.zeros((len(polylines), 8))
    meta[:, :2] = np.inf
    return _route_bank(polylines, meta)


def _route_bank(polylines: list[FloatArray], meta: FloatArray) -> _Routes:
    """Resample polylines every ~ROUTE_STEP_M (one interpolation for all) into one bank.

    Args:
        polylines: R polylines (n_r, 2) without repeated points.
        meta: (R, 8) entry, exit, light group, bike, lc_left_in, lc_right_in, lc_left_out,
            lc_right_out.
    """
    R = len(polylines)
    sizes = np.array([len(p) for p in polylines])
    pts = np.concatenate(polylines)
    route_of = np.repeat(np.arange(R), sizes)
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    step[first[1:] - 1] = 0.0  # no step across routes
    cum = np.concatenate([[0.0], np.cumsum(step)])
    cum = cum - cum[first][route_of]
    length = cum[first + sizes - 1]
    count = np.maximum(np.ceil(length / ROUTE_STEP_M).astype(np.int64) + 1, 2)
    spacing = length / (count - 1)
    P = int(count.max())
    grid = np.minimum(np.arange(P)[None, :] * spacing[:, None], length[:, None])  # (R, P)
    key = cum + route_of * ROUTE_STRIDE_M
    at = (grid + np.arange(R)[:, None] * ROUTE_STRIDE_M).reshape(-1)
    points = np.column_stack([np.interp(at, key, pts[:, 0]), np.interp(at, key, pts[:, 1])])
    points = points.reshape(R, P, 2)
    # Headings: along each segment, averaged at inner points, the last segment's past the end.
    d = np.diff(points, axis=1)
    seg = np.arctan2(d[..., 1], d[..., 0])  # (R, P - 1)
    last = np.take_along_axis(seg, (count - 2)[:, None], axis=1)
    pad = np.arange(P - 1)[None, :] >= (count - 1)[:, None]
    seg = np.unwrap(np.where(pad, last, seg), axis=1)
    heading = np.concatenate([seg[:, :1], 0.5 * (seg[:, :-1] + seg[:, 1:]), seg[:, -1:]], axis=1)
    curvature = np.abs(np.gradient(heading, axis=1)) / spacing[:, None]
    v_lim2 = np.minimum(CURVE_SPEED_CAP**2, LATERAL_ACCEL / np.maximum(curvature, 1e-9))
    # v_safe²[i] = min over k >= i of v_lim²[k] + 2 b (k - i) ds: a suffix minimum.
    ramp = 2.0 * COMFORT_DECEL * spacing[:, None] * np.arange(P)[None, :]
    v_safe2 = np.minimum.accumulate((v_lim2 + ramp)[:, ::-1], axis=1)[:, ::-1] - ramp
    flags = meta[:, 3:] > 0
    return _Routes(
        points=points.reshape(-1, 2),
        heading=heading.reshape(-1),
        v_safe=np.sqrt(v_safe2).reshape(-1),
        count=count,
        spacing=spacing,
        length=length,
        width=P,
        entry=meta[:, 0],
        exit_=meta[:, 1],
        light=meta[:, 2].astype(np.int64),
        bike=flags[:, 0],
        lc_left_in=flags[:, 1],
        lc_right_in=flags[:, 2],
        lc_left_out=flags[:, 3],
        lc_right_out=flags[:, 4],
    )


def _pose(
    routes: _Routes, route: IntArray, s: FloatArray, lateral: FloatArray, slope: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Positions and headings on routes (beyond either end: along the end segment).

    Args:
        routes: the bank; route, s: (...) route index and arc length (m);
        lateral: (...) offset to the left of the route (m); slope: (...) d lateral / d s.

    Returns:
        (..., 2) positions and (...) headings (unwrapped).
    """
    idx = s / routes.spacing[route]
    i0 = np.minimum(np.maximum(idx.astype(np.int64), 0), routes.count[route] - 2)
    f = idx - i0
    flat = route * routes.width + i0
    p0 = routes.points[flat]
    h0 = routes.heading[flat]
    heading = h0 + np.minimum(np.maximum(f, 0.0), 1.0) * (routes.heading[flat + 1] - h0)
    pos = p0 + f[..., None] * (routes.points[flat + 1] - p0)
    pos[..., 0] -= lateral * np.sin(heading)
    pos[..., 1] += lateral * np.cos(heading)
    return pos, heading + np.arctan(slope)


# ---------------------------------------------------------------------------------------------
# Agents
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Agents:
    """Every agent over the TOTAL_STEPS recorded steps (local frame).

    Attributes:
        position: (A, T, 2); heading: (A, T); velocity: (A, T, 2) (d position / dt);
        valid: (A, T) observed; object_type: (A,) av2 type values; dynamic: (A,) may move;
        vehicle: (A,) a moving vehicle (focal preference); av: index of the AV.
    """

    position: FloatArray
    heading: FloatArray
    velocity: FloatArray
    valid: BoolArray
    object_type: StrArray
    dynamic: BoolArray
    vehicle: BoolArray
    av: int


@dataclass(frozen=True)
class _Followers:
    """Lane-bound agents under IDM, (F,) each; index 0 is the AV, 1 the focal seed.

    The lateral offset from the route is ``lat0 + lat_delta * smoothstep((s - lc_start) /
    lc_length)``: a lane change (or none, ``lat_delta = 0``) plus a constant bias.
    """

    route: IntArray
    s0: FloatArray
    v_init: FloatArray
    v0: FloatArray  # (SIM_STEPS, F) desired-speed schedule
    accel: FloatArray
    headway: FloatArray
    half_len: FloatArray
    half_wid: FloatArray
    object_type: StrArray
    lat0: FloatArray
    lat_delta: FloatArray
    lc_start: FloatArray
    lc_length: FloatArray
    anchored: BoolArray


def _simulate(rng: np.random.Generator, road: _Road) -> _Agents:
    """Sample every agent, simulate, and return the recorded tracks (local frame)."""
    vroutes = _vehicle_routes(road)
    proutes = _pedestrian_routes(road)
    peds = _pedestrians(rng, proutes)
    followers = _sample_followers(rng, road, vroutes)
    f_s = _run_idm(rng, vroutes, followers, peds)  # (F, T)
    f_xy, f_head = _follower_pose(vroutes, followers, f_s)
    f_valid = (f_s >= 0.0) & (f_s <= vroutes.length[followers.route][:, None])
    f_valid |= followers.anchored[:, None]
    rec = slice(BURN_IN_STEPS, None)
    p_s = peds.s[rec].T
    p_valid = (p_s >= 0.0) & (proutes.length[peds.route][:, None] >= p_s)
    s_xy, s_head, s_type = _statics(rng, road)
    F, Pd = len(f_head), len(peds.route)
    position = np.concatenate([f_xy, peds.xy[rec].transpose(1, 0, 2), s_xy])
    velocity = np.gradient(position, DT, axis=1)
    p_head = _motion_heading(peds.heading[rec].T, velocity[F : F + Pd])
    object_type = np.concatenate([followers.object_type, np.full(Pd, "pedestrian"), s_type])
    A = len(object_type)
    window = _fragment_windows(rng, object_type, followers.anchored)
    valid = np.concatenate([f_valid, p_valid, np.ones(s_head.shape, dtype=bool)]) & window
    parked = np.arange(A) >= F + Pd
    dynamic = np.isin(object_type, [t.value for t in DYNAMIC_OBJECT_TYPES]) & ~parked
    return _Agents(
        position=position,
        heading=np.concatenate([f_head, p_head, s_head]),
        velocity=velocity,
        valid=valid,
        object_type=object_type,
        dynamic=dynamic,
        vehicle=dynamic & (object_type == ObjectType.VEHICLE.value),
        av=0,
    )


@dataclass(frozen=True)
class _Pedestrians:
    """Pedestrians over FINE_STEPS recorded-rate steps (they do not react to others)."""

    route: IntArray  # (Pd,)
    s: FloatArray  # (FINE_STEPS, Pd) arc length
    speed: FloatArray  # (FINE_STEPS, Pd)
    xy: FloatArray  # (FINE_STEPS, Pd, 2)
    heading: FloatArray  # (FINE_STEPS, Pd) of the path
    moving: BoolArray  # (Pd,)


def _pedestrians(rng: np.random.Generator, routes: _Routes) -> _Pedestrians:
    """Walkers on sidewalk routes with a speed wobble and a lateral sway; some stand."""
    Pd = int(rng.integers(*PEDESTRIAN_COUNT_RANGE, endpoint=True))
    route = rng.integers(routes.n, size=Pd)
    moving = rng.random(Pd) >= P_STANDING_PEDESTRIAN
    base = moving * rng.uniform(*PEDESTRIAN_SPEED_RANGE, Pd)
    t = np.arange(FINE_STEPS)[:, None] * DT
    omega = 2.0 * np.pi / rng.uniform(*PEDESTRIAN_SWAY_PERIOD_RANGE_S, (2, Pd))
    phase = rng.uniform(0.0, 2.0 * np.pi, (2, Pd))
    speed = base * (1.0 + PEDESTRIAN_SPEED_WOBBLE * np.sin(omega[0] * t + phase[0]))
    s0 = rng.random(Pd) * routes.length[route]
    s = s0 + np.concatenate([np.zeros((1, Pd)), np.cumsum(speed[:-1] * DT, axis=0)])
    sway = PEDESTRIAN_SWAY_M * moving * np.sin(omega[1] * t + phase[1])
    lateral = rng.uniform(-PEDESTRIAN_LATERAL_M, PEDESTRIAN_LATERAL_M, Pd) + sway
    route_t = np.broadcast_to(route, s.shape)
    xy, heading = _pose(routes, route_t, s, lateral, np.zeros_like(s))
    return _Pedestrians(route, s, speed, xy, heading, moving)


def _motion_heading(path_heading: FloatArray, velocity: FloatArray) -> FloatArray:
    """(N, T) heading of motion where moving, else the path's."""
    moving = np.linalg.norm(velocity, axis=-1) > PEDESTRIAN_HEADING_MIN_SPEED
    return np.where(moving, np.arctan2(velocity[..., 1], velocity[..., 0]), path_heading)


def _sample_followers(rng: np.random.Generator, road: _Road, routes: _Routes) -> _Followers:
    """AV, focal seed, vehicles (some buses and motorcyclists) and cyclists, spaced apart."""
    sim_time = SIM_STEPS * SIM_DT
    lane_width = road.arms[0].lane_width
    car = ~routes.bike
    car_routes = np.flatnonzero(car)
    bike_routes = np.flatnonzero(~car)
    # Anchors (AV, focal seed): ANCHOR_TRIES candidates each, that stay on their route.
    a_route = car_routes[rng.integers(len(car_routes), size=(2, ANCHOR_TRIES))]
    a_v0 = np.stack(
        [
            rng.uniform(*AV_SPEED_RANGE, ANCHOR_TRIES),
            rng.uniform(*VEHICLE_SPEED_RANGE, ANCHOR_TRIES),
        ]
    )
    room = routes.length[a_route] - ANCHOR_END_MARGIN_M
    a_v0 = np.minimum(a_v0, room / sim_time)
    latest = np.maximum(room - a_v0 * sim_time, 0.0)
    latest[1] = np.minimum(latest[1], routes.entry[a_route[1]])  # focal: a turn choice ahead
    a_s0 = rng.random((2, ANCHOR_TRIES)) * latest
    # Vehicles and cyclists.
    n_veh = int(rng.integers(*VEHICLE_COUNT_RANGE, endpoint=True))
    n_cyc = int(rng.integers(*CYCLIST_COUNT_RANGE, endpoint=True))
    kind = rng.random(n_veh)
    v_type = np.where(
        kind < P_BUS,
        ObjectType.BUS.value,
        np.where(kind < P_BUS + P_MOTORCYCLIST, ObjectType.MOTORCYCLIST.value, "vehicle"),
    )
    v_route = car_routes[rng.integers(len(car_routes), size=n_veh)]
    v_v0 = np.where(
        v_type == ObjectType.BUS.value,
        rng.uniform(*BUS_SPEED_RANGE, n_veh),
        rng.uniform(*VEHICLE_SPEED_RANGE, n_veh),
    )
    on_bike = (rng.random(n_cyc) < P_CYCLIST_ON_BIKE_LANE) & (len(bike_routes) > 0)
    pick = rng.random(n_cyc)
    c_route = np.where(
        on_bike,
        bike_routes[(pick * len(bike_routes)).astype(np.int64)] if len(bike_routes) else 0,
        car_routes[(pick * len(car_routes)).astype(np.int64)],
    )
    route = np.concatenate([a_route.reshape(-1), v_route, c_route])
    n_anchor = 2 * ANCHOR_TRIES
    s0 = np.concatenate([a_s0.reshape(-1), _start_positions(rng, routes.length[route[n_anchor:]])])
    v0 = np.concatenate([a_v0.reshape(-1), v_v0, rng.uniform(*CYCLIST_SPEED_RANGE, n_cyc)])
    otype = np.concatenate([np.full(n_anchor, "vehicle"), v_type, np.full(n_cyc, "cyclist")])
    half = np.array([HALF_SIZE_M[ObjectType(t)] for t in otype])
    cyclist_on_car_lane = np.concatenate([np.zeros(n_anchor + n_veh, dtype=bool), ~on_bike])
    bias = cyclist_on_car_lane * (CYCLIST_EDGE_CLEARANCE_M - lane_width / 2.0)
    zero = np.zeros_like(s0)
    xy, head = _pose(routes, route, s0, bias, zero)
    keep = _spaced(xy, head, half[:, 0], half[:, 1], ANCHOR_TRIES)
    F = len(keep)
    route, s0, v0, otype, half, bias = (
        route[keep],
        s0[keep],
        v0[keep],
        otype[keep],
        half[keep],
        bias[keep],
    )
    anchored = np.arange(F) < 2
    # Desired-speed schedule: one smooth change at a random time (anchors only slow down).
    ratio = rng.uniform(*SPEED_CHANGE_RATIO, F)
    ratio = np.where(anchored, np.minimum(ratio, 1.0), ratio)
    t = np.arange(SIM_STEPS)[:, None] * SIM_DT
    ramp = np.clip((t - rng.uniform(0.0, sim_time, F)) / SPEED_RAMP_S, 0.0, 1.0)
    v0_sched = v0 * (1.0 + (ratio - 1.0) * ramp)
    # Lane changes on vehicle lanes: into the route's lane before the intersection (start in
    # the neighbour), or out of it after.
    change = (rng.random(F) < P_LANE_CHANGE) & (otype != ObjectType.CYCLIST.value)
    coins = rng.random((2, F)) < 0.5
    r = route
    lc_length = rng.uniform(*LANE_CHANGE_LENGTH_RANGE_M, F)
    latest_in = routes.entry[r] - STOP_LINE_SETBACK_M - LANE_CHANGE_CLEARANCE_M[0]
    end_in = np.minimum(s0 + lc_length + rng.random(F) * v0 * sim_time / 2.0, latest_in)
    room_in = end_in - lc_length > s0 - lc_length / 2.0  # visible at least half-way
    side_in = room_in * _side(routes.lc_left_in[r], routes.lc_right_in[r], coins[0])
    side_out = _side(routes.lc_left_out[r], routes.lc_right_out[r], coins[0])
    use_in = (side_in != 0.0) & ((side_out == 0.0) | coins[1])
    side_in = change * use_in * side_in
    side_out = change * ~use_in * side_out
    start_out = routes.exit_[r] + rng.uniform(*LANE_CHANGE_CLEARANCE_M, F)
    has_in = side_in != 0.0
    return _Followers(
        route=route,
        s0=s0,
        v_init=v0 * rng.uniform(*INITIAL_SPEED_SHARE, F),
        v0=v0_sched,
        accel=rng.uniform(*ACCEL_RANGE, F),
        headway=rng.uniform(*HEADWAY_RANGE_S, F),
        half_len=half[:, 0],
        half_wid=half[:, 1],
        object_type=otype,
        lat0=bias + lane_width * side_in,
        lat_delta=lane_width * (side_out - side_in),
        lc_start=np.where(has_in, end_in - lc_length, start_out),
        lc_length=lc_length,
        anchored=anchored,
    )


def _side(left_ok: BoolArray, right_ok: BoolArray, prefer_left: BoolArray) -> FloatArray:
    """(N,) +1 (left), -1 (right) or 0 (no lane there): a side with a lane, by preference."""
    return np.where(left_ok & (~right_ok | prefer_left), 1.0, np.where(right_ok, -1.0, 0.0))


def _start_positions(rng: np.random.Generator, length: FloatArray) -> FloatArray:
    """(N,) start arc lengths: on the route, or (P_BACKLOG) before it, to enter later."""
    u = rng.random(len(length))
    backlog = rng.random(len(length)) < P_BACKLOG
    return np.where(backlog, -ENTRY_BACKLOG_M * u, u * length)


def _spaced(
    xy: FloatArray, head: FloatArray, half_len: FloatArray, half_wid: FloatArray, tries: int
) -> IntArray:
    """Indices of candidates kept so that no two footprints (plus a gap) overlap.

    Candidates are [AV tries (``tries``), focal tries (``tries``), others]. The AV is the
    first try; the focal seed the first of its tries clear of the AV; any other candidate is
    kept when clear of both and of every earlier candidate (a vectorised, slightly strict
    rule: dropped candidates still count).

    Returns:
        (F,) indices: AV, focal seed, then the kept others in order.
    """
    N = len(xy)
    rel = xy[None, :, :] - xy[:, None, :]
    c, s = np.cos(head)[:, None], np.sin(head)[:, None]
    along = np.abs(rel[..., 0] * c + rel[..., 1] * s)
    lat = np.abs(rel[..., 1] * c - rel[..., 0] * s)
    clash = (along < half_len[:, None] + half_len[None, :] + MIN_GAP_M) & (
        lat < half_wid[:, None] + half_wid[None, :] + CORRIDOR_MARGIN_M
    )
    clash = clash | clash.T
    focal_tries = np.arange(tries, 2 * tries)
    clear = ~clash[0, focal_tries]
    focal = int(focal_tries[int(np.argmax(clear))])
    others = np.arange(2 * tries, N)
    earlier = np.tril(clash[np.ix_(others, others)], k=-1).any(axis=1)
    blocked = clash[0, others] | clash[focal, others] | earlier
    return np.concatenate([[0, focal], others[~blocked]]).astype(np.int64)


def _lateral(f: _Followers, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lateral offset (m) and its slope d/ds of followers at arc lengths ``s`` (F, ...)."""
    shape = (-1,) + (1,) * (s.ndim - 1)
    length = f.lc_length.reshape(shape)
    x = np.minimum(np.maximum((s - f.lc_start.reshape(shape)) / length, 0.0), 1.0)
    a, b, c = _SMOOTHSTEP
    delta = f.lat_delta.reshape(shape)
    return f.lat0.reshape(shape) + delta * x * x * (a - b * x), delta * c * x * (1.0 - x) / length


def _follower_pose(routes: _Routes, f: _Followers, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(F, ...) arc lengths → (F, ..., 2) positions, (F, ...) headings."""
    lateral, slope = _lateral(f, s)
    route = np.broadcast_to(f.route.reshape((-1,) + (1,) * (s.ndim - 1)), s.shape)
    return _pose(routes, route, s, lateral, slope)


def _run_idm(
    rng: np.random.Generator, routes: _Routes, f: _Followers, peds: _Pedestrians
) -> FloatArray:
    """IDM car-following on routes: a loop over SIM_STEPS, vectorised over agents.

    Every LEADER_EVERY steps (a reaction time) the corridor search finds each follower's
    leader (an agent ahead, or a red light's stop line); the gap is integrated in between.

    Returns:
        (F, TOTAL_STEPS) arc lengths at the recorded steps.
    """
    F = len(f.route)
    if rng.random() < P_UNSIGNALISED:
        red_steps = np.zeros((SIM_STEPS, F), dtype=bool)
    else:
        phase = rng.uniform(*GREEN_PHASE_RANGE_S) / SIM_DT
        offset = rng.uniform(0.0, LIGHT_GROUPS * phase)
        green = ((np.arange(SIM_STEPS) + offset) // phase).astype(np.int64) % LIGHT_GROUPS
        red_steps = green[:, None] != routes.light[f.route][None, :]
    stop_at = routes.entry[f.route] - STOP_LINE_SETBACK_M - f.half_len
    corridor = _Corridor.build(routes, f, peds)
    k_push = 1.0 / (2.0 * np.sqrt(f.accel * COMFORT_DECEL))
    two_b = 2.0 * COMFORT_DECEL
    s = f.s0.copy()
    v = f.v_init.copy()
    s_hist = np.empty((SIM_STEPS, F))
    v_hist = np.empty((SIM_STEPS, F))
    go = np.zeros(F, dtype=bool)
    was_red = np.zeros(F, dtype=bool)
    gap = np.full(F, BIG_GAP_M)
    lead = np.zeros(F)
    lead_dt = np.zeros(F)
    inv_v0 = np.zeros(F)
    for m in range(SIM_STEPS):
        if m % LEADER_EVERY == 0:
            gap, lead, v_cap = corridor.leaders(s, v, m * SUBSTEPS)
            red = red_steps[m]
            stop_gap = stop_at - s
            go = red & (go | (~was_red & (stop_gap * two_b < v * v)))  # too late to stop
            was_red = red
            stop = red & ~go & (stop_gap > 0.0) & (stop_gap < gap)
            gap = np.where(stop, stop_gap, gap)
            lead = np.where(stop, 0.0, lead)
            if m == 0:  # start no faster than the room ahead allows
                v = np.minimum(v, np.sqrt(two_b * np.maximum(gap - MIN_GAP_M, 0.0)))
            lead_dt = lead * SIM_DT
            inv_v0 = 1.0 / np.minimum(f.v0[m], v_cap)
        s_hist[m] = s
        v_hist[m] = v
        x = v * inv_v0
        x *= x
        want = ((v - lead) * k_push + f.headway) * v
        inter = (np.maximum(want, 0.0) + MIN_GAP_M) / np.maximum(gap, GAP_FLOOR_M)
        acc = f.accel * (1.0 - x * x - inter * inter)
        acc = np.minimum(np.maximum(acc, -MAX_DECEL), f.accel)
        v_new = np.maximum(v + acc * SIM_DT, 0.0)
        ds = (v + v_new) * (0.5 * SIM_DT)
        s = s + ds
        gap = gap + lead_dt - ds
        v = v_new
    # Recorded steps: exact within each step (constant acceleration (v_{m+1} - v_m) / SIM_DT).
    fine = np.arange(BURN_IN_STEPS, FINE_STEPS)
    m_of, h = fine // SUBSTEPS, (fine % SUBSTEPS) * DT
    v_next = np.vstack([v_hist[1:], v[None, :]])
    acc_eff = (v_next[m_of] - v_hist[m_of]) / SIM_DT
    rec = s_hist[m_of] + v_hist[m_of] * h[:, None] + 0.5 * acc_eff * (h * h)[:, None]
    return rec.T


@dataclass(frozen=True)
class _Corridor:
    """The corridor search of the IDM loop, in the complex plane (x + iy), (F,) followers.

    Obstacles are the followers and the moving pedestrians; per-follower route constants are
    gathered once so a pose costs a few operations.
    """

    zpoints: npt.NDArray[np.complex128]  # (R * P,) route points
    v_safe: FloatArray  # (R * P,)
    base: IntArray  # (F,) first flat index of the follower's route
    inv_spacing: FloatArray  # (F,)
    last: IntArray  # (F,) last segment index
    lat0: FloatArray
    lat_delta: FloatArray
    lc_start: FloatArray
    inv_lc: FloatArray
    ped_z: npt.NDArray[np.complex128]  # (FINE_STEPS, Pm)
    ped_u: npt.NDArray[np.complex128]  # (FINE_STEPS, Pm) unit heading
    ped_speed: FloatArray  # (FINE_STEPS, Pm)
    len_sum: FloatArray  # (F, O) summed half lengths
    wid_sum: FloatArray  # (F, O) summed half widths plus margin; -1 on the diagonal (self)
    upper: BoolArray  # (F, F) j > i
    rows: IntArray  # (F,)

    @staticmethod
    def build(routes: _Routes, f: _Followers, peds: _Pedestrians) -> _Corridor:
        F = len(f.route)
        moving = np.flatnonzero(peds.moving)
        ped_len, ped_wid = HALF_SIZE_M[ObjectType.PEDESTRIAN]
        half_len = np.concatenate([f.half_len, np.full(len(moving), ped_len)])
        half_wid = np.concatenate([f.half_wid, np.full(len(moving), ped_wid)])
        wid_sum = f.half_wid[:, None] + half_wid[None, :] + CORRIDOR_MARGIN_M
        wid_sum[np.arange(F), np.arange(F)] = -1.0
        ped_xy = peds.xy[:, moving]
        return _Corridor(
            zpoints=routes.points[:, 0] + 1j * routes.points[:, 1],
            v_safe=routes.v_safe,
            base=f.route * routes.width,
            inv_spacing=1.0 / routes.spacing[f.route],
            last=routes.count[f.route] - 2,
            lat0=f.lat0,
            lat_delta=f.lat_delta,
            lc_start=f.lc_start,
            inv_lc=1.0 / f.lc_length,
            ped_z=ped_xy[..., 0] + 1j * ped_xy[..., 1],
            ped_u=np.exp(1j * peds.heading[:, moving]),
            ped_speed=peds.speed[:, moving],
            len_sum=f.half_len[:, None] + half_len[None, :],
            wid_sum=wid_sum,
            upper=np.triu(np.ones((F, F), dtype=bool), k=1),
            rows=np.arange(F),
        )

    def leaders(
        self, s: FloatArray, speed: FloatArray, fine: int
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Nearest agent ahead in each follower's corridor.

        Args:
            s: (F,) arc lengths; speed: (F,); fine: the recorded-rate step (pedestrians).

        Returns:
            (F,) bumper gap to the leader (BIG_GAP_M when none), its speed along the
            follower's heading, and the follower's curvature speed limit.
        """
        F = len(s)
        idx = s * self.inv_spacing
        i0 = np.minimum(np.maximum(idx.astype(np.int64), 0), self.last)
        frac = idx - i0
        flat = self.base + i0
        z0 = self.zpoints[flat]
        dz = self.zpoints[flat + 1] - z0
        u = dz / np.abs(dz)  # the segment's direction
        x = np.minimum(np.maximum((s - self.lc_start) * self.inv_lc, 0.0), 1.0)
        lateral = self.lat0 + self.lat_delta * x * x * (3.0 - 2.0 * x)
        z = z0 + frac * dz + 1j * lateral * u
        back = np.conj(u)[:, None]
        rel = (np.concatenate([z, self.ped_z[fine]])[None, :] - z[:, None]) * back
        dcos = (np.concatenate([u, self.ped_u[fine]])[None, :] * back).real
        along = rel.real
        ok = (along > 0.0) & (np.abs(rel.imag) < self.wid_sum) & (dcos > HEAD_ON_COS)
        # Two followers each ahead of the other (crossing paths): the earlier one goes first.
        mine = ok[:, :F]
        mine &= ~(mine & mine.T & self.upper)
        gap = np.where(ok, along - self.len_sum, BIG_GAP_M)
        j = np.argmin(gap, axis=1)
        g = gap[self.rows, j]
        seen = g < LEADER_LOOKAHEAD_M
        o_speed = np.concatenate([speed, self.ped_speed[fine]])
        lead = seen * np.maximum(o_speed[j] * dcos[self.rows, j], 0.0)
        v_cap = self.v_safe[flat]
        return np.where(seen, g, BIG_GAP_M), lead, v_cap


def _statics(rng: np.random.Generator, road: _Road) -> tuple[FloatArray, FloatArray, StrArray]:
    """Parked vehicles and static objects beside the road: (S, T, 2), (S, T), (S,) types."""
    n_parked = int(rng.integers(*PARKED_COUNT_RANGE, endpoint=True))
    n_static = int(rng.integers(*STATIC_COUNT_RANGE, endpoint=True))
    S = n_parked + n_static
    parked = np.arange(S) < n_parked
    arm = rng.integers(len(road.arms), size=S)
    length = np.array([len(a.ref) for a in road.arms])
    first = np.concatenate([[0], np.cumsum(length)[:-1]])
    ref = np.concatenate([a.ref for a in road.arms])  # all arms' grids, one after another
    normal = np.concatenate([a.normal for a in road.arms])
    along = np.concatenate([a.heading for a in road.arms])
    u = first[arm] + (rng.random(S) * (length[arm] - 1)).astype(np.int64)
    side = np.where(rng.random(S) < 0.5, 1.0, -1.0)
    paved = np.array([a.paved_half_width for a in road.arms])[arm]
    extra = np.where(
        parked,
        PARKED_OFFSET_M + HALF_SIZE_M[ObjectType.VEHICLE][1],
        rng.uniform(*STATIC_OFFSET_RANGE_M, S),
    )
    xy = ref[u] + ((paved + extra) * side)[:, None] * normal[u]
    # Parked cars face their side's travel direction (right-hand traffic); the rest at random.
    heading = np.where(parked, along[u] + (side > 0) * np.pi, rng.uniform(-np.pi, np.pi, S))
    types = rng.choice([t.value for t in STATIC_TYPES], size=S, p=STATIC_TYPE_WEIGHTS)
    types = np.where(parked, ObjectType.VEHICLE.value, types)
    return (
        np.repeat(xy[:, None, :], TOTAL_STEPS, axis=1),
        np.repeat(heading[:, None], TOTAL_STEPS, axis=1),
        types,
    )


def _fragment_windows(
    rng: np.random.Generator, object_type: StrArray, anchored: BoolArray
) -> BoolArray:
    """(A, T) a random visible window for fragment tracks, all-True otherwise."""
    A = len(object_type)
    is_static = np.isin(object_type, [t.value for t in STATIC_TYPES])
    fragment = rng.random(A) < np.where(is_static, P_FRAGMENT_STATIC, P_FRAGMENT_DYNAMIC)
    fragment[: len(anchored)] &= ~anchored
    span = rng.integers(MIN_TRACK_STEPS, TOTAL_STEPS, size=A)
    start = (rng.random(A) * (TOTAL_STEPS - span + 1)).astype(np.int64)
    t = np.arange(TOTAL_STEPS)[None, :]
    return ((t >= start[:, None]) & (t < (start + span)[:, None])) | ~fragment[:, None]


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------


def _categories(rng: np.random.Generator, agents: _Agents) -> tuple[IntArray, int]:
    """AV2-like track categories (A,) and the focal agent's index.

    Candidates are fully observed, dynamic, moving tracks other than the AV's; those near the
    AV at the current step are SCORED, and the FOCAL track is drawn among them (vehicles
    preferred), else among all candidates, else the anchored focal seed.
    """
    valid = agents.valid
    full = valid.all(axis=1)
    step = np.linalg.norm(np.diff(agents.position, axis=1), axis=-1)
    path = (step * (valid[:, 1:] & valid[:, :-1])).sum(axis=1)
    here = agents.position[:, CURRENT_STEP]
    near = np.linalg.norm(here - here[agents.av], axis=1) <= SCORED_RADIUS_M
    mover = full & agents.dynamic & (path >= SCORED_MIN_PATH_M)
    mover[agents.av] = False
    scored = mover & near
    focal = 1  # the anchored focal seed
    for pool in (scored & agents.vehicle, scored, mover):
        if pool.any():
            focal = int(rng.choice(np.flatnonzero(pool)))
            break
    category = np.where(
        full, TrackCategory.UNSCORED_TRACK.value, TrackCategory.TRACK_FRAGMENT.value
    )
    category[scored] = TrackCategory.SCORED_TRACK.value
    category[focal] = TrackCategory.FOCAL_TRACK.value
    return category.astype(np.int64), focal


def _tracks_table(
    rng: np.random.Generator,
    agents: _Agents,
    frame: _CityFrame,
    scenario_id: str,
    city: str,
    steps: int,
) -> pl.DataFrame:
    """AV2's scenario table over the first ``steps`` steps, in city coordinates."""
    category, focal = _categories(rng, agents)
    A = len(category)
    valid = agents.valid[:, :steps]
    keep = valid.sum(axis=1) >= MIN_TRACK_STEPS
    keep[[agents.av, focal]] = True
    first_id = int(rng.integers(*TRACK_ID_RANGE))
    numbers = first_id + np.cumsum(rng.integers(1, TRACK_ID_MAX_GAP, size=A))
    names = rng.permutation(numbers).astype(str).astype(object)
    names[agents.av] = AV_TRACK_ID
    order = np.argsort(names.astype(str), kind="stable")
    order = order[keep[order]]
    agent_idx, t_idx = np.nonzero(valid[order])
    rows = order[agent_idx]
    pos = frame.points(agents.position[rows, t_idx])
    vel = frame.vectors(agents.velocity[rows, t_idx])
    heading = wrap_angle(agents.heading[rows, t_idx] + frame.theta)
    start = float(rng.integers(*START_NS_RANGE))
    map_id = int(rng.integers(*MAP_ID_RANGE))
    slice_id = str(uuid.uuid5(SYNTHETIC_NAMESPACE, f"slice/{scenario_id}"))
    n = len(rows)

    def constant(name: str, value: str) -> pl.Series:
        return pl.Series(name, [value], dtype=pl.String).new_from_index(0, n)

    counts = valid[order].sum(axis=1)

    def per_track(name: str, values: npt.NDArray[Any]) -> pl.Series:
        return pl.Series(name, _repeated_strings(values[order].tolist(), counts))

    return pl.DataFrame(
        [
            pl.Series("observed", t_idx < HISTORY_STEPS),
            per_track("track_id", names),
            per_track("object_type", agents.object_type),
            pl.Series("object_category", category[rows]),
            pl.Series("timestep", t_idx.astype(np.int64)),
            pl.Series("position_x", pos[:, 0]),
            pl.Series("position_y", pos[:, 1]),
            pl.Series("heading", heading),
            pl.Series("velocity_x", vel[:, 0]),
            pl.Series("velocity_y", vel[:, 1]),
            constant("scenario_id", scenario_id),
            pl.Series("start_timestamp", np.full(n, start)),
            pl.Series("end_timestamp", np.full(n, start + (steps - 1) * STEP_NS)),
            pl.Series("num_timestamps", np.full(n, steps, dtype=np.int64)),
            constant("focal_track_id", str(names[focal])),
            constant("city", city),
            pl.Series("map_id", np.full(n, map_id, dtype=np.uint64)),
            constant("slice_id", slice_id),
        ]
    )


def _repeated_strings(values: list[str], counts: IntArray) -> pa.Array:
    """A string array holding ``values[k]`` ``counts[k]`` times in a row, for each k."""
    encoded = [v.encode() for v in values]
    lengths = np.repeat([len(e) for e in encoded], counts)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    data = b"".join([e * int(c) for e, c in zip(encoded, counts, strict=True)])
    return pa.StringArray.from_buffers(len(lengths), pa.py_buffer(offsets), pa.py_buffer(data))


def _element_ids(rng: np.random.Generator, id_range: tuple[int, int], n: int) -> list[int]:
    """``n`` distinct increasing ids within ``id_range``."""
    first = int(rng.integers(id_range[0], id_range[1] - MAP_ID_MAX_GAP * (n + 1)))
    return (first + np.cumsum(rng.integers(1, MAP_ID_MAX_GAP, size=n))).tolist()


def _map_json(rng: np.random.Generator, road: _Road, frame: _CityFrame) -> dict[str, Any]:
    """AV2's log-map archive of the road, in city coordinates, with random element ids."""
    lanes = road.lanes
    L, C, D = len(lanes.centerline), len(road.crossings), len(road.areas)
    polylines = [
        *lanes.centerline,
        *lanes.left,
        *lanes.right,
        *road.crossings.reshape(-1, 2, 2),
        *road.areas,
    ]
    sizes = np.array([len(p) for p in polylines])
    xy = np.concatenate(polylines)
    on_ground = np.repeat(np.arange(len(polylines)) >= L, sizes)  # AV2 centerlines: z = 0
    z = on_ground * (frame.z0 + xy @ frame.slope)
    xyz = np.round(np.column_stack([frame.points(xy), z]), MAP_DECIMALS).tolist()
    points = [{"x": x, "y": y, "z": z} for x, y, z in xyz]
    bounds = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    lists = [points[a:b] for a, b in itertools.pairwise(bounds)]
    center, left, right = lists[:L], lists[L : 2 * L], lists[2 * L : 3 * L]
    edges, areas = lists[3 * L : 3 * L + 2 * C], lists[3 * L + 2 * C :]
    ids = _element_ids(rng, LANE_ID_RANGE, L)
    other = _element_ids(rng, AREA_ID_RANGE, C + D)
    successors = [[ids[j] for j in succ] for succ in lanes.successors]
    predecessors: list[list[int]] = [[] for _ in range(L)]
    for i, succ in enumerate(lanes.successors):
        for j in succ:
            predecessors[j].append(ids[i])
    left_nb = [ids[k] if k >= 0 else None for k in lanes.left_neighbor]
    right_nb = [ids[k] if k >= 0 else None for k in lanes.right_neighbor]
    lane_types = [_LANE_TYPES[k].value for k in lanes.lane_type]
    lane_segments = {
        str(ids[i]): {
            "centerline": center[i],
            "id": ids[i],
            "is_intersection": lanes.is_intersection[i],
            "lane_type": lane_types[i],
            "left_lane_boundary": left[i],
            "left_lane_mark_type": lanes.left_mark[i],
            "left_neighbor_id": left_nb[i],
            "predecessors": predecessors[i],
            "right_lane_boundary": right[i],
            "right_lane_mark_type": lanes.right_mark[i],
            "right_neighbor_id": right_nb[i],
            "successors": successors[i],
        }
        for i in range(L)
    }
    crossings = {
        str(other[k]): {"edge1": edges[2 * k], "edge2": edges[2 * k + 1], "id": other[k]}
        for k in range(C)
    }
    drivable = {
        str(other[C + k]): {"area_boundary": areas[k], "id": other[C + k]} for k in range(D)
    }
    return {
        "drivable_areas": drivable,
        "lane_segments": lane_segments,
        "pedestrian_crossings": crossings,
    }
