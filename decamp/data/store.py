"""The scene store: ego-frame scenes, CSR-flat in a sharded Zarr v3 group, plus sidecars.

Layout of a store directory ``out_dir`` (``data/scenes/<split>/``)::

    store.zarr/            zarr v3 group, Blosc-zstd (byte shuffle), sharded
      agents/position      (A, T, 2) float32   ego frame; zeros where not valid
      agents/heading       (A, T)    float32   radians in (-pi, pi]
      agents/velocity      (A, T, 2) float32   ego frame
      agents/valid         (A, T)    bool
      agents/type          (A,)      uint8     index into constants.OBJECT_TYPES
      agents/category      (A,)      uint8     av2 TrackCategory value
      lanes/points         (L, P, 2) float32   centerline, P evenly spaced points, ego frame
      lanes/type           (L,)      uint8     index into constants.LANE_TYPES
      lanes/width          (L,)      float32   metres
      lanes/intersection   (L,)      bool
      scenes/agent_offset  (S+1,)    int64     scene s owns agent rows [off[s], off[s+1])
      scenes/lane_offset   (S+1,)    int64
      scenes/origin        (S, 2)    float64   AV city position at CURRENT_STEP
      scenes/theta         (S,)      float64   AV city heading at CURRENT_STEP
    scenes.parquet         scene, scenario_id, city, num_agents, num_lanes, agent_offset,
                           lane_offset, focal_row (local row of the focal track)
    agents.parquet         scene, row (local), track_id, object_type, category
    rejects.parquet        scenario_id, reason, detail: every entry of the raw split dir not used
    dropped_lanes.parquet  scenario_id, lane_id, reason, detail: lane segments left out of a
                           stored scene (the scene is kept; see decamp.data.av2io.LaneDrop)
    summary.json           counts, rejects and dropped lanes by reason, params (no timings:
                           byte-reproducible)
    checksums.json         size and CRC32C of every other file (decamp.data.checksums)

T = ``TOTAL_STEPS`` for every split (test scenes have ``valid`` False for the future). Within a
scene the agent rows are: the AV, then the focal track, then the other kept tracks sorted by
``track_id`` (string order); lanes by ascending lane id.

Chunking: scene arrays are chunked by ``chunk_scenes`` scenes; agent (lane) arrays by the
number of agent (lane) rows of the first ``chunk_scenes`` scenes, i.e. the mean rows per scene
times ``chunk_scenes``, so one row chunk holds about one scene chunk. A shard file holds
``shard_chunks`` chunks. Rows are written in whole, aligned chunks as they stream in (only the
last chunk is partial), so the bytes depend only on the scenes, not on how they were batched.
Each chunk is encoded by zarr and appended to its shard file once (:class:`_ShardWriter`; the
shard files are byte-identical to zarr's own), so the writer holds about one chunk of rows and
the cost per scene stays flat however many scenes a shard or a split holds.

Checksums (format version 2): every chunk ends with its CRC32C (zarr's ``crc32c`` codec after
Blosc), checked on every read; the Parquet sidecars carry page checksums (verified when
read); ``checksums.json`` holds the size and CRC32C of every file, checked for the metadata
when a store is opened, for a sidecar when it is read, and for every byte by
:meth:`SceneStore.verify` (what the reading commands run first). A mismatch is a
:class:`decamp.data.checksums.StoreCorruptError` naming the store, the array and the chunk.
A store of an older format is refused with "re-run `decamp transform`".

Reading (:class:`RowReader`): a row range is decoded straight from the shard files (the
shard's index read once, its CRC32C checked; only the inner chunks the range touches read
and Blosc-decompressed; the last :data:`DECODED_CHUNKS` decoded chunks kept per array), which
equals zarr's read at ~0.4x its cost (benchmarks/read_ab.py: 0.12 against 0.31 ms/scene on the
bench store, mostly decompression); an array of any other layout is read through zarr.

Shared stores: a real data set is stored once for every seed (:class:`decamp.choices.DataScope`),
so each seed's store directory holds only ``shared.json`` (:func:`write_pointer`): the relative
path of the one store and the MD5 of its ``checksums.json``, which pins its content (DVC sees
the pointer change whenever the store does). :class:`SceneStore` follows it, and refuses one
whose store changed since. A stage with nothing to store writes ``placeholder.json``
(:func:`write_placeholder`), which no reader opens.

Atomic (:mod:`decamp.atomic`): everything is built in ``<out_dir>.tmp-<pid>-<random>``,
fsynced, and swapped in for ``out_dir`` at the end, with no moment at which neither the old
nor the new store exists on disk; a build dir left by a killed run (its process gone) is
removed by the next run, which also puts back an old store a crash left renamed aside.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Literal

import google_crc32c
import numpy as np
import numpy.typing as npt
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from numcodecs import blosc
from zarr.codecs import (
    BloscCodec,
    BytesCodec,
    Crc32cCodec,
    ShardingCodec,
    ShardingCodecIndexLocation,
    TransposeCodec,
)

# zarr internals, for the direct shard writer: pinned in pyproject.toml to the tested zarr
# (3.1.6; 3.0.8-3.1.5 lack AsyncArray.config)
from zarr.core.buffer import default_buffer_prototype
from zarr.core.chunk_grids import RegularChunkGrid
from zarr.core.codec_pipeline import BatchedCodecPipeline, fill_value_or_default
from zarr.core.metadata.v3 import ArrayV3Metadata
from zarr.core.sync import sync as zarr_sync
from zarr.storage import LocalStore, MemoryStore

from decamp import atomic
from decamp.constants import HISTORY_STEPS, OBJECT_TYPES, TOTAL_STEPS
from decamp.data.checksums import (
    CHECKSUMS_FILE,
    FileSum,
    Owner,
    StoreCorruptError,
    StoreFormatError,
    canonical_json,
    read_canonical_json,
    read_checked,
    read_checksums,
    verify_dir,
    write_checksums,
)

#: 2: chunk CRC32C, Parquet page checksums, checksums.json (1: none of them).
FORMAT_VERSION = 2
#: What a reader of a scene store tells the user to do about a bad one.
TRANSFORM_REMEDY = "re-run `decamp transform`"
ZARR_JSON = "zarr.json"
STORE_ZARR = "store.zarr"
SCENES_TABLE = "scenes.parquet"
AGENTS_TABLE = "agents.parquet"
REJECTS_TABLE = "rejects.parquet"
DROPPED_LANES_TABLE = "dropped_lanes.parquet"
SUMMARY_FILE = "summary.json"
#: A store directory holding only this file is the shared store it names.
POINTER_FILE = "shared.json"
#: A store directory holding only this file has no store (the other scope's stage has it).
PLACEHOLDER_FILE = "placeholder.json"
POINTER_FORMAT = 1
ROW_ORDER = "AV, focal track, then other kept tracks by track_id (string order); lanes by lane id"
XY = 2
#: Blosc-zstd, byte shuffle. Level 1: ~0.2 ms/scene to encode and within 5% of the size of
#: level 5 (which costs ~1 ms/scene); lz4 encodes faster but is ~10% larger. 1 MiB blocks:
#: more context for zstd, ~5% smaller and faster than the default block size.
COMPRESSOR = BloscCodec(cname="zstd", clevel=1, shuffle="shuffle", blocksize=1 << 20)
#: Every chunk's CRC32C, appended after compression (zarr v3's ``crc32c`` codec).
CHUNK_CHECKSUM = Crc32cCodec()
#: The bytes-to-bytes codecs of every array: compress, then checksum.
CHUNK_COMPRESSORS = (COMPRESSOR, CHUNK_CHECKSUM)
#: (rows, T, 2) arrays are stored as (rows, 2, T): x and y each run along time, ~10% smaller.
XY_LAST_TO_MIDDLE = TransposeCodec(order=(0, 2, 1))
PARQUET_COMPRESSION = "zstd"

AGENT_ARRAYS = ("position", "heading", "velocity", "valid", "type", "category")
LANE_ARRAYS = ("points", "type", "width", "intersection")
SCENE_ARRAYS = ("agent_offset", "lane_offset", "origin", "theta")
#: read_scenes() key of each lane array (agent arrays keep their name).
LANE_KEYS = {name: f"lane_{name}" for name in LANE_ARRAYS}
LANE_KEYS["points"] = "lane_points"

SCENES_SCHEMA = {
    "scene": pl.Int64,
    "scenario_id": pl.String,
    "city": pl.String,
    "num_agents": pl.Int32,
    "num_lanes": pl.Int32,
    "agent_offset": pl.Int64,
    "lane_offset": pl.Int64,
    "focal_row": pl.Int32,
}
AGENTS_SCHEMA = {
    "scene": pl.Int64,
    "row": pl.Int32,
    "track_id": pl.String,
    "object_type": pl.String,
    "category": pl.UInt8,
}
REJECTS_SCHEMA = {"scenario_id": pl.String, "reason": pl.String, "detail": pl.String}
#: lane_id is null for a segment without a usable id.
DROPPED_LANES_SCHEMA = {
    "scenario_id": pl.String,
    "lane_id": pl.Int64,
    "reason": pl.String,
    "detail": pl.String,
}
_OBJECT_TYPE_NAMES = np.array([t.value for t in OBJECT_TYPES], dtype=object)


@dataclass
class SceneMeta:
    """The per-scene values and per-agent labels of S scenes (A agents): what the writer
    needs besides the row arrays, and the part of :class:`SceneRows` it concatenates alone."""

    origin: npt.NDArray[np.float64]  # (S, 2)
    theta: npt.NDArray[np.float64]  # (S,)
    num_agents: npt.NDArray[np.int64]  # (S,)
    num_lanes: npt.NDArray[np.int64]  # (S,)
    focal_row: npt.NDArray[np.int64]  # (S,)
    type: npt.NDArray[np.uint8]  # (A,)
    category: npt.NDArray[np.uint8]  # (A,)
    scenario_id: list[str]
    city: list[str]
    track_id: list[str]

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_id)

    @classmethod
    def of(cls, parts: Sequence[SceneMeta]) -> SceneMeta:
        """The meta fields of ``parts`` (non-empty), concatenated."""
        return SceneMeta(**_concat_fields(SceneMeta, parts))


@dataclass
class SceneRows(SceneMeta):
    """S ego-frame scenes, packed flat: what the transform hands the writer.

    A agent rows, L lane rows, P lane points, T = TOTAL_STEPS.

    Attributes:
        position: (A, T, 2) float32.
        heading: (A, T) float32.
        velocity: (A, T, 2) float32.
        valid: (A, T) bool.
        type: (A,) uint8.
        category: (A,) uint8.
        lane_points: (L, P, 2) float32.
        lane_type: (L,) uint8.
        lane_width: (L,) float32.
        lane_intersection: (L,) bool.
        num_agents: (S,) int64.
        num_lanes: (S,) int64.
        origin: (S, 2) float64.
        theta: (S,) float64.
        focal_row: (S,) int64, local row of the focal track.
        scenario_id: S scenario ids.
        city: S city names.
        track_id: A track ids.
    """

    position: npt.NDArray[np.float32]
    heading: npt.NDArray[np.float32]
    velocity: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    lane_points: npt.NDArray[np.float32]
    lane_type: npt.NDArray[np.uint8]
    lane_width: npt.NDArray[np.float32]
    lane_intersection: npt.NDArray[np.bool_]

    @classmethod
    def concat(cls, parts: list[SceneRows], lane_points: int) -> SceneRows:
        """Pack several (possibly zero) scene groups into one."""
        if not parts:
            return cls.empty(lane_points)
        return cls(**_concat_fields(cls, parts))

    @classmethod
    def empty(cls, lane_points: int) -> SceneRows:
        """No scenes."""
        T = TOTAL_STEPS
        return cls(
            position=np.zeros((0, T, XY), np.float32),
            heading=np.zeros((0, T), np.float32),
            velocity=np.zeros((0, T, XY), np.float32),
            valid=np.zeros((0, T), bool),
            type=np.zeros(0, np.uint8),
            category=np.zeros(0, np.uint8),
            lane_points=np.zeros((0, lane_points, XY), np.float32),
            lane_type=np.zeros(0, np.uint8),
            lane_width=np.zeros(0, np.float32),
            lane_intersection=np.zeros(0, bool),
            num_agents=np.zeros(0, np.int64),
            num_lanes=np.zeros(0, np.int64),
            origin=np.zeros((0, XY), np.float64),
            theta=np.zeros(0, np.float64),
            focal_row=np.zeros(0, np.int64),
            scenario_id=[],
            city=[],
            track_id=[],
        )


def _concat_fields(cls: type, parts: Sequence[SceneMeta]) -> dict[str, Any]:
    """The fields of dataclass ``cls``, each concatenated over ``parts`` (non-empty) in order:
    list fields chained, array fields by ``np.concatenate`` along axis 0."""
    out: dict[str, Any] = {}
    for f in fields(cls):
        values = [getattr(p, f.name) for p in parts]
        if isinstance(values[0], list):
            out[f.name] = [v for part in values for v in part]
        else:
            out[f.name] = np.concatenate(values, axis=0)
    return out


#: Empty entry of a shard index (zarr v3 sharding spec).
_NO_CHUNK = np.iinfo(np.uint64).max
_DEFAULT_INDEX_CODECS = (BytesCodec(endian="little"), Crc32cCodec())


#: dtype kinds (bool, signed, unsigned, float) whose "equals a fill value of all-zero bytes" is
#: "all bytes zero" in zarr's empty-chunk test (floats are compared bitwise against 0.0).
_ZERO_TESTED_KINDS = "biuf"
#: Bytes looked at first by :func:`_all_zero_bytes` (a chunk with data is told apart there).
_ZERO_PROBE_BYTES = 64


def _all_zero_bytes(rows: np.ndarray) -> bool:
    """Whether every byte of an array is zero: zarr's ``NDBuffer.all_equal(fill)`` for a fill
    value of zero bytes (~6x less than its elementwise void comparison, and most chunks
    answer within the first bytes)."""
    flat = np.ascontiguousarray(rows).reshape(-1).view(np.uint8)
    return not (flat[:_ZERO_PROBE_BYTES].any() or flat.any())


class _ShardWriter:
    """Writes one zarr array's shards chunk by chunk, each byte once.

    zarr rewrites a whole shard on every partial write, so appending chunk by chunk to a shard
    of K chunks costs O(K²) bytes of I/O (measured: the write cost per scene doubles by the end
    of a 16-chunk shard) and holds the shard in memory. Instead each chunk is encoded by zarr
    itself (a one-chunk in-memory array with the target's inner codecs, so the bytes are exactly
    what zarr would store), appended to the shard file, and the shard index (zarr v3 sharding
    spec: ``(offset, nbytes)`` little-endian uint64 per inner chunk, then its CRC32C; index at
    the end) is written when the shard is complete. Memory: one chunk.
    """

    def __init__(self, target: zarr.Array) -> None:
        (sharding,) = target.metadata.codecs  # type: ignore[union-attr]
        if not (
            isinstance(sharding, ShardingCodec)
            and sharding.index_location == ShardingCodecIndexLocation.end
            and tuple(sharding.index_codecs) == _DEFAULT_INDEX_CODECS
        ):
            raise ValueError(f"{target.path}: expected a default-indexed sharded array")
        store = target.store_path.store
        if not isinstance(store, LocalStore):
            raise TypeError(f"{target.path}: shards are written to a local store only")
        self.target = target
        self.root = Path(store.root) / target.store_path.path
        self.chunk_shape = tuple(int(n) for n in sharding.chunk_shape)
        self.per_shard = int(target.shards[0]) // self.chunk_shape[0]  # type: ignore[index]
        self.stage = zarr.create_array(
            MemoryStore(),
            shape=self.chunk_shape,
            dtype=target.dtype,
            chunks=self.chunk_shape,
            filters=target.filters,
            serializer=target.serializer or "auto",
            compressors=target.compressors,
            fill_value=target.fill_value,
        )
        self.stage_key = self.stage.metadata.encode_chunk_key((0,) * len(self.chunk_shape))
        # zarr's own codecs (the stage's pipeline, evolved for its dtype), to call one by one
        inner = self.stage._async_array
        pipeline = inner.codec_pipeline
        self.codecs: list[Any] = []
        if isinstance(pipeline, BatchedCodecPipeline):
            self.codecs = [
                *pipeline.array_array_codecs,
                pipeline.array_bytes_codec,
                *pipeline.bytes_bytes_codecs,
            ]
        self.chunk_spec = inner.metadata.get_chunk_spec(
            (0,) * len(self.chunk_shape), inner.config, default_buffer_prototype()
        )
        self.direct = bool(self.codecs) and all(hasattr(c, "_encode_sync") for c in self.codecs)
        # a fill value whose bytes are all zero (0, 0.0 but not -0.0, False): zarr's "chunk
        # equals the fill value" is then "every byte of the chunk is zero", for these dtypes
        fill = np.asarray(fill_value_or_default(self.chunk_spec), dtype=target.dtype)
        self.zero_fill = target.dtype.kind in _ZERO_TESTED_KINDS and not fill.tobytes().strip(b"\0")
        self.shard = -1
        self.file: BinaryIO | None = None
        self.index = np.full((self.per_shard, 2), _NO_CHUNK, dtype="<u8")
        self.offset = 0

    def _encode(self, rows: np.ndarray) -> bytes | None:
        """zarr's encoding of one chunk (rows padded with the fill value), None if all fill."""
        if rows.shape[0] < self.chunk_shape[0]:
            full = np.full(self.chunk_shape, self.target.fill_value, dtype=rows.dtype)
            full[: rows.shape[0]] = rows
            rows = full
        if self.direct and rows.dtype == self.target.dtype:
            return self._encode_direct(rows)
        return self._encode_staged(rows)

    def _encode_direct(self, rows: np.ndarray) -> bytes | None:
        """What writing the chunk into the stage does (zarr's ``write_batch``: the empty-chunk
        test, then ``encode_batch``), calling each codec's synchronous encoder in turn: the same
        codec objects on the same chunk, without the event loop, the hand-offs to its worker
        threads and the round trip through the in-memory store (~0.05 ms/scene)."""
        spec = self.chunk_spec
        chunk = spec.prototype.nd_buffer.from_numpy_array(rows)
        if not spec.config.write_empty_chunks and (
            _all_zero_bytes(rows)
            if self.zero_fill
            else chunk.all_equal(fill_value_or_default(spec))
        ):
            return None
        data: Any = chunk
        for codec in self.codecs:
            data = codec._encode_sync(data, spec)
            spec = codec.resolve_metadata(spec)
        encoded: bytes = data.to_bytes()
        return encoded

    def _encode_staged(self, rows: np.ndarray) -> bytes | None:
        """zarr's encoding of one chunk, by writing it into the one-chunk stage array."""
        self.stage[...] = rows
        store = self.stage.store_path.store
        data = zarr_sync(store.get(self.stage_key, prototype=default_buffer_prototype()))
        if data is None:
            return None
        zarr_sync(store.delete(self.stage_key))
        return data.to_bytes()

    def write(self, chunk: int, rows: np.ndarray) -> None:
        """Rows of inner chunk number ``chunk`` (all of its rows; fewer only for the last)."""
        shard, slot = divmod(chunk, self.per_shard)
        if shard != self.shard:
            self.close()
            self.shard = shard
        encoded = self._encode(rows)
        if encoded is not None:
            if self.file is None:
                key = self.target.metadata.encode_chunk_key((shard,) + (0,) * (rows.ndim - 1))
                path = self.root / key
                path.parent.mkdir(parents=True, exist_ok=True)
                self.file = path.open("wb")
                self.offset = 0
            self.file.write(encoded)
            self.index[slot] = (self.offset, len(encoded))
            self.offset += len(encoded)
        if slot == self.per_shard - 1:
            self.close()

    def close(self) -> None:
        """Finish the current shard: its index and checksum."""
        if self.file is not None:
            index = self.index.tobytes()
            self.file.write(index + np.uint32(google_crc32c.value(index)).astype("<u4").tobytes())
            self.file.close()
        self.file = None
        self.index[:] = _NO_CHUNK


class _RowAppender:
    """Appends rows to a group of same-length zarr arrays in whole, aligned chunks.

    Rows are buffered until a whole chunk is there, then go to each array's
    :class:`_ShardWriter`; :meth:`finish` writes the last (partial) chunk and sets the shapes.
    """

    def __init__(self, arrays: dict[str, zarr.Array], chunk_rows: int) -> None:
        self.arrays = arrays
        self.shards = {k: _ShardWriter(arr) for k, arr in arrays.items()}
        self.chunk_rows = chunk_rows
        self.written = 0  # rows handed to the stagers
        self.pending: dict[str, list[np.ndarray]] = {k: [] for k in arrays}
        self.buffered = 0

    def append(self, values: Mapping[str, np.ndarray]) -> None:
        self.extend([values])

    def extend(self, parts: Sequence[Mapping[str, np.ndarray]]) -> None:
        """Append the rows of several parts, in order (concatenated only into whole chunks)."""
        for values in parts:
            n = {len(v) for v in values.values()}
            if len(n) != 1:
                raise ValueError(f"rows of unequal length appended: {n}")
            for k, v in values.items():
                self.pending[k].append(v)
            self.buffered += n.pop()
        if self.buffered >= self.chunk_rows:
            self.flush(whole_chunks_only=True)

    def flush(self, whole_chunks_only: bool = False) -> None:
        take = self.buffered
        if whole_chunks_only:
            take = (self.buffered // self.chunk_rows) * self.chunk_rows
        if take == 0:
            return
        first = self.written // self.chunk_rows  # written is always chunk-aligned here
        for k, shards in self.shards.items():
            data = np.concatenate(self.pending[k], axis=0)
            for i, lo in enumerate(range(0, take, self.chunk_rows)):
                shards.write(first + i, data[lo : lo + self.chunk_rows][: take - lo])
            self.pending[k] = [data[take:]]
        self.written += take
        self.buffered -= take

    def finish(self) -> None:
        """Write what is left, store the last shards, set the arrays' length."""
        self.flush()
        for k, shards in self.shards.items():
            shards.close()
            arr = self.arrays[k]
            arr.resize((self.written, *arr.shape[1:]))


class _TableAppender:
    """Streams a polars table to Parquet, one row group per ``chunk_scenes`` scenes."""

    def __init__(self, path: Path, schema: Mapping[str, Any], chunk_scenes: int) -> None:
        self.schema = dict(schema)
        self.chunk_scenes = chunk_scenes
        empty = pl.DataFrame(schema=self.schema).to_arrow()
        self.writer = pq.ParquetWriter(
            path, empty.schema, compression=PARQUET_COMPRESSION, write_page_checksum=True
        )
        self.pending: list[pl.DataFrame] = []
        self.next_boundary = chunk_scenes  # scene index where the next row group ends

    def append(self, frame: pl.DataFrame, scenes_seen: int | None = None) -> None:
        """Add rows; with ``scenes_seen`` (scenes appended so far) write whole scene chunks."""
        self.pending.append(frame)
        if scenes_seen is None:
            return
        while scenes_seen >= self.next_boundary:
            data = pl.concat(self.pending)
            cut = int(np.searchsorted(data["scene"].to_numpy(), self.next_boundary))
            self._write(data[:cut])
            self.pending = [data[cut:]]
            self.next_boundary += self.chunk_scenes

    def _write(self, frame: pl.DataFrame) -> None:
        if frame.height:
            self.writer.write_table(frame.to_arrow())

    def close(self) -> None:
        if self.pending:
            self._write(pl.concat(self.pending))
        self.pending = []
        self.writer.close()


class SceneStoreWriter:
    """Builds a scene store in a temporary dir beside ``out_dir``; :meth:`commit` swaps it in.

    Use as a context manager: leaving the block by an exception removes the temporary dir, and
    ``out_dir`` (an earlier complete store, if any) is untouched.

    Args:
        out_dir: the final store directory.
        split: split name, recorded in the attrs.
        lane_points: P.
        params: the transform params used (recorded in attrs and summary).
        chunk_scenes: scenes per chunk.
        shard_chunks: chunks per shard file.
    """

    def __init__(
        self,
        out_dir: Path,
        *,
        split: str,
        lane_points: int,
        params: Mapping[str, Any],
        chunk_scenes: int,
        shard_chunks: int,
    ) -> None:
        if chunk_scenes < 1 or shard_chunks < 1:
            raise ValueError(
                f"chunk_scenes and shard_chunks must be >= 1, got {chunk_scenes}, {shard_chunks}"
            )
        self.out_dir = Path(out_dir)
        self.split = split
        self.lane_points = lane_points
        self.params = dict(params)
        self.chunk_scenes = chunk_scenes
        self.shard_chunks = shard_chunks
        self.tmp = atomic.new_temp_dir(self.out_dir)
        self.root = zarr.open_group(self.tmp / STORE_ZARR, mode="w", zarr_format=3)
        self.scenes_table = _TableAppender(self.tmp / SCENES_TABLE, SCENES_SCHEMA, chunk_scenes)
        self.agents_table = _TableAppender(self.tmp / AGENTS_TABLE, AGENTS_SCHEMA, chunk_scenes)
        self.rejects_table = _TableAppender(self.tmp / REJECTS_TABLE, REJECTS_SCHEMA, chunk_scenes)
        self.dropped_lanes_table = _TableAppender(
            self.tmp / DROPPED_LANES_TABLE, DROPPED_LANES_SCHEMA, chunk_scenes
        )
        self.num_scenes = 0
        self.num_agents = 0
        self.num_lanes = 0
        self.rejects_by_reason: dict[str, int] = {}
        self.dropped_lanes_by_reason: dict[str, int] = {}
        self._early: list[SceneRows] = []  # scenes held until the row chunk sizes are known
        self._agents: _RowAppender | None = None
        self._lanes: _RowAppender | None = None
        self._scenes: _RowAppender | None = None
        self._offsets: _RowAppender | None = None
        self._finished = False
        self._committed = False

    # ----------------------------------------------------------------- arrays
    def _create(self, name: str, rows_shape: tuple[int, ...], dtype: Any, chunk_rows: int) -> Any:
        steps_by_xy = len(rows_shape) > 1 and rows_shape[-1] == XY  # (rows, T, 2)
        return self.root.create_array(
            name,
            shape=(0, *rows_shape),
            dtype=dtype,
            chunks=(chunk_rows, *rows_shape),
            shards=(chunk_rows * self.shard_chunks, *rows_shape),
            filters=[XY_LAST_TO_MIDDLE] if steps_by_xy else None,
            compressors=CHUNK_COMPRESSORS,
            fill_value=0,
        )

    def _open_arrays(self, agent_chunk_rows: int, lane_chunk_rows: int) -> None:
        T, P, C = TOTAL_STEPS, self.lane_points, self.chunk_scenes
        agents = {
            "position": self._create("agents/position", (T, XY), np.float32, agent_chunk_rows),
            "heading": self._create("agents/heading", (T,), np.float32, agent_chunk_rows),
            "velocity": self._create("agents/velocity", (T, XY), np.float32, agent_chunk_rows),
            "valid": self._create("agents/valid", (T,), np.bool_, agent_chunk_rows),
            "type": self._create("agents/type", (), np.uint8, agent_chunk_rows),
            "category": self._create("agents/category", (), np.uint8, agent_chunk_rows),
        }
        lanes = {
            "points": self._create("lanes/points", (P, XY), np.float32, lane_chunk_rows),
            "type": self._create("lanes/type", (), np.uint8, lane_chunk_rows),
            "width": self._create("lanes/width", (), np.float32, lane_chunk_rows),
            "intersection": self._create("lanes/intersection", (), np.bool_, lane_chunk_rows),
        }
        scenes = {
            "origin": self._create("scenes/origin", (XY,), np.float64, C),
            "theta": self._create("scenes/theta", (), np.float64, C),
        }
        offsets = {
            "agent_offset": self._create("scenes/agent_offset", (), np.int64, C),
            "lane_offset": self._create("scenes/lane_offset", (), np.int64, C),
        }
        self._agents = _RowAppender(agents, agent_chunk_rows)
        self._lanes = _RowAppender(lanes, lane_chunk_rows)
        self._scenes = _RowAppender(scenes, C)
        self._offsets = _RowAppender(offsets, C)
        zero = np.zeros(1, np.int64)
        self._offsets.append({"agent_offset": zero, "lane_offset": zero})
        self.agent_chunk_rows, self.lane_chunk_rows = agent_chunk_rows, lane_chunk_rows

    def _start_arrays(self) -> None:
        """Size the row chunks from the first ``chunk_scenes`` scenes, then write them."""
        early = SceneRows.concat(self._early, self.lane_points)
        first = slice(0, self.chunk_scenes)
        agent_rows = max(1, int(early.num_agents[first].sum()))
        lane_rows = max(1, int(early.num_lanes[first].sum()))
        self._early = []
        self._open_arrays(agent_rows, lane_rows)
        if early.num_scenes:
            self._write_rows([early])

    def _write_rows(self, parts: Sequence[SceneRows]) -> None:
        """Write scene groups in order: their row arrays go to the appenders as they are (one
        concatenation, into whole chunks), the per-scene values and tables from
        :class:`SceneMeta`."""
        assert self._agents and self._lanes and self._scenes and self._offsets
        self._agents.extend([{k: getattr(p, k) for k in AGENT_ARRAYS} for p in parts])
        self._lanes.extend([{k: getattr(p, LANE_KEYS[k]) for k in LANE_ARRAYS} for p in parts])
        rows = SceneMeta.of(parts)
        self._scenes.append({"origin": rows.origin, "theta": rows.theta})
        agent_end = self.num_agents + np.cumsum(rows.num_agents)
        lane_end = self.num_lanes + np.cumsum(rows.num_lanes)
        self._offsets.append({"agent_offset": agent_end, "lane_offset": lane_end})

        S = rows.num_scenes
        scene = np.arange(self.num_scenes, self.num_scenes + S, dtype=np.int64)
        self.scenes_table.append(
            pl.DataFrame(
                {
                    "scene": scene,
                    "scenario_id": rows.scenario_id,
                    "city": rows.city,
                    "num_agents": rows.num_agents,
                    "num_lanes": rows.num_lanes,
                    "agent_offset": agent_end - rows.num_agents,
                    "lane_offset": lane_end - rows.num_lanes,
                    "focal_row": rows.focal_row,
                },
                schema=SCENES_SCHEMA,
            ),
            scenes_seen=self.num_scenes + S,
        )
        local_row = np.arange(len(rows.type)) - np.repeat(
            np.cumsum(rows.num_agents) - rows.num_agents, rows.num_agents
        )
        self.agents_table.append(
            pl.DataFrame(
                {
                    "scene": np.repeat(scene, rows.num_agents),
                    "row": local_row,
                    "track_id": rows.track_id,
                    "object_type": _OBJECT_TYPE_NAMES[rows.type],
                    "category": rows.category,
                },
                schema=AGENTS_SCHEMA,
            ),
            scenes_seen=self.num_scenes + S,
        )
        self.num_scenes += S
        self.num_agents += int(rows.num_agents.sum())
        self.num_lanes += int(rows.num_lanes.sum())

    # ----------------------------------------------------------------- public
    def append(self, rows: SceneRows | Sequence[SceneRows]) -> None:
        """Add scenes (in store order): one group, or several (written as their concatenation,
        which is never made: the row arrays are concatenated once, into whole chunks)."""
        parts = [rows] if isinstance(rows, SceneRows) else [r for r in rows if r.num_scenes]
        if not parts or parts[0].num_scenes == 0:
            return
        if self._agents is None:
            self._early.extend(parts)
            if sum(r.num_scenes for r in self._early) >= self.chunk_scenes:
                self._start_arrays()
            return
        self._write_rows(parts)

    def reject(self, scenario_id: str, reason: str, detail: str) -> None:
        """Record one scenario that could not be used."""
        self.rejects_table.append(
            pl.DataFrame(
                {"scenario_id": [scenario_id], "reason": [reason], "detail": [detail]},
                schema=REJECTS_SCHEMA,
            )
        )
        self.rejects_by_reason[reason] = self.rejects_by_reason.get(reason, 0) + 1

    def drop_lanes(self, rows: Sequence[tuple[str, int | None, str, str]]) -> None:
        """Record lane segments left out of stored scenes: (scenario_id, lane_id, reason,
        detail) each, in store order."""
        if not rows:
            return
        self.dropped_lanes_table.append(
            pl.DataFrame(rows, schema=DROPPED_LANES_SCHEMA, orient="row")
        )
        for _, _, reason, _ in rows:
            self.dropped_lanes_by_reason[reason] = self.dropped_lanes_by_reason.get(reason, 0) + 1

    def finish(self) -> None:
        """Write every pending row and close the tables; the counts are final after this."""
        if self._finished:
            return
        if self._agents is None:
            self._start_arrays()
        assert self._agents and self._lanes and self._scenes and self._offsets
        for appender in (self._agents, self._lanes, self._scenes, self._offsets):
            appender.finish()
        for table in self._tables():
            table.close()
        self._finished = True

    def commit(self, summary: Mapping[str, Any]) -> None:
        """Finish, write attrs and ``summary.json``, move the store into place.

        Args:
            summary: extra entries for ``summary.json`` (counts are added here).
        """
        self.finish()
        self.root.attrs.update(
            {
                "format_version": FORMAT_VERSION,
                "split": self.split,
                "lane_points": self.lane_points,
                "total_steps": TOTAL_STEPS,
                "chunk_scenes": self.chunk_scenes,
                "shard_chunks": self.shard_chunks,
                "agent_chunk_rows": self.agent_chunk_rows,
                "lane_chunk_rows": self.lane_chunk_rows,
                "num_scenes": self.num_scenes,
                "num_agents": self.num_agents,
                "num_lanes": self.num_lanes,
                "row_order": ROW_ORDER,
                "params": self.params,
            }
        )
        counts = {
            "split": self.split,
            "scenes": self.num_scenes,
            "agents": self.num_agents,
            "lanes": self.num_lanes,
            "rejects": sum(self.rejects_by_reason.values()),
            "rejects_by_reason": dict(sorted(self.rejects_by_reason.items())),
            "dropped_lanes": sum(self.dropped_lanes_by_reason.values()),
            "dropped_lanes_by_reason": dict(sorted(self.dropped_lanes_by_reason.items())),
            "params": self.params,
        }
        text = json.dumps({**counts, **summary}, indent=2, sort_keys=True) + "\n"
        (self.tmp / SUMMARY_FILE).write_text(text)
        write_checksums(self.tmp)
        atomic.commit_dir(self.tmp, self.out_dir)
        self._committed = True

    def _tables(self) -> tuple[_TableAppender, ...]:
        return (self.scenes_table, self.agents_table, self.rejects_table, self.dropped_lanes_table)

    def abort(self) -> None:
        """Drop the temporary build dir."""
        if not self._finished:
            for table in self._tables():
                table.writer.close()
        atomic.remove(self.tmp)

    def __enter__(self) -> SceneStoreWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self._committed:
            self.abort()


#: Decoded chunks the direct reader keeps per array (least recently used goes first): a scene
#: chunk's rows span about two row chunks, and the loader reads consecutive scene chunks.
DECODED_CHUNKS = 2
#: dtype kinds the direct reader decodes: bool, signed, unsigned, float.
_DIRECT_KINDS = "biuf"
#: Bytes of rows copied at a time out of a transposed chunk (fits in the CPU cache).
_COPY_BLOCK_BYTES = 1 << 18
#: A last axis at most this long is copied one index at a time out of a transposed chunk
#: (numpy's strided copy into a short, contiguous last axis is ~3x slower).
_SHORT_AXIS = 4
#: A Blosc(1) frame's header, and where it holds the decompressed size (little-endian uint32).
_BLOSC_HEADER_BYTES, _BLOSC_NBYTES = 16, slice(4, 8)
#: numpy's byte order character of each zarr ``bytes`` codec endian.
_BYTE_ORDER: dict[str, Literal["<", ">"]] = {"little": "<", "big": ">"}
#: Bytes per entry of a shard index (offset, nbytes: little-endian uint64) and of its CRC32C.
_INDEX_ENTRY_BYTES, _CRC_BYTES = 16, 4


@dataclass(frozen=True)
class _ChunkFiles:
    """Where a zarr v3 array's row chunks lie on disk and how one is decoded.

    A row chunk spans every axis but the first. It is either a whole chunk file (unsharded)
    or an inner chunk of a shard file (``per_shard`` of them per shard, indexed at its end).
    """

    root: Path  # the array's directory
    shape: tuple[int, ...]
    dtype: np.dtype[Any]  # native: what a read returns
    fill_value: Any
    chunk_rows: int
    per_shard: int  # row chunks per file: 1 when unsharded
    sharded: bool
    stored_dtype: np.dtype[Any]  # with the byte order of the bytes codec
    stored_shape: tuple[int, ...]  # a chunk's shape as serialised (after the transpose)
    order: tuple[int, ...] | None  # the transpose codec's order, None without one
    blosc: bool  # Blosc-compressed; else the bytes as they are
    checksum: bool  # every chunk ends with its CRC32C (zarr's crc32c codec)
    key: Any  # ArrayV3Metadata.encode_chunk_key
    name: str  # the array's path in its group, e.g. "agents/position"
    owner: Owner  # the store, for error messages

    def path(self, file: int) -> Path:
        return self.root / self.key((file,) + (0,) * (len(self.shape) - 1))

    def where(self, chunk: int) -> str:
        """``array agents/position, chunk 3 (rows 3072-4095) in shard file c/0/0/0``."""
        lo = chunk * self.chunk_rows
        rows = f"rows {lo}-{min(lo + self.chunk_rows, self.shape[0]) - 1}"
        file = self.path(chunk // self.per_shard).relative_to(self.root).as_posix()
        kind = "shard file" if self.sharded else "chunk file"
        return f"array {self.name}, chunk {chunk} ({rows}) in {kind} {file}"


#: The chain of a chunk the direct reader decodes: (transpose order or None, stored dtype,
#: stored shape, Blosc-compressed, CRC32C at the end).
_ChunkChain = tuple[tuple[int, ...] | None, np.dtype[Any], tuple[int, ...], bool, bool]


def _chunk_codecs(
    codecs: Sequence[Any], chunk_shape: tuple[int, ...], dtype: np.dtype[Any]
) -> _ChunkChain | None:
    """Parse a chunk's codec chain if the direct reader decodes it: an optional transpose,
    the bytes codec, an optional Blosc, an optional CRC32C; (order, stored dtype, stored
    shape, blosc, checksum) or None."""
    rest = list(codecs)
    order: tuple[int, ...] | None = None
    if rest and isinstance(rest[0], TransposeCodec):
        order = tuple(int(i) for i in rest.pop(0).order)
    if not rest or not isinstance(rest[0], BytesCodec):
        return None
    endian = rest.pop(0).endian
    blosc = bool(rest) and isinstance(rest[0], BloscCodec)
    rest = rest[int(blosc) :]
    checksum = bool(rest) and isinstance(rest[0], Crc32cCodec)
    if rest[int(checksum) :]:
        return None  # another bytes-to-bytes codec, or one in another order
    stored = dtype if endian is None else dtype.newbyteorder(_BYTE_ORDER[endian.value])
    shape = chunk_shape if order is None else tuple(chunk_shape[i] for i in order)
    return order, stored, shape, blosc, checksum


def _chunk_files(array: zarr.Array, owner: Owner) -> _ChunkFiles | None:
    """The direct reader's view of ``array``, or None where it reads through zarr: not a
    zarr v3 array in a local store, chunks that split an axis but the first, another codec
    chain, a nested or differently indexed shard, a dtype that is not bool/int/uint/float."""
    meta = array.metadata
    store = array.store_path.store
    if not (
        isinstance(meta, ArrayV3Metadata)
        and isinstance(store, LocalStore)
        and isinstance(meta.chunk_grid, RegularChunkGrid)
        and not meta.storage_transformers
        and len(meta.shape) >= 1
    ):
        return None
    dtype = np.dtype(array.dtype)
    shape = tuple(int(n) for n in meta.shape)
    grid = tuple(int(n) for n in meta.chunk_grid.chunk_shape)
    if dtype.kind not in _DIRECT_KINDS or grid[1:] != shape[1:]:
        return None
    codecs = list(meta.codecs)
    chunk_shape, per_shard, sharded = grid, 1, False
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        sharding = codecs[0]
        chunk_shape = tuple(int(n) for n in sharding.chunk_shape)
        if not (
            sharding.index_location == ShardingCodecIndexLocation.end
            and tuple(sharding.index_codecs) == _DEFAULT_INDEX_CODECS
            and chunk_shape[1:] == shape[1:]
            and grid[0] % chunk_shape[0] == 0
        ):
            return None
        codecs, per_shard, sharded = list(sharding.codecs), grid[0] // chunk_shape[0], True
    parsed = _chunk_codecs(codecs, chunk_shape, dtype)
    if parsed is None:
        return None
    order, stored_dtype, stored_shape, blosc, checksum = parsed
    return _ChunkFiles(
        root=Path(store.root) / array.store_path.path,
        shape=shape,
        dtype=dtype,
        fill_value=np.asarray(array.fill_value, dtype=dtype),
        chunk_rows=chunk_shape[0],
        per_shard=per_shard,
        sharded=sharded,
        stored_dtype=stored_dtype,
        stored_shape=stored_shape,
        order=order,
        blosc=blosc,
        checksum=checksum,
        key=meta.encode_chunk_key,
        name=array.path,
        owner=owner,
    )


def _read_at(path: Path, offset: int, nbytes: int | None) -> bytes | None:
    """``nbytes`` bytes of a file from ``offset`` (all of it with None), or None if there is
    no such file (zarr reads a missing chunk or shard as the fill value).

    Raises:
        StoreCorruptError: the range lies outside the file.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        size = os.fstat(fd).st_size
        want = size - offset if nbytes is None else nbytes
        if offset < 0 or offset + want > size:
            raise StoreCorruptError(
                f"{path}: bytes [{offset}, {offset + want}) asked for, the file has {size}; "
                "the store is truncated or corrupt"
            )
        data = os.pread(fd, want, offset)
    finally:
        os.close(fd)
    if len(data) != want:
        raise OSError(f"{path}: short read, {len(data)} of {want} bytes at {offset}")
    return data


def _copy_rows(dst: np.ndarray, src: np.ndarray) -> None:
    """``dst[...] = src`` for a transposed (strided) ``src`` of the same shape: in blocks of
    rows that fit in the cache and, for a short last axis, one index of it at a time."""
    R = src.shape[0]
    if src.flags.c_contiguous or R == 0:
        dst[...] = src
        return
    step = max(1, _COPY_BLOCK_BYTES // max(1, src[0].nbytes))
    short = src.ndim > 1 and src.shape[-1] <= _SHORT_AXIS
    for lo in range(0, R, step):  # a few dozen blocks per chunk
        hi = min(lo + step, R)
        if short:
            for k in range(src.shape[-1]):
                dst[lo:hi, ..., k] = src[lo:hi, ..., k]
        else:
            dst[lo:hi] = src[lo:hi]


class _DirectRows:
    """Row ranges of a zarr v3 array decoded from its files, without zarr's read machinery.

    For a row range only the row chunks it touches are read (``os.pread`` of their bytes;
    a shard's index once per shard, its CRC32C checked), each chunk's own CRC32C checked
    (where the array has the codec), Blosc-decompressed straight into an array
    (``numcodecs.blosc.decompress``), the transpose undone while the rows are copied out; the
    last :data:`DECODED_CHUNKS` decoded chunks are kept. The bytes are those of zarr's own
    codecs, so the result equals zarr's read (dtype, shape, values).
    """

    def __init__(self, files: _ChunkFiles) -> None:
        self.files = files
        self._index: dict[int, npt.NDArray[np.uint64] | None] = {}
        self._decoded: OrderedDict[int, np.ndarray | None] = OrderedDict()

    def _shard_index(self, shard: int) -> npt.NDArray[np.uint64] | None:
        """(per_shard, 2) offset and nbytes of each chunk of a shard (None: no shard file)."""
        if shard in self._index:
            return self._index[shard]
        f = self.files
        path = f.path(shard)
        index: npt.NDArray[np.uint64] | None = None
        index_bytes = f.per_shard * _INDEX_ENTRY_BYTES
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            size = -1
        if size >= 0:
            where = f"array {f.name}, shard file {path}"
            if size < index_bytes + _CRC_BYTES:
                raise f.owner.error(
                    f"{where}: {size} bytes, shorter than its shard index "
                    f"({index_bytes + _CRC_BYTES} bytes): the shard is truncated"
                )
            raw = _read_at(path, size - index_bytes - _CRC_BYTES, index_bytes + _CRC_BYTES)
            assert raw is not None
            stored = int(np.frombuffer(raw[index_bytes:], dtype="<u4")[0])
            computed = google_crc32c.value(raw[:index_bytes])
            if stored != computed:
                raise f.owner.error(
                    f"{where}: shard index checksum (CRC32C) {stored:#010x} does not match "
                    f"its bytes ({computed:#010x})"
                )
            index = np.frombuffer(raw[:index_bytes], dtype="<u8").reshape(f.per_shard, 2)
            present = index[:, 0] != _NO_CHUNK
            data_bytes = size - index_bytes - _CRC_BYTES
            if np.any(index[present].sum(axis=1) > data_bytes):
                raise f.owner.error(f"{where}: a shard index entry points past the chunk data")
        self._index[shard] = index
        return index

    def _read_chunk_bytes(self, chunk: int) -> bytes | None:
        """The encoded bytes of row chunk ``chunk``, None where it is not stored."""
        f = self.files
        if not f.sharded:
            return _read_at(f.path(chunk), 0, None)
        shard, slot = divmod(chunk, f.per_shard)
        index = self._shard_index(shard)
        if index is None or index[slot, 0] == _NO_CHUNK:
            return None
        offset, nbytes = (int(v) for v in index[slot])
        return _read_at(f.path(shard), offset, nbytes)

    def checked_bytes(self, chunk: int) -> memoryview | None:
        """The encoded bytes of row chunk ``chunk`` without its CRC32C, checked against it
        (None where the chunk is not stored).

        Raises:
            StoreCorruptError: naming the store, the array and the chunk.
        """
        f = self.files
        raw = self._read_chunk_bytes(chunk)
        if raw is None:
            return None
        data = memoryview(raw)
        if f.checksum:
            if len(data) < _CRC_BYTES:
                raise f.owner.error(f"{f.where(chunk)}: {len(data)} bytes, no room for a CRC32C")
            data, tail = data[:-_CRC_BYTES], data[-_CRC_BYTES:]
            stored, computed = int.from_bytes(tail, "little"), google_crc32c.value(data)
            if stored != computed:
                raise f.owner.error(
                    f"{f.where(chunk)}: CRC32C {stored:#010x} does not match its bytes "
                    f"({computed:#010x})"
                )
        return data

    def _decode(self, chunk: int) -> np.ndarray | None:
        """Row chunk ``chunk`` in its logical shape (a view of the stored layout), or None
        for a chunk that is all fill value."""
        f = self.files
        data = self.checked_bytes(chunk)
        if data is None:
            return None
        expected = math.prod(f.stored_shape) * f.stored_dtype.itemsize
        nbytes = len(data)
        if f.blosc:
            header = nbytes >= _BLOSC_HEADER_BYTES
            nbytes = int.from_bytes(data[_BLOSC_NBYTES], "little") if header else -1
        if nbytes != expected:
            raise f.owner.error(f"{f.where(chunk)}: decodes to {nbytes} bytes, expected {expected}")
        if f.blosc:
            stored = np.empty(f.stored_shape, dtype=f.stored_dtype)
            blosc.decompress(data, stored)
        else:
            stored = np.frombuffer(data, dtype=f.stored_dtype).reshape(f.stored_shape)
        if f.order is None:
            return stored
        return stored.transpose(tuple(int(i) for i in np.argsort(f.order)))

    def _chunk(self, chunk: int) -> np.ndarray | None:
        """Row chunk ``chunk`` decoded (kept among the last :data:`DECODED_CHUNKS`)."""
        if chunk in self._decoded:
            self._decoded.move_to_end(chunk)
            return self._decoded[chunk]
        decoded = self._decode(chunk)
        self._decoded[chunk] = decoded
        while len(self._decoded) > DECODED_CHUNKS:
            self._decoded.popitem(last=False)
        return decoded

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) (0 <= start <= stop <= rows), a new array of the array's dtype."""
        f = self.files
        R = f.chunk_rows
        out = np.empty((stop - start, *f.shape[1:]), dtype=f.dtype)
        for chunk in range(start // R, -(-stop // R)):  # the row chunks of the range, a few
            lo, hi = max(start, chunk * R), min(stop, (chunk + 1) * R)
            decoded = self._chunk(chunk)
            if decoded is None:
                out[lo - start : hi - start] = f.fill_value
            else:
                _copy_rows(out[lo - start : hi - start], decoded[lo - chunk * R : hi - chunk * R])
        return out


class RowReader:
    """A zarr array read as whole row slices (numpy out).

    Arrays laid out as the scene store's (zarr v3 on local disk; one row chunk spans every
    other axis; a chain of optional transpose, bytes, optional Blosc and optional CRC32C,
    sharded with the default index at the end or not) are decoded directly
    (:class:`_DirectRows`); any other array is read through zarr. One reader per thread (the
    decoded chunks it keeps are not locked).

    Args:
        array: the zarr array.
        owner: the store it belongs to, named in errors (default: its zarr directory).
    """

    def __init__(self, array: zarr.Array, owner: Owner | None = None) -> None:
        self.array = array
        store = array.store_path.store
        root = store.root if isinstance(store, LocalStore) else store
        self.owner = owner or Owner(f"zarr store {root}", "rewrite it")
        files = _chunk_files(array, self.owner)
        self.direct = None if files is None else _DirectRows(files)

    def read(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows [start, stop) (all rows by default; Python slice bounds).

        Raises:
            StoreCorruptError: a chunk (or shard index) whose bytes fail their checksum.
        """
        if self.direct is None:
            try:
                return np.asarray(self.array[start:stop])
            except ValueError as exc:  # zarr's crc32c codec: "Stored and computed checksum..."
                where = f"array {self.array.path}, rows [{start}, {stop})"
                raise self.owner.error(f"{where}: {exc}") from None
        lo, hi, _ = slice(start, stop).indices(self.direct.files.shape[0])
        return self.direct.read(lo, max(lo, hi))

    def locate(self, file: Path) -> None:
        """Raise the error of the first stored chunk of ``file`` (one of this array's chunk or
        shard files) whose bytes fail their checksum; return when every chunk passes."""
        if self.direct is None:
            return
        f = self.direct.files
        for number in range(-(-f.shape[0] // (f.chunk_rows * f.per_shard))):
            if f.path(number) == file:
                self.direct._index.pop(number, None)  # read the index afresh
                for chunk in range(number * f.per_shard, (number + 1) * f.per_shard):
                    self.direct.checked_bytes(chunk)
                return


def _array(root: zarr.Group, name: str, owner: Owner) -> RowReader:
    node = root[name]
    if not isinstance(node, zarr.Array):
        raise owner.error(f"{name} is not an array")
    return RowReader(node, owner)


def _format_version(zarr_json: bytes, owner: Owner) -> object:
    """The ``format_version`` attribute of a store's root ``zarr.json`` (None if absent)."""
    try:
        meta = json.loads(zarr_json)
        return meta.get("attributes", {}).get("format_version")
    except (ValueError, AttributeError):
        raise owner.error(f"{STORE_ZARR}/{ZARR_JSON} is not zarr metadata") from None


def open_checked(path: Path, zarr_dir: str, version: int, owner: Owner) -> dict[str, FileSum]:
    """Check a store's format version, its ``checksums.json`` and every zarr metadata file
    before zarr reads any of them.

    Args:
        path: the store directory.
        zarr_dir: its zarr group's directory name (``store.zarr``, ``masks.zarr``).
        version: the format version this code reads.
        owner: names the store; its remedy is what the version error says to re-run.

    Returns:
        The store's checked file sums.

    Raises:
        StoreFormatError: another format version (re-run the stage that writes it).
        StoreCorruptError: a missing or damaged ``checksums.json`` or metadata file.
    """
    root_meta = f"{zarr_dir}/{ZARR_JSON}"
    if not (path / CHECKSUMS_FILE).is_file():
        try:
            found = _format_version((path / root_meta).read_bytes(), owner)
        except FileNotFoundError:
            found = None
        if found != version:
            raise StoreFormatError(
                f"{owner.name}: format_version {found!r}, this code reads {version} (chunk "
                f"and page checksums); {owner.remedy}"
            )
    sums = read_checksums(path, owner)
    found = _format_version(read_checked(path, root_meta, sums, owner), owner)
    if found != version:
        raise StoreFormatError(
            f"{owner.name}: format_version {found!r}, this code reads {version}; {owner.remedy}"
        )
    for rel in sums:
        if rel.startswith(f"{zarr_dir}/") and rel.endswith(f"/{ZARR_JSON}"):
            read_checked(path, rel, sums, owner)
    return sums


def read_parquet_checked(
    path: Path, rel: str, sums: Mapping[str, FileSum], owner: Owner
) -> pl.DataFrame:
    """A Parquet sidecar: its file checked against ``checksums.json``, then decoded with
    every page checksum verified.

    Raises:
        StoreCorruptError: naming the store and the table.
    """
    data = read_checked(path, rel, sums, owner)
    try:
        table = pq.read_table(pa.BufferReader(data), page_checksum_verification=True)
    except (OSError, pa.ArrowException) as exc:
        raise owner.error(f"table {rel}: {str(exc).splitlines()[0]}") from None
    frame = pl.from_arrow(table)
    assert isinstance(frame, pl.DataFrame)
    return frame


def _checksums_md5(store_dir: Path) -> str:
    return hashlib.md5((store_dir / CHECKSUMS_FILE).read_bytes()).hexdigest()


def write_pointer(out_dir: Path, shared_dir: Path) -> dict[str, Any]:
    """Make ``out_dir`` a pointer to the scene store ``shared_dir`` (atomically).

    Returns:
        The pointer: ``store`` (``shared_dir`` relative to ``out_dir``), ``checksums_md5``,
        ``split``, ``scenes``.

    Raises:
        FileNotFoundError: no store at ``shared_dir``.
        StoreFormatError, StoreCorruptError: as :class:`SceneStore`.
    """
    store = SceneStore(shared_dir)
    if store.path != Path(shared_dir):
        raise StoreFormatError(f"scene store {shared_dir} is itself a pointer to {store.path}")
    pointer = {
        "format": POINTER_FORMAT,
        "store": os.path.relpath(Path(shared_dir).absolute(), Path(out_dir).absolute()),
        "checksums_md5": _checksums_md5(store.path),
        "split": store.split,
        "scenes": store.num_scenes,
    }
    with atomic.atomic_dir(out_dir) as tmp:
        (tmp / POINTER_FILE).write_bytes(canonical_json(pointer))
    return pointer


def write_placeholder(out_dir: Path, reason: str) -> None:
    """Make ``out_dir`` a placeholder (atomically): no store, and why."""
    doc = {"format": POINTER_FORMAT, "placeholder": reason}
    with atomic.atomic_dir(out_dir) as tmp:
        (tmp / PLACEHOLDER_FILE).write_bytes(canonical_json(doc))


def _reason(placeholder: Path) -> str:
    try:
        doc: Any = read_canonical_json(placeholder.read_bytes())
        return str(doc["placeholder"])
    except (ValueError, KeyError, TypeError):
        return f"{PLACEHOLDER_FILE} is unreadable"


def resolve_store_dir(path: Path) -> Path:
    """The directory of the scene store ``path`` names: itself, or the shared store its
    pointer names.

    Raises:
        FileNotFoundError: ``path`` is a placeholder, or its pointer's store is gone.
        StoreFormatError: the pointer is unreadable, or its store changed since it was
            written (re-run `decamp transform`).
    """
    path = Path(path)
    placeholder = path / PLACEHOLDER_FILE
    if placeholder.is_file():
        raise FileNotFoundError(f"no scene store at {path}: a placeholder ({_reason(placeholder)})")
    pointer_file = path / POINTER_FILE
    if not pointer_file.is_file():
        return path
    try:
        pointer: Any = read_canonical_json(pointer_file.read_bytes())
        target = Path(os.path.normpath(path / pointer["store"]))
        pinned = str(pointer["checksums_md5"])
    except (ValueError, KeyError, TypeError):
        raise StoreFormatError(
            f"scene store {path}: {POINTER_FILE} is unreadable; {TRANSFORM_REMEDY}"
        ) from None
    try:
        found = _checksums_md5(target)
    except FileNotFoundError:
        raise FileNotFoundError(
            f"scene store {path} points to {target}, which holds no store (run `decamp "
            "transform` for the shared store)"
        ) from None
    if found != pinned:
        raise StoreFormatError(
            f"scene store {path} points to {target}, whose content changed since "
            f"(checksums.json MD5 {found}, pinned {pinned}); {TRANSFORM_REMEDY}"
        )
    return target


def scene_store_owner(path: Path) -> Owner:
    """The :class:`Owner` of the scene store at ``path``."""
    return Owner(f"scene store {path}", TRANSFORM_REMEDY)


class SceneStore:
    """Reader of a scene store directory (see the module docstring for the layout).

    Opening checks the format version, ``checksums.json`` and every zarr metadata file;
    each chunk is checked when it is read, each sidecar when it is read; :meth:`verify`
    checks every byte.

    Args:
        path: the store directory (``data/scenes/<split>``), or a pointer to one
            (:func:`write_pointer`), which is followed.

    Attributes:
        named: the directory given; ``path``: the store's own (where a pointer led).
        num_scenes, num_agents, num_lanes: S, A, L.
        agent_offset: (S+1,) int64, loaded eagerly.
        lane_offset: (S+1,) int64.
        origin: (S, 2) float64.
        theta: (S,) float64.
        lane_points: P.
        split: split name.
        chunk_scenes: scenes per zarr chunk (align reads to multiples of it).
        params: the transform params the store was built with.

    Raises:
        FileNotFoundError: no store at ``path``.
        StoreFormatError: a store of another format version.
        StoreCorruptError: damaged metadata.
    """

    def __init__(self, path: Path | str) -> None:
        self.named = Path(path)
        self.path = resolve_store_dir(self.named)
        zpath = self.path / STORE_ZARR
        if not zpath.is_dir():
            raise FileNotFoundError(f"no scene store at {self.path} (run `decamp transform`)")
        self.owner = scene_store_owner(self.path)
        self._sums = open_checked(self.path, STORE_ZARR, FORMAT_VERSION, self.owner)
        root = zarr.open_group(zpath, mode="r", zarr_format=3)
        attrs: dict[str, Any] = dict(root.attrs)
        self.attrs = attrs
        self.split: str = attrs["split"]
        self.lane_points: int = int(attrs["lane_points"])
        self.chunk_scenes: int = int(attrs["chunk_scenes"])
        self.params: dict[str, Any] = dict(attrs["params"])
        o = self.owner
        self._agents = {k: _array(root, f"agents/{k}", o) for k in AGENT_ARRAYS}
        self._lanes = {k: _array(root, f"lanes/{k}", o) for k in LANE_ARRAYS}
        self.agent_offset: npt.NDArray[np.int64] = _array(root, "scenes/agent_offset", o).read()
        self.lane_offset: npt.NDArray[np.int64] = _array(root, "scenes/lane_offset", o).read()
        self.origin: npt.NDArray[np.float64] = _array(root, "scenes/origin", o).read()
        self.theta: npt.NDArray[np.float64] = _array(root, "scenes/theta", o).read()
        self.num_scenes = int(self.theta.shape[0])
        self.num_agents = int(self.agent_offset[-1])
        self.num_lanes = int(self.lane_offset[-1])
        self._root = root

    def _table(self, name: str) -> pl.DataFrame:
        return read_parquet_checked(self.path, name, self._sums, self.owner)

    def scenes_table(self) -> pl.DataFrame:
        """One row per scene (see ``SCENES_SCHEMA``)."""
        return self._table(SCENES_TABLE)

    def agents_table(self) -> pl.DataFrame:
        """One row per agent row (see ``AGENTS_SCHEMA``)."""
        return self._table(AGENTS_TABLE)

    def rejects_table(self) -> pl.DataFrame:
        """Every input scenario that was not used, with its reason."""
        return self._table(REJECTS_TABLE)

    def dropped_lanes_table(self) -> pl.DataFrame:
        """Every lane segment left out of a stored scene, with its reason."""
        return self._table(DROPPED_LANES_TABLE)

    def summary(self) -> dict[str, Any]:
        """The run's ``summary.json``."""
        text = read_checked(self.path, SUMMARY_FILE, self._sums, self.owner)
        result: dict[str, Any] = json.loads(text)
        return result

    def verify(self) -> None:
        """Check every byte of the store against ``checksums.json`` (a damaged shard is named
        down to its array and chunk).

        Raises:
            StoreCorruptError: the first file that differs.
        """
        readers = [*self._agents.values(), *self._lanes.values()]
        readers += [_array(self._root, f"scenes/{k}", self.owner) for k in SCENE_ARRAYS]
        by_dir = {f"{STORE_ZARR}/{r.array.path}/": r for r in readers}

        def locate(rel: str) -> None:
            for prefix, reader in by_dir.items():
                if rel.startswith(prefix):
                    reader.locate(self.path / rel)

        verify_dir(self.path, self.owner, locate)

    def _check_range(self, start: int, stop: int) -> None:
        if not 0 <= start <= stop <= self.num_scenes:
            raise IndexError(
                f"scene range [{start}, {stop}) outside [0, {self.num_scenes}] in {self.path}"
            )

    def read_scenes(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """All rows of the contiguous scenes [start, stop), one zarr read per array.

        Args:
            start: first scene.
            stop: one past the last scene.

        Returns:
            ``position`` (A, T, 2), ``heading`` (A, T), ``velocity`` (A, T, 2), ``valid`` (A, T),
            ``type`` (A,), ``category`` (A,), ``lane_points`` (L, P, 2), ``lane_type`` (L,),
            ``lane_width`` (L,), ``lane_intersection`` (L,), ``agent_offset`` / ``lane_offset``
            (stop−start+1,) local CSR offsets starting at 0, ``origin`` (S, 2), ``theta`` (S,).
        """
        self._check_range(start, stop)
        a0, a1 = int(self.agent_offset[start]), int(self.agent_offset[stop])
        l0, l1 = int(self.lane_offset[start]), int(self.lane_offset[stop])
        out: dict[str, np.ndarray] = {k: arr.read(a0, a1) for k, arr in self._agents.items()}
        out.update({LANE_KEYS[k]: arr.read(l0, l1) for k, arr in self._lanes.items()})
        out["agent_offset"] = self.agent_offset[start : stop + 1] - a0
        out["lane_offset"] = self.lane_offset[start : stop + 1] - l0
        out["origin"] = self.origin[start:stop]
        out["theta"] = self.theta[start:stop]
        return out

    def token_valid(self, kind: str, start: int, stop: int) -> npt.NDArray[np.bool_]:
        """Validity of token rows [start, stop) for the masking cache.

        Args:
            kind: ``"history"`` / ``"future"`` (agent rows) or ``"lane"`` (lane rows).
            start: first row.
            stop: one past the last row.

        Returns:
            (R, HISTORY_STEPS), (R, FUTURE_STEPS) or (R, P) bool; lane points are always valid.
        """
        if kind == "history":
            return self._agents["valid"].read(start, stop)[:, :HISTORY_STEPS]
        if kind == "future":
            return self._agents["valid"].read(start, stop)[:, HISTORY_STEPS:]
        if kind == "lane":
            rows = max(0, min(stop, self.num_lanes) - start)
            return np.ones((rows, self.lane_points), dtype=bool)
        raise ValueError(f"token kind {kind!r}: expected 'history', 'future' or 'lane'")


def store_bytes(path: Path) -> int:
    """Bytes on disk of every file under a store directory."""
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())
