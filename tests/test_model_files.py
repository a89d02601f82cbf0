"""Model files at the boundary: a file without ``params`` (or ``model``) is a clear error
naming the file and the key, and the params stored in a file pass the checks of params.yaml
(finite numbers, seeds, the model's size) before any weight is built."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest
import torch
from typer.testing import CliRunner

from decamp.cli import app
from decamp.eval import report, run
from decamp.model.forecast import MultiWorldForecaster
from decamp.model.pretrain import DecampPretrain
from decamp.params import Params
from decamp.train import checkpoint as ckpt
from tests.conftest import PARAMS_FILE


def _model_file(path: Path, params: Params, drop: str | None = None, **changes: Any) -> Path:
    """A model file of ``params`` (sections changed by ``changes``: {"model": {"dim": 9}})."""
    raw = dataclasses.asdict(params)
    for section, values in changes.items():
        raw[section].update(values)
    obj: dict[str, Any] = {
        "format": ckpt.MODEL_FORMAT,
        "version": ckpt.FORMAT_VERSION,
        "model": {},
        "params": raw,
    }
    if drop is not None:
        del obj[drop]
    torch.save(obj, path)
    return path


@pytest.mark.parametrize("key", ["params", "model"])
def test_a_file_without_a_required_key_names_it(params: Params, tmp_path: Path, key: str) -> None:
    path = _model_file(tmp_path / "m.pt", params, drop=key)
    with pytest.raises(ckpt.CheckpointError) as err:
        ckpt.load_model_file(path)
    assert str(err.value) == f"{path}: a {ckpt.MODEL_FORMAT} file without {key!r}"


def test_params_that_are_not_a_mapping_are_named(params: Params, tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    torch.save(
        {"format": ckpt.MODEL_FORMAT, "version": ckpt.FORMAT_VERSION, "model": {}, "params": [1]},
        path,
    )
    with pytest.raises(ckpt.CheckpointError, match="'params' is a list, expected a mapping"):
        ckpt.load_model_file(path)


@pytest.fixture
def no_building(monkeypatch: pytest.MonkeyPatch) -> None:
    """Building a model is a failure here: the checks must come first."""

    def built(*args: object, **kwargs: object) -> None:
        raise AssertionError("a model was built from params that should have been refused")

    monkeypatch.setattr(MultiWorldForecaster, "from_params", built)
    monkeypatch.setattr(DecampPretrain, "__init__", built)


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        (
            {"model": {"dim": 4096, "encoder_depth": 64, "spatial_decoder_depth": 64}},
            "parameters, more than the 1e+09 allowed",
        ),
        ({"pretrain": {"lr": float("nan")}}, "pretrain.lr: expected a finite number, got nan"),
        ({"finetune": {"seed": 2**32}}, "finetune.seed: expected a value in [0,"),
        (
            {"model": {"linear_init": "trunc_normal"}},
            "model.linear_init: 'trunc_normal' was a lever removed after commit 0bcd68b",
        ),
    ],
    ids=["huge-model", "nan-lr", "seed-2**32", "removed-lever"],
)
@pytest.mark.usefixtures("no_building")
def test_stored_params_are_checked_before_any_weight_is_built(
    params: Params, tmp_path: Path, changes: dict[str, dict[str, Any]], expected: str
) -> None:
    path = _model_file(tmp_path / "m.pt", params, **changes)
    for load in (run.load_forecaster, lambda p: report.load_pretrain_model(p, 20)):
        with pytest.raises(ckpt.CheckpointError) as err:
            load(path)
        assert str(err.value).startswith(f"{path}: stored params: ")
        assert expected in str(err.value) and "\n" not in str(err.value)


def test_evaluate_names_a_file_without_params_in_one_line(
    params: Params,
    synthetic_stores: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)  # the other outputs' default paths
    path = _model_file(tmp_path / "m.pt", params, drop="params")
    result = CliRunner().invoke(
        app,
        [
            "evaluate",
            "--scenes",
            str(synthetic_stores["val"]),
            "--model",
            f"pretrained={path}",
            "--metrics",
            str(tmp_path / "eval.json"),
            "--params",
            str(PARAMS_FILE),
        ],
    )
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"decamp: error: {path}: a {ckpt.MODEL_FORMAT} file without 'params'"
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]
