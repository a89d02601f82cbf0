"""The one data loader of pre-training, fine-tuning and evaluation.

- :class:`SceneDataset` reads a scene store (and optionally a masking cache) a whole chunk of
  scenes at a time and builds a padded :class:`~decamp.data.batch.SceneBatch` for a list of
  scene indices in one vectorised gather (``__getitems__``: the DataLoader hands it whole
  batches, so the collate is the identity).
- :class:`ChunkBatchSampler` shuffles chunk-aware: a seeded permutation of chunks, scenes
  shuffled within windows of ``window_chunks`` chunks, cut into batches, dealt round-robin
  to DDP ranks (every rank gets the same number of batches). A pure function of
  (seed, epoch), so a resumed run sees the same order. Given the scenes' sizes it buckets:
  within a window scenes are ordered by size (ties broken at random) before the cut, and
  the batches are then shuffled within their window, so a batch pads to about its own
  scenes' size instead of the window's largest (a third fewer tokens on the synthetic
  default).
- Masks: the training split reads view ``epoch mod V`` of the cache; any other split draws
  deterministic masks on the fly (:func:`decamp.data.masking.draw_masks` with a fixed seed),
  never from training's cache.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from decamp.constants import FUTURE_STEPS, HISTORY_STEPS
from decamp.data.batch import SceneBatch
from decamp.data.masking import MaskArray, MaskStore, draw_masks, maskable, unpack
from decamp.data.store import SceneStore

#: Chunks kept decoded per dataset (per worker).
CHUNK_CACHE = 4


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


def _pad(values: np.ndarray, b: np.ndarray, s: np.ndarray, B: int, N: int) -> np.ndarray:
    out = np.zeros((B, N, *values.shape[1:]), dtype=values.dtype)
    out[b, s] = values
    return out


class SceneDataset(Dataset[SceneBatch]):
    """Scenes of one store, fetched in batches.

    Args:
        store_dir: a scene store directory.
        mask_dir: a masking cache of the same store, or None.
        on_the_fly: masks to draw when there is no cache (pre-training validation), or None.
    """

    def __init__(
        self,
        store_dir: Path,
        mask_dir: Path | None = None,
        on_the_fly: OnTheFlyMasks | None = None,
    ) -> None:
        self.store_dir = Path(store_dir)
        self.mask_dir = None if mask_dir is None else Path(mask_dir)
        self.on_the_fly = on_the_fly
        self.epoch = 0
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
        """Select the cached mask view ``epoch mod V`` (call before building a loader)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_scenes

    def scene_sizes(self) -> npt.NDArray[np.int64]:
        """(S,) tokens per scene in pre-training: 2 · agents (history, future) + lanes."""
        store = self.store
        return 2 * np.diff(store.agent_offset) + np.diff(store.lane_offset)

    def __getitem__(self, index: int) -> SceneBatch:
        return self.__getitems__([index])

    def _chunk(self, chunk_id: int) -> _Chunk:
        if chunk_id in self._cache:
            self._cache.move_to_end(chunk_id)
            return self._cache[chunk_id]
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
        chunk = _Chunk(
            start=start,
            agent_offset=store.agent_offset[start : stop + 1] - a0,
            lane_offset=store.lane_offset[start : stop + 1] - l0,
            arrays=arrays,
            masks=packed,
        )
        self._cache[chunk_id] = chunk
        while len(self._cache) > CHUNK_CACHE:
            self._cache.popitem(last=False)
        return chunk

    def __getitems__(self, indices: Sequence[int]) -> SceneBatch:  # type: ignore[override]
        """Build one padded batch; indices may span chunks (grouped per chunk)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size == 0:
            raise ValueError("empty batch")
        if idx.min() < 0 or idx.max() >= self.num_scenes:
            raise IndexError(f"scene index out of range [0, {self.num_scenes}) in {self.store_dir}")
        chunk_ids = idx // self.chunk_scenes
        chunks = np.unique(chunk_ids)
        if len(chunks) == 1:  # the usual case with the chunk-aware sampler: no reordering
            return _to_batch(self._gather(self._chunk(int(chunks[0])), idx))
        order = np.argsort(chunk_ids, kind="stable")  # grouped by chunk, batch order kept within
        bounds = np.append(np.searchsorted(chunk_ids[order], chunks), len(idx))
        parts = [
            self._gather(self._chunk(int(c)), idx[order[bounds[i] : bounds[i + 1]]])
            for i, c in enumerate(chunks)
        ]
        inverse = np.argsort(order, kind="stable")
        return _to_batch({k: v[inverse] for k, v in _merge(parts).items()})

    def _gather(self, chunk: _Chunk, scenes: npt.NDArray[np.int64]) -> dict[str, np.ndarray]:
        """Padded numpy arrays of ``scenes`` (global indices) from one chunk."""
        local = scenes - chunk.start
        B = len(local)
        a = chunk.arrays
        arow, ab, aslot, N = _ragged_gather(chunk.agent_offset, local)
        lrow, lb, lslot, L = _ragged_gather(chunk.lane_offset, local)
        N, L = max(N, 1), max(L, 1)
        out: dict[str, np.ndarray] = {
            "agent_position": _pad(a["position"][arow], ab, aslot, B, N),
            "agent_heading": _pad(a["heading"][arow], ab, aslot, B, N),
            "agent_velocity": _pad(a["velocity"][arow], ab, aslot, B, N),
            "agent_valid": _pad(a["valid"][arow], ab, aslot, B, N),
            "agent_type": _pad(a["type"][arow].astype(np.int64), ab, aslot, B, N),
            "agent_category": _pad(a["category"][arow].astype(np.int64), ab, aslot, B, N),
            "agent_present": _pad(np.ones(len(arow), bool), ab, aslot, B, N),
            "lane_points": _pad(a["lane_points"][lrow], lb, lslot, B, L),
            "lane_type": _pad(a["lane_type"][lrow].astype(np.int64), lb, lslot, B, L),
            "lane_width": _pad(a["lane_width"][lrow], lb, lslot, B, L),
            "lane_intersection": _pad(a["lane_intersection"][lrow], lb, lslot, B, L),
            "lane_present": _pad(np.ones(len(lrow), bool), lb, lslot, B, L),
            "scene_index": scenes.copy(),
            "origin": self.store.origin[scenes],
            "theta": self.store.theta[scenes],
        }
        if chunk.masks is not None and self.masks is not None:
            view = self.epoch % self.masks.views
            pm = chunk.masks
            hist = unpack(pm[MaskArray.HISTORY][arow, view], HISTORY_STEPS)
            fut = unpack(pm[MaskArray.FUTURE][arow, view], FUTURE_STEPS)
            lane = unpack(pm[MaskArray.LANE][lrow, view], self.lane_points)
            out["history_mask"] = _pad(hist, ab, aslot, B, N)
            out["future_mask"] = _pad(fut, ab, aslot, B, N)
            out["lane_mask"] = _pad(lane, lb, lslot, B, L)
        elif self.on_the_fly is not None:
            otf = self.on_the_fly
            # Seeded by the scenes in the batch, so a scene's val mask does not depend on order.
            rng = np.random.default_rng([otf.seed, *scenes.tolist()])
            valid = a["valid"][arow]
            hist_valid = maskable(MaskArray.HISTORY, valid[:, :HISTORY_STEPS])
            hist = draw_masks(hist_valid, otf.history, 1, rng)[:, 0]
            fut = draw_masks(valid[:, HISTORY_STEPS:], otf.future, 1, rng)[:, 0]
            lane_valid = np.ones((len(lrow), self.lane_points), bool)
            lane = draw_masks(lane_valid, otf.lane, 1, rng)[:, 0]
            out["history_mask"] = _pad(hist, ab, aslot, B, N)
            out["future_mask"] = _pad(fut, ab, aslot, B, N)
            out["lane_mask"] = _pad(lane, lb, lslot, B, L)
        return out


#: Batch arrays with no token axis (everything else is (B, N or L, ...)).
_PER_SCENE_KEYS = frozenset({"scene_index", "origin", "theta"})


def _merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate per-chunk padded parts along the batch axis, padding N / L to the max."""
    merged: dict[str, np.ndarray] = {}
    for key in parts[0]:
        vals = [p[key] for p in parts]
        if key not in _PER_SCENE_KEYS:  # (B, N or L, ...): pad the token axis
            width = max(v.shape[1] for v in vals)
            vals = [
                np.pad(v, [(0, 0), (0, width - v.shape[1])] + [(0, 0)] * (v.ndim - 2)) for v in vals
            ]
        merged[key] = np.concatenate(vals, axis=0)
    return merged


def _to_batch(arrays: dict[str, np.ndarray]) -> SceneBatch:
    return SceneBatch(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()})


def identity_collate(batch: SceneBatch) -> SceneBatch:
    """The dataset already returns whole batches."""
    return batch


class ChunkBatchSampler(Sampler[list[int]]):
    """Chunk-aware shuffled batches of scene indices, split across DDP ranks.

    Args:
        scenes: (S',) the scene indices to draw from (e.g. a label-fraction subset), sorted.
        chunk_scenes: scenes per store chunk.
        batch_size: scenes per batch on this rank.
        shuffle: False keeps store order (evaluation).
        seed, epoch: the order is a pure function of both.
        rank, world: this rank's share: batches ``rank, rank + world, ...``.
        window_chunks: chunks whose scenes are shuffled together.
        drop_last: drop a last incomplete batch (training).
        sizes: (S',) tokens per scene of ``scenes`` (e.g. ``2 * agents + lanes``) to bucket
            by when shuffling, or None for plain shuffling.
    """

    def __init__(
        self,
        scenes: npt.NDArray[np.int64],
        chunk_scenes: int,
        batch_size: int,
        *,
        shuffle: bool,
        seed: int = 0,
        epoch: int = 0,
        rank: int = 0,
        world: int = 1,
        window_chunks: int = 2,
        drop_last: bool = False,
        sizes: npt.NDArray[np.int64] | None = None,
    ) -> None:
        self.scenes = np.asarray(scenes, dtype=np.int64)
        if sizes is not None and len(sizes) != len(self.scenes):
            raise ValueError(f"sizes: expected {len(self.scenes)} values, got {len(sizes)}")
        self.sizes = None if sizes is None else np.asarray(sizes, dtype=np.int64)
        self.chunk_scenes = chunk_scenes
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed, self.epoch = seed, epoch
        self.rank, self.world = rank, world
        self.window_chunks = window_chunks
        self.drop_last = drop_last

    def _batches(self) -> list[npt.NDArray[np.int64]]:
        scenes = self.scenes
        if self.shuffle:
            rng = np.random.default_rng([self.seed, self.epoch])
            chunk_of = scenes // self.chunk_scenes
            chunks = np.unique(chunk_of)
            perm = rng.permutation(len(chunks))
            # rank of each scene's chunk in the permutation, then a random key within windows
            chunk_rank = np.empty(len(chunks), dtype=np.int64)
            chunk_rank[perm] = np.arange(len(chunks))
            window = chunk_rank[np.searchsorted(chunks, chunk_of)] // self.window_chunks
            key = rng.random(len(scenes))
            keys = (key, window) if self.sizes is None else (key, self.sizes, window)
            order = np.lexsort(keys)
            scenes, window = scenes[order], window[order]
        per = self.batch_size
        starts = range(0, len(scenes), per)
        batches = [scenes[i : i + per] for i in starts]
        if self.drop_last and batches and len(batches[-1]) < per:
            batches.pop()
        if self.shuffle and self.sizes is not None and batches:
            # size-sorted within a window: shuffle the batches within their window
            batch_window = window[np.arange(len(batches)) * per]
            perm = rng.permutation(len(batches))
            perm = perm[np.argsort(batch_window[perm], kind="stable")]
            batches = [batches[i] for i in perm]
        usable = len(batches) - len(batches) % self.world if self.world > 1 else len(batches)
        return batches[self.rank : usable : self.world]

    def __iter__(self) -> Iterator[list[int]]:
        for b in self._batches():
            yield b.tolist()

    def __len__(self) -> int:
        return len(self._batches())


def make_loader(
    dataset: SceneDataset,
    scenes: npt.NDArray[np.int64] | None,
    batch_size: int,
    *,
    shuffle: bool,
    seed: int = 0,
    epoch: int = 0,
    rank: int = 0,
    world: int = 1,
    num_workers: int = 0,
    drop_last: bool = False,
    bucket: bool = False,
) -> DataLoader[SceneBatch]:
    """A DataLoader over ``scenes`` (all when None) yielding :class:`SceneBatch`; with
    ``bucket`` (and ``shuffle``) batches are bucketed by scene size (see the sampler)."""
    dataset.set_epoch(epoch)
    chosen = np.arange(len(dataset)) if scenes is None else np.asarray(scenes, dtype=np.int64)
    sizes = dataset.scene_sizes()[chosen] if bucket else None
    sampler = ChunkBatchSampler(
        chosen,
        dataset.chunk_scenes,
        batch_size,
        shuffle=shuffle,
        seed=seed,
        epoch=epoch,
        rank=rank,
        world=world,
        drop_last=drop_last,
        sizes=sizes,
    )
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=identity_collate,  # type: ignore[arg-type]
        num_workers=num_workers,
        persistent_workers=False,
    )
