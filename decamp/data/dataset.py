"""The one data loader of pre-training, fine-tuning and evaluation.

- :class:`SceneDataset` reads a scene store (and optionally a masking cache) a whole chunk of
  scenes at a time and builds a padded :class:`~decamp.data.batch.SceneBatch` for a list of
  scene indices in one vectorised gather (``__getitems__``), packing indices included
  (:class:`~decamp.data.batch.TokenRows`), so the model never looks for its valid tokens
  with a host sync.
- :class:`BatchPlan` decides which scenes make each *global* batch of an epoch, a pure
  function of (seed, epoch) that does not depend on the number of DDP ranks or loader
  workers. The store's chunks are grouped once into fixed *windows* of consecutive chunks
  (at least ``window_chunks`` chunks and ``WINDOW_MIN_BATCHES`` batches of the chosen
  scenes each, so a label-fraction subset still fills its batches); every epoch permutes the
  windows, shuffles the scenes within each window, and cuts each window into batches of its
  own scenes. Given the scenes' sizes it buckets: within a window scenes are ordered by size
  (ties broken at random) before the cut, and the batches are then shuffled within their
  window, so a batch pads to about its own scenes' size (a third fewer tokens on the
  synthetic default). A window's leftover scenes (fewer than a batch) sit the epoch out
  (training), so the step count is the same every epoch.
- Ranks (:class:`RankShare`, :class:`RankPlan`): with ``batch_scope=rank`` (``SHARD``) every
  rank takes its own contiguous part of the scenes (the parts differ by at most one scene)
  and cuts it into batches of its own, from windows of its own chunks, so a rank decodes
  only the chunks of its part (at most its share plus one chunk); every rank takes the
  fewest steps any part gives, and a world of one is the plan of every scene. With
  ``batch_scope=global`` (``SLICE``) every rank takes ``rank::world`` of every global batch
  (shares differ by at most one scene, and spread the scene sizes evenly), so a global batch
  is the same at any world size, at the price of every rank decoding every window. In
  validation (``DEAL``) rank ``r`` takes the ``r``-th contiguous block of the batches.
- :class:`EpochLoader` is built once per run. With ``num_workers`` > 0 it keeps persistent
  worker processes, and each worker builds *whole windows* (all of a window's batches for
  this rank, handed over as one bundle), so every chunk is decoded once per epoch per rank,
  not once per worker; the bundles arrive in window order, so the batches are the same, in
  the same order, for any worker count. Memory is pinned on request (``pin_memory``) for
  ``non_blocking`` copies to the GPU.
- Masks: the training split reads view ``epoch mod V`` of the cache; any other split draws
  deterministic masks on the fly (:func:`decamp.data.masking.draw_masks` with a fixed seed),
  never from training's cache.
"""

from __future__ import annotations

import multiprocessing
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from decamp.constants import FUTURE_STEPS, HISTORY_STEPS
from decamp.data.batch import MAPPING_FIELDS, SceneBatch, TokenRows
from decamp.data.masking import MaskArray, MaskStore, draw_masks, maskable, unpack
from decamp.data.store import SceneStore
from decamp.distributed import split_bounds

#: Chunks kept decoded per dataset (per worker) outside a window (ad-hoc reads, evaluation).
CHUNK_CACHE = 4
#: Consecutive store chunks a window holds at least: the scenes a batch can be drawn from.
WINDOW_CHUNKS = 2
#: Batches of the chosen scenes a window holds at least (more chunks join a window of a
#: sparse subset), so a window's leftover scenes are at most 1 / WINDOW_MIN_BATCHES of it.
WINDOW_MIN_BATCHES = 8
#: Bundles each loader worker builds ahead (DataLoader's prefetch_factor) unless told.
DEFAULT_PREFETCH = 2


class RankShare(StrEnum):
    """How a loader's batches are shared among DDP ranks."""

    #: every rank its own contiguous part of the scenes, in batches of its own (training,
    #: ``batch_scope=rank``)
    SHARD = "shard"
    #: every rank takes ``rank::world`` of every global batch (training, ``batch_scope=global``)
    SLICE = "slice"
    #: rank ``r`` takes the ``r``-th contiguous block of the batches, whole (validation)
    DEAL = "deal"


@dataclass(frozen=True)
class OnTheFlyMasks:
    """Deterministic masks drawn per batch for splits without a cache (e.g. val)."""

    history: float
    future: float
    lane: float
    seed: int


@dataclass
class _Chunk:
    """Decoded arrays of a contiguous scene range [start, stop)."""

    start: int
    agent_offset: npt.NDArray[np.int64]  # (S+1,) local
    lane_offset: npt.NDArray[np.int64]  # (S+1,) local
    arrays: dict[str, np.ndarray]
    masks: dict[str, np.ndarray] | None  # packed (R, V, W) per mask array


def _ragged_gather(
    offsets: npt.NDArray[np.int64], local: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64], int]:
    """Rows of the selected scenes and where they land in a padded batch.

    Args:
        offsets: (S+1,) CSR offsets of a chunk.
        local: (B,) scene positions within the chunk.

    Returns:
        rows (R,), batch index (R,), slot index (R,), and the max count.
    """
    counts = offsets[local + 1] - offsets[local]
    total = int(counts.sum())
    batch_idx = np.repeat(np.arange(len(local)), counts)
    starts = np.repeat(offsets[local], counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    slot = np.arange(total) - first
    return starts + slot, batch_idx, slot, int(counts.max(initial=0))


class SceneDataset(Dataset[SceneBatch]):
    """Scenes of one store, fetched in batches.

    Args:
        store_dir: a scene store directory.
        mask_dir: a masking cache of the same store, or None.
        on_the_fly: masks to draw when there is no cache (pre-training validation), or None.
        derive: the model's batch-only inputs of each batch (``SceneBatch.derived``,
            :mod:`decamp.model.inputs`), computed where the batch is built (a loader
            worker), or None. A picklable callable.
    """

    def __init__(
        self,
        store_dir: Path,
        mask_dir: Path | None = None,
        on_the_fly: OnTheFlyMasks | None = None,
        derive: Callable[[SceneBatch], dict[str, torch.Tensor]] | None = None,
    ) -> None:
        self.store_dir = Path(store_dir)
        self.mask_dir = None if mask_dir is None else Path(mask_dir)
        self.on_the_fly = on_the_fly
        self.derive = derive
        self.epoch = 0
        #: decoded chunks kept (a loader raises it to its largest window)
        self.cache_chunks = CHUNK_CACHE
        self._store: SceneStore | None = None
        self._masks: MaskStore | None = None
        self._cache: OrderedDict[int, _Chunk] = OrderedDict()
        meta = SceneStore(self.store_dir)
        self.num_scenes = meta.num_scenes
        self.chunk_scenes = meta.chunk_scenes
        self.lane_points = meta.lane_points
        if self.mask_dir is not None:
            views = MaskStore(self.mask_dir)
            if views.lane_points != self.lane_points:
                raise ValueError(
                    f"mask cache {self.mask_dir}: lane_points {views.lane_points} does not match "
                    f"the scene store's {self.lane_points}; re-run `decamp mask`"
                )

    # Stores are opened lazily so the dataset pickles cheaply into DataLoader workers.
    @property
    def store(self) -> SceneStore:
        if self._store is None:
            self._store = SceneStore(self.store_dir)
        return self._store

    @property
    def masks(self) -> MaskStore | None:
        if self._masks is None and self.mask_dir is not None:
            self._masks = MaskStore(self.mask_dir)
        return self._masks

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state.update(_store=None, _masks=None, _cache=OrderedDict())
        return state

    def set_epoch(self, epoch: int) -> None:
        """Select the cached mask view ``epoch mod V``."""
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_scenes

    def scene_sizes(self) -> npt.NDArray[np.int64]:
        """(S,) tokens per scene in pre-training: 2 · agents (history, future) + lanes."""
        store = self.store
        return 2 * np.diff(store.agent_offset) + np.diff(store.lane_offset)

    def __getitem__(self, index: int) -> SceneBatch:
        return self.__getitems__([index])

    def decode_chunk(self, chunk_id: int) -> _Chunk:
        """Read and decode one store chunk (and its masks): the loader's costly unit."""
        start = chunk_id * self.chunk_scenes
        stop = min(start + self.chunk_scenes, self.num_scenes)
        store = self.store
        arrays = store.read_scenes(start, stop)
        a0, a1 = int(store.agent_offset[start]), int(store.agent_offset[stop])
        l0, l1 = int(store.lane_offset[start]), int(store.lane_offset[stop])
        packed = None
        if self.masks is not None:
            packed = {
                MaskArray.HISTORY: self.masks.read(MaskArray.HISTORY, a0, a1),
                MaskArray.FUTURE: self.masks.read(MaskArray.FUTURE, a0, a1),
                MaskArray.LANE: self.masks.read(MaskArray.LANE, l0, l1),
            }
        return _Chunk(
            start=start,
            agent_offset=store.agent_offset[start : stop + 1] - a0,
            lane_offset=store.lane_offset[start : stop + 1] - l0,
            arrays=arrays,
            masks=packed,
        )

    def _chunk(self, chunk_id: int) -> _Chunk:
        if chunk_id in self._cache:
            self._cache.move_to_end(chunk_id)
            return self._cache[chunk_id]
        chunk = self.decode_chunk(chunk_id)
        self._cache[chunk_id] = chunk
        while len(self._cache) > self.cache_chunks:
            self._cache.popitem(last=False)
        return chunk

    def __getitems__(  # type: ignore[override]
        self, indices: Sequence[int] | npt.NDArray[np.int64]
    ) -> SceneBatch:
        """Build one padded batch of the scenes ``indices`` (in that order; they may span
        chunks): every array is allocated once at the batch's own N and L and filled chunk
        by chunk."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size == 0:
            raise ValueError("empty batch")
        if idx.min() < 0 or idx.max() >= self.num_scenes:
            raise IndexError(f"scene index out of range [0, {self.num_scenes}) in {self.store_dir}")
        store = self.store
        B = len(idx)
        N = max(int((store.agent_offset[idx + 1] - store.agent_offset[idx]).max()), 1)
        L = max(int((store.lane_offset[idx + 1] - store.lane_offset[idx]).max()), 1)
        P, T = self.lane_points, HISTORY_STEPS + FUTURE_STEPS
        masked = self.masks is not None or self.on_the_fly is not None
        out = _empty_batch(B, N, L, T, P, masked)
        out["scene_index"] = idx.copy()
        out["origin"] = store.origin[idx]
        out["theta"] = store.theta[idx]
        chunk_ids = idx // self.chunk_scenes
        for c in np.unique(chunk_ids).tolist():
            pos = np.flatnonzero(chunk_ids == c)  # batch positions, ascending
            self._fill(out, self._chunk(c), idx[pos], pos)
        batch = _to_batch(out)
        if self.derive is not None:
            batch = replace(batch, derived=self.derive(batch))
        return batch

    def _fill(
        self,
        out: dict[str, np.ndarray],
        chunk: _Chunk,
        scenes: npt.NDArray[np.int64],
        pos: npt.NDArray[np.int64],
    ) -> None:
        """Write the rows of ``scenes`` (global indices, all in ``chunk``) into the padded
        batch ``out`` at batch positions ``pos``."""
        local = scenes - chunk.start
        a = chunk.arrays
        arow, ab, aslot, _ = _ragged_gather(chunk.agent_offset, local)
        lrow, lb, lslot, _ = _ragged_gather(chunk.lane_offset, local)
        at, lt = (pos[ab], aslot), (pos[lb], lslot)
        out["agent_position"][at] = a["position"][arow]
        out["agent_heading"][at] = a["heading"][arow]
        out["agent_velocity"][at] = a["velocity"][arow]
        out["agent_valid"][at] = a["valid"][arow]
        out["agent_type"][at] = a["type"][arow]
        out["agent_category"][at] = a["category"][arow]
        out["agent_present"][at] = True
        out["lane_points"][lt] = a["lane_points"][lrow]
        out["lane_type"][lt] = a["lane_type"][lrow]
        out["lane_width"][lt] = a["lane_width"][lrow]
        out["lane_intersection"][lt] = a["lane_intersection"][lrow]
        out["lane_present"][lt] = True
        if chunk.masks is not None and self.masks is not None:
            view = self.epoch % self.masks.views
            pm = chunk.masks
            out["history_mask"][at] = unpack(pm[MaskArray.HISTORY][arow, view], HISTORY_STEPS)
            out["future_mask"][at] = unpack(pm[MaskArray.FUTURE][arow, view], FUTURE_STEPS)
            out["lane_mask"][lt] = unpack(pm[MaskArray.LANE][lrow, view], self.lane_points)
        elif self.on_the_fly is not None:
            otf = self.on_the_fly
            # Seeded by the batch's scenes in this chunk, so a scene's val mask does not
            # depend on the order of the batches.
            rng = np.random.default_rng([otf.seed, *scenes.tolist()])
            valid = a["valid"][arow]
            hist_valid = maskable(MaskArray.HISTORY, valid[:, :HISTORY_STEPS])
            out["history_mask"][at] = draw_masks(hist_valid, otf.history, 1, rng)[:, 0]
            out["future_mask"][at] = draw_masks(valid[:, HISTORY_STEPS:], otf.future, 1, rng)[:, 0]
            lane_valid = np.ones((len(lrow), self.lane_points), bool)
            out["lane_mask"][lt] = draw_masks(lane_valid, otf.lane, 1, rng)[:, 0]


def _empty_batch(B: int, N: int, L: int, T: int, P: int, masked: bool) -> dict[str, np.ndarray]:
    """The zero (padding) arrays of a batch of B scenes, N agents, L lanes, T steps, P points
    per lane; with the three masks when ``masked``."""
    f32, i64 = np.float32, np.int64
    out = {
        "agent_position": np.zeros((B, N, T, 2), f32),
        "agent_heading": np.zeros((B, N, T), f32),
        "agent_velocity": np.zeros((B, N, T, 2), f32),
        "agent_valid": np.zeros((B, N, T), bool),
        "agent_type": np.zeros((B, N), i64),
        "agent_category": np.zeros((B, N), i64),
        "agent_present": np.zeros((B, N), bool),
        "lane_points": np.zeros((B, L, P, 2), f32),
        "lane_type": np.zeros((B, L), i64),
        "lane_width": np.zeros((B, L), f32),
        "lane_intersection": np.zeros((B, L), bool),
        "lane_present": np.zeros((B, L), bool),
    }
    if masked:
        out["history_mask"] = np.zeros((B, N, HISTORY_STEPS), bool)
        out["future_mask"] = np.zeros((B, N, FUTURE_STEPS), bool)
        out["lane_mask"] = np.zeros((B, L, P), bool)
    return out


def _flat_rows(valid: npt.NDArray[np.bool_]) -> torch.Tensor:
    """(B, S, T) bool → (R,) int64 flat indices ``b * S + s`` of the tokens with a valid step."""
    return torch.from_numpy(np.flatnonzero(valid.any(axis=-1)).astype(np.int64))


def token_rows(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The packing indices of every view of a padded batch (see :class:`TokenRows`).

    Mirrors the model's views exactly: history steps ``< HISTORY_STEPS`` and future steps of
    present agents, every point of a present lane, split by the masks when there are masks.
    """
    present = arrays["agent_present"][:, :, None]
    valid = arrays["agent_valid"] & present
    valid_h, valid_f = valid[:, :, :HISTORY_STEPS], valid[:, :, HISTORY_STEPS:]
    lanes = arrays["lane_present"][:, :, None]
    rows = {
        TokenRows.HISTORY: _flat_rows(valid_h),
        TokenRows.LANE: _flat_rows(lanes),
    }
    if "history_mask" in arrays:
        hm, fm, lm = arrays["history_mask"], arrays["future_mask"], arrays["lane_mask"]
        rows.update(
            {
                TokenRows.VISIBLE_HISTORY: _flat_rows(valid_h & ~hm),
                TokenRows.VISIBLE_FUTURE: _flat_rows(valid_f & ~fm),
                TokenRows.VISIBLE_LANE: _flat_rows(lanes & ~lm),
                TokenRows.MASKED_HISTORY: _flat_rows(valid_h & hm),
                TokenRows.MASKED_FUTURE: _flat_rows(valid_f & fm),
                TokenRows.MASKED_LANE: _flat_rows(lanes & lm),
            }
        )
    return {str(k): v for k, v in rows.items()}


def _to_batch(arrays: dict[str, np.ndarray]) -> SceneBatch:
    tensors: dict[str, Any] = {
        k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()
    }
    return SceneBatch(**tensors, rows=token_rows(arrays))


# --------------------------------------------------------------------------- batch plan


def _windows_of(
    chunk_of: npt.NDArray[np.int64], batch_size: int, window_chunks: int, min_batches: int
) -> list[npt.NDArray[np.int64]]:
    """Fixed groups of consecutive chunks, as positions into the chosen scenes.

    Args:
        chunk_of: (S',) the store chunk of every chosen scene, ascending.
        batch_size: scenes per global batch.
        window_chunks: chunks a window holds at least.
        min_batches: batches of chosen scenes a window holds at least.

    Returns:
        One (n_w,) int64 array per window of positions into ``chunk_of``; a last window too
        small (fewer chunks or batches than asked) joins the one before it.
    """
    chunks, starts, counts = np.unique(chunk_of, return_index=True, return_counts=True)
    min_scenes = min_batches * batch_size
    bounds: list[tuple[int, int]] = []  # (first chunk position, one past the last)
    first, scenes = 0, 0
    for i, count in enumerate(counts.tolist()):
        scenes += count
        if i + 1 - first >= window_chunks and scenes >= min_scenes:
            bounds.append((first, i + 1))
            first, scenes = i + 1, 0
    if first < len(chunks):
        if bounds and (scenes < min_scenes or len(chunks) - first < window_chunks):
            bounds[-1] = (bounds[-1][0], len(chunks))
        else:
            bounds.append((first, len(chunks)))
    ends = np.append(starts, len(chunk_of))
    return [np.arange(ends[a], ends[b], dtype=np.int64) for a, b in bounds]


@dataclass(frozen=True)
class BatchPlan:
    """Which scenes make each global batch of an epoch, grouped by window.

    Args:
        scenes: (S',) the scene indices to draw from (e.g. a label-fraction subset), sorted.
        chunk_scenes: scenes per store chunk.
        batch_size: scenes per **global** batch (every rank and worker together).
        shuffle: False keeps store order (evaluation); windows are then plain groups.
        seed: with the epoch, the order's seed.
        drop_last: leave out each window's last incomplete batch (training).
        sizes: (S',) tokens per scene of ``scenes`` to bucket by when shuffling, or None.
        window_chunks: chunks a window holds at least.
        min_window_batches: batches of chosen scenes a window holds at least.
        stream: more words of the order's seed (a rank's own plan: ``(world, rank)``);
            empty for the plan of one process.
    """

    scenes: npt.NDArray[np.int64]
    chunk_scenes: int
    batch_size: int
    shuffle: bool
    seed: int = 0
    drop_last: bool = False
    sizes: npt.NDArray[np.int64] | None = None
    window_chunks: int = WINDOW_CHUNKS
    min_window_batches: int = WINDOW_MIN_BATCHES
    stream: tuple[int, ...] = ()
    #: (window positions into ``scenes``), fixed for the run
    groups: list[npt.NDArray[np.int64]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        scenes = np.asarray(self.scenes, dtype=np.int64)
        if scenes.ndim != 1 or (len(scenes) > 1 and np.any(np.diff(scenes) <= 0)):
            raise ValueError("BatchPlan: scenes must be a sorted 1-D array of distinct indices")
        if self.batch_size < 1:
            raise ValueError(f"BatchPlan: batch_size must be >= 1, got {self.batch_size}")
        if self.sizes is not None and len(self.sizes) != len(scenes):
            raise ValueError(f"sizes: expected {len(scenes)} values, got {len(self.sizes)}")
        object.__setattr__(self, "scenes", scenes)
        groups = _windows_of(
            scenes // self.chunk_scenes,
            self.batch_size,
            self.window_chunks,
            self.min_window_batches,
        )
        object.__setattr__(self, "groups", groups)

    def _cut(self, n: int) -> int:
        full, rest = divmod(n, self.batch_size)
        return full + (1 if rest and not self.drop_last else 0)

    @property
    def num_batches(self) -> int:
        """Global batches per epoch (the same every epoch)."""
        return sum(self._cut(len(g)) for g in self.groups)

    @property
    def max_window_chunks(self) -> int:
        """Store chunks of the largest window (what a worker keeps decoded)."""
        chunk_of = self.scenes // self.chunk_scenes
        return max((len(np.unique(chunk_of[g])) for g in self.groups), default=1)

    def windows(self, epoch: int) -> list[list[npt.NDArray[np.int64]]]:
        """The global batches of ``epoch``, window by window, in this epoch's window order.

        Returns:
            One list per window of (b,) int64 scene-index arrays (b = ``batch_size`` but for
            a window's last batch without ``drop_last``).
        """
        rng = np.random.default_rng([self.seed, epoch, *self.stream]) if self.shuffle else None
        order = range(len(self.groups)) if rng is None else rng.permutation(len(self.groups))
        out = []
        for w in order:
            pos = self.groups[int(w)]
            if rng is not None:
                key = rng.random(len(pos))
                keys = (key,) if self.sizes is None else (key, self.sizes[pos])
                pos = pos[np.lexsort(keys)]
            B = self.batch_size
            batches = [self.scenes[pos[i : i + B]] for i in range(0, len(pos), B)]
            if self.drop_last and batches and len(batches[-1]) < B:
                batches.pop()
            if rng is not None and self.sizes is not None and batches:
                batches = [batches[i] for i in rng.permutation(len(batches))]
            out.append(batches)
        return out


@dataclass(frozen=True)
class RankPlan:
    """One rank's batches of every epoch, window by window (built by :func:`rank_plan`).

    Attributes:
        plan: the windows this rank draws from: its own part's plan (``SHARD``), or the
            plan of the global batches (``SLICE``, ``DEAL``).
        share: :class:`RankShare`.
        rank, world: this rank and the world size.
        steps: batches this rank yields per epoch (the same on every rank in training).
    """

    plan: BatchPlan
    share: RankShare
    rank: int
    world: int
    steps: int

    def windows(self, epoch: int) -> list[list[npt.NDArray[np.int64]]]:
        """This rank's batches of ``epoch``, one list per window of :attr:`plan` (a window
        with none of this rank's batches is an empty list; windows past :attr:`steps` are
        left out, so they are never decoded)."""
        windows = self.plan.windows(epoch)
        if self.share == RankShare.SLICE:
            return [[b[self.rank :: self.world] for b in w] for w in windows]
        if self.share == RankShare.DEAL:
            lo, hi = split_bounds(self.plan.num_batches, self.world, self.rank)
            out, first = [], 0
            for w in windows:
                out.append([b for i, b in enumerate(w, start=first) if lo <= i < hi])
                first += len(w)
            return out
        out, left = [], self.steps
        for w in windows:
            if left <= 0:
                break
            out.append(w[:left])
            left -= len(out[-1])
        return out


def rank_plan(
    scenes: npt.NDArray[np.int64],
    share: RankShare,
    rank: int,
    world: int,
    make_plan: Callable[[npt.NDArray[np.int64], tuple[int, ...]], BatchPlan],
) -> RankPlan:
    """Rank ``rank``'s :class:`RankPlan` over the chosen ``scenes``.

    Args:
        scenes: (S',) sorted scene indices of the whole run.
        share: :class:`RankShare`.
        rank, world: this rank and the world size.
        make_plan: ``(scenes, stream) -> BatchPlan`` with the run's batch size, seed and
            windows (``stream`` extends the seed: a part's own order).

    Raises:
        ValueError: a rank outside the world; a part or a global batch too small to give
            every rank a batch.
    """
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} outside a world of {world}")
    if share != RankShare.SHARD:
        plan = make_plan(scenes, ())
        if share == RankShare.DEAL:
            lo, hi = split_bounds(plan.num_batches, world, rank)
            return RankPlan(plan, share, rank, world, hi - lo)
        if world > 1 and (plan.batch_size < world or not plan.drop_last):
            raise ValueError(
                f"batch_size={plan.batch_size} (the global batch) shared by {world} ranks "
                "needs drop_last and at least one scene per rank"
            )
        return RankPlan(plan, share, rank, world, plan.num_batches)
    if world == 1:
        plan = make_plan(scenes, ())
        return RankPlan(plan, share, rank, world, plan.num_batches)
    parts = [scenes[slice(*split_bounds(len(scenes), world, r))] for r in range(world)]
    plans = [make_plan(part, (world, r)) for r, part in enumerate(parts)]
    steps = min(p.num_batches for p in plans)
    if steps < 1:
        raise ValueError(
            f"{len(scenes)} scenes over {world} ranks: a rank's part of "
            f"{min(len(p) for p in parts)} makes no batch of {plans[rank].batch_size}"
        )
    return RankPlan(plans[rank], share, rank, world, steps)


class _WindowStream(IterableDataset["PackedBatches"]):
    """The worker side of :class:`EpochLoader`: whole windows as bundles of batches.

    Worker ``k`` of ``W`` builds windows ``k, k + W, ...`` of the epoch held in a shared
    value (set by the main process before each epoch; the workers persist).
    """

    def __init__(self, dataset: SceneDataset, ranked: RankPlan) -> None:
        self.dataset = dataset
        self.ranked = ranked
        self.epoch = multiprocessing.get_context("fork").Value("q", 0)

    def bundles(self, epoch: int, worker: int, workers: int) -> Iterator[list[SceneBatch]]:
        """This worker's windows of ``epoch``, each as the list of this rank's batches."""
        self.dataset.set_epoch(epoch)
        for w, mine in enumerate(self.ranked.windows(epoch)):
            if w % workers == worker:
                yield [self.dataset.__getitems__(b) for b in mine if len(b)]

    def __iter__(self) -> Iterator[PackedBatches]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        for bundle in self.bundles(int(self.epoch.value), worker, workers):
            yield pack_batches(bundle)


#: Byte alignment of every array in a packed buffer (the widest dtype, and cache lines).
PACK_ALIGN = 64
#: A packed array: (SceneBatch field, key in ``rows`` / ``derived`` or None, byte offset,
#: dtype, shape).
_Entry = tuple[str, "str | None", int, torch.dtype, tuple[int, ...]]


@dataclass
class PackedBatches:
    """Batches in one contiguous byte buffer: how a loader worker hands over a window.

    torch shares every tensor a worker returns as a shared-memory segment of its own
    (~0.6 ms each here, ~26 tensors a batch); one buffer per window makes that one segment,
    and pinning it (``pin_memory``) one pinned copy. :meth:`unpack` gives the batches back
    as views into the buffer.

    Attributes:
        buffer: (nbytes,) uint8.
        layout: per batch, one :data:`_Entry` per tensor.
    """

    buffer: torch.Tensor
    layout: list[list[_Entry]]

    def pin_memory(self) -> PackedBatches:
        """The same batches in pinned memory (called by the DataLoader's pin thread)."""
        return PackedBatches(self.buffer.pin_memory(), self.layout)

    def unpack(self) -> list[SceneBatch]:
        """The batches, as views into :attr:`buffer`."""
        out = []
        for entries in self.layout:
            values: dict[str, torch.Tensor] = {}
            mappings: dict[str, dict[str, torch.Tensor]] = {}
            for name, key, offset, dtype, shape in entries:
                size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                view = self.buffer[offset : offset + size].view(dtype).view(shape)
                if key is None:
                    values[name] = view
                else:
                    mappings.setdefault(name, {})[key] = view
            out.append(SceneBatch(**values, **mappings))  # type: ignore[arg-type]
        return out


def pack_batches(batches: Sequence[SceneBatch]) -> PackedBatches:
    """Copy ``batches`` into one :class:`PackedBatches` buffer."""
    tensors: list[tuple[str, str | None, torch.Tensor]] = []
    layout: list[list[_Entry]] = []
    offset = 0
    for batch in batches:
        entries: list[_Entry] = []
        named: list[tuple[str, str | None, object]] = [
            (f.name, None, getattr(batch, f.name)) for f in fields(batch)
        ]
        for mapping in MAPPING_FIELDS:
            named += [(mapping, k, v) for k, v in (getattr(batch, mapping) or {}).items()]
        for name, key, value in named:
            if not isinstance(value, torch.Tensor):
                continue
            value = value.contiguous()
            entries.append((name, key, offset, value.dtype, tuple(value.shape)))
            tensors.append((name, key, value))
            offset += -(-value.numel() * value.element_size() // PACK_ALIGN) * PACK_ALIGN
        layout.append(entries)
    buffer = torch.empty(offset, dtype=torch.uint8)
    if get_worker_info() is not None:
        # in a loader worker: fill shared memory directly, so that handing the buffer to the
        # training process does not copy it once more
        buffer.share_memory_()
    for (_, _, value), entry in zip(tensors, [e for b in layout for e in b], strict=True):
        start = entry[2]
        size = value.numel() * value.element_size()
        buffer[start : start + size].view(value.dtype).view(value.shape).copy_(value)
    return PackedBatches(buffer, layout)


def _identity(x: PackedBatches) -> PackedBatches:
    return x


class EpochLoader:
    """This rank's batches, epoch by epoch, from one :class:`RankPlan` (built once per run).

    Args:
        dataset: the scenes.
        ranked: this rank's batches (:func:`rank_plan`).
        num_workers: loader processes (0: build batches in this process).
        pin_memory: hand over pinned batches (for ``non_blocking`` copies to a GPU).
        prefetch: bundles (windows) each worker builds ahead.
    """

    def __init__(
        self,
        dataset: SceneDataset,
        ranked: RankPlan,
        *,
        num_workers: int = 0,
        pin_memory: bool = False,
        prefetch: int = DEFAULT_PREFETCH,
    ) -> None:
        dataset.cache_chunks = max(dataset.cache_chunks, ranked.plan.max_window_chunks)
        self.ranked = ranked
        self.plan = ranked.plan
        self.pin_memory = pin_memory
        self._stream = _WindowStream(dataset, ranked)
        self._loader: DataLoader[PackedBatches] | None = None
        if num_workers > 0:
            self._loader = DataLoader(
                self._stream,
                batch_size=None,
                collate_fn=_identity,  # type: ignore[arg-type]
                num_workers=num_workers,
                pin_memory=pin_memory,
                prefetch_factor=prefetch,
                persistent_workers=True,
                multiprocessing_context="fork",
            )
        self.batches_per_epoch = ranked.steps

    def __len__(self) -> int:
        return self.batches_per_epoch

    def epoch(self, epoch: int) -> Iterator[SceneBatch]:
        """This rank's batches of ``epoch``, in the plan's order."""
        if self._loader is None:
            for bundle in self._stream.bundles(epoch, 0, 1):
                for batch in bundle:
                    yield batch.pin_memory() if self.pin_memory else batch
            return
        self._stream.epoch.value = epoch
        for packed in self._loader:
            yield from packed.unpack()

    def __iter__(self) -> Iterator[SceneBatch]:
        return self.epoch(0)


def make_loader(
    dataset: SceneDataset,
    scenes: npt.NDArray[np.int64] | None,
    batch_size: int,
    *,
    shuffle: bool,
    seed: int = 0,
    rank: int = 0,
    world: int = 1,
    share: RankShare = RankShare.DEAL,
    num_workers: int = 0,
    pin_memory: bool = False,
    prefetch: int = DEFAULT_PREFETCH,
    drop_last: bool = False,
    bucket: bool = False,
    window_chunks: int = WINDOW_CHUNKS,
    min_window_batches: int = WINDOW_MIN_BATCHES,
) -> EpochLoader:
    """An :class:`EpochLoader` over ``scenes`` (all when None) of ``dataset``.

    ``batch_size`` is a rank's batch with ``SHARD`` and the global batch otherwise; with
    ``bucket`` (and ``shuffle``) batches are bucketed by scene size; ``window_chunks`` and
    ``min_window_batches`` size the windows (see :class:`BatchPlan`).
    """
    chosen = np.arange(len(dataset)) if scenes is None else np.asarray(scenes, dtype=np.int64)
    all_sizes = dataset.scene_sizes() if bucket else None

    def make_plan(part: npt.NDArray[np.int64], stream: tuple[int, ...]) -> BatchPlan:
        return BatchPlan(
            part,
            dataset.chunk_scenes,
            batch_size,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
            sizes=None if all_sizes is None else all_sizes[part],
            window_chunks=window_chunks,
            min_window_batches=min_window_batches,
            stream=stream,
        )

    return EpochLoader(
        dataset,
        rank_plan(chosen, RankShare(share), rank, world, make_plan),
        num_workers=num_workers,
        pin_memory=pin_memory,
        prefetch=prefetch,
    )
