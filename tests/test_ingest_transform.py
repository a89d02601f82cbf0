"""Ingest at scale loses nothing: every entry of a raw split dir is a scene or a reject with its
reason, and one bad lane segment costs that segment, not the scene.

Everything here is built from the real AV2 sample, copied and then broken (as the transform
tests do), beyond the reasons those tests hold: odd directory entries (files, broken links,
link loops, FIFOs, non-UTF-8 and non-id names, unreadable directories and files), odd values
(integer overflow, absurd coordinates) and degenerate or malformed lane segments, plus seeded
byte-level corruption of both files.
"""

from __future__ import annotations

import copy
import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest

from decamp.constants import scenario_filenames
from decamp.data import av2io
from decamp.data import transform as transform_module
from decamp.data.av2io import (
    MAX_ABS_VALUE,
    LaneDrop,
    RejectReason,
    TransformError,
    check_entry,
    display_name,
    read_lanes,
    read_scenario,
)
from decamp.data.store import SceneStore
from decamp.data.transform import (
    list_entries,
    list_scenarios,
    transform_scenario_dir,
    transform_scene,
    transform_split,
)

Map = dict[str, Any]
R, D = RejectReason, LaneDrop
NAMESPACE = uuid.UUID("0b5e8a3c-6f1d-4c2a-9e77-decab0000020")
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
#: Scenario ids in the CSR store are sorted; bytes of both runs must match file for file.
CHUNK, SHARD = 2, 2


def sid(case: str) -> str:
    """The scenario id of one case (a UUID, like AV2's)."""
    return str(uuid.uuid5(NAMESPACE, case))


@pytest.fixture(scope="module")
def frame(sample_dir: Path) -> pl.DataFrame:
    return pl.read_parquet(sample_dir / scenario_filenames(sample_dir.name)[0])


@pytest.fixture(scope="module")
def lanes_map(sample_dir: Path) -> Map:
    data: Map = json.loads((sample_dir / scenario_filenames(sample_dir.name)[1]).read_text())
    return data


def write(split: Path, scenario_id: str, frame: pl.DataFrame, data: Map | str) -> Path:
    """A copy of the sample as ``scenario_id`` (its scenario_id column rewritten)."""
    out = split / scenario_id
    out.mkdir(parents=True)
    parquet, archive = scenario_filenames(scenario_id)
    frame.with_columns(pl.lit(scenario_id).alias("scenario_id")).write_parquet(out / parquet)
    (out / archive).write_text(data if isinstance(data, str) else json.dumps(data))
    return out


def reason_of(path: Path) -> str:
    with pytest.raises(TransformError) as info:
        read_scenario(path)
    assert info.value.detail and "\n" not in str(info.value)
    return info.value.reason


# --------------------------------------------------------------------------- directory entries
def _file_entry(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (split / name).write_text("a file where a scenario directory belongs")


def _broken_link(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (split / name).symlink_to(split / "nothing-here", target_is_directory=True)


def _link_loop(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (split / name).symlink_to(split / name)


def _link_to_file(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    target = split.parent / "a-file"
    target.write_text("x")
    (split / name).symlink_to(target)


def _fifo(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    os.mkfifo(split / name)


def _empty_dir(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (split / name).mkdir()


def _only_parquet(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (write(split, name, frame, data) / scenario_filenames(name)[1]).unlink()


def _only_map(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (write(split, name, frame, data) / scenario_filenames(name)[0]).unlink()


def _files_misnamed(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    out = write(split, name, frame, data)
    for file in scenario_filenames(name):
        (out / file).rename(out / file.upper())


def _parquet_is_dir(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    parquet = write(split, name, frame, data) / scenario_filenames(name)[0]
    parquet.unlink()
    parquet.mkdir()


def _parquet_is_fifo(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    parquet = write(split, name, frame, data) / scenario_filenames(name)[0]
    parquet.unlink()
    os.mkfifo(parquet)  # never opened: opening a FIFO would hang the run


def _map_is_broken_link(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    archive = write(split, name, frame, data) / scenario_filenames(name)[1]
    archive.unlink()
    archive.symlink_to(split / "gone.json")


def _empty_parquet(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (write(split, name, frame, data) / scenario_filenames(name)[0]).write_bytes(b"")


def _empty_map(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    (write(split, name, frame, data) / scenario_filenames(name)[1]).write_bytes(b"")


def _map_null(split: Path, name: str, frame: pl.DataFrame, data: Map) -> None:
    write(split, name, frame, "null")


Maker = Callable[[Path, str, pl.DataFrame, Map], None]
#: (case, entry name or None for the case's scenario id, maker, reason)
ENTRY_CASES: list[tuple[str, str | None, Maker, str]] = [
    ("file", None, _file_entry, R.NOT_A_DIRECTORY),
    ("broken-link", None, _broken_link, R.BROKEN_LINK),
    ("link-loop", None, _link_loop, R.BROKEN_LINK),
    ("link-to-file", None, _link_to_file, R.NOT_A_DIRECTORY),
    ("fifo", None, _fifo, R.NOT_A_DIRECTORY),
    ("empty-dir", None, _empty_dir, R.MISSING_PARQUET),
    ("only-parquet", None, _only_parquet, R.MISSING_MAP),
    ("only-map", None, _only_map, R.MISSING_PARQUET),
    ("files-misnamed", None, _files_misnamed, R.MISSING_PARQUET),
    ("parquet-is-dir", None, _parquet_is_dir, R.MISSING_PARQUET),
    ("parquet-is-fifo", None, _parquet_is_fifo, R.MISSING_PARQUET),
    ("map-is-broken-link", None, _map_is_broken_link, R.MISSING_MAP),
    ("empty-parquet", None, _empty_parquet, R.UNREADABLE_PARQUET),
    ("empty-map", None, _empty_map, R.UNPARSABLE_MAP),
    ("map-null", None, _map_null, R.MALFORMED_MAP),
    ("not-an-id", "scene-0001", _empty_dir, R.BAD_SCENARIO_ID),
    ("hidden", ".partial", _empty_dir, R.BAD_SCENARIO_ID),
    ("hidden-file", ".DS_Store", _file_entry, R.BAD_SCENARIO_ID),
    ("upper-case-id", sid("upper").upper(), _empty_dir, R.BAD_SCENARIO_ID),
    ("id-with-space", sid("space") + " ", _empty_dir, R.BAD_SCENARIO_ID),
    ("newline-name", "bad\nname", _empty_dir, R.BAD_SCENARIO_ID),
    ("file-not-an-id", "notes.txt", _file_entry, R.BAD_SCENARIO_ID),
]


def _entry_name(case: str, name: str | None) -> str:
    return sid(case) if name is None else name


@pytest.mark.parametrize(
    ("case", "name", "maker", "reason"), ENTRY_CASES, ids=[c[0] for c in ENTRY_CASES]
)
def test_an_odd_entry_is_rejected_with_its_reason(
    tmp_path: Path,
    frame: pl.DataFrame,
    lanes_map: Map,
    case: str,
    name: str | None,
    maker: Maker,
    reason: str,
) -> None:
    split = tmp_path / "raw"
    split.mkdir()
    entry = _entry_name(case, name)
    maker(split, entry, frame, lanes_map)
    assert reason_of(split / entry) == reason


def test_every_entry_is_a_scene_or_a_reject_for_any_worker_count(
    tmp_path: Path, sample_dir: Path, frame: pl.DataFrame, lanes_map: Map
) -> None:
    split = tmp_path / "raw"
    write(split, sample_dir.name, frame, lanes_map)
    for case, name, maker, _ in ENTRY_CASES:
        maker(split, _entry_name(case, name), frame, lanes_map)
    odd = os.fsdecode(b"caf\xe9-not-utf8")  # a name that is not UTF-8 at all
    os.mkdir(os.path.join(os.fsencode(split), os.fsencode(odd)))
    entries = list_entries(split)
    assert len(entries) == len(ENTRY_CASES) + 2
    assert list_scenarios(split) == sorted(
        e for e in entries if av2io.is_scenario_id(e) and (split / e).is_dir()
    )

    stores = []
    for workers in (1, 2):
        out = tmp_path / f"scenes-{workers}"
        summary = transform_split(
            split, out, split="train", chunk_scenes=CHUNK, shard_chunks=SHARD, workers=workers
        )
        assert (summary.scenes, summary.rejects) == (1, len(entries) - 1)
        stores.append(out)
    store = SceneStore(stores[0])
    rejects = store.rejects_table()
    expected = {display_name(_entry_name(c, n)): str(r) for c, n, _, r in ENTRY_CASES}
    expected[display_name(odd)] = R.BAD_SCENARIO_ID
    assert dict(zip(rejects["scenario_id"], rejects["reason"], strict=True)) == expected
    assert all(text.isprintable() for text in rejects["scenario_id"].to_list())
    assert rejects["detail"].str.len_chars().min() > 0
    assert store.scenes_table()["scenario_id"].to_list() == [sample_dir.name]

    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}

    assert files(stores[0]) == files(stores[1])


# --------------------------------------------------------------------------- permissions
class _Denied:
    """Makes one path raise PermissionError as if its mode denied us (we may run as root)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, target: Path, what: str) -> None:
        self.target = str(target)
        if what == "scandir":
            real_scandir = os.scandir

            def scandir(path: Any = ".") -> Any:
                if isinstance(path, (str, os.PathLike)) and os.fspath(path) == self.target:
                    raise PermissionError(13, "Permission denied", self.target)
                return real_scandir(path)

            monkeypatch.setattr(av2io.os, "scandir", scandir)
        else:  # the open() of the file (av2io reads it with os.open / os.read)
            real_open = os.open

            def open_(path: Any, flags: int, *args: Any, **kwargs: Any) -> int:
                if isinstance(path, (str, os.PathLike)) and os.fspath(path) == self.target:
                    raise PermissionError(13, "Permission denied", self.target)
                return real_open(path, flags, *args, **kwargs)

            monkeypatch.setattr(av2io.os, "open", open_)


@pytest.mark.parametrize(
    ("what", "file", "reason"),
    [
        ("scandir", None, R.UNREADABLE_DIR),
        ("read", 0, R.UNREADABLE_PARQUET),
        ("read", 1, R.UNREADABLE_MAP),
    ],
    ids=["directory", "parquet", "map"],
)
def test_permission_denied_is_a_reject(
    tmp_path: Path,
    sample_dir: Path,
    frame: pl.DataFrame,
    lanes_map: Map,
    monkeypatch: pytest.MonkeyPatch,
    what: str,
    file: int | None,
    reason: str,
) -> None:
    split = tmp_path / "raw"
    write(split, sample_dir.name, frame, lanes_map)
    bad = write(split, sid(f"denied-{what}-{file}"), frame, lanes_map)
    target = bad if file is None else bad / scenario_filenames(bad.name)[file]
    _Denied(monkeypatch, target, what)
    summary = transform_split(split, tmp_path / "scenes", split="train")
    assert (summary.scenes, summary.rejects_by_reason) == (1, {reason: 1})
    (detail,) = SceneStore(tmp_path / "scenes").rejects_table()["detail"]
    assert "Permission denied" in detail


@pytest.mark.skipif(IS_ROOT, reason="root reads whatever the mode says")
@pytest.mark.parametrize(("mode", "reason"), [(0o000, R.UNREADABLE_DIR), (0o300, R.UNREADABLE_DIR)])
def test_a_real_unreadable_directory_is_a_reject(
    tmp_path: Path, frame: pl.DataFrame, lanes_map: Map, mode: int, reason: str
) -> None:
    bad = write(tmp_path / "raw", sid("mode"), frame, lanes_map)
    bad.chmod(mode)
    try:
        assert reason_of(bad) == reason
    finally:
        bad.chmod(0o755)


@pytest.mark.skipif(IS_ROOT, reason="root reads whatever the mode says")
def test_a_real_unreadable_map_is_a_reject(
    tmp_path: Path, frame: pl.DataFrame, lanes_map: Map
) -> None:
    bad = write(tmp_path / "raw", sid("mode-map"), frame, lanes_map)
    (bad / scenario_filenames(bad.name)[1]).chmod(0o000)
    assert reason_of(bad) == R.UNREADABLE_MAP


def test_an_oversized_file_is_never_read(
    tmp_path: Path, frame: pl.DataFrame, lanes_map: Map, monkeypatch: pytest.MonkeyPatch
) -> None:
    bad = write(tmp_path / "raw", sid("big"), frame, lanes_map)
    size = (bad / scenario_filenames(bad.name)[0]).stat().st_size
    monkeypatch.setattr(av2io, "MAX_SCENARIO_FILE_BYTES", size - 1)
    assert reason_of(bad) == R.UNREADABLE_PARQUET


def test_an_unlistable_split_dir_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    split = tmp_path / "raw"
    split.mkdir()
    real_scandir = os.scandir

    def scandir(path: Any = ".") -> Any:
        if isinstance(path, (str, os.PathLike)) and os.fspath(path) == str(split):
            raise PermissionError(13, "Permission denied", str(split))
        return real_scandir(path)

    monkeypatch.setattr(transform_module.os, "scandir", scandir)
    with pytest.raises(FileNotFoundError, match="cannot be listed"):
        transform_split(split, tmp_path / "out", split="train")


# --------------------------------------------------------------------------- values
def _set_row(column: str, value: Any, row: int = 0) -> Callable[[pl.DataFrame], pl.DataFrame]:
    def change(f: pl.DataFrame) -> pl.DataFrame:
        at = pl.int_range(pl.len()) == row
        return f.with_columns(
            pl.when(at).then(pl.lit(value)).otherwise(pl.col(column)).alias(column)
        )

    return change


def _u64_overflow(column: str) -> Callable[[pl.DataFrame], pl.DataFrame]:
    def change(f: pl.DataFrame) -> pl.DataFrame:
        big = pl.lit(2**63 + 5, dtype=pl.UInt64)
        first = pl.int_range(pl.len()) == 0
        value = pl.when(first).then(big).otherwise(pl.col(column).cast(pl.UInt64))
        return f.with_columns(value.alias(column))

    return change


VALUE_CASES = [
    ("timestep-u64-overflow", _u64_overflow("timestep"), R.TIMESTEP_OUT_OF_RANGE),
    ("category-u64-overflow", _u64_overflow("object_category"), R.UNKNOWN_CATEGORY),
    ("position-absurd", _set_row("position_x", MAX_ABS_VALUE * 10, row=200), R.VALUE_OUT_OF_RANGE),
    ("position-1e300", _set_row("position_y", 1e300, row=3), R.VALUE_OUT_OF_RANGE),
    ("velocity-absurd", _set_row("velocity_x", -MAX_ABS_VALUE * 2, row=9), R.VALUE_OUT_OF_RANGE),
]


@pytest.mark.parametrize(("case", "change", "reason"), VALUE_CASES, ids=[c[0] for c in VALUE_CASES])
def test_odd_values_are_rejected_not_raised(
    tmp_path: Path,
    frame: pl.DataFrame,
    lanes_map: Map,
    case: str,
    change: Callable[[pl.DataFrame], pl.DataFrame],
    reason: str,
) -> None:
    assert reason_of(write(tmp_path, sid(case), change(frame), lanes_map)) == reason


def test_a_huge_finite_heading_is_fine(tmp_path: Path, frame: pl.DataFrame, lanes_map: Map) -> None:
    scene = transform_scenario_dir(
        write(tmp_path, sid("heading"), _set_row("heading", 1e12, 5)(frame), lanes_map)
    )
    assert np.isfinite(scene.heading).all() and (np.abs(scene.heading) <= np.pi).all()


# --------------------------------------------------------------------------- lane segments
def _first(m: Map) -> Map:
    lane: Map = next(iter(m["lane_segments"].values()))
    return lane


def _lane(key: str, value: Any) -> Callable[[Map], None]:
    return lambda m: _first(m).__setitem__(key, value)


def _point(i: int, key: str, value: Any, polyline: str = "centerline") -> Callable[[Map], None]:
    return lambda m: _first(m)[polyline][i].__setitem__(key, value)


def _all_points_equal(polyline: str) -> Callable[[Map], None]:
    def change(m: Map) -> None:
        pts = _first(m)[polyline]
        _first(m)[polyline] = [dict(pts[0]) for _ in pts]

    return change


def _repeat_first(count: int) -> Callable[[Map], None]:
    return lambda m: _first(m).__setitem__("centerline", [_first(m)["centerline"][0]] * count)


def _not_a_dict(m: Map) -> None:
    key = next(iter(m["lane_segments"]))
    m["lane_segments"][key] = [1, 2, 3]


def _duplicate_id(m: Map) -> None:
    first = _first(m)
    second_key = list(m["lane_segments"])[1]
    m["lane_segments"][second_key]["id"] = first["id"]


#: (case, change of the map, reason, lanes dropped: the first or the first two)
LANE_CASES: list[tuple[str, Callable[[Map], None], str, int]] = [
    ("no-lane-type", lambda m: _first(m).pop("lane_type"), D.MISSING_FIELD, 1),
    ("no-left-boundary", lambda m: _first(m).pop("left_lane_boundary"), D.MISSING_FIELD, 1),
    ("no-id", lambda m: _first(m).pop("id"), D.MISSING_FIELD, 1),
    ("point-without-x", lambda m: _first(m)["centerline"][1].pop("x"), D.MISSING_FIELD, 1),
    ("segment-not-an-object", _not_a_dict, D.BAD_VALUE, 1),
    ("centerline-a-string", _lane("centerline", "abcd"), D.BAD_VALUE, 1),
    ("centerline-an-object", _lane("centerline", {"x": 1, "y": 2}), D.BAD_VALUE, 1),
    ("points-are-lists", _lane("centerline", [[1.0, 2.0], [3.0, 4.0]]), D.BAD_VALUE, 1),
    ("coordinate-text", _point(0, "x", "12.5m"), D.BAD_VALUE, 1),
    ("coordinate-list", _point(0, "y", [1.0]), D.BAD_VALUE, 1),
    ("id-text", _lane("id", "abc"), D.BAD_VALUE, 1),
    ("id-numeric-text", _lane("id", "123"), D.BAD_VALUE, 1),
    ("id-float", _lane("id", 1.5), D.BAD_VALUE, 1),
    ("id-bool", _lane("id", True), D.BAD_VALUE, 1),
    ("id-beyond-int64", _lane("id", 2**70), D.BAD_VALUE, 1),
    ("lane-type-a-list", _lane("lane_type", ["VEHICLE"]), D.BAD_VALUE, 1),
    ("lane-type-unknown", _lane("lane_type", "HOVERCRAFT"), D.UNKNOWN_LANE_TYPE, 1),
    ("lane-type-null", _lane("lane_type", None), D.UNKNOWN_LANE_TYPE, 1),
    ("centerline-empty", _lane("centerline", []), D.TOO_FEW_POINTS, 1),
    (
        "right-boundary-one-point",
        lambda m: _first(m)["right_lane_boundary"].__setitem__(slice(1, None), []),
        D.TOO_FEW_POINTS,
        1,
    ),
    ("coordinate-null", _point(2, "x", None), D.NON_FINITE, 1),
    ("boundary-coordinate-null", _point(0, "y", None, "left_lane_boundary"), D.NON_FINITE, 1),
    ("coordinate-1e300", _point(1, "x", 1e300), D.OUT_OF_RANGE, 1),
    ("coordinate-absurd", _point(0, "y", -MAX_ABS_VALUE * 1.5), D.OUT_OF_RANGE, 1),
    ("two-equal-points", _repeat_first(2), D.ZERO_LENGTH, 1),
    ("duplicate-points-only", _repeat_first(7), D.ZERO_LENGTH, 1),
    ("centerline-all-equal", _all_points_equal("centerline"), D.ZERO_LENGTH, 1),
    ("boundary-all-equal", _all_points_equal("right_lane_boundary"), D.ZERO_LENGTH, 1),
    ("duplicate-id", _duplicate_id, D.DUPLICATE_ID, 2),
]


@pytest.mark.parametrize(
    ("case", "change", "reason", "dropped"), LANE_CASES, ids=[c[0] for c in LANE_CASES]
)
def test_a_degenerate_lane_segment_costs_only_itself(
    tmp_path: Path,
    frame: pl.DataFrame,
    lanes_map: Map,
    case: str,
    change: Callable[[Map], None],
    reason: str,
    dropped: int,
) -> None:
    broken = copy.deepcopy(lanes_map)
    change(broken)
    scenario_id = sid(case)
    path = write(tmp_path / "broken", scenario_id, frame, broken)
    lanes = read_lanes(path / scenario_filenames(scenario_id)[1], scenario_id)
    assert [d.reason for d in lanes.dropped] == [reason] * dropped
    assert all(d.detail and "\n" not in d.detail for d in lanes.dropped)
    assert lanes.num_lanes == len(lanes_map["lane_segments"]) - dropped

    # the scene is exactly the scene of the map without those segments (fast and slow parse
    # paths agree), and nothing non-finite reaches it
    keys = list(lanes_map["lane_segments"])[dropped:]
    rest = {"lane_segments": {k: lanes_map["lane_segments"][k] for k in keys}}
    expected = transform_scenario_dir(write(tmp_path / "clean", scenario_id, frame, rest))
    got = transform_scene(read_scenario(path))
    assert got.num_lanes[0] == expected.num_lanes[0] > 0
    for name in ("lane_points", "lane_width", "lane_type", "lane_intersection"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    assert np.isfinite(got.lane_points).all() and np.isfinite(got.lane_width).all()


def test_many_bad_segments_in_one_map_are_each_counted(
    tmp_path: Path, sample_dir: Path, frame: pl.DataFrame, lanes_map: Map
) -> None:
    broken = copy.deepcopy(lanes_map)
    lanes = list(broken["lane_segments"].values())
    lanes[0]["centerline"] = lanes[0]["centerline"][:1]
    lanes[1]["lane_type"] = "HOVERCRAFT"
    lanes[2].pop("right_lane_boundary")
    lanes[3]["centerline"][0]["x"] = None
    lanes[4]["centerline"] = [lanes[4]["centerline"][0]] * 3
    split = tmp_path / "raw"
    write(split, sample_dir.name, frame, broken)
    summary = transform_split(split, tmp_path / "scenes", split="train")
    expected = {
        "missing_field": 1,
        "non_finite": 1,
        "too_few_points": 1,
        "unknown_lane_type": 1,
        "zero_length": 1,
    }
    assert (summary.scenes, summary.rejects) == (1, 0)
    assert (summary.dropped_lanes, summary.dropped_lanes_by_reason) == (5, expected)
    store = SceneStore(tmp_path / "scenes")
    table = store.dropped_lanes_table()
    assert table["reason"].to_list() == [
        "too_few_points",
        "unknown_lane_type",
        "missing_field",
        "non_finite",
        "zero_length",
    ]  # map order
    ids = [lane.get("id") for lane in lanes[:5]]
    assert table["lane_id"].to_list() == ids
    assert set(table["scenario_id"]) == {sample_dir.name}
    assert store.summary()["dropped_lanes_by_reason"] == expected


def _every_centerline_empty(m: Map) -> None:
    for lane in m["lane_segments"].values():
        lane["centerline"] = []


def _segments(value: Callable[[Map], Any]) -> Callable[[Map], None]:
    return lambda m: m.__setitem__("lane_segments", value(m["lane_segments"]))


MAP_CASES = [
    ("every-centerline-empty", _every_centerline_empty, R.NO_USABLE_LANES),
    ("every-segment-a-number", _segments(lambda s: dict.fromkeys(s, 0)), R.NO_USABLE_LANES),
    ("lane-segments-a-list", _segments(lambda s: list(s.values())), R.MALFORMED_MAP),
    ("no-segment-at-all", _segments(lambda s: {}), R.NO_LANES_IN_RADIUS),
]


@pytest.mark.parametrize(("case", "change", "reason"), MAP_CASES, ids=[c[0] for c in MAP_CASES])
def test_a_scene_is_rejected_only_when_no_lane_is_left(
    tmp_path: Path,
    frame: pl.DataFrame,
    lanes_map: Map,
    case: str,
    change: Callable[[Map], None],
    reason: str,
) -> None:
    broken = copy.deepcopy(lanes_map)
    change(broken)
    path = write(tmp_path, sid(case), frame, broken)
    with pytest.raises(TransformError) as info:
        transform_scenario_dir(path)
    assert info.value.reason == reason


def test_dropped_lanes_of_a_rejected_scene_are_not_listed(
    tmp_path: Path, sample_dir: Path, frame: pl.DataFrame, lanes_map: Map
) -> None:
    far = copy.deepcopy(lanes_map)  # every lane 10 km away, and one of them degenerate
    for lane in far["lane_segments"].values():
        for key in ("centerline", "left_lane_boundary", "right_lane_boundary"):
            for point in lane[key]:
                point["x"] += 10_000.0
    _first(far)["centerline"] = []
    split = tmp_path / "raw"
    write(split, sid("far"), frame, far)
    write(split, sample_dir.name, frame, lanes_map)
    summary = transform_split(split, tmp_path / "scenes", split="train")
    assert (summary.scenes, summary.rejects_by_reason) == (1, {"no_lanes_in_radius": 1})
    assert summary.dropped_lanes == 0
    assert SceneStore(tmp_path / "scenes").dropped_lanes_table().height == 0


# --------------------------------------------------------------------------- nothing escapes
def test_an_unexpected_error_is_a_reject_and_strict_still_raises(
    tmp_path: Path,
    sample_dir: Path,
    frame: pl.DataFrame,
    lanes_map: Map,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    split = tmp_path / "raw"
    write(split, sample_dir.name, frame, lanes_map)
    victim = sid("boom")
    write(split, victim, frame, lanes_map)
    real = transform_module.transform_scene

    def flaky(raw: Any, cfg: Any = None) -> Any:
        if raw.scenario_id == victim:
            raise ZeroDivisionError("a bug nobody foresaw")
        return real(raw, cfg)

    monkeypatch.setattr(transform_module, "transform_scene", flaky)
    summary = transform_split(split, tmp_path / "scenes", split="train")
    assert (summary.scenes, summary.rejects_by_reason) == (1, {"unexpected_error": 1})
    (detail,) = SceneStore(tmp_path / "scenes").rejects_table()["detail"]
    assert detail == "ZeroDivisionError: a bug nobody foresaw"
    with pytest.raises(TransformError, match="unexpected_error"):
        transform_split(split, tmp_path / "strict", split="train", strict=True)
    assert not (tmp_path / "strict").exists()


def _corrupt(blob: bytes, rng: np.random.Generator, alphabet: bytes | None) -> bytes:
    out = bytearray(blob)
    kind = rng.integers(3)
    if kind == 0:  # truncated somewhere
        return bytes(out[: rng.integers(0, len(out))])
    for _ in range(int(rng.integers(1, 24))):
        at = int(rng.integers(0, len(out)))
        out[at] = (
            int(rng.integers(0, 256)) if alphabet is None else alphabet[rng.integers(len(alphabet))]
        )
    if kind == 2:  # and a chunk repeated
        a = int(rng.integers(0, len(out)))
        out[a:a] = out[a : a + int(rng.integers(1, 64))]
    return bytes(out)


FUZZ_CASES = 40
KNOWN = {str(r) for r in RejectReason} - {RejectReason.UNEXPECTED_ERROR}


@pytest.mark.parametrize("file", [0, 1], ids=["parquet", "map"])
def test_corrupted_bytes_give_a_scene_or_a_known_reject(
    tmp_path: Path, sample_dir: Path, frame: pl.DataFrame, lanes_map: Map, file: int
) -> None:
    """Seeded corruption of one file: read_scenario either succeeds or raises TransformError
    with a known reason (never another exception), and the store takes whatever comes."""
    source = sample_dir / scenario_filenames(sample_dir.name)[file]
    blob = source.read_bytes()
    rng = np.random.default_rng(1234 + file)
    alphabet = None if file == 0 else b'0123456789.-e:,{}[]"xyz nul'
    split = tmp_path / "raw"
    outcomes: dict[str, int] = {}
    for k in range(FUZZ_CASES):
        scenario_id = sid(f"fuzz-{file}-{k}")
        d = write(split, scenario_id, frame, lanes_map)
        target = d / scenario_filenames(scenario_id)[file]
        if file == 0:
            blob = target.read_bytes()  # its own scenario_id column
        target.write_bytes(_corrupt(blob, rng, alphabet))
        try:
            scene = transform_scene(read_scenario(d))
            assert np.isfinite(scene.position).all() and np.isfinite(scene.lane_points).all()
            outcome = "scene"
        except TransformError as exc:
            assert exc.reason in KNOWN, exc
            outcome = exc.reason
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
    assert sum(outcomes.values()) == FUZZ_CASES and len(outcomes) > 1
    summary = transform_split(split, tmp_path / "scenes", split="train")
    assert summary.scenes + summary.rejects == FUZZ_CASES
    assert summary.rejects_by_reason.get("unexpected_error", 0) == 0


# --------------------------------------------------------------------------- helpers
@pytest.mark.parametrize(
    ("name", "shown"),
    [
        ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", "0a1e6f0a-1817-4a98-b02e-db8c9327d151"),
        ("caf\u00e9", "caf\u00e9"),
        ("a\nb", "a\\nb"),
        ("nul\x00", "nul\\x00"),
        (os.fsdecode(b"caf\xe9"), "caf\\xe9"),
    ],
    ids=["id", "unicode", "newline", "nul", "not-utf8"],
)
def test_display_name(name: str, shown: str) -> None:
    assert display_name(name) == shown
    pl.DataFrame({"x": [display_name(name)]})  # valid UTF-8 text: a table takes it


def test_check_entry_returns_the_scenario_dir(
    tmp_path: Path, frame: pl.DataFrame, lanes_map: Map
) -> None:
    split = tmp_path / "raw"
    d = write(split, sid("ok"), frame, lanes_map)
    assert check_entry(split, d.name) == d
    target = write(tmp_path / "user-copy", sid("linked"), frame, lanes_map)
    link = split / target.name
    link.symlink_to(target, target_is_directory=True)  # a link to a scenario dir (local source)
    assert check_entry(split, link.name) == link


def test_read_whole_reads_every_byte_to_the_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "f"
    path.write_bytes(b"abc")
    assert av2io._read_whole(path, 3) == b"abc"
    assert av2io._read_whole(path, 1) == b"abc"  # grew since stat(): read to its end anyway
    path.write_bytes(b"")
    assert av2io._read_whole(path, 0) == b""
    big = bytes(range(256)) * (3 << 12)  # past the second read's size
    path.write_bytes(big)
    assert av2io._read_whole(path, 10) == big
    monkeypatch.setattr(av2io, "MAX_SCENARIO_FILE_BYTES", 100)
    assert av2io._read_whole(path, 10) is None
