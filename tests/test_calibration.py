"""The world scores' post-fit calibration (``finetune.score_calibration``): the fit recovers a
known temperature, never leaves a world at −inf, applies in eval only, survives the model
file, and fine-tuning fits it after its last epoch on the train scenes it did not label
(``finetune.calibration_scenes``)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from decamp.data.dataset import SceneDataset
from decamp.model.calibration import CALIBRATION_MAX_SCENES, fit_temperature_bias, metric_winner
from decamp.model.forecast import MultiWorldForecaster
from decamp.params import from_dict, load_params
from decamp.train import checkpoint as ckpt
from decamp.train.tasks import (
    CALIBRATION_METRICS,
    StagePaths,
    calibration_subset,
    label_subset,
    run_finetune,
)
from tests.batches import MODES, TINY_MODEL, make_batch
from tests.stage_runs import stores

__all__ = ["stores"]  # the fixture, imported for pytest

SCENES = 20_000
K = 6
CALIBRATION_BUFFERS = ("score_temperature", "score_bias")


def _sampled(temperature: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Scenes whose winner is drawn from softmax(z), scored with logits z · temperature
    (over-confident by ``temperature``): the fitted temperature should be ``temperature``."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(SCENES, K, generator=g, dtype=torch.float64)
    best = torch.multinomial(torch.softmax(z, -1), 1, generator=g).squeeze(-1)
    return z * temperature, best


@pytest.mark.parametrize("temperature", [0.5, 1.0, 3.0])
def test_the_fit_recovers_a_known_temperature(temperature: float) -> None:
    logits, best = _sampled(temperature)
    t, b = fit_temperature_bias(logits, best, bias=False)
    assert t == pytest.approx(temperature, rel=0.05)
    assert torch.equal(b, torch.zeros(K, dtype=torch.float64))


def test_a_world_that_never_wins_keeps_a_finite_bias_and_the_fit_beats_the_raw_scores() -> None:
    """World 5 never wins: the pseudo-scene keeps its bias finite (the add-one of the shares);
    the calibrated cross-entropy is below the raw one and the constant shares'."""
    logits, best = _sampled(3.0)
    best = torch.where(best == K - 1, 0, best)
    t, b = fit_temperature_bias(logits, best, bias=True)
    assert math.isfinite(float(b[K - 1])) and float(b[K - 1]) < float(b[:-1].min())
    raw = F.cross_entropy(logits, best)
    calibrated = F.cross_entropy(logits / t + b, best)
    shares = (torch.bincount(best, minlength=K).double() + 1.0) / (len(best) + K)
    constant = F.cross_entropy(shares.log().expand(len(best), K), best)
    assert calibrated < raw and calibrated < constant


def test_the_calibration_applies_in_eval_only_and_survives_the_state_dict() -> None:
    torch.manual_seed(0)
    model = MultiWorldForecaster(replace(TINY_MODEL, dropout=0.0), MODES).eval()
    batch = make_batch(batch_size=3, masked=False)
    raw = model(batch)["logits"]
    assert torch.equal(model(batch, calibrated=False)["logits"], raw)  # identity at first
    bias = torch.arange(MODES, dtype=torch.float32) / 10
    model.set_score_calibration(2.0, bias)
    assert torch.allclose(model(batch)["logits"], raw / 2.0 + bias)
    assert torch.equal(model(batch, calibrated=False)["logits"], raw)
    assert torch.equal(model.train()(batch)["logits"], raw)  # the loss sees the raw scores
    again = MultiWorldForecaster(replace(TINY_MODEL, dropout=0.0), MODES)
    again.load_state_dict(model.state_dict())
    assert float(again.score_temperature) == 2.0 and torch.equal(again.score_bias, bias)


def test_a_model_file_from_before_the_calibration_loads_with_the_identity() -> None:
    torch.manual_seed(0)
    model = MultiWorldForecaster(TINY_MODEL, MODES)
    old = {k: v for k, v in model.state_dict().items() if k not in CALIBRATION_BUFFERS}
    model.set_score_calibration(3.0, torch.ones(MODES))
    model.load_state_dict(old, strict=True)
    assert float(model.score_temperature) == 1.0 and not model.score_bias.any()


@pytest.mark.parametrize(
    ("temperature", "bias", "match"),
    [(0.0, torch.zeros(MODES), "temperature > 0"), (1.0, torch.zeros(MODES + 1), "shape")],
)
def test_a_bad_calibration_is_refused(temperature: float, bias: torch.Tensor, match: str) -> None:
    model = MultiWorldForecaster(TINY_MODEL, MODES)
    with pytest.raises(ValueError, match=match):
        model.set_score_calibration(temperature, bias)


def test_the_metric_winner_is_the_world_nearest_the_scored_agents_at_the_last_step() -> None:
    torch.manual_seed(0)
    model = MultiWorldForecaster(TINY_MODEL, MODES).eval()
    batch = make_batch(batch_size=2, masked=False)
    out = model(batch)
    truth = batch.agent_position[:, :, -out["trajectory"].shape[3] :]
    out["trajectory"] = out["trajectory"].clone()
    out["trajectory"][:, MODES - 1] = truth  # the last world is the ground truth
    best, ok = metric_winner(out, batch)
    assert ok.all() and torch.equal(best, torch.full_like(best, MODES - 1))


@pytest.mark.parametrize(
    ("how", "scenes", "fraction", "held_out"),
    [
        ("temperature_bias", "unlabelled", 0.5, True),
        ("temperature_bias", "unlabelled", 1.0, False),  # nothing left out: the labelled
        ("temperature_bias", "labelled", 0.5, False),
        ("none", "unlabelled", 0.5, False),
    ],
)
def test_fine_tuning_fits_the_calibration_after_its_last_epoch(
    stores: dict[str, Path], tmp_path: Path, how: str, scenes: str, fraction: float, held_out: bool
) -> None:
    base = load_params(stores["params"]).to_dict()
    base["finetune"].update(
        score_calibration=how, calibration_scenes=scenes, label_fraction=fraction
    )
    params = from_dict(base)
    paths = StagePaths(
        stores["train"],
        stores["val"],
        tmp_path / "ckpt",
        tmp_path / "live",
        tmp_path / "model.pt",
        metrics=tmp_path / "metrics.json",
    )
    result = run_finetune(params, paths, None, device="cpu", progress=False)
    state = ckpt.load_model_file(paths.model)["model"]
    identity = float(state["score_temperature"]) == 1.0 and not state["score_bias"].any()
    if how == "none":
        assert identity and not set(CALIBRATION_METRICS) & set(result.metrics)
        return
    assert not identity
    m = result.metrics
    assert m["calibration/train_ce_after"] <= m["calibration/train_ce_before"] + 1e-9
    assert m["calibration/temperature"] == pytest.approx(float(state["score_temperature"]))
    assert m["calibration/held_out"] == float(held_out)
    train_scenes = len(SceneDataset(stores["train"]))
    labelled = len(label_subset(train_scenes, fraction, params.finetune.seed))
    fit_from = train_scenes - labelled if held_out else labelled
    assert 0 < m["calibration/scenes"] <= fit_from  # the scenes with a k*


@pytest.mark.parametrize(
    ("labelled", "how", "expected"),
    [
        ([1, 3], "unlabelled", [0, 2, 4]),
        ([3, 1], "labelled", [1, 3]),
        ([0, 1, 2, 3, 4], "unlabelled", [0, 1, 2, 3, 4]),  # every scene labelled
        (None, "unlabelled", [0, 1, 2, 3, 4]),
        (None, "labelled", [0, 1, 2, 3, 4]),
    ],
)
def test_the_calibration_scenes_by_hand(
    labelled: list[int] | None, how: str, expected: list[int]
) -> None:
    chosen = calibration_subset(5, None if labelled is None else np.array(labelled), how)
    assert chosen.tolist() == expected and chosen.dtype == np.int64


def test_the_calibration_scenes_are_capped() -> None:
    chosen = calibration_subset(CALIBRATION_MAX_SCENES + 10, np.array([0]), "unlabelled")
    assert len(chosen) == CALIBRATION_MAX_SCENES and chosen[0] == 1
