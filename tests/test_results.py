"""The generated tables of README.md and docs/, from files shaped as the pipeline and DVC
write them."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from decamp.eval.summary import summarize_eval
from tools.results import bench as bench_tables
from tools.results import blocks
from tools.results.__main__ import main as results_main
from tools.results.blocks import Inputs, save_experiments, update_files
from tools.results.tables import (
    ParamLine,
    baselines_from_dvc,
    block_names,
    console_blocks,
    experiments_from_dvc,
    experiments_from_snapshot,
    experiments_table,
    merge_snapshots,
    params_lines,
    params_table,
    per_seed_table,
    replace_block,
    results_table,
    score_table,
    single_agent_table,
    snapshot_from_dvc,
    sweep_baseline,
    sweep_table,
    table_iv,
)


def _seed(pre: float, scr: float) -> dict[str, dict[str, float]]:
    return {
        "pretrained": {"AvgMinFDE": pre, "AvgMinADE": pre / 3, "ActorMR": 0.7},
        "scratch": {"AvgMinFDE": scr, "AvgMinADE": scr / 3, "ActorMR": 0.8},
        "constant_velocity": {"AvgMinFDE": 12.0, "AvgMinADE": 4.0, "ActorMR": 0.78},
    }


def _exp(name: str, align: bool, spatial: bool, motion: bool, pre: float, **params: object):
    headline = {0: _seed(pre, 10.0), 1: _seed(pre + 0.2, 10.2)}
    metrics, _ = summarize_eval(headline, headline)
    flat = {"seeds": [0, 1], "pretrain": {"alignment": align, "spatial": spatial}}
    flat["pretrain"]["motion"] = motion  # type: ignore[index]
    for key, value in params.items():
        section, leaf = key.split("__")
        flat.setdefault(section, {})[leaf] = value  # type: ignore[union-attr]
    return {
        "rev": name,
        "name": name,
        "data": {
            "params": {"params.yaml": {"data": flat}},
            "metrics": {"metrics/eval.json": {"data": metrics}},
        },
    }


SHOW = [
    {"rev": "workspace", "name": None, "data": {}, "experiments": None},
    {
        "rev": "abc1234",
        "name": "main",
        "data": {},
        "experiments": [
            {"revs": [_exp("table4-all", True, True, True, 9.0)]},
            {"revs": [_exp("table4-sm", False, True, True, 9.4)]},
            {"revs": [_exp("table4-as", True, True, False, 9.6)]},
            {"revs": [_exp("labels-0.05", True, True, True, 9.0, finetune__label_fraction=0.05)]},
            {"revs": [_exp("labels-0.2", True, True, True, 9.8, finetune__label_fraction=0.2)]},
        ],
    },
]


def test_experiments_from_dvc_flattens_params() -> None:
    exps = experiments_from_dvc(SHOW)
    assert [e.name for e in exps][:3] == ["table4-all", "table4-sm", "table4-as"]
    assert exps[0].params["pretrain.alignment"] is True
    assert exps[0].metrics["pretrained"]["AvgMinFDE"] == pytest.approx(9.1)


@pytest.mark.parametrize(
    ("state", "kept"),
    [(None, True), ("success", True), ("running", False), ("queued", False), ("failed", False)],
)
def test_only_finished_experiments_count(state: str | None, kept: bool) -> None:
    """A running experiment shows its workspace (the baseline's metrics until it ends), so
    only a finished one is a row."""
    executor = None if state is None else {"state": state, "name": "tempdir", "local": None}
    group = {"executor": executor, "revs": [_exp("seeds-345", True, True, True, 9.0)]}
    show = [{"rev": "abc1234", "name": "main", "data": {}, "experiments": [group]}]
    assert [e.name for e in experiments_from_dvc(show)] == (["seeds-345"] if kept else [])


def test_table_iv_rows() -> None:
    text = table_iv(experiments_from_dvc(SHOW))
    lines = text.splitlines()
    assert lines[0].startswith("| pre-training terms |")
    rows = {line.split(" | ")[0].strip("| "): line for line in lines[2:]}
    assert rows["none (scratch)"].count("10.100 ± 0.100") == 1
    assert "9.100 ± 0.100" in rows["L_a + L_s + L_m"]
    assert "+9.9 %" in rows["L_a + L_s + L_m"]  # mean of (10-9)/10 and (10.2-9.2)/10.2
    assert rows["L_a + L_m"].count("–") == 5  # not run: every cell marked
    assert "9.500 ± 0.100" in rows["L_s + L_m"]


def _at(rev: dict, timestamp: str) -> dict:
    return {**rev, "data": {**rev["data"], "timestamp": timestamp}}


def _old_and_new(old_runs: list[dict], new_runs: list[dict]) -> list[dict]:
    """`dvc exp show --all-commits` of two commits, ``old_runs`` on the older (run earlier),
    ``new_runs`` on the newer."""
    old, new = "2026-01-01T10:00:00", "2026-02-01T10:00:00"
    return [
        {"rev": "old1234", "name": None, "data": {},
         "experiments": [{"revs": [_at(r, old)]} for r in old_runs]},
        {"rev": "new1234", "name": "main", "data": {},
         "experiments": [{"revs": [_at(r, new)]} for r in new_runs]},
    ]  # fmt: skip


def test_tables_take_the_newest_run_of_each_name() -> None:
    """A name reused on a later commit (the tables regenerated): its newest run fills the
    row, wherever `dvc exp show --all-commits` lists it, and a sweep lists it once."""
    show = _old_and_new(
        [_exp("table4-all", True, True, True, 11.0),
         _exp("labels-0.05", True, True, True, 11.0, finetune__label_fraction=0.05)],
        [_exp("table4-all", True, True, True, 9.0),
         _exp("labels-0.05", True, True, True, 9.0, finetune__label_fraction=0.05)],
    )  # fmt: skip
    rows = table_iv(experiments_from_dvc(show)).splitlines()
    assert "9.100 ± 0.100" in next(r for r in rows if r.startswith("| L_a + L_s + L_m |"))
    sweep = sweep_table(experiments_from_dvc(show), "labels-", "finetune.label_fraction")
    body = sweep.splitlines()[2:]
    assert len(body) == 1 and "9.100 ± 0.100" in body[0]


def test_tables_leave_out_names_an_older_commit_ran() -> None:
    """A section-4 table is its target's last run: a name run only on an older commit (an
    older default) is no row beside the newer commit's, though the snapshot keeps it."""
    show = _old_and_new(
        [_exp("table4-as", True, True, False, 11.0),
         _exp("labels-0.5", True, True, True, 11.0, finetune__label_fraction=0.5)],
        [_exp("table4-all", True, True, True, 9.0),
         _exp("labels-0.05", True, True, True, 9.0, finetune__label_fraction=0.05)],
    )  # fmt: skip
    exps = experiments_from_dvc(show)
    assert {e.name for e in exps} >= {"table4-as", "labels-0.5"}
    rows = table_iv(exps).splitlines()
    assert next(r for r in rows if r.startswith("| L_a + L_s |")).count("–") == 5
    body = sweep_table(exps, "labels-", "finetune.label_fraction").splitlines()[2:]
    assert [r.split(" | ")[0] for r in body] == ["| 0.05"]


def test_sweep_table_sorted_by_the_param() -> None:
    text = sweep_table(experiments_from_dvc(SHOW), "labels-", "finetune.label_fraction")
    body = text.splitlines()[2:]
    assert [r.split(" | ")[0] for r in body] == ["| 0.05", "| 0.2"]
    empty = sweep_table(experiments_from_dvc(SHOW), "budget-", "pretrain.epochs")
    assert empty.splitlines()[2].startswith("| – |")


def _baseline(rev: str, label_fraction: float, pre: float) -> dict:
    """A commit entry of `dvc exp show --json`: its committed params and metrics."""
    commit = _exp(rev, True, True, True, pre, finetune__label_fraction=label_fraction)
    return {**commit, "name": None}


def test_sweep_table_has_the_default_row_unless_swept() -> None:
    """The commit a sweep ran on (the default DAG) fills the row of its own value, marked,
    so a sweep need not re-run the default; an experiment with that value takes precedence."""
    base = {**_baseline("abc1234", 0.1, 9.3), "experiments": SHOW[1]["experiments"]}
    show = [SHOW[0], base]
    baselines = baselines_from_dvc(show)
    assert list(baselines) == ["abc1234"]  # the workspace is never a baseline
    default = sweep_baseline(experiments_from_dvc(show), "labels-", baselines)
    assert default is not None and default.name == "abc1234"
    assert default not in experiments_from_dvc(show)  # never a row of Table IV
    body = sweep_table(experiments_from_dvc(show), "labels-", "finetune.label_fraction",
                       default).splitlines()[2:]  # fmt: skip
    assert [r.split(" | ")[0] for r in body] == ["| 0.05", "| 0.1 (default)", "| 0.2"]
    assert "9.400 ± 0.100" in body[1]
    swept = {**_baseline("abc1234", 0.2, 9.8), "experiments": SHOW[1]["experiments"]}
    show = [SHOW[0], swept]
    default = sweep_baseline(experiments_from_dvc(show), "labels-", baselines_from_dvc(show))
    body = sweep_table(experiments_from_dvc(show), "labels-", "finetune.label_fraction",
                       default).splitlines()[2:]  # fmt: skip
    assert [r.split(" | ")[0] for r in body] == ["| 0.05", "| 0.2"]
    assert sweep_baseline(experiments_from_dvc(SHOW), "labels-", baselines_from_dvc(SHOW)) is None


def test_results_table_and_blocks() -> None:
    headline = {0: _seed(9.0, 10.0), 1: _seed(9.2, 10.2)}
    detail_in = {s: {m: {**v, "num_evaluated_scenes": 50.0} for m, v in h.items()}
                 for s, h in headline.items()}  # fmt: skip
    _, detail = summarize_eval(headline, detail_in)
    table = results_table(detail)
    assert "| pretrained | 9.100 ± 0.100 |" in table
    assert "Mean ± std over 2 seeds (0, 1) on 50 validation scenes each." in table
    assert "**+9.9 % ± 0.1**" in table and "+10.0 %, +9.8 %" in table
    text = "a\n<!-- RESULTS:BEGIN -->\nold\n<!-- RESULTS:END -->\nb\n"
    assert block_names(text) == ["RESULTS"]
    assert replace_block(text, "RESULTS", "new") == (
        "a\n<!-- RESULTS:BEGIN -->\nnew\n<!-- RESULTS:END -->\nb\n"
    )
    with pytest.raises(ValueError, match="TABLE4"):
        replace_block("no blocks here", "TABLE4", "x")
    with pytest.raises(ValueError, match="no <!-- RESULTS:END -->"):
        block_names("<!-- RESULTS:BEGIN -->\nold\n")
    with pytest.raises(ValueError, match="appears 2 times"):
        block_names(text + text)


def _single_seed(pre: float, scr: float) -> dict[str, dict[str, float]]:
    return {
        "pretrained": {"minFDE": pre, "minADE": pre / 3, "MR": 0.5, "brierMinFDE": pre + 0.6},
        "scratch": {"minFDE": scr, "minADE": scr / 3, "MR": 0.6, "brierMinFDE": scr + 0.6},
        "constant_velocity": {"minFDE": 8.0, "minADE": 3.0, "MR": 0.7, "brierMinFDE": 8.0},
    }


def _single_rev(name: str, seeds: list[int], pre: float, scr: float) -> dict[str, object]:
    headline = {s: _single_seed(pre + 0.4 * i, scr + 0.5 * i) for i, s in enumerate(seeds)}
    metrics, _ = summarize_eval(headline, headline)  # primary metric: minFDE
    return {
        "rev": name,
        "name": name,
        "data": {
            "params": {"params.yaml": {"data": {"seeds": seeds}}},
            "metrics": {"metrics/eval.json": {"data": metrics}},
        },
    }


def test_single_agent_table() -> None:
    rev = _single_rev("single-agent", [0, 1], 4.0, 5.0)
    show = [{"rev": "abc1234", "name": "main", "data": {}, "experiments": [{"revs": [rev]}]}]
    lines = single_agent_table(experiments_from_dvc(show)).splitlines()
    assert lines[0] == "| method | minFDE (m) | minADE (m) | MR | brier-minFDE |"
    assert lines[2].startswith("| pretrained | 4.200 ± 0.200 |")
    assert lines[3].startswith("| scratch | 5.250 ± 0.250 |")
    assert lines[4].startswith("| constant_velocity | 8.000 ± 0.000 |")
    assert lines[-1].startswith("Experiment `single-agent`, 2 seeds (0, 1);")
    assert "gain on minFDE: +20.0 %" in lines[-1]  # (5-4)/5 and (5.5-4.4)/5.5
    assert single_agent_table(experiments_from_dvc(SHOW)).splitlines()[2].startswith("| – |")


def test_single_agent_table_shows_each_run_of_the_family_on_one_commit() -> None:
    """Every single-* experiment of the last commit, in name order, one table each."""
    seeds = _single_rev("single-agent-seeds-34", [3, 4], 5.0, 4.0)  # pre-training loses
    default = _single_rev("single-agent", [0, 1], 4.0, 5.0)
    show = [
        {"rev": "abc1234", "name": "main", "data": {}, "experiments": [{"revs": [seeds, default]}]}
    ]
    text = single_agent_table(experiments_from_dvc(show))
    summaries = [line for line in text.splitlines() if line.startswith("Experiment ")]
    assert summaries == [
        "Experiment `single-agent`, 2 seeds (0, 1); pre-training gain on minFDE: "
        "+20.0 % (worst seed +20.0 %).",
        # (4-5)/4 and (4.5-5.4)/4.5
        "Experiment `single-agent-seeds-34`, 2 seeds (3, 4); pre-training gain on minFDE: "
        "-22.5 % (worst seed -25.0 %).",
    ]
    assert text.count("| method |") == 2


def test_score_table_by_hand() -> None:
    """Two seeds of per-seed score figures: the table shows each model's mean ± std and
    leaves out constant velocity, whose tied worlds have no scores (None in the files)."""

    def seed(spread: float, ce: float, hit: float) -> dict[str, dict[str, float | None]]:
        model = {
            "WorldSpread": spread, "MeanWorldFDE": 12.0, "AvgMinFDE": 9.0,
            "DiversityGain": 25.0, "ScoreCE": ce, "MarginalCE": 1.6, "MarginalCE_LOO": 1.65,
            "Top1Hit": hit,
            "MajorityShare": 0.3,
        }  # fmt: skip
        cv = {**model, "WorldSpread": 0.0, "DiversityGain": 0.0, "ScoreCE": None}
        return {"pretrained": model, "scratch": {**model, "Top1Hit": 0.3},
                "constant_velocity": cv}  # fmt: skip

    per_seed = {0: seed(4.0, 1.7, 0.3), 1: seed(5.0, 1.5, 0.5)}
    headline = {s: {m: {"AvgMinFDE": v["AvgMinFDE"]} for m, v in h.items()}
                for s, h in per_seed.items()}  # fmt: skip
    _, detail = summarize_eval(headline, per_seed)
    table = score_table(detail)
    assert table.splitlines()[0].startswith("| method | world spread (m) |")
    want = "| pretrained | 4.50 ± 0.50 | 12.00 ± 0.00 | 9.00 ± 0.00 | 25.0 ± 0.0 | "
    want += "1.600 ± 0.100 | 1.600 ± 0.000 | 1.650 ± 0.000 | 0.400 ± 0.100 | 0.300 ± 0.000 |"
    assert want in table
    assert "| scratch | 4.50 ± 0.50 |" in table and "constant_velocity" not in table
    assert "Mean ± std over 2 seeds (0, 1)." in table
    empty = score_table({"seeds": [0], "methods": {"constant_velocity": {}}})
    assert "| – |" in empty


def _full_seed(pre: float, scr: float, cv_mr: float = 0.78) -> dict[str, dict[str, float]]:
    """One seed's eval.json with all four headline metrics (lower is better on each)."""

    def method(fde: float, mr: float) -> dict[str, float]:
        return {"AvgMinFDE": fde, "AvgMinADE": fde / 3, "ActorMR": mr, "avgBrierMinFDE": fde + 0.6}

    return {
        "pretrained": method(pre, 0.7),
        "scratch": method(scr, 0.8),
        "constant_velocity": method(12.0, cv_mr),
    }


def test_per_seed_table_rows_by_hand() -> None:
    """Seed 0: both models below CV on all four; seed 1: scratch's ActorMR 0.8 is above CV's
    0.75, so scratch does not beat CV there."""
    headline = {0: _full_seed(9.0, 10.0), 1: _full_seed(9.9, 9.0, cv_mr=0.75)}
    _, detail = summarize_eval(headline, headline)
    lines = per_seed_table(detail).splitlines()
    assert lines[0].startswith("| seed | pretrained AvgMinFDE | scratch AvgMinFDE | CV AvgMinFDE |")
    assert lines[2] == (
        "| 0 | 9.000 | 10.000 | 12.000 | +10.0 % | 0.700 / 0.800 / 0.780 | 0.600 / 0.600 "
        "| yes / no |"
    )
    assert lines[3] == (
        "| 1 | 9.900 | 9.000 | 12.000 | -10.0 % | 0.700 / 0.800 / 0.750 | 0.600 / 0.600 "
        "| yes / no |"
    )


def _commit(rev: str, experiments: list[dict], **params: object) -> dict:
    """A commit entry of `dvc exp show --json`: its committed params and metrics."""
    entry = _exp(rev, True, True, True, 9.5, **params)
    return {**entry, "name": None, "experiments": [{"revs": [e]} for e in experiments]}


def test_snapshot_round_trip() -> None:
    """A snapshot keeps the newest run of every kept family's names (no other experiment,
    never the workspace), stores only each experiment's overrides of its baseline, and reads
    back to the same params, metrics and (reduced) detail."""
    old, new = "2026-01-01T10:00:00", "2026-02-01T10:00:00"
    pool = _at(_exp("pool-6k", True, True, True, 8.0, data__train=6000), new)
    show = [
        {"rev": "workspace", "name": None, "data": {}, "experiments": None},
        _commit("c" * 40, [
            _at(_exp("table4-sm", False, True, True, 9.4, data__train=1500), old),
            _at(_exp("other-x", True, True, True, 9.0, data__train=1500), old),
        ], data__train=1500),
        _commit("d" * 40, [
            _at(_exp("table4-sm", False, True, True, 9.2, data__train=1500), new),
            pool,
        ], data__train=1500),
    ]  # fmt: skip
    headline = {0: _full_seed(8.0, 9.0), 1: _full_seed(8.2, 9.2)}
    detail = summarize_eval(headline, headline)[1]
    detail["methods"]["pretrained"]["ActorCR"] = {"mean": 0.1, "std": 0.0, "per_seed": [0.1, 0.1]}
    snap = snapshot_from_dvc(show, ["table4-", "pool-"], {"pool-6k": detail})
    snap = json.loads(json.dumps(snap))  # what the committed file holds
    assert [e["name"] for e in snap["experiments"]] == ["pool-6k", "table4-sm"]
    assert list(snap["baselines"]) == ["d" * 40]  # only the commits the kept runs hang off
    assert snap["experiments"][0]["params"] == {"data.train": 6000}
    assert snap["experiments"][1]["params"] == {"pretrain.alignment": False}
    exps, baselines = experiments_from_snapshot(snap)
    by_name = {e.name: e for e in exps}
    original = {e.name: e for e in experiments_from_dvc(show) if e.timestamp == new}
    for name in ("pool-6k", "table4-sm"):
        assert by_name[name].params == original[name].params
        assert by_name[name].metrics == original[name].metrics
        assert by_name[name].baseline == "d" * 40
    kept = by_name["pool-6k"].detail
    assert kept is not None and "ActorCR" not in kept["methods"]["pretrained"]
    assert kept["gain"] == detail["gain"] and kept["seeds"] == [0, 1]
    assert by_name["table4-sm"].detail is None
    assert baselines["d" * 40].params["data.train"] == 1500
    with pytest.raises(ValueError, match="baseline"):
        experiments_from_snapshot({"baselines": {}, "experiments": snap["experiments"]})


def test_experiments_table_lists_overrides_and_per_seed_gains() -> None:
    """A pool row: its overrides of the baseline (seed keys apart), its seeds, the per-seed
    gains from its detail, and on how many seeds each model beats CV on all four."""
    headline = {3: _full_seed(8.0, 10.0, cv_mr=0.85), 4: _full_seed(9.0, 10.0, cv_mr=0.75)}
    metrics, detail = summarize_eval(headline, headline)
    show = [_commit("e" * 40, [_exp("pool-6k", True, True, True, 8.5, data__train=6000)],
                    data__train=1500)]  # fmt: skip
    snap = snapshot_from_dvc(show, ["pool-"], {"pool-6k": detail})
    snap["experiments"][0]["metrics"] = metrics
    snap["experiments"][0]["params"]["seeds"] = [3, 4]
    exps, baselines = experiments_from_snapshot(snap)
    row = experiments_table(exps, "pool-", baselines).splitlines()[2]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:3] == ["`pool-6k`", "`data.train=6000`", "3, 4"]
    assert cells[5] == "+15.0 % ± 5.0 (+20.0 / +10.0)"  # (10-8)/10, (10-9)/10
    assert cells[7] == "2/2 / 1/2"  # scratch's ActorMR 0.8 is above CV's 0.75 on seed 4
    assert experiments_table([], "pool-", {}).splitlines()[2].startswith("| – |")


def test_experiments_table_overrides_on_todays_params() -> None:
    """Given today's params, a row lists what differs from them: an experiment that changed
    nothing on its commit shows that commit's values once the defaults have moved on."""
    show = [_commit("e" * 40, [_exp("seeds-345", True, True, True, 8.5)], data__train=3000)]
    exps, baselines = experiments_from_snapshot(snapshot_from_dvc(show, ["seeds-"], {}))
    on_commit = experiments_table(exps, "seeds-", baselines).splitlines()[2]
    assert on_commit.split(" | ")[1] == "(none)"
    today = {"data": {"train": 1500}, "pretrain": {"alignment": True, "spatial": True}}
    today["pretrain"]["motion"] = True
    on_today = experiments_table(exps, "seeds-", baselines, today).splitlines()[2]
    assert on_today.split(" | ")[1] == "`data.train=3000`"
    today["data"]["train"] = 3000
    same = experiments_table(exps, "seeds-", baselines, today).splitlines()[2]
    assert same.split(" | ")[1] == "(none)"


@pytest.mark.parametrize(
    ("today_val_every", "today_train", "shown"),
    [
        (1, 3000, "(none)"),
        (3, 3000, "(none)"),  # val_every never changes a run (decamp.params.NEUTRAL_LEAVES)
        (3, 1500, "`data.train=3000`"),
    ],
)
def test_experiments_table_leaves_out_neutral_keys(
    today_val_every: int, today_train: int, shown: str
) -> None:
    """A key that never changes what a run computes (validation cadence, loader workers) is
    not an override: a default with fewer validations leaves an experiment's row as it was."""
    exp = _exp("seeds-345", True, True, True, 8.5, pretrain__val_every=1, data__train=3000)
    show = [_commit("e" * 40, [exp], pretrain__val_every=1, data__train=3000)]
    exps, baselines = experiments_from_snapshot(snapshot_from_dvc(show, ["seeds-"], {}))
    today: dict[str, dict[str, object]] = {
        "data": {"train": today_train, "download_workers": 8},
        "pretrain": {"alignment": True, "spatial": True, "motion": True},
    }
    today["pretrain"]["val_every"] = today_val_every
    row = experiments_table(exps, "seeds-", baselines, today).splitlines()[2]
    assert row.split(" | ")[1] == shown


def test_console_blocks() -> None:
    transcript = (
        "# Recorded on `abc1234`.\n# Second line.\n$ dvc metrics diff\nPath  a\n\n$ ls\nx\n"
    )
    assert console_blocks(transcript) == (
        "Recorded on `abc1234`. Second line.\n\n"
        "```console\n$ dvc metrics diff\nPath  a\n```\n\n```console\n$ ls\nx\n```"
    )
    with pytest.raises(ValueError, match="before the first"):
        console_blocks("output\n$ ls\n")
    with pytest.raises(ValueError, match="no '\\$ ' command"):
        console_blocks("# only a note\n")


def test_save_experiments_keeps_the_runs_of_other_clones(tmp_path: Path) -> None:
    """DVC keeps experiment refs in the clone that ran them: a snapshot saved in another clone
    keeps the experiments it does not see (and their baselines), and a name it sees again is
    the newer run."""
    old, new = "2026-01-01T10:00:00", "2026-02-01T10:00:00"
    first = [
        _commit("c" * 40, [
            _at(_exp("table4-sm", False, True, True, 9.4), old),
            _at(_exp("seeds-345", True, True, True, 9.1, data__train=3000), old),
        ]),
    ]  # fmt: skip
    second = [
        _commit("d" * 40, [
            _at(_exp("table4-sm", False, True, True, 9.2), new),
            _at(_exp("labels-0.05", True, True, True, 9.8, finetune__label_fraction=0.05), new),
        ]),
    ]  # fmt: skip
    out = tmp_path / "metrics" / "experiments.json"
    save_experiments(first, out, lambda rev: None)
    merged = save_experiments(second, out, lambda rev: None)
    assert json.loads(out.read_text()) == merged
    names = [(e["name"], e["baseline"][0]) for e in merged["experiments"]]
    assert names == [("seeds-345", "c"), ("labels-0.05", "d"), ("table4-sm", "d")]
    assert sorted(merged["baselines"]) == ["c" * 40, "d" * 40]
    exps, _ = experiments_from_snapshot(merged)
    by_name = {e.name: e for e in exps}
    assert by_name["seeds-345"].params["data.train"] == 3000
    # a clone holding only the older run of a name does not bring it back
    again = save_experiments(first, out, lambda rev: None)
    assert [e["timestamp"] for e in again["experiments"] if e["name"] == "table4-sm"] == [new]
    assert merge_snapshots({}, merged) == merged


def _write_inputs(root: Path) -> None:
    """The committed inputs of every block, in ``root``: a 2-seed default, a snapshot with
    one Table IV experiment, a transcript, a params file."""
    headline = {0: _full_seed(9.0, 10.0), 1: _full_seed(9.2, 10.2)}
    (root / "metrics/console").mkdir(parents=True)
    (root / "metrics/eval_detail.json").write_text(
        json.dumps(summarize_eval(headline, headline)[1])
    )
    show = [_commit("f" * 40, [_exp("table4-all", True, True, True, 9.0)])]
    (root / "metrics/experiments.json").write_text(
        json.dumps(snapshot_from_dvc(show, ["table4-"], {}))
    )
    (root / "metrics/console/expout.txt").write_text("# note\n$ dvc metrics diff\nrow\n")
    (root / "params.yaml").write_text("seeds: [0, 1]  # the seeds\ndata:\n  source: synthetic\n")


def _md(*names: str) -> str:
    return "intro\n" + "".join(
        f"<!-- {n}:BEGIN -->\nstale\n<!-- {n}:END -->\ntext\n" for n in names
    )


def test_update_files_all_or_nothing(tmp_path: Path) -> None:
    """Every file is rendered before any is written: one bad block leaves both files as they
    were; then both are rewritten, and a second run changes nothing."""
    _write_inputs(tmp_path)
    readme, findings = tmp_path / "README.md", tmp_path / "findings.md"
    readme.write_text(_md("RESULTS", "EXPOUT"))
    findings.write_text(_md("TABLE4", "NOSUCH"))
    inputs = Inputs(tmp_path)
    with pytest.raises(ValueError, match=re.escape("findings.md: block NOSUCH has no generator")):
        update_files([readme, findings], inputs)
    assert readme.read_text() == _md("RESULTS", "EXPOUT")
    findings.write_text(_md("TABLE4", "DEFAULT_SEEDS"))
    assert update_files([readme, findings], inputs, check=True) == [readme, findings]
    assert readme.read_text() == _md("RESULTS", "EXPOUT")  # --check writes nothing
    assert update_files([readme, findings], inputs) == [readme, findings]
    text = readme.read_text()
    assert (
        "| pretrained | 9.100 ± 0.100 |" in text
        and "```console\n$ dvc metrics diff\nrow\n```" in text
    )
    assert "stale" not in text and text.endswith("text\n")
    assert "| L_a + L_s + L_m | 9.100 ± 0.100 |" in findings.read_text()
    assert "(run by `make table4`) on commit `fffffff`" in findings.read_text()
    assert update_files([readme, findings], inputs) == []
    assert "Setting (`params.yaml`): `data.source=synthetic`." in text
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["README.md", "findings.md", "metrics", "params.yaml"]  # no temporary left


def test_missing_input_names_file_and_block(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(_md("TABLE4"))
    with pytest.raises(
        ValueError, match=re.escape("README.md: block TABLE4: metrics/experiments.json not found")
    ):
        update_files([readme], Inputs(tmp_path))


def test_cli_results_check_and_save(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`python -m tools.results --check` fails on a stale block and passes once it is
    regenerated; `--save-experiments --exp-json` snapshots a saved `dvc exp show --json` and
    renders from it."""
    _write_inputs(tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text(_md("RESULTS"))
    (tmp_path / "docs/findings.md").write_text(_md("TABLE4"))
    monkeypatch.chdir(tmp_path)
    assert results_main(["--check"]) == 1
    assert "README.md, docs/findings.md" in capsys.readouterr().out
    show = [_commit("f" * 40, [_exp("table4-sm", False, True, True, 9.4)])]  # the same commit
    (tmp_path / "show.json").write_text(json.dumps(show))
    saved = results_main(
        ["--save-experiments", "metrics/experiments.json", "--exp-json", "show.json"]
    )
    assert saved == 0
    assert "saved 2 experiments" in capsys.readouterr().out  # beside the snapshot's table4-all
    assert "| L_s + L_m | 9.500 ± 0.100 |" in (tmp_path / "docs/findings.md").read_text()
    assert results_main(["--check"]) == 0
    assert results_main(["--exp-json", "show.json"]) == 2


PARAMS_TEXT = """# header, no key's
# still the header

# the seeds
seeds: [0, 1]
data:
  source: synthetic   # synthetic | local | av2
  path: ""
  synthetic:          # per split
    # train scenes
    train: 1500
  limit: 0
"""


def test_params_lines_and_table() -> None:
    """Keys nest by indentation, a comment block above a key and its inline comment make its
    note, a blank line ends a block (the header belongs to no key), and a `|` in a note is
    escaped for the Markdown table."""
    lines = params_lines(PARAMS_TEXT)
    assert lines == [
        ParamLine("seeds", "[0, 1]", "the seeds"),
        ParamLine("data.source", "synthetic", "synthetic | local | av2"),
        ParamLine("data.path", '""', ""),
        ParamLine("data.synthetic.train", "1500", "train scenes"),
        ParamLine("data.limit", "0", ""),
    ]
    allowed = {"data.source": "one of synthetic, local, av2"}
    rows = params_table(lines, allowed, "data").splitlines()
    assert rows[2] == (
        "| `data.source` | `synthetic` | one of synthetic, local, av2 "
        "| synthetic \\| local \\| av2 |"
    )
    assert rows[4] == "| `data.synthetic.train` | `1500` | – | train scenes |"
    assert len(rows) == 2 + 4
    assert len(params_table(lines, allowed, "seeds").splitlines()) == 3
    with pytest.raises(ValueError, match="no key in section 'model'"):
        params_table(lines, allowed, "model")
    with pytest.raises(ValueError, match="cannot read line"):
        params_lines("- a list item\n")


def _calls(forward: int, backward: int, optimizer: int) -> dict[str, Any]:
    total = forward + backward + optimizer
    return {
        "forward": forward,
        "backward": backward,
        "optimizer": optimizer,
        "optimizer_share": optimizer / total,
    }


def test_step_calls_table_by_hand() -> None:
    """3,000 model calls before and 1,500 after are 2.00x fewer; 100 of 1,600 is 6 %; 3,600
    under bf16 autocast against 2,000 is 1.80x fewer."""
    row = {
        "stage": "pretrain",
        "before": {"calls": _calls(1_000, 2_000, 100), "model_calls": 3_000, "gflop": 80.0,
                   "step_s_median": 2.0, "model_calls_bf16": 3_600},
        "after": {"calls": _calls(700, 800, 100), "model_calls": 1_500, "gflop": 84.0,
                  "step_s_median": 1.5, "model_calls_bf16": 2_000},
        "model_calls_ratio": 2.0,
        "model_calls_ratio_bf16": 1.8,
        "gflop_change": 0.05,
    }  # fmt: skip
    lines = bench_tables.step_calls_table([row]).splitlines()
    assert lines[2] == (
        "| pretrain | `adb1424` | 1,000 | 2,000 | 3,000 | 3,600 | 100 | 3% | 80.0 | 2.00 |"
    )
    assert lines[3] == (
        "| pretrain | this one | 700 | 800 | 1,500 | 2,000 | 100 | 6% | 84.0 | 1.50 |"
    )
    assert "**2.00x fewer** | 1.80x fewer" in lines[4] and "+5.0%" in lines[4]


def test_lr_table_means_over_seeds_against_batch_32() -> None:
    """Losses 10 and 12 average 11 ± 1.41; 13.2 is +20 % on 11; an lr not run is left out."""
    rows = [
        {"seed": s, "batch": b, "lr": lr, "val_loss": v}
        for s, b, lr, v in [
            (0, 32, 3e-3, 10.0), (1, 32, 3e-3, 12.0),
            (0, 128, 1.2e-2, 13.2), (1, 128, 1.2e-2, 13.2),
        ]
    ]  # fmt: skip
    lines = bench_tables.lr_table(rows).splitlines()
    assert len(lines) == 4  # header, rule, two configs
    assert lines[2] == "| 32 | 0.003 (the default) | 11.00 ± 1.41 | s0 10.00, s1 12.00 | +0.0% |"
    assert lines[3] == "| 128 | 0.012 (x4, linear) | 13.20 ± 0.00 | s0 13.20, s1 13.20 | +20.0% |"


def test_compile_table_counts_graphs_and_recompiles() -> None:
    record = {
        "epoch": {"batches": 93, "graphs_per_epoch": 3, "pairs": {"20x48": 60, "24x48": 33}},
        "rows": [{"pair": "20x48", "first_compiled_step_s": 61.4, "eager_step_s": 0.5,
                  "compiled_step_s": 0.4, "speedup": 1.25}],
    }  # fmt: skip
    text = bench_tables.compile_table(record)
    assert "93 batches in 3 bucketed" in text and "3 graphs and 2 recompiles" in text
    assert "| 20x48 | 60 | 61 | 0.500 | 0.400 | 1.25x |" in text


def test_a_bench_block_names_its_file_and_commit(tmp_path: Path) -> None:
    record = {"command": "python benchmarks/x.py", "source": {"commit": "abc1234", "cpu": "C"},
              "rows": []}  # fmt: skip
    (tmp_path / "metrics" / "bench").mkdir(parents=True)
    (tmp_path / "metrics" / "bench" / "step_calls.json").write_text(json.dumps(record))
    text = blocks.BLOCKS["STEP_CALLS"].render(blocks.Inputs(tmp_path))
    assert "`metrics/bench/step_calls.json`" in text and "`abc1234`" in text
    with pytest.raises(blocks.InputError, match=r"lr_batch\.json"):
        blocks.BLOCKS["LR_BATCH"].render(blocks.Inputs(tmp_path))
