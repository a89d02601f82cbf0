"""Temporal random masks of pre-training, and the masking cache (``decamp mask``).

Count rule, per token and view: a token with ``n`` valid steps gets
``m = clip(floor(ratio * n + 0.5), 1, n - 1)`` masked steps when ``n >= 2`` (so at least
one step is visible and one masked), and ``m = 0`` when ``n < 2`` (a single observation is
never hidden). The masked steps are drawn uniformly among the valid ones: one uniform draw
per (token, view, step), invalid steps pushed to the end, ``argsort``, and the first ``m``
ranks are masked. Padding / invalid steps are therefore never masked.

The cache stores, per agent row of a scene store, ``V`` views of a history mask
(HISTORY_STEPS steps) and a future mask (FUTURE_STEPS), and per lane row ``V`` views of a
point mask, bit-packed along the step axis (``np.packbits``) and chunked in a Zarr v3 store.
The current step (the anchor of every agent token, known to every view) is never masked in
the history: hiding it would only ask the decoder for a trivial zero offset.

Span rule (``mask.span``): ``random`` (the paper's temporal random masking) masks ``m`` valid
steps drawn uniformly, so most masked steps sit between two visible ones and reconstruction
can be interpolation (the paper's section IV-D warns of exactly that at low ratios);
``block`` masks ``m`` *consecutive* valid steps (consecutive in the order of the token's
valid steps), starting at a uniform offset in ``0 .. n − m``, so the masked run must be
extrapolated or bridged over seconds from the scene context (span masking, as in SpanBERT
and the trajectory MAEs that mask segments); ``token`` masks a token *whole* (every maskable
step) with probability ``ratio``, independently per token and view, else not at all
(Forecast-MAE's masking of whole histories, futures and lane segments): a hidden future must
then be forecast from the agent's history and the scene, the fine-tuning task itself. The
count rule does not apply to ``token``: a token has 0 or all of its maskable steps masked.
Rows are processed in fixed blocks, each with its own generator seeded by
``(seed, array, block)``, so the result does not depend on how the work is split. Within a
block the draws are made :data:`DRAW_ROWS` rows at a time from that block's generator, in
order: numpy's generators continue one stream across calls, so the masks are bit for bit
those of one draw over the block, and the stage holds ~:data:`DRAW_ROWS` rows of draws
(tens of MB) whatever the split's size.

Checksums (format version 2): every chunk ends with its CRC32C (zarr's ``crc32c`` codec),
checked on every read, and ``checksums.json`` records every file's CRC32C
(:mod:`decamp.data.checksums`); :meth:`MaskStore.verify` checks every byte. A cache of an
older format is refused with "re-run `decamp mask`".
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from decamp.atomic import atomic_dir
from decamp.choices import MaskSpan
from decamp.constants import CURRENT_STEP, FUTURE_STEPS, HISTORY_STEPS
from decamp.data.checksums import Owner, read_checked, verify_dir, write_checksums
from decamp.data.store import RowReader, SceneStore, open_checked
from decamp.params import MaskParams

#: Rows per random-draw block; part of the cache's definition (changing it changes masks).
MASK_BLOCK_ROWS = 65536
#: Rows drawn at a time within a block (memory only: the masks do not depend on it).
DRAW_ROWS = 8192
#: 2: chunk CRC32C and checksums.json (1: neither).
MASK_FORMAT_VERSION = 2
MASKS_ZARR = "masks.zarr"
MASK_SUMMARY_FILE = "summary.json"
MASK_REMEDY = "re-run `decamp mask`"
#: Blosc-zstd with bit shuffle (masks are bits), then each chunk's CRC32C.
MASK_COMPRESSORS = (BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle"), Crc32cCodec())


class MaskArray:
    """Names of the cached mask arrays and their stream ids for seeding."""

    HISTORY = "history"
    FUTURE = "future"
    LANE = "lane"


_STREAM_ID = {MaskArray.HISTORY: 0, MaskArray.FUTURE: 1, MaskArray.LANE: 2}


def maskable(array: str, valid: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """The steps a mask may cover: valid ones, minus the history's current (anchor) step.

    Args:
        array: a :class:`MaskArray` name.
        valid: (R, T) bool validity of the token's steps.

    Returns:
        (R, T) bool.
    """
    if array != MaskArray.HISTORY:
        return valid
    out = valid.copy()
    out[:, CURRENT_STEP] = False
    return out


def masked_counts(num_valid: npt.NDArray[np.integer], ratio: float) -> npt.NDArray[np.int64]:
    """Number of steps to mask per token, by the count rule of this module.

    Args:
        num_valid: (R,) valid steps per token.
        ratio: mask ratio in (0, 1].

    Returns:
        (R,) int64 counts; 0 where fewer than two steps are valid.
    """
    n = np.asarray(num_valid, dtype=np.int64)
    m = np.floor(ratio * n + 0.5).astype(np.int64)
    m = np.clip(m, 1, np.maximum(n - 1, 1))
    return np.where(n >= 2, m, 0)


def draw_masks(
    valid: npt.NDArray[np.bool_],
    ratio: float,
    views: int,
    rng: np.random.Generator,
    span: str = MaskSpan.RANDOM,
) -> npt.NDArray[np.bool_]:
    """Draw ``views`` masks per token over its valid steps.

    Args:
        valid: (R, T) bool, the token's valid steps.
        ratio: share of valid steps to mask.
        views: number of independent views V.
        rng: the generator (``random``: one draw of shape (R, V, T); ``block`` and
            ``token``: one of shape (R, V)).
        span: a :class:`MaskSpan` value (see the module's span rule).

    Returns:
        (R, V, T) bool, True = masked; only ever True where ``valid``; ``m`` (the count
        rule) steps per token and view, or (``token``) 0 or every valid step.
    """
    R, T = valid.shape
    if span == MaskSpan.TOKEN:
        whole = rng.random((R, views)) < ratio
        return valid[:, None, :] & whole[:, :, None]
    n = valid.sum(axis=1)
    m = masked_counts(n, ratio)
    if span == MaskSpan.BLOCK:
        # rank of every valid step among the token's valid steps: 0 .. n-1
        rank = np.cumsum(valid, axis=1) - 1
        start = np.floor(rng.random((R, views)) * (n - m + 1)[:, None]).astype(np.int64)
        start = np.minimum(start, (n - m)[:, None])
        lo = start[:, :, None]
        r = rank[:, None, :]
        return valid[:, None, :] & (r >= lo) & (r < lo + m[:, None, None])
    if span != MaskSpan.RANDOM:
        raise ValueError(f"mask.span: expected one of {', '.join(MaskSpan)}, got {span!r}")
    keys = rng.random((R, views, T), dtype=np.float32)
    keys[~np.broadcast_to(valid[:, None, :], keys.shape)] = np.inf
    order = np.argsort(keys, axis=-1, kind="stable")
    ranks = np.empty_like(order)
    np.put_along_axis(ranks, order, np.arange(T)[None, None, :].repeat(R, 0).repeat(views, 1), -1)
    return ranks < m[:, None, None]


def block_rng(seed: int, array: str, block: int) -> np.random.Generator:
    """The generator of one block of rows of one cached array."""
    return np.random.default_rng([seed, _STREAM_ID[array], block])


def draw_blocked(
    valid: npt.NDArray[np.bool_],
    ratio: float,
    views: int,
    seed: int,
    array: str,
    first_row: int = 0,
    span: str = MaskSpan.RANDOM,
) -> npt.NDArray[np.bool_]:
    """:func:`draw_masks` over rows ``first_row ..`` in the cache's fixed blocks.

    ``first_row`` must be a multiple of :data:`MASK_BLOCK_ROWS`.

    Args:
        valid: (R, T) bool.

    Returns:
        (R, V, T) bool, True = masked.
    """
    if first_row % MASK_BLOCK_ROWS:
        raise ValueError(f"first_row {first_row} is not a multiple of {MASK_BLOCK_ROWS}")
    R, T = valid.shape
    out = np.empty((R, views, T), dtype=bool)
    for start in range(0, R, MASK_BLOCK_ROWS):  # a few blocks per split, not per token
        stop = min(start + MASK_BLOCK_ROWS, R)
        rng = block_rng(seed, array, (first_row + start) // MASK_BLOCK_ROWS)
        for lo in range(start, stop, DRAW_ROWS):  # one stream per block, drawn in pieces
            hi = min(lo + DRAW_ROWS, stop)
            out[lo:hi] = draw_masks(valid[lo:hi], ratio, views, rng, span)
    return out


def pack(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.uint8]:
    """Bit-pack masks along the last (step) axis: (R, V, T) bool → (R, V, ceil(T/8)) u8."""
    return np.packbits(mask, axis=-1)


def unpack(packed: npt.NDArray[np.uint8], steps: int) -> npt.NDArray[np.bool_]:
    """Inverse of :func:`pack`: (..., ceil(T/8)) u8 → (..., T) bool."""
    return np.unpackbits(packed, axis=-1, count=steps).astype(bool)


@dataclass(frozen=True)
class MaskSummary:
    """What ``decamp mask`` wrote."""

    agents: int
    lanes: int
    views: int
    history_masked_share: float
    future_masked_share: float
    lane_masked_share: float

    def line(self) -> str:
        return (
            f"masks: {self.agents} agent rows, {self.lanes} lane rows, {self.views} views; "
            f"masked share of valid steps: history {self.history_masked_share:.3f}, "
            f"future {self.future_masked_share:.3f}, lane {self.lane_masked_share:.3f}"
        )


def build_mask_cache(
    scenes_dir: Path,
    out_dir: Path,
    params: MaskParams,
    *,
    rows_per_chunk: int = MASK_BLOCK_ROWS,
) -> MaskSummary:
    """Write the masking cache of one scene store, atomically.

    Args:
        scenes_dir: a scene store directory (``decamp transform`` output).
        out_dir: where to write (``data/masks/train``); replaced on success.
        params: ``mask.*``: the ratios (paper 0.3 / 0.7 / 0.5), views per token V, seed and
            span rule (a :class:`MaskSpan` value).
        rows_per_chunk: zarr chunk length along rows.

    Returns:
        A :class:`MaskSummary`.
    """
    store = SceneStore(scenes_dir)
    # built in a temporary dir beside out_dir, swapped in whole (decamp.atomic: no moment
    # without a complete cache; the temp dir is removed on any error)
    with atomic_dir(out_dir) as tmp:
        root = zarr.open_group(tmp / MASKS_ZARR, mode="w")

        num_agents, num_lanes = store.num_agents, store.num_lanes
        views, seed, span = params.views, params.seed, params.span
        specs = [
            (MaskArray.HISTORY, num_agents, HISTORY_STEPS, params.history),
            (MaskArray.FUTURE, num_agents, FUTURE_STEPS, params.future),
            (MaskArray.LANE, num_lanes, store.lane_points, params.lane),
        ]
        shares: dict[str, float] = {}
        for name, rows, steps, ratio in specs:
            packed_width = (steps + 7) // 8
            arr = root.create_array(
                name,
                shape=(rows, views, packed_width),
                dtype="uint8",
                chunks=(max(1, min(rows_per_chunk, rows)), views, packed_width),
                compressors=MASK_COMPRESSORS,
                fill_value=0,
            )
            masked_total = valid_total = 0
            for start in range(0, rows, MASK_BLOCK_ROWS):  # one block (and chunk) at a time
                stop = min(start + MASK_BLOCK_ROWS, rows)
                rng = block_rng(seed, name, start // MASK_BLOCK_ROWS)
                packed = np.empty((stop - start, views, packed_width), dtype=np.uint8)
                for lo in range(start, stop, DRAW_ROWS):  # DRAW_ROWS rows of draws in memory
                    hi = min(lo + DRAW_ROWS, stop)
                    valid = maskable(name, store.token_valid(name, lo, hi))
                    mask = draw_masks(valid, ratio, views, rng, span)
                    packed[lo - start : hi - start] = pack(mask)
                    masked_total += int(np.count_nonzero(mask))
                    valid_total += int(np.count_nonzero(valid)) * views
                arr[start:stop] = packed
            shares[name] = masked_total / max(valid_total, 1)
        root.attrs.update(
            {
                "format_version": MASK_FORMAT_VERSION,
                **dataclasses.asdict(params),
                "num_agents": num_agents,
                "num_lanes": num_lanes,
                "lane_points": store.lane_points,
            }
        )
        summary = MaskSummary(
            agents=num_agents,
            lanes=num_lanes,
            views=views,
            history_masked_share=shares[MaskArray.HISTORY],
            future_masked_share=shares[MaskArray.FUTURE],
            lane_masked_share=shares[MaskArray.LANE],
        )
        text = json.dumps(summary.__dict__, indent=2) + "\n"
        (tmp / MASK_SUMMARY_FILE).write_text(text)
        write_checksums(tmp)
    return summary


def mask_cache_owner(path: Path) -> Owner:
    """The :class:`~decamp.data.checksums.Owner` of the mask cache at ``path``."""
    return Owner(f"mask cache {path}", MASK_REMEDY)


class MaskStore:
    """Reader of a masking cache; rows align with the scene store's agent / lane rows.

    Opening checks the format version, ``checksums.json`` and the zarr metadata; each chunk
    is checked when it is read; :meth:`verify` checks every byte.

    Raises:
        FileNotFoundError: no mask cache at ``path``.
        StoreFormatError: a cache of another format version (re-run `decamp mask`).
        StoreCorruptError: damaged metadata.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not (self.path / MASKS_ZARR).is_dir():
            raise FileNotFoundError(f"no mask cache at {self.path} (run `decamp mask`)")
        self.owner = mask_cache_owner(self.path)
        self._sums = open_checked(self.path, MASKS_ZARR, MASK_FORMAT_VERSION, self.owner)
        root = zarr.open_group(self.path / MASKS_ZARR, mode="r")
        self.attrs: dict[str, Any] = dict(root.attrs)
        self.views = int(self.attrs["views"])
        self.lane_points = int(self.attrs["lane_points"])
        self._arrays: dict[str, RowReader] = {}
        for name in _STREAM_ID:
            node = root[name]
            if not isinstance(node, zarr.Array):
                raise self.owner.error(f"{name} is not an array")
            self._arrays[name] = RowReader(node, self.owner)

    def read(self, array: str, start: int, stop: int) -> npt.NDArray[np.uint8]:
        """Packed masks of rows [start, stop): (R, V, ceil(T/8)) u8 (read directly from the
        chunk files, :class:`decamp.data.store.RowReader`; each chunk's CRC32C checked)."""
        return self._arrays[array].read(start, stop)

    def summary(self) -> dict[str, Any]:
        """The cache's ``summary.json`` (checked)."""
        text = read_checked(self.path, MASK_SUMMARY_FILE, self._sums, self.owner)
        result: dict[str, Any] = json.loads(text)
        return result

    def verify(self) -> None:
        """Check every byte of the cache (a damaged chunk file is named down to its array and
        chunk).

        Raises:
            StoreCorruptError: the first file that differs.
        """
        by_dir = {f"{MASKS_ZARR}/{name}/": reader for name, reader in self._arrays.items()}

        def locate(rel: str) -> None:
            for prefix, reader in by_dir.items():
                if rel.startswith(prefix):
                    reader.locate(self.path / rel)

        verify_dir(self.path, self.owner, locate)
