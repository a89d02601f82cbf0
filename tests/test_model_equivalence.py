"""The models after the operator-count rewrite compute the same function of the same
parameters as the model of adb1424 (``tests/reference_model``, a frozen copy): forward
outputs, losses and every parameter's gradient agree to float tolerance on the same
weights, the same seed initialises the same weights, and model files of the older weight
layout (the embedders' step layers as Linears over concatenated steps) still load."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from decamp.data.batch import SceneBatch
from decamp.model.embedders import linear_to_conv_weight
from decamp.model.forecast import MultiWorldForecaster, forecast_loss
from decamp.model.pretrain import DecampPretrain, pretrain_losses
from decamp.model.shapes import bucketed
from decamp.params import ModelParams
from decamp.train import checkpoint as ckpt
from decamp.train.tasks import load_pretrained_encoder
from tests.batches import ALL_ON, LANE_POINTS, MODES, TINY_MODEL, make_batch
from tests.reference_model import forecast as ref_forecast
from tests.reference_model import pretrain as ref_pretrain

#: fp32 agreement of the two implementations (different summation orders only).
TOL: dict[str, Any] = {"rtol": 1e-5, "atol": 1e-5}
ALPHA = 2.0
#: Points per lane of the synthetic stores (transform.lane_points).
STORE_LANE_POINTS = 20
#: No dropout: the two draw their masks in different orders.
EXACT = replace(TINY_MODEL, dropout=0.0)
SWITCHES = [
    pytest.param(ALL_ON, id="all-on"),
    pytest.param({"alignment": False, "spatial": True, "motion": True}, id="no-align"),
    pytest.param({"alignment": True, "spatial": False, "motion": True}, id="no-spatial"),
    pytest.param({"alignment": True, "spatial": True, "motion": False}, id="no-motion"),
]
FORECASTERS = [
    pytest.param({}, id="multi-world"),
    pytest.param({"task": "single_agent"}, id="single-agent"),
    pytest.param(
        {
            "offsets_from": "constant_velocity",
            "score_input": "world",
            "world_prior": True,
            "score_norm": "batch",
        },
        id="every-option",
    ),
]

pytestmark = pytest.mark.usefixtures("one_thread")


def _in_new_layout(old: Tensor, new: Tensor) -> Tensor:
    """An old-layout tensor (a step layer's 2-D Linear weight or its gradient) as the new
    model holds it (a (out, in, kernel) Conv1d weight); any other tensor as it is."""
    if old.dim() == 2 and new.dim() == 3:
        return linear_to_conv_weight(old, new.shape[-1])
    return old


#: Buffers the rewrite's forecaster has and the reference has not: the scores' post-fit
#: calibration (decamp/model/calibration.py), the identity until fine-tuning fits it.
NEW_BUFFERS = {"score_temperature", "score_bias"}


def _same_tensors(old: Mapping[str, Tensor], new: Mapping[str, Tensor]) -> None:
    assert set(old) == set(new) - NEW_BUFFERS
    for key, value in old.items():
        expected = _in_new_layout(value.detach(), new[key])
        assert torch.allclose(new[key].detach().float(), expected.float(), **TOL), key


def _grads(model: nn.Module) -> dict[str, Tensor]:
    return {n: p.grad for n, p in model.named_parameters() if p.grad is not None}


def _pretrain_pair(params: ModelParams = EXACT, seed: int = 0) -> tuple[nn.Module, nn.Module]:
    torch.manual_seed(seed)
    old = ref_pretrain.DecampPretrain(params, LANE_POINTS)
    torch.manual_seed(seed)
    new = DecampPretrain(params, LANE_POINTS)
    return old, new


def _forecaster_pair(options: dict[str, Any], seed: int = 0) -> tuple[nn.Module, nn.Module]:
    torch.manual_seed(seed)
    old = ref_forecast.MultiWorldForecaster(EXACT, MODES, **options)
    torch.manual_seed(seed)
    new = MultiWorldForecaster(EXACT, MODES, **options)
    return old, new


def test_the_same_seed_initialises_the_same_weights() -> None:
    """Seeded construction draws the same values in the same order (the conv layers are
    initialised as the Linears they were), so a run's init does not move."""
    for old, new in (_pretrain_pair(TINY_MODEL), _forecaster_pair({})):
        _same_tensors(old.state_dict(), new.state_dict())


@pytest.mark.parametrize("switches", SWITCHES)
def test_pretrain_outputs_losses_and_gradients_match_the_reference(
    switches: dict[str, bool],
) -> None:
    old, new = _pretrain_pair()
    batch = make_batch(batch_size=3)
    out_old, out_new = old(batch, **switches), new(batch, **switches)
    _same_tensors(out_old, out_new)
    losses_old = ref_pretrain.pretrain_losses(
        out_old, batch, ALPHA, **switches, target_norm="instance"
    )
    losses_new = pretrain_losses(out_new, batch, ALPHA, **switches, target_norm="instance")
    _same_tensors(losses_old, losses_new)
    losses_old["loss"].backward()
    losses_new["loss"].backward()
    _same_tensors(_grads(old), _grads(new))


@pytest.mark.parametrize("options", FORECASTERS)
@pytest.mark.parametrize("winner", ["fde", "ade"])
def test_forecaster_outputs_losses_and_gradients_match_the_reference(
    options: dict[str, Any], winner: str
) -> None:
    old, new = _forecaster_pair(options)
    batch = make_batch(batch_size=4, masked=False)
    out_old, out_new = old(batch), new(batch)
    _same_tensors(out_old, out_new)
    losses_old = ref_forecast.forecast_loss(out_old, batch, 1.0, winner=winner, relax=0.1)
    losses_new = forecast_loss(out_new, batch, 1.0, winner=winner, relax=0.1)
    _same_tensors(losses_old, losses_new)
    losses_old["loss"].backward()
    losses_new["loss"].backward()
    _same_tensors(_grads(old), _grads(new))


def _store_batch(stores: dict[str, Path], masks: bool) -> SceneBatch:
    from decamp.data.dataset import SceneDataset

    dataset = SceneDataset(stores["train"], stores["masks"] if masks else None)
    return dataset.__getitems__(list(range(6)))


def test_the_loader_s_packing_rows_give_the_reference_s_outputs(
    synthetic_stores: dict[str, Path],
) -> None:
    """Through the loader's packing indices (the joint history + future rows are built
    from them) both models agree on real store batches."""
    torch.manual_seed(0)
    pre_old = ref_pretrain.DecampPretrain(EXACT, STORE_LANE_POINTS)
    pre_new = DecampPretrain(EXACT, STORE_LANE_POINTS)
    pre_new.load_state_dict(pre_old.state_dict())
    fore_old, fore_new = _forecaster_pair({})
    masked, plain = _store_batch(synthetic_stores, True), _store_batch(synthetic_stores, False)
    assert masked.rows is not None and plain.rows is not None
    with torch.no_grad():
        _same_tensors(pre_old(masked), pre_new(masked))
        _same_tensors(fore_old(plain), fore_new(plain))


def test_an_old_layout_state_loads_strictly_and_computes_the_same() -> None:
    """``load_state_dict`` (what evaluation and resume call) converts a step layer's 2-D
    weight of a file written before the conv layers; the loaded model agrees."""
    torch.manual_seed(3)
    old = ref_forecast.MultiWorldForecaster(EXACT, MODES)
    new = MultiWorldForecaster(EXACT, MODES)
    stored = old.state_dict()
    assert any(v.dim() == 2 and "convs" in k for k, v in stored.items())
    new.load_state_dict(stored, strict=True)
    batch = make_batch(batch_size=2, masked=False)
    with torch.no_grad():
        _same_tensors(old(batch), new(batch))


def test_an_old_pretrained_model_file_initialises_the_fine_tuning_encoder(
    tmp_path: Path,
) -> None:
    torch.manual_seed(4)
    old = ref_pretrain.DecampPretrain(TINY_MODEL, LANE_POINTS)
    path = tmp_path / "pretrain.pt"
    payload = {"format": ckpt.MODEL_FORMAT, "version": ckpt.FORMAT_VERSION}
    ckpt.save_atomic({**payload, "model": old.state_dict(), "params": {}}, path)
    model = MultiWorldForecaster(TINY_MODEL, MODES)
    keys = load_pretrained_encoder(model, path)
    assert set(keys) == set(model.encoder.state_dict())
    stored = {k.removeprefix("encoder."): v for k, v in old.state_dict().items()}
    _same_tensors({k: stored[k] for k in keys}, model.encoder.state_dict())


@pytest.mark.parametrize("kind", ["pretrain", "finetune"])
def test_bucketed_shapes_change_no_loss_and_no_gradient(kind: str) -> None:
    """The compiled step's padding (decamp.model.shapes) is absent everywhere: the losses
    and gradients of a bucketed batch are the unpadded batch's."""
    torch.manual_seed(0)
    batch = make_batch(batch_size=3, agents=6, lanes=5, masked=kind == "pretrain")
    padded = bucketed(batch)
    assert padded.agent_position.shape[1] == 6 and padded.lane_points.shape[1] == 5
    batch = make_batch(batch_size=3, agents=9, lanes=11, masked=kind == "pretrain")
    padded = bucketed(batch)
    assert padded.agent_position.shape[1] == 10 and padded.lane_points.shape[1] == 12
    assert padded.rows is None
    model: nn.Module
    if kind == "pretrain":
        model = DecampPretrain(EXACT, LANE_POINTS)

        def loss_of(b: SceneBatch) -> dict[str, Tensor]:
            return pretrain_losses(model(b), b, ALPHA, **ALL_ON, target_norm="instance")

    else:
        model = MultiWorldForecaster(EXACT, MODES, score_norm="batch")

        def loss_of(b: SceneBatch) -> dict[str, Tensor]:
            return forecast_loss(model(b), b, 1.0)

    plain = loss_of(batch)
    plain["loss"].backward()
    grads = {n: g.clone() for n, g in _grads(model).items()}
    model.zero_grad(set_to_none=True)
    bucket = loss_of(padded)
    bucket["loss"].backward()
    _same_tensors(plain, bucket)
    _same_tensors(grads, _grads(model))
