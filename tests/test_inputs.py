"""The model's batch-only inputs (decamp.model.inputs): the loader's derived tensors give the
very losses and gradients the model's own computation gives, they survive the trip from a
loader worker, and a batch never hands its derived tensors to a setting they were not made
for."""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from decamp.bench.model import OpCounter
from decamp.data.batch import SceneBatch
from decamp.data.dataset import SceneDataset, make_loader, pack_batches
from decamp.model.forecast import MultiWorldForecaster, forecast_loss, forecast_rows
from decamp.model.inputs import (
    InputGroup,
    PackedTokens,
    WinnerWeights,
    derive_finetune,
    derive_pretrain,
    encoder_inputs,
    flatten,
    forecast_targets,
    unflatten,
)
from decamp.model.pretrain import DecampPretrain, pretrain_losses
from decamp.model.shapes import bucketed
from tests.batches import ALL_ON, MODES, TINY_MODEL

pytestmark = pytest.mark.usefixtures("one_thread")

SCENES = [3, 0, 17, 9, 5, 11]


Derive = Callable[[SceneBatch], dict[str, Tensor]]
Step = tuple[dict[str, Tensor], dict[str, Tensor]]


def _batch(stores: dict[str, Path], masked: bool, derive: Derive) -> SceneBatch:
    ds = SceneDataset(stores["train"], stores["masks"] if masked else None, derive=derive)
    return ds.__getitems__(SCENES)


def _pretrain_step(batch: SceneBatch) -> tuple[Step, int]:
    """The losses, the gradients and the forward's operator calls of one step."""
    torch.manual_seed(0)
    model = DecampPretrain(TINY_MODEL, batch.lane_points.shape[2]).train()
    torch.manual_seed(1)  # dropout
    with OpCounter() as counter:
        losses = pretrain_losses(model(batch, **ALL_ON), batch, alpha=1.0, **ALL_ON)
    losses["loss"].backward()
    return (losses, _grads(model)), counter.total


def _finetune_step(batch: SceneBatch, **options: str) -> tuple[Step, int]:
    torch.manual_seed(0)
    model = MultiWorldForecaster(TINY_MODEL, MODES).train()
    torch.manual_seed(1)
    with OpCounter() as counter:
        losses = forecast_loss(model(batch), batch, 1.0, **options)  # type: ignore[arg-type]
    losses["loss"].backward()
    return (losses, _grads(model)), counter.total


def _grads(model: nn.Module) -> dict[str, Tensor]:
    return {n: p.grad for n, p in model.named_parameters() if p.grad is not None}


def _equal(a: dict[str, Tensor], b: dict[str, Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def test_pretraining_reads_the_loader_s_inputs_bit_for_bit(
    synthetic_stores: dict[str, Path],
) -> None:
    """Pre-training's losses and every gradient are the same, bit for bit, whether the
    model computes its batch-only inputs or reads the loader's."""
    batch = _batch(synthetic_stores, masked=True, derive=derive_pretrain)
    assert batch.derived is not None
    prefixes = {key.split(".")[0] for key in batch.derived}
    assert prefixes == {InputGroup.PRETRAIN, InputGroup.PRETRAIN_TARGETS}
    (own, own_calls), (loader, loader_calls) = (
        _pretrain_step(replace(batch, derived=None)),
        _pretrain_step(batch),
    )
    _equal(own[0], loader[0])
    _equal(own[1], loader[1])
    assert loader_calls < own_calls - 100  # the step did not compute them again


@pytest.mark.parametrize(
    "options",
    [
        pytest.param({}, id="default"),
        pytest.param({"winner": "ade", "winner_agents": "scored"}, id="ade-scored"),
        pytest.param({"regress_agents": "scored", "score_target": "metric"}, id="metric"),
    ],
)
def test_fine_tuning_reads_the_loader_s_inputs_bit_for_bit(
    synthetic_stores: dict[str, Path], options: dict[str, Any]
) -> None:
    """Fine-tuning's losses and gradients are the same, bit for bit, for each setting of the
    loss options the targets depend on."""
    batch = _batch(synthetic_stores, masked=False, derive=lambda b: derive_finetune(b, **options))
    (own, own_calls), (loader, loader_calls) = (
        _finetune_step(replace(batch, derived=None), **options),
        _finetune_step(batch, **options),
    )
    _equal(own[0], loader[0])
    _equal(own[1], loader[1])
    assert loader_calls < own_calls - 100  # the step did not compute them again


def test_targets_of_other_options_are_not_read(synthetic_stores: dict[str, Path]) -> None:
    """A batch derived for the default loss options gives another setting its own targets,
    not the default's (they are stored under the options they were made for)."""
    batch = _batch(synthetic_stores, masked=False, derive=derive_finetune)
    other: dict[str, Any] = {"winner": "ade", "winner_agents": "scored", "regress_agents": "scored"}
    mine = forecast_targets(batch, **other)
    own = forecast_targets(replace(batch, derived=None), **other)
    _equal(flatten(mine, "t"), flatten(own, "t"))
    default = forecast_targets(batch)
    assert default.winner.steps is None and mine.winner.steps is not None  # FDE against ADE


def test_a_single_agent_loss_does_not_read_the_whole_batch_s_targets(
    synthetic_stores: dict[str, Path],
) -> None:
    """The focal rows of a single-agent forecast are another batch: no derived tensors."""
    batch = _batch(synthetic_stores, masked=False, derive=derive_finetune)
    model = MultiWorldForecaster(TINY_MODEL, MODES, task="single_agent").eval()
    with torch.no_grad():
        out = model(batch)
    assert forecast_rows(out, batch).derived is None


def test_derived_tensors_cross_to_a_worker_and_back(synthetic_stores: dict[str, Path]) -> None:
    """Pickled (one buffer) and packed (a loader window), a batch keeps its derived tensors,
    key by key and bit by bit; the batches from 2 loader workers carry the same."""
    batch = _batch(synthetic_stores, masked=True, derive=derive_pretrain)
    assert batch.derived is not None
    for copy in (pickle.loads(pickle.dumps(batch)), pack_batches([batch]).unpack()[0]):
        assert copy.derived is not None and copy.rows is not None
        _equal(dict(batch.derived), dict(copy.derived))
    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"], derive=derive_pretrain)
    common = {"shuffle": False, "seed": 0, "drop_last": True}
    here = list(make_loader(ds, None, 4, **common))  # type: ignore[arg-type]
    workers = list(make_loader(ds, None, 4, num_workers=2, **common))  # type: ignore[arg-type]
    assert len(here) == len(workers) > 1
    for a, b in zip(here, workers, strict=True):
        assert a.derived is not None and b.derived is not None
        _equal(dict(a.derived), dict(b.derived))


@dataclass(frozen=True)
class _Nested:
    tokens: PackedTokens
    weights: WinnerWeights | None = None


def test_flatten_round_trip_and_missing_fields() -> None:
    """flatten/unflatten by hand: nested fields joined by dots, None fields left out, an
    optional group missing is None, a required tensor missing makes the whole None."""
    tokens = PackedTokens(torch.ones(2, 3, 4), torch.ones(2, 4, dtype=torch.bool), None)
    flat = flatten(_Nested(tokens), "g")
    assert sorted(flat) == ["g.tokens.features", "g.tokens.valid"]
    back = unflatten(_Nested, flat, "g")
    assert back is not None and back.weights is None and back.tokens.rows is None
    assert torch.equal(back.tokens.features, tokens.features)
    del flat["g.tokens.valid"]
    assert unflatten(_Nested, flat, "g") is None
    assert unflatten(_Nested, flat, "other") is None


def test_a_bucketed_batch_drops_its_derived_inputs(synthetic_stores: dict[str, Path]) -> None:
    """A compiled step pads the agent and lane axes: the loader's tensors, of the unpadded
    shapes, must not reach it (it computes its own)."""
    batch = _batch(synthetic_stores, masked=False, derive=derive_finetune)
    padded = bucketed(batch)
    assert batch.derived is not None and padded.derived is None
    assert padded.agent_position.shape[1] > batch.agent_position.shape[1]


def test_derived_inputs_of_another_batch_are_refused(synthetic_stores: dict[str, Path]) -> None:
    """A batch whose fields changed shape under its derived inputs (padded here) names the
    derived tensor and the shape it expected, rather than reading another batch's inputs."""
    batch = _batch(synthetic_stores, masked=False, derive=derive_finetune)
    stale = replace(bucketed(batch), derived=batch.derived)
    model = MultiWorldForecaster(TINY_MODEL, MODES).eval()
    with pytest.raises(ValueError, match=r"batch.derived\['encoder.valid'\]: expected shape"):
        model(stale)
    with pytest.raises(ValueError, match=r"forecast_targets\[fde-all-all-winner\].valid"):
        forecast_targets(stale)


def test_fine_tuning_tokens_written_in_place_equal_the_cat(
    synthetic_stores: dict[str, Path],
) -> None:
    """The fine-tuning encoder writes both embedders' packed tokens straight into one token
    sequence at their ``sequence_rows``: the same tokens, bit for bit, as embedding each
    axis and concatenating, and (to float rounding) as embedding every token unpacked, the
    compiled step's way; the rows point where an agent and a lane sit in the sequence."""
    batch = _batch(synthetic_stores, masked=False, derive=derive_finetune)
    B, N = batch.agent_type.shape
    L = batch.lane_type.shape[1]
    inputs = encoder_inputs(batch)
    history, lanes = inputs.history, inputs.lanes
    assert history.rows is not None and history.sequence_rows is not None
    assert lanes.rows is not None and lanes.sequence_rows is not None
    b, n = history.rows // N, history.rows % N
    assert torch.equal(history.sequence_rows, b * (N + L) + n)
    b, lane = lanes.rows // L, lanes.rows % L
    assert torch.equal(lanes.sequence_rows, b * (N + L) + N + lane)
    torch.manual_seed(0)
    encoder = MultiWorldForecaster(TINY_MODEL, MODES).encoder.eval()
    with torch.no_grad():
        written = encoder._content(inputs, B, N, L)
        concatenated = encoder._content(
            replace(
                inputs,
                history=replace(history, sequence_rows=None),
                lanes=replace(lanes, sequence_rows=None),
            ),
            B,
            N,
            L,
        )
        own = encoder_inputs(replace(batch, derived=None, rows=None))
        assert own.history.sequence_rows is not None  # found by nonzero, then placed
        found = encoder._content(own, B, N, L)
    assert torch.equal(written, concatenated)
    assert torch.equal(written, found)
