"""``decamp predict`` and :mod:`decamp.predict` on the real AV2 sample scenario: the city
coordinates map back onto the ego-frame forecast, the history lands on the raw file's
positions, a raw directory and a store give the same forecast, both tasks, both outputs, and
every bad input is a one-line error naming it."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from decamp.cli import app
from decamp.constants import CURRENT_STEP, FUTURE_STEPS, scenario_filenames
from decamp.data.transform import transform_with_params
from decamp.geometry import city_to_ego
from decamp.model.forecast import MultiWorldForecaster
from decamp.model.pretrain import DecampPretrain
from decamp.params import from_stored
from decamp.predict import (
    PREDICTION_SCHEMA,
    AgentRows,
    PredictError,
    Prediction,
    Predictor,
    load_predictor,
    load_scene,
    prediction_table,
    write_outputs,
)
from decamp.train import checkpoint as ckpt
from tests.conftest import PARAMS_FILE, SAMPLE_ID, SAMPLE_SPLIT, tiny_params

pytestmark = pytest.mark.usefixtures("one_thread")

#: metres: float32 ego coordinates of a scene ~100 m across round to ~1e-5 m
EGO_FLOAT32_TOLERANCE = 1e-4
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _model_file(path: Path, task: str = "multi_world", pretrain: bool = False) -> Path:
    """A model file of the tiny config with seeded (untrained) weights."""
    raw: dict[str, Any] = tiny_params({"finetune": {"task": task}})
    p = from_stored(raw)
    torch.manual_seed(0)
    model = (
        DecampPretrain(p.model, p.transform.lane_points)
        if pretrain
        else MultiWorldForecaster.from_params(p.model, p.finetune)
    )
    obj = {
        "format": ckpt.MODEL_FORMAT,
        "version": ckpt.FORMAT_VERSION,
        "model": model.state_dict(),
        "params": raw,
    }
    ckpt.save_atomic(obj, path)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Model files of both tasks and of pre-training, and a scene store of the sample."""
    root = tmp_path_factory.mktemp("predict")
    store = root / "store"
    transform_with_params(
        SAMPLE_SPLIT, store, from_stored(tiny_params()).transform, split="train", strict=True
    )
    return {
        "multi_world": _model_file(root / "multi.pt"),
        "single_agent": _model_file(root / "single.pt", task="single_agent"),
        "pretrain": _model_file(root / "pretrain.pt", pretrain=True),
        "store": store,
    }


@pytest.fixture(scope="module")
def predictor(files: dict[str, Path]) -> Predictor:
    return load_predictor(files["multi_world"])


@pytest.fixture(scope="module")
def pred(predictor: Predictor, sample_dir: Path) -> Prediction:
    """The sample's forecast, on one thread as every test here runs (module fixtures are set
    up before ``one_thread``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return predictor.predict(sample_dir)
    finally:
        torch.set_num_threads(threads)


def test_city_coordinates_map_back_onto_the_ego_frame_forecast(pred: Prediction) -> None:
    K, N, F, _ = pred.trajectory.shape
    assert (from_stored(tiny_params()).finetune.modes, FUTURE_STEPS) == (K, F)
    assert pred.trajectory_city.dtype == np.float64
    assert pred.track_id.shape == (N,) and pred.scenario_id == SAMPLE_ID
    back = city_to_ego(pred.trajectory_city, pred.origin, pred.theta)
    np.testing.assert_allclose(back, pred.trajectory, rtol=0, atol=1e-9)
    # and the city frame is AV2's: ~1e3 m from the ego frame here, not the ego frame again
    assert np.abs(pred.trajectory_city - pred.trajectory).min() > 100


def test_history_lands_on_the_raw_positions_at_the_current_step(
    pred: Prediction, sample_dir: Path
) -> None:
    parquet, _ = scenario_filenames(SAMPLE_ID)
    now = pl.read_parquet(sample_dir / parquet).filter(pl.col("timestep") == CURRENT_STEP)
    raw = dict(zip(now["track_id"], now.select("position_x", "position_y").to_numpy(), strict=True))
    rows = np.flatnonzero(pred.history_valid[:, CURRENT_STEP])  # observed now
    assert set(pred.track_id[rows]) == set(raw) & set(pred.track_id)
    assert pred.scored[rows].sum() == pred.scored.sum()
    want = np.stack([raw[t] for t in pred.track_id[rows]])
    got = pred.history_city[rows, CURRENT_STEP]
    np.testing.assert_allclose(got, want, rtol=0, atol=EGO_FLOAT32_TOLERANCE)
    np.testing.assert_array_equal(pred.origin, raw["AV"])  # the frame's origin, exactly
    assert np.isnan(pred.history_city[~pred.history_valid]).all()


def test_probabilities_sum_to_one(pred: Prediction) -> None:
    assert pred.probability.shape == (pred.modes,) and pred.probability.dtype == np.float64
    assert (pred.probability > 0).all()
    assert pred.probability.sum() == pytest.approx(1.0, abs=1e-12)
    assert pred.probability[pred.order].tolist() == sorted(pred.probability, reverse=True)


def test_a_raw_directory_and_its_store_give_the_same_forecast(
    predictor: Predictor, pred: Prediction, files: dict[str, Path], sample_dir: Path
) -> None:
    raw = load_scene(sample_dir, cfg=predictor.transform_config())
    stored = load_scene(SAMPLE_ID, files["store"])
    for field in dataclasses.fields(raw.batch):
        a, b = getattr(raw.batch, field.name), getattr(stored.batch, field.name)
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), field.name
    assert raw.batch.rows is not None and stored.batch.rows is not None
    assert raw.batch.rows.keys() == stored.batch.rows.keys()
    assert all(torch.equal(raw.batch.rows[k], stored.batch.rows[k]) for k in raw.batch.rows)
    from_dir = predictor.predict(sample_dir)
    from_store = predictor.predict(SAMPLE_ID, store=files["store"])
    np.testing.assert_array_equal(from_store.trajectory, from_dir.trajectory)
    np.testing.assert_array_equal(from_store.trajectory_city, from_dir.trajectory_city)
    np.testing.assert_array_equal(from_store.probability, from_dir.probability)
    assert from_store.track_id.tolist() == from_dir.track_id.tolist() == pred.track_id.tolist()
    assert (from_store.city, from_dir.city) == ("austin", "austin")
    assert (from_store.source, from_dir.source) == (files["store"], sample_dir)


def test_the_table_holds_every_world_of_the_scored_tracks(pred: Prediction) -> None:
    table = prediction_table(pred)
    K, R = pred.modes, int(pred.scored.sum())
    assert table.schema == pl.Schema(PREDICTION_SCHEMA)
    assert table.height == K * R
    assert table["world"].to_list() == np.repeat(pred.order, R).tolist()
    assert table["scored"].all() and set(table["track_id"]) == set(pred.track_id[pred.scored])
    rows = {t: i for i, t in enumerate(pred.track_id.tolist())}
    n = np.array([rows[t] for t in table["track_id"]])
    k = table["world"].to_numpy()
    x = np.stack(table["predicted_trajectory_x"].to_list())
    y = np.stack(table["predicted_trajectory_y"].to_list())
    np.testing.assert_array_equal(np.stack([x, y], axis=-1), pred.trajectory_city[k, n])
    np.testing.assert_array_equal(table["probability"].to_numpy(), pred.probability[k])
    everyone = prediction_table(pred, AgentRows.ALL)
    assert everyone.height == K * pred.track_id.shape[0]


def test_a_single_agent_model_forecasts_the_focal_track(
    files: dict[str, Path], sample_dir: Path
) -> None:
    single = load_predictor(files["single_agent"]).predict(sample_dir)
    assert single.task == "single_agent"
    np.testing.assert_array_equal(single.scored, single.focal)
    assert single.focal.sum() == 1
    assert (single.trajectory[:, ~single.focal] == 0).all()
    assert (single.trajectory[:, single.focal] != 0).any()
    for agents in AgentRows:
        table = prediction_table(single, agents)
        assert table.height == single.modes
        assert set(table["track_id"]) == set(single.track_id[single.focal])
        assert (table["object_category"] == 3).all()


def test_the_command_writes_a_figure_and_a_table(
    files: dict[str, Path], pred: Prediction, sample_dir: Path, tmp_path: Path
) -> None:
    png, parquet = tmp_path / "plots" / "scene.png", tmp_path / "scene.parquet"
    result = CliRunner().invoke(
        app,
        [
            *("predict", "--model", str(files["multi_world"]), "--scenario", str(sample_dir)),
            *("--out", str(png), "--out", str(parquet), "--params", str(PARAMS_FILE)),
            *("-S", "eval.threads=1"),  # the threads `pred` ran on: the same bits
        ],
    )
    assert result.exit_code == 0, result.output
    line = result.output.strip()
    assert line.startswith(f"predict: scenario {SAMPLE_ID} (austin), {pred.modes} worlds (p = ")
    assert line.endswith(f"-> {png}, {parquet}")
    assert png.read_bytes()[: len(PNG_SIGNATURE)] == PNG_SIGNATURE
    assert pl.read_parquet(parquet).equals(prediction_table(pred))
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["plots", "scene.parquet", "scene.png"]


def test_the_command_reads_a_val_scene_by_id_from_its_store(
    files: dict[str, Path], synthetic_stores: dict[str, Path], tmp_path: Path
) -> None:
    scenario_id = sorted(p.name for p in synthetic_stores["raw_val"].iterdir())[0]
    out = tmp_path / "val.parquet"
    args = ["predict", "--model", str(files["multi_world"]), "--out", str(out)]
    args += ["--params", str(PARAMS_FILE)]
    by_id = [*args, "--scenario", scenario_id, "--store", str(synthetic_stores["val"])]
    result = CliRunner().invoke(app, by_id)
    assert result.exit_code == 0, result.output
    stored = pl.read_parquet(out)
    result = CliRunner().invoke(
        app, [*args, "--scenario", str(synthetic_stores["raw_val"] / scenario_id)]
    )
    assert result.exit_code == 0, result.output
    assert stored.height > 0 and pl.read_parquet(out).equals(stored)
    assert (stored["scenario_id"] == scenario_id).all()


def _one_line_error(files: dict[str, Path], tmp_path: Path, *args: str, code: int = 1) -> str:
    """The command's error line; nothing written under ``tmp_path``."""
    before = sorted(tmp_path.rglob("*"))
    out = ["--out", str(tmp_path / "p.png"), "--params", str(PARAMS_FILE)]
    if "--model" not in args:
        out += ["--model", str(files["multi_world"])]
    result = CliRunner().invoke(app, ["predict", *args, *out])
    assert result.exit_code == code, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("decamp: error: "), result.output
    assert sorted(tmp_path.rglob("*")) == before
    return lines[0].removeprefix("decamp: error: ")


def test_a_scenario_id_missing_from_the_store_is_named(
    files: dict[str, Path], tmp_path: Path
) -> None:
    missing = "00000000-0000-0000-0000-000000000000"
    store = str(files["store"])
    message = _one_line_error(files, tmp_path, "--scenario", missing, "--store", store)
    assert message == (
        f"scenario {missing} is not in the scene store {store} (1 scenes, split train)"
    )


def test_a_missing_store_is_named(files: dict[str, Path], tmp_path: Path) -> None:
    store = tmp_path / "nowhere"
    message = _one_line_error(files, tmp_path, "--scenario", SAMPLE_ID, "--store", str(store))
    assert message == f"no scene store at {store} (run `decamp transform`)"


def test_a_directory_that_is_not_an_av2_scenario_is_named(
    files: dict[str, Path], tmp_path: Path
) -> None:
    empty = tmp_path / "not-a-scenario"
    empty.mkdir()
    message = _one_line_error(files, tmp_path, "--scenario", str(empty))
    assert message.startswith(f"{empty}: not a usable AV2 scenario directory (bad_scenario_id: ")
    named = tmp_path / SAMPLE_ID
    named.mkdir()
    message = _one_line_error(files, tmp_path, "--scenario", str(named))
    assert message.startswith(f"{named}: not a usable AV2 scenario directory (missing_parquet: ")


def test_a_raw_split_directory_points_at_its_scenarios(
    files: dict[str, Path], tmp_path: Path
) -> None:
    message = _one_line_error(files, tmp_path, "--scenario", str(SAMPLE_SPLIT))
    hint = f"it holds scenario directories: pass one, e.g. {SAMPLE_SPLIT / SAMPLE_ID}"
    assert message.startswith(f"{SAMPLE_SPLIT}: not a usable AV2 scenario directory (")
    assert message.endswith(hint)


def test_neither_a_directory_nor_an_id_is_named(files: dict[str, Path], tmp_path: Path) -> None:
    message = _one_line_error(files, tmp_path, "--scenario", "scene-7")
    assert message == (
        "scenario 'scene-7': no such directory, and not an AV2 scenario id (a lowercase "
        "8-4-4-4-12 hex UUID)"
    )


def test_a_pretraining_model_file_is_named(
    files: dict[str, Path], sample_dir: Path, tmp_path: Path
) -> None:
    model = files["pretrain"]
    args = ("--model", str(model), "--scenario", str(sample_dir))
    message = _one_line_error(files, tmp_path, *args)
    assert message == (
        f"{model}: a pre-training model file, not a fine-tuned one (no 'generator.agent_in.bias': "
        "it has no world generator or score head); pass a `decamp finetune` model file"
    )


def test_an_output_of_another_kind_is_refused_before_anything_runs(
    files: dict[str, Path], sample_dir: Path, tmp_path: Path
) -> None:
    bad = tmp_path / "scene.jpg"
    result = CliRunner().invoke(
        app,
        [
            *("predict", "--model", str(files["multi_world"]), "--scenario", str(sample_dir)),
            *("--out", str(tmp_path / "scene.png"), "--out", str(bad)),
            *("--params", str(PARAMS_FILE)),
        ],
    )
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"decamp: error: --out: output {bad}: expected a .png or .parquet file, got suffix '.jpg'"
    ]
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(PredictError, match=r"expected a \.png or \.parquet file"):
        write_outputs(load_predictor(files["multi_world"]).predict(sample_dir), [bad])
