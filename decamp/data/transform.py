"""The ego-centric transform (Algorithm 1 of the paper) of scenarios into a scene store.

Per scene (:func:`transform_scene`, pure): the AV's city position ``o`` and heading ``θ`` at
``CURRENT_STEP`` define the frame; positions become ``(p̃ − o) · R(θ)``, velocities ``ṽ · R(θ)``,
headings ``wrap(ψ̃ − θ)`` in (−π, π] (the helpers of :mod:`decamp.geometry`).

Agent selection:

- kept: every track with a row at ``CURRENT_STEP`` within ``radius`` of the AV there; the AV;
  the focal track and every SCORED track, whatever their distance and even when they have no
  row at the current step;
- with ``drop_offroad``, a kept track whose current position is farther than
  ``offroad_distance`` from every lane centerline of the map (point-to-segment distance) is
  dropped again; the AV, the focal track and scored tracks never are.

Row order within a scene: the AV, then the focal track, then the others sorted by
``track_id`` (string order). Steps without a row have ``valid`` False and zeros.

Lanes: every segment with a centerline point within ``radius`` of the AV, sorted by lane id;
the centerline resampled (all lanes at once) to ``lane_points`` points evenly spaced in arc
length, in the ego frame; width = mean distance between the left and right boundaries, both
resampled the same way; the lane type code and intersection flag. A scene with no lane in the
radius is rejected. Lane segments that cannot be used (degenerate or malformed, see
:mod:`decamp.data.av2io`) are dropped from their scene when the map is read, and recorded.

:func:`transform_split` runs it over a whole split with worker processes and streams the
result, chunk by chunk, into a :class:`~decamp.data.store.SceneStoreWriter`. Every entry of the
raw split directory ends up in the store or in ``rejects.parquet`` with its reason: names that
are not scenario ids (hidden ones included), files, broken links, unreadable directories,
scenario directories lacking a file, bad content, and anything that raised unexpectedly
(``unexpected_error``) all get a row; none is skipped. Each lane segment dropped from a stored
scene gets a row in ``dropped_lanes.parquet``, and ``summary.json`` counts them by reason.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from polars.exceptions import PanicException
from rich.progress import Progress

from decamp.choices import DataScope
from decamp.constants import CURRENT_STEP, SCORED_CATEGORIES, TOTAL_STEPS, scenario_filenames
from decamp.data.av2io import (
    IngestLimits,
    LaneDrop,
    Polyline,
    RawLanes,
    RawScenario,
    RejectReason,
    TransformError,
    check_entry,
    check_tracks,
    display_name,
    is_scenario_id,
    read_lanes,
    read_scenario,
    read_track_table,
)
from decamp.data.store import XY, SceneRows, SceneStoreWriter, write_placeholder, write_pointer
from decamp.geometry import rotation_matrix, wrap_angle
from decamp.params import TransformParams
from decamp.workers import WorkerDiedError as PoolWorkerDiedError
from decamp.workers import ordered_map

__all__ = [
    "IngestLimits",
    "LaneDrop",
    "RejectReason",
    "TransformConfig",
    "TransformError",
    "TransformSummary",
    "WorkerDiedError",
    "distance_to_polylines",
    "list_entries",
    "list_scenarios",
    "resample_polylines",
    "transform_scenario_dir",
    "transform_scene",
    "transform_split",
]

DEFAULT_RADIUS = 150.0
DEFAULT_LANE_POINTS = 20
DEFAULT_OFFROAD_DISTANCE = 5.0
DEFAULT_CHUNK_SCENES = 512
DEFAULT_SHARD_CHUNKS = 16
#: Scenarios per task handed to a worker process (independent of the worker count).
TASK_SCENES = 64
#: Tasks in flight per worker: bounds the results waiting in memory.
TASKS_IN_FLIGHT_PER_WORKER = 2
#: Gap (m) put between consecutive polylines on the shared arc-length axis of the resampler.
_POLYLINE_GAP = 1.0
#: (3,) the :class:`Polyline` kinds, in the order :class:`RawLanes` stores them.
_POLYLINE_KINDS = np.arange(len(Polyline), dtype=np.int64)
#: SCORED_CATEGORIES as a lookup table over uint8 category codes (np.isin costs ~40 µs a call).
_SCORED = np.zeros(256, dtype=bool)
_SCORED[list(SCORED_CATEGORIES)] = True


@dataclass(frozen=True)
class TransformConfig:
    """Selection params of the transform (``params.yaml`` section ``transform``).

    Attributes:
        radius: m around the AV at the current step (``transform.radius``).
        lane_points: centerline points per lane (``transform.lane_points``).
        drop_offroad: drop agents far from every lane (``transform.drop_offroad``).
        offroad_distance: m (``transform.offroad_distance``).
        limits: ``transform.max_track_rows``, ``max_track_bytes``, ``max_map_bytes``.
    """

    radius: float = DEFAULT_RADIUS
    lane_points: int = DEFAULT_LANE_POINTS
    drop_offroad: bool = False
    offroad_distance: float = DEFAULT_OFFROAD_DISTANCE
    #: caps checked before a scenario's files are decoded (``transform.max_*``); None: only
    #: the file-size cap of :mod:`decamp.data.av2io`
    limits: IngestLimits | None = None

    def __post_init__(self) -> None:
        if not self.radius > 0 or not self.offroad_distance > 0:
            raise ValueError(
                f"radius and offroad_distance must be > 0, got {self.radius}, "
                f"{self.offroad_distance}"
            )
        if self.lane_points < XY:
            raise ValueError(f"lane_points must be >= {XY}, got {self.lane_points}")


# --------------------------------------------------------------------------- polylines
def _squared_norm(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(...,) ``x² + y²`` of (..., 2) vectors.

    Two products and one sum: the same float64 values, bit for bit, as ``(v ** 2).sum(-1)``
    (a sum of two squares has one rounding either way), at ~1/5 of its cost here (numpy's
    reduction over a length-2 axis is slow).
    """
    x, y = v[..., 0], v[..., 1]
    result: npt.NDArray[np.float64] = x * x + y * y
    return result


def _as_complex(xy: npt.NDArray[np.floating]) -> npt.NDArray[np.complex128]:
    """(...,) complex128 view (x real, y imaginary) of (..., 2) points; no copy when the pairs
    are float64 and adjacent in memory (any row stride), else of a float64 copy.

    Gathering, scattering or translating 2-D points one complex number each: numpy's fancy
    indexing and broadcasting over a trailing axis of length 2 cost ~5x more (19 vs 4 µs for a
    scene's 2k rows). Same bytes, same IEEE results: complex ± is componentwise, and a cast to
    complex64 rounds each part as the float32 cast of a float64 does.
    """
    a = np.asarray(xy, dtype=np.float64)
    if a.strides[-1] != a.itemsize:
        a = np.ascontiguousarray(a)
    result: npt.NDArray[np.complex128] = a.view(np.complex128)[..., 0]
    return result


def _as_xy(z: npt.NDArray[np.complexfloating]) -> npt.NDArray[Any]:
    """(..., 2) float64 (float32 for complex64) view of (...,) complex points, the inverse of
    :func:`_as_complex` (of a contiguous copy if they are strided)."""
    z = np.ascontiguousarray(z)
    result: npt.NDArray[Any] = z.view(z.real.dtype).reshape(*z.shape, XY)
    return result


def _starts(lengths: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    return np.cumsum(lengths) - lengths


def ragged_take(
    flat: npt.NDArray[Any], lengths: npt.NDArray[np.int64], select: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[Any], npt.NDArray[np.int64]]:
    """The polylines ``select`` of a flat ragged array, still flat.

    Args:
        flat: (N, ...) concatenated polylines.
        lengths: (M,) points per polyline.
        select: (K,) polyline indices, in the wanted order.

    Returns:
        (sum lengths[select], ...) points and (K,) their lengths.
    """
    sub_len = lengths[select]
    sub_start = _starts(lengths)[select]
    idx = np.arange(int(sub_len.sum())) + np.repeat(sub_start - _starts(sub_len), sub_len)
    if flat.ndim == XY and flat.shape[1] == XY and flat.dtype == np.float64:  # points
        return _as_xy(_as_complex(flat)[idx]), sub_len
    return flat[idx], sub_len


@lru_cache(maxsize=8)
def _unit_steps(num_points: int) -> npt.NDArray[np.float64]:
    """(P,) evenly spaced in [0, 1] (cached; read only)."""
    steps = np.linspace(0.0, 1.0, num_points)
    steps.flags.writeable = False
    return steps


def resample_polylines(
    points: npt.NDArray[np.floating], lengths: npt.NDArray[np.int64], num_points: int
) -> npt.NDArray[np.float64]:
    """Resample ragged polylines to ``num_points`` points evenly spaced in arc length, at once.

    All polylines share one arc-length axis, each shifted past the previous one's end by a
    gap, so two ``np.interp`` calls (x and y) resample every polyline; no loop over them.
    The first and last points are kept exactly; a polyline of zero length gives its first
    point repeated.

    Args:
        points: (N, 2) concatenated polylines.
        lengths: (M,) points per polyline, each >= 2.
        num_points: P >= 2.

    Returns:
        (M, P, 2) float64.
    """
    N, _ = points.shape
    M = lengths.shape[0]
    if M == 0:
        return np.zeros((0, num_points, XY))
    pts = np.asarray(points, dtype=np.float64)
    starts = _starts(lengths)
    step = np.sqrt(_squared_norm(pts[1:] - pts[:-1]))  # np.diff's values, without its wrapper
    step[starts[1:] - 1] = 0.0  # no length between one polyline's end and the next's start
    cum = np.zeros(N)
    np.cumsum(step, out=cum[1:])
    local = cum - np.repeat(cum[starts], lengths)  # (N,) arc length within each polyline
    total = local[starts + lengths - 1]
    spans = total + _POLYLINE_GAP
    shift = np.cumsum(spans) - spans
    axis = local + np.repeat(shift, lengths)  # non-decreasing; polylines apart by the gap
    target = (shift[:, None] + _unit_steps(num_points) * total[:, None]).ravel()
    out = np.empty((M, num_points, XY))
    out[..., 0] = np.interp(target, axis, pts[:, 0]).reshape(M, num_points)
    out[..., 1] = np.interp(target, axis, pts[:, 1]).reshape(M, num_points)
    return out


def distance_to_polylines(
    query: npt.NDArray[np.floating],
    points: npt.NDArray[np.floating],
    lengths: npt.NDArray[np.int64],
) -> npt.NDArray[np.float64]:
    """Distance of each query point to the nearest segment of any polyline.

    Args:
        query: (K, 2).
        points: (N, 2) concatenated polylines.
        lengths: (M,) points per polyline, each >= 2.

    Returns:
        (K,) float64; inf when there is no polyline.
    """
    K, _ = query.shape
    if lengths.shape[0] == 0 or K == 0:
        return np.full(K, np.inf)
    pts = np.asarray(points, dtype=np.float64)
    inner = np.ones(pts.shape[0] - 1, dtype=bool)
    inner[_starts(lengths)[1:] - 1] = False  # pairs that straddle two polylines
    a, b = pts[:-1][inner], pts[1:][inner]  # (G, 2)
    ab = b - a
    ab2 = np.einsum("gi,gi->g", ab, ab)
    rel = np.asarray(query, dtype=np.float64)[:, None, :] - a[None]  # (K, G, 2)
    t = np.divide(
        np.einsum("kgi,gi->kg", rel, ab), ab2, out=np.zeros((K, a.shape[0])), where=ab2 > 0
    )
    t = np.clip(t, 0.0, 1.0)
    gap = rel - t[..., None] * ab[None]
    return np.sqrt(np.einsum("kgi,kgi->kg", gap, gap).min(axis=1))


def _lane_min_distance(lanes: RawLanes, origin: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(M,) distance from ``origin`` to the nearest centerline point of each lane."""
    lengths = lanes.centerline_len
    centerline = lanes.points[: int(lengths.sum())]  # the centerlines come first
    d2 = _squared_norm(_as_xy(_as_complex(centerline) - _as_complex(origin)))
    return np.sqrt(np.minimum.reduceat(d2, _starts(lengths)))


# --------------------------------------------------------------------------- one scene
def _select_agents(
    raw: RawScenario,
    cur_pos: npt.NDArray[np.float64],
    origin: npt.NDArray[np.float64],
    cfg: TransformConfig,
    lane_dist: npt.NDArray[np.float64],
) -> npt.NDArray[np.int64]:
    """Kept track indices in row order (AV, focal, others by track id)."""
    with np.errstate(invalid="ignore"):  # NaN (no row at the current step) -> not near
        near = _squared_norm(cur_pos - origin) <= cfg.radius**2
    protected = _SCORED[raw.track_category]  # a new array (categories are validated uint8)
    protected[[raw.av_index, raw.focal_index]] = True
    keep = near | protected
    if cfg.drop_offroad:
        lanes = raw.lanes
        candidates = np.flatnonzero(keep & ~protected)
        nearby = np.flatnonzero(lane_dist <= cfg.radius + cfg.offroad_distance)
        pts, lens = ragged_take(lanes.centerline, lanes.centerline_len, nearby)
        offroad = distance_to_polylines(cur_pos[candidates], pts, lens) > cfg.offroad_distance
        keep[candidates[offroad]] = False
    head = [raw.av_index] if raw.focal_index == raw.av_index else [raw.av_index, raw.focal_index]
    keep[head] = False
    return np.concatenate([np.asarray(head, dtype=np.int64), np.flatnonzero(keep)]).astype(np.int64)


def _resampled_lanes(
    lanes: RawLanes, select: npt.NDArray[np.int64], num_points: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(K, P, 2) city-frame resampled centerlines and (K,) widths of the selected lanes.

    Centerlines, left and right boundaries of all K lanes are resampled in one call; the
    width is the mean distance between the resampled boundaries.
    """
    K, M = select.shape[0], lanes.num_lanes
    polylines = np.add.outer(_POLYLINE_KINDS * M, select).ravel()  # centerlines, lefts, rights
    resampled = resample_polylines(*ragged_take(lanes.points, lanes.lengths, polylines), num_points)
    center, left, right = resampled[:K], resampled[K : 2 * K], resampled[2 * K :]
    # np.mean's own arithmetic (its sum, then a division by the count) without its wrapper
    width = np.add.reduce(np.sqrt(_squared_norm(left - right)), axis=1) / num_points
    return center, width


def transform_scene(raw: RawScenario, cfg: TransformConfig | None = None) -> SceneRows:
    """Algorithm 1 on one validated scenario.

    Args:
        raw: a scenario from :func:`decamp.data.av2io.read_scenario`.
        cfg: selection params (defaults: radius 150 m, 20 lane points, no off-road drop).

    Returns:
        One scene: A agent rows (AV, focal, others by track id), L lane rows.

    Raises:
        TransformError: no lane segment within the radius.
    """
    cfg = cfg or TransformConfig()
    N, T = raw.num_tracks, TOTAL_STEPS
    at_current = np.flatnonzero(raw.row_step == CURRENT_STEP)
    current_track = raw.row_track[at_current]
    cur_pos = np.full((N, XY), np.nan)
    _as_complex(cur_pos)[current_track] = _as_complex(raw.position)[at_current]
    av_row = at_current[current_track == raw.av_index][0]
    origin = raw.position[av_row].copy()
    theta = float(raw.heading[av_row])

    lane_dist = _lane_min_distance(raw.lanes, origin)
    lane_sel = np.flatnonzero(lane_dist <= cfg.radius)
    if lane_sel.size == 0:
        raise TransformError(
            raw.scenario_id,
            RejectReason.NO_LANES_IN_RADIUS,
            f"no lane segment within {cfg.radius:g} m of the AV (nearest at "
            f"{lane_dist.min(initial=np.inf):.1f} m, {raw.lanes.num_lanes} lanes in the map)",
        )
    lane_sel = lane_sel[np.argsort(raw.lanes.lane_id[lane_sel], kind="stable")]
    L, P = lane_sel.shape[0], cfg.lane_points
    center, lane_width = _resampled_lanes(raw.lanes, lane_sel, P)

    order = _select_agents(raw, cur_pos, origin, cfg, lane_dist)
    A = order.shape[0]
    row_of_track = np.full(N, -1, dtype=np.int64)
    row_of_track[order] = np.arange(A)
    agent_row = row_of_track[raw.row_track]
    kept = np.flatnonzero(agent_row >= 0)
    K = kept.shape[0]
    cell = agent_row[kept] * T + raw.row_step[kept]  # (K,) flat (row, step) of each kept row

    # Algorithm 1 (geometry.city_to_ego / rotate_to_ego, the same operations): one R(θ), one
    # matmul for the agents' positions and the lanes' points together, one for the velocities;
    # points as complex numbers for the gathers, the translation and the scatters.
    LP = L * P
    city = np.empty(K + LP + K, np.complex128)
    np.subtract(_as_complex(raw.position)[kept], _as_complex(origin), out=city[:K])
    np.subtract(_as_complex(center).ravel(), _as_complex(origin), out=city[K : K + LP])
    city[K + LP :] = _as_complex(raw.velocity)[kept]
    ego = _as_xy(city) @ rotation_matrix(theta)  # (K + L*P + K, 2)
    ego_velocity = ego[K + LP :]
    position = np.zeros(A * T, np.complex64)
    heading = np.zeros(A * T, np.float32)
    velocity = np.zeros(A * T, np.complex64)
    valid = np.zeros(A * T, bool)
    position[cell] = _as_complex(ego[:K])
    heading[cell] = wrap_angle(raw.heading[kept] - theta)
    velocity[cell] = _as_complex(ego_velocity)
    valid[cell] = True
    lane_points = ego[K : K + LP].reshape(L, P, XY).astype(np.float32)
    focal_row = int(row_of_track[raw.focal_index])
    return SceneRows(
        position=_as_xy(position).reshape(A, T, XY),
        heading=heading.reshape(A, T),
        velocity=_as_xy(velocity).reshape(A, T, XY),
        valid=valid.reshape(A, T),
        type=raw.track_type[order],
        category=raw.track_category[order],
        lane_points=lane_points,
        lane_type=raw.lanes.lane_type[lane_sel],
        lane_width=lane_width.astype(np.float32),
        lane_intersection=raw.lanes.intersection[lane_sel],
        num_agents=np.array([A], np.int64),
        num_lanes=np.array([L], np.int64),
        origin=origin[None].astype(np.float64),
        theta=np.array([theta], np.float64),
        focal_row=np.array([focal_row], np.int64),
        scenario_id=[raw.scenario_id],
        city=[raw.city],
        track_id=[raw.track_ids[i] for i in order.tolist()],  # Python ints index faster
    )


def transform_scenario_dir(scenario_dir: Path, cfg: TransformConfig | None = None) -> SceneRows:
    """Read, validate and transform one ``<raw_split_dir>/<scenario_id>/`` directory.

    Raises:
        TransformError: the scenario cannot be used.
    """
    cfg = cfg or TransformConfig()
    return transform_scene(read_scenario(scenario_dir, cfg.limits), cfg)


# --------------------------------------------------------------------------- a split
@dataclass
class TransformSummary:
    """What :func:`transform_split` wrote.

    Attributes:
        scenes: scenes in the store.
        agents: agent rows.
        lanes: lane rows.
        rejects: entries of the raw split dir not used (each in ``rejects.parquet``).
        rejects_by_reason: reason code -> count.
        seconds: wall time of the run.
        dropped_lanes: lane segments left out of stored scenes (``dropped_lanes.parquet``).
        dropped_lanes_by_reason: :class:`LaneDrop` code -> count.
    """

    scenes: int
    agents: int
    lanes: int
    rejects: int
    rejects_by_reason: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    dropped_lanes: int = 0
    dropped_lanes_by_reason: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        """One line for the CLI."""
        why = ", ".join(f"{k}: {v}" for k, v in sorted(self.rejects_by_reason.items()))
        drop_why = ", ".join(f"{k}: {v}" for k, v in sorted(self.dropped_lanes_by_reason.items()))
        dropped = (
            f", {self.dropped_lanes} lane segments dropped ({drop_why})"
            if self.dropped_lanes
            else ""
        )
        return (
            f"{self.scenes} scenes, {self.agents} agents, {self.lanes} lanes, "
            f"{self.rejects} rejects{f' ({why})' if why else ''}{dropped} in {self.seconds:.1f} s"
        )


@dataclass(frozen=True)
class _TaskResult:
    #: the task's scenes: packed into one group in a worker process (one array per field
    #: pickles cheaply), else one group per scene (the writer concatenates them into chunks)
    rows: SceneRows | list[SceneRows]
    rejects: list[tuple[str, str, str]]
    #: (scenario_id, lane_id or None, reason, detail) of the lanes dropped from stored scenes
    dropped: list[tuple[str, int | None, str, str]] = field(default_factory=list)


def _unexpected(name: str, exc: BaseException) -> TransformError:
    """A reject for an exception no check foresaw: one scenario never stops a split."""
    text = str(exc).splitlines()[0] if str(exc) else ""
    return TransformError(
        display_name(name), RejectReason.UNEXPECTED_ERROR, f"{type(exc).__name__}: {text}"
    )


def _run_task(
    raw_split_dir: Path,
    entries: Sequence[str],
    cfg: TransformConfig,
    strict: bool,
    pack: bool = True,
) -> _TaskResult:
    """Transform entries of a raw split dir (a worker's job); every entry that is not a usable
    scenario is a reject (collected, or raised with ``strict``).

    Phase by phase over the whole task (every entry check, every track table read, every
    track table checked, then every map, then Algorithm 1) rather than scenario by scenario:
    each phase's code stays in the CPU caches, which saves ~10% per scene (the Parquet read
    and the checks of its columns apart: ~0.06 ms more). A scenario's own steps keep their
    order, so its reject is the same. Results and rejects keep the order of ``entries``.
    With ``pack`` (a worker process: its result is pickled) the scenes come back as one
    group, else as one group each (the writer concatenates them into its chunks anyway).
    """
    failed: dict[int, TransformError] = {}

    def attempt(index: int, step: Callable[[], Any]) -> Any:
        try:
            return step()
        except TransformError as exc:
            failed[index] = exc
        except (Exception, PanicException) as exc:  # recorded as a reject, never raised
            failed[index] = _unexpected(entries[index], exc)
        return None

    checked = [
        attempt(i, partial(check_entry, raw_split_dir, name)) for i, name in enumerate(entries)
    ]
    names = [scenario_filenames(name) for name in entries]
    dirs = [raw_split_dir / name for name in entries]
    tables: list[Any] = [
        None
        if c is None
        else attempt(i, partial(read_track_table, dirs[i] / names[i][0], entries[i], cfg.limits))
        for i, c in enumerate(checked)
    ]
    tracks: list[Any] = [
        None if t is None else attempt(i, partial(check_tracks, t, entries[i]))
        for i, t in enumerate(tables)
    ]
    del tables  # what the scenes need of them, the tracks hold
    lanes: list[Any] = [
        None
        if t is None
        else attempt(i, partial(read_lanes, dirs[i] / names[i][1], entries[i], cfg.limits))
        for i, t in enumerate(tracks)
    ]
    scenes = [
        None if lane is None else attempt(i, partial(_transform_raw, tracks[i], lane, cfg))
        for i, lane in enumerate(lanes)
    ]
    if strict and failed:
        raise failed[min(failed)]
    rejects = [(e.scenario_id, e.reason, e.detail) for _, e in sorted(failed.items())]
    kept = [scene for scene in scenes if scene is not None]
    dropped = [
        (entries[i], d.lane_id, str(d.reason), d.detail)
        for i, (scene, lane) in enumerate(zip(scenes, lanes, strict=True))
        if scene is not None
        for d in lane.dropped
    ]
    rows = SceneRows.concat(kept, cfg.lane_points) if pack else kept
    return _TaskResult(rows, rejects, dropped)


def _transform_raw(tracks: dict[str, Any], lanes: RawLanes, cfg: TransformConfig) -> SceneRows:
    return transform_scene(RawScenario(lanes=lanes, **tracks), cfg)


def list_entries(raw_split_dir: Path) -> list[str]:
    """Every entry name of a raw split dir, hidden ones included, sorted: what the transform
    turns into scenes or rejects.

    Raises:
        FileNotFoundError: ``raw_split_dir`` is not a directory, or it cannot be listed.
    """
    raw_split_dir = Path(raw_split_dir)
    if not raw_split_dir.is_dir():
        raise FileNotFoundError(f"raw split dir {raw_split_dir} not found (run `decamp download`)")
    try:
        with os.scandir(raw_split_dir) as scan:
            return sorted(entry.name for entry in scan)
    except OSError as exc:
        raise FileNotFoundError(f"raw split dir {raw_split_dir} cannot be listed: {exc}") from None


def list_scenarios(raw_split_dir: Path) -> list[str]:
    """Sorted scenario ids: the entries of a raw split dir that are named by a scenario id
    and are directories (or links to directories); not checked further.

    Raises:
        FileNotFoundError: ``raw_split_dir`` is not a directory.
    """
    raw_split_dir = Path(raw_split_dir)
    return [
        name
        for name in list_entries(raw_split_dir)
        if is_scenario_id(name) and (raw_split_dir / name).is_dir()
    ]


class WorkerDiedError(RuntimeError):
    """A worker process died (SIGKILL, the OOM killer...) with a task in flight.

    Args:
        task: the index of the first task in flight (0-based).
        entries: its entries of the raw split dir.
        tasks: the number of tasks of the split.
    """

    def __init__(self, task: int, entries: Sequence[str], tasks: int) -> None:
        first, last = display_name(entries[0]), display_name(entries[-1])
        super().__init__(
            f"a transform worker process died (killed by a signal, e.g. by the OOM killer) "
            f"while task {task + 1} of {tasks} (entries {first} .. {last}) was in flight; "
            "nothing was written"
        )
        self.task = task
        self.entries = list(entries)


def _results(
    raw_split_dir: Path,
    tasks: list[list[str]],
    cfg: TransformConfig,
    strict: bool,
    workers: int,
) -> Iterator[_TaskResult]:
    """Task results in task order; at most a few tasks per worker in flight.

    Worker processes come from :func:`decamp.workers.ordered_map`: a worker that dies
    (SIGKILL, the OOM killer), at any moment, stops the transform at once with
    :class:`WorkerDiedError` naming the first task it held. Workers are spawned (polars'
    thread pool does not survive fork()), with one polars thread each.

    Raises:
        WorkerDiedError: a worker process died.
    """
    if workers <= 1:
        for ids in tasks:
            yield _run_task(raw_split_dir, ids, cfg, strict, pack=False)
        return
    args = [(raw_split_dir, ids, cfg, strict) for ids in tasks]
    try:
        yield from ordered_map(
            _run_task, args, workers, TASKS_IN_FLIGHT_PER_WORKER, env={"POLARS_MAX_THREADS": "1"}
        )
    except PoolWorkerDiedError as died:
        raise WorkerDiedError(died.task, tasks[died.task], len(tasks)) from None


def transform_split(
    raw_split_dir: Path,
    out_dir: Path,
    *,
    split: str,
    radius: float = DEFAULT_RADIUS,
    lane_points: int = DEFAULT_LANE_POINTS,
    drop_offroad: bool = False,
    offroad_distance: float = DEFAULT_OFFROAD_DISTANCE,
    chunk_scenes: int = DEFAULT_CHUNK_SCENES,
    shard_chunks: int = DEFAULT_SHARD_CHUNKS,
    workers: int = 1,
    strict: bool = False,
    progress: bool = False,
    limits: IngestLimits | None = None,
) -> TransformSummary:
    """Transform every scenario of a raw split dir into a scene store at ``out_dir``.

    Entries go in sorted name order; the store is byte-identical for any ``workers``. Memory
    stays flat: results stream into the writer, which writes whole chunks as they fill. Every
    entry is a scene or a reject; lane segments dropped from stored scenes are listed in
    ``dropped_lanes.parquet`` (never a reason to stop, even with ``strict``).

    Args:
        raw_split_dir: ``data/raw/<split>`` with one directory per scenario.
        out_dir: ``data/scenes/<split>``; replaced atomically on success.
        split: split name (recorded).
        radius: ``transform.radius``.
        lane_points: ``transform.lane_points``.
        drop_offroad: ``transform.drop_offroad``.
        offroad_distance: ``transform.offroad_distance``.
        chunk_scenes: ``transform.chunk_scenes``.
        shard_chunks: ``transform.shard_chunks``.
        workers: processes (1 = in this process).
        strict: raise on the first bad entry instead of recording it.
        progress: show a rich progress bar.
        limits: ``transform.max_track_rows``, ``max_track_bytes``, ``max_map_bytes``: a
            scenario past one is a ``too_large`` reject, found before it is decoded.

    Returns:
        The counts of what was written.

    Raises:
        FileNotFoundError: ``raw_split_dir`` does not exist or cannot be listed.
        TransformError: with ``strict``, the first bad entry.
        WorkerDiedError: a worker process died (within seconds, naming the task).
        Nothing is written either way: an old store at ``out_dir`` stays as it was.
    """
    t0 = time.perf_counter()
    raw_split_dir = Path(raw_split_dir)
    cfg = TransformConfig(radius, lane_points, drop_offroad, offroad_distance, limits)
    entries = list_entries(raw_split_dir)
    tasks = [entries[i : i + TASK_SCENES] for i in range(0, len(entries), TASK_SCENES)]
    params: dict[str, Any] = {
        "radius": radius,
        "lane_points": lane_points,
        "drop_offroad": drop_offroad,
        "offroad_distance": offroad_distance,
        "chunk_scenes": chunk_scenes,
        "shard_chunks": shard_chunks,
        **({} if limits is None else asdict(limits)),
    }
    writer = SceneStoreWriter(
        Path(out_dir),
        split=split,
        lane_points=lane_points,
        params=params,
        chunk_scenes=chunk_scenes,
        shard_chunks=shard_chunks,
    )
    with writer, Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"transform {split}", total=len(entries))
        for result in _results(raw_split_dir, tasks, cfg, strict, workers):
            writer.append(result.rows)
            for scenario_id, reason, detail in result.rejects:
                writer.reject(scenario_id, reason, detail)
            writer.drop_lanes(result.dropped)
            rows = [result.rows] if isinstance(result.rows, SceneRows) else result.rows
            bar.advance(task, sum(r.num_scenes for r in rows) + len(result.rejects))
        writer.finish()
        summary = TransformSummary(
            scenes=writer.num_scenes,
            agents=writer.num_agents,
            lanes=writer.num_lanes,
            rejects=sum(writer.rejects_by_reason.values()),
            rejects_by_reason=dict(sorted(writer.rejects_by_reason.items())),
            dropped_lanes=sum(writer.dropped_lanes_by_reason.values()),
            dropped_lanes_by_reason=dict(sorted(writer.dropped_lanes_by_reason.items())),
        )
        summary.seconds = time.perf_counter() - t0
        writer.commit({})  # no wall time in the output: the store is byte-reproducible
    return summary


def transform_with_params(
    raw_split_dir: Path,
    out_dir: Path,
    params: TransformParams,
    *,
    split: str,
    workers: int = 1,
    strict: bool = False,
    progress: bool = False,
) -> TransformSummary:
    """:func:`transform_split` with every setting from ``params`` (``transform.*``: the
    radius, lane points, off-road rule, chunking and ingest limits)."""
    return transform_split(
        raw_split_dir,
        out_dir,
        split=split,
        radius=params.radius,
        lane_points=params.lane_points,
        drop_offroad=params.drop_offroad,
        offroad_distance=params.offroad_distance,
        chunk_scenes=params.chunk_scenes,
        shard_chunks=params.shard_chunks,
        workers=workers,
        strict=strict,
        progress=progress,
        limits=IngestLimits(params.max_track_rows, params.max_track_bytes, params.max_map_bytes),
    )


def scoped_store(out_dir: Path, *, scope: str, source: str, split: str, shared: Path | None) -> str:
    """What a transform stage of ``scope`` writes when the source is another scope's
    (:class:`decamp.choices.DataScope`): a per-seed stage points at the shared store, a
    seed-free stage leaves a placeholder.

    Args:
        out_dir: the stage's store directory.
        scope: ``seed`` or ``shared``.
        source: ``data.source``.
        split: the split.
        shared: the shared store (a ``seed`` stage's ``--shared``).

    Returns:
        One line for the CLI.

    Raises:
        FileNotFoundError: a ``seed`` stage without a shared store to point at.
        StoreFormatError, StoreCorruptError: the shared store cannot be opened.
    """
    if scope == DataScope.SEED:
        if shared is None:
            raise FileNotFoundError(f"data.source={source} is stored once: give --shared STORE")
        pointer = write_pointer(out_dir, shared)
        return f"{out_dir}: the shared {split} store {shared} ({pointer['scenes']} scenes)"
    reason = f"data.source={source} is transformed per seed, into data/s<seed>/scenes/{split}"
    write_placeholder(out_dir, reason)
    return f"{out_dir}: placeholder ({reason})"
