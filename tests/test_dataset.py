"""The one loader: padded batches and their key-padding masks, masks per epoch, sampler."""

from __future__ import annotations

import pickle
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from decamp.constants import FUTURE_STEPS, HISTORY_STEPS, TOTAL_STEPS
from decamp.data.batch import SceneBatch, TokenRows
from decamp.data.dataset import (
    BatchPlan,
    OnTheFlyMasks,
    RankShare,
    SceneDataset,
    make_loader,
    rank_plan,
)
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


def _flat(windows: list[list[np.ndarray]]) -> list[int]:
    return [int(i) for w in windows for b in w for i in b]


def _plan(**kw: object) -> BatchPlan:
    args: dict[str, object] = {
        "scenes": np.arange(100),
        "chunk_scenes": 16,
        "batch_size": 8,
        "shuffle": True,
        "seed": 3,
        "min_window_batches": 1,
    }
    args.update(kw)
    return BatchPlan(**args)  # type: ignore[arg-type]


def test_plan_is_a_permutation_and_deterministic() -> None:
    plan = _plan()
    assert sorted(_flat(plan.windows(1))) == list(range(100))
    assert _flat(plan.windows(1)) == _flat(_plan().windows(1))
    assert _flat(plan.windows(1)) != _flat(plan.windows(2))
    assert _flat(_plan(shuffle=False).windows(0)) == list(range(100))


def test_windows_are_fixed_groups_of_consecutive_chunks() -> None:
    """7 chunks of 16 scenes (the last of 4) in windows of at least 2 chunks: (0, 1), (2, 3),
    (4, 5, 6) (the last window, too small alone, joins the one before). Every batch draws
    from one window, every epoch."""
    plan = _plan(batch_size=4)
    assert [sorted(set((plan.scenes[g] // 16).tolist())) for g in plan.groups] == [
        [0, 1],
        [2, 3],
        [4, 5, 6],
    ]
    for epoch in range(3):
        for window in plan.windows(epoch):
            chunks = {int(c) for b in window for c in np.asarray(b) // 16}
            assert chunks in ({0, 1}, {2, 3}, {4, 5, 6})


def test_a_sparse_subset_gets_windows_of_enough_batches() -> None:
    """150 labelled scenes spread over 30 chunks: a window takes chunks until it holds 8
    batches of 4, so its leftovers (< one batch) are a small share of it."""
    scenes = np.sort(np.random.default_rng(0).choice(30 * 16, 150, replace=False))
    plan = _plan(scenes=scenes, batch_size=4, min_window_batches=8, drop_last=True)
    assert all(len(g) >= 8 * 4 for g in plan.groups)
    assert sum(len(g) for g in plan.groups) == 150
    batches = [b for w in plan.windows(0) for b in w]
    assert len(batches) == plan.num_batches == sum(len(g) // 4 for g in plan.groups)


@pytest.mark.parametrize("drop_last", [True, False], ids=["drop-last", "keep-last"])
def test_batch_count_is_the_same_every_epoch(drop_last: bool) -> None:
    scenes = np.sort(np.random.default_rng(1).choice(200, 77, replace=False))
    plan = _plan(scenes=scenes, batch_size=5, drop_last=drop_last)
    counts = {sum(len(w) for w in plan.windows(e)) for e in range(5)}
    assert counts == {plan.num_batches}
    if drop_last:
        assert all(len(b) == 5 for w in plan.windows(0) for b in w)


def test_plan_buckets_by_size() -> None:
    """With sizes, every batch holds scenes of near-equal size (the padding a batch pays is
    its own largest scene), the order is still a seeded permutation within windows, and the
    batch order within a window is shuffled (not small-to-large)."""
    rng = np.random.default_rng(0)
    scenes = np.arange(256)
    sizes = rng.integers(20, 200, size=256)

    def plan(with_sizes: bool) -> BatchPlan:
        return _plan(
            scenes=scenes,
            chunk_scenes=64,
            batch_size=16,
            seed=5,
            drop_last=True,
            sizes=sizes if with_sizes else None,
        )

    bucketed, plain = plan(True), plan(False)
    assert sorted(_flat(bucketed.windows(1))) == list(range(256))
    assert _flat(bucketed.windows(1)) == _flat(plan(True).windows(1))
    assert _flat(bucketed.windows(1)) != _flat(bucketed.windows(2))
    assert bucketed.num_batches == plain.num_batches

    def padded(p: BatchPlan) -> int:
        return sum(len(b) * int(sizes[b].max()) for w in p.windows(1) for b in w)

    assert padded(bucketed) < 0.75 * padded(plain)
    largest = [int(sizes[b].max()) for w in bucketed.windows(1) for b in w]
    assert largest != sorted(largest)
    with pytest.raises(ValueError, match="sizes"):
        _plan(scenes=scenes, sizes=sizes[:10])


def _ranks(share: RankShare, world: int, **kw: object) -> list:  # list[RankPlan]
    """Every rank's :class:`RankPlan` of :func:`_plan`'s scenes (100 scenes, chunks of 16)."""
    scenes = np.asarray(kw.pop("scenes", np.arange(100)))

    def make_plan(part: np.ndarray, stream: tuple[int, ...]) -> BatchPlan:
        return _plan(scenes=part, stream=stream, **kw)

    return [rank_plan(scenes, share, r, world, make_plan) for r in range(world)]


@pytest.mark.parametrize("world", [2, 3, 4], ids=lambda w: f"world{w}")
def test_global_scope_ranks_share_every_global_batch(world: int) -> None:
    """SLICE (``batch_scope=global``): every rank takes a share of every global batch of 10;
    the shares are disjoint, differ by at most one scene (10 over 3 ranks: 4, 3, 3), their
    union is the batch one process takes, and every rank takes the same number of steps."""
    one = _ranks(RankShare.SLICE, 1, batch_size=10, drop_last=True)[0]
    ranks = _ranks(RankShare.SLICE, world, batch_size=10, drop_last=True)
    assert {r.steps for r in ranks} == {one.steps}
    whole = [b for w in one.windows(2) for b in w]
    parts = [[b for w in r.windows(2) for b in w] for r in ranks]
    for i, batch in enumerate(whole):
        shares = [p[i] for p in parts]
        assert max(map(len, shares)) - min(map(len, shares)) <= 1
        assert sorted(np.concatenate(shares).tolist()) == sorted(batch.tolist())
    with pytest.raises(ValueError, match="at least one scene per rank"):
        _ranks(RankShare.SLICE, 11, batch_size=10, drop_last=True)


@pytest.mark.parametrize("world", [2, 3], ids=lambda w: f"world{w}")
def test_rank_scope_ranks_draw_from_parts_of_their_own(world: int) -> None:
    """SHARD (``batch_scope=rank``): rank r's batches of 8 come from its own contiguous part
    of the 100 scenes (parts of 50, 50 or 34, 33, 33); every rank takes the same number of
    steps, full batches only; a world of one is the plan of every scene, bit for bit."""
    ranks = _ranks(RankShare.SHARD, world, drop_last=True)
    steps = {r.steps for r in ranks}
    assert len(steps) == 1
    seen: list[int] = []
    for r in ranks:
        lo, hi = int(r.plan.scenes[0]), int(r.plan.scenes[-1]) + 1
        assert hi - lo == len(r.plan.scenes) in (100 // world, 100 // world + 1)
        for epoch in (0, 1):
            batches = [b for w in r.windows(epoch) for b in w]
            assert len(batches) == r.steps and all(len(b) == 8 for b in batches)
            assert all(lo <= i < hi for b in batches for i in b.tolist())
        seen += [i for w in r.windows(0) for b in w for i in b.tolist()]
    assert len(seen) == len(set(seen))  # no scene twice in an epoch
    one = _ranks(RankShare.SHARD, 1, drop_last=True)[0]
    plain = _plan(drop_last=True)
    for epoch in (0, 1):
        assert _flat(one.windows(epoch)) == _flat(plain.windows(epoch))


def test_evaluation_ranks_are_dealt_contiguous_blocks_of_whole_batches() -> None:
    """DEAL: 13 val batches over 3 ranks are blocks of 5, 4 and 4 consecutive batches."""
    ranks = _ranks(RankShare.DEAL, 3, shuffle=False)
    every = [b.tolist() for w in ranks[0].plan.windows(0) for b in w]
    dealt = [[b.tolist() for w in r.windows(0) for b in w] for r in ranks]
    assert [len(d) for d in dealt] == [r.steps for r in ranks] == [5, 4, 4]
    assert dealt[0] + dealt[1] + dealt[2] == every


#: Windows of one chunk each: the fixture's 3 chunks make 3 windows for the workers.
ONE_CHUNK = {"window_chunks": 1, "min_window_batches": 1}


def _same_batch(x: SceneBatch, y: SceneBatch) -> None:
    """Every field equal: tensors (dtype, shape, values; ``rows`` included) and Nones."""
    for f in fields(SceneBatch):
        a, b = getattr(x, f.name), getattr(y, f.name)
        if isinstance(a, torch.Tensor):
            assert isinstance(b, torch.Tensor), f.name
            assert (a.dtype, a.shape) == (b.dtype, b.shape), f.name
            assert torch.equal(a, b), f.name
        elif a is None:
            assert b is None, f.name
        else:
            assert a.keys() == b.keys(), f.name
            for key in a:
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def _same(a: list[SceneBatch], b: list[SceneBatch]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        _same_batch(x, y)


@pytest.mark.parametrize("masks", [True, False], ids=["masks", "no_masks"])
def test_a_batch_pickles_as_one_buffer(synthetic_stores: dict[str, Path], masks: bool) -> None:
    """A batch crosses to another process as one storage (its tensors views of it) and
    comes back equal, field by field."""
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"] if masks else None)
    batch = ds.__getitems__([3, 0, 17, 9])
    assert (batch.history_mask is None) == (not masks)
    copy = pickle.loads(pickle.dumps(batch))
    _same_batch(batch, copy)
    tensors = [v for v in vars(copy).values() if isinstance(v, torch.Tensor)]
    tensors += list(copy.rows.values()) if copy.rows else []
    assert len(tensors) > 10
    assert len({t.untyped_storage().data_ptr() for t in tensors}) == 1
    no_rows = pickle.loads(pickle.dumps(replace(batch, rows=None)))
    assert no_rows.rows is None
    rebuild, args = batch._map(lambda t: t.to("meta")).__reduce__()  # not on the CPU:
    assert all(not isinstance(a, torch.Tensor) for a in args)  # no buffer, field by field
    assert rebuild(*args).agent_position.device.type == "meta"


@pytest.mark.parametrize("workers", [1, 2, 3], ids=lambda w: f"workers{w}")
def test_workers_give_the_same_batches_in_the_same_order(
    synthetic_stores: dict[str, Path], workers: int
) -> None:
    """The loader's batches do not depend on the worker count, over several epochs of
    persistent workers (the epoch reaches them: the mask view changes)."""
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"])
    pickle.dumps(ds)  # workers receive a pickled dataset
    common = {"shuffle": True, "seed": 0, "drop_last": True, "bucket": True, **ONE_CHUNK}
    one = make_loader(ds, None, 3, **common)  # type: ignore[arg-type]
    many = make_loader(ds, None, 3, num_workers=workers, **common)  # type: ignore[arg-type]
    assert len(one.plan.groups) >= 2  # windows go to different workers
    for epoch in (0, 1, 2):
        _same(list(one.epoch(epoch)), list(many.epoch(epoch)))
    assert not torch.equal(
        next(iter(one.epoch(0))).history_mask, next(iter(one.epoch(1))).history_mask
    )


class CountingDataset(SceneDataset):
    """Appends every chunk it decodes to a file (workers are other processes)."""

    def __init__(self, *args: object, log: Path, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.log = log

    def decode_chunk(self, chunk_id: int):  # type: ignore[no-untyped-def]
        with self.log.open("a") as fh:
            fh.write(f"{chunk_id}\n")
        return super().decode_chunk(chunk_id)


@pytest.mark.parametrize("workers", [0, 2], ids=lambda w: f"workers{w}")
def test_each_chunk_is_decoded_at_most_once_per_epoch(
    synthetic_stores: dict[str, Path], tmp_path: Path, workers: int
) -> None:
    log = tmp_path / "decodes.txt"
    ds = CountingDataset(synthetic_stores["train"], synthetic_stores["masks"], log=log)
    loader = make_loader(
        ds,
        None,
        2,
        shuffle=True,
        seed=1,
        drop_last=True,
        bucket=True,
        num_workers=workers,
        **ONE_CHUNK,  # type: ignore[arg-type]
    )
    store = SceneStore(synthetic_stores["train"])
    chunks = -(-store.num_scenes // store.chunk_scenes)
    for epoch in (0, 1):
        log.write_text("")
        scenes = sum(b.batch_size for b in loader.epoch(epoch))
        assert scenes == store.num_scenes  # 24 scenes, 12 batches of 2: none left out
        decoded = sorted(int(x) for x in log.read_text().split())
        # a chunk still in a worker's cache from the last epoch is not decoded again
        assert len(decoded) == len(set(decoded)), f"epoch {epoch}: decoded {decoded}"
        if epoch == 0:
            assert decoded == list(range(chunks))


def test_packing_rows_match_the_views(synthetic_stores: dict[str, Path]) -> None:
    """The loader's packing indices are exactly the tokens with a valid step of each view."""
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"])
    batch = ds.__getitems__([3, 0, 17, 9])  # spans chunks
    assert batch.rows is not None
    present = batch.agent_present.unsqueeze(-1)
    valid_h = batch.agent_valid[:, :, :HISTORY_STEPS] & present
    valid_f = batch.agent_valid[:, :, HISTORY_STEPS:] & present
    lanes = batch.lane_present.unsqueeze(-1)
    assert batch.history_mask is not None and batch.future_mask is not None
    assert batch.lane_mask is not None
    views = {
        TokenRows.HISTORY: valid_h,
        TokenRows.LANE: lanes,
        TokenRows.VISIBLE_HISTORY: valid_h & ~batch.history_mask,
        TokenRows.MASKED_HISTORY: valid_h & batch.history_mask,
        TokenRows.VISIBLE_FUTURE: valid_f & ~batch.future_mask,
        TokenRows.MASKED_FUTURE: valid_f & batch.future_mask,
        TokenRows.VISIBLE_LANE: lanes & ~batch.lane_mask,
        TokenRows.MASKED_LANE: lanes & batch.lane_mask,
    }
    for key, valid in views.items():
        expected = valid.any(-1).flatten().nonzero().squeeze(1)
        torch.testing.assert_close(batch.rows[key], expected, msg=str(key))


@pytest.mark.parametrize(
    ("world", "first_scene", "touched"),
    [
        pytest.param(2, 0, [[0, 1], [1, 2]], id="2-ranks"),
        pytest.param(3, 1, [[0, 1], [1, 2], [2]], id="3-ranks-subset"),
    ],
)
def test_a_rank_decodes_only_the_chunks_of_its_own_scenes(
    synthetic_stores: dict[str, Path], tmp_path: Path, world: int, first_scene: int,
    touched: list[list[int]],
) -> None:  # fmt: skip
    """24 train scenes in 3 chunks of 8. With ``batch_scope=rank`` (SHARD) rank r decodes,
    once per epoch, at most the chunks its part touches: 2 ranks take scenes 0-11 and 12-23
    (chunks 0, 1 and 1, 2), 3 ranks the 23 scenes 1-23 as 1-8, 9-16, 17-23 (chunks 0, 1;
    1, 2; 2): at most its share plus one chunk (each once: a later epoch finds some still in
    the cache). With ``batch_scope=global`` (SLICE) every
    rank decodes every chunk, the price of the same global batches at any world size.
    A rank decodes only chunks holding a scene it trains on."""
    scenes = np.arange(first_scene, 24)
    common = {"shuffle": True, "seed": 1, "drop_last": True, "bucket": True, **ONE_CHUNK}
    # the same global batch of 2 x world scenes: 2 per rank (SHARD), or shared out (SLICE)
    cases = ((RankShare.SHARD, 2, touched), (RankShare.SLICE, 2 * world, [[0, 1, 2]] * world))
    for share, batch_size, expected in cases:
        for rank in range(world):
            log = tmp_path / f"{share}-{rank}.txt"
            ds = CountingDataset(synthetic_stores["train"], synthetic_stores["masks"], log=log)
            loader = make_loader(
                ds,
                scenes,
                batch_size,
                rank=rank,
                world=world,
                share=share,
                **common,  # type: ignore[arg-type]
            )
            for epoch in (0, 1):
                log.write_text("")
                batches = list(loader.epoch(epoch))
                assert len(batches) == loader.batches_per_epoch
                decoded = sorted(int(x) for x in log.read_text().split())
                # each at most once: epoch 1 finds some still in the dataset's cache
                assert len(decoded) == len(set(decoded)), (share, rank, epoch)
                assert set(decoded) <= set(expected[rank]), (share, rank, epoch)
                if epoch == 0:  # the chunks of the scenes it trains on
                    chunks = {int(i) // 8 for b in batches for i in b.scene_index.tolist()}
                    assert decoded == sorted(chunks), (share, rank)
