"""AV2 submission: ego → city → parquet → av2 → ego round trip, world alignment, errors."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

from decamp.constants import FUTURE_STEPS, HISTORY_STEPS
from decamp.eval.baselines import constant_velocity
from decamp.eval.metrics import multiworld_metrics
from decamp.eval.submission import (
    PROBABILITY_TIE_BREAK,
    SubmissionError,
    build_submission,
    scored_tracks_from_raw,
    write_submission,
)
from decamp.geometry import city_to_ego, ego_to_city

K = 6
#: av2 itself calls pandas' deprecated sort_values(inplace=True).
pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword:DeprecationWarning")


@dataclass
class Scenes:
    pred: np.ndarray  # (S, K, N, F, 2) float32, ego frame
    prob: np.ndarray  # (S, K)
    ids: list[str]
    tracks: list[list[str]]
    scored: np.ndarray  # (S, N)
    origin: np.ndarray  # (S, 2) f64
    theta: np.ndarray  # (S,) f64

    @property
    def expected(self) -> dict[str, set[str]]:
        return {
            s: {self.tracks[i][n] for n in np.flatnonzero(self.scored[i])}
            for i, s in enumerate(self.ids)
        }


def make_scenes(seed: int = 0, S: int = 5, N: int = 7) -> Scenes:
    """Padded scenes with 2..N real agents, realistic city origins (|o| ~ 1e3–1e4 m)."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(2, N + 1, S)
    counts[0] = N
    tracks = [[f"{rng.integers(1e5, 1e6)}-{n}" for n in range(c)] for c in counts]
    scored = (rng.random((S, N)) < 0.5) & (np.arange(N)[None] < counts[:, None])
    scored[:, 0] = True  # the focal row
    pred = rng.uniform(-150.0, 150.0, (S, K, N, FUTURE_STEPS, 2)).astype(np.float32)
    origin = rng.choice([-1.0, 1.0], (S, 2)) * rng.uniform(1e3, 1e4, (S, 2))
    theta = rng.uniform(-np.pi, np.pi, S)
    prob = rng.random((S, K)) + 0.05  # unnormalised scores
    return Scenes(
        pred, prob, [f"scen-{seed}-{i:02d}" for i in range(S)], tracks, scored, origin, theta
    )


def build(sc: Scenes) -> pl.DataFrame:
    return build_submission(sc.pred, sc.prob, sc.ids, sc.tracks, sc.scored, sc.origin, sc.theta)


def read_back_ego(
    path: Path, sc: Scenes
) -> tuple[dict[tuple[str, str], np.ndarray], dict[str, np.ndarray]]:
    """av2's loader, then each scene back to its ego frame."""
    loaded = ChallengeSubmission.from_parquet(path)
    ego, probs = {}, {}
    for i, sid in enumerate(sc.ids):
        p, trajectories = loaded.predictions[sid]
        probs[sid] = p
        for tid, city in trajectories.items():
            ego[(sid, tid)] = city_to_ego(city, sc.origin[i], sc.theta[i])
    return ego, probs


def test_round_trip_through_av2(tmp_path: Path) -> None:
    sc = make_scenes()
    path = write_submission(build(sc), tmp_path / "sub.parquet", sc.expected)
    schema = pq.read_schema(path)
    assert str(schema.field("predicted_trajectory_x").type) == "list<element: double>"
    ego, probs = read_back_ego(path, sc)
    order = np.argsort(-sc.prob, axis=1, kind="stable")  # av2 reads worlds most probable first
    want_prob = np.take_along_axis(sc.prob / sc.prob.sum(axis=1, keepdims=True), order, axis=1)
    magnitude = np.abs(ego_to_city(sc.pred, sc.origin, sc.theta)).max()
    assert magnitude > 1e3
    seen = 0
    for i, sid in enumerate(sc.ids):
        np.testing.assert_allclose(probs[sid], want_prob[i], atol=10 * K * PROBABILITY_TIE_BREAK)
        assert probs[sid].sum() == pytest.approx(1.0)
        assert np.all(np.diff(probs[sid]) < 0)
        for n in np.flatnonzero(sc.scored[i]):
            got = ego[(sid, sc.tracks[i][n])]
            want = sc.pred[i, order[i], n].astype(np.float64)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * magnitude)
            seen += 1
    assert seen == int(sc.scored.sum()) == len(ego)  # no padded or unscored rows written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub.parquet"]  # no temp left


def test_round_trip_tolerance_would_catch_float32_city_coordinates() -> None:
    """The 1e-9·|o| tolerance is sharp: storing city coordinates as float32 breaks it."""
    sc = make_scenes(seed=1)
    city = ego_to_city(sc.pred, sc.origin, sc.theta)
    magnitude = np.abs(city).max()
    back = np.stack(
        [
            city_to_ego(city[i].astype(np.float32), sc.origin[i], sc.theta[i])
            for i in range(len(sc.ids))
        ]
    )
    assert np.abs(back - sc.pred).max() > 1e-9 * magnitude


def test_tied_probabilities_keep_worlds_aligned(tmp_path: Path) -> None:
    """Uniform CV probabilities: av2's unstable sort must not mix worlds across tracks."""
    rng = np.random.default_rng(2)
    S, N = 40, 4
    history = (
        rng.uniform(-30, 30, (S, N, 1, 2))
        + rng.uniform(-2, 2, (S, N, 1, 2)) * np.arange(HISTORY_STEPS)[:, None]
    )
    pred, prob = constant_velocity(history, np.ones((S, N, HISTORY_STEPS), bool), K, 0.5)
    assert np.all(prob == prob[0, 0])  # exact ties
    sc = Scenes(
        pred,
        prob,
        [f"tie-{i}" for i in range(S)],
        [[f"a{n}" for n in range(N)]] * S,
        np.ones((S, N), bool),
        rng.uniform(1e3, 1e4, (S, 2)),
        rng.uniform(-3, 3, S),
    )
    path = write_submission(build(sc), tmp_path / "sub.parquet", sc.expected)
    ego, _ = read_back_ego(path, sc)
    for i, sid in enumerate(sc.ids):
        for n in range(N):  # stable order of equal probabilities: world k stays world k
            np.testing.assert_allclose(ego[(sid, f"a{n}")], pred[i, :, n], atol=1e-6)


def metrics_of_file(path: Path, sc: Scenes, gt_ego: np.ndarray) -> dict[str, float]:
    """The metrics of an av2-read submission file in the city frame, focal row 0."""
    focal = np.zeros(len(sc.ids), dtype=int)
    loaded = ChallengeSubmission.from_parquet(path)
    S, _, N, F, _ = sc.pred.shape
    city_pred = np.zeros((S, K, N, F, 2))
    city_prob = np.zeros((S, K))
    for i, sid in enumerate(sc.ids):
        city_prob[i], trajectories = loaded.predictions[sid]
        for n in np.flatnonzero(sc.scored[i]):
            city_pred[i, :, n] = trajectories[sc.tracks[i][n]]
    city_gt = ego_to_city(gt_ego, sc.origin, sc.theta)
    return multiworld_metrics(city_pred, city_prob, city_gt, sc.scored, focal)


def test_metrics_survive_the_round_trip(tmp_path: Path) -> None:
    """Scoring the av2-read city-frame file equals scoring the ego-frame predictions."""
    sc = make_scenes(seed=3)
    rng = np.random.default_rng(3)
    gt_ego = sc.pred[:, 0] + rng.normal(0, 2.0, sc.pred[:, 0].shape)  # (S, N, F, 2)
    focal = np.zeros(len(sc.ids), dtype=int)
    ego_metrics = multiworld_metrics(sc.pred, sc.prob, gt_ego, sc.scored, focal)
    path = write_submission(build(sc), tmp_path / "sub.parquet", sc.expected)
    city_metrics = metrics_of_file(path, sc, gt_ego)
    for key in ("AvgMinFDE", "AvgMinADE", "ActorMR", "avgBrierMinFDE", "minFDE", "MR"):
        assert city_metrics[key] == pytest.approx(ego_metrics[key], abs=1e-6), key


def _expect_error(
    tmp_path: Path,
    table: pl.DataFrame,
    expected: dict[str, set[str]],
    scenario: str,
    track: str | None,
    match: str,
) -> None:
    with pytest.raises(SubmissionError, match=match) as err:
        write_submission(table, tmp_path / "sub.parquet", expected)
    assert err.value.scenario_id == scenario and err.value.track_id == track
    assert scenario in str(err.value) and (track is None or track in str(err.value))
    assert list(tmp_path.iterdir()) == []  # nothing written, no temp left


def test_missing_scenario_is_named(tmp_path: Path) -> None:
    sc = make_scenes()
    expected = sc.expected | {"ghost-scenario": {"7"}}
    _expect_error(tmp_path, build(sc), expected, "ghost-scenario", None, "missing")


def test_missing_track_is_named(tmp_path: Path) -> None:
    sc = make_scenes()
    expected = sc.expected
    expected[sc.ids[2]] = expected[sc.ids[2]] | {"lost-track"}
    _expect_error(tmp_path, build(sc), expected, sc.ids[2], "lost-track", "missing")


def test_unexpected_track_is_named(tmp_path: Path) -> None:
    sc = make_scenes()
    expected = sc.expected
    dropped = sc.tracks[1][0]
    expected[sc.ids[1]] = expected[sc.ids[1]] - {dropped}
    _expect_error(tmp_path, build(sc), expected, sc.ids[1], dropped, "not expected")


def test_nan_is_named(tmp_path: Path) -> None:
    sc = make_scenes()
    table = build(sc)
    row = 4 * K + 1  # second world of the fifth (scenario, track)
    sid, tid = table.row(row)[:2]
    y = table["predicted_trajectory_y"].to_list()
    y[row][17] = float("nan")
    table = table.with_columns(pl.Series("predicted_trajectory_y", y))
    _expect_error(tmp_path, table, sc.expected, sid, tid, "NaN")


def test_nan_forecast_is_named_at_build() -> None:
    sc = make_scenes()
    n = int(np.flatnonzero(sc.scored[3])[-1])
    sc.pred[3, 2, n, 30, 0] = np.inf
    with pytest.raises(SubmissionError, match=f"{sc.ids[3]}, track {sc.tracks[3][n]}"):
        build(sc)


def test_tied_table_is_refused(tmp_path: Path) -> None:
    sc = make_scenes()
    table = build(sc).with_columns(pl.lit(1.0 / K).alias("probability"))
    sid, tid = table.sort("scenario_id", "track_id").row(0)[:2]
    _expect_error(tmp_path, table, sc.expected, sid, tid, "tied")


def test_probabilities_must_sum_to_one(tmp_path: Path) -> None:
    sc = make_scenes()
    table = build(sc).with_columns(
        pl.when(pl.col("scenario_id") == sc.ids[4])
        .then(pl.col("probability") * 0.5)
        .otherwise(pl.col("probability"))
    )
    _expect_error(tmp_path, table, sc.expected, sc.ids[4], None, "sum to")


@pytest.mark.parametrize(
    ("field", "message"),
    [("negative_prob", "probabilities must be"), ("scored_padding", "is scored but")],
    ids=["negative_prob", "scored_padding"],
)
def test_build_rejects(field: str, message: str) -> None:
    sc = make_scenes()
    bad = int(np.argmin([len(t) for t in sc.tracks]))
    if field == "negative_prob":
        sc.prob[bad, 1] = -0.1
    else:
        sc.scored[bad, len(sc.tracks[bad])] = True
    with pytest.raises(SubmissionError, match=message) as err:
        build(sc)
    assert err.value.scenario_id == sc.ids[bad]


def test_scored_tracks_from_the_real_sample(sample_dir: Path) -> None:
    files = list(sample_dir.glob("scenario_*.parquet"))
    expected = scored_tracks_from_raw(files)
    frame = pl.read_parquet(files[0])
    sid = frame["scenario_id"][0]
    assert expected == {sid: {"139344", frame["focal_track_id"][0]}}
