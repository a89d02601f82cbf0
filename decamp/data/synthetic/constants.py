"""Every number the synthetic generator draws from: AV2's format, the road network, agents.

One source for each choice; the modules of :mod:`decamp.data.synthetic` import them from here.
Ranges are ``(low, high)`` for ``rng.uniform`` / ``rng.integers``; ``P_*`` are probabilities.
"""

from __future__ import annotations

import uuid

import numpy as np
import pyarrow as pa

from decamp.constants import DT, TOTAL_STEPS, LaneType, ObjectType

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
#: Track positions (m) and velocities (m/s) are written to 0.1 mm (mm/s), headings to 1 µrad.
#: The simulation's transcendental functions (sin, cos, arctan2, exp) take the CPU's SIMD
#: kernels, which differ by one ulp between CPUs (AVX-512 against AVX2: 1–2 % of the values,
#: by up to 5e-13 m); rounding far above that makes the written bytes the same on every CPU.
#: A value still lands on the other side of a rounding midpoint with probability ~ulp/quantum
#: (~5e-9 for a differing position): ~0.01 values in the default's 6,100 scenes.
TRACK_DECIMALS = 4
HEADING_DECIMALS = 6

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

#: AV2 lane types of the lane codes ``VEHICLE_LANE``, ``BIKE_LANE``, ``BUS_LANE``.
LANE_TYPES = (LaneType.VEHICLE, LaneType.BIKE, LaneType.BUS)
VEHICLE_LANE, BIKE_LANE, BUS_LANE = range(len(LANE_TYPES))
