"""The measured levers of pre-training and fine-tuning: the alignment target's
normalisation, representation health and the collapse guard, the winner rule, the agent
sets, the offsets, the score levers and the encoder's lr scale."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from decamp.constants import HISTORY_STEPS
from decamp.model.encoder import SceneEncoder
from decamp.model.forecast import ContextNorm, MultiWorldForecaster, forecast_loss
from decamp.model.health import effective_rank, token_std
from decamp.model.pretrain import DecampPretrain, normalise_target
from decamp.params import from_stored, load_params
from decamp.train.schedule import param_groups
from decamp.train.tasks import CollapseError, FinetuneTask, PretrainTask
from tests.batches import LANE_POINTS, MODES, TINY_MODEL, gt_batch, make_batch
from tests.conftest import PARAMS_FILE

pytestmark = pytest.mark.usefixtures("one_thread")


# --------------------------------------------------------------------------- health


def test_token_std_and_effective_rank_by_hand() -> None:
    same = torch.ones(10, 4)
    assert float(token_std(same)) == 0.0
    line = torch.arange(10.0).view(10, 1) * torch.tensor([[1.0, 2.0, 0.0, -1.0]])
    assert math.isclose(float(effective_rank(line)), 1.0, rel_tol=1e-5)
    # four orthogonal directions of equal spread: rank 4
    basis = torch.cat([torch.eye(4), -torch.eye(4)])
    assert math.isclose(float(effective_rank(basis)), 4.0, rel_tol=1e-5)
    # std over tokens, averaged over features: feature 0 is ±1 (std 1), the others 0
    two = torch.tensor([[1.0, 0.0], [-1.0, 0.0]])
    assert math.isclose(float(token_std(two)), 0.5)
    assert float(token_std(torch.ones(1, 3))) == 0.0


# --------------------------------------------------------------------------- alignment target


@pytest.mark.parametrize("how", ["none", "layer", "instance"])
def test_normalise_target(how: str) -> None:
    torch.manual_seed(0)
    target = 3.0 + 2.0 * torch.randn(2, 7, 5)
    valid = torch.ones(2, 7, dtype=torch.bool)
    valid[1, 5:] = False
    out = normalise_target(target, valid, how)
    if how == "none":
        assert torch.equal(out, target)
    elif how == "layer":
        assert torch.allclose(out.mean(-1), torch.zeros(2, 7), atol=1e-5)
        assert torch.allclose(out.std(-1, correction=0), torch.ones(2, 7), atol=1e-3)
    else:  # every feature over the scene's valid tokens: mean 0, std 1
        for b in range(2):
            rows = out[b][valid[b]]
            assert torch.allclose(rows.mean(0), torch.zeros(5), atol=1e-5)
            assert torch.allclose(rows.std(0, correction=0), torch.ones(5), atol=1e-3)
        # invalid tokens do not move the statistics of the valid ones
        moved = target.clone()
        moved[1, 5:] += 1000.0
        again = normalise_target(moved, valid, how)
        assert torch.allclose(again[1, :5], out[1, :5], atol=1e-5)


def test_instance_norm_makes_a_collapsed_prediction_costly() -> None:
    """The constant prediction that the literal MSE pays little for (every token alike)
    costs about 1 per feature once the target is normalised over the tokens."""
    torch.manual_seed(0)
    target = 0.1 * torch.randn(1, 50, 8) + 5.0  # a nearly collapsed target
    valid = torch.ones(1, 50, dtype=torch.bool)
    constant = target.mean(1, keepdim=True).expand_as(target)
    literal = float((constant - normalise_target(target, valid, "none")).square().mean())
    inst_goal = normalise_target(target, valid, "instance")
    instance = float((inst_goal.mean(1, keepdim=True) - inst_goal).square().mean())
    assert literal < 0.02
    assert math.isclose(instance, 1.0, rel_tol=1e-2)


def _pre(seed: int = 0) -> DecampPretrain:
    torch.manual_seed(seed)
    return DecampPretrain(replace(TINY_MODEL, dropout=0.0), LANE_POINTS)


# --------------------------------------------------------------------------- collapse guard


def _pretrain_task(params, **pretrain: object) -> PretrainTask:
    p = replace(params.pretrain, **pretrain)
    return PretrainTask(
        train_set=None,  # type: ignore[arg-type]  # the hooks never read the data
        val_set=None,
        scenes=None,
        train=p,
        val_batch=1,
        params=replace(params, model=TINY_MODEL, pretrain=p),
        health_batch=make_batch(batch_size=2, masked=False),
    )


def test_collapse_guard_stops_a_run_and_says_why(params) -> None:
    task = _pretrain_task(params, alignment=True, min_target_std=0.05)
    model = _pre().eval()
    task.init_health = {
        "health/token_std": 0.8,
        "health/effective_rank": 10.0,
        "health/agent_token_std": 0.5,
    }
    healthy = task.epoch_end(model, 3, {"train/epoch/target_std": 0.4}, torch.device("cpu"))
    assert set(healthy) == {
        "health/token_std",
        "health/token_std_ratio",
        "health/effective_rank",
        "health/token_std_init",
        "health/effective_rank_init",
        "health/agent_token_std",
        "health/agent_token_std_ratio",
        "health/agent_token_std_init",
    }
    assert healthy["health/token_std_ratio"] == pytest.approx(healthy["health/token_std"] / 0.8)
    assert healthy["health/agent_token_std_ratio"] == pytest.approx(
        healthy["health/agent_token_std"] / 0.5
    )
    with pytest.raises(CollapseError, match=r"epoch 3.*0\.0100.*min_target_std=0\.05"):
        task.epoch_end(model, 3, {"train/epoch/target_std": 0.01}, torch.device("cpu"))
    off = _pretrain_task(params, alignment=True, min_target_std=0.0)
    off.epoch_end(model, 3, {"train/epoch/target_std": 0.01}, torch.device("cpu"))


def test_collapsed_encoder_has_no_health(params) -> None:
    """An encoder whose output is constant (last LayerNorm scaled to 0) reads as collapsed."""
    task = _pretrain_task(params)
    model = _pre().eval()
    alive = task.epoch_end(model, 1, {}, torch.device("cpu"))
    with torch.no_grad():
        model.encoder.transformer.norm.weight.zero_()
    dead = task.epoch_end(model, 1, {}, torch.device("cpu"))
    assert alive["health/token_std"] > 0.3
    assert dead["health/token_std"] < 1e-3
    assert alive["health/agent_token_std"] > 0.3
    assert dead["health/agent_token_std"] < 1e-3


def test_agent_collapse_shows_in_the_agent_std_not_in_the_all_token_std(params) -> None:
    """Agents all on one vector, lanes apart from them: the all-token std stays up (the
    agent/lane split), the agent-token std reads 0."""
    task = _pretrain_task(params)
    model = _pre().eval()
    batch = task.health_batch
    assert batch is not None
    N = batch.agent_position.shape[1]
    D = model.encoder.dim
    agent_vec, lane_vec = torch.full((D,), 1.0), torch.full((D,), -1.0)

    def collapsed(self: object, b: object) -> object:
        real = SceneEncoder.forward(model.encoder, b)  # type: ignore[arg-type]
        tokens = real.tokens.clone()
        tokens[:, :N] = agent_vec
        tokens[:, N:] = lane_vec + 0.1 * torch.randn_like(tokens[:, N:])
        return replace(real, tokens=tokens)

    model.encoder.forward = collapsed.__get__(model.encoder)  # type: ignore[method-assign]
    health = task.epoch_end(model, 1, {}, torch.device("cpu"))
    assert health["health/token_std"] > 0.5
    assert health["health/agent_token_std"] == pytest.approx(0.0, abs=1e-6)


# --------------------------------------------------------------------------- fine-tuning


def test_world_score_input_reads_the_worlds() -> None:
    """The world scores change with the generator (they read its worlds), but the
    classification trains the score head only: no gradient of it reaches the generator."""
    batch = make_batch(batch_size=2, masked=False)
    torch.manual_seed(0)
    model = MultiWorldForecaster(replace(TINY_MODEL, dropout=0.0), MODES, score_input="world")
    out = model(batch)
    assert out["logits"].shape == (2, MODES)
    losses = forecast_loss(out, batch, huber_delta=1.0)
    model.zero_grad()
    losses["classification"].backward()
    assert float(model.score_head.fc1.weight.grad.abs().sum()) > 0
    assert model.generator.hidden.weight.grad is None
    with torch.no_grad():
        model.generator.hidden.weight.mul_(2.0)
    assert not torch.allclose(model(batch)["logits"], out["logits"].detach())


def test_world_prior_adds_a_log_prior_per_world() -> None:
    """With the score head's output layer zeroed, the world probabilities are the softmax of
    the prior alone: (ln 3, 0, 0, ...) gives world 0 three times the weight of any other."""
    batch = make_batch(batch_size=2, masked=False)
    plain = MultiWorldForecaster(TINY_MODEL, MODES)
    assert plain.world_prior is None
    model = MultiWorldForecaster(TINY_MODEL, MODES, world_prior=True).eval()
    assert model.world_prior is not None and torch.equal(model.world_prior, torch.zeros(MODES))
    with torch.no_grad():
        model.score_head.fc2.weight.zero_()
        model.score_head.fc2.bias.zero_()
        model.world_prior[0] = math.log(3.0)
    prob = torch.softmax(model(batch)["logits"], dim=-1)
    expected = torch.tensor([3.0] + [1.0] * (MODES - 1)) / (MODES + 2)
    assert torch.allclose(prob, expected.expand_as(prob), atol=1e-6)


def test_context_norm_standardises_over_the_batch_by_hand() -> None:
    """Two scenes' contexts (10, 1) and (12, 3): each feature comes out as (−1, +1) in
    training (mean 11 / 2, spread 1); eval and a one-scene training batch use the running
    statistics instead (after one update: momentum 0.1 of the way from (0, 1))."""
    norm = ContextNorm(2).train()
    x = torch.tensor([[10.0, 1.0], [12.0, 3.0]])
    assert torch.allclose(norm(x), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]), atol=1e-4)
    mean = 0.1 * torch.tensor([11.0, 2.0])
    var = 0.9 + 0.1 * torch.tensor([2.0, 2.0])  # the unbiased batch variance
    assert torch.allclose(norm.running_mean, mean) and torch.allclose(norm.running_var, var)
    running = (x[:1] - mean) / torch.sqrt(var + norm.eps)
    assert torch.allclose(norm(x[:1]), running)  # one scene in training: running statistics
    assert torch.allclose(norm.eval()(x[:1]), running)


def test_score_norm_switches_the_context_norm_on() -> None:
    """``score_norm="batch"`` adds the BatchNorm (its running statistics are model state),
    the default adds nothing, and a model file without the key was trained without it."""
    batch = make_batch(batch_size=3, masked=False)
    plain = MultiWorldForecaster(TINY_MODEL, MODES)
    assert plain.context_norm is None
    assert not any(k.startswith("context_norm") for k in plain.state_dict())
    model = MultiWorldForecaster(TINY_MODEL, MODES, score_norm="batch").train()
    assert {"context_norm.running_mean", "context_norm.running_var"} <= set(model.state_dict())
    out = model(batch)
    assert out["logits"].shape == (3, MODES) and bool(torch.isfinite(out["logits"]).all())
    assert float(model.context_norm.running_mean.abs().sum()) > 0  # type: ignore[union-attr]
    assert model.eval()(batch)["logits"].shape == (3, MODES)
    stored = load_params(PARAMS_FILE).to_dict()
    del stored["finetune"]["score_norm"]
    assert from_stored(stored).finetune.score_norm == "none"


def _two_worlds(world0, world1):
    return {"trajectory": torch.stack([world0, world1], dim=1), "logits": torch.zeros(1, 2)}


def test_winner_ade_and_fde_disagree_by_hand() -> None:
    """World 0 is exact until the last step, then 10 m off; world 1 is 1 m off everywhere:
    FDE picks world 1, ADE picks world 0."""
    batch = gt_batch([True, True])
    gt = batch.agent_position[:, :, HISTORY_STEPS:]
    world0 = gt.clone()
    world0[:, :, -1] += torch.tensor([10.0, 0.0])
    world1 = gt + torch.tensor([0.0, 1.0])
    out = _two_worlds(world0, world1)
    fde = forecast_loss(out, batch, 1.0, winner="fde")
    ade = forecast_loss(out, batch, 1.0, winner="ade")
    T = gt.shape[2]
    # Huber (delta 1) per coordinate, averaged over the two: world 1 is 0.5·1² on y at every
    # step; world 0 is 10 − 0.5 on x at the last step only
    assert math.isclose(float(fde["regression"]), 0.5 / 2, rel_tol=1e-5)
    assert math.isclose(float(ade["regression"]), (10.0 - 0.5) / 2 / T, rel_tol=1e-5)


def _scored_and_fragment_worlds():
    """Agent 0 is scored, agent 1 is not. World 0 is exact for agent 0 and 5 m off for
    agent 1; world 1 the other way round, 3 m off for agent 0."""
    batch = gt_batch([True, True])
    category = batch.agent_category.clone()
    category[0] = torch.tensor([2, 0])  # SCORED_TRACK, TRACK_FRAGMENT
    batch = replace(batch, agent_category=category)
    gt = batch.agent_position[:, :, HISTORY_STEPS:]
    world0, world1 = gt.clone(), gt.clone()
    world0[:, 1] += torch.tensor([5.0, 0.0])
    world1[:, 0] += torch.tensor([3.0, 0.0])
    return batch, _two_worlds(world0, world1)


def test_winner_and_regression_agent_sets_by_hand() -> None:
    """The worlds of :func:`_scored_and_fragment_worlds`."""
    batch, out = _scored_and_fragment_worlds()
    # all agents: mean FDE 2.5 vs 1.5 -> world 1; scored only: 0 vs 3 -> world 0
    by_all = forecast_loss(out, batch, 1.0, winner_agents="all")
    by_scored = forecast_loss(out, batch, 1.0, winner_agents="scored")
    huber_3, huber_5 = 3.0 - 0.5, 5.0 - 0.5
    # regression over both agents' valid steps (equal counts): one agent off on x only
    assert float(by_all["regression"]) == pytest.approx(huber_3 / 2 / 2, rel=1e-5)
    assert float(by_scored["regression"]) == pytest.approx(huber_5 / 2 / 2, rel=1e-5)
    only_scored = forecast_loss(out, batch, 1.0, winner_agents="scored", regress_agents="scored")
    assert float(only_scored["regression"]) == 0.0


def test_score_target_metric_scores_the_metric_world_by_hand() -> None:
    """The worlds of :func:`_scored_and_fragment_worlds`: the regression's k* over all
    agents is world 1, AV2's metric world (least FDE over the scored agent) is world 0. With
    logits (ln 3, 0) the cross-entropy is −ln(1/4) against world 1 and −ln(3/4) against
    world 0; the regression stays that of world 1 either way."""
    batch, out = _scored_and_fragment_worlds()
    out["logits"] = torch.tensor([[math.log(3.0), 0.0]])
    paper = forecast_loss(out, batch, 1.0, winner_agents="all", score_target="winner")
    metric = forecast_loss(out, batch, 1.0, winner_agents="all", score_target="metric")
    assert float(paper["classification"]) == pytest.approx(-math.log(0.25), rel=1e-5)
    assert float(metric["classification"]) == pytest.approx(-math.log(0.75), rel=1e-5)
    assert float(metric["regression"]) == pytest.approx(float(paper["regression"]), rel=1e-6)


def test_param_groups_with_lr_scales() -> None:
    model = MultiWorldForecaster(TINY_MODEL, MODES)
    groups = param_groups(
        model,
        0.01,
        lr=1e-3,
        lr_scale=lambda n: 0.1 if n.startswith("encoder.") else 1.0,
    )
    names = {g["name"]: g for g in groups}
    assert set(names) == {"decay", "no_decay", "decay@0.1", "no_decay@0.1"}
    assert names["decay@0.1"]["lr"] == pytest.approx(1e-4)
    assert names["no_decay"]["weight_decay"] == 0.0
    assert sum(len(g["params"]) for g in groups) == len(list(model.parameters()))
    enc = {id(p) for p in model.encoder.parameters()}
    assert all(id(p) in enc for p in names["decay@0.1"]["params"])
    # without scales: the two plain groups, no lr key
    plain = param_groups(model, 0.01)
    assert [g["name"] for g in plain] == ["decay", "no_decay"]
    assert all("lr" not in g for g in plain)


def test_finetune_task_lr_scale_is_the_encoder_s_on_a_pre_trained_encoder(params) -> None:
    task = FinetuneTask.__new__(FinetuneTask)
    task.params = replace(
        params, model=TINY_MODEL, finetune=replace(params.finetune, encoder_lr_scale=0.5)
    )
    task.pretrained = Path("pretrain.pt")
    model = MultiWorldForecaster(TINY_MODEL, MODES)
    scales = {n: task.lr_scale(n) for n, _ in model.named_parameters()}
    assert scales["score_head.fc1.weight"] == 1.0 and scales["mode_embedding"] == 1.0
    encoder = {scales[n] for n in scales if n.startswith("encoder.")}
    assert encoder == {0.5}
    # the scratch twin: a random encoder trains at the full lr
    task.pretrained = None
    assert {task.lr_scale(n) for n, _ in model.named_parameters()} == {1.0}


def test_from_params_builds_the_configured_models(params) -> None:
    f = replace(params.finetune, score_input="world", world_prior=True)
    fore = MultiWorldForecaster.from_params(TINY_MODEL, f)
    assert fore.score_input == "world"
    assert fore.world_prior is not None and fore.world_prior.shape == (f.modes,)


def test_constant_velocity_offsets_start_at_the_baseline() -> None:
    """With a silent generator, offsets_from=constant_velocity forecasts what the CV
    baseline does for an agent moving at constant velocity (and the anchor otherwise)."""
    from decamp.constants import CURRENT_STEP, DT, TOTAL_STEPS
    from decamp.eval.baselines import constant_velocity

    batch = make_batch(batch_size=1, agents=2, masked=False, absent_agents=0)
    t = torch.arange(TOTAL_STEPS, dtype=torch.float32) * DT
    v = torch.tensor([[3.0, -1.0], [0.5, 2.0]])
    position = v[:, None, :] * t[None, :, None]
    valid = torch.ones(1, 2, TOTAL_STEPS, dtype=torch.bool)
    valid[0, 1, CURRENT_STEP - 3 :] = False  # agent 1 last seen 4 steps before the current one
    valid[0, 1, HISTORY_STEPS:] = True
    batch = replace(
        batch,
        agent_position=position[None],
        agent_velocity=v[None, :, None, :].expand(1, 2, TOTAL_STEPS, 2).clone(),
        agent_valid=valid,
        agent_present=torch.ones(1, 2, dtype=torch.bool),
    )
    model = MultiWorldForecaster(TINY_MODEL, MODES, offsets_from="constant_velocity").eval()
    with torch.no_grad():
        model.generator.out.weight.zero_()
        model.generator.out.bias.zero_()
        out = model(batch)
    cv, _ = constant_velocity(
        batch.agent_position[:, :, :HISTORY_STEPS].numpy(),
        batch.agent_valid[:, :, :HISTORY_STEPS].numpy(),
        MODES,
    )
    assert torch.allclose(out["trajectory"], torch.from_numpy(cv).float(), atol=1e-4)
    assert torch.allclose(out["trajectory"][0, 0, :, -1], position[:, -1], atol=1e-4)


def test_relaxed_wta_by_hand() -> None:
    """World 0 exact, world 1 off by 1 m on x: pure WTA regresses only world 0 (loss 0);
    relax r spreads r / K onto each world: r / 2 · Huber(1 m) averaged over x, y."""
    batch = gt_batch([True, True])
    gt = batch.agent_position[:, :, HISTORY_STEPS:]
    out = _two_worlds(gt.clone(), gt + torch.tensor([1.0, 0.0]))
    assert float(forecast_loss(out, batch, 1.0)["regression"]) == 0.0
    relaxed = forecast_loss(out, batch, 1.0, relax=0.2)
    assert float(relaxed["regression"]) == pytest.approx(0.2 / 2 * 0.5 / 2, rel=1e-5)
