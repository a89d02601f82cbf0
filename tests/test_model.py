"""DECAMP models and losses: shapes, masking/padding invariants, gradients, overfitting."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from decamp.bench.model import OpCounter, benchmark_inference, benchmark_step, count_step_calls
from decamp.constants import CURRENT_STEP, FUTURE_STEPS, HISTORY_STEPS, TOTAL_STEPS
from decamp.data.batch import SceneBatch
from decamp.model.embedders import (
    LANE_FEATURES,
    TRAJECTORY_FEATURES,
    LanePointNet,
    TrajectoryFPN,
    agent_anchor,
    lane_anchor,
    masked_max_mean,
    trajectory_features,
)
from decamp.model.encoder import SceneEncoder, encoder_state
from decamp.model.forecast import MultiWorldForecaster, forecast_loss
from decamp.model.layers import (
    INIT_STD,
    INIT_TRUNCATION,
    Float32Linear,
    Linear,
    ReLU,
    init_weights,
    key_padding_bias,
    relu,
)
from decamp.model.pretrain import DecampPretrain, pretrain_losses
from decamp.params import load_params
from decamp.train.schedule import param_groups
from tests.batches import (
    ALL_ON,
    EARLIEST_ANCHOR_STEP,
    LANE_POINTS,
    MODES,
    NO_CURRENT_AGENT,
    NO_FUTURE_AGENT,
    SINGLE_STEP_AGENT,
    TINY_MODEL,
    UNMASKED_LANE,
    gt_batch,
    make_batch,
    pad_batch,
)
from tests.conftest import PARAMS_FILE

ALPHA = 2.0
SPATIAL_HEADS = (
    "spatial_decoder",
    "history_position_head",
    "future_position_head",
    "lane_position_head",
)
OVERFIT_PRETRAIN_STEPS = 120
OVERFIT_FORECAST_STEPS = 150
OVERFIT_HUBER_DELTA = 10.0
OVERFIT_PRETRAIN_LR = 1e-2
OVERFIT_FORECAST_LR = 3e-3
MOTION_HEADS = ("motion_decoder", "history_speed_head", "future_speed_head")


pytestmark = pytest.mark.usefixtures("one_thread")


def _pretrain(dropout: float = TINY_MODEL.dropout, seed: int = 0) -> DecampPretrain:
    torch.manual_seed(seed)
    return DecampPretrain(replace(TINY_MODEL, dropout=dropout), LANE_POINTS)


def _forecaster(dropout: float = TINY_MODEL.dropout, seed: int = 0) -> MultiWorldForecaster:
    torch.manual_seed(seed)
    return MultiWorldForecaster(replace(TINY_MODEL, dropout=dropout), MODES)


def _all_finite(out: dict[str, Tensor]) -> bool:
    return all(bool(torch.isfinite(v.float()).all()) for v in out.values())


# --------------------------------------------------------------------------- anchors, features


def test_agent_anchor_falls_back_to_last_valid_history_then_first_future() -> None:
    T = TOTAL_STEPS
    steps = torch.arange(T, dtype=torch.float32)
    position = torch.stack([steps.expand(4, T), torch.arange(4.0).view(4, 1).expand(4, T)], -1)
    heading = (0.01 * steps).expand(4, T)
    valid = torch.zeros(4, T, dtype=torch.bool)
    valid[0] = True  # observed at CURRENT_STEP
    valid[1, :40] = True  # last valid history step is 39
    valid[2, HISTORY_STEPS + 5 :] = True  # no history: first future step
    # row 3: never observed (padding) -> zeros
    anchor, psi = agent_anchor(position[None], heading[None], valid[None])
    expected_step = torch.tensor([CURRENT_STEP, 39, HISTORY_STEPS + 5, 0], dtype=torch.float32)
    expected_x = expected_step * torch.tensor([1.0, 1.0, 1.0, 0.0])
    assert torch.equal(anchor[0, :, 0], expected_x)
    assert torch.equal(anchor[0, :, 1], torch.tensor([0.0, 1.0, 2.0, 0.0]))
    assert torch.allclose(psi[0], 0.01 * expected_x)


@pytest.mark.parametrize(
    ("angle", "points"),
    [(0.0, 8), (math.pi / 2, 8), (-3 * math.pi / 4, 5)],
    ids=["east-even", "north-even", "south-west-odd"],
)
def test_lane_anchor_is_middle_segment(angle: float, points: int) -> None:
    s = torch.arange(points, dtype=torch.float32)
    direction = torch.tensor([math.cos(angle), math.sin(angle)])
    pts = torch.tensor([5.0, -2.0]) + s[:, None] * direction
    anchor, psi = lane_anchor(pts.view(1, 1, points, 2))
    lo = (points - 1) // 2
    assert torch.allclose(anchor[0, 0], pts[lo] + 0.5 * direction, atol=1e-6)
    assert math.isclose(float(psi[0, 0]), angle, abs_tol=1e-6)


def test_trajectory_features_by_hand() -> None:
    position = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 1.0], [6.0, 1.0]]).view(1, 1, 4, 2)
    heading = torch.tensor([0.0, 0.0, math.pi / 2, 0.0]).view(1, 1, 4)
    velocity = torch.full((1, 1, 4, 2), 2.0)
    valid = torch.tensor([True, False, True, True]).view(1, 1, 4)
    anchor = torch.tensor([3.0, 1.0]).view(1, 1, 2)
    channels = trajectory_features(position, heading, velocity, valid, anchor)[0, 0]
    assert channels.shape == (TRAJECTORY_FEATURES, 4)  # channel-first
    f = channels.T  # one row per step
    assert torch.equal(f[1], torch.zeros(TRAJECTORY_FEATURES))  # invalid step: all zero
    # step 2: rel (0, 0); previous step invalid -> no displacement; heading (cos, sin) = (0, 1)
    assert torch.allclose(f[2], torch.tensor([0, 0, 0, 0, 2, 2, 0, 1, 1.0]), atol=1e-6)
    # step 3: rel (3, 0); displacement from step 2 = (3, 0)
    assert torch.allclose(f[3], torch.tensor([3, 0, 3, 0, 2, 2, 1, 0, 1.0]), atol=1e-6)
    # a token starting at step 3 has no previous step; two views at once, the second empty
    views = torch.stack([valid, torch.zeros_like(valid)])
    both = trajectory_features(position, heading, velocity, views, anchor, token_starts=(3,))
    assert torch.allclose(both[0, 0, 0, :, 3], torch.tensor([3, 0, 0, 0, 2, 2, 1, 0, 1.0]))
    assert torch.equal(both[0, 0, 0, :, :3], channels[:, :3])
    assert not both[1].any()


def test_masked_max_mean_by_hand() -> None:
    x = torch.tensor([[[1.0, 5.0, -2.0]], [[7.0, 8.0, 9.0]]])  # (M, C, T)
    valid = torch.tensor([[True, False, True], [False, False, False]])
    pooled = masked_max_mean(x, valid)
    assert torch.equal(pooled, torch.tensor([[1.0, -0.5], [0.0, 0.0]]))


def test_key_padding_bias_never_masks_a_whole_row() -> None:
    valid = torch.tensor([[True, False, True], [False, False, False]])
    bias = key_padding_bias(valid)
    assert bias.shape == (2, 1, 1, 3)
    assert torch.equal(bias[0, 0, 0], torch.tensor([0.0, float("-inf"), 0.0]))
    assert torch.equal(bias[1, 0, 0], torch.zeros(3))


@pytest.mark.parametrize(
    ("embedder", "features"),
    [(TrajectoryFPN, TRAJECTORY_FEATURES), (LanePointNet, LANE_FEATURES)],
    ids=["fpn", "pointnet"],
)
def test_embedders_ignore_invalid_steps(embedder: type[nn.Module], features: int) -> None:
    """Junk at invalid steps changes nothing; a token with no valid step embeds to zero."""
    torch.manual_seed(0)
    model = embedder(features, 8, 16).eval()
    T = 11  # odd: exercises the FPN's padding of its stride-2 merges
    x = torch.randn(4, features, T)  # channel-first
    valid = torch.rand(4, T) < 0.6
    valid[0] = True
    valid[3] = False
    clean = x * valid.unsqueeze(1)
    junk = torch.where(valid.unsqueeze(1), x, 1e3 * torch.randn_like(x))
    with torch.no_grad():
        a, b = model(clean, valid), model(junk, valid)
    assert a.shape == (4, 16)
    assert torch.allclose(a, b, atol=1e-5)
    assert torch.equal(a[3], torch.zeros(16))


@pytest.mark.parametrize(
    ("embedder", "features"),
    [(TrajectoryFPN, TRAJECTORY_FEATURES), (LanePointNet, LANE_FEATURES)],
    ids=["fpn", "pointnet"],
)
def test_embedders_skip_their_guards_on_packed_tokens(
    embedder: type[nn.Module], features: int
) -> None:
    """On tokens that each have a valid step (packed ones), ``all_valid=True`` leaves out
    the guards of empty tokens: the same output and gradients, bit for bit, in fewer calls."""
    torch.manual_seed(0)
    model = embedder(features, 8, 16).train()
    x = torch.randn(5, features, 11)
    valid = torch.rand(5, 11) < 0.5
    valid[:, 4] = True  # every token has a valid step
    results, calls = [], []
    for all_valid in (False, True):
        model.zero_grad()
        with OpCounter() as counter:
            out = model(x * valid.unsqueeze(1), valid, all_valid=all_valid)
        out.square().sum().backward()
        results.append([out] + [p.grad for p in model.parameters()])
        calls.append(counter.total)
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)
    assert calls[1] < calls[0]


def test_relu_is_nn_relu_in_two_calls_fewer() -> None:
    """:func:`relu` (``threshold``) gives ``nn.ReLU``'s values (+0 for −0) and gradient;
    its forward and backward make no ``detach``."""
    x = torch.tensor([-2.0, -0.0, 0.0, 1.5, float("nan"), float("inf")], requires_grad=True)
    counts = {}
    grads = {}
    for name, fn in (("relu", F.relu), ("ours", relu)):
        x.grad = None
        with OpCounter() as counter:
            y = fn(x)
            (y * torch.arange(6.0)).nansum().backward()
        counts[name] = counter.total
        grads[name] = (y.detach(), x.grad)
    (y_ref, g_ref), (y, g) = grads["relu"], grads["ours"]
    assert torch.equal(y.nan_to_num(), y_ref.nan_to_num()) and torch.isnan(y[4])
    assert not torch.signbit(y[1])
    assert torch.equal(g.nan_to_num(), g_ref.nan_to_num())
    assert counts["ours"] == counts["relu"] - 2
    assert isinstance(ReLU()(x), Tensor)


# --------------------------------------------------------------------------- shapes


def test_pretrain_shapes_on_padded_batch_with_empty_views() -> None:
    batch = make_batch(batch_size=3)
    B, N, _, _ = batch.agent_position.shape
    L = batch.lane_points.shape[1]
    model = _pretrain()
    out = model(batch)
    S, D = 2 * N + L, TINY_MODEL.dim
    expected = {
        "regressed": (B, S, D),
        "target": (B, S, D),
        "target_valid": (B, S),
        "agent_anchor": (B, N, 2),
        "lane_anchor": (B, L, 2),
        "history_position": (B, N, HISTORY_STEPS, 2),
        "future_position": (B, N, FUTURE_STEPS, 2),
        "lane_position": (B, L, LANE_POINTS, 2),
        "history_speed": (B, N, HISTORY_STEPS),
        "future_speed": (B, N, FUTURE_STEPS),
    }
    assert {k: tuple(v.shape) for k, v in out.items()} == expected
    assert _all_finite(out)
    tv = out["target_valid"]
    assert not tv[:, SINGLE_STEP_AGENT].any()  # empty masked history view
    assert not tv[:, N + NO_FUTURE_AGENT].any()  # empty masked future view
    assert not tv[:, 2 * N + UNMASKED_LANE].any()  # lane with no masked point
    assert not tv[1:, N - 1].any() and not tv[1:, -1].any()  # padding rows
    losses = pretrain_losses(out, batch, ALPHA, **ALL_ON)
    assert set(losses) == {"loss", "align", "spatial", "motion", "target_std"}
    losses["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)


def test_forecaster_shapes_and_anchor_offsets() -> None:
    batch = make_batch(batch_size=3, masked=False)
    B, N, _, _ = batch.agent_position.shape
    model = _forecaster()
    out = model(batch)
    assert out["trajectory"].shape == (B, MODES, N, FUTURE_STEPS, 2)
    assert out["logits"].shape == (B, MODES)
    assert _all_finite(out)
    # the generator predicts offsets: zeroing its output leaves the anchor itself
    with torch.no_grad():
        model.generator.out.weight.zero_()
        model.generator.out.bias.zero_()
        still = model(batch)["trajectory"]
    expected = out["agent_anchor"].view(B, 1, N, 1, 2).expand_as(still)
    assert torch.equal(still, expected)
    losses = forecast_loss(out, batch, huber_delta=1.0)
    assert set(losses) == {"loss", "regression", "classification", "min_fde"}
    assert all(bool(torch.isfinite(v)) for v in losses.values())


def test_scene_encoder_alone() -> None:
    batch = make_batch(batch_size=2, masked=False)
    B, N, _, _ = batch.agent_position.shape
    L = batch.lane_points.shape[1]
    enc = SceneEncoder(TINY_MODEL).eval()
    scene = enc(batch)
    assert scene.tokens.shape == (B, N + L, TINY_MODEL.dim)
    assert torch.equal(scene.valid, torch.cat([batch.agent_present, batch.lane_present], 1))
    assert bool(torch.isfinite(scene.tokens).all())


# --------------------------------------------------------------------------- invariances


def test_padding_does_not_change_real_tokens() -> None:
    batch = make_batch(batch_size=2)
    padded = pad_batch(batch, extra_agents=3, extra_lanes=4)
    N, L = batch.agent_position.shape[1], batch.lane_points.shape[1]
    N2 = N + 3
    pre = _pretrain().eval()
    fore = _forecaster().eval()
    with torch.no_grad():
        a, b = pre(batch), pre(padded)
        fa, fb = fore(batch), fore(padded)
    tol: dict[str, Any] = {"atol": 1e-5, "rtol": 1e-5}
    # token order: N history, N future, L lanes (padded: N2, N2, L + 4)
    real = [
        (slice(0, N), slice(0, N)),
        (slice(N, 2 * N), slice(N2, N2 + N)),
        (slice(2 * N, 2 * N + L), slice(2 * N2, 2 * N2 + L)),
    ]
    for key in ("regressed", "target"):
        for sa, sb in real:
            assert torch.allclose(a[key][:, sa], b[key][:, sb], **tol), key
    for key in ("history_position", "future_position", "history_speed", "future_speed"):
        assert torch.allclose(a[key], b[key][:, :N], **tol), key
    assert torch.allclose(a["lane_position"], b["lane_position"][:, :L], **tol)
    assert torch.allclose(fa["trajectory"], fb["trajectory"][:, :, :N], **tol)
    assert torch.allclose(fa["logits"], fb["logits"], **tol)


def _perturbed(batch: SceneBatch, agent_steps: Tensor, lane_points: Tensor) -> SceneBatch:
    """Change position, velocity and heading at the given (B, N, T) agent steps and the
    (B, L, P) lane points."""
    g = torch.Generator().manual_seed(1)
    w = agent_steps.unsqueeze(-1)
    shape = batch.agent_position.shape
    return replace(
        batch,
        agent_position=batch.agent_position + w * torch.randn(shape, generator=g),
        agent_velocity=batch.agent_velocity + w * torch.randn(shape, generator=g),
        agent_heading=batch.agent_heading + agent_steps * 0.5,
        lane_points=batch.lane_points + lane_points.unsqueeze(-1) * 3.0,
    )


def _non_anchor(batch: SceneBatch) -> tuple[Tensor, Tensor]:
    """(B, N, T), (B, L, P) bool: steps/points that do not define any anchor."""
    B, N, T, _ = batch.agent_position.shape
    agent = torch.ones(B, N, T, dtype=torch.bool)
    agent[:, :, EARLIEST_ANCHOR_STEP:HISTORY_STEPS] = False  # current / fallback anchor steps
    P = batch.lane_points.shape[2]
    lane = torch.ones(batch.lane_points.shape[:3], dtype=torch.bool)
    lane[:, :, (P - 1) // 2 : (P - 1) // 2 + 2] = False  # middle segment = lane anchor
    return agent, lane


@pytest.mark.parametrize("view", ["masked", "visible"])
def test_views_do_not_leak(view: str) -> None:
    """E_v (and everything decoded from it) ignores masked steps; E_m ignores visible ones."""
    batch = make_batch(batch_size=2)
    assert batch.history_mask is not None and batch.future_mask is not None
    assert batch.lane_mask is not None
    hidden = torch.cat([batch.history_mask, batch.future_mask], dim=-1)
    agent_ok, lane_ok = _non_anchor(batch)
    if view == "masked":
        steps, points = hidden & agent_ok, batch.lane_mask & lane_ok
    else:
        steps = batch.agent_valid & ~hidden & agent_ok
        points = batch.lane_present.unsqueeze(-1) & ~batch.lane_mask & lane_ok
    assert steps.any() and points.any()
    other = _perturbed(batch, steps, points)
    model = _pretrain().eval()
    with torch.no_grad():
        a, b = model(batch), model(other)
    if view == "masked":  # everything but the target is a function of the visible view
        same = ["regressed", "history_position", "lane_position", "future_speed"]
        changed = "target"
    else:
        same, changed = ["target"], "regressed"
    for key in same:
        assert torch.allclose(a[key], b[key], atol=1e-5), key
    assert not torch.allclose(a[changed], b[changed], atol=1e-3)


# --------------------------------------------------------------------------- gradients, switches


def test_no_gradient_reaches_the_encoder_through_the_target() -> None:
    """The encoder runs twice per forward (E_v, E_m) but is back-propagated once; its
    gradient from L_a equals the one against a constant copy of E_m; and L_a alone still
    trains the encoder (through E_v → R_m)."""
    model = _pretrain().eval()  # eval: no dropout, so two forwards are identical
    counts = {"forward": 0, "backward": 0}
    block = model.encoder.transformer.blocks[0]
    block.register_forward_hook(lambda *_: counts.__setitem__("forward", counts["forward"] + 1))
    block.register_full_backward_hook(
        lambda *_: counts.__setitem__("backward", counts["backward"] + 1)
    )
    batch = make_batch()
    out = model(batch)
    assert not out["target"].requires_grad and out["target"].grad_fn is None
    losses = pretrain_losses(out, batch, ALPHA, alignment=True, spatial=False, motion=False)
    losses["loss"].backward()
    assert counts == {"forward": 2, "backward": 1}
    grads = {n: p.grad.clone() for n, p in model.encoder.named_parameters() if p.grad is not None}
    stack = model.encoder.transformer.named_parameters(prefix="transformer")
    assert all(bool(grads[n].abs().sum() > 0) for n, _ in stack)
    model.zero_grad()
    out = model(batch)
    const = out["target"].clone()
    w = out["target_valid"].float()
    ref = (F.mse_loss(out["regressed"], const, reduction="none").mean(-1) * w).sum() / w.sum()
    (ALPHA * ref).backward()
    for n, p in model.encoder.named_parameters():
        if n in grads:
            assert p.grad is not None and torch.allclose(p.grad, grads[n], atol=1e-7), n


@pytest.mark.parametrize(
    "switches",
    [
        {"alignment": False, "spatial": True, "motion": True},
        {"alignment": True, "spatial": False, "motion": True},
        {"alignment": True, "spatial": True, "motion": False},
        {"alignment": True, "spatial": False, "motion": False},
        {"alignment": False, "spatial": False, "motion": True},
    ],
    ids=["no-align", "no-spatial", "no-motion", "align-only", "motion-only"],
)
def test_component_switch_removes_its_term(switches: dict[str, bool]) -> None:
    model = _pretrain(dropout=0.0)
    batch = make_batch()
    out = model(batch, **switches)
    losses = pretrain_losses(out, batch, ALPHA, **switches)
    terms = {"align": "alignment", "spatial": "spatial", "motion": "motion"}
    for term, switch in terms.items():
        if switches[switch]:
            assert float(losses[term].detach()) > 0
        else:
            assert float(losses[term]) == 0.0
    expected = ALPHA * losses["align"] + losses["spatial"] + losses["motion"]
    assert torch.equal(losses["loss"], expected)
    assert ("target" in out) == switches["alignment"]
    losses["loss"].backward()
    for names, on in [(SPATIAL_HEADS, switches["spatial"]), (MOTION_HEADS, switches["motion"])]:
        for name in names:
            grads = [p.grad for p in getattr(model, name).parameters()]
            assert all((g is not None) == on for g in grads), name
    # the full-model losses agree term by term with the switched ones
    with torch.no_grad():
        full = pretrain_losses(model(batch), batch, ALPHA, **ALL_ON)
    for term, switch in terms.items():
        if switches[switch]:
            assert torch.allclose(full[term], losses[term].detach(), atol=1e-6), term


def test_switch_errors() -> None:
    model = _pretrain()
    batch = make_batch()
    out = model(batch, alignment=False, spatial=True, motion=False)
    with pytest.raises(ValueError, match="at least one"):
        pretrain_losses(out, batch, ALPHA, alignment=False, spatial=False, motion=False)
    with pytest.raises(ValueError, match=r"pretrain\.motion is on"):
        pretrain_losses(out, batch, ALPHA, alignment=False, spatial=True, motion=True)
    with pytest.raises(ValueError, match=r"batch\.history_mask"):
        model(replace(batch, history_mask=None))
    with pytest.raises(ValueError, match=r"transform\.lane_points"):
        DecampPretrain(TINY_MODEL, LANE_POINTS + 1)(batch)


# --------------------------------------------------------------------------- losses by hand


def test_pretrain_losses_by_hand() -> None:
    """Exact predictions except: one masked valid step off by (3, 4) → L1 mean 3.5 over its
    two coordinates; huge errors at visible steps and at a masked *invalid* step are ignored."""
    batch = make_batch(batch_size=1, agents=4, lanes=2)
    hm, fm, lm = batch.history_mask, batch.future_mask, batch.lane_mask
    assert hm is not None and fm is not None and lm is not None
    B, N, _, _ = batch.agent_position.shape
    anchor = torch.randn(B, N, 2)
    lane_anchor_ = torch.randn(B, 2, 2)
    hist = batch.agent_position[:, :, :HISTORY_STEPS] - anchor.unsqueeze(2)
    fut = batch.agent_position[:, :, HISTORY_STEPS:] - anchor.unsqueeze(2)
    lanes = batch.lane_points - lane_anchor_.unsqueeze(2)
    speed = torch.linalg.vector_norm(batch.agent_velocity, dim=-1)
    hist_pred = hist + 1e3 * (~hm).unsqueeze(-1)  # wrong at every visible step
    step = int(hm[0, 0].nonzero()[0])
    hist_pred[0, 0, step] += torch.tensor([3.0, 4.0])
    hm = hm.clone()
    invalid = int((~batch.agent_valid[0, NO_CURRENT_AGENT, :HISTORY_STEPS]).nonzero()[0])
    hm[0, NO_CURRENT_AGENT, invalid] = True  # masked but invalid: must not count
    hist_pred[0, NO_CURRENT_AGENT, invalid] += 1e3
    hist_speed = speed[:, :, :HISTORY_STEPS] + 2.0 * hm  # off by 2 at every masked step
    out = {
        "regressed": torch.ones(B, 2 * N + 2, 4),
        "target": torch.ones(B, 2 * N + 2, 4),
        "target_valid": torch.ones(B, 2 * N + 2, dtype=torch.bool),
        "agent_anchor": anchor,
        "lane_anchor": lane_anchor_,
        "history_position": hist_pred,
        "future_position": fut,
        "lane_position": lanes,
        "history_speed": hist_speed,
        "future_speed": speed[:, :, HISTORY_STEPS:],
    }
    batch = replace(batch, history_mask=hm)
    masked_valid = int((hm & batch.agent_valid[:, :, :HISTORY_STEPS]).sum())
    losses = pretrain_losses(out, batch, ALPHA, **ALL_ON)
    assert float(losses["align"]) == 0.0
    assert math.isclose(float(losses["spatial"]), 3.5 / masked_valid, rel_tol=1e-5)
    assert math.isclose(float(losses["motion"]), 2.0, rel_tol=1e-5)


def test_forecast_loss_by_hand() -> None:
    """World 1 is exact for the agents observed at the final step; world 0 is 1 m off
    everywhere but exact for agent 2, which has no final step (so it cannot pick k*)."""
    batch = gt_batch([True, True, False])
    gt = batch.agent_position[:, :, HISTORY_STEPS:]
    world0 = gt + torch.tensor([1.0, 0.0])
    world0[:, 2] = gt[:, 2]
    world1 = gt.clone()
    world1[:, 2] += 100.0
    logits = torch.tensor([[0.3, -0.2]])
    out = {"trajectory": torch.stack([world0, world1], dim=1), "logits": logits}
    losses = forecast_loss(out, batch, huber_delta=1.0)
    # k* = 1: regression = mean Huber over valid steps of all agents; agent 2 is 100 m off
    n_steps = int(batch.agent_valid[0, :, HISTORY_STEPS:].sum())
    off_steps = int(batch.agent_valid[0, 2, HISTORY_STEPS:].sum())
    huber_100 = 100.0 - 0.5  # delta * (|x| - delta / 2), on both coordinates
    expected_reg = off_steps * 2 * huber_100 / (2 * n_steps)
    assert math.isclose(float(losses["regression"]), expected_reg, rel_tol=1e-5)
    assert math.isclose(float(losses["classification"]), math.log1p(math.exp(0.5)), rel_tol=1e-5)
    assert float(losses["min_fde"]) == 0.0
    assert torch.equal(losses["loss"], losses["regression"] + losses["classification"])


def test_forecast_loss_skips_scenes_without_final_step() -> None:
    batch = gt_batch([False, False])
    gt = batch.agent_position[:, :, HISTORY_STEPS:]
    worlds = gt.unsqueeze(1).expand(1, 2, -1, -1, -1) + 5.0
    out = {"trajectory": worlds, "logits": torch.zeros(1, 2)}
    losses = forecast_loss(out, batch, huber_delta=1.0)
    assert float(losses["loss"]) == 0.0


# --------------------------------------------------------------------------- overfitting


def _overfit(
    model: nn.Module,
    loss_fn: Callable[..., dict[str, Tensor]],
    batch: SceneBatch,
    steps: int,
    lr: float,
) -> tuple[float, float]:
    opt = torch.optim.AdamW(param_groups(model, 0.0), lr=lr)
    first = last = math.nan
    for i in range(steps):
        opt.zero_grad()
        loss = loss_fn(model(batch), batch)["loss"]
        loss.backward()
        opt.step()
        if i == 0:
            first = float(loss.detach())
        last = float(loss.detach())
    return first, last


def test_pretrain_overfits_one_batch() -> None:
    torch.manual_seed(0)
    batch = make_batch(batch_size=2, agents=4, lanes=3)
    model = _pretrain(dropout=0.0)
    loss_fn = partial(pretrain_losses, alpha=ALPHA, **ALL_ON)
    first, last = _overfit(
        model, loss_fn, batch, steps=OVERFIT_PRETRAIN_STEPS, lr=OVERFIT_PRETRAIN_LR
    )
    assert last <= first / 10, (first, last)


def test_forecaster_overfits_one_batch() -> None:
    """Huber quadratic up to OVERFIT_HUBER_DELTA: with delta = 1 m the few large errors of
    the fast agents get capped gradients and a toy overfit can stall on a plateau."""
    torch.manual_seed(0)
    batch = make_batch(batch_size=2, agents=4, lanes=3, masked=False)
    model = _forecaster(dropout=0.0)
    loss_fn = partial(forecast_loss, huber_delta=OVERFIT_HUBER_DELTA)
    first, last = _overfit(
        model, loss_fn, batch, steps=OVERFIT_FORECAST_STEPS, lr=OVERFIT_FORECAST_LR
    )
    assert last <= first / 10, (first, last)


# --------------------------------------------------------------------------- state, init, groups


def test_encoder_state_loads_strictly_from_pretrain_into_forecaster() -> None:
    pre, fore = _pretrain(seed=1), _forecaster(seed=2)
    state = encoder_state(pre.state_dict())
    assert set(state) == set(fore.encoder.state_dict())
    fore.encoder.load_state_dict(state, strict=True)
    for key, value in fore.encoder.state_dict().items():
        assert torch.equal(value, state[key]), key
    ddp_style = {f"module.{k}": v for k, v in pre.state_dict().items()}
    assert set(encoder_state(ddp_style)) == set(state)
    with pytest.raises(KeyError, match="encoder"):
        encoder_state({"generator.out.weight": torch.zeros(1)})


def test_init_weights_rule() -> None:
    torch.manual_seed(0)
    model = DecampPretrain(TINY_MODEL, LANE_POINTS)
    bound = INIT_TRUNCATION * INIT_STD
    for module in model.modules():
        if isinstance(module, nn.Linear):
            fan_out, fan_in = module.weight.shape
            # xavier uniform: U(-a, a), a = sqrt(6 / (fan_in + fan_out))
            limit = math.sqrt(6.0 / (fan_in + fan_out))
            assert float(module.weight.detach().abs().max()) <= limit
            # uniform over (-a, a): its std is a / sqrt(3)
            std = float(module.weight.detach().std())
            assert std == pytest.approx(limit / math.sqrt(3), rel=0.5)
            if module.bias is not None:
                assert torch.equal(module.bias, torch.zeros_like(module.bias))
        if isinstance(module, nn.Conv1d):  # the Linear over the kernel's steps it computes
            out, width, kernel = module.weight.shape
            limit = math.sqrt(6.0 / (kernel * width + out))
            assert float(module.weight.detach().abs().max()) <= limit
            assert module.bias is not None and not module.bias.any()
        if isinstance(module, nn.Embedding):
            assert float(module.weight.detach().abs().max()) <= bound
        if isinstance(module, nn.LayerNorm):
            assert torch.equal(module.weight, torch.ones_like(module.weight))
    assert float(model.mask_query.detach().abs().max()) <= bound
    lin = nn.Linear(3, 4)
    init_weights(lin)
    assert torch.equal(lin.bias, torch.zeros(4))


def test_trajectory_embedder_keeps_agents_apart_at_init() -> None:
    """Xavier keeps the FPN's signal before its LayerNorm at the input's scale, so the agents
    stay apart (docs/findings.md: a trunc-normal std 0.02 shrank it by orders of magnitude,
    and a learned bias then made every agent alike)."""
    torch.manual_seed(0)
    batch = make_batch(batch_size=4, masked=False)
    valid = batch.agent_valid[:, :, :HISTORY_STEPS] & batch.agent_present.unsqueeze(-1)
    feats = trajectory_features(
        batch.agent_position[:, :, :HISTORY_STEPS],
        batch.agent_heading[:, :, :HISTORY_STEPS],
        batch.agent_velocity[:, :, :HISTORY_STEPS],
        valid,
        batch.agent_position[:, :, CURRENT_STEP],
    )
    rows = valid.any(-1)
    pre_norm: list[Tensor] = []
    torch.manual_seed(0)
    fpn = SceneEncoder(TINY_MODEL).trajectory
    with torch.no_grad():  # the FPN's forward up to its LayerNorm
        fpn.out.register_forward_hook(lambda m, i, o: pre_norm.append(o))
        fpn(feats[rows], valid[rows])
    assert float(pre_norm[0].std(dim=0).mean()) > 0.1


# --------------------------------------------------------------------------- benchmark helpers


def test_benchmark_helpers_report_timings() -> None:
    batch = make_batch(batch_size=2, agents=5, lanes=4, lane_points=LANE_POINTS, seed=3)
    model = _pretrain()
    opt = torch.optim.AdamW(param_groups(model, 0.01), lr=1e-3)

    def loss_fn(m: nn.Module, b: SceneBatch) -> dict[str, Tensor]:
        return pretrain_losses(m(b), b, ALPHA, **ALL_ON)

    threads = torch.get_num_threads()
    res = benchmark_step(model, loss_fn, batch, opt, steps=2, warmup=1, threads=1)
    assert torch.get_num_threads() == threads
    assert res["samples_per_s"] > 0 and len(res["step_s_all"]) == 2
    assert res["batch_size"] == 2 and res["peak_memory_mb"] > 0
    inf = benchmark_inference(_forecaster(), batch, steps=3, warmup=1, threads=1)
    assert inf["latency_ms"] > 0 and len(inf["latency_ms_all"]) == 3
    calls = res["calls"]
    assert calls["model"] == calls["forward"] + calls["backward"] > 0
    assert res["ops_per_step"] == calls["model"] + calls["optimizer"]
    assert calls["model_share"] + calls["optimizer_share"] == pytest.approx(1.0)


def test_step_calls_split_the_step_by_phase() -> None:
    """A Linear's forward on a 2-D input is ``t`` + ``addmm``, then the loss's ``pow`` and
    ``sum``; a foreach AdamW's step costs fewer calls than the per-tensor loop's."""
    torch.manual_seed(0)
    model = nn.Linear(4, 3)
    x = torch.randn(5, 4)

    def loss_fn(m: nn.Module, b: Any) -> Tensor:
        return m(b).square().sum()

    counts = {}
    for foreach in (True, False):
        opt = torch.optim.AdamW(model.parameters(), foreach=foreach)
        count_step_calls(model, loss_fn, x, opt)  # its state made
        counts[foreach] = count_step_calls(model, loss_fn, x, opt)
    calls = counts[True]
    assert calls.forward == 4
    assert dict(calls.top_forward) == {"t": 1, "addmm": 1, "pow": 1, "sum": 1}
    assert calls.backward > 0 and calls.model == calls.forward + calls.backward
    assert counts[False].forward == 4 and counts[False].backward == calls.backward
    assert calls.optimizer < counts[False].optimizer


def _linear_pair(bias: bool) -> tuple[nn.Linear, Linear]:
    """An ``nn.Linear`` and a :class:`Linear` with the same weights."""
    torch.manual_seed(0)
    reference = nn.Linear(6, 5, bias=bias)
    ours = Linear(6, 5, bias=bias)
    ours.load_state_dict(reference.state_dict())
    return reference, ours


def _forward_backward(
    layer: nn.Module, x: Tensor, autocast: bool = False
) -> tuple[Tensor, list[Tensor | None]]:
    """The layer's output on ``x`` and the gradients of a fixed loss of it (x's, then the
    parameters')."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        y = layer(x)
    (y.float() * torch.linspace(-1.0, 1.0, y.numel()).view(y.shape)).sum().backward()
    grads = [x.grad] + [p.grad for p in layer.parameters()]
    return y, grads


@pytest.mark.parametrize("lead", [(7,), (3, 4), (2, 3, 4)])
@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("input_grad", [True, False])
@pytest.mark.parametrize("autocast", [False, True])
def test_linear_gives_nn_linear_s_values_and_gradients(
    lead: tuple[int, ...], bias: bool, input_grad: bool, autocast: bool
) -> None:
    """Same output, same dtypes and the same gradients as ``nn.Linear`` (bit for bit on the
    CPUs measured; compared here to float rounding), with and without bf16 autocast."""
    reference, ours = _linear_pair(bias)
    x = torch.randn(*lead, 6)
    got, expected = (
        _forward_backward(layer, x.clone().requires_grad_(input_grad), autocast)
        for layer in (ours, reference)
    )
    assert got[0].dtype == expected[0].dtype
    torch.testing.assert_close(got[0], expected[0])
    for g, e in zip(got[1], expected[1], strict=True):
        assert (g is None) == (e is None)
        if g is not None and e is not None:
            assert g.dtype == e.dtype and g.shape == e.shape
            torch.testing.assert_close(g, e)


@pytest.mark.parametrize("lead", [(7,), (2, 3)])
def test_linear_step_has_five_calls_fewer(lead: tuple[int, ...]) -> None:
    """Its backward transposes once (``addmm``'s transposes four times), and a 3-D input's
    gradient takes one ``view`` fewer; its forward reuses the weight's transposed view from
    the step before (one ``t`` fewer), which sees the optimizer's in-place update."""
    counts = {}
    for name, layer in zip(("reference", "ours"), _linear_pair(True), strict=True):
        opt = torch.optim.AdamW(layer.parameters(), foreach=True)
        x = torch.randn(*lead, 6, requires_grad=True)

        def loss_fn(m: nn.Module, b: Any) -> Tensor:
            return m(b).square().sum()

        count_step_calls(layer, loss_fn, x, opt)  # the first step makes the view
        counts[name] = count_step_calls(layer, loss_fn, x, opt)
    assert counts["ours"].forward == counts["reference"].forward - 1
    assert "t" not in dict(counts["ours"].top_forward)
    assert counts["ours"].backward == counts["reference"].backward - 4
    assert dict(counts["ours"].top_backward)["t"] == 1 < dict(counts["reference"].top_backward)["t"]


def test_linear_s_kept_transpose_follows_the_weight() -> None:
    """The kept ``weight.t()`` is the weight's own storage: after an in-place update it
    gives the updated output, and after the weight is replaced (``.data =``, a dtype
    change) it is made again; no gradient reaches it."""
    reference, ours = _linear_pair(True)
    x = torch.randn(4, 6, requires_grad=True)
    ours(x).sum().backward()
    kept = ours.weight_t()
    assert kept is not None and kept.data_ptr() == ours.weight.data_ptr()
    assert not kept.requires_grad
    with torch.no_grad():
        for layer in (reference, ours):
            layer.weight.mul_(-0.5)  # the optimizer's kind of update: in place
    assert ours.weight_t() is kept
    assert torch.equal(ours(x), reference(x))
    with torch.no_grad():
        for layer in (reference, ours):
            layer.weight.data = layer.weight.data.clone() + 1.0  # new storage
    assert ours.weight_t() is not kept
    assert torch.equal(ours(x), reference(x))
    ours.double()
    assert ours(x.double()).dtype == torch.float64
    assert torch.equal(ours(x.double()), reference.double()(x.double()))


def test_linear_without_gradients_is_f_linear() -> None:
    """Under no_grad (evaluation) :class:`Linear` is ``F.linear`` itself, and
    :class:`Float32Linear` returns float32 under autocast."""
    _, ours = _linear_pair(True)
    x = torch.randn(3, 6)
    with torch.no_grad():
        assert torch.equal(ours(x), F.linear(x, ours.weight, ours.bias))
    head = Float32Linear(6, 2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert head(x.bfloat16().requires_grad_()).dtype == torch.float32


def test_pretrain_with_whole_tokens_masked_is_finite() -> None:
    """mask.span=token: a future token masked whole has an empty visible view, a history
    token keeps only its current step; the losses and gradients stay finite."""
    batch = make_batch(batch_size=2)
    valid = batch.agent_valid & batch.agent_present.unsqueeze(-1)
    history_mask = valid[:, :, :HISTORY_STEPS].clone()
    history_mask[:, :, CURRENT_STEP] = False
    history_mask[:, 1:] = False  # agent 0: the whole history but its current step
    future_mask = valid[:, :, HISTORY_STEPS:].clone()
    future_mask[:, ::2] = False  # odd agents: the whole future
    assert batch.lane_mask is not None
    lane_mask = batch.lane_present.unsqueeze(-1).expand_as(batch.lane_mask).clone()
    lane_mask[:, 1:] = False  # lane 0 whole
    batch = replace(batch, history_mask=history_mask, future_mask=future_mask, lane_mask=lane_mask)
    model = _pretrain()
    out = model(batch)
    losses = pretrain_losses(out, batch, alpha=ALPHA, **ALL_ON)
    losses["loss"].backward()
    assert _all_finite(losses)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# --- the GPU path: loader-made packing, unused parameters, bf16 ------------------------------


def _store_batch(synthetic_stores: dict[str, Path], masks: bool, count: int = 6) -> SceneBatch:
    from decamp.data.dataset import SceneDataset

    ds = SceneDataset(synthetic_stores["train"], synthetic_stores["masks"] if masks else None)
    return ds.__getitems__(list(range(count)))


def test_loader_packing_gives_the_outputs_of_the_model_s_own(
    synthetic_stores: dict[str, Path],
) -> None:
    """The packing indices the loader computes give the very outputs of the model's own
    ``nonzero`` packing (pre-training's six views, fine-tuning's two), bit for bit."""
    torch.manual_seed(0)
    pre = DecampPretrain(TINY_MODEL, 20).eval()
    fore = MultiWorldForecaster(TINY_MODEL, MODES).eval()
    masked = _store_batch(synthetic_stores, masks=True)
    plain = _store_batch(synthetic_stores, masks=False)
    assert masked.rows is not None and plain.rows is not None
    with torch.no_grad():
        for model, batch in ((pre, masked), (fore, plain)):
            a = model(batch)
            b = model(replace(batch, rows=None))
            for key in a:
                assert torch.equal(a[key], b[key]), key


def _grads(model: nn.Module, loss: Tensor) -> set[str]:
    loss.backward()
    return {n for n, p in model.named_parameters() if p.requires_grad and p.grad is None}


@pytest.mark.parametrize(
    ("switches", "unused_prefixes"),
    [
        pytest.param(ALL_ON, set(), id="all-on"),
        pytest.param(
            {"alignment": True, "spatial": False, "motion": True},
            {
                "spatial_decoder",
                "history_position_head",
                "future_position_head",
                "lane_position_head",
            },
            id="no-spatial",
        ),
        pytest.param(
            {"alignment": True, "spatial": True, "motion": False},
            {"motion_decoder", "history_speed_head", "future_speed_head"},
            id="no-motion",
        ),
        pytest.param({"alignment": False, "spatial": True, "motion": True}, set(), id="no-align"),
    ],
)
def test_only_a_switched_off_decoder_leaves_parameters_without_gradient(
    switches: dict[str, bool], unused_prefixes: set[str]
) -> None:
    """DDP's ``find_unused_parameters`` (a graph traversal every step) is needed exactly when
    a decoder term is off: then that decoder and its heads get no gradient, otherwise every
    parameter does (the pre-training task asks for it on the same rule)."""
    from decamp.train.tasks import PretrainTask

    torch.manual_seed(0)
    model = DecampPretrain(TINY_MODEL, LANE_POINTS)
    batch = make_batch(batch_size=2)
    loss = pretrain_losses(model(batch, **switches), batch, 2.0, **switches)["loss"]
    unused = _grads(model, loss)
    assert {n.split(".")[0] for n in unused} == unused_prefixes
    needs = not (switches["spatial"] and switches["motion"])
    assert bool(unused) == needs
    task = PretrainTask.__new__(PretrainTask)
    task.params = load_params(
        PARAMS_FILE, [f"pretrain.{k}={str(v).lower()}" for k, v in switches.items()]
    )
    assert task.unused_parameters() == needs


def test_every_forecaster_parameter_gets_a_gradient() -> None:
    torch.manual_seed(0)
    model = MultiWorldForecaster(TINY_MODEL, MODES)
    batch = make_batch(batch_size=2)
    assert _grads(model, forecast_loss(model(batch), batch, 1.0)["loss"]) == set()


def test_bf16_forward_of_the_paper_sized_model_agrees_with_fp32(
    synthetic_stores: dict[str, Path],
) -> None:
    """``train.precision: bf16`` on the paper's model size (CPU autocast, the GPU's dtype):
    the worlds agree with fp32 to 0.05 m and the scores to 0.05 (measured: 0.015 m and 0.005
    at init), the reconstructions (metres, m/s) to 0.05, because the layers that read or
    write metres stay fp32 (trajectory FPN stem, lane PointNet's first layer, the anchor PE's
    first layer, every regression head)."""
    from decamp.presets import preset_params

    p = preset_params("paper", PARAMS_FILE)
    torch.manual_seed(0)
    fore = MultiWorldForecaster.from_params(p.model, p.finetune).eval()
    pre = DecampPretrain(p.model, 20).eval()
    plain, masked = (
        _store_batch(synthetic_stores, False, 8),
        _store_batch(synthetic_stores, True, 8),
    )
    with torch.no_grad():
        a = fore(plain)
        x = pre(masked)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            b = fore(plain)
            y = pre(masked)
    assert b["trajectory"].dtype == torch.float32
    worlds = (a["trajectory"] - b["trajectory"]).abs().max()
    assert float(worlds) < 0.05
    assert float((a["logits"] - b["logits"].float()).abs().max()) < 0.05
    for key in ("history_position", "future_position", "lane_position", "history_speed"):
        assert y[key].dtype == torch.float32, key
        assert float((x[key] - y[key]).abs().max()) < 0.05, key
