"""Temporal masks: the count rule by hand, only valid steps, determinism, packing."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from decamp.data import masking
from decamp.data.masking import MaskSpan, draw_blocked, draw_masks, masked_counts, pack, unpack
from decamp.params import MaskParams


@pytest.mark.parametrize(
    ("n_valid", "ratio", "expected"),
    [
        (0, 0.3, 0),  # nothing to mask
        (1, 0.3, 0),  # a single observation stays visible
        (2, 0.3, 1),  # at least one masked, one visible
        (2, 0.9, 1),
        (3, 0.9, 2),  # round(2.7)=3 capped at n-1
        (10, 0.3, 3),
        (50, 0.3, 15),  # paper history ratio, full history
        (60, 0.7, 42),  # paper future ratio, full future
        (20, 0.5, 10),  # paper lane ratio, 20 points
        (5, 0.5, 3),  # round half up: 2.5 -> 3
    ],
    ids=lambda v: str(v),
)
def test_masked_counts_by_hand(n_valid: int, ratio: float, expected: int) -> None:
    assert masked_counts(np.array([n_valid]), ratio)[0] == expected


def _random_valid(rng: np.random.Generator, rows: int, steps: int) -> np.ndarray:
    valid = rng.random((rows, steps)) < 0.8
    valid[0] = True  # a full token
    valid[1] = False  # an empty token
    valid[2] = False
    valid[2, 7] = True  # a single step
    return valid


SPANS = pytest.mark.parametrize("span", [MaskSpan.RANDOM, MaskSpan.BLOCK])


@SPANS
@pytest.mark.parametrize("ratio", [0.3, 0.5, 0.7], ids=["r0.3", "r0.5", "r0.7"])
def test_masks_only_valid_steps_and_exact_counts(ratio: float, span: str) -> None:
    rng = np.random.default_rng(0)
    valid = _random_valid(rng, 200, 50)
    mask = draw_masks(valid, ratio, views=3, rng=np.random.default_rng(1), span=span)
    assert mask.shape == (200, 3, 50)
    assert not (mask & ~valid[:, None, :]).any(), "padding / invalid steps must never be masked"
    expected = masked_counts(valid.sum(1), ratio)
    np.testing.assert_array_equal(mask.sum(-1), np.repeat(expected[:, None], 3, 1))
    assert not mask[1].any() and not mask[2].any()


@SPANS
def test_masks_deterministic_and_views_differ(span: str) -> None:
    valid = np.ones((64, 60), bool)
    a = draw_masks(valid, 0.7, 4, np.random.default_rng(5), span)
    b = draw_masks(valid, 0.7, 4, np.random.default_rng(5), span)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[:, 0], a[:, 1])


def test_blocked_draw_independent_of_split(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(masking, "MASK_BLOCK_ROWS", 16)
    valid = _random_valid(np.random.default_rng(2), 48, 50)
    whole = draw_blocked(valid, 0.3, 2, seed=9, array="history")
    parts = np.concatenate(
        [
            draw_blocked(valid[:16], 0.3, 2, seed=9, array="history", first_row=0),
            draw_blocked(valid[16:], 0.3, 2, seed=9, array="history", first_row=16),
        ]
    )
    np.testing.assert_array_equal(whole, parts)
    with pytest.raises(ValueError, match="multiple"):
        draw_blocked(valid, 0.3, 2, seed=9, array="history", first_row=3)


@SPANS
@pytest.mark.parametrize(("rows", "draw_rows"), [(50, 7), (48, 16), (3, 16), (17, 1)])
def test_drawing_a_block_in_pieces_is_one_draw_of_the_block(
    monkeypatch: pytest.MonkeyPatch, span: str, rows: int, draw_rows: int
) -> None:
    """The stage draws DRAW_ROWS rows at a time from each block's generator (memory flat in
    the split's size); numpy's generators go on with one stream, so the masks are those of
    one draw per block, bit for bit (an odd piece leaves half a 64-bit word behind: (17, 1)
    with 3 views of 9 steps draws 27 float32s per piece)."""
    monkeypatch.setattr(masking, "MASK_BLOCK_ROWS", 16)
    valid = _random_valid(np.random.default_rng(4), rows, 9)
    want = np.concatenate(
        [
            draw_masks(valid[lo : lo + 16], 0.4, 3, masking.block_rng(5, "lane", lo // 16), span)
            for lo in range(0, rows, 16)
        ]
    )
    monkeypatch.setattr(masking, "DRAW_ROWS", draw_rows)
    np.testing.assert_array_equal(draw_blocked(valid, 0.4, 3, 5, "lane", span=span), want)


def test_the_cache_is_one_draw_per_block_whatever_the_pieces(
    synthetic_stores: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """build_mask_cache over several blocks, drawn in pieces, equals the reference: every
    block drawn at once from its own generator (what the cache defines)."""
    from decamp.data.masking import MaskStore, maskable
    from decamp.data.store import SceneStore

    monkeypatch.setattr(masking, "MASK_BLOCK_ROWS", 64)
    monkeypatch.setattr(masking, "DRAW_ROWS", 24)
    out = tmp_path / "masks"
    masking.build_mask_cache(synthetic_stores["train"], out, MASK, rows_per_chunk=64)
    store, cache = SceneStore(synthetic_stores["train"]), MaskStore(out)
    for name, rows, ratio in [
        ("history", store.num_agents, MASK.history),
        ("lane", store.num_lanes, MASK.lane),
    ]:
        assert rows > 2 * 64  # several blocks
        valid = maskable(name, store.token_valid(name, 0, rows))
        want = np.concatenate(
            [
                draw_masks(
                    valid[lo : lo + 64],
                    ratio,
                    MASK.views,
                    masking.block_rng(MASK.seed, name, lo // 64),
                    MASK.span,
                )
                for lo in range(0, rows, 64)
            ]
        )
        np.testing.assert_array_equal(cache.read(name, 0, rows), pack(want))


@pytest.mark.parametrize("steps", [20, 50, 60], ids=["lane", "history", "future"])
def test_pack_round_trip(steps: int) -> None:
    mask = np.random.default_rng(3).random((10, 2, steps)) < 0.5
    packed = pack(mask)
    assert packed.shape == (10, 2, (steps + 7) // 8) and packed.dtype == np.uint8
    np.testing.assert_array_equal(unpack(packed, steps), mask)


def test_current_step_never_masked_in_history() -> None:
    from decamp.constants import CURRENT_STEP
    from decamp.data.masking import MaskArray, maskable

    valid = np.ones((8, 50), bool)
    mask = draw_masks(maskable(MaskArray.HISTORY, valid), 0.9, 3, np.random.default_rng(0))
    assert not mask[:, :, CURRENT_STEP].any()
    assert maskable(MaskArray.FUTURE, valid[:, :10]).all()


@pytest.mark.parametrize(
    ("valid_steps", "ratio"),
    [
        ("1111111111", 0.3),  # full token: 3 consecutive steps
        ("0000111111", 0.5),  # late start: 3 of the 6 valid ones
        ("1101111011", 0.4),  # gaps: consecutive among the valid steps, gaps skipped
    ],
    ids=["full", "late-start", "gaps"],
)
def test_block_span_is_one_run_of_consecutive_valid_steps(valid_steps: str, ratio: float) -> None:
    valid = np.array([[c == "1" for c in valid_steps]])
    mask = draw_masks(valid, ratio, 50, np.random.default_rng(4), MaskSpan.BLOCK)[0]  # (V, T)
    m = masked_counts(valid.sum(1), ratio)[0]
    rank = np.cumsum(valid[0]) - 1  # rank of each valid step among the valid ones
    starts = set()
    for view in mask:
        ranks = rank[view]
        assert len(ranks) == m and valid[0][view].all()
        np.testing.assert_array_equal(ranks, np.arange(ranks[0], ranks[0] + m))
        starts.add(int(ranks[0]))
    # every start offset 0 .. n - m is drawn over 50 views
    assert starts == set(range(int(valid.sum()) - m + 1))


def test_block_span_in_history_skips_the_current_step() -> None:
    from decamp.constants import CURRENT_STEP, HISTORY_STEPS
    from decamp.data.masking import MaskArray, maskable

    valid = maskable(MaskArray.HISTORY, np.ones((16, HISTORY_STEPS), bool))
    mask = draw_masks(valid, 0.3, 8, np.random.default_rng(0), MaskSpan.BLOCK)
    assert not mask[:, :, CURRENT_STEP].any()
    assert mask[:, :, CURRENT_STEP - 1].any(), "a block may end just before the anchor"


def test_unknown_span_is_refused() -> None:
    with pytest.raises(ValueError, match=r"mask\.span"):
        draw_masks(np.ones((2, 5), bool), 0.5, 1, np.random.default_rng(0), "tail")


@pytest.mark.parametrize("ratio", [0.3, 0.7], ids=["r0.3", "r0.7"])
def test_token_span_masks_whole_tokens_at_the_ratio(ratio: float) -> None:
    valid = _random_valid(np.random.default_rng(6), 4000, 60)
    mask = draw_masks(valid, ratio, 2, np.random.default_rng(7), MaskSpan.TOKEN)
    whole = (mask == valid[:, None, :]).all(-1) & valid.any(-1)[:, None]
    none = ~mask.any(-1)
    assert (whole | none).all(), "a token is masked whole or not at all"
    share = whole[valid.any(-1)].mean()
    assert abs(share - ratio) < 0.03, f"share of whole-masked tokens {share:.3f} vs {ratio}"


def test_token_span_in_history_keeps_the_current_step() -> None:
    from decamp.constants import CURRENT_STEP, HISTORY_STEPS
    from decamp.data.masking import MaskArray, maskable

    valid = maskable(MaskArray.HISTORY, np.ones((64, HISTORY_STEPS), bool))
    mask = draw_masks(valid, 0.5, 4, np.random.default_rng(0), MaskSpan.TOKEN)
    assert not mask[:, :, CURRENT_STEP].any()
    masked = mask.any(-1)
    np.testing.assert_array_equal(mask.sum(-1), np.where(masked, HISTORY_STEPS - 1, 0))


# ----------------------------------------------------------------------- the cache on disk
MASK = MaskParams(history=0.3, future=0.7, lane=0.5, views=2, seed=0, span="random")


def _cache_bytes(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*") if p.is_file()}


def test_a_failed_build_keeps_the_old_cache_and_leaves_no_temp_dir(
    synthetic_stores: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "masks"
    masking.build_mask_cache(synthetic_stores["train"], out, MASK)
    before = _cache_bytes(out)

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("killed while drawing")

    monkeypatch.setattr(masking, "draw_masks", boom)
    with pytest.raises(RuntimeError, match="killed"):
        masking.build_mask_cache(synthetic_stores["train"], out, dataclasses.replace(MASK, seed=1))
    assert _cache_bytes(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["masks"]  # no masks.tmp-* left


# The child dies at the moment the new cache is moved onto the target (after the old one was
# deleted on main, after it was renamed aside with decamp.atomic's portable swap).
_KILLED_AT_THE_SWAP = """
import os, sys
from pathlib import Path
try:
    from decamp import atomic
    atomic.USE_EXCHANGE = False  # the two-rename swap, the one with a moment to kill in
except ImportError:
    pass
from decamp.data.masking import build_mask_cache
from decamp.params import MaskParams
scenes, out = Path(sys.argv[1]), Path(sys.argv[2])
def dying(real):
    def move(a, b):
        if ".tmp-" in Path(a).name and Path(b) == out:
            os._exit(9)
        return real(a, b)
    return move
os.rename, os.replace = dying(os.rename), dying(os.replace)
build_mask_cache(scenes, out, MaskParams(0.3, 0.7, 0.5, 2, 1, "random"))
"""


def test_a_kill_at_the_swap_never_loses_both_caches(
    synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "masks"
    masking.build_mask_cache(synthetic_stores["train"], out, MASK)
    before = _cache_bytes(out)
    args = [sys.executable, "-c", _KILLED_AT_THE_SWAP, str(synthetic_stores["train"]), str(out)]
    assert subprocess.run(args, check=False).returncode == 9
    copies = [p for p in tmp_path.iterdir() if p == out or p.name.startswith("masks.old-")]
    assert [_cache_bytes(p) for p in copies] == [before], "the old cache must survive on disk"
    # the next run puts the old cache back, builds the new one and cleans up
    masking.build_mask_cache(synthetic_stores["train"], out, dataclasses.replace(MASK, seed=1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["masks"]
    assert masking.MaskStore(out).attrs["seed"] == 1
