"""The scene store: write -> read round trips, layout, sharding, atomicity, determinism."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec
from zarr.storage import MemoryStore

from decamp.bench.transform import replicate_scenarios
from decamp.constants import (
    AV_TRACK_ID,
    HISTORY_STEPS,
    OBJECT_TYPES,
    TOTAL_STEPS,
    scenario_filenames,
)
from decamp.data import transform as transform_module
from decamp.data.checksums import write_checksums
from decamp.data.store import (
    AGENT_ARRAYS,
    CHUNK_COMPRESSORS,
    COMPRESSOR,
    DECODED_CHUNKS,
    FORMAT_VERSION,
    LANE_ARRAYS,
    STORE_ZARR,
    SUMMARY_FILE,
    XY_LAST_TO_MIDDLE,
    RowReader,
    SceneRows,
    SceneStore,
    SceneStoreWriter,
    store_bytes,
)
from decamp.data.transform import list_scenarios, transform_scenario_dir, transform_split

CHUNK, SHARD = 2, 2
VARIANTS = 7


def _scene_id(i: int) -> str:
    """A scenario id (a UUID, as AV2's) that sorts by i."""
    return f"{i:08x}-5ce0-4000-8000-{i:012x}"


SCENE_IDS = [_scene_id(i) for i in range(VARIANTS)]
#: Entries of the raw split that are not scenes, each a reject (in sorted name order).
BAD_ID = _scene_id(90)  # a scenario dir without its files
LINK_ID = _scene_id(91)  # a symlink to nothing
ODD_REJECTS = [
    (BAD_ID, "missing_parquet"),
    (LINK_ID, "broken_link"),
    ("README.txt", "bad_scenario_id"),
    ("scene-07", "bad_scenario_id"),
]
#: The variant given an extra, degenerate lane segment (every point the same).
DEGENERATE_LANE_SCENE, DEGENERATE_LANE_ID = 3, 999_000_001
#: Budget of the issue: bytes on disk per scene, everything included.
MAX_KB_PER_SCENE = 35.0
KIB = 1024


def _variant(
    frame: pl.DataFrame, lanes: dict[str, Any], i: int
) -> tuple[pl.DataFrame, dict[str, Any]]:
    """Scene i: a seeded subset of the sample's tracks and lanes (test-like when i == 0)."""
    rng = np.random.default_rng(i)
    focal = frame["focal_track_id"][0]
    tracks = sorted(set(frame["track_id"]) - {AV_TRACK_ID, focal})
    keep = [t for t in tracks if rng.random() < 0.3 + 0.1 * i] + [AV_TRACK_ID, focal]
    out = frame.filter(pl.col("track_id").is_in(keep))
    if i == 0:
        out = out.filter(pl.col("timestep") < HISTORY_STEPS)
    ids = sorted(lanes)
    kept_lanes = {k: lanes[k] for k in ids if k == ids[0] or rng.random() < 0.4 + 0.08 * i}
    return out, {"lane_segments": kept_lanes}


@pytest.fixture(scope="module")
def raw_split(sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    raw = tmp_path_factory.mktemp("raw")
    parquet, map_json = scenario_filenames(sample_dir.name)
    frame = pl.read_parquet(sample_dir / parquet)
    lanes = json.loads((sample_dir / map_json).read_text())["lane_segments"]
    for i in range(VARIANTS):
        scenario_id = SCENE_IDS[i]
        f, m = _variant(frame, lanes, i)
        if i == DEGENERATE_LANE_SCENE:
            lane = json.loads(json.dumps(next(iter(m["lane_segments"].values()))))
            lane["id"] = DEGENERATE_LANE_ID
            lane["centerline"] = [lane["centerline"][0]] * 4
            m["lane_segments"][str(DEGENERATE_LANE_ID)] = lane
        (raw / scenario_id).mkdir()
        p, j = scenario_filenames(scenario_id)
        f.with_columns(pl.lit(scenario_id).alias("scenario_id")).write_parquet(
            raw / scenario_id / p
        )
        (raw / scenario_id / j).write_text(json.dumps(m))
    (raw / BAD_ID).mkdir()  # no files at all
    (raw / LINK_ID).symlink_to(raw / "nowhere")
    (raw / "README.txt").write_text("not a scenario")
    (raw / "scene-07").mkdir()  # not a scenario id
    return raw


@pytest.fixture(scope="module")
def built(raw_split: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scenes") / "train"
    transform_split(raw_split, out, split="train", chunk_scenes=CHUNK, shard_chunks=SHARD)
    return out


def test_variants_differ(raw_split: Path) -> None:
    scenes = [transform_scenario_dir(raw_split / SCENE_IDS[i]) for i in range(VARIANTS)]
    assert len({int(s.num_agents[0]) for s in scenes}) > 3
    assert len({int(s.num_lanes[0]) for s in scenes}) > 3


def test_round_trip_every_scene(raw_split: Path, built: Path) -> None:
    store = SceneStore(built)
    assert store.num_scenes == VARIANTS
    assert (store.split, store.lane_points, store.chunk_scenes) == ("train", 20, CHUNK)
    for i in range(VARIANTS):
        expected = transform_scenario_dir(raw_split / SCENE_IDS[i])
        got = store.read_scenes(i, i + 1)
        for name in AGENT_ARRAYS:
            np.testing.assert_array_equal(got[name], getattr(expected, name), err_msg=name)
            assert got[name].dtype == getattr(expected, name).dtype
        for name in ("lane_points", "lane_type", "lane_width", "lane_intersection"):
            np.testing.assert_array_equal(got[name], getattr(expected, name), err_msg=name)
        np.testing.assert_array_equal(got["origin"], expected.origin)
        np.testing.assert_array_equal(got["theta"], expected.theta)
        assert got["agent_offset"].tolist() == [0, int(expected.num_agents[0])]
        assert got["lane_offset"].tolist() == [0, int(expected.num_lanes[0])]


@pytest.mark.parametrize(("start", "stop"), [(0, 7), (1, 4), (3, 3), (5, 7)], ids=str)
def test_read_scenes_range_is_the_concatenation_of_its_scenes(
    built: Path, start: int, stop: int
) -> None:
    store = SceneStore(built)
    whole = store.read_scenes(start, stop)
    ones = [store.read_scenes(i, i + 1) for i in range(start, stop)]
    for name in ("position", "valid", "type", "lane_points", "lane_width"):
        parts = [o[name] for o in ones] or [whole[name][:0]]
        np.testing.assert_array_equal(whole[name], np.concatenate(parts), err_msg=name)
    counts = [int(o["agent_offset"][-1]) for o in ones]
    assert whole["agent_offset"].tolist() == [0, *np.cumsum(counts).tolist()][: stop - start + 1]
    assert whole["position"].shape[1:] == (TOTAL_STEPS, 2)


def test_read_scenes_out_of_range(built: Path) -> None:
    store = SceneStore(built)
    with pytest.raises(IndexError, match="scene range"):
        store.read_scenes(0, VARIANTS + 1)
    with pytest.raises(IndexError):
        store.read_scenes(3, 2)


def test_offsets_origin_theta_and_attrs(built: Path) -> None:
    store = SceneStore(built)
    assert store.agent_offset.dtype == np.int64 and store.agent_offset[0] == 0
    assert np.all(np.diff(store.agent_offset) >= 2)  # AV and focal at least
    assert store.origin.shape == (VARIANTS, 2) and store.origin.dtype == np.float64
    assert store.theta.dtype == np.float64
    assert store.num_agents == store.agent_offset[-1]
    attrs = zarr.open_group(built / STORE_ZARR, mode="r").attrs
    assert attrs["format_version"] == FORMAT_VERSION
    assert attrs["params"]["radius"] == 150.0
    assert attrs["params"]["chunk_scenes"] == CHUNK


def test_sidecar_tables_agree_with_the_arrays(raw_split: Path, built: Path) -> None:
    store = SceneStore(built)
    scenes = store.scenes_table()
    assert scenes["scenario_id"].to_list() == SCENE_IDS
    assert scenes["agent_offset"].to_list() == store.agent_offset[:-1].tolist()
    assert scenes["lane_offset"].to_list() == store.lane_offset[:-1].tolist()
    assert (scenes["num_agents"].to_numpy() == np.diff(store.agent_offset)).all()
    assert scenes["focal_row"].to_list() == [1] * VARIANTS
    agents = store.agents_table()
    assert agents.height == store.num_agents
    rows = store.read_scenes(0, VARIANTS)
    names = [OBJECT_TYPES[t].value for t in rows["type"]]
    assert agents["object_type"].to_list() == names
    assert agents["category"].to_list() == rows["category"].tolist()
    for i in range(VARIANTS):
        expected = transform_scenario_dir(raw_split / SCENE_IDS[i])
        mine = agents.filter(pl.col("scene") == i)
        assert mine["track_id"].to_list() == expected.track_id
        assert mine["row"].to_list() == list(range(len(expected.track_id)))
    rejects = store.rejects_table()
    assert rejects.select("scenario_id", "reason").rows() == ODD_REJECTS
    assert rejects["detail"].str.len_chars().min() > 0
    dropped = store.dropped_lanes_table()
    assert dropped.select("scenario_id", "lane_id", "reason").rows() == [
        (SCENE_IDS[DEGENERATE_LANE_SCENE], DEGENERATE_LANE_ID, "zero_length")
    ]
    summary = store.summary()
    assert (summary["scenes"], summary["rejects"]) == (VARIANTS, len(ODD_REJECTS))
    assert summary["agents"] == store.num_agents and summary["lanes"] == store.num_lanes
    assert (summary["dropped_lanes"], summary["dropped_lanes_by_reason"]) == (
        1,
        {"zero_length": 1},
    )


def test_test_split_scene_has_no_valid_future(built: Path) -> None:
    got = SceneStore(built).read_scenes(0, 1)
    assert got["valid"][:, :HISTORY_STEPS].any()
    assert not got["valid"][:, HISTORY_STEPS:].any()


def test_chunks_and_shards(built: Path) -> None:
    store = SceneStore(built)
    root = zarr.open_group(built / STORE_ZARR, mode="r")
    attrs = root.attrs
    first_chunk_agents = int(store.agent_offset[CHUNK])
    assert attrs["agent_chunk_rows"] == first_chunk_agents
    position = root["agents/position"]
    assert position.chunks == (first_chunk_agents, TOTAL_STEPS, 2)
    assert position.shards == (first_chunk_agents * SHARD, TOTAL_STEPS, 2)
    shard_files = [p for p in (built / STORE_ZARR / "agents/position").rglob("*") if p.is_file()]
    expected = math.ceil(store.num_agents / (first_chunk_agents * SHARD))
    assert len(shard_files) == expected + 1  # + zarr.json
    theta_files = [p for p in (built / STORE_ZARR / "scenes/theta").rglob("*") if p.is_file()]
    assert len(theta_files) == math.ceil(VARIANTS / (CHUNK * SHARD)) + 1


def test_store_is_byte_identical_for_any_worker_count(
    raw_split: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(transform_module, "TASK_SCENES", 2)  # several tasks over 2 processes
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        transform_split(
            raw_split, out, split="train", chunk_scenes=CHUNK, shard_chunks=SHARD, workers=workers
        )
        outs.append(out)

    def files(root: Path) -> dict[str, bytes]:
        return {
            str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
        }

    one, two = files(outs[0]), files(outs[1])
    assert one.keys() == two.keys() and len(one) > 20
    assert SUMMARY_FILE in one
    assert one == two, "every file, summary.json included, must be byte-identical"


def test_a_failed_run_leaves_no_store_and_keeps_the_old_one(
    raw_split: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "train"
    transform_split(raw_split, out, split="train", chunk_scenes=CHUNK, shard_chunks=SHARD)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def boom(self: SceneStoreWriter, rows: SceneRows) -> None:
        raise RuntimeError("killed")

    monkeypatch.setattr(SceneStoreWriter, "append", boom)
    with pytest.raises(RuntimeError, match="killed"):
        transform_split(raw_split, out, split="train", chunk_scenes=CHUNK, shard_chunks=SHARD)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not list(tmp_path.glob("train.tmp-*"))


def test_a_killed_run_never_leaves_a_complete_looking_store(
    raw_split: Path, tmp_path: Path
) -> None:
    out = tmp_path / "train"
    code = (
        "import os, sys\n"
        "from pathlib import Path\n"
        "from decamp.data import store\n"
        "def die(self, summary):\n"
        "    self.finish()\n"
        "    os._exit(9)\n"  # dies after every row is written, before the rename
        "store.SceneStoreWriter.commit = die\n"
        "from decamp.data.transform import transform_split\n"
        f"transform_split(Path({str(raw_split)!r}), Path({str(out)!r}), split='train')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True)
    assert done.returncode == 9, done.stderr
    assert not out.exists()
    (leftover,) = tmp_path.glob("train.tmp-*")  # the dead run's build dir
    # The next run removes the dead run's leftovers and builds the store.
    transform_split(raw_split, out, split="train", chunk_scenes=CHUNK, shard_chunks=SHARD)
    assert not leftover.exists()
    assert SceneStore(out).num_scenes == VARIANTS


def test_rerun_replaces_the_store(raw_split: Path, tmp_path: Path) -> None:
    out = tmp_path / "train"
    transform_split(raw_split, out, split="train", radius=30.0)
    small = SceneStore(out).num_agents
    transform_split(raw_split, out, split="train", radius=150.0)
    assert SceneStore(out).num_agents > small
    assert SceneStore(out).params["radius"] == 150.0


def test_a_split_with_no_usable_scene_gives_an_empty_store(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    (raw / "only-bad").mkdir(parents=True)
    summary = transform_split(raw, tmp_path / "out", split="val", progress=True)
    assert (summary.scenes, summary.rejects) == (0, 1)
    store = SceneStore(tmp_path / "out")
    assert store.num_scenes == 0 and store.agent_offset.tolist() == [0]
    got = store.read_scenes(0, 0)
    assert got["position"].shape == (0, TOTAL_STEPS, 2)
    assert got["lane_points"].shape == (0, store.lane_points, 2)
    assert store.scenes_table().height == 0


def test_token_valid_slices_the_valid_mask(built: Path) -> None:
    store = SceneStore(built)
    valid = store.read_scenes(0, VARIANTS)["valid"]
    np.testing.assert_array_equal(store.token_valid("history", 3, 9), valid[3:9, :HISTORY_STEPS])
    np.testing.assert_array_equal(store.token_valid("future", 0, 5), valid[:5, HISTORY_STEPS:])
    assert store.token_valid("lane", 2, 6).shape == (4, store.lane_points)
    with pytest.raises(ValueError, match="token kind"):
        store.token_valid("nope", 0, 1)


def test_opening_a_missing_or_foreign_store_fails_clearly(built: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no scene store"):
        SceneStore(tmp_path / "missing")
    group = zarr.open_group(tmp_path / "old" / STORE_ZARR, mode="w", zarr_format=3)
    group.attrs["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(ValueError, match="format_version"):
        SceneStore(tmp_path / "old")


def test_disk_budget_on_the_real_sample_replicated(sample_dir: Path, tmp_path: Path) -> None:
    count = 64
    replicate_scenarios(sample_dir.parent, tmp_path / "raw", count)
    assert len(list_scenarios(tmp_path / "raw")) == count
    summary = transform_split(tmp_path / "raw", tmp_path / "out", split="train", chunk_scenes=count)
    assert summary.scenes == count
    kb = store_bytes(tmp_path / "out") / count / KIB
    assert kb <= MAX_KB_PER_SCENE, f"{kb:.1f} KB per scene"


def test_lane_and_agent_arrays_are_all_in_the_store(built: Path) -> None:
    root = zarr.open_group(built / STORE_ZARR, mode="r")
    for name in AGENT_ARRAYS:
        assert root[f"agents/{name}"].shape[0] == SceneStore(built).num_agents
    for name in LANE_ARRAYS:
        assert root[f"lanes/{name}"].shape[0] == SceneStore(built).num_lanes
    for name in ("agent_offset", "lane_offset"):
        assert root[f"scenes/{name}"].shape == (VARIANTS + 1,)
    assert root["scenes/origin"].dtype == np.float64


@pytest.mark.parametrize("name", ["agents/position", "agents/valid", "lanes/width", "scenes/theta"])
def test_shards_are_the_bytes_zarr_itself_writes(built: Path, tmp_path: Path, name: str) -> None:
    ours = zarr.open_array(built / STORE_ZARR / name, mode="r")
    theirs = zarr.create_array(
        tmp_path / "ref",
        shape=ours.shape,
        dtype=ours.dtype,
        chunks=ours.chunks,
        shards=ours.shards,
        filters=ours.filters,
        serializer=ours.serializer or "auto",
        compressors=ours.compressors,
        fill_value=ours.fill_value,
    )
    theirs[...] = ours[...]  # one whole write: zarr builds every shard itself

    def shard_files(root: Path) -> dict[str, bytes]:
        return {
            str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "zarr.json"
        }

    mine = shard_files(built / STORE_ZARR / name)
    assert len(mine) > 1
    assert mine == shard_files(tmp_path / "ref")


def test_chunks_encoded_directly_are_the_bytes_of_zarr_s_own_write(tmp_path: Path) -> None:
    """The shard writer calls zarr's codecs one by one (and tests for an empty chunk by its
    bytes); writing the chunk through a zarr array gives the same bytes, or no chunk."""
    writer = SceneStoreWriter(
        tmp_path / "s", split="x", lane_points=5, params={}, chunk_scenes=4, shard_chunks=2
    )
    agent_rows, lane_rows = 30, 20
    writer._open_arrays(agent_rows, lane_rows)
    rng = np.random.default_rng(0)
    appenders = (writer._agents, writer._lanes, writer._scenes, writer._offsets)
    shard_writers = [w for appender in appenders if appender for w in appender.shards.values()]
    assert len(shard_writers) == len(AGENT_ARRAYS) + len(LANE_ARRAYS) + 4
    for shard_writer in shard_writers:
        assert shard_writer.direct
        shape, dtype = shard_writer.chunk_shape, shard_writer.target.dtype
        chunks = [np.zeros(shape, dtype), np.ones(shape, dtype), rng.random(shape) < 0.5]
        if dtype.kind == "f":  # -0.0 is not the fill value 0.0 (zarr compares bits)
            chunks += [np.full(shape, -0.0, dtype), (rng.normal(size=shape) * 100).astype(dtype)]
        else:
            chunks += [rng.integers(0, 100, size=shape).astype(dtype)]
        for chunk in chunks:
            for rows in (chunk.astype(dtype), chunk.astype(dtype)[: shape[0] // 3 + 1]):
                direct = shard_writer._encode(rows)
                shard_writer.direct = False
                staged = shard_writer._encode(rows)
                shard_writer.direct = True
                assert direct == staged
                assert (staged is None) == (not rows.view(np.uint8).any())
    writer.abort()


# ------------------------------------------------------------------ the direct row reader
#: Random row ranges read per array, besides the whole, empty and chunk-edge ranges.
RANDOM_RANGES = 6
#: Chunk-edge ranges: each edge (a chunk boundary, one row either side of it, 0, the end) to
#: the next few edges.
EDGE_SPAN = 2


def _row_ranges(rows: int, chunk_rows: int, seed: int) -> list[tuple[int, int]]:
    """Row ranges [a, b) of an array of ``rows`` rows chunked by ``chunk_rows``: the whole
    array, empty ones at both ends, ranges between chunk edges (within one chunk, across
    one or several), the last rows (the partial edge chunk), random ones; in an order that
    goes back and forth (decoded chunks kept, dropped and decoded again)."""
    boundaries = range(0, rows + chunk_rows, chunk_rows)
    edges = sorted({e + d for e in boundaries for d in (-1, 0, 1) if 0 <= e + d <= rows} | {rows})
    ranges = [(0, rows), (0, 0), (rows, rows), (max(rows - 1, 0), rows)]
    ranges += [(a, b) for i, a in enumerate(edges) for b in edges[i : i + EDGE_SPAN + 1]]
    rng = np.random.default_rng(seed)
    ranges += [tuple(sorted(rng.integers(0, rows + 1, 2).tolist())) for _ in range(RANDOM_RANGES)]
    rng.shuffle(ranges)
    return ranges


def _assert_reads_equal_zarr(array: zarr.Array, direct: bool, seed: int = 0) -> None:
    """Every :func:`_row_ranges` range of ``array`` read by :class:`RowReader` (directly from
    the files, or through zarr: ``direct``) has zarr's dtype, shape and bytes."""
    reader = RowReader(array)
    assert (reader.direct is not None) == direct, array.path
    rows, chunk_rows = array.shape[0], array.chunks[0]
    for a, b in _row_ranges(rows, chunk_rows, seed):
        got, want = reader.read(a, b), np.asarray(array[a:b])
        where = f"{array.path} rows [{a}, {b})"
        assert (got.dtype, got.shape) == (want.dtype, want.shape), where
        assert got.tobytes() == want.tobytes(), where
        assert got.flags.c_contiguous and got.flags.writeable, where
        if reader.direct is not None:
            assert len(reader.direct._decoded) <= DECODED_CHUNKS
    np.testing.assert_array_equal(reader.read(), np.asarray(array[:]))


def _all_arrays(zarr_dir: Path) -> list[zarr.Array]:
    root = zarr.open_group(zarr_dir, mode="r")
    arrays = [node for _, node in root.members(max_depth=None) if isinstance(node, zarr.Array)]
    assert arrays, zarr_dir
    return arrays


def test_direct_reads_equal_zarr_on_every_array_of_the_real_sample_store(built: Path) -> None:
    arrays = _all_arrays(built / STORE_ZARR)
    assert len(arrays) == len(AGENT_ARRAYS) + len(LANE_ARRAYS) + 4
    assert any(a.shape[0] > a.shards[0] for a in arrays)  # type: ignore[index]  # several shards
    for seed, array in enumerate(arrays):
        _assert_reads_equal_zarr(array, direct=True, seed=seed)


@pytest.mark.parametrize("which", ["train", "val", "test", "masks"])
def test_direct_reads_equal_zarr_on_the_synthetic_stores(
    synthetic_stores: dict[str, Path], which: str
) -> None:
    """The scene stores of every split and the (unsharded) masking cache."""
    from decamp.data.masking import MASKS_ZARR

    zarr_name = MASKS_ZARR if which == "masks" else STORE_ZARR
    for seed, array in enumerate(_all_arrays(synthetic_stores[which] / zarr_name)):
        _assert_reads_equal_zarr(array, direct=True, seed=seed)


def test_read_scenes_is_the_same_through_zarr(built: Path) -> None:
    fast, slow = SceneStore(built), SceneStore(built)
    for reader in [*slow._agents.values(), *slow._lanes.values()]:
        reader.direct = None
    for start, stop in [(0, VARIANTS), (0, CHUNK), (CHUNK, 2 * CHUNK), (1, 6), (6, 7), (2, 2)]:
        got, want = fast.read_scenes(start, stop), slow.read_scenes(start, stop)
        assert got.keys() == want.keys()
        for key in got:
            assert got[key].dtype == want[key].dtype, key
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)


#: Rows, rows per chunk and per shard of the hand-made arrays: 3 shards, the last partial.
ROWS, CHUNK_ROWS, SHARD_ROWS = 23, 5, 10
#: Row shapes: a scalar per row, a step series, (T, 2) steps stored transposed as the store's.
ROW_SHAPES = {"scalar": (), "steps": (7,), "steps_xy": (7, 2)}


def _hand_made(
    path: Path, dtype: str, row_shape: tuple[int, ...], sharded: bool, fill: int, **codecs: Any
) -> zarr.Array:
    """A zarr array laid out as the store's (or unsharded), with rows [5, 10) (one inner
    chunk) and [10, 20) (a whole shard) equal to the fill value, so zarr stores neither."""
    array = zarr.create_array(
        path,
        shape=(ROWS, *row_shape),
        dtype=dtype,
        chunks=(CHUNK_ROWS, *row_shape),
        shards=(SHARD_ROWS, *row_shape) if sharded else None,
        filters=[XY_LAST_TO_MIDDLE] if len(row_shape) == 2 else None,
        compressors=codecs.get("compressors", CHUNK_COMPRESSORS),
        serializer=codecs.get("serializer", "auto"),
        fill_value=fill,
    )
    rng = np.random.default_rng(len(row_shape))
    data = (rng.normal(size=(ROWS, *row_shape)) * 50).astype(dtype)
    data[CHUNK_ROWS : 2 * SHARD_ROWS] = fill
    array[...] = data
    return array


#: (sharded, fill value) of the hand-made arrays: the store's fill (0) and another.
FILLS = {"sharded-fill0": (True, 0), "sharded-fill1": (True, 1), "unsharded-fill1": (False, 1)}


@pytest.mark.parametrize("layout", FILLS)
@pytest.mark.parametrize("row_shape", ROW_SHAPES.values(), ids=ROW_SHAPES.keys())
@pytest.mark.parametrize("dtype", ["bool", "uint8", "float32", "float64", "int64"])
def test_direct_reads_every_dtype_edge_chunk_and_missing_chunk(
    tmp_path: Path, dtype: str, row_shape: tuple[int, ...], layout: str
) -> None:
    sharded, fill = FILLS[layout]
    array = _hand_made(tmp_path / "a", dtype, row_shape, sharded, fill)
    files = sorted(p.relative_to(tmp_path / "a").as_posix() for p in (tmp_path / "a").rglob("*"))
    first = "c/" + "/".join(["1" if sharded else "2"] + ["0"] * len(row_shape))
    assert first not in files  # the all-fill chunk (unsharded) or shard is not stored
    _assert_reads_equal_zarr(array, direct=True)


@pytest.mark.parametrize("dtype", ["float32", "float64", "int64"])
def test_direct_reads_big_endian_and_uncompressed_chunks(tmp_path: Path, dtype: str) -> None:
    chains: list[dict[str, Any]] = [
        {"serializer": BytesCodec(endian="big")},
        {"compressors": None},
        {"compressors": Crc32cCodec()},  # checksummed, not compressed
        {"compressors": COMPRESSOR},  # compressed, no checksum (format version 1's chain)
    ]
    for i, codecs in enumerate(chains):
        array = _hand_made(tmp_path / f"a{i}", dtype, (7, 2), True, 0, **codecs)
        _assert_reads_equal_zarr(array, direct=True)


def _other_layout(path: Path, case: str) -> zarr.Array:
    """An array the direct reader leaves to zarr."""
    data = np.arange(ROWS * 6, dtype=np.float32).reshape(ROWS, 6)
    common: dict[str, Any] = {"shape": data.shape, "dtype": data.dtype, "fill_value": 0}
    if case == "zstd":
        array = zarr.create_array(path, chunks=(5, 6), compressors=ZstdCodec(), **common)
    elif case == "crc_before_blosc":
        codecs = [Crc32cCodec(), COMPRESSOR]
        array = zarr.create_array(path, chunks=(5, 6), compressors=codecs, **common)
    elif case == "second_axis_split":
        array = zarr.create_array(path, chunks=(5, 3), **common)
    elif case == "index_at_start":
        sharding = ShardingCodec(chunk_shape=(5, 6), index_location="start")
        array = zarr.create_array(path, chunks=(10, 6), serializer=sharding, **common)
    elif case == "zarr_v2":
        array = zarr.create_array(path, chunks=(5, 6), zarr_format=2, **common)
    elif case == "in_memory":
        array = zarr.create_array(MemoryStore(), chunks=(5, 6), shards=(10, 6), **common)
    else:
        raise AssertionError(case)
    array[...] = data
    return array


@pytest.mark.parametrize(
    "case",
    ["zstd", "crc_before_blosc", "second_axis_split", "index_at_start", "zarr_v2", "in_memory"],
)
def test_other_layouts_are_read_through_zarr(tmp_path: Path, case: str) -> None:
    _assert_reads_equal_zarr(_other_layout(tmp_path / "a", case), direct=False)


def test_a_store_array_of_another_layout_is_read_through_zarr(built: Path, tmp_path: Path) -> None:
    copy = tmp_path / "train"
    shutil.copytree(built, copy)
    name = "agents/heading"
    old = zarr.open_array(built / STORE_ZARR / name, mode="r")
    shutil.rmtree(copy / STORE_ZARR / name)
    group = zarr.open_group(copy / STORE_ZARR, mode="r+")
    new = group.create_array(
        name, shape=old.shape, dtype=old.dtype, chunks=(3, old.shape[1]), compressors=ZstdCodec()
    )
    new[...] = old[...]
    write_checksums(copy)  # re-sealed: the array was rewritten on purpose
    store = SceneStore(copy)
    assert store._agents["heading"].direct is None
    assert all(r.direct is not None for k, r in store._agents.items() if k != "heading")
    got, want = store.read_scenes(0, VARIANTS), SceneStore(built).read_scenes(0, VARIANTS)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


#: Damage done to a shard file: a byte of its index, a byte of the index's CRC32C, or the
#: file cut shorter than its index.
DAMAGE = {
    "index_byte": (-5, "checksum"),
    "crc_byte": (-1, "checksum"),
    "truncated": (None, "truncated"),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_corrupt_shard_index_fails_naming_the_file(
    built: Path, tmp_path: Path, damage: str
) -> None:
    copy = tmp_path / "train"
    shutil.copytree(built, copy)
    shard = copy / STORE_ZARR / "agents/position/c/0/0/0"
    data = bytearray(shard.read_bytes())
    at, message = DAMAGE[damage]
    if at is None:
        data = data[:10]
    else:
        data[at] ^= 0xFF
    shard.write_bytes(bytes(data))
    store = SceneStore(copy)
    with pytest.raises(ValueError, match=message) as caught:
        store.read_scenes(0, VARIANTS)
    assert str(shard) in str(caught.value)
