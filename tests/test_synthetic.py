"""Synthetic scenarios: AV2's files and types exactly, av2's own loaders, determinism, and
driving-like content (kinematics, lanes, categories) on a handful of scenarios."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl
import pyarrow.parquet as pq
import pytest
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.lane_segment import LaneMarkType, LaneType
from av2.map.map_api import ArgoverseStaticMap

from decamp.constants import (
    AV_TRACK_ID,
    CURRENT_STEP,
    DT,
    HISTORY_STEPS,
    SPLITS,
    TOTAL_STEPS,
    scenario_filenames,
)
from decamp.data.synthetic import (
    AV2_CITY_NAMES,
    SCORED_MIN_PATH_M,
    SCORED_RADIUS_M,
    STATIC_TYPES,
    SyntheticScenario,
    generate_scenario,
    synthetic_scenario_id,
    write_scenario,
    write_synthetic_split,
)
from decamp.data.synthetic.constants import TRACK_DECIMALS
from tests.conftest import SAMPLE_DIR, SAMPLE_ID

SEED = 3
COUNTS = {"train": 3, "val": 2, "test": 2}
CASES = [(split, i) for split in SPLITS for i in range(COUNTS[split])]
CASE_IDS = [f"{split}-{i}" for split, i in CASES]
FUTURE_CASES = [(s, i) for s, i in CASES if s != "test"]
FUTURE_IDS = [f"{s}-{i}" for s, i in FUTURE_CASES]
#: Scenarios drawn (not written) for statistics over many scenes.
STATS_COUNT = 16

MAX_VEHICLE_SPEED = 35.0  # m/s
MAX_LONG_ACCEL = 10.0  # m/s², |d speed / dt|
MAX_HEADING_ERROR = 0.3  # rad, heading vs direction of displacement
MOVING_SPEED = 1.0  # m/s
MAX_LANE_DISTANCE = 2.5  # m from the nearest centerline
MAX_MIDLINE_ERROR = 0.3  # m, av2's boundary midline vs the JSON centerline
MAP_RADIUS = 150.0  # m: lanes lie within about this of the AV
TURN_ANGLE = 0.5  # rad of heading change over the future: a turn
VEHICLE_TYPES = (ObjectType.VEHICLE.value, ObjectType.BUS.value, ObjectType.MOTORCYCLIST.value)

SAMPLE_PARQUET = SAMPLE_DIR / scenario_filenames(SAMPLE_ID)[0]
SAMPLE_MAP = SAMPLE_DIR / scenario_filenames(SAMPLE_ID)[1]
needs_sample = pytest.mark.usefixtures("sample_dir")


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A raw root with COUNTS scenarios of each split, written by write_synthetic_split."""
    base = tmp_path_factory.mktemp("raw")
    for split in SPLITS:
        write_synthetic_split(base / split, split, COUNTS[split], SEED)
    return base


def _files(root: Path, split: str, index: int) -> tuple[Path, Path]:
    sid = synthetic_scenario_id(SEED, split, index)
    parquet, map_json = scenario_filenames(sid)
    return root / split / sid / parquet, root / split / sid / map_json


def _tracks(root: Path, split: str, index: int) -> pl.DataFrame:
    return pl.read_parquet(_files(root, split, index)[0])


def _map(root: Path, split: str, index: int) -> dict[str, Any]:
    return json.loads(_files(root, split, index)[1].read_text())


def _xy(points: list[dict[str, float]]) -> npt.NDArray[np.float64]:
    return np.array([[p["x"], p["y"]] for p in points])


# ---------------------------------------------------------------------------------------------
# Files and formats
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_av2_layout_and_loaders(root: Path, split: str, index: int) -> None:
    sid = synthetic_scenario_id(SEED, split, index)
    parquet, map_path = _files(root, split, index)
    assert sorted(p.name for p in parquet.parent.iterdir()) == sorted(scenario_filenames(sid))
    scenario = load_argoverse_scenario_parquet(parquet)
    steps = HISTORY_STEPS if split == "test" else TOTAL_STEPS
    assert scenario.scenario_id == sid
    assert scenario.city_name in AV2_CITY_NAMES
    assert len(scenario.timestamps_ns) == steps
    assert np.allclose(np.diff(scenario.timestamps_ns), DT * 1e9)
    assert scenario.focal_track_id in {t.track_id for t in scenario.tracks}
    static_map = ArgoverseStaticMap.from_json(map_path)
    assert static_map.log_id == sid
    assert static_map.vector_lane_segments and static_map.vector_drivable_areas
    assert static_map.vector_pedestrian_crossings


@needs_sample
@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_table_types_equal_the_real_sample(root: Path, split: str, index: int) -> None:
    parquet = _files(root, split, index)[0]
    assert pl.read_parquet(parquet).schema == pl.read_parquet(SAMPLE_PARQUET).schema
    ours, real = pq.read_schema(parquet), pq.read_schema(SAMPLE_PARQUET)
    assert ours.remove_metadata().equals(real.remove_metadata())
    ours_pq, real_pq = pq.ParquetFile(parquet).schema, pq.ParquetFile(SAMPLE_PARQUET).schema
    physical = [(c.name, c.physical_type, str(c.logical_type)) for c in ours_pq]
    assert physical == [(c.name, c.physical_type, str(c.logical_type)) for c in real_pq]


@needs_sample
@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_map_keys_equal_the_real_sample(root: Path, split: str, index: int) -> None:
    ours, real = _map(root, split, index), json.loads(SAMPLE_MAP.read_text())
    assert list(ours) == list(real)
    for layer in real:
        (real_element,) = list(real[layer].values())[:1]
        for key, element in ours[layer].items():
            assert set(element) == set(real_element), layer
            assert key == str(element["id"]) and isinstance(element["id"], int)
    lane_types = {lane["lane_type"] for lane in ours["lane_segments"].values()}
    assert lane_types <= {LaneType.VEHICLE.value, LaneType.BIKE.value, LaneType.BUS.value}
    marks = {m.value for m in LaneMarkType}
    for lane in ours["lane_segments"].values():
        assert {lane["left_lane_mark_type"], lane["right_lane_mark_type"]} <= marks
        for polyline in ("centerline", "left_lane_boundary", "right_lane_boundary"):
            assert len(lane[polyline]) >= 2
            assert all(set(p) == {"x", "y", "z"} for p in lane[polyline])


# ---------------------------------------------------------------------------------------------
# Determinism and the public API
# ---------------------------------------------------------------------------------------------


def test_same_triple_same_bytes(root: Path, tmp_path: Path) -> None:
    again = write_scenario(generate_scenario(SEED, "val", 1), tmp_path)
    for written in _files(root, "val", 1):
        assert (again / written.name).read_bytes() == written.read_bytes()


def test_different_triples_differ() -> None:
    triples = [(SEED, "train", 0), (SEED, "train", 1), (SEED, "val", 0), (SEED + 1, "train", 0)]
    ids = [synthetic_scenario_id(*t) for t in triples]
    assert len(set(ids)) == len(ids)
    assert all(str(uuid.UUID(sid)) == sid for sid in ids)
    tables = [generate_scenario(*t).tracks for t in triples]
    positions = [t["position_x"].to_numpy()[:10] for t in tables]
    assert all(not np.array_equal(a, b) for a, b in itertools.pairwise(positions))


def test_map_bytes_do_not_depend_on_orjson(root: Path) -> None:
    orjson = pytest.importorskip("orjson")
    for split, index in CASES:
        map_json = _map(root, split, index)
        assert orjson.dumps(map_json) == json.dumps(map_json, separators=(",", ":")).encode()
        assert _files(root, split, index)[1].read_bytes() == orjson.dumps(map_json)


def test_write_split_returns_ids_in_order(tmp_path: Path) -> None:
    seen: list[str] = []
    ids = write_synthetic_split(tmp_path, "train", 3, SEED + 5, on_written=seen.append)
    assert ids == seen == [synthetic_scenario_id(SEED + 5, "train", i) for i in range(3)]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(ids)
    leftovers = [p for p in tmp_path.rglob("*") if p.name.startswith(".")]
    assert leftovers == []
    assert write_synthetic_split(tmp_path / "none", "val", 0, SEED) == []


#: sha256 of each split's content of one kind in the ``root`` fixture (SEED, COUNTS), over the
#: sorted relative paths (see :func:`_split_hash`): the JSON files' bytes, which decamp writes
#: itself, and the Parquet files' decoded content, which is what decamp controls of them (the
#: Parquet schema as written, then every column's values in order). The Parquet bytes also
#: carry what the writing library chooses (its version string in the footer, page layout,
#: compression), which the lock (requirements/) pins and a lock upgrade may change without a
#: changed value; the committed dvc.lock's raw hashes say when it did. Computed from the
#: generator with the tracks written to TRACK_DECIMALS, the same on every CPU (see
#: test_written_bytes_do_not_depend_on_the_simd_kernels). A change that alters a written value
#: fails here and must update these knowingly.
SPLIT_HASHES = {
    ("train", "parquet"): "46287d43cee7c8515aecb54e76a286290a9aaf8870c0443da3687053f672aa2f",
    ("train", "json"): "be886c6e936c603736741f249ec4fb1004372b540e2099abf74dd9bbcd36a6a1",
    ("val", "parquet"): "0600d7ce993f80ae477d9b3a3abd975392edcfc8fe6a5f0af404a4d06158785f",
    ("val", "json"): "4ccc7e27a921c584c77d01032fc80aa41b56cf5558247231ed06f3a24d3ddfb0",
    ("test", "parquet"): "272be0ce9cf36ad3867e8810e0b9ef9240d9145460e3d18664048c1a8b158a47",
    ("test", "json"): "0436d4af96ab1209bcbb248e468e1030e651b399fa691b149e44819517b2b479",
}


def _parquet_content(path: Path) -> bytes:
    """A Parquet file's Parquet schema and decoded columns, as bytes: the same for the same
    written table whatever the writing library's version string, page layout or codec."""
    file = pq.ParquetFile(path)
    schema = [
        (c.path, c.physical_type, str(c.logical_type), c.max_definition_level)
        for c in (file.schema.column(i) for i in range(len(file.schema)))
    ]
    table = file.read()
    columns = {name: table.column(name).to_pylist() for name in table.column_names}
    return json.dumps([schema, str(table.schema), columns]).encode()


def _split_hash(split_dir: Path, suffix: str, content: bool = True) -> str:
    """sha256 over the sorted relative paths and contents of ``split_dir``'s ``*.<suffix>``:
    a Parquet file's decoded content (:func:`_parquet_content`) unless ``content`` is False,
    then its bytes; any other file's bytes."""
    digest = hashlib.sha256()
    for path in sorted(split_dir.rglob(f"*.{suffix}")):
        digest.update(path.relative_to(split_dir).as_posix().encode() + b"\0")
        data = _parquet_content(path) if content and suffix == "parquet" else path.read_bytes()
        digest.update(data + b"\0")
    return digest.hexdigest()


def _dispatched_simd() -> list[str]:
    """numpy's SIMD targets above its baseline that this CPU runs (e.g. X86_V3, X86_V4)."""
    from numpy._core import _multiarray_umath as umath

    features: dict[str, bool] = umath.__cpu_features__
    return [t for t in umath.__cpu_dispatch__ if features.get(t)]


def test_written_bytes_do_not_depend_on_the_simd_kernels(tmp_path: Path) -> None:
    """The same scenarios written by a process limited to numpy's baseline kernels (as on an
    older CPU) are the same bytes: the simulation's sin/cos/arctan2 differ by an ulp between
    kernels, which the written precision (TRACK_DECIMALS) rounds away. Without the rounding
    1-2 % of the track values differed here in every scenario."""
    simd = _dispatched_simd()
    if not simd:
        pytest.skip("this CPU runs numpy's baseline kernels only: nothing to switch off")
    here, baseline = tmp_path / "here", tmp_path / "baseline"
    count = 3
    script = (
        "import sys; from pathlib import Path; "
        "from decamp.data.synthetic import write_synthetic_split; "
        f"[write_synthetic_split(Path(sys.argv[1]) / s, s, {count}, {SEED}) for s in {SPLITS!r}]"
    )
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(simd)}
    subprocess.run([sys.executable, "-c", script, str(baseline)], env=env, check=True)
    for split in SPLITS:
        write_synthetic_split(here / split, split, count, SEED)
        for suffix in ("parquet", "json"):
            same = _split_hash(here / split, suffix, content=False) == _split_hash(
                baseline / split, suffix, content=False
            )
            assert same, (
                f"synthetic {split} split, *.{suffix}: different bytes with {simd} switched off"
            )


@pytest.mark.parametrize(
    ("split", "suffix"), list(SPLIT_HASHES), ids=[f"{s}-{k}" for s, k in SPLIT_HASHES]
)
def test_written_content_is_unchanged(root: Path, split: str, suffix: str) -> None:
    files = sorted((root / split).rglob(f"*.{suffix}"))
    assert len(files) == COUNTS[split]
    assert _split_hash(root / split, suffix) == SPLIT_HASHES[split, suffix]


def test_workers_write_the_same_bytes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two processes, chunks of 2: the same ids in index order and the same files."""
    monkeypatch.setattr("decamp.data.synthetic.writer.SYNTHETIC_CHUNK", 2)  # the parent cuts chunks
    one = write_synthetic_split(tmp_path / "one", "train", 5, SEED + 2)
    seen: list[str] = []
    two = write_synthetic_split(tmp_path / "two", "train", 5, SEED + 2, seen.append, workers=2)
    assert one == two == seen
    for sid in one:
        for a in sorted((tmp_path / "one" / sid).iterdir()):
            assert (tmp_path / "two" / sid / a.name).read_bytes() == a.read_bytes()
    with pytest.raises(ValueError, match="workers must be >= 1"):
        write_synthetic_split(tmp_path / "x", "train", 1, 0, workers=0)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: generate_scenario(0, "training", 0), "split must be one of"),
        (lambda: synthetic_scenario_id(0, "TEST", 0), "split must be one of"),
        (lambda: generate_scenario(-1, "train", 0), "seed must be >= 0"),
        (lambda: generate_scenario(0, "val", -2), "index must be >= 0"),
        (lambda: write_synthetic_split(Path("unused"), "test", -1, 0), "count must be >= 0"),
    ],
    ids=["bad-split", "upper-case-split", "negative-seed", "negative-index", "negative-count"],
)
def test_bad_arguments_raise(call: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


def test_scenario_object_matches_files(root: Path) -> None:
    scenario = generate_scenario(SEED, "train", 2)
    assert isinstance(scenario, SyntheticScenario)
    assert scenario.tracks.equals(_tracks(root, "train", 2))
    assert scenario.map_json == _map(root, "train", 2)
    assert scenario.city == scenario.tracks["city"][0]


# ---------------------------------------------------------------------------------------------
# Tracks: time steps, the AV, categories
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_time_steps_and_observed(root: Path, split: str, index: int) -> None:
    tracks = _tracks(root, split, index)
    steps = HISTORY_STEPS if split == "test" else TOTAL_STEPS
    assert tracks["num_timestamps"].unique().to_list() == [steps]
    assert tracks["timestep"].min() == 0 and tracks["timestep"].max() == steps - 1
    assert tracks["observed"].to_list() == (tracks["timestep"] < HISTORY_STEPS).to_list()
    assert tracks.select("track_id", "timestep").is_unique().all()
    assert tracks.equals(tracks.sort("track_id", "timestep"))
    spans = tracks.group_by("track_id").agg(
        n=pl.len(), lo=pl.col("timestep").min(), hi=pl.col("timestep").max()
    )
    assert (spans["hi"] - spans["lo"] + 1 == spans["n"]).all()  # contiguous
    per_track = tracks.group_by("track_id").agg(pl.col("object_type", "object_category").n_unique())
    assert (per_track["object_type"] == 1).all() and (per_track["object_category"] == 1).all()
    heading = tracks["heading"].to_numpy()
    assert np.all((heading > -np.pi) & (heading <= np.pi))


@needs_sample
@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_av_and_focal_tracks(root: Path, split: str, index: int) -> None:
    tracks = _tracks(root, split, index)
    steps = tracks["num_timestamps"][0]
    av = tracks.filter(pl.col("track_id") == AV_TRACK_ID)
    assert av.filter(pl.col("timestep") == CURRENT_STEP)["observed"].to_list() == [True]
    real_av = pl.read_parquet(SAMPLE_PARQUET).filter(pl.col("track_id") == AV_TRACK_ID)
    assert av["object_category"][0] == real_av["object_category"][0]
    assert av["object_type"][0] == real_av["object_type"][0]
    focal = tracks.filter(pl.col("object_category") == TrackCategory.FOCAL_TRACK.value)
    assert focal["track_id"].n_unique() == 1
    assert focal["track_id"][0] == tracks["focal_track_id"][0] != AV_TRACK_ID
    assert focal["timestep"].to_list() == list(range(steps))


@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_categories_follow_the_rules(root: Path, split: str, index: int) -> None:
    tracks = _tracks(root, split, index)
    steps = tracks["num_timestamps"][0]
    per_track = tracks.group_by("track_id").agg(
        pl.len().alias("n"), pl.col("object_category").first(), pl.col("object_type").first()
    )
    scored = per_track.filter(
        pl.col("object_category").is_in(
            [TrackCategory.SCORED_TRACK.value, TrackCategory.FOCAL_TRACK.value]
        )
    )
    assert (scored["n"] == steps).all()
    assert not scored["object_type"].is_in([t.value for t in STATIC_TYPES]).any()
    fragments = per_track.filter(pl.col("object_category") == TrackCategory.TRACK_FRAGMENT.value)
    if split != "test":  # test files are cut to the history: a fragment may fill all of it
        assert (fragments["n"] < steps).all()
    now = tracks.filter(pl.col("timestep") == CURRENT_STEP)
    av_xy = now.filter(pl.col("track_id") == AV_TRACK_ID).select("position_x", "position_y")
    scored_now = now.filter(pl.col("object_category") == TrackCategory.SCORED_TRACK.value)
    distance = np.linalg.norm(
        scored_now.select("position_x", "position_y").to_numpy() - av_xy.to_numpy(), axis=1
    )
    assert np.all(distance <= SCORED_RADIUS_M + 1e-6)
    if split != "test":  # the whole path is known: scored tracks move
        paths = (
            tracks.filter(pl.col("track_id").is_in(scored["track_id"].implode()))
            .group_by("track_id")
            .agg((pl.col("position_x").diff() ** 2 + pl.col("position_y").diff() ** 2).sqrt().sum())
        )
        assert (paths["position_x"] >= SCORED_MIN_PATH_M).all()


# ---------------------------------------------------------------------------------------------
# Kinematics
# ---------------------------------------------------------------------------------------------


def _lane_segments_xy(map_json: dict[str, Any]) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
    """(S, 2) starts and (S, 2) ends of every centerline segment."""
    lines = [_xy(lane["centerline"]) for lane in map_json["lane_segments"].values()]
    return np.concatenate([c[:-1] for c in lines]), np.concatenate([c[1:] for c in lines])


def _distance_to_lanes(points: npt.NDArray[Any], map_json: dict[str, Any]) -> npt.NDArray[Any]:
    """(N,) distance of each point to the nearest centerline."""
    a, b = _lane_segments_xy(map_json)
    ab = b - a
    t = np.einsum("nsk,sk->ns", points[:, None] - a[None], ab) / np.einsum("sk,sk->s", ab, ab)
    nearest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - nearest, axis=-1).min(axis=1)


@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_vehicle_kinematics_are_plausible(root: Path, split: str, index: int) -> None:
    tracks = _tracks(root, split, index).filter(pl.col("object_type").is_in(VEHICLE_TYPES))
    map_json = _map(root, split, index)
    moving_points = []
    for (track_id,), track in tracks.group_by(["track_id"]):
        xy = track.select("position_x", "position_y").to_numpy()
        vel = track.select("velocity_x", "velocity_y").to_numpy()
        speed = np.linalg.norm(vel, axis=1)
        assert np.all(speed <= MAX_VEHICLE_SPEED), track_id
        if len(xy) < 3:
            continue
        # velocity = d position / dt (central differences inside the track), to the written
        # precision q: each position within q / 2, the velocity within q / 2
        q = 10.0**-TRACK_DECIMALS
        tol = q / (2 * DT) + q / 2 + 1e-9
        assert np.allclose(vel[1:-1], (xy[2:] - xy[:-2]) / (2 * DT), rtol=0, atol=tol), track_id
        assert np.all(np.abs(np.diff(speed)) / DT <= MAX_LONG_ACCEL), track_id
        step = np.diff(xy, axis=0)
        moving = np.linalg.norm(step, axis=1) / DT > MOVING_SPEED
        direction = np.arctan2(step[moving, 1], step[moving, 0])
        error = np.angle(np.exp(1j * (direction - track["heading"].to_numpy()[:-1][moving])))
        assert np.all(np.abs(error) <= MAX_HEADING_ERROR), track_id
        moving_points.append(xy[:-1][moving])
    points = np.concatenate(moving_points)
    assert len(points) > 0
    assert _distance_to_lanes(points, map_json).max() <= MAX_LANE_DISTANCE


@pytest.mark.parametrize(("split", "index"), FUTURE_CASES, ids=FUTURE_IDS)
def test_static_objects_stand_still(root: Path, split: str, index: int) -> None:
    tracks = _tracks(root, split, index)
    static = tracks.filter(pl.col("object_type").is_in([t.value for t in STATIC_TYPES]))
    spread = static.group_by("track_id").agg(
        pl.col("position_x").max() - pl.col("position_x").min(),
        pl.col("position_y").max() - pl.col("position_y").min(),
    )
    assert (spread["position_x"] < 1e-6).all() and (spread["position_y"] < 1e-6).all()


# ---------------------------------------------------------------------------------------------
# Map: lane graph
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_lane_graph_is_consistent(root: Path, split: str, index: int) -> None:
    lanes = _map(root, split, index)["lane_segments"]
    by_id = {lane["id"]: lane for lane in lanes.values()}
    for lane_id, lane in by_id.items():
        for succ in lane["successors"]:
            assert lane_id in by_id[succ]["predecessors"]
        for pred in lane["predecessors"]:
            assert lane_id in by_id[pred]["successors"]
        if lane["right_neighbor_id"] is not None:
            assert by_id[lane["right_neighbor_id"]]["left_neighbor_id"] == lane_id
        if lane["left_neighbor_id"] is not None:
            assert by_id[lane["left_neighbor_id"]]["right_neighbor_id"] == lane_id
    # A choice of ways at the intersection: some lane leads into several connectors.
    assert max(len(lane["successors"]) for lane in by_id.values()) >= 2
    assert any(lane["is_intersection"] for lane in by_id.values())


@pytest.mark.parametrize(("split", "index"), CASES, ids=CASE_IDS)
def test_boundaries_enclose_the_centerline(root: Path, split: str, index: int) -> None:
    path = _files(root, split, index)[1]
    static_map = ArgoverseStaticMap.from_json(path)
    lanes = json.loads(path.read_text())["lane_segments"]
    for lane_id, lane in static_map.vector_lane_segments.items():
        midline = static_map.get_lane_segment_centerline(lane_id)[:, :2]
        distance = _distance_to_lanes(midline, {"lane_segments": {"x": lanes[str(lane_id)]}})
        assert distance.max() <= MAX_MIDLINE_ERROR, lane_id
        assert lane.is_intersection == lanes[str(lane_id)]["is_intersection"]


# ---------------------------------------------------------------------------------------------
# Statistics over many scenes
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def many() -> list[SyntheticScenario]:
    return [generate_scenario(SEED, "train", i) for i in range(STATS_COUNT)]


def test_scenes_are_town_sized(many: list[SyntheticScenario]) -> None:
    agents = np.array([s.tracks["track_id"].n_unique() for s in many])
    lanes = np.array([len(s.map_json["lane_segments"]) for s in many])
    assert 10 <= agents.mean() <= 40 and agents.min() >= 5
    assert 30 <= lanes.mean() <= 80 and lanes.min() >= 15
    for s in many:
        av = s.tracks.filter(pl.col("track_id") == AV_TRACK_ID, pl.col("timestep") == CURRENT_STEP)
        centre = av.select("position_x", "position_y").to_numpy()
        a, b = _lane_segments_xy(s.map_json)
        assert np.linalg.norm(np.concatenate([a, b]) - centre, axis=1).max() <= MAP_RADIUS


def test_scenes_hold_every_kind_of_agent(many: list[SyntheticScenario]) -> None:
    tracks = pl.concat([s.tracks for s in many])
    types = set(tracks["object_type"].unique().to_list())
    assert {
        ObjectType.VEHICLE.value,
        ObjectType.PEDESTRIAN.value,
        ObjectType.CYCLIST.value,
    } <= types
    assert types & {t.value for t in STATIC_TYPES}
    categories = set(tracks["object_category"].unique().to_list())
    assert categories == {c.value for c in TrackCategory}


def test_focal_futures_both_turn_and_go_straight(many: list[SyntheticScenario]) -> None:
    turns = []
    for s in many:
        focal = s.tracks.filter(pl.col("track_id") == s.tracks["focal_track_id"][0])
        heading = focal["heading"].to_numpy()
        turns.append(abs(np.angle(np.exp(1j * (heading[-1] - heading[CURRENT_STEP])))))
    turns_arr = np.array(turns)
    assert (turns_arr > TURN_ANGLE).any() and (turns_arr < TURN_ANGLE).any()


def test_city_frames_vary(many: list[SyntheticScenario]) -> None:
    now = pl.concat(
        [
            s.tracks.filter(pl.col("track_id") == AV_TRACK_ID, pl.col("timestep") == CURRENT_STEP)
            for s in many
        ]
    )
    xy = now.select("position_x", "position_y").to_numpy()
    assert np.ptp(xy, axis=0).min() > 100.0  # offsets of hundreds of metres
    heading = now["heading"].to_numpy()
    assert np.ptp(heading) > np.pi / 2  # rotations
    assert len(set(s.city for s in many)) > 1
