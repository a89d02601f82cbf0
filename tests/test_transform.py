"""The ego-centric transform (Algorithm 1) and the validation of raw scenarios.

The invariants are checked on the real AV2 sample against an independent computation: av2's
own loader for the tracks, the map JSON read with the standard library, and explicit
per-row cos/sin arithmetic in plain Python.
"""

from __future__ import annotations

import itertools
import json
import math
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario, TrackCategory
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)

from decamp.constants import (
    AV_TRACK_ID,
    CURRENT_STEP,
    HISTORY_STEPS,
    LANE_TYPE_CODE,
    OBJECT_TYPE_CODE,
    TOTAL_STEPS,
    scenario_filenames,
)
from decamp.data.av2io import LaneDrop, RejectReason, TransformError, read_scenario
from decamp.data.store import SceneRows, SceneStore
from decamp.data.transform import (
    TransformConfig,
    _as_complex,
    _as_xy,
    distance_to_polylines,
    resample_polylines,
    transform_scenario_dir,
    transform_scene,
    transform_split,
)
from decamp.geometry import wrap_angle

TOL = 1e-4
LANE_POINTS = 20
SCORED = {TrackCategory.SCORED_TRACK, TrackCategory.FOCAL_TRACK}


# --------------------------------------------------------------------------- helpers
def sample_files(sample_dir: Path) -> tuple[Path, Path]:
    parquet, map_json = scenario_filenames(sample_dir.name)
    return sample_dir / parquet, sample_dir / map_json


def write_copy(
    split_dir: Path,
    scenario_id: str,
    frame: pl.DataFrame,
    map_data: dict[str, Any],
) -> Path:
    """A scenario dir under a new id (the scenario_id column rewritten to match)."""
    out = split_dir / scenario_id
    out.mkdir(parents=True)
    parquet, map_json = scenario_filenames(scenario_id)
    if "scenario_id" in frame.columns and frame.schema["scenario_id"] == pl.String:
        frame = frame.with_columns(pl.lit(scenario_id).alias("scenario_id"))
    frame.write_parquet(out / parquet)
    (out / map_json).write_text(json.dumps(map_data))
    return out


@pytest.fixture(scope="module")
def sample_frame(sample_dir: Path) -> pl.DataFrame:
    return pl.read_parquet(sample_files(sample_dir)[0])


@pytest.fixture(scope="module")
def sample_map(sample_dir: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(sample_files(sample_dir)[1].read_text())
    return data


@pytest.fixture(scope="module")
def av2_scenario(sample_dir: Path) -> ArgoverseScenario:
    return load_argoverse_scenario_parquet(sample_files(sample_dir)[0])


def av_pose(scenario: ArgoverseScenario) -> tuple[float, float, float]:
    av = next(t for t in scenario.tracks if t.track_id == AV_TRACK_ID)
    state = next(s for s in av.object_states if s.timestep == CURRENT_STEP)
    return state.position[0], state.position[1], state.heading


def to_ego(x: float, y: float, ox: float, oy: float, theta: float) -> tuple[float, float]:
    """Algorithm 1 by hand: (p − o) · R(θ), R = [[c, −s], [s, c]], row vector."""
    c, s = math.cos(theta), math.sin(theta)
    dx, dy = x - ox, y - oy
    return dx * c + dy * s, -dx * s + dy * c


def angle_gap(a: float, b: float) -> float:
    return abs(math.atan2(math.sin(a - b), math.cos(a - b)))


def resample_one(points: list[tuple[float, float]], count: int) -> np.ndarray:
    """Independent arc-length resampling of one polyline (loop over points)."""
    cum = [0.0]
    for (x0, y0), (x1, y1) in itertools.pairwise(points):
        cum.append(cum[-1] + math.hypot(x1 - x0, y1 - y0))
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    targets = np.linspace(0.0, cum[-1], count)
    return np.stack([np.interp(targets, cum, xs), np.interp(targets, cum, ys)], axis=1)


def xy(points: list[dict[str, float]]) -> list[tuple[float, float]]:
    return [(p["x"], p["y"]) for p in points]


# --------------------------------------------------------------------------- Algorithm 1
def test_av_is_at_the_origin_with_heading_zero(sample_dir: Path, av2_scenario: Any) -> None:
    scene = transform_scenario_dir(sample_dir)
    ox, oy, theta = av_pose(av2_scenario)
    assert scene.track_id[0] == AV_TRACK_ID
    assert scene.valid[0, CURRENT_STEP]
    np.testing.assert_allclose(scene.position[0, CURRENT_STEP], [0.0, 0.0], atol=TOL)
    assert abs(scene.heading[0, CURRENT_STEP]) < TOL
    np.testing.assert_allclose(scene.origin[0], [ox, oy], rtol=0, atol=1e-9)
    assert scene.theta[0] == pytest.approx(theta, abs=1e-12)
    assert scene.origin.dtype == np.float64 and scene.theta.dtype == np.float64


def test_every_track_matches_a_by_hand_algorithm_1(sample_dir: Path, av2_scenario: Any) -> None:
    scene = transform_scenario_dir(sample_dir)
    ox, oy, theta = av_pose(av2_scenario)
    tracks = {t.track_id: t for t in av2_scenario.tracks}
    c, s = math.cos(theta), math.sin(theta)
    for row, track_id in enumerate(scene.track_id):
        track = tracks[track_id]
        expected_valid = np.zeros(TOTAL_STEPS, bool)
        for state in track.object_states:
            t = state.timestep
            expected_valid[t] = True
            ex, ey = to_ego(state.position[0], state.position[1], ox, oy, theta)
            vx, vy = state.velocity
            assert scene.position[row, t, 0] == pytest.approx(ex, abs=TOL)
            assert scene.position[row, t, 1] == pytest.approx(ey, abs=TOL)
            assert scene.velocity[row, t, 0] == pytest.approx(vx * c + vy * s, abs=TOL)
            assert scene.velocity[row, t, 1] == pytest.approx(-vx * s + vy * c, abs=TOL)
            assert angle_gap(float(scene.heading[row, t]), state.heading - theta) < TOL
            assert -math.pi < scene.heading[row, t] <= math.pi
        np.testing.assert_array_equal(scene.valid[row], expected_valid, err_msg=track_id)
        assert not scene.position[row, ~expected_valid].any()
        assert not scene.heading[row, ~expected_valid].any()
        assert scene.type[row] == OBJECT_TYPE_CODE[track.object_type.value]
        assert scene.category[row] == track.category.value


def test_a_rigid_motion_of_the_city_frame_changes_nothing_in_the_ego_frame(
    sample_dir: Path, sample_frame: pl.DataFrame, sample_map: dict[str, Any], tmp_path: Path
) -> None:
    angle, shift = 2.4, (1234.5, -678.9)
    c, s = math.cos(angle), math.sin(angle)

    def move(x: Any, y: Any) -> tuple[Any, Any]:
        return c * x - s * y + shift[0], s * x + c * y + shift[1]

    px, py = move(pl.col("position_x"), pl.col("position_y"))
    vx, vy = (
        c * pl.col("velocity_x") - s * pl.col("velocity_y"),
        s * pl.col("velocity_x") + c * pl.col("velocity_y"),
    )
    frame = sample_frame.with_columns(
        position_x=px,
        position_y=py,
        velocity_x=vx,
        velocity_y=vy,
        heading=pl.col("heading") + angle,
    )
    moved_map = json.loads(json.dumps(sample_map))
    for lane in moved_map["lane_segments"].values():
        for key in ("centerline", "left_lane_boundary", "right_lane_boundary"):
            for p in lane[key]:
                p["x"], p["y"] = move(p["x"], p["y"])
    moved = transform_scenario_dir(write_copy(tmp_path, sample_dir.name, frame, moved_map))
    base = transform_scenario_dir(sample_dir)
    assert moved.track_id == base.track_id
    np.testing.assert_array_equal(moved.valid, base.valid)
    np.testing.assert_allclose(moved.position, base.position, atol=1e-3)
    np.testing.assert_allclose(moved.velocity, base.velocity, atol=1e-4)
    gap = np.abs(np.angle(np.exp(1j * (moved.heading - base.heading))))
    assert gap.max() < 1e-4
    np.testing.assert_allclose(moved.lane_points, base.lane_points, atol=1e-3)
    np.testing.assert_allclose(moved.lane_width, base.lane_width, atol=1e-4)


# --------------------------------------------------------------------------- selection
@pytest.mark.parametrize("radius", [150.0, 30.0, 5.0], ids=["r150", "r30", "r5"])
def test_agent_selection_and_row_order(sample_dir: Path, av2_scenario: Any, radius: float) -> None:
    scene = transform_scene(read_scenario(sample_dir), TransformConfig(radius=radius))
    ox, oy, _ = av_pose(av2_scenario)
    expected = set()
    for track in av2_scenario.tracks:
        at_current = [s for s in track.object_states if s.timestep == CURRENT_STEP]
        near = (
            bool(at_current)
            and math.hypot(at_current[0].position[0] - ox, at_current[0].position[1] - oy) <= radius
        )
        if (
            near
            or track.category in SCORED
            or track.track_id in (AV_TRACK_ID, av2_scenario.focal_track_id)
        ):
            expected.add(track.track_id)
    assert set(scene.track_id) == expected
    focal = av2_scenario.focal_track_id
    assert scene.track_id[:2] == [AV_TRACK_ID, focal]
    assert scene.track_id[2:] == sorted(expected - {AV_TRACK_ID, focal})
    assert scene.focal_row[0] == 1
    assert len(scene.track_id) == scene.num_agents[0] == scene.position.shape[0]


def test_scored_and_focal_are_kept_even_far_away_and_unobserved(
    sample_dir: Path, sample_frame: pl.DataFrame, sample_map: dict[str, Any], tmp_path: Path
) -> None:
    focal = sample_frame["focal_track_id"][0]
    # The focal track loses its current-step row and is moved 1 km away.
    frame = sample_frame.filter(
        ~((pl.col("track_id") == focal) & (pl.col("timestep") == CURRENT_STEP))
    ).with_columns(
        position_x=pl.when(pl.col("track_id") == focal)
        .then(pl.col("position_x") + 1000.0)
        .otherwise(pl.col("position_x"))
    )
    scene = transform_scenario_dir(write_copy(tmp_path, sample_dir.name, frame, sample_map))
    assert scene.track_id[1] == focal
    assert not scene.valid[1, CURRENT_STEP]
    scored = set(
        sample_frame.filter(pl.col("object_category") == TrackCategory.SCORED_TRACK.value)[
            "track_id"
        ]
    )
    assert scored <= set(scene.track_id)


def test_a_scene_with_no_other_agent_is_valid(
    sample_dir: Path, sample_frame: pl.DataFrame, sample_map: dict[str, Any], tmp_path: Path
) -> None:
    focal = sample_frame["focal_track_id"][0]
    frame = sample_frame.filter(pl.col("track_id").is_in([AV_TRACK_ID, focal]))
    scene = transform_scenario_dir(write_copy(tmp_path, sample_dir.name, frame, sample_map))
    assert scene.track_id == [AV_TRACK_ID, focal]


def _segment_distance(
    px: float, py: float, a: tuple[float, float], b: tuple[float, float]
) -> float:
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


@pytest.mark.parametrize("distance", [0.3, 1.0, 3.0], ids=["d0.3", "d1", "d3"])
def test_drop_offroad_drops_exactly_the_far_unprotected_agents(
    sample_dir: Path, av2_scenario: Any, sample_map: dict[str, Any], distance: float
) -> None:
    raw = read_scenario(sample_dir)
    kept_all = transform_scene(raw, TransformConfig())
    kept = transform_scene(raw, TransformConfig(drop_offroad=True, offroad_distance=distance))
    segments = [
        (a, b)
        for lane in sample_map["lane_segments"].values()
        for a, b in zip(xy(lane["centerline"])[:-1], xy(lane["centerline"])[1:], strict=True)
    ]
    tracks = {t.track_id: t for t in av2_scenario.tracks}
    expected = []
    for track_id in kept_all.track_id:
        track = tracks[track_id]
        protected = track.category in SCORED or track_id in (
            AV_TRACK_ID,
            av2_scenario.focal_track_id,
        )
        if not protected:
            state = next(s for s in track.object_states if s.timestep == CURRENT_STEP)
            nearest = min(_segment_distance(*state.position, a, b) for a, b in segments)
            if nearest > distance:
                continue
        expected.append(track_id)
    assert kept.track_id == expected
    assert len(expected) < len(kept_all.track_id)  # the case actually drops someone


# --------------------------------------------------------------------------- lanes
@pytest.mark.parametrize("radius", [150.0, 40.0], ids=["r150", "r40"])
def test_lanes_match_an_independent_resampling(
    sample_dir: Path, sample_map: dict[str, Any], av2_scenario: Any, radius: float
) -> None:
    scene = transform_scene(read_scenario(sample_dir), TransformConfig(radius=radius))
    ox, oy, theta = av_pose(av2_scenario)
    lanes = sorted(
        (
            lane
            for lane in sample_map["lane_segments"].values()
            if min(math.hypot(x - ox, y - oy) for x, y in xy(lane["centerline"])) <= radius
        ),
        key=lambda lane: lane["id"],
    )
    assert 0 < len(lanes) == scene.num_lanes[0] == scene.lane_points.shape[0]
    for row, lane in enumerate(lanes):
        city = resample_one(xy(lane["centerline"]), LANE_POINTS)
        ego = np.array([to_ego(x, y, ox, oy, theta) for x, y in city])
        np.testing.assert_allclose(scene.lane_points[row], ego, atol=TOL, err_msg=str(lane["id"]))
        left = resample_one(xy(lane["left_lane_boundary"]), LANE_POINTS)
        right = resample_one(xy(lane["right_lane_boundary"]), LANE_POINTS)
        width = float(np.mean(np.hypot(*(left - right).T)))
        assert scene.lane_width[row] == pytest.approx(width, abs=TOL)
        assert scene.lane_type[row] == LANE_TYPE_CODE[lane["lane_type"]]
        assert scene.lane_intersection[row] == lane["is_intersection"]


def test_resample_polylines_by_hand() -> None:
    points = np.array(
        [[0, 0], [2, 0], [2, 2], [0, 0], [0, 0], [3, 4], [1, 1], [1, 1]], dtype=np.float64
    )
    lengths = np.array([3, 3, 2])
    out = resample_polylines(points, lengths, 5)
    # L of length 4: every 1 m; a duplicated start point then a 5 m segment; zero length.
    np.testing.assert_allclose(out[0], [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]])
    np.testing.assert_allclose(out[1], [[0, 0], [0.75, 1], [1.5, 2], [2.25, 3], [3, 4]])
    np.testing.assert_allclose(out[2], np.ones((5, 2)))
    assert resample_polylines(np.zeros((0, 2)), np.zeros(0, np.int64), 5).shape == (0, 5, 2)


def test_resample_polylines_matches_a_per_polyline_loop() -> None:
    rng = np.random.default_rng(0)
    lengths = rng.integers(2, 30, size=40)
    points = np.cumsum(rng.normal(size=(int(lengths.sum()), 2)), axis=0)
    out = resample_polylines(points, lengths, 11)
    starts = np.cumsum(lengths) - lengths
    for i, (s, n) in enumerate(zip(starts, lengths, strict=True)):
        expected = resample_one([tuple(p) for p in points[s : s + n]], 11)
        np.testing.assert_allclose(out[i], expected, atol=1e-9)


def test_distance_to_polylines_by_hand() -> None:
    points = np.array([[0, 0], [10, 0], [20, 5], [20, 5], [30, 5]], dtype=np.float64)
    lengths = np.array([2, 3])  # (0,0)-(10,0) | (20,5)-(20,5)-(30,5); no (10,0)-(20,5) segment
    query = np.array([[5, 3], [15, 0], [25, 6], [-4, -3]], dtype=np.float64)
    expected = [3.0, math.hypot(5, 0), 1.0, 5.0]
    np.testing.assert_allclose(distance_to_polylines(query, points, lengths), expected)


# --------------------------------------------------------------------------- test split
def test_test_split_scenes_keep_the_full_step_layout(
    sample_dir: Path, sample_frame: pl.DataFrame, sample_map: dict[str, Any], tmp_path: Path
) -> None:
    history = sample_frame.filter(pl.col("timestep") < HISTORY_STEPS)
    scene = transform_scenario_dir(write_copy(tmp_path, sample_dir.name, history, sample_map))
    full = transform_scenario_dir(sample_dir)
    assert scene.position.shape[1:] == (TOTAL_STEPS, 2)
    assert not scene.valid[:, HISTORY_STEPS:].any()
    assert not scene.position[:, HISTORY_STEPS:].any()
    # Same rows whenever the same tracks are kept (future-only tracks disappear).
    rows = [full.track_id.index(t) for t in scene.track_id]
    np.testing.assert_array_equal(
        scene.position[:, :HISTORY_STEPS], full.position[rows, :HISTORY_STEPS]
    )


# --------------------------------------------------------------------------- bad input
Frame = pl.DataFrame
Map = dict[str, Any]


def _first_lane(m: Map) -> dict[str, Any]:
    return next(iter(m["lane_segments"].values()))


def _drop_rows(expr: pl.Expr) -> Callable[[Frame], Frame]:
    return lambda f: f.filter(~expr)


def _set_one(column: str, value: Any, row: int = 0) -> Callable[[Frame], Frame]:
    def change(f: Frame) -> Frame:
        idx = pl.int_range(pl.len())
        return f.with_columns(
            pl.when(idx == row).then(pl.lit(value)).otherwise(pl.col(column)).alias(column)
        )

    return change


def _cast(column: str, dtype: Any) -> Callable[[Frame], Frame]:
    return lambda f: f.with_columns(pl.col(column).cast(dtype))


def _shift_map(m: Map) -> Map:
    for lane in m["lane_segments"].values():
        for key in ("centerline", "left_lane_boundary", "right_lane_boundary"):
            for p in lane[key]:
                p["x"] += 10_000.0
    return m


def _set_lane(key: str, value: Any) -> Callable[[Map], Map]:
    def change(m: Map) -> Map:
        _first_lane(m)[key] = value
        return m

    return change


def _every_lane(m: Map, key: str, value: Any) -> Map:
    for lane in m["lane_segments"].values():
        lane[key] = value
    return m


def _drop_lane_key(key: str) -> Callable[[Map], Map]:
    def change(m: Map) -> Map:
        del _first_lane(m)[key]
        return m

    return change


FOCAL = "138951"  # the sample's focal track
AV_NOW = (pl.col("track_id") == AV_TRACK_ID) & (pl.col("timestep") == CURRENT_STEP)


def bad(
    case_id: str, reason: str, *, frame: Any = None, map_: Any = None, file: str | None = None
) -> tuple[str, str, Any, Any, Any]:
    """One broken copy of the sample: (id, expected reason, frame / map / file change)."""
    return (case_id, reason, frame, map_, file)


R = RejectReason
D = LaneDrop
#: Namespace of the scenario ids of the broken copies (scenario ids are UUIDs).
CASE_NAMESPACE = uuid.UUID("6b1c5d2e-0d9a-4b7e-8f00-decab0000010")


def case_scenario_id(case_id: str) -> str:
    return str(uuid.uuid5(CASE_NAMESPACE, case_id))


BAD_CASES: list[tuple[str, str, Any, Any, Any]] = [
    bad("missing-parquet", R.MISSING_PARQUET, file="rm-parquet"),
    bad("truncated-parquet", R.UNREADABLE_PARQUET, file="truncate-parquet"),
    bad("garbage-parquet", R.UNREADABLE_PARQUET, file="garbage-parquet"),
    bad("missing-map", R.MISSING_MAP, file="rm-map"),
    bad("truncated-map", R.UNPARSABLE_MAP, file="truncate-map"),
    bad("map-no-lane-segments", R.MALFORMED_MAP, map_=lambda m: {"x": 1}),
    bad("map-a-list", R.MALFORMED_MAP, map_=lambda m: [m]),
    bad(
        "every-lane-degenerate", R.NO_USABLE_LANES, map_=lambda m: _every_lane(m, "centerline", [])
    ),
    bad("no-lane-in-radius", R.NO_LANES_IN_RADIUS, map_=_shift_map),
    bad("no-lane-at-all", R.NO_LANES_IN_RADIUS, map_=lambda m: {**m, "lane_segments": {}}),
    bad("missing-heading", R.MISSING_COLUMNS, frame=lambda f: f.drop("heading")),
    bad("text-position", R.WRONG_DTYPE, frame=_cast("position_x", pl.String)),
    bad("float-timestep", R.WRONG_DTYPE, frame=_cast("timestep", pl.Float64)),
    bad("null-track-id", R.NULL_VALUES, frame=_set_one("track_id", None)),
    bad("null-position", R.NON_FINITE, frame=_set_one("position_y", None)),
    bad("two-cities", R.INCONSISTENT_METADATA, frame=_set_one("city", "pittsburgh")),
    bad("foreign-scenario-id", R.INCONSISTENT_METADATA, file="foreign-id"),
    bad("no-av", R.NO_AV, frame=_drop_rows(pl.col("track_id") == AV_TRACK_ID)),
    bad("empty-table", R.NO_AV, frame=lambda f: f.head(0)),
    bad("av-not-at-current-step", R.AV_NOT_OBSERVED, frame=_drop_rows(AV_NOW)),
    bad("no-focal-rows", R.NO_FOCAL, frame=_drop_rows(pl.col("track_id") == FOCAL)),
    bad("nan-position", R.NON_FINITE, frame=_set_one("position_x", float("nan"), row=100)),
    bad("inf-heading", R.NON_FINITE, frame=_set_one("heading", float("inf"), row=7)),
    bad("nan-velocity", R.NON_FINITE, frame=_set_one("velocity_y", float("nan"), row=3)),
    bad("duplicate-row", R.DUPLICATE_ROWS, frame=lambda f: pl.concat([f, f.tail(1)])),
    bad("timestep-110", R.TIMESTEP_OUT_OF_RANGE, frame=_set_one("timestep", TOTAL_STEPS, row=5)),
    bad("timestep-negative", R.TIMESTEP_OUT_OF_RANGE, frame=_set_one("timestep", -1, row=5)),
    bad("unknown-object-type", R.UNKNOWN_OBJECT_TYPE, frame=_set_one("object_type", "spaceship")),
    bad("unknown-category", R.UNKNOWN_CATEGORY, frame=_set_one("object_category", 7)),
    bad("type-changes-in-track", R.INCONSISTENT_TRACK, frame=_set_one("object_type", "bus", row=1)),
]

#: One bad lane segment (the map's first): dropped from the scene, which is kept.
DROP_CASES: list[tuple[str, str, Any]] = [
    ("lane-without-centerline", D.MISSING_FIELD, _drop_lane_key("centerline")),
    ("lane-point-without-y", D.MISSING_FIELD, _set_lane("centerline", [{"x": 1.0}] * 3)),
    ("lane-one-point", D.TOO_FEW_POINTS, _set_lane("centerline", [{"x": 1.0, "y": 2.0}])),
    ("lane-text-x", D.BAD_VALUE, _set_lane("centerline", [{"x": "a", "y": 2.0}] * 2)),
    ("lane-unknown-type", D.UNKNOWN_LANE_TYPE, _set_lane("lane_type", "HOVERCRAFT")),
]


def write_bad_case(
    split_dir: Path,
    case_id: str,
    frame_change: Any,
    map_change: Any,
    file_change: Any,
    frame: pl.DataFrame,
    map_data: Map,
) -> Path:
    f = frame_change(frame) if frame_change else frame
    m = map_change(json.loads(json.dumps(map_data))) if map_change else map_data
    scenario_id = case_scenario_id(case_id)
    out = write_copy(split_dir, scenario_id, f, m)
    parquet, map_json = (out / n for n in scenario_filenames(scenario_id))
    if file_change == "rm-parquet":
        parquet.unlink()
    elif file_change == "truncate-parquet":
        parquet.write_bytes(parquet.read_bytes()[: parquet.stat().st_size // 2])
    elif file_change == "garbage-parquet":
        parquet.write_bytes(b"this is not parquet")
    elif file_change == "rm-map":
        map_json.unlink()
    elif file_change == "truncate-map":
        map_json.write_text(map_json.read_text()[:1000])
    elif file_change == "foreign-id":
        f.with_columns(pl.lit("someone-else").alias("scenario_id")).write_parquet(parquet)
    return out


@pytest.mark.parametrize(
    ("case_id", "reason", "frame_change", "map_change", "file_change"),
    BAD_CASES,
    ids=[c[0] for c in BAD_CASES],
)
def test_bad_input_is_rejected_with_its_reason(
    tmp_path: Path,
    sample_frame: pl.DataFrame,
    sample_map: Map,
    case_id: str,
    reason: str,
    frame_change: Any,
    map_change: Any,
    file_change: Any,
) -> None:
    out = write_bad_case(
        tmp_path, case_id, frame_change, map_change, file_change, sample_frame, sample_map
    )
    with pytest.raises(TransformError) as info:
        transform_scenario_dir(out)
    err = info.value
    assert (err.scenario_id, err.reason) == (out.name, reason)
    assert err.detail and "\n" not in str(err)
    assert out.name in str(err)


def test_a_split_with_bad_scenarios_finishes_and_lists_every_reject(
    tmp_path: Path, sample_dir: Path, sample_frame: pl.DataFrame, sample_map: Map
) -> None:
    raw = tmp_path / "raw"
    write_copy(raw, sample_dir.name, sample_frame, sample_map)
    for case_id, _, frame_change, map_change, file_change in BAD_CASES:
        write_bad_case(
            raw, case_id, frame_change, map_change, file_change, sample_frame, sample_map
        )
    for case_id, _, map_change in DROP_CASES:
        write_bad_case(raw, case_id, None, map_change, None, sample_frame, sample_map)
    out = tmp_path / "scenes"
    summary = transform_split(raw, out, split="train", chunk_scenes=4, shard_chunks=2)
    assert (summary.scenes, summary.rejects) == (1 + len(DROP_CASES), len(BAD_CASES))
    expected_reasons: dict[str, int] = {}
    for case in BAD_CASES:
        expected_reasons[case[1]] = expected_reasons.get(case[1], 0) + 1
    assert summary.rejects_by_reason == expected_reasons
    store = SceneStore(out)
    rejects = store.rejects_table()
    assert dict(zip(rejects["scenario_id"], rejects["reason"], strict=True)) == {
        case_scenario_id(c[0]): c[1] for c in BAD_CASES
    }
    assert rejects["scenario_id"].to_list() == sorted(rejects["scenario_id"])
    assert rejects["detail"].str.len_chars().min() > 0
    assert store.summary()["rejects_by_reason"] == expected_reasons
    kept = sorted([sample_dir.name, *(case_scenario_id(c[0]) for c in DROP_CASES)])
    assert store.scenes_table()["scenario_id"].to_list() == kept
    dropped = store.dropped_lanes_table()
    assert dict(zip(dropped["scenario_id"], dropped["reason"], strict=True)) == {
        case_scenario_id(c[0]): c[1] for c in DROP_CASES
    }
    expected_drops: dict[str, int] = {}
    for case in DROP_CASES:
        expected_drops[case[1]] = expected_drops.get(case[1], 0) + 1
    assert summary.dropped_lanes_by_reason == store.summary()["dropped_lanes_by_reason"]
    assert summary.dropped_lanes_by_reason == expected_drops
    assert store.summary()["dropped_lanes"] == summary.dropped_lanes == len(DROP_CASES)
    assert f"{len(DROP_CASES)} lane segments dropped (" in summary.line()


@pytest.mark.parametrize(
    ("case_id", "reason", "map_change"), DROP_CASES, ids=[c[0] for c in DROP_CASES]
)
def test_one_bad_lane_segment_is_dropped_and_the_scene_kept(
    tmp_path: Path,
    sample_frame: pl.DataFrame,
    sample_map: Map,
    case_id: str,
    reason: str,
    map_change: Any,
) -> None:
    out = write_bad_case(tmp_path, case_id, None, map_change, None, sample_frame, sample_map)
    raw = read_scenario(out)
    first_key, first = next(iter(sample_map["lane_segments"].items()))
    (drop,) = raw.lanes.dropped
    assert drop.reason == reason and drop.detail
    assert drop.lane_id in (first["id"], None)
    # the same scene as from the map without that segment
    rest = {k: v for k, v in sample_map["lane_segments"].items() if k != first_key}
    without = write_copy(tmp_path / "without", out.name, sample_frame, {"lane_segments": rest})
    got, expected = transform_scene(raw), transform_scenario_dir(without)
    assert got.num_lanes[0] == expected.num_lanes[0] > 0
    for name in ("lane_points", "lane_width", "lane_type", "lane_intersection", "position"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)


def test_strict_raises_on_the_first_bad_scenario_and_writes_nothing(
    tmp_path: Path, sample_dir: Path, sample_frame: pl.DataFrame, sample_map: Map
) -> None:
    raw = tmp_path / "raw"
    write_copy(raw, sample_dir.name, sample_frame, sample_map)
    cases = {c[0]: c for c in BAD_CASES}
    for name in ("no-av", "duplicate-row"):
        case_id, _, frame_change, map_change, file_change = cases[name]
        write_bad_case(
            raw, case_id, frame_change, map_change, file_change, sample_frame, sample_map
        )
    # scenarios go in sorted id order
    expected_first = min(case_scenario_id("no-av"), case_scenario_id("duplicate-row"))
    out = tmp_path / "scenes"
    with pytest.raises(TransformError) as info:
        transform_split(raw, out, split="train", strict=True)
    assert info.value.scenario_id == expected_first
    assert not out.exists()
    assert not list(tmp_path.glob("scenes.tmp-*"))


def test_missing_raw_dir_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="raw split dir"):
        transform_split(tmp_path / "nope", tmp_path / "out", split="train")


def test_transform_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="radius"):
        TransformConfig(radius=0.0)
    with pytest.raises(ValueError, match="lane_points"):
        TransformConfig(lane_points=1)


def test_scene_rows_concat_of_nothing_is_empty() -> None:
    empty = SceneRows.concat([], LANE_POINTS)
    assert empty.num_scenes == 0
    assert empty.position.shape == (0, TOTAL_STEPS, 2)
    assert empty.lane_points.shape == (0, LANE_POINTS, 2)


def test_wrap_angle_is_the_mod_formula_bit_for_bit() -> None:
    """Only the angles outside [0, 2π) after the shift go through np.mod: the same bits."""
    rng = np.random.default_rng(0)
    edges = [0.0, -0.0, math.pi, -math.pi, 2 * math.pi, -2 * math.pi, 3 * math.pi, 1e300, 5e-324]
    edges += [np.nextafter(math.pi, 0), np.nextafter(-math.pi, 0), np.nextafter(math.pi, 4)]
    edges += [np.inf, -np.inf, np.nan]
    cases = [np.array(edges), rng.normal(size=1000) * 4, rng.uniform(-1e6, 1e6, 1000)]
    cases += [(rng.normal(size=100) * 4).astype(np.float32), np.array(edges[:6], np.float32)]
    with np.errstate(invalid="ignore"):
        for angles in cases + [c[::3] for c in cases] + [c.reshape(-1, 1) for c in cases]:
            expected = np.pi - np.mod(np.pi - angles, 2.0 * np.pi)
            got = wrap_angle(angles)
            assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes()
        for angle in [*edges, 7, np.float32(7.5)]:
            expected = np.pi - np.mod(np.pi - np.asarray(angle), 2.0 * np.pi)
            assert np.asarray(wrap_angle(angle)).tobytes() == np.asarray(expected).tobytes()


def test_points_as_complex_numbers_are_the_same_bytes() -> None:
    rng = np.random.default_rng(0)
    table = rng.normal(size=(50, 5))  # (R, 5) as read_tracks stacks its columns
    for xy in (table[:, 0:2], table[:, 3:5], rng.normal(size=(7, 3, 2)), table[:, [4, 1]].T.T):
        z = _as_complex(xy)
        assert z.shape == xy.shape[:-1]
        np.testing.assert_array_equal(z.real, xy[..., 0])
        np.testing.assert_array_equal(z.imag, xy[..., 1])
        assert _as_xy(z).tobytes() == np.ascontiguousarray(xy).tobytes()
        assert _as_xy(z.astype(np.complex64)).tobytes() == xy.astype(np.float32).tobytes()
    assert np.shares_memory(_as_complex(table[:, 3:5]), table)  # a view, no copy
