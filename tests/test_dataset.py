"""The one loader: padded batches and their key-padding masks, masks per epoch, sampler."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from decamp.constants import FUTURE_STEPS, HISTORY_STEPS, TOTAL_STEPS
from decamp.data.dataset import ChunkBatchSampler, OnTheFlyMasks, SceneDataset, make_loader
from decamp.data.masking import MaskArray, MaskStore, unpack
from decamp.data.store import SceneStore


def test_batch_shapes_and_padding_masks(synthetic_stores: dict[str, Path]) -> None:
    store = SceneStore(synthetic_stores["train"])
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"])
    idx = [3, 0, 17, 9]  # spans chunks (chunk_scenes=8), out of order
    batch = ds.__getitems__(idx)
    counts = np.diff(store.agent_offset)[idx]
    lanes = np.diff(store.lane_offset)[idx]
    B, N, T, _ = batch.agent_position.shape
    L, P = batch.lane_points.shape[1:3]
    assert (4, counts.max(), TOTAL_STEPS) == (B, N, T)
    assert (lanes.max(), store.lane_points) == (L, P)
    np.testing.assert_array_equal(batch.agent_present.sum(1).numpy(), counts)
    np.testing.assert_array_equal(batch.lane_present.sum(1).numpy(), lanes)
    np.testing.assert_array_equal(batch.scene_index.numpy(), idx)
    # padding rows are all zero / invalid / unmasked
    pad = ~batch.agent_present
    assert not batch.agent_valid[pad].any()
    assert not batch.history_mask[pad].any() and not batch.future_mask[pad].any()
    assert torch.all(batch.agent_position[pad] == 0)
    assert not batch.lane_mask[~batch.lane_present].any()
    assert batch.history_mask.shape == (B, N, HISTORY_STEPS)
    assert batch.future_mask.shape == (B, N, FUTURE_STEPS)


def test_rows_equal_the_store(synthetic_stores: dict[str, Path]) -> None:
    store = SceneStore(synthetic_stores["train"])
    ds = SceneDataset(synthetic_stores["train"])
    batch = ds.__getitems__([5, 12])
    for b, s in enumerate([5, 12]):
        rows = store.read_scenes(s, s + 1)
        n = len(rows["position"])
        np.testing.assert_array_equal(batch.agent_position[b, :n].numpy(), rows["position"])
        np.testing.assert_array_equal(batch.agent_valid[b, :n].numpy(), rows["valid"])
        np.testing.assert_array_equal(
            batch.lane_points[b, : len(rows["lane_points"])], rows["lane_points"]
        )
        np.testing.assert_array_equal(batch.origin[b].numpy(), store.origin[s])


@pytest.mark.parametrize("epoch", [0, 1, 2, 3], ids=lambda e: f"epoch{e}")
def test_epoch_selects_cached_view(synthetic_stores: dict[str, Path], epoch: int) -> None:
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"])
    ds.set_epoch(epoch)
    masks = MaskStore(synthetic_stores["masks"])
    store = SceneStore(synthetic_stores["train"])
    batch = ds.__getitems__([2])
    a0, a1 = store.agent_offset[2], store.agent_offset[3]
    expected = unpack(masks.read(MaskArray.HISTORY, a0, a1)[:, epoch % masks.views], HISTORY_STEPS)
    np.testing.assert_array_equal(batch.history_mask[0, : a1 - a0].numpy(), expected)


def test_on_the_fly_masks_deterministic_and_valid(synthetic_stores: dict[str, Path]) -> None:
    otf = OnTheFlyMasks(0.3, 0.7, 0.5, seed=11)
    a = SceneDataset(synthetic_stores["val"], on_the_fly=otf).__getitems__([0, 1, 2])
    b = SceneDataset(synthetic_stores["val"], on_the_fly=otf).__getitems__([0, 1, 2])
    torch.testing.assert_close(a.history_mask, b.history_mask)
    assert not (a.history_mask & ~a.agent_valid[:, :, :HISTORY_STEPS]).any()
    assert not (a.future_mask & ~a.agent_valid[:, :, HISTORY_STEPS:]).any()


def _all(sampler: ChunkBatchSampler) -> list[int]:
    return [i for b in sampler for i in b]


def test_sampler_is_a_permutation_and_deterministic() -> None:
    scenes = np.arange(100)
    s = ChunkBatchSampler(scenes, 16, 8, shuffle=True, seed=3, epoch=1)
    assert sorted(_all(s)) == list(range(100))
    assert _all(s) == _all(ChunkBatchSampler(scenes, 16, 8, shuffle=True, seed=3, epoch=1))
    assert _all(s) != _all(ChunkBatchSampler(scenes, 16, 8, shuffle=True, seed=3, epoch=2))
    assert _all(ChunkBatchSampler(scenes, 16, 8, shuffle=False)) == list(range(100))


def test_sampler_is_chunk_aware() -> None:
    """Each batch draws from one window of 2 chunks (batches divide a window evenly here)."""
    s = ChunkBatchSampler(np.arange(256), 32, 16, shuffle=True, seed=0, window_chunks=2)
    for batch in s:
        assert len(np.unique(np.asarray(batch) // 32)) <= 2


def test_sampler_buckets_by_size() -> None:
    """With sizes, every batch holds scenes of near-equal size (the padding a batch pays is
    its own largest scene), the order is still a seeded permutation within chunk windows,
    and the batch order within a window is shuffled (not small-to-large)."""
    rng = np.random.default_rng(0)
    scenes = np.arange(256)
    sizes = rng.integers(20, 200, size=256)

    def sampler(epoch: int, with_sizes: bool) -> ChunkBatchSampler:
        return ChunkBatchSampler(
            scenes,
            64,
            16,
            shuffle=True,
            seed=5,
            epoch=epoch,
            drop_last=True,
            sizes=sizes if with_sizes else None,
        )

    bucketed, plain = sampler(1, True), sampler(1, False)
    assert sorted(_all(bucketed)) == list(range(256))
    assert _all(bucketed) == _all(sampler(1, True))
    assert _all(bucketed) != _all(sampler(2, True))
    assert len(bucketed) == len(plain)

    def padded(s: ChunkBatchSampler) -> int:
        return sum(len(b) * int(sizes[b].max()) for b in s)

    assert padded(bucketed) < 0.75 * padded(plain)
    for batch in bucketed:
        assert len(np.unique(np.asarray(batch) // 64)) <= 2
    largest = [int(sizes[b].max()) for b in bucketed]
    assert largest != sorted(largest)
    with pytest.raises(ValueError, match="sizes"):
        ChunkBatchSampler(scenes, 64, 16, shuffle=True, sizes=sizes[:10])


@pytest.mark.parametrize("world", [2, 3], ids=lambda w: f"world{w}")
def test_sampler_splits_across_ranks(world: int) -> None:
    scenes = np.arange(50)
    parts = [
        ChunkBatchSampler(scenes, 16, 4, shuffle=True, seed=1, rank=r, world=world, drop_last=True)
        for r in range(world)
    ]
    lengths = {len(p) for p in parts}
    assert len(lengths) == 1, "every rank must take the same number of steps"
    seen = [i for p in parts for i in _all(p)]
    assert len(seen) == len(set(seen)), "ranks must not share scenes"


def test_loader_with_workers_matches_in_process(synthetic_stores: dict[str, Path]) -> None:
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"])
    pickle.dumps(ds)  # workers receive a pickled dataset
    one = list(make_loader(ds, None, 5, shuffle=True, seed=0, epoch=1))
    two = list(make_loader(ds, None, 5, shuffle=True, seed=0, epoch=1, num_workers=2))
    assert len(one) == len(two)
    for a, b in zip(one, two, strict=True):
        torch.testing.assert_close(a.agent_position, b.agent_position)
        torch.testing.assert_close(a.history_mask, b.history_mask)
