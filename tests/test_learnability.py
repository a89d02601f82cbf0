"""The choice family (the focal turns or goes straight; its history shows which) and the check
that the score head can learn a choice the scene shows (issue 19, section 5 (b))."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from decamp.constants import (
    CURRENT_STEP,
    DT,
    FOCAL_CATEGORY,
    FUTURE_STEPS,
    HISTORY_STEPS,
    TOTAL_STEPS,
)
from decamp.params import load_params
from tests.conftest import PARAMS_FILE
from tools.learnability.family import (
    AGENTS,
    BRAKING_MID,
    BRAKING_SCALE,
    DECEL_SECONDS,
    FOCAL_ROW,
    LANE_POINTS,
    LANE_RELIABILITY,
    STRAIGHT_LANE_Y,
    TURN_LANE_Y,
    Cue,
    choice_scenes,
    take,
)
from tools.learnability.probe import CheckResult, CheckSetup, learnability_figure, train_on_family

#: Least distance (m) between a turn's end and the end of going straight on.
BRANCH_GAP = 15.0
#: Lanes per scene: per approach lane (2) its approach, straight connector, straight exit,
#: left connector and left exit; and the oncoming lane.
LANES = 2 * 5 + 1


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("cue", list(Cue))
def test_family_is_deterministic_and_shaped(cue: str) -> None:
    a, b = choice_scenes(16, 3, cue), choice_scenes(16, 3, cue)
    for f in fields(a.batch):
        x, y = getattr(a.batch, f.name), getattr(b.batch, f.name)
        assert (x is None and y is None) or torch.equal(x, y), f.name
    assert torch.equal(a.turns, b.turns) and torch.equal(a.cue, b.cue)
    assert not torch.equal(choice_scenes(16, 4, cue).batch.agent_position, a.batch.agent_position)
    batch = a.batch
    assert batch.agent_position.shape == (16, AGENTS, TOTAL_STEPS, 2)
    assert batch.lane_points.shape == (16, LANES, LANE_POINTS, 2)
    assert bool(batch.agent_valid.all()) and bool(batch.lane_present.all())
    assert batch.focal()[0].tolist() == [FOCAL_ROW] * 16
    assert batch.scored().sum(1).tolist() == [2] * 16  # the focal and the oncoming vehicle
    assert int(batch.agent_category[0, FOCAL_ROW]) == FOCAL_CATEGORY
    with pytest.raises(ValueError, match="count"):
        choice_scenes(0, 0, cue)


@pytest.mark.parametrize("cue", list(Cue))
def test_the_lanes_alone_do_not_give_the_branch(cue: str) -> None:
    """Every scene has the same lanes across y and the same lane flags; only the stop line's
    x moves, drawn independently of the branch."""
    scenes = choice_scenes(200, 0, cue)
    lanes = scenes.batch.lane_points
    assert torch.allclose(lanes[..., 1], lanes[:1, ..., 1].expand_as(lanes[..., 1]))
    assert bool((scenes.batch.lane_intersection == scenes.batch.lane_intersection[:1]).all())
    stop = lanes[:, 0, -1, 0]  # the straight approach lane ends at the stop line
    assert abs(float(stop[scenes.turns].mean() - stop[~scenes.turns].mean())) < 1.0


def test_braking_shows_the_turn() -> None:
    """Deceleration cue: the speed drop over the last DECEL_SECONDS of history is the
    braking times DECEL_SECONDS; P(turn) is sigmoid((braking − mid) / scale)."""
    scenes = choice_scenes(400, 1, Cue.DECELERATION)
    speed = scenes.batch.agent_velocity[:, FOCAL_ROW, :HISTORY_STEPS].norm(dim=-1)
    window = round(DECEL_SECONDS / DT)
    drop = speed[:, CURRENT_STEP - window] - speed[:, CURRENT_STEP]
    assert torch.allclose(drop, scenes.cue * DECEL_SECONDS, atol=1e-4)
    want = torch.sigmoid((scenes.cue - BRAKING_MID) / BRAKING_SCALE)
    assert torch.allclose(scenes.p_turn, want, atol=1e-6)
    hard, even = (
        scenes.cue > BRAKING_MID + 3 * BRAKING_SCALE,
        scenes.cue < BRAKING_MID - 3 * BRAKING_SCALE,
    )
    assert float(scenes.turns[hard].float().mean()) > 0.9
    assert float(scenes.turns[even].float().mean()) < 0.1
    lateral = scenes.batch.agent_position[:, FOCAL_ROW, :HISTORY_STEPS, 1]
    assert torch.allclose(lateral, torch.full_like(lateral, STRAIGHT_LANE_Y))


def test_the_lane_shows_the_turn() -> None:
    scenes = choice_scenes(400, 2, Cue.LANE)
    y_now = scenes.batch.agent_position[:, FOCAL_ROW, CURRENT_STEP, 1]
    assert torch.allclose(y_now, scenes.cue)
    in_turn_lane = scenes.cue == TURN_LANE_Y
    assert set(scenes.cue.tolist()) == {STRAIGHT_LANE_Y, TURN_LANE_Y}
    assert torch.allclose(scenes.p_turn[in_turn_lane], torch.tensor(LANE_RELIABILITY))
    assert float(scenes.turns[in_turn_lane].float().mean()) > 0.8
    assert float(scenes.turns[~in_turn_lane].float().mean()) < 0.2


@pytest.mark.parametrize("cue", list(Cue))
def test_the_branches_end_far_apart(cue: str) -> None:
    """Straight on keeps its lane and its current speed; a left turn ends at least
    BRANCH_GAP from where going straight would have taken it (the current position plus
    the current velocity for the 6 s of the future), to the left, turned left."""
    scenes = choice_scenes(500, 5, cue)
    batch = scenes.batch
    final = batch.agent_position[:, FOCAL_ROW, -1]
    now = batch.agent_position[:, FOCAL_ROW, CURRENT_STEP]
    straight_on = now + batch.agent_velocity[:, FOCAL_ROW, CURRENT_STEP] * FUTURE_STEPS * DT
    s, t = ~scenes.turns, scenes.turns
    assert torch.allclose(final[s], straight_on[s], atol=1e-3)
    assert bool(((final[t] - straight_on[t]).norm(dim=-1) >= BRANCH_GAP).all())
    assert bool((final[t, 1] > now[t, 1]).all())
    assert bool((batch.agent_heading[t, FOCAL_ROW, -1] > 0).all())


def test_take_picks_scenes_and_drops_the_packing_rows() -> None:
    batch = choice_scenes(6, 0).batch
    part = take(replace(batch, rows={"history": torch.arange(3)}), torch.tensor([4, 1]))
    assert torch.equal(part.agent_position, batch.agent_position[[4, 1]])
    assert part.scene_index.tolist() == [4, 1] and part.rows is None


def test_the_score_head_learns_the_visible_choice() -> None:
    """The real forecaster, trained with the real fine-tuning loss on the family with the
    score head's context standardised (finetune.score_norm=batch): the worlds split by the
    branch and the scores name the right one (the Bayes rate is about 0.9), far above the
    marginal."""
    params = load_params(PARAMS_FILE, ["finetune.score_norm=batch"])
    result = train_on_family(params.model, params.finetune, CheckSetup())
    m = result.metrics
    tw = result.turn_world
    assert (result.best_world[result.turns] == tw).mean() >= 0.95  # one world per branch
    assert (result.best_world[~result.turns] == tw).mean() <= 0.05
    assert m["WorldSpread"] >= 10.0
    assert m["Top1Hit"] >= 0.8
    assert m["Top1Hit"] >= m["MajorityShare"] + 0.2
    assert m["ScoreCE"] <= m["MarginalCE"] - 0.2


def test_learnability_figure(tmp_path: Path) -> None:
    S = 8
    rng = np.random.default_rng(0)
    cue = rng.uniform(-0.5, 3.0, S)
    p_true = 1 / (1 + np.exp(-(cue - BRAKING_MID) / BRAKING_SCALE))
    prob = np.stack([p_true, 1 - p_true], axis=1)
    metrics = {"Top1Hit": 0.9, "MajorityShare": 0.5, "ScoreCE": 0.3, "MarginalCE": 0.69}
    result = CheckResult(metrics, p_true > 0.5, cue, p_true, prob, np.zeros(S, int), 0, {})
    path = learnability_figure({"a": result, "b": result}, Cue.DECELERATION, tmp_path / "l.png")
    assert path.stat().st_size > 0


def test_the_command_writes_the_figure_and_refuses_a_bad_key(tmp_path: Path) -> None:
    """`python -m tools.learnability` (the README's figure), on a few scenes and steps."""
    from tools.learnability.__main__ import main

    out = tmp_path / "l.png"
    small = ["--steps", "2", "--train-scenes", "8", "--val-scenes", "8", "--out", str(out)]
    assert main([*small, "--norm", "none"]) == 0
    assert out.stat().st_size > 0
    assert main([*small, "-S", "finetune.no_such_key=1"]) == 2
