"""The reported world probabilities (``eval.probabilities``): the Brier-optimal probabilities
by hand, their optimality against a grid and against perturbations, the invariants (a
distribution, the worlds' order kept, uniform and one-hot fixed), and their passage through
the metrics and an av2-validated submission."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from decamp.choices import Probabilities
from decamp.eval.metrics import multiworld_metrics, per_scene_metrics
from decamp.eval.probabilities import brier_optimal, reported
from decamp.eval.submission import write_submission
from tests.test_submission import build, make_scenes, metrics_of_file

pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword:DeprecationWarning")


def expected_penalty(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(S,) E_q[(1 − p_k*)²] = Σ_k q_k (1 − p_k)²."""
    return (q * np.square(1.0 - p)).sum(axis=-1)


@pytest.mark.parametrize(
    ("beliefs", "expected"),
    [
        # every world kept: c = 2 / (1/0.5 + 1/0.3 + 1/0.2) = 6/31, p = 1 − c / q
        ((0.5, 0.3, 0.2), (1 - 12 / 31, 1 - 20 / 31, 1 - 30 / 31)),
        # the third dropped (0.1 < c_3 = 2/15); two kept: c = 1 / (1/0.6 + 1/0.3) = 0.2
        ((0.6, 0.3, 0.1), (2 / 3, 1 / 3, 0.0)),
        ((0.25, 0.25, 0.25, 0.25), (0.25, 0.25, 0.25, 0.25)),  # uniform: unchanged
        ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)),  # certain: unchanged
        ((2.0, 1.0, 1.0), (0.6, 0.2, 0.2)),  # unnormalised: (0.5, 0.25, 0.25), c = 0.2
    ],
)
def test_by_hand(beliefs: tuple[float, ...], expected: tuple[float, ...]) -> None:
    np.testing.assert_allclose(brier_optimal(np.array([beliefs])), [expected], atol=1e-9)


def test_least_expected_penalty_on_a_grid_of_the_simplex() -> None:
    """K = 3: no point of a 0.002 grid of the simplex does better under the beliefs."""
    rng = np.random.default_rng(0)
    q = rng.dirichlet(np.ones(3), 20)  # (20, 3)
    a, b = np.meshgrid(np.arange(0, 1.0005, 0.002), np.arange(0, 1.0005, 0.002))
    inside = a + b <= 1.0
    grid = np.stack([a[inside], b[inside], 1.0 - a[inside] - b[inside]], -1)  # (G, 3)
    best_on_grid = expected_penalty(grid[None], q[:, None]).min(axis=1)  # (20,)
    found = expected_penalty(brier_optimal(q), q)
    assert np.all(found <= best_on_grid + 1e-12)
    assert np.all(found >= best_on_grid - 1e-3)  # the grid's resolution


def test_no_perturbation_does_better_and_the_beliefs_do_worse() -> None:
    rng = np.random.default_rng(1)
    q = rng.dirichlet(np.full(6, 0.7), 500)  # (500, 6)
    p = brier_optimal(q)
    best = expected_penalty(p, q)
    for _ in range(20):
        other = np.clip(p + rng.normal(0, 0.02, p.shape), 0.0, None)
        other /= other.sum(axis=1, keepdims=True)
        assert np.all(expected_penalty(other, q) >= best - 1e-12)
    assert np.all(expected_penalty(q, q) >= best - 1e-12)
    assert expected_penalty(q, q).mean() > best.mean()


def test_a_distribution_that_keeps_the_order_of_the_worlds() -> None:
    rng = np.random.default_rng(2)
    q = rng.dirichlet(np.full(6, 0.5), 1000)
    p = brier_optimal(q)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    assert (p >= 0).all() and (p <= 1).all()
    i, j = np.argsort(q, axis=1)[:, :-1], np.argsort(q, axis=1)[:, 1:]
    rows = np.arange(len(q))[:, None]
    assert np.all(p[rows, i] <= p[rows, j] + 1e-15)  # non-decreasing in the belief
    np.testing.assert_array_equal(p.argmax(axis=1), q.argmax(axis=1))
    perm = rng.permutation(6)  # equivariant: permuting the worlds permutes the answer
    np.testing.assert_allclose(brier_optimal(q[:, perm]), p[:, perm], atol=1e-12)


def test_an_underflowed_belief_is_never_kept() -> None:
    p = brier_optimal(np.array([[0.7, 0.3, 0.0, 0.0]]))
    assert p[0, 2] == 0.0 and p[0, 3] == 0.0 and np.isfinite(p).all()


@pytest.mark.parametrize("how", list(Probabilities))
def test_reported(how: Probabilities) -> None:
    q = np.array([[0.6, 0.3, 0.1]])
    want = brier_optimal(q) if how == Probabilities.BRIER else q
    np.testing.assert_array_equal(reported(q, how), want)


def test_the_metrics_read_the_beliefs_for_the_scores_and_the_reported_for_brier() -> None:
    """ScoreCE and the top world from the beliefs, the Brier terms from the reported."""
    sc = make_scenes(seed=4, S=30)
    rng = np.random.default_rng(4)
    S, _, N, F, _ = sc.pred.shape
    gt = sc.pred[:, 1] + rng.normal(0, 1.0, (S, N, F, 2))
    q = sc.prob / sc.prob.sum(axis=1, keepdims=True)
    p = brier_optimal(q)
    focal = np.zeros(S, dtype=int)
    both = per_scene_metrics(sc.pred, p, gt, sc.scored, focal, beliefs=q)
    plain = per_scene_metrics(sc.pred, q, gt, sc.scored, focal)
    sharp = per_scene_metrics(sc.pred, p, gt, sc.scored, focal)
    for key in ("score_nll", "top_world", "min_fde"):
        np.testing.assert_array_equal(both[key], plain[key])
    for key in ("brier_min_fde", "focal_brier_min_fde"):
        np.testing.assert_array_equal(both[key], sharp[key])
    rows = np.arange(S)
    k = both["best_world"]
    np.testing.assert_allclose(both["brier_min_fde"] - both["min_fde"], (1 - p[rows, k]) ** 2)


def test_brier_optimal_probabilities_survive_an_av2_submission(tmp_path: Path) -> None:
    """Zeros and ties among the dropped worlds: the tie-break keeps the worlds aligned, and
    the av2-read file scores as the ego-frame forecast (up to the tie-break's ~1e-8)."""
    sc = make_scenes(seed=5, S=8)
    sc.prob = brier_optimal(sc.prob**4)  # sharp beliefs: several worlds dropped per scene
    assert (sc.prob == 0).sum(axis=1).max() >= 2
    rng = np.random.default_rng(5)
    gt = sc.pred[:, 2] + rng.normal(0, 1.0, sc.pred[:, 0].shape)
    ego = multiworld_metrics(sc.pred, sc.prob, gt, sc.scored, np.zeros(len(sc.ids), dtype=int))
    city = metrics_of_file(write_submission(build(sc), tmp_path / "s.parquet", sc.expected), sc, gt)
    for key in ("AvgMinFDE", "avgBrierMinFDE", "minFDE", "brierMinFDE"):
        assert city[key] == pytest.approx(ego[key], abs=1e-6), key
