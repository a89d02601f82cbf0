"""The single-agent task (paper Table II): K trajectories of the focal track, judged on it
alone, evaluated with av2's single-agent definitions, submitted as its challenge's file."""

from __future__ import annotations

from dataclasses import replace

import av2.datasets.motion_forecasting.eval.metrics as av2m
import numpy as np
import pytest
import torch

from decamp.choices import Probabilities
from decamp.constants import FOCAL_CATEGORY, HISTORY_STEPS
from decamp.eval.probabilities import reported
from decamp.eval.run import _metrics_of, forecast, forecast_mask
from decamp.model.forecast import MultiWorldForecaster, forecast_loss
from tests.batches import MODES, TINY_MODEL, make_batch

MISS = 2.0


pytestmark = pytest.mark.usefixtures("one_thread")


def _one_focal(batch):
    """Exactly one FOCAL row per scene (row 3 of scene b is focal, the others are SCORED)."""
    category = torch.full_like(batch.agent_category, 2)
    focal_row = torch.tensor([3, 0, 4][: batch.batch_size])
    category[torch.arange(batch.batch_size), focal_row] = FOCAL_CATEGORY
    return replace(batch, agent_category=category), focal_row


def _model() -> MultiWorldForecaster:
    torch.manual_seed(0)
    return MultiWorldForecaster(replace(TINY_MODEL, dropout=0.0), MODES, task="single_agent").eval()


def test_single_agent_forecasts_the_focal_track() -> None:
    batch, focal_row = _one_focal(make_batch(batch_size=3, masked=False))
    out = _model()(batch)
    B = batch.batch_size
    assert out["trajectory"].shape == (B, MODES, 1, 60, 2)
    assert torch.equal(out["agent_index"][:, 0], focal_row)
    anchors = MultiWorldForecaster(TINY_MODEL, MODES).eval()(batch)["agent_anchor"]
    assert torch.equal(out["agent_anchor"][:, 0], anchors[torch.arange(B), focal_row])


def test_single_agent_loss_reads_only_the_focal_row() -> None:
    batch, focal_row = _one_focal(make_batch(batch_size=3, masked=False))
    out = _model()(batch)
    base = forecast_loss(out, batch, 1.0)
    position = batch.agent_position.clone()
    others = torch.ones_like(position, dtype=torch.bool)
    others[torch.arange(3), focal_row] = False
    position[others.all(-1).all(-1)] += 50.0  # move every other agent's whole track
    moved = forecast_loss(out, replace(batch, agent_position=position), 1.0)
    for key in ("regression", "classification"):
        assert torch.equal(base[key], moved[key]), key


@pytest.mark.parametrize("how", list(Probabilities))
def test_single_agent_metrics_equal_av2(how: Probabilities) -> None:
    """On the focal row only: minFDE, minADE, miss and brier-minFDE (of the reported
    probabilities) as av2 computes them."""
    batch, focal_row = _one_focal(make_batch(batch_size=3, masked=False, absent_agents=0))
    valid = batch.agent_valid.clone()
    valid[:, :, HISTORY_STEPS:] = True  # AV2's focal track is observed at every step
    batch = replace(batch, agent_valid=valid)
    model = _model()
    pred, prob = forecast(model, batch, torch.device("cpu"))
    rows = forecast_mask(model, batch)
    assert torch.equal(rows.nonzero()[:, 1], focal_row)
    m = _metrics_of(batch, pred, prob, MISS, rows, how)
    shown = reported(prob, how)
    gt = batch.agent_position[:, :, HISTORY_STEPS:].numpy()
    for s in range(3):
        f = int(focal_row[s])
        traj, truth = pred[s, :, f], gt[s, f]
        fde = av2m.compute_fde(traj, truth)
        ade = av2m.compute_ade(traj, truth)
        best = int(np.argmin(fde))
        assert m["focal_min_fde"][s] == pytest.approx(fde.min(), rel=1e-5)
        assert m["focal_min_ade"][s] == pytest.approx(ade.min(), rel=1e-5)
        assert m["focal_missed"][s] == bool(av2m.compute_is_missed_prediction(traj, truth).all())
        brier = av2m.compute_brier_fde(traj, truth, shown[s], normalize=True)[best]
        assert m["focal_brier_min_fde"][s] == pytest.approx(brier, rel=1e-5)
        # judged on the focal row alone, the multi-world figure is the single-agent one
        assert m["min_fde"][s] == pytest.approx(fde.min(), rel=1e-5)
