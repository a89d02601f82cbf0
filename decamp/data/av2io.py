"""Reading and validating one raw AV2 scenario directory, fast.

``<raw_split_dir>/<scenario_id>/`` holds AV2's two files (``constants.scenario_filenames``): the
track table (Parquet, read by pyarrow's Parquet reader, not av2's slow loader) and the log map
(JSON: decoded by msgspec against AV2's map schema, only the fields the transform uses kept,
see :func:`read_lanes`; any map that schema does not take goes through orjson, or the standard
library without it, and the checks below).

Everything is checked at this boundary; a bad scenario raises :class:`TransformError` with the
scenario id, a reason code (:class:`RejectReason`) and a one-line detail. What counts as bad:

- the entry of the raw split dir (:func:`check_entry`): its name is not an AV2 scenario id
  (:func:`is_scenario_id`), it is a symlink to nothing, not a directory, or a directory that
  cannot be listed; one of the two files is absent;
- the Parquet file is missing, not a regular file, unreadable, larger than
  :data:`MAX_SCENARIO_FILE_BYTES`, truncated or corrupt (any error of the Parquet reader on it);
  past the caps of :class:`IngestLimits` (``transform.max_track_rows`` rows, or
  ``transform.max_track_bytes`` decoded bytes of the required columns), found in the Parquet
  metadata before any column is decoded (:attr:`RejectReason.TOO_LARGE`); a
  timestep or category beyond int64; a required column is missing, has the wrong
  dtype family (see :data:`TRACK_COLUMNS`) or (a non-float column) holds nulls;
- the ``scenario_id`` column disagrees with the directory name; ``focal_track_id`` or ``city``
  is not one value for the whole table;
- there is no ``AV`` track, or it has no row at ``CURRENT_STEP``; the focal track has no row;
- a timestep lies outside ``[0, TOTAL_STEPS)``; a (track, timestep) pair occurs twice;
- an object type is not one of av2's ``ObjectType`` values, a category not a ``TrackCategory``
  value, or either changes within a track;
- a position, heading or velocity is NaN, infinite or null in ANY row of the table (not only
  the rows of agents the transform keeps: one clear rule, and real AV2 data has none); a
  position or velocity component beyond :data:`MAX_ABS_VALUE` (1000 km, 1000 km/s: nothing in a
  city frame, and it would overflow or lose all precision in the store's float32);
- the map JSON is missing, unreadable, larger than ``transform.max_map_bytes`` (checked on the
  file's size, before it is read or parsed: :attr:`RejectReason.TOO_LARGE`), or not JSON, or not
  an object with a ``lane_segments`` object; every lane segment of a non-empty map is unusable
  (:attr:`RejectReason.NO_USABLE_LANES`).

One bad lane segment does not lose the scene: a segment that lacks a field, holds a value of the
wrong kind, an unknown lane type, a centerline or boundary of fewer than two points, of zero
length (all points equal), with a NaN/inf coordinate or one beyond :data:`MAX_ABS_VALUE`, or an id
another segment shares, is dropped from the scene and recorded (:class:`LaneDrop`,
:attr:`RawLanes.dropped`).

Lane selection by radius (and the "no lane in radius" reject) belongs to the transform.
"""

from __future__ import annotations

import os
import stat
from collections import Counter
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from itertools import chain
from operator import attrgetter, itemgetter
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from decamp.constants import (
    AV_TRACK_ID,
    CURRENT_STEP,
    LANE_TYPE_CODE,
    OBJECT_TYPE_CODE,
    TOTAL_STEPS,
    TRACK_CATEGORY_CODE,
    scenario_filenames,
)
from decamp.constants import SCENARIO_ID_PATTERN as SCENARIO_ID_PATTERN  # re-exported
from decamp.constants import is_scenario_id as is_scenario_id  # re-exported

try:  # orjson parses the map ~2.6x faster than json; it is optional.
    import orjson

    json_loads: Any = orjson.loads
except ImportError:  # pragma: no cover - depends on the environment
    import json

    json_loads = json.loads

XY = 2
#: A polyline needs at least this many points to have a direction and a length.
MIN_POLYLINE_POINTS = 2
#: Longest detail kept in a reject message (one line).
MAX_DETAIL_CHARS = 300
#: At most this many offending values are named in a reject message.
MAX_NAMED_VALUES = 5
#: Largest scenario file read (bytes). AV2's files are at most a few MB; anything far larger is
#: not a scenario file (and is never read into memory whole). The download uses it too.
MAX_SCENARIO_FILE_BYTES = 256 << 20
#: Largest magnitude (m, m/s) of a city-frame coordinate or velocity component accepted.
MAX_ABS_VALUE = 1e6


def display_name(name: str) -> str:
    """A directory entry's name as printable UTF-8 text, for tables and one-line messages.

    Names that are not valid UTF-8 (held as surrogate escapes) or hold control characters
    (newlines, NUL...) are escaped; scenario ids come back unchanged.
    """
    if name.isprintable():
        return name
    try:
        text = name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:
        text = name.encode("utf-8", "backslashreplace").decode("utf-8")
    if not text.isprintable():
        text = text.encode("unicode_escape").decode("ascii")
    return text


class RejectReason(StrEnum):
    """Why a scenario could not be used (the ``reason`` column of ``rejects.parquet``)."""

    MISSING_PARQUET = "missing_parquet"
    UNREADABLE_PARQUET = "unreadable_parquet"
    MISSING_MAP = "missing_map"
    UNPARSABLE_MAP = "unparsable_map"
    MALFORMED_MAP = "malformed_map"
    MISSING_COLUMNS = "missing_columns"
    WRONG_DTYPE = "wrong_dtype"
    NULL_VALUES = "null_values"
    INCONSISTENT_METADATA = "inconsistent_metadata"
    NO_AV = "no_av"
    AV_NOT_OBSERVED = "av_not_observed"
    NO_FOCAL = "no_focal"
    NON_FINITE = "non_finite"
    DUPLICATE_ROWS = "duplicate_rows"
    TIMESTEP_OUT_OF_RANGE = "timestep_out_of_range"
    UNKNOWN_OBJECT_TYPE = "unknown_object_type"
    UNKNOWN_CATEGORY = "unknown_category"
    INCONSISTENT_TRACK = "inconsistent_track"
    NO_LANES_IN_RADIUS = "no_lanes_in_radius"
    # the entry of the raw split directory
    BAD_SCENARIO_ID = "bad_scenario_id"
    BROKEN_LINK = "broken_link"
    NOT_A_DIRECTORY = "not_a_directory"
    UNREADABLE_DIR = "unreadable_dir"
    # the files and values
    UNREADABLE_MAP = "unreadable_map"
    NO_USABLE_LANES = "no_usable_lanes"
    VALUE_OUT_OF_RANGE = "value_out_of_range"
    #: past a cap of :class:`IngestLimits`, found before the file is decoded
    TOO_LARGE = "too_large"
    #: anything else that went wrong reading one scenario (a bug, or input nobody foresaw):
    #: recorded so that one scenario never stops a split.
    UNEXPECTED_ERROR = "unexpected_error"


class LaneDrop(StrEnum):
    """Why one lane segment was dropped from its scene (the scene itself is kept)."""

    MISSING_FIELD = "missing_field"
    BAD_VALUE = "bad_value"
    UNKNOWN_LANE_TYPE = "unknown_lane_type"
    TOO_FEW_POINTS = "too_few_points"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    ZERO_LENGTH = "zero_length"
    DUPLICATE_ID = "duplicate_id"


@dataclass(frozen=True)
class DroppedLane:
    """One lane segment of a map left out of the scene.

    Attributes:
        lane_id: its ``id`` (None when the segment has no usable id).
        reason: a :class:`LaneDrop` code.
        detail: one line naming the segment and what is wrong with it.
    """

    lane_id: int | None
    reason: str
    detail: str


class TransformError(ValueError):
    """A scenario that cannot be transformed.

    Args:
        scenario_id: the scenario (its directory name).
        reason: a :class:`RejectReason` code.
        detail: one line saying what was found and what was expected.
    """

    def __init__(self, scenario_id: str, reason: str, detail: str = "") -> None:
        self.scenario_id = scenario_id
        self.reason = str(reason)
        self.detail = " ".join(detail.split())[:MAX_DETAIL_CHARS]
        super().__init__(f"scenario {scenario_id}: {self.reason}: {self.detail}")

    def __reduce__(self) -> tuple[type[TransformError], tuple[str, str, str]]:
        return (type(self), (self.scenario_id, self.reason, self.detail))


class _Kind(StrEnum):
    STRING = "string"
    INTEGER = "integer"
    FLOAT = "float"


#: Required columns of the AV2 track table and the dtype family each must have.
TRACK_COLUMNS: dict[str, _Kind] = {
    "scenario_id": _Kind.STRING,
    "track_id": _Kind.STRING,
    "object_type": _Kind.STRING,
    "object_category": _Kind.INTEGER,
    "timestep": _Kind.INTEGER,
    "position_x": _Kind.FLOAT,
    "position_y": _Kind.FLOAT,
    "heading": _Kind.FLOAT,
    "velocity_x": _Kind.FLOAT,
    "velocity_y": _Kind.FLOAT,
    "focal_track_id": _Kind.STRING,
    "city": _Kind.STRING,
}
_FINITE_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
#: Columns of _FINITE_COLUMNS bounded by MAX_ABS_VALUE (a heading is wrapped: any finite one does).
_BOUNDED = [0, 1, 3, 4]
_LANE_KEYS = ("id", "centerline", "left_lane_boundary", "right_lane_boundary", "lane_type")
_XY = itemgetter("x", "y")
_NO_TYPE = -1
_KNOWN_CATEGORY = np.zeros(max(TRACK_CATEGORY_CODE) + 1, dtype=bool)
_KNOWN_CATEGORY[list(TRACK_CATEGORY_CODE)] = True
#: Category codes (the known ones are below it): a row's type and category as one int64 code.
_CATEGORY_CODES = _KNOWN_CATEGORY.shape[0]


#: The Arrow type ids each dtype family accepts (a dictionary-encoded column is none of them):
#: exactly what ``pa.types.is_string / is_large_string / is_string_view``, ``is_integer`` and
#: ``is_float32 / is_float64`` test.
_KIND_TYPE_IDS = {
    _Kind.STRING: frozenset(t.id for t in (pa.string(), pa.large_string(), pa.string_view())),
    _Kind.INTEGER: frozenset(
        t.id
        for t in (
            *(pa.int8(), pa.int16(), pa.int32(), pa.int64()),
            *(pa.uint8(), pa.uint16(), pa.uint32(), pa.uint64()),
        )
    ),
    _Kind.FLOAT: frozenset(t.id for t in (pa.float32(), pa.float64())),
}
#: Offset dtype of the Arrow string types whose buffers :func:`_one_value` reads (string_view,
#: and anything else, takes the general path).
_STRING_OFFSETS: dict[int, np.dtype[np.integer]] = {
    pa.string().id: np.dtype(np.int32),
    pa.large_string().id: np.dtype(np.int64),
}
#: What reading a damaged Parquet file raises (every Arrow error, I/O, bad values).
_PARQUET_ERRORS = (pa.ArrowException, OSError, ValueError, TypeError, IndexError, MemoryError)


def _name_some(values: Any) -> str:
    """A few offending values for a message."""
    items = list(values)[:MAX_NAMED_VALUES]
    return ", ".join(repr(v) for v in items)


class Polyline(IntEnum):
    """The three polylines of a lane segment, in the order :class:`RawLanes` stores them."""

    CENTERLINE = 0
    LEFT = 1
    RIGHT = 2


@dataclass(frozen=True)
class RawLanes:
    """Lane segments of a log map, ragged polylines stored flat (city frame).

    M lanes in the order of the map file. The 3M polylines are stored one after another:
    first every centerline, then every left boundary, then every right boundary (polyline
    ``k * M + i`` is polyline :class:`Polyline` ``k`` of lane ``i``).

    Attributes:
        lane_id: (M,) int64.
        points: (sum lengths, 2) float64, all polylines concatenated.
        lengths: (3M,) int64, points per polyline, each >= 2.
        lane_type: (M,) uint8, index into ``constants.LANE_TYPES``.
        intersection: (M,) bool.
        dropped: the map's lane segments left out (see :class:`LaneDrop`), in map order.
    """

    lane_id: npt.NDArray[np.int64]
    points: npt.NDArray[np.float64]
    lengths: npt.NDArray[np.int64]
    lane_type: npt.NDArray[np.uint8]
    intersection: npt.NDArray[np.bool_]
    dropped: tuple[DroppedLane, ...] = ()

    @property
    def num_lanes(self) -> int:
        return int(self.lane_id.shape[0])

    def polyline(self, kind: Polyline) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        """(n, 2) points and (M,) lengths of one kind of polyline of every lane."""
        M = self.num_lanes
        ends = np.concatenate([np.zeros(1, np.int64), np.cumsum(self.lengths)])
        first, last = ends[kind * M], ends[(kind + 1) * M]
        return self.points[first:last], self.lengths[kind * M : (kind + 1) * M]

    @property
    def centerline(self) -> npt.NDArray[np.float64]:
        return self.polyline(Polyline.CENTERLINE)[0]

    @property
    def centerline_len(self) -> npt.NDArray[np.int64]:
        return self.lengths[: self.num_lanes]


@dataclass(frozen=True)
class RawScenario:
    """One validated scenario, city frame, one entry per track-table row.

    N tracks (sorted by ``track_id``, string order), R rows.

    Attributes:
        scenario_id: the directory name (= the ``scenario_id`` column).
        city: the city name.
        track_ids: (N,) the sorted unique track ids.
        av_index: index of ``AV`` in ``track_ids``.
        focal_index: index of the focal track in ``track_ids``.
        track_type: (N,) uint8, index into ``constants.OBJECT_TYPES``.
        track_category: (N,) uint8, av2 ``TrackCategory`` value.
        row_track: (R,) int64, index of each row's track in ``track_ids``.
        row_step: (R,) int64, timestep in [0, TOTAL_STEPS).
        position: (R, 2) float64, city frame, finite.
        heading: (R,) float64, radians, finite.
        velocity: (R, 2) float64, m/s, finite.
        lanes: the map's lane segments.
    """

    scenario_id: str
    city: str
    track_ids: list[str]
    av_index: int
    focal_index: int
    track_type: npt.NDArray[np.uint8]
    track_category: npt.NDArray[np.uint8]
    row_track: npt.NDArray[np.int64]
    row_step: npt.NDArray[np.int64]
    position: npt.NDArray[np.float64]
    heading: npt.NDArray[np.float64]
    velocity: npt.NDArray[np.float64]
    lanes: RawLanes

    @property
    def num_tracks(self) -> int:
        return len(self.track_ids)


@dataclass(frozen=True)
class IngestLimits:
    """Caps checked before a scenario's files are decoded (``params.yaml`` ``transform.max_*``):
    decoding is what takes memory, so a file past a cap is a reject that costs nothing.

    Attributes:
        max_track_rows: rows of the track table (``transform.max_track_rows``), from the
            Parquet metadata.
        max_track_bytes: decoded bytes of the required columns (``transform.max_track_bytes``):
            the uncompressed sizes in the Parquet metadata; a dictionary-encoded string column
            is read as indices into its dictionary first and its decoded size counted exactly
            before it is expanded (a short dictionary can stand for many long strings).
        max_map_bytes: bytes of the map JSON file (``transform.max_map_bytes``), from its size
            before it is read (parsing takes a bounded multiple of it).
    """

    max_track_rows: int
    max_track_bytes: int
    max_map_bytes: int

    def __post_init__(self) -> None:
        for name in ("max_track_rows", "max_track_bytes", "max_map_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


#: The param each cap comes from, for reject messages.
_LIMIT_PARAMS = {
    "max_track_rows": "transform.max_track_rows",
    "max_track_bytes": "transform.max_track_bytes",
    "max_map_bytes": "transform.max_map_bytes",
}


def _too_large(
    scenario_id: str, path: Path, what: str, found: int, cap: str, limit: int
) -> TransformError:
    return TransformError(
        scenario_id,
        RejectReason.TOO_LARGE,
        f"{path.name} has {found} {what}, more than {_LIMIT_PARAMS[cap]} = {limit} (not decoded)",
    )


_FileReasons = tuple[RejectReason, RejectReason]


def _read_file(
    path: Path, scenario_id: str, reasons: _FileReasons, max_bytes: int | None = None
) -> bytes:
    """The bytes of one scenario file, or a reject: ``reasons`` = (missing, unreadable).

    Missing: no such file, or not a regular file (a directory, a FIFO, a device: never
    opened, so a FIFO cannot hang the run). Unreadable: permission denied, an I/O error, or
    larger than :data:`MAX_SCENARIO_FILE_BYTES`. Larger than ``max_bytes`` (the map cap of
    :class:`IngestLimits`) before it is read: :attr:`RejectReason.TOO_LARGE`.
    """
    missing, unreadable = reasons
    try:
        info = path.stat()
    except (FileNotFoundError, NotADirectoryError):
        raise TransformError(scenario_id, missing, f"no file {path.name}") from None
    except OSError as exc:
        raise TransformError(scenario_id, unreadable, f"{path.name}: {_os_error(exc)}") from None
    if not stat.S_ISREG(info.st_mode):
        raise TransformError(scenario_id, missing, f"{path.name} is not a regular file")
    if max_bytes is not None and info.st_size > max_bytes:
        raise _too_large(scenario_id, path, "bytes", info.st_size, "max_map_bytes", max_bytes)
    if info.st_size > MAX_SCENARIO_FILE_BYTES:
        raise TransformError(
            scenario_id,
            unreadable,
            f"{path.name} has {info.st_size} bytes (at most {MAX_SCENARIO_FILE_BYTES} read)",
        )
    cap = MAX_SCENARIO_FILE_BYTES if max_bytes is None else min(max_bytes, MAX_SCENARIO_FILE_BYTES)
    try:
        blob = _read_whole(path, info.st_size, cap)
    except OSError as exc:
        raise TransformError(scenario_id, unreadable, f"{path.name}: {_os_error(exc)}") from None
    if blob is None:
        raise TransformError(
            scenario_id, unreadable, f"{path.name} grew past {cap} bytes while it was read"
        )
    return blob


_O_READ = os.O_RDONLY | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
#: Read size after the first read (only a file that grew since ``stat`` needs a second one).
_READ_MORE = 1 << 20


def _read_whole(path: Path, size: int, max_bytes: int | None = None) -> bytes | None:
    """The bytes of a file ``stat`` said has ``size`` bytes, to its end; None past
    ``max_bytes`` (default :data:`MAX_SCENARIO_FILE_BYTES`).

    Two ``read`` calls for a file that did not change (the second finds the end), not
    ``Path.read_bytes``' buffered reader: about 60 µs less per file, two files a scenario.
    """
    limit = MAX_SCENARIO_FILE_BYTES if max_bytes is None else max_bytes
    fd = os.open(path, _O_READ)
    try:
        chunks = []
        total = 0
        want = size + 1
        while chunk := os.read(fd, want):
            chunks.append(chunk)
            total += len(chunk)
            if total > limit:
                return None
            want = _READ_MORE
    finally:
        os.close(fd)
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)  # b"" for an empty file


def _os_error(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _unreadable_parquet(path: Path, scenario_id: str, exc: BaseException) -> TransformError:
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return TransformError(scenario_id, RejectReason.UNREADABLE_PARQUET, f"{path.name}: {first}")


def _refuse_columns(
    parquet: pq.ParquetFile,
    path: Path,
    scenario_id: str,
    table: pa.Table | None,
    failure: BaseException | None,
) -> TransformError:
    """Why a read did not give the required columns once each: a column the file lacks (first,
    as before the read), the read's error, or a column the file holds twice."""
    try:
        present = set(parquet.schema_arrow.names)
    except _PARQUET_ERRORS as exc:
        return _unreadable_parquet(path, scenario_id, exc)
    missing = [c for c in TRACK_COLUMNS if c not in present]
    if missing:
        return TransformError(
            scenario_id, RejectReason.MISSING_COLUMNS, f"{path.name} lacks columns {missing}"
        )
    if failure is not None:
        return _unreadable_parquet(path, scenario_id, failure)
    assert table is not None  # a read that raised nothing
    return TransformError(
        scenario_id,
        RejectReason.UNREADABLE_PARQUET,
        f"{path.name}: {table.num_columns} columns read for the {len(TRACK_COLUMNS)} required",
    )


_TRACK_COLUMN_NAMES = list(TRACK_COLUMNS)
_REQUIRED_COLUMNS = frozenset(TRACK_COLUMNS)


#: Parquet encodings whose values are indices into a dictionary page.
_DICTIONARY_ENCODINGS = frozenset({"PLAIN_DICTIONARY", "RLE_DICTIONARY"})
_BYTE_ARRAY = "BYTE_ARRAY"


def _check_track_size(
    parquet: pq.ParquetFile, path: Path, scenario_id: str, limits: IngestLimits
) -> tuple[list[str], int]:
    """Refuse a track table past ``limits`` from its metadata alone, before decoding.

    The decoded size of the required columns is bounded from the metadata: a fixed-width or
    PLAIN column decodes to at most its uncompressed size (and the row cap bounds what any
    encoding of a fixed-width column can expand to); a dictionary-encoded string column to at
    most (its rows) x (its chunk's uncompressed size, which holds the dictionary, so its
    longest entry). When that bound is within ``max_track_bytes`` (every real file: ~1 MB for
    a synthetic scenario), nothing more is done; otherwise the dictionary columns are counted
    exactly after a read as dictionary indices (:func:`_expand_dictionaries`).

    Returns:
        The dictionary-encoded required string columns still to count (empty when the bound
        holds), and the uncompressed bytes of the other required columns.

    Raises:
        TransformError: ``too_large`` (rows, or the bytes of the columns that are not
            dictionary-encoded, past the cap), or the metadata is unreadable.
    """
    try:
        meta = parquet.metadata
        rows = meta.num_rows
        if rows <= limits.max_track_rows:
            required = [j for j, n in enumerate(meta.schema.names) if n in _REQUIRED_COLUMNS]
            plain = bound = 0
            dictionary: set[str] = set()
            for r in range(meta.num_row_groups):
                group = meta.row_group(r)
                for j in required:
                    column = group.column(j)
                    size = column.total_uncompressed_size
                    if column.physical_type == _BYTE_ARRAY and not _DICTIONARY_ENCODINGS.isdisjoint(
                        column.encodings
                    ):
                        dictionary.add(column.path_in_schema)
                        bound += group.num_rows * size
                    else:
                        plain += size
    except _PARQUET_ERRORS as exc:  # (a TransformError is a ValueError: none is raised here)
        raise _unreadable_parquet(path, scenario_id, exc) from None
    if rows > limits.max_track_rows:
        raise _too_large(scenario_id, path, "rows", rows, "max_track_rows", limits.max_track_rows)
    if plain > limits.max_track_bytes:
        raise _too_large(
            scenario_id,
            path,
            "uncompressed bytes",
            plain,
            "max_track_bytes",
            limits.max_track_bytes,
        )
    if plain + bound <= limits.max_track_bytes:
        return [], plain
    return sorted(dictionary), plain


def _expand_dictionaries(
    table: pa.Table,
    names: list[str],
    other_bytes: int,
    path: Path,
    scenario_id: str,
    limits: IngestLimits,
) -> pa.Table:
    """The dictionary-encoded columns ``names`` of ``table`` decoded to plain arrays, once
    their decoded string bytes (exact: the sum of each row's entry length), added to
    ``other_bytes``, are within ``limits.max_track_bytes``."""
    decoded = 0
    present = [name for name in names if name in table.column_names]
    try:
        for name in present:
            for chunk in table[name].chunks:
                if pa.types.is_dictionary(chunk.type):
                    lengths = pc.binary_length(chunk.dictionary)
                    decoded += pc.sum(pc.take(lengths, chunk.indices)).as_py() or 0
                else:  # read plain after all: already decoded, its size is what it holds
                    decoded += chunk.nbytes
    except _PARQUET_ERRORS as exc:
        raise _unreadable_parquet(path, scenario_id, exc) from None
    if other_bytes + decoded > limits.max_track_bytes:
        raise _too_large(
            scenario_id,
            path,
            "bytes once its dictionary strings are decoded",
            other_bytes + decoded,
            "max_track_bytes",
            limits.max_track_bytes,
        )
    for name in present:
        column = table[name]
        if pa.types.is_dictionary(column.type):
            plain = [c.dictionary_decode() for c in column.chunks]
            index = table.column_names.index(name)
            field = pa.field(name, column.type.value_type)
            table = table.set_column(index, field, pa.chunked_array(plain, field.type))
    return table


def read_track_table(
    path: Path, scenario_id: str, limits: IngestLimits | None = None
) -> dict[str, pa.Array]:
    """The required columns of the track table, schema-checked: name -> one Arrow array (R,).

    The first half of :func:`read_tracks` (its Parquet side); :func:`check_tracks` is the rest.

    Read by pyarrow's Parquet reader straight from the bytes (no dataset or query layer: about
    half the CPU time of ``polars.read_parquet`` on files this small), one thread. The reader
    skips a requested column the file lacks, so the file's schema is looked at only when the
    read did not give the twelve columns once each (then a missing column is the reject, as
    when the schema was checked before the read).

    With ``limits``, the row count and the uncompressed size in the metadata are checked
    before anything is decoded, and dictionary-encoded string columns are read as indices and
    counted before they are expanded (:class:`IngestLimits`).
    """
    blob = _read_file(
        path, scenario_id, (RejectReason.MISSING_PARQUET, RejectReason.UNREADABLE_PARQUET)
    )
    try:
        parquet = pq.ParquetFile(pa.BufferReader(blob), pre_buffer=False)
    except _PARQUET_ERRORS as exc:
        raise _unreadable_parquet(path, scenario_id, exc) from None
    dictionary: list[str] = []
    if limits is not None:
        dictionary, total = _check_track_size(parquet, path, scenario_id, limits)
        if dictionary:
            try:
                parquet = pq.ParquetFile(
                    pa.BufferReader(blob),
                    pre_buffer=False,
                    metadata=parquet.metadata,
                    read_dictionary=dictionary,
                )
            except _PARQUET_ERRORS as exc:
                raise _unreadable_parquet(path, scenario_id, exc) from None
    table: pa.Table | None = None
    failure: BaseException | None = None
    try:
        table = parquet.read(columns=_TRACK_COLUMN_NAMES, use_threads=False)
    except _PARQUET_ERRORS as exc:
        failure = exc
    if table is not None and dictionary and limits is not None:
        table = _expand_dictionaries(table, dictionary, total, path, scenario_id, limits)
    names = [] if table is None else table.column_names
    if table is None or len(names) != len(TRACK_COLUMNS) or set(names) != _REQUIRED_COLUMNS:
        raise _refuse_columns(parquet, path, scenario_id, table, failure) from None
    schema = table.schema
    if not all(
        t.id in _KIND_TYPE_IDS[TRACK_COLUMNS[c]] for c, t in zip(names, schema.types, strict=True)
    ):
        wrong = [
            f"{c} is {schema.field(c).type} (expected {kind})"
            for c, kind in TRACK_COLUMNS.items()
            if schema.field(c).type.id not in _KIND_TYPE_IDS[kind]
        ]
        raise TransformError(scenario_id, RejectReason.WRONG_DTYPE, "; ".join(wrong))
    columns = {
        c: col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
        for c, col in zip(names, table.columns, strict=True)
    }
    nulls = {c: n for c in TRACK_COLUMNS if (n := columns[c].null_count)}
    nullable_float = {c: n for c, n in nulls.items() if c in _FINITE_COLUMNS}
    if nullable_float:
        raise TransformError(
            scenario_id, RejectReason.NON_FINITE, f"null (missing) values in {nullable_float}"
        )
    if nulls:
        raise TransformError(scenario_id, RejectReason.NULL_VALUES, f"null values in {nulls}")
    return columns


def _one_value(column: pa.Array) -> bytes | None:
    """The bytes of the first value of a non-empty string column without nulls when every
    value is that one (the offsets step by its length, the data repeats it: one ``memcmp`` of
    the data against itself one value on); None when they differ, or the type's layout is not
    offsets + data (string_view...)."""
    offset_dtype = _STRING_OFFSETS.get(column.type.id)
    if offset_dtype is None:
        return None
    _, offsets_buffer, data = column.buffers()
    R = len(column)
    offsets = np.frombuffer(
        offsets_buffer, offset_dtype, R + 1, column.offset * offset_dtype.itemsize
    )
    start, length = int(offsets[0]), int(offsets[1] - offsets[0])
    if not (offsets[1:] - offsets[:-1] == length).all():
        return None
    if length == 0:
        return b""
    assert data is not None  # values of nonzero length
    values = data.slice(start, length * R)
    # every value equals the one before it (no copy of the first value R times)
    if not values.slice(length).equals(values.slice(0, length * (R - 1))):
        return None
    return values.slice(0, length).to_pybytes()


def _unique_value(column: pa.Array, name: str, scenario_id: str) -> str:
    """The one value of a per-scenario column (non-empty, no nulls)."""
    first = _one_value(column)
    if first is not None:
        return first.decode()  # what ``as_py`` does, and raises, on the bytes
    values = pc.unique(column)
    if len(values) != 1:
        raise TransformError(
            scenario_id,
            RejectReason.INCONSISTENT_METADATA,
            f"column {name} holds {len(values)} distinct values (expected one): "
            f"{_name_some(sorted(values.to_pylist()))}",
        )
    return str(values[0].as_py())


_INT64_MAX = np.iinfo(np.int64).max


def _as_int64(column: pa.Array) -> npt.NDArray[np.int64]:
    """An integer column as int64; a UInt64 value beyond int64 becomes -1 (out of range for
    both timesteps and categories) instead of raising."""
    values = column.to_numpy(zero_copy_only=False)
    if values.dtype == np.uint64:
        big = values > _INT64_MAX
        result: npt.NDArray[np.int64] = values.astype(np.int64)
        result[big] = -1
        return result
    return values.astype(np.int64, copy=False)


def _encode(column: pa.Array) -> tuple[npt.NDArray[np.integer], list[Any]]:
    """Dictionary-encode a string column: (R,) codes into the returned distinct values."""
    encoded = pc.dictionary_encode(column)
    return encoded.indices.to_numpy(), encoded.dictionary.to_pylist()


def read_tracks(path: Path, scenario_id: str, limits: IngestLimits | None = None) -> dict[str, Any]:
    """Read and validate a scenario's track table (everything but the map).

    :func:`read_track_table`, then :func:`check_tracks` on its columns.

    Args:
        path: the ``scenario_<id>.parquet`` file.
        scenario_id: the expected scenario id (its directory name).
        limits: caps checked before decoding (None: only :data:`MAX_SCENARIO_FILE_BYTES`).

    Returns:
        The keyword arguments of :class:`RawScenario` except ``lanes``.

    Raises:
        TransformError: see the module docstring.
    """
    return check_tracks(read_track_table(path, scenario_id, limits), scenario_id)


def check_tracks(table: dict[str, pa.Array], scenario_id: str) -> dict[str, Any]:
    """Validate the columns :func:`read_track_table` gave and index them by track.

    The table stays in Arrow: string columns go through Arrow compute kernels (dictionary
    encoding), numeric ones to numpy; per call these cost far less than polars expressions on
    a table this small.

    Args:
        table: column name -> (R,) Arrow array, the required columns of one track table.
        scenario_id: the expected scenario id (its directory name).

    Returns:
        The keyword arguments of :class:`RawScenario` except ``lanes``.

    Raises:
        TransformError: see the module docstring.
    """
    if len(table["scenario_id"]) == 0:
        raise TransformError(scenario_id, RejectReason.NO_AV, "the track table has no rows")
    found_id = _unique_value(table["scenario_id"], "scenario_id", scenario_id)
    if found_id != scenario_id:
        raise TransformError(
            scenario_id,
            RejectReason.INCONSISTENT_METADATA,
            f"column scenario_id is {found_id!r}, expected the directory name {scenario_id!r}",
        )
    focal_id = _unique_value(table["focal_track_id"], "focal_track_id", scenario_id)
    city = _unique_value(table["city"], "city", scenario_id)

    first_seen, seen_ids = _encode(table["track_id"])
    N = len(seen_ids)
    by_id = sorted(range(N), key=seen_ids.__getitem__)  # string order
    rank = np.empty(N, dtype=np.int64)
    rank[by_id] = np.arange(N)
    track_ids: list[str] = [seen_ids[i] for i in by_id]
    row_track = rank[first_seen]  # int64
    type_index, type_names = _encode(table["object_type"])
    type_codes = np.array([OBJECT_TYPE_CODE.get(n, _NO_TYPE) for n in type_names], np.int16)
    row_type = type_codes[type_index]
    row_step = _as_int64(table["timestep"])
    category = _as_int64(table["object_category"])

    if (type_codes == _NO_TYPE).any():
        bad = sorted(n for n, c in zip(type_names, type_codes, strict=True) if c == _NO_TYPE)
        raise TransformError(
            scenario_id,
            RejectReason.UNKNOWN_OBJECT_TYPE,
            f"object_type {_name_some(bad)} not in av2 ObjectType",
        )
    # two reductions and a lookup for the common case, the masks only to name the bad values
    if (
        category.min() < 0
        or category.max() >= _KNOWN_CATEGORY.shape[0]
        or not _KNOWN_CATEGORY[category].all()
    ):
        known_category = (category >= 0) & (category < _KNOWN_CATEGORY.shape[0])
        known_category[known_category] = _KNOWN_CATEGORY[category[known_category]]
        bad_cat = np.unique(category[~known_category])
        raise TransformError(
            scenario_id,
            RejectReason.UNKNOWN_CATEGORY,
            f"object_category {_name_some(bad_cat.tolist())} not in av2 TrackCategory",
        )
    if row_step.min() < 0 or row_step.max() >= TOTAL_STEPS:
        out_of_range = (row_step < 0) | (row_step >= TOTAL_STEPS)
        bad_steps = np.unique(row_step[out_of_range])
        raise TransformError(
            scenario_id,
            RejectReason.TIMESTEP_OUT_OF_RANGE,
            f"timestep {_name_some(bad_steps.tolist())} outside [0, {TOTAL_STEPS})",
        )
    key_counts = np.bincount(row_track * TOTAL_STEPS + row_step, minlength=N * TOTAL_STEPS)
    if (key_counts > 1).any():
        dup = np.flatnonzero(key_counts > 1)
        pairs = [(track_ids[k // TOTAL_STEPS], int(k % TOTAL_STEPS)) for k in dup]
        raise TransformError(
            scenario_id,
            RejectReason.DUPLICATE_ROWS,
            f"{len(dup)} duplicate (track_id, timestep) pairs, e.g. {_name_some(pairs)}",
        )

    floats = np.empty((len(row_step), len(_FINITE_COLUMNS)), np.float64)  # (R, 5)
    for k, c in enumerate(_FINITE_COLUMNS):  # np.stack's copies, without its wrapper
        floats[:, k] = table[c].to_numpy()
    # One contiguous pass over all five columns: a peak within MAX_ABS_VALUE (not NaN, which
    # the max propagates, nor inf) passes both checks; else they are made one by one.
    peak = max(floats.max(), -floats.min()) if floats.size else 0.0
    finite: npt.NDArray[np.bool_] | None = None
    if not peak <= MAX_ABS_VALUE:
        finite = np.isfinite(floats)
    if finite is not None and not finite.all():
        bad_rows = np.flatnonzero(~finite.all(axis=1))
        col_ok = np.all(finite, axis=0).tolist()
        cols = [c for c, ok in zip(_FINITE_COLUMNS, col_ok, strict=True) if not ok]
        tracks = sorted({track_ids[t] for t in row_track[bad_rows]})
        raise TransformError(
            scenario_id,
            RejectReason.NON_FINITE,
            f"{len(bad_rows)} rows with NaN/inf in {cols}, tracks {_name_some(tracks)}",
        )
    # a huge heading alone passes the second look
    if peak > MAX_ABS_VALUE:
        huge = np.abs(floats[:, _BOUNDED]) > MAX_ABS_VALUE
        if huge.any():
            bad_rows = np.flatnonzero(huge.any(axis=1))
            hit = np.any(huge, axis=0).tolist()
            cols = [_FINITE_COLUMNS[c] for k, c in enumerate(_BOUNDED) if hit[k]]
            tracks = sorted({track_ids[t] for t in row_track[bad_rows]})
            raise TransformError(
                scenario_id,
                RejectReason.VALUE_OUT_OF_RANGE,
                f"{len(bad_rows)} rows with |value| > {MAX_ABS_VALUE:g} in {cols}, "
                f"tracks {_name_some(tracks)}",
            )

    # type and category as one code per row (both validated small): one scatter, one gather
    row_code = row_type * _CATEGORY_CODES + category  # int64
    track_code = np.zeros(N, dtype=np.int64)
    track_code[row_track] = row_code
    changes = track_code[row_track] != row_code
    track_type, track_category = np.divmod(track_code, _CATEGORY_CODES)
    if changes.any():
        tracks = sorted({track_ids[t] for t in row_track[changes]})
        raise TransformError(
            scenario_id,
            RejectReason.INCONSISTENT_TRACK,
            f"object_type or object_category changes within tracks {_name_some(tracks)}",
        )

    if AV_TRACK_ID not in track_ids:
        raise TransformError(scenario_id, RejectReason.NO_AV, f"no track {AV_TRACK_ID!r}")
    av_index = track_ids.index(AV_TRACK_ID)
    if key_counts[av_index * TOTAL_STEPS + CURRENT_STEP] == 0:
        raise TransformError(
            scenario_id,
            RejectReason.AV_NOT_OBSERVED,
            f"track {AV_TRACK_ID!r} has no row at the current step {CURRENT_STEP}",
        )
    if focal_id not in track_ids:
        raise TransformError(
            scenario_id, RejectReason.NO_FOCAL, f"focal_track_id {focal_id!r} has no rows"
        )
    return {
        "scenario_id": scenario_id,
        "city": city,
        "track_ids": track_ids,
        "av_index": av_index,
        "focal_index": track_ids.index(focal_id),
        "track_type": track_type.astype(np.uint8),
        "track_category": track_category.astype(np.uint8),
        "row_track": row_track,
        "row_step": row_step,
        "position": floats[:, 0:2],
        "heading": floats[:, 2],
        "velocity": floats[:, 3:5],
    }


#: The Python types a JSON number decodes to, and null (a missing value: NaN, dropped as
#: ``non_finite``); a coordinate of any other type (a string such as ``"1e3"``, a bool) is
#: refused (``bad_value``), as msgspec's typed decoding refuses it.
_NUMBER_TYPES = frozenset({int, float, type(None)})


def _flat_polylines(polylines: list[Any]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Flatten a list of AV2 point lists ``[{"x", "y", "z"}, ...]`` in C-level passes.

    Raises:
        TypeError: a coordinate that is not a JSON number (numpy would take ``"1e3"`` or
            ``true`` as one).
    """
    lengths = np.fromiter(map(len, polylines), dtype=np.int64, count=len(polylines))
    coords = list(chain.from_iterable(map(_XY, chain.from_iterable(polylines))))
    if not set(map(type, coords)) <= _NUMBER_TYPES:
        bad = [c for c in coords if type(c) not in _NUMBER_TYPES]
        raise TypeError(f"coordinate {_name_some(bad)} is not a number")
    xy = np.fromiter(coords, dtype=np.float64, count=XY * int(lengths.sum()))
    return xy.reshape(-1, XY), lengths


#: What the fast parse of a map's lane segments raises on a segment of the wrong shape.
_PARSE_ERRORS = (KeyError, TypeError, ValueError, OverflowError, AttributeError, IndexError)
_ParsedLanes = tuple[
    npt.NDArray[np.int64],  # lane_id (M,)
    npt.NDArray[np.float64],  # points
    npt.NDArray[np.int64],  # lengths (3M,)
    npt.NDArray[np.int16],  # lane_type (M,), _NO_TYPE when unknown
    npt.NDArray[np.bool_],  # intersection (M,)
]
#: Lane problems in the order they are named (a lane with several gets the first).
_LANE_CHECKS = (
    LaneDrop.UNKNOWN_LANE_TYPE,
    LaneDrop.TOO_FEW_POINTS,
    LaneDrop.NON_FINITE,
    LaneDrop.OUT_OF_RANGE,
    LaneDrop.ZERO_LENGTH,
    LaneDrop.DUPLICATE_ID,
)
_LANE_CHECK_TEXT = {
    LaneDrop.TOO_FEW_POINTS: f"a centerline or boundary of fewer than {MIN_POLYLINE_POINTS} points",
    LaneDrop.NON_FINITE: "a NaN/inf coordinate",
    LaneDrop.OUT_OF_RANGE: f"a coordinate beyond {MAX_ABS_VALUE:g} m",
    LaneDrop.ZERO_LENGTH: "a centerline or boundary of zero length (all its points equal)",
}


def _parse_segments(segs: list[Any]) -> _ParsedLanes:
    """Every lane segment at once (C-level passes); raises on the first malformed one."""
    ids = [s["id"] for s in segs]
    if not set(map(type, ids)) <= {int}:  # bool, float, str... are not lane ids
        raise TypeError(
            f"lane id {_name_some(i for i in ids if type(i) is not int)} not an integer"
        )
    lane_id = np.array(ids, dtype=np.int64)  # OverflowError beyond int64
    points, lengths = _flat_polylines(
        [s["centerline"] for s in segs]
        + [s["left_lane_boundary"] for s in segs]
        + [s["right_lane_boundary"] for s in segs]
    )
    lane_type = np.array([LANE_TYPE_CODE.get(s["lane_type"], _NO_TYPE) for s in segs], np.int16)
    flags = [s.get("is_intersection", False) for s in segs]  # absent: not an intersection
    if not set(map(type, flags)) <= {bool}:  # "false" is not False (msgspec refuses it too)
        bad = [f for f in flags if type(f) is not bool]
        raise TypeError(f"is_intersection {_name_some(bad)} is not true or false")
    intersection = np.array(flags, dtype=bool)
    return lane_id, points, lengths, lane_type, intersection


# AV2's log map schema, for msgspec's typed decoding of the whole file. Every field of every
# object is declared and no other field is allowed (``forbid_unknown_fields``): nothing in the
# file is skipped, so every number is range-checked (a float beyond float64, an integer beyond
# int64) and every string checked as UTF-8 by msgspec exactly where orjson would reject the
# file too. A map this schema does not take (a missing or unknown field, a value of another
# kind, a lane id beyond int64...) is decoded by orjson and checked lane by lane instead.
_Int64 = Annotated[int, msgspec.Meta(ge=np.iinfo(np.int64).min, le=np.iinfo(np.int64).max)]
_STRUCT = {"gc": False, "forbid_unknown_fields": True}


class _MapPoint(msgspec.Struct, **_STRUCT):  # type: ignore[call-arg]
    x: float
    y: float
    z: float


class _MapLane(msgspec.Struct, **_STRUCT):  # type: ignore[call-arg]
    # in AV2's key order (alphabetical): msgspec tries the next field first for each key
    centerline: list[_MapPoint]
    id: _Int64
    is_intersection: bool
    lane_type: str
    left_lane_boundary: list[_MapPoint]
    left_lane_mark_type: str
    left_neighbor_id: _Int64 | None
    predecessors: list[_Int64]
    right_lane_boundary: list[_MapPoint]
    right_lane_mark_type: str
    right_neighbor_id: _Int64 | None
    successors: list[_Int64]


class _MapArea(msgspec.Struct, **_STRUCT):  # type: ignore[call-arg]
    area_boundary: list[_MapPoint]
    id: _Int64


class _MapCrossing(msgspec.Struct, **_STRUCT):  # type: ignore[call-arg]
    edge1: list[_MapPoint]
    edge2: list[_MapPoint]
    id: _Int64


class _LogMap(msgspec.Struct, **_STRUCT):  # type: ignore[call-arg]
    lane_segments: dict[str, _MapLane]
    drivable_areas: dict[str, _MapArea] = {}
    pedestrian_crossings: dict[str, _MapCrossing] = {}


_MAP_DECODER = msgspec.json.Decoder(_LogMap)
_ID = attrgetter("id")
_IS_INTERSECTION = attrgetter("is_intersection")


def _decode_typed(blob: bytes) -> list[_MapLane] | None:
    """The lane segments of a map file in map order, or None when the schema does not take it.

    One msgspec pass over the bytes against AV2's schema (above): no dict per point or lane is
    built, and ``z``, paint, neighbours and the other layers are checked but not kept.
    """
    try:
        return list(_MAP_DECODER.decode(blob).lane_segments.values())
    except (ValueError, RecursionError):  # msgspec.DecodeError / ValidationError, bad UTF-8
        return None


def _parse_typed(segs: list[_MapLane]) -> _ParsedLanes:
    """:func:`_parse_segments` for schema-checked segments: the same arrays, bit for bit (the
    same float64 values of the same JSON numbers), without the per-point dicts."""
    M = len(segs)
    polylines = (
        [s.centerline for s in segs]
        + [s.left_lane_boundary for s in segs]
        + [s.right_lane_boundary for s in segs]
    )
    lengths = np.fromiter(map(len, polylines), dtype=np.int64, count=len(polylines))
    flat = list(chain.from_iterable(polylines))
    points = np.empty((len(flat), XY), dtype=np.float64)
    # a list comprehension per coordinate: ~25% less than fromiter over map(attrgetter)
    points[:, 0] = np.fromiter([p.x for p in flat], dtype=np.float64, count=len(flat))
    points[:, 1] = np.fromiter([p.y for p in flat], dtype=np.float64, count=len(flat))
    return (
        np.fromiter(map(_ID, segs), dtype=np.int64, count=M),
        points,
        lengths,
        np.array([LANE_TYPE_CODE.get(s.lane_type, _NO_TYPE) for s in segs], np.int16),
        np.fromiter(map(_IS_INTERSECTION, segs), dtype=bool, count=M),
    )


def _usable_id(seg: Any) -> int | None:
    value = seg.get("id") if isinstance(seg, dict) else None
    return value if type(value) is int and -(2**63) <= value < 2**63 else None


def _parse_each(
    items: list[tuple[str, Any]],
) -> tuple[_ParsedLanes, npt.NDArray[np.int64], list[tuple[int, DroppedLane]]]:
    """The slow path, for a map the fast parse failed on: segment by segment, through the same
    :func:`_parse_segments` (so a segment parses the same either way); the malformed ones are
    dropped.

    Returns:
        The parsed segments, their indices in ``items``, and (index, drop) of the others.
    """
    good: list[tuple[int, _ParsedLanes]] = []
    dropped: list[tuple[int, DroppedLane]] = []
    for i, (key, seg) in enumerate(items):
        try:
            good.append((i, _parse_segments([seg])))
        except KeyError as exc:
            detail = f"lane segment {key!r} lacks field {exc} (needs {_LANE_KEYS}, x, y points)"
            dropped.append((i, DroppedLane(_usable_id(seg), LaneDrop.MISSING_FIELD, detail)))
        except _PARSE_ERRORS as exc:
            detail = f"lane segment {key!r}: bad value ({type(exc).__name__}: {exc})"
            dropped.append((i, DroppedLane(_usable_id(seg), LaneDrop.BAD_VALUE, detail)))
    if not good:
        return _parse_segments([]), np.zeros(0, np.int64), dropped
    parts = [p for _, p in good]
    kinds = [np.split(pts, np.cumsum(lens)[:-1]) for _, pts, lens, _, _ in parts]
    parsed: _ParsedLanes = (
        np.concatenate([p[0] for p in parts]),
        np.concatenate([k[kind] for kind in Polyline for k in kinds]),
        np.concatenate([p[2].reshape(len(Polyline), 1) for p in parts], axis=1).ravel(),
        np.concatenate([p[3] for p in parts]),
        np.concatenate([p[4] for p in parts]),
    )
    return parsed, np.array([i for i, _ in good], np.int64), dropped


def _per_polyline(
    flag: npt.NDArray[Any], ends: npt.NDArray[np.int64], lengths: npt.NDArray[np.int64]
) -> npt.NDArray[np.int64]:
    """(P,) count of flagged points per polyline (empty polylines included)."""
    counts = np.zeros(flag.shape[0] + 1, np.int64)
    np.cumsum(flag, out=counts[1:])
    result: npt.NDArray[np.int64] = counts[ends] - counts[ends - lengths]
    return result


def _lane_problems(parsed: _ParsedLanes) -> npt.NDArray[np.bool_] | None:
    """(len(_LANE_CHECKS), M) which lane fails which check, or None when none fails.

    Vectorised over every point; a map without a problem (the common case) costs a few
    element-wise passes over the points and is done.
    """
    lane_id, points, lengths, lane_type, _ = parsed
    M = lane_id.shape[0]
    ends = np.cumsum(lengths)
    x, y = points[:, 0], points[:, 1]
    # max |coordinate|, NaN when any point is NaN (max and min propagate it)
    peak = max(points.max(), -points.min()) if points.size else 0.0
    moves = np.zeros(points.shape[0], dtype=bool)  # differs from the point before it
    # x or y differs (NaN differs from everything): one comparison of complex points
    xy = np.ascontiguousarray(points).view(np.complex128)[:, 0]
    np.not_equal(xy[1:], xy[:-1], out=moves[1:])
    moves[(ends - lengths)[lengths > 0]] = False  # a polyline's first point follows nothing
    still = _per_polyline(moves, ends, lengths) == 0  # zero length, or fewer than 2 points
    unknown = lane_type == _NO_TYPE
    ids = np.sort(lane_id)
    if peak <= MAX_ABS_VALUE and not (still.any() or unknown.any() or (ids[1:] == ids[:-1]).any()):
        return None

    def by_lane(per_polyline: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
        return np.asarray(per_polyline.reshape(len(Polyline), M).any(axis=0), dtype=bool)

    finite = np.isfinite(x) & np.isfinite(y)
    with np.errstate(invalid="ignore"):
        bounded = (np.abs(x) <= MAX_ABS_VALUE) & (np.abs(y) <= MAX_ABS_VALUE)  # NaN: False
    _, inverse, counts = np.unique(lane_id, return_inverse=True, return_counts=True)
    return np.stack(
        [
            unknown,
            by_lane(lengths < MIN_POLYLINE_POINTS),
            by_lane(_per_polyline(~finite, ends, lengths) > 0),
            by_lane(_per_polyline(~bounded, ends, lengths) > 0),
            by_lane(still),
            counts[inverse.reshape(-1)] > 1,
        ]
    )


def _take_lanes(parsed: _ParsedLanes, keep: npt.NDArray[np.int64]) -> _ParsedLanes:
    """The lanes ``keep`` (indices, in order) of parsed lanes, polylines still flat."""
    lane_id, points, lengths, lane_type, intersection = parsed
    M = lane_id.shape[0]
    polylines = np.concatenate([keep + kind * M for kind in Polyline])
    sub_len = lengths[polylines]
    sub_start = (np.cumsum(lengths) - lengths)[polylines]
    idx = np.arange(int(sub_len.sum())) + np.repeat(
        sub_start - (np.cumsum(sub_len) - sub_len), sub_len
    )
    return lane_id[keep], points[idx], sub_len, lane_type[keep], intersection[keep]


def read_lanes(path: Path, scenario_id: str, limits: IngestLimits | None = None) -> RawLanes:
    """Parse and validate the lane segments of a log map JSON.

    Unusable lane segments are dropped (see the module docstring) and listed in
    :attr:`RawLanes.dropped`; the map is rejected only when it cannot be read or parsed, is not
    an object with a ``lane_segments`` object, or has segments but none usable.

    Two paths, one result: a map that AV2's schema takes (every field of every object present,
    of its kind, and no other field) and whose lanes all pass the checks is decoded by msgspec
    (:func:`_decode_typed`, ~2x less CPU: no dict per point); any other map (not JSON, another
    layout, a lane to drop) is parsed by orjson and checked lane by lane, as it always was, so
    that its reject or its dropped lanes do not depend on the decoder.

    Args:
        path: the ``log_map_archive_<id>.json`` file.
        scenario_id: for error messages.
        limits: ``max_map_bytes`` is checked on the file's size before it is read (None: only
            :data:`MAX_SCENARIO_FILE_BYTES`).

    Returns:
        The usable lanes, city frame, in map order.

    Raises:
        TransformError: missing, unreadable or too large file, invalid JSON, a malformed map,
            no usable lane segment.
    """
    blob = _read_file(
        path,
        scenario_id,
        (RejectReason.MISSING_MAP, RejectReason.UNREADABLE_MAP),
        None if limits is None else limits.max_map_bytes,
    )
    typed = _decode_typed(blob)
    if typed is not None:
        parsed = _parse_typed(typed)
        if _lane_problems(parsed) is None:  # the common case: a well-formed map, no lane drop
            return _raw_lanes(parsed, ())
    # Anything else (not JSON, not AV2's schema, a lane to drop) takes the general path below,
    # which the typed one must agree with wherever both apply.
    try:
        data = json_loads(blob)
    except (ValueError, RecursionError) as exc:
        raise TransformError(
            scenario_id, RejectReason.UNPARSABLE_MAP, f"{path.name}: {exc}"
        ) from None
    segments = data.get("lane_segments") if isinstance(data, dict) else None
    if not isinstance(segments, dict):
        raise TransformError(
            scenario_id,
            RejectReason.MALFORMED_MAP,
            f"{path.name}: expected an object with a 'lane_segments' object",
        )
    segs = list(segments.values())
    dropped: list[tuple[int, DroppedLane]] = []
    try:
        parsed = _parse_segments(segs)
        source = np.arange(len(segs))
    except _PARSE_ERRORS:
        parsed, source, dropped = _parse_each(list(segments.items()))
    problems = _lane_problems(parsed)
    if problems is not None or dropped:
        if problems is None:
            problems = np.zeros((len(_LANE_CHECKS), parsed[0].shape[0]), dtype=bool)
        bad = problems.any(axis=0)
        lane_id = parsed[0]
        _, inverse, counts = np.unique(lane_id, return_inverse=True, return_counts=True)
        for k in np.flatnonzero(bad):
            check = _LANE_CHECKS[int(problems[:, k].argmax())]
            lid = int(lane_id[k])
            if check == LaneDrop.UNKNOWN_LANE_TYPE:
                text = f"lane_type {segs[source[k]]['lane_type']!r} not in av2 LaneType"
            elif check == LaneDrop.DUPLICATE_ID:
                text = f"its id is shared by {int(counts[inverse.reshape(-1)[k]])} lane segments"
            else:
                text = _LANE_CHECK_TEXT[check]
            dropped.append((int(source[k]), DroppedLane(lid, check, f"lane {lid}: {text}")))
        dropped.sort(key=itemgetter(0))
        if not (~bad).any() and segs:
            why = Counter(d.reason for _, d in dropped)
            raise TransformError(
                scenario_id,
                RejectReason.NO_USABLE_LANES,
                f"{path.name}: none of its {len(segs)} lane segments is usable "
                f"({', '.join(f'{r}: {n}' for r, n in sorted(why.items()))}), e.g. "
                f"{dropped[0][1].detail}",
            )
        parsed = _take_lanes(parsed, np.flatnonzero(~bad))
    return _raw_lanes(parsed, tuple(d for _, d in dropped))


def _raw_lanes(parsed: _ParsedLanes, dropped: tuple[DroppedLane, ...]) -> RawLanes:
    lane_id, points, lengths, lane_type, intersection = parsed
    return RawLanes(
        lane_id=lane_id,
        points=points,
        lengths=lengths,
        lane_type=lane_type.astype(np.uint8),
        intersection=intersection,
        dropped=dropped,
    )


def _listing(path: Path, scenario_id: str) -> set[str]:
    """The names in a scenario directory entry, or a reject naming why it cannot be used."""
    try:
        info = path.stat()  # follows a symlink
    except OSError as exc:
        if path.is_symlink():
            try:
                target = os.readlink(path)
            except OSError:
                target = "?"
            raise TransformError(
                scenario_id,
                RejectReason.BROKEN_LINK,
                f"{display_name(path.name)} is a symlink to {display_name(target)!r}, which "
                f"does not resolve ({_os_error(exc)})",
            ) from None
        raise TransformError(
            scenario_id, RejectReason.UNREADABLE_DIR, f"{path}: {_os_error(exc)}"
        ) from None
    if not stat.S_ISDIR(info.st_mode):
        kind = "a regular file" if stat.S_ISREG(info.st_mode) else "not a regular file either"
        link = " (through a symlink)" if path.is_symlink() else ""
        raise TransformError(
            scenario_id,
            RejectReason.NOT_A_DIRECTORY,
            f"{display_name(path.name)} is {kind}{link}, not a scenario directory",
        )
    try:
        with os.scandir(path) as entries:
            return {e.name for e in entries}
    except OSError as exc:
        raise TransformError(
            scenario_id, RejectReason.UNREADABLE_DIR, f"cannot list {path}: {_os_error(exc)}"
        ) from None


def check_entry(split_dir: Path, name: str) -> Path:
    """Check one entry of a raw split directory before its files are read.

    Args:
        split_dir: the raw split directory.
        name: the entry's name (as :func:`os.scandir` gives it).

    Returns:
        ``split_dir / name``: a listable directory (or a link to one) named by a scenario id,
        holding both of the scenario's files by name.

    Raises:
        TransformError: (scenario id = the name, made printable by :func:`display_name`)
            ``bad_scenario_id``, ``broken_link``, ``not_a_directory``, ``unreadable_dir``,
            ``missing_parquet`` or ``missing_map``.
    """
    if not is_scenario_id(name):
        shown = display_name(name)
        raise TransformError(
            shown,
            RejectReason.BAD_SCENARIO_ID,
            f"entry {shown!r} of the raw split dir is not named by an AV2 scenario id (a "
            "lowercase 8-4-4-4-12 hex UUID)",
        )
    path = Path(split_dir) / name
    names = _listing(path, name)
    parquet_name, map_name = scenario_filenames(name)
    missing = [n for n in (parquet_name, map_name) if n not in names]
    if missing:
        reason = (
            RejectReason.MISSING_PARQUET if parquet_name in missing else RejectReason.MISSING_MAP
        )
        raise TransformError(name, reason, f"{path.name}/ lacks {' and '.join(missing)}")
    return path


def read_scenario(scenario_dir: Path, limits: IngestLimits | None = None) -> RawScenario:
    """Read and validate one ``<raw_split_dir>/<scenario_id>/`` directory.

    Args:
        scenario_dir: the scenario directory; its name is the scenario id.
        limits: caps checked before each file is decoded (:class:`IngestLimits`).

    Returns:
        The validated scenario (city frame).

    Raises:
        TransformError: the first problem found (see the module docstring).
    """
    scenario_dir = check_entry(Path(scenario_dir).parent, Path(scenario_dir).name)
    scenario_id = scenario_dir.name
    parquet_name, map_name = scenario_filenames(scenario_id)
    tracks = read_tracks(scenario_dir / parquet_name, scenario_id, limits)
    lanes = read_lanes(scenario_dir / map_name, scenario_id, limits)
    return RawScenario(lanes=lanes, **tracks)
