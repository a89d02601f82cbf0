"""Every stored byte checked: a byte changed anywhere in a scene store or a mask cache (each
array's shards and chunks, each Parquet sidecar, the metadata, checksums.json itself) is a
one-line StoreCorruptError naming the store, and for a chunk its array and chunk; reads check
each chunk's CRC32C; the sidecars carry Parquet page checksums; an older format version is
refused with what to re-run."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr

from decamp.data.checksums import (
    CHECKSUMS_FILE,
    StoreCorruptError,
    StoreFormatError,
    read_checksums,
    write_checksums,
)
from decamp.data.masking import MASK_FORMAT_VERSION, MASKS_ZARR, MaskArray, MaskStore
from decamp.data.store import (
    AGENTS_TABLE,
    DROPPED_LANES_TABLE,
    FORMAT_VERSION,
    REJECTS_TABLE,
    SCENES_TABLE,
    STORE_ZARR,
    SceneStore,
    resolve_store_dir,
    write_placeholder,
    write_pointer,
)

SIDECARS = (SCENES_TABLE, AGENTS_TABLE, REJECTS_TABLE, DROPPED_LANES_TABLE)


def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def _flip(path: Path, at: int | None = None) -> int:
    """Change one byte of a file (its middle by default); return its offset."""
    data = bytearray(path.read_bytes())
    at = len(data) // 2 if at is None else at % len(data)
    data[at] ^= 0x5A
    path.write_bytes(bytes(data))
    return at


def _copy(store: Path, tmp_path: Path) -> Path:
    out = tmp_path / store.name
    shutil.copytree(store, out)
    return out


def _array_of(rel: str, zarr_dir: str) -> str:
    """``agents/position`` for ``store.zarr/agents/position/c/0/0/0``."""
    return rel.removeprefix(f"{zarr_dir}/").split("/c/")[0]


def _one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_every_file_of_a_store_is_checksummed(synthetic_stores: dict[str, Path]) -> None:
    store = synthetic_stores["train"]
    sums = read_checksums(store, SceneStore(store).owner)
    assert sorted(sums) == [f for f in _files(store) if f != CHECKSUMS_FILE]
    assert {f"{STORE_ZARR}/zarr.json", "summary.json", *SIDECARS} <= set(sums)


def _store_files() -> list[str]:
    """Every file of the synthetic train store (names fixed by its layout)."""
    arrays = [f"agents/{a}" for a in ("position", "heading", "velocity", "valid", "type")]
    arrays += ["agents/category", "lanes/points", "lanes/type", "lanes/width"]
    arrays += ["lanes/intersection", "scenes/agent_offset", "scenes/lane_offset"]
    arrays += ["scenes/origin", "scenes/theta"]
    return arrays


@pytest.mark.parametrize("array", _store_files())
def test_a_byte_changed_in_any_chunk_of_any_array_is_named_by_array_and_chunk(
    synthetic_stores: dict[str, Path], tmp_path: Path, array: str
) -> None:
    """verify() names it (the scene arrays are read when a store opens: the open does); so
    does the plain read of every scene, which checks each chunk's own CRC32C."""
    store = _copy(synthetic_stores["train"], tmp_path)
    shard = next(
        p
        for p in sorted((store / STORE_ZARR / array).rglob("*"))
        if p.is_file() and "/c/" in p.as_posix()
    )
    _flip(shard, at=3)  # inside the first stored chunk
    named = rf"scene store {store}: array {array}, chunk \d+ \(rows \d+-\d+\) in shard file"
    with pytest.raises(StoreCorruptError, match=named) as caught:
        opened = SceneStore(store)
        opened.read_scenes(0, opened.num_scenes)
    assert "re-run `decamp transform`" in _one_line(caught)
    if array.startswith("scenes/"):
        return
    with pytest.raises(StoreCorruptError, match=named) as caught:
        SceneStore(store).verify()
    _one_line(caught)


@pytest.mark.parametrize("table", SIDECARS)
def test_a_byte_changed_in_a_sidecar_fails_its_read_and_verify(
    synthetic_stores: dict[str, Path], tmp_path: Path, table: str
) -> None:
    store = _copy(synthetic_stores["train"], tmp_path)
    _flip(store / table)
    opened = SceneStore(store)  # the sidecars are checked when read
    read = {
        SCENES_TABLE: opened.scenes_table,
        AGENTS_TABLE: opened.agents_table,
        REJECTS_TABLE: opened.rejects_table,
        DROPPED_LANES_TABLE: opened.dropped_lanes_table,
    }[table]
    with pytest.raises(StoreCorruptError, match=rf"{table}: CRC32C") as caught:
        read()
    assert f"scene store {store}" in _one_line(caught)
    with pytest.raises(StoreCorruptError, match=table):
        opened.verify()


@pytest.mark.parametrize(
    "rel", [f"{STORE_ZARR}/zarr.json", f"{STORE_ZARR}/agents/position/zarr.json", CHECKSUMS_FILE]
)
def test_a_byte_changed_in_the_metadata_fails_the_open(
    synthetic_stores: dict[str, Path], tmp_path: Path, rel: str
) -> None:
    store = _copy(synthetic_stores["train"], tmp_path)
    _flip(store / rel)
    with pytest.raises(StoreCorruptError) as caught:
        SceneStore(store)
    assert f"scene store {store}" in _one_line(caught)


@pytest.mark.parametrize("at", [0, 1, -2, -1])
def test_any_byte_of_checksums_json_counts_even_a_space(
    synthetic_stores: dict[str, Path], tmp_path: Path, at: int
) -> None:
    store = _copy(synthetic_stores["train"], tmp_path)
    _flip(store / CHECKSUMS_FILE, at=at)
    own = re.escape("checksums.json does not match its own checksum")
    with pytest.raises(StoreCorruptError, match=own):
        SceneStore(store)


def test_summary_json_a_missing_and_an_extra_file(
    synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    store = _copy(synthetic_stores["train"], tmp_path)
    _flip(store / "summary.json")
    with pytest.raises(StoreCorruptError, match=re.escape("summary.json")):
        SceneStore(store).summary()
    store = _copy(synthetic_stores["val"], tmp_path / "b")
    (store / "stray.txt").write_text("x")
    with pytest.raises(StoreCorruptError, match=re.escape("stray.txt is not in checksums.json")):
        SceneStore(store).verify()
    (store / "stray.txt").unlink()
    (store / AGENTS_TABLE).unlink()
    with pytest.raises(StoreCorruptError, match=f"{AGENTS_TABLE} is missing"):
        SceneStore(store).verify()


def test_an_intact_store_verifies_and_reads_as_zarr_does(synthetic_stores: dict[str, Path]) -> None:
    store = SceneStore(synthetic_stores["train"])
    store.verify()
    group = zarr.open_group(synthetic_stores["train"] / STORE_ZARR, mode="r")
    node = group["agents/position"]
    assert isinstance(node, zarr.Array)
    np.testing.assert_array_equal(store.read_scenes(0, store.num_scenes)["position"], node[...])


def test_the_sidecars_carry_page_checksums(
    synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    """A byte changed inside a data page fails pyarrow's page-checksum verification (so the
    checksums are written); the same damage to a file written without them goes unseen."""
    source = synthetic_stores["train"] / AGENTS_TABLE
    table = pq.read_table(source)
    plain = tmp_path / "plain.parquet"
    checked = tmp_path / "checked.parquet"
    for path, crc in ((plain, False), (checked, True)):
        pq.write_table(
            table, path, compression="none", use_dictionary=False, write_page_checksum=crc
        )
        column = pq.ParquetFile(path).metadata.row_group(0).column(0)  # scene, int64
        _flip(path, at=column.data_page_offset + column.total_compressed_size - 5)  # a value
    changed = pq.read_table(plain, page_checksum_verification=True)  # no checksum to fail
    assert changed["scene"] != table["scene"]  # the damage read back as data
    with pytest.raises(OSError, match="CRC"):
        pq.read_table(checked, page_checksum_verification=True)
    assert pq.read_table(pa.BufferReader(source.read_bytes()), page_checksum_verification=True)


def _as_version_1(store: Path, zarr_dir: str) -> None:
    meta = store / zarr_dir / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["format_version"] = 1
    meta.write_text(json.dumps(doc))
    (store / CHECKSUMS_FILE).unlink()


def test_an_older_store_or_mask_cache_says_what_to_re_run(
    synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    store = _copy(synthetic_stores["train"], tmp_path)
    _as_version_1(store, STORE_ZARR)
    with pytest.raises(StoreFormatError) as caught:
        SceneStore(store)
    assert f"format_version 1, this code reads {FORMAT_VERSION}" in _one_line(caught)
    assert "re-run `decamp transform`" in str(caught.value)
    masks = _copy(synthetic_stores["masks"], tmp_path / "m")
    _as_version_1(masks, MASKS_ZARR)
    with pytest.raises(
        StoreFormatError, match=f"reads {MASK_FORMAT_VERSION}.*re-run `decamp mask`"
    ):
        MaskStore(masks)


@pytest.mark.parametrize("array", [MaskArray.HISTORY, MaskArray.FUTURE, MaskArray.LANE])
def test_a_byte_changed_in_a_mask_chunk_is_named(
    synthetic_stores: dict[str, Path], tmp_path: Path, array: str
) -> None:
    masks = _copy(synthetic_stores["masks"], tmp_path)
    (chunk,) = [
        p for p in (masks / MASKS_ZARR / array).rglob("*") if p.is_file() and "/c/" in p.as_posix()
    ]
    _flip(chunk, at=3)
    cache = MaskStore(masks)
    with pytest.raises(StoreCorruptError) as caught:
        cache.verify()
    message = _one_line(caught)
    assert f"mask cache {masks}: array {array}, chunk 0" in message
    assert "re-run `decamp mask`" in message
    with pytest.raises(StoreCorruptError, match=f"array {array}, chunk 0"):
        cache.read(array, 0, 1)


def test_mask_metadata_and_summary_are_checked(
    synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    masks = _copy(synthetic_stores["masks"], tmp_path)
    _flip(masks / "summary.json")
    with pytest.raises(StoreCorruptError, match=re.escape("summary.json")):
        MaskStore(masks).summary()
    _flip(masks / MASKS_ZARR / "history" / "zarr.json")
    with pytest.raises(StoreCorruptError, match=re.escape("history/zarr.json")):
        MaskStore(masks)


def test_a_pointer_follows_its_store_and_refuses_one_that_changed(
    synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    shared = _copy(synthetic_stores["val"], tmp_path / "shared")
    seed = tmp_path / "s0" / "val"
    pointer = write_pointer(seed, shared)
    assert sorted(p.name for p in seed.iterdir()) == ["shared.json"]
    assert pointer["scenes"] == SceneStore(shared).num_scenes
    opened = SceneStore(seed)
    assert opened.path == shared and opened.named == seed
    np.testing.assert_array_equal(opened.theta, SceneStore(shared).theta)
    # the shared store re-built with other content: the pointer is stale, never followed
    (shared / "summary.json").write_text("{}")
    write_checksums(shared)
    with pytest.raises(StoreFormatError, match="whose content changed since"):
        SceneStore(seed)
    _flip(seed / "shared.json", at=-1)
    with pytest.raises(StoreFormatError, match=re.escape("shared.json is unreadable")):
        resolve_store_dir(seed)
    write_placeholder(seed, "data.source=synthetic is transformed per seed")
    with pytest.raises(FileNotFoundError, match=r"a placeholder \(data\.source=synthetic"):
        SceneStore(seed)
