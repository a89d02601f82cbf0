"""The generated tables of README.md and docs/: results over seeds, the paper's tables, the
experiment record. Every function here is pure: parsed files in, Markdown out.

Every number comes from a file the pipeline or DVC wrote, never typed by hand:

- the results tables from ``metrics/eval_detail.json`` (:mod:`decamp.eval.summary`): per
  method mean ± std over the seeds (:func:`results_table`), and seed by seed
  (:func:`per_seed_table`);
- the experiment tables from a snapshot of ``dvc exp show --json`` (:func:`snapshot_from_dvc`,
  committed as ``metrics/experiments.json``, since DVC's experiment refs are not): each
  experiment (a ``dvc exp run`` of the DAG, over its ``seeds``) is one row, read from its
  declared ``metrics/eval.json`` (means, std, gain), its params and, where the snapshot has it,
  its ``metrics/eval_detail.json`` (per-seed values). :func:`table_iv` lays out the component
  ablation (paper Table IV), :func:`sweep_table` the gain against one param (label fraction,
  pre-training epochs: the analogue of the paper's Fig. 3), :func:`single_agent_table` the
  paper's Table II, :func:`experiments_table` any other named family (the pools);
- console blocks from a committed transcript (:func:`console_blocks`).

A generated block of a Markdown file is the text between ``<!-- NAME:BEGIN -->`` and
``<!-- NAME:END -->`` (:func:`replace_block`); :mod:`tools.results.blocks` maps each name to
its generator and its input files.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from decamp.eval.summary import (
    CONSTANT_VELOCITY,
    EVAL_HEADLINE,
    GAIN,
    PRETRAINED,
    SCRATCH,
    SINGLE_AGENT_HEADLINE,
    STD,
)
from decamp.params import NEUTRAL_LEAVES, REMOVED

_Run = TypeVar("_Run")

#: Methods in table order.
METHODS = (PRETRAINED, SCRATCH, CONSTANT_VELOCITY)
#: Metrics of the results table (multi-world task), with their labels.
RESULTS_METRICS = {
    "AvgMinFDE": "AvgMinFDE (m)",
    "AvgMinADE": "AvgMinADE (m)",
    "ActorMR": "ActorMR",
    "avgBrierMinFDE": "avgBrierMinFDE",
    "AvgMinADE_indep": "AvgMinADE, indep. min (m)",
    "WorldCollisionRate": "world collision rate",
    "WinnerShareMin": "least-winning world's share",
}
#: The same for the single-agent task (the paper's Table II).
SINGLE_AGENT_METRICS = {
    "minFDE": "minFDE (m)",
    "minADE": "minADE (m)",
    "MR": "MR",
    "brierMinFDE": "brier-minFDE",
}
#: The score table's columns (:func:`score_table`): detail key, label, decimals.
SCORE_COLUMNS = (
    ("WorldSpread", "world spread (m)", 2),
    ("MeanWorldFDE", "mean over worlds of FDE (m)", 2),
    ("AvgMinFDE", "AvgMinFDE (m)", 2),
    ("DiversityGain", "diversity gain (%)", 1),
    ("ScoreCE", "score CE on k*", 3),
    ("MarginalCE", "marginal CE", 3),
    ("MarginalCE_LOO", "marginal CE, leave-one-out", 3),
    ("Top1Hit", "top-1 hit", 3),
    ("MajorityShare", "most frequent world's share", 3),
)
#: The four headline metrics of each task, in the order (FDE, ADE, miss rate, Brier-FDE): a
#: model "beats constant velocity" on a seed when it is lower on all four.
HEADLINE = {"multi_world": EVAL_HEADLINE, "single_agent": SINGLE_AGENT_HEADLINE}
#: The detail kept per method in a snapshot: the tables' metrics and the scene count.
DETAIL_METRICS = (*RESULTS_METRICS, *SINGLE_AGENT_METRICS, "num_evaluated_scenes")
#: Table IV's rows: (label, pretrain.alignment, pretrain.spatial, pretrain.motion); the
#: first row, no pre-training, is the scratch twin.
TABLE_IV_ROWS = (
    ("none (scratch)", None, None, None),
    ("L_a + L_s", True, True, False),
    ("L_a + L_m", True, False, True),
    ("L_s + L_m", False, True, True),
    ("L_a + L_s + L_m", True, True, True),
)
EVAL_FILE = "metrics/eval.json"
PARAMS_FILE = "params.yaml"
#: The rev of the workspace entry of ``dvc exp show`` (never a row: it may be uncommitted).
WORKSPACE = "workspace"
#: What a snapshot says it was made from.
SNAPSHOT_SOURCE = "dvc exp show --json --all-commits (python -m tools.results --save-experiments)"
#: Characters of a commit hash shown in a table.
SHORT_REV = 7
#: Params never listed as an experiment's overrides (their own column, or per-seed copies).
SEEDED_KEYS = ("seeds", "data.seed", "mask.seed", "pretrain.seed", "finetune.seed")


def _pm(mean: float | None, std: float | None, digits: int = 3) -> str:
    if mean is None or not math.isfinite(mean):
        return "–"
    if std is None or not math.isfinite(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _num(value: float | None, digits: int = 3) -> str:
    return _pm(value, None, digits)


def _task(methods: Mapping[str, Mapping[str, Any]]) -> str:
    """``single_agent`` when the methods' metrics lack AvgMinFDE (a Table II run)."""
    return "single_agent" if "AvgMinFDE" not in methods[next(iter(methods))] else "multi_world"


def _order(methods: Iterable[str]) -> list[str]:
    names = list(methods)
    return [m for m in METHODS if m in names] + [m for m in names if m not in METHODS]


def results_table(detail: Mapping[str, Any]) -> str:
    """Markdown: per method, mean ± std over the seeds of every results metric, then the
    gain line (from ``metrics/eval_detail.json``)."""
    methods = detail["methods"]
    shown = SINGLE_AGENT_METRICS if _task(methods) == "single_agent" else RESULTS_METRICS
    order = _order(methods)
    head = "| method | " + " | ".join(shown.values()) + " |"
    rule = "|---|" + "---|" * len(shown)
    rows = []
    for method in order:
        stats = methods[method]
        cells = [_pm(stats[k]["mean"], stats[k]["std"]) if k in stats else "–" for k in shown]
        rows.append(f"| {method} | " + " | ".join(cells) + " |")
    seeds = detail["seeds"]
    lines = [head, rule, *rows, ""]
    primary = next(iter(shown))
    n = methods[order[0]].get("num_evaluated_scenes", {}).get("mean")
    scenes = f" on {int(n)} validation scenes each" if n else ""
    lines.append(f"Mean ± std over {len(seeds)} seeds ({', '.join(map(str, seeds))}){scenes}.")
    gain = detail.get(GAIN, {}).get(primary)
    if gain:
        per_seed = ", ".join(f"{g:+.1f} %" for g in gain["per_seed"])
        lines.append(
            f"Pre-training gain on {primary} ((scratch − pretrained) / scratch): "
            f"**{gain['mean']:+.1f} % ± {gain['std']:.1f}** (per seed: {per_seed})."
        )
    return "\n".join(lines)


def score_table(detail: Mapping[str, Any]) -> str:
    """Markdown: per learned model, whether its worlds differ and whether its scores read
    the scene (:data:`SCORE_COLUMNS`, mean ± std over the seeds of
    ``metrics/eval_detail.json``; see :mod:`decamp.eval.metrics` for each figure).
    Methods without scores (constant velocity's tied worlds) are left out."""
    methods = detail["methods"]
    order = [m for m in METHODS if m in methods] + [m for m in methods if m not in METHODS]
    head = "| method | " + " | ".join(label for _, label, _ in SCORE_COLUMNS) + " |"
    rows = [head, "|---|" + "---|" * len(SCORE_COLUMNS)]
    for method in order:
        stats = methods[method]
        if stats.get("ScoreCE", {}).get("mean") is None:
            continue
        cells = [
            _pm(stats[k]["mean"], stats[k]["std"], digits) if k in stats else "–"
            for k, _, digits in SCORE_COLUMNS
        ]
        rows.append(f"| {method} | " + " | ".join(cells) + " |")
    if len(rows) == 2:
        rows.append("| – |" + " – |" * len(SCORE_COLUMNS))
    seeds = detail["seeds"]
    rows += [
        "",
        f"Mean ± std over {len(seeds)} seeds ({', '.join(map(str, seeds))}). World spread: the "
        "mean over scored agents and pairs of worlds of the distance between the two worlds' "
        "final positions. Diversity gain: (mean over worlds of FDE − AvgMinFDE) / mean. "
        "k*: the metric's best world (least mean FDE over SCORED ∪ FOCAL). Score CE: mean "
        "−log p(k*); marginal CE: the same for constant probabilities equal to the worlds' "
        "winner shares on the same scenes (their entropy: in-sample, the least any "
        "scene-blind scores reach, so optimistic for the marginal); leave-one-out: each scene "
        "scored by the other scenes' add-one shares, what a constant learnt elsewhere pays. "
        "Top-1 hit: share of "
        "scenes whose top-scored world is k*, against always naming the most frequent winner.",
    ]
    return "\n".join(rows)


#: The keys of ``params.yaml`` that describe the default's setting beside its results table.
SETTING_KEYS = (
    "data.source",
    "data.synthetic.train",
    "finetune.label_fraction",
    "data.synthetic.val",
    "pretrain.epochs",
    "pretrain.batch_size",
    "finetune.epochs",
    "model.dim",
)


def setting_line(params: Mapping[str, Any]) -> str:
    """One line naming the :data:`SETTING_KEYS` values of a (nested) ``params.yaml``."""
    flat = _flatten(params)
    shown = ", ".join(f"`{k}={flat[k]}`" for k in SETTING_KEYS if k in flat)
    return f"Setting (`{PARAMS_FILE}`): {shown}."


def _per_seed(detail: Mapping[str, Any], method: str, metric: str) -> list[float | None]:
    values = detail["methods"].get(method, {}).get(metric, {}).get("per_seed")
    return list(values) if values is not None else [None] * len(detail["seeds"])


def _beats(
    detail: Mapping[str, Any], method: str, metrics: Sequence[str], baseline: str
) -> list[bool | None]:
    """Per seed: ``method`` lower than ``baseline`` on every metric (None: a value missing)."""
    out: list[bool | None] = []
    for i in range(len(detail["seeds"])):
        pairs = [
            (_per_seed(detail, method, m)[i], _per_seed(detail, baseline, m)[i]) for m in metrics
        ]
        if any(a is None or b is None for a, b in pairs):
            out.append(None)
        else:
            out.append(all(a < b for a, b in pairs))  # type: ignore[operator]
    return out


def _count(flags: Sequence[bool | None]) -> str:
    known = [f for f in flags if f is not None]
    return f"{sum(known)}/{len(flags)}" if len(known) == len(flags) else "–"


def per_seed_table(detail: Mapping[str, Any]) -> str:
    """Markdown: one row per seed (from ``metrics/eval_detail.json``): the primary metric of
    each method, the gain, the miss rates, the Brier − FDE gap of the scores (uniform scores
    over K = 6 give 0.694) and whether each model beats constant velocity on all four
    headline metrics."""
    methods = detail["methods"]
    fde, _, mr, brier = HEADLINE[_task(methods)]
    models = [m for m in (PRETRAINED, SCRATCH) if m in methods]
    has_cv = CONSTANT_VELOCITY in methods
    shown = [*models, *([CONSTANT_VELOCITY] if has_cv else [])]
    names = {PRETRAINED: "pretrained", SCRATCH: "scratch", CONSTANT_VELOCITY: "CV"}
    label = " / ".join(names.get(m, m) for m in shown)
    head = [f"{names.get(m, m)} {fde}" for m in shown]
    head += ["gain", f"{mr} {label}", f"{brier} − {fde} {' / '.join(names[m] for m in models)}"]
    if has_cv:
        head.append(f"beats CV on all four: {' / '.join(names[m] for m in models)}")
    rows = ["| seed | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    gains = detail.get(GAIN, {}).get(fde, {}).get("per_seed") or [None] * len(detail["seeds"])
    beats = {m: _beats(detail, m, HEADLINE[_task(methods)], CONSTANT_VELOCITY) for m in models}
    for i, seed in enumerate(detail["seeds"]):
        cells = [_num(_per_seed(detail, m, fde)[i]) for m in shown]
        cells.append("–" if gains[i] is None else f"{gains[i]:+.1f} %")
        cells.append(" / ".join(_num(_per_seed(detail, m, mr)[i]) for m in shown))
        gaps = []
        for m in models:
            b, f = _per_seed(detail, m, brier)[i], _per_seed(detail, m, fde)[i]
            gaps.append("–" if b is None or f is None else f"{b - f:.3f}")
        cells.append(" / ".join(gaps))
        if has_cv:
            flags = [beats[m][i] for m in models]
            cells.append(" / ".join("–" if f is None else ("yes" if f else "no") for f in flags))
        rows.append(f"| {seed} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


@dataclass(frozen=True)
class Experiment:
    """One DVC experiment (or a baseline commit) as ``dvc exp show --json`` reports it."""

    name: str
    params: dict[str, Any]
    metrics: dict[str, Any]
    #: when it ran (ISO 8601, as DVC reports it; "" if unknown): the newest run of a name wins
    timestamp: str = ""
    #: its git rev (an experiment's commit, or the baseline commit itself)
    rev: str = ""
    #: the commit it was run on ("" for a baseline)
    baseline: str = ""
    #: its ``metrics/eval_detail.json``, reduced (:func:`reduce_detail`); None if unknown
    detail: dict[str, Any] | None = None


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def _data(rev: Mapping[str, Any]) -> tuple[dict[str, Any] | None, dict[str, Any] | None, str]:
    data = rev.get("data") or {}
    metrics = ((data.get("metrics") or {}).get(EVAL_FILE) or {}).get("data")
    params = ((data.get("params") or {}).get(PARAMS_FILE) or {}).get("data")
    return metrics, params, str(data.get("timestamp") or "")


#: ``executor.state`` values of an experiment whose results are final (None: DVC dropped the
#: executor once the experiment ended).
FINISHED_STATES = (None, "success")


def _experiment(rev: Mapping[str, Any], baseline: str = "") -> Experiment | None:
    metrics, params, timestamp = _data(rev)
    if not metrics or not params:
        return None
    name = rev.get("name") or str(rev.get("rev", ""))[:SHORT_REV]
    return Experiment(name, _flatten(params), metrics, timestamp, str(rev.get("rev", "")), baseline)


def experiments_from_dvc(exp_show: Sequence[Mapping[str, Any]]) -> list[Experiment]:
    """Every finished experiment with evaluation metrics in ``dvc exp show --json`` output
    (the baseline commits not included), each with the commit it hangs off.

    A queued, running or failed experiment (its group's ``executor.state``) is left out: a
    running one shows its workspace, which holds the baseline's metrics until it ends.
    """
    out: list[Experiment] = []
    for entry in exp_show:
        for group in entry.get("experiments") or []:
            if (group.get("executor") or {}).get("state") not in FINISHED_STATES:
                continue
            for rev in group.get("revs") or []:
                found = _experiment(rev, str(entry.get("rev", "")))
                if found is not None:
                    out.append(found)
    return out


def baselines_from_dvc(exp_show: Sequence[Mapping[str, Any]]) -> dict[str, Experiment]:
    """The commits of ``dvc exp show --json`` output (not the workspace), by full rev, each
    with its committed params and metrics (metrics ``{}`` where the commit has none)."""
    out: dict[str, Experiment] = {}
    for entry in exp_show:
        rev = str(entry.get("rev", ""))
        metrics, params, timestamp = _data(entry)
        if rev and rev != WORKSPACE and params:
            out[rev] = Experiment(rev[:SHORT_REV], _flatten(params), metrics or {}, timestamp, rev)
    return out


def newest_per_name(experiments: Iterable[Experiment], prefix: str) -> list[Experiment]:
    """The experiments named ``<prefix>*``, one per name — its newest run, since a name is
    reused on every commit the tables are regenerated on — newest first."""
    named = [e for e in experiments if e.name.startswith(prefix)]
    newest = _newest_by_name(named, name=lambda e: e.name, timestamp=lambda e: e.timestamp)
    return sorted(newest, key=lambda e: e.timestamp, reverse=True)


def latest_run(experiments: Iterable[Experiment], prefix: str) -> list[Experiment]:
    """The last run of a section-4 table's family: of the newest run of each name
    ``<prefix>*`` (:func:`newest_per_name`), those on the commit the newest of them ran on,
    newest first. Its `make` target re-runs the whole family on one commit, so a table never
    mixes rows of an older default with today's: a name the last run left out drops from the
    table (its run stays in the snapshot)."""
    pool = newest_per_name(experiments, prefix)
    return [e for e in pool if e.baseline == pool[0].baseline] if pool else []


def _newest_by_name(
    runs: Iterable[_Run], name: Callable[[_Run], str], timestamp: Callable[[_Run], str]
) -> list[_Run]:
    """Per name the run with the latest timestamp (on a tie, the later in ``runs``), in the
    order the names first appear: the one rule of :func:`newest_per_name` (experiments) and
    :func:`merge_snapshots` (snapshot records)."""
    newest: dict[str, _Run] = {}
    for run in runs:
        kept = newest.get(name(run))
        if kept is None or timestamp(run) >= timestamp(kept):
            newest[name(run)] = run
    return list(newest.values())


def reduce_detail(detail: Mapping[str, Any]) -> dict[str, Any]:
    """The part of an ``eval_detail.json`` the tables read: the seeds, the gain, and per
    method the :data:`DETAIL_METRICS` it has."""
    methods = {
        method: {k: stats[k] for k in DETAIL_METRICS if k in stats}
        for method, stats in detail["methods"].items()
    }
    return {"seeds": list(detail["seeds"]), "methods": methods, GAIN: dict(detail.get(GAIN, {}))}


def _overrides(exp: Experiment, base: Mapping[str, Any] | None) -> dict[str, Any]:
    """The params of ``exp`` that differ from (or are absent in) ``base`` (flat params: its
    baseline's, or today's params.yaml); all of them when ``base`` is None."""
    if base is None:
        return dict(exp.params)
    return {k: v for k, v in exp.params.items() if k not in base or base[k] != v}


def _base_params(base: Experiment | None) -> dict[str, Any] | None:
    return None if base is None else base.params


def snapshot_from_dvc(
    exp_show: Sequence[Mapping[str, Any]],
    prefixes: Sequence[str],
    details: Mapping[str, Mapping[str, Any] | None],
) -> dict[str, Any]:
    """The committed record of the experiments the tables read: the newest run of every
    experiment named ``<prefix>*`` and the commits they were run on.

    Args:
        exp_show: ``dvc exp show --json --all-commits`` output.
        prefixes: experiment-name prefixes to keep (the tables' families).
        details: experiment rev → its ``metrics/eval_detail.json`` (None: not found).

    Returns:
        ``{"source", "baselines": {rev: {timestamp, params, metrics}}, "experiments": [...]}``;
        an experiment's ``params`` are only those that differ from its baseline's (an
        experiment's params are its commit's params.yaml with ``-S`` overrides, so no key of
        the baseline is ever missing from it).
    """
    every = experiments_from_dvc(exp_show)
    kept = sorted(
        {e.name: e for p in prefixes for e in newest_per_name(every, p)}.values(),
        key=lambda e: (e.timestamp, e.name),
    )
    bases = baselines_from_dvc(exp_show)
    experiments = []
    for exp in kept:
        detail = details.get(exp.rev)
        experiments.append(
            {
                "name": exp.name,
                "rev": exp.rev,
                "baseline": exp.baseline,
                "timestamp": exp.timestamp,
                "params": _overrides(exp, _base_params(bases.get(exp.baseline))),
                "metrics": exp.metrics,
                "detail": None if detail is None else reduce_detail(detail),
            }
        )
    baselines = {
        rev: {"timestamp": b.timestamp, "params": b.params, "metrics": b.metrics}
        for rev, b in bases.items()
    }
    return _record(SNAPSHOT_SOURCE, experiments, baselines)


def _record(
    source: str, experiments: list[dict[str, Any]], baselines: Mapping[str, Any]
) -> dict[str, Any]:
    """A snapshot record: ``experiments`` by (timestamp, name), only the baselines they use."""
    used = {e["baseline"] for e in experiments}
    return {
        "source": source,
        "baselines": {rev: b for rev, b in sorted(baselines.items()) if rev in used},
        "experiments": sorted(experiments, key=lambda e: (e["timestamp"], e["name"])),
    }


def merge_snapshots(previous: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
    """``new`` over ``previous`` (both :func:`snapshot_from_dvc` records): per experiment name
    the newer run, so experiments recorded in another clone stay in the record. DVC keeps its
    experiment refs in the clone that ran them; the committed snapshot is the project's.

    Returns:
        The merged record, experiments by (timestamp, name), only the baselines they use.
    """
    runs = _newest_by_name(
        [*previous.get("experiments", []), *new.get("experiments", [])],
        name=lambda e: e["name"],
        timestamp=lambda e: e["timestamp"],
    )
    bases = {**previous.get("baselines", {}), **new.get("baselines", {})}
    return _record(new.get("source", SNAPSHOT_SOURCE), runs, bases)


def experiments_from_snapshot(
    snapshot: Mapping[str, Any],
) -> tuple[list[Experiment], dict[str, Experiment]]:
    """The experiments and baselines of a :func:`snapshot_from_dvc` record, with every
    experiment's params completed from its baseline's.

    Raises:
        ValueError: an experiment names a baseline the snapshot lacks.
    """
    baselines = {
        rev: Experiment(rev[:SHORT_REV], dict(b["params"]), dict(b["metrics"]), b["timestamp"], rev)
        for rev, b in snapshot.get("baselines", {}).items()
    }
    out = []
    for e in snapshot.get("experiments", []):
        base = baselines.get(e["baseline"])
        if base is None:
            raise ValueError(
                f"experiment {e['name']}: baseline {e['baseline']} not in the snapshot"
            )
        out.append(
            Experiment(
                e["name"],
                {**base.params, **e["params"]},
                dict(e["metrics"]),
                e["timestamp"],
                e["rev"],
                e["baseline"],
                e.get("detail"),
            )
        )
    return out, baselines


def _cell(exp: Experiment, method: str, metric: str, with_std: bool = True) -> str:
    mean = exp.metrics.get(method, {}).get(metric)
    std = exp.metrics.get(STD, {}).get(method, {}).get(metric) if with_std else None
    return _pm(mean, std)


def _gain(exp: Experiment, metric: str) -> str:
    g = exp.metrics.get(GAIN, {})
    if metric not in g or g[metric] is None:
        return "–"
    worst = g.get(f"{metric}_worst_seed")
    return f"{g[metric]:+.1f} %" + ("" if worst is None else f" (worst seed {worst:+.1f} %)")


def _seeds(exp: Experiment) -> str:
    return str(len(exp.params.get("seeds", [])) or "?")


def table_iv(experiments: Iterable[Experiment], prefix: str = "table4-") -> str:
    """The paper's Table IV from the experiments named ``<prefix>*`` (their
    :func:`latest_run`): one row per combination of the three terms, the first row the
    scratch twin (no pre-training) of the newest of them."""
    pool = latest_run(experiments, prefix)
    metrics = ("AvgMinFDE", "AvgMinADE", "ActorMR")
    head = "| pre-training terms | " + " | ".join(metrics) + " | gain on AvgMinFDE | seeds |"
    rule = "|---|" + "---|" * (len(metrics) + 2)
    rows = [head, rule]
    for label, align, spatial, motion in TABLE_IV_ROWS:
        if align is None:
            match = pool[:1]
            method = SCRATCH
        else:
            match = [
                e
                for e in pool
                if (
                    e.params.get("pretrain.alignment"),
                    e.params.get("pretrain.spatial"),
                    e.params.get("pretrain.motion"),
                )
                == (align, spatial, motion)
            ]
            method = PRETRAINED
        if not match:
            rows.append(f"| {label} | " + " | ".join("–" for _ in metrics) + " | – | – |")
            continue
        exp = match[0]
        cells = [_cell(exp, method, m, with_std=m == "AvgMinFDE") for m in metrics]
        gain = "–" if method == SCRATCH else _gain(exp, "AvgMinFDE")
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {gain} | {_seeds(exp)} |")
    return "\n".join(rows)


def sweep_baseline(
    experiments: Iterable[Experiment], prefix: str, baselines: Mapping[str, Experiment]
) -> Experiment | None:
    """The commit the newest ``<prefix>*`` experiment ran on (the default a sweep varies),
    as a row of :func:`sweep_table`; None without experiments or that commit's metrics."""
    pool = latest_run(experiments, prefix)
    base = baselines.get(pool[0].baseline) if pool else None
    return base if base is not None and base.metrics else None


def sweep_table(
    experiments: Iterable[Experiment],
    prefix: str,
    param: str,
    baseline: Experiment | None = None,
) -> str:
    """Pre-trained vs scratch against one param, from the experiments named ``<prefix>*``
    (sorted by the param's value).

    ``baseline`` (the commit the sweep ran on: the default DAG, :func:`sweep_baseline`) is a
    row too, marked ``(default)``, when no sweep experiment has its value of ``param``: the
    sweep need not re-run the default.
    """
    pool = [e for e in latest_run(experiments, prefix) if param in e.params]
    values = {e.params[param] for e in pool}
    if baseline is not None and param in baseline.params and baseline.params[param] not in values:
        pool.append(baseline)
    pool.sort(key=lambda e: e.params[param])
    head = f"| {param} | pretrained AvgMinFDE | scratch AvgMinFDE | gain | pretrained ActorMR |"
    rows = [head, "|---|---|---|---|---|"]
    for e in pool:
        value = f"{e.params[param]}" + (" (default)" if e is baseline else "")
        rows.append(
            f"| {value} | {_cell(e, PRETRAINED, 'AvgMinFDE')} | "
            f"{_cell(e, SCRATCH, 'AvgMinFDE')} | {_gain(e, 'AvgMinFDE')} | "
            f"{_cell(e, PRETRAINED, 'ActorMR', with_std=False)} |"
        )
    if len(rows) == 2:
        rows.append("| – | – | – | – | – |")
    return "\n".join(rows)


def single_agent_table(experiments: Iterable[Experiment], prefix: str = "single-") -> str:
    """The single-agent task (paper Table II) from the family ``<prefix>*``'s last run
    (:func:`latest_run`): per experiment, in name order, one row per method (mean ± std over
    its seeds), then its seeds and the gain on minFDE."""
    pool = sorted(latest_run(experiments, prefix), key=lambda e: e.name)
    head = "| method | " + " | ".join(SINGLE_AGENT_METRICS.values()) + " |"
    rule = "|---|" + "---|" * len(SINGLE_AGENT_METRICS)
    if not pool:
        return "\n".join([head, rule, "| – |" + " – |" * len(SINGLE_AGENT_METRICS)])
    blocks = []
    for exp in pool:
        rows = [head, rule]
        for method in METHODS:
            if method in exp.metrics:
                cells = [_cell(exp, method, m) for m in SINGLE_AGENT_METRICS]
                rows.append(f"| {method} | " + " | ".join(cells) + " |")
        seeds = ", ".join(str(s) for s in exp.params.get("seeds", []))
        rows.append("")
        rows.append(
            f"Experiment `{exp.name}`, {_seeds(exp)} seeds ({seeds or '?'}); "
            f"pre-training gain on minFDE: {_gain(exp, 'minFDE')}."
        )
        blocks.append("\n".join(rows))
    return "\n\n".join(blocks)


def _format_overrides(overrides: Mapping[str, Any]) -> str:
    shown = {
        k: v
        for k, v in sorted(overrides.items())
        if k not in SEEDED_KEYS and k.rsplit(".", 1)[-1] not in NEUTRAL_LEAVES
    }
    return ", ".join(f"`{k}={v}`" for k, v in shown.items()) or "(none)"


def experiments_table(
    experiments: Iterable[Experiment],
    prefix: str,
    baselines: Mapping[str, Experiment],
    current: Mapping[str, Any] | None = None,
) -> str:
    """One row per experiment named ``<prefix>*`` (its newest run; oldest first): the params
    it overrides, its seeds, both models' AvgMinFDE, the gain (per seed where the snapshot has
    the experiment's detail), the miss rates and on how many seeds each model beats constant
    velocity on all four headline metrics.

    The overrides are those on ``current`` (a params.yaml as plain data: what ``-S`` would
    reproduce the run with today, so a run stays readable after the defaults move; a key
    removed since (:data:`decamp.params.REMOVED`) at the value the code now runs is none), or
    on the experiment's baseline commit when ``current`` is None."""
    today = None if current is None else _flatten(current)
    pool = sorted(newest_per_name(experiments, prefix), key=lambda e: (e.timestamp, e.name))
    head = (
        "| experiment | overrides | seeds | pretrained AvgMinFDE | scratch AvgMinFDE | gain "
        "(per seed) | ActorMR pretrained / scratch / CV | beats CV on all four: pretrained / "
        "scratch |"
    )
    rows = [head, "|---|" + "---|" * 7]
    fde = HEADLINE["multi_world"][0]
    for e in pool:
        seeds = ", ".join(map(str, e.params.get("seeds", []))) or "?"
        base = _base_params(baselines.get(e.baseline)) if today is None else today
        overrides = _format_overrides(
            {
                k: v
                for k, v in _overrides(e, base).items()
                if today is None or k not in REMOVED or not REMOVED[k].ran(v)
            }
        )
        gain = _gain(e, fde)
        beats = "–"
        if e.detail is not None:
            g = e.detail.get(GAIN, {}).get(fde)
            if g:
                per_seed = " / ".join(f"{v:+.1f}" for v in g["per_seed"])
                gain = f"{g['mean']:+.1f} % ± {g['std']:.1f} ({per_seed})"
            if CONSTANT_VELOCITY in e.detail["methods"]:
                beats = " / ".join(
                    _count(_beats(e.detail, m, HEADLINE["multi_world"], CONSTANT_VELOCITY))
                    for m in (PRETRAINED, SCRATCH)
                )
        mr = " / ".join(_cell(e, m, "ActorMR", with_std=False) for m in METHODS)
        rows.append(
            f"| `{e.name}` | {overrides} | {seeds} | {_cell(e, PRETRAINED, fde)} | "
            f"{_cell(e, SCRATCH, fde)} | {gain} | {mr} | {beats} |"
        )
    if len(rows) == 2:
        rows.append("| – |" + " – |" * 7)
    return "\n".join(rows)


def provenance(experiments: Sequence[Experiment]) -> str:
    """The commits ``experiments`` ran on, in order of first use, as ``a``, ``b``."""
    revs = list(dict.fromkeys(e.baseline[:SHORT_REV] for e in experiments if e.baseline))
    return ", ".join(f"`{r}`" for r in revs)


#: One ``key: value  # note`` line of params.yaml (the value and the note optional).
_PARAMS_LINE = re.compile(r"^(?P<indent> *)(?P<key>[A-Za-z_]\w*):(?P<rest>.*)$")
#: Where a value ends and its inline note begins.
_NOTE = re.compile(r"\s+#\s?")


@dataclass(frozen=True)
class ParamLine:
    """One leaf key of ``params.yaml`` as written: its value's text and its comments."""

    key: str
    value: str
    note: str


def params_lines(text: str) -> list[ParamLine]:
    """Every leaf key of a ``params.yaml`` text (dotted, in file order), with the comment
    lines right above it and its inline comment joined as its note.

    A section is a key with nothing after the colon; nesting is by indentation. A blank line
    ends a run of comment lines, so the file's header belongs to no key.
    """
    out: list[ParamLine] = []
    stack: list[tuple[int, str]] = []
    pending: list[str] = []
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped:
            pending = []
            continue
        if stripped.startswith("#"):
            pending.append(stripped.lstrip("#").strip())
            continue
        match = _PARAMS_LINE.match(line)
        if match is None:
            raise ValueError(f"params.yaml: cannot read line {line!r}")
        indent, key = len(match["indent"]), match["key"]
        while stack and stack[-1][0] >= indent:
            stack.pop()
        # a leading space, so that a line with a note and no value splits too
        value, *inline = _NOTE.split(" " + match["rest"].strip(), maxsplit=1)
        note = " ".join([*pending, *(n.strip() for n in inline)])
        value = value.strip()
        pending = []
        if not value:
            stack.append((indent, key))
            continue
        out.append(ParamLine(".".join([*(k for _, k in stack), key]), value, note))
    return out


def params_table(lines: Sequence[ParamLine], allowed: Mapping[str, str], section: str) -> str:
    """Markdown: the keys of ``section`` (a top-level key or section of params.yaml) with
    their default as written, what validation accepts (``allowed``, from
    :func:`decamp.params.describe`) and the file's comment.

    Raises:
        ValueError: no key in ``section``.
    """
    rows = ["| key | default | allowed | note |", "|---|---|---|---|"]
    for line in lines:
        if line.key == section or line.key.startswith(f"{section}."):
            cells = [f"`{line.key}`", f"`{line.value}`", allowed.get(line.key, "–"), line.note]
            rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    if len(rows) == 2:
        raise ValueError(f"params.yaml: no key in section {section!r}")
    return "\n".join(rows)


#: A transcript's command line: ``$ command``.
COMMAND_PREFIX = "$ "
#: A transcript's provenance line: ``# text``.
NOTE_PREFIX = "# "


def console_blocks(transcript: str) -> str:
    """Markdown of a console transcript: its ``# `` lines as a paragraph, then one
    ``console`` code block per ``$ command`` with the output that follows it.

    Raises:
        ValueError: a transcript with output before its first command, or no command.
    """
    notes: list[str] = []
    blocks: list[list[str]] = []
    for line in transcript.rstrip("\n").splitlines():
        if line.startswith(COMMAND_PREFIX):
            blocks.append([line])
        elif not blocks and line.startswith(NOTE_PREFIX):
            notes.append(line.removeprefix(NOTE_PREFIX))
        elif not blocks:
            raise ValueError(
                f"transcript: output before the first {COMMAND_PREFIX!r} line: {line!r}"
            )
        else:
            blocks[-1].append(line)
    if not blocks:
        raise ValueError(f"transcript: no {COMMAND_PREFIX!r} command line")
    parts = [" ".join(notes)] if notes else []
    for block in blocks:
        while block and not block[-1].strip():
            block.pop()
        parts.append("```console\n" + "\n".join(block) + "\n```")
    return "\n\n".join(parts)


_BLOCK = re.compile(r"<!-- ([A-Z][A-Z0-9_]*):BEGIN -->")


def block_names(text: str) -> list[str]:
    """The names of the generated blocks in ``text``, in order.

    Raises:
        ValueError: a block opened twice, or one without its END marker.
    """
    names = _BLOCK.findall(text)
    for name in names:
        if names.count(name) > 1:
            raise ValueError(f"block {name} appears {names.count(name)} times")
        if f"<!-- {name}:END -->" not in text:
            raise ValueError(f"block {name} has no <!-- {name}:END --> marker")
    return names


def replace_block(text: str, name: str, content: str) -> str:
    """``text`` with its ``<!-- NAME:BEGIN -->`` … ``<!-- NAME:END -->`` block replaced.

    Raises:
        ValueError: the block is missing.
    """
    begin, end = f"<!-- {name}:BEGIN -->", f"<!-- {name}:END -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise ValueError(f"no {begin} ... {end} block to replace")
    return pattern.sub(lambda _: f"{begin}\n{content}\n{end}", text)


#: The score variants of ``metrics/score_probe.json`` (tools/score_probe.py), in table order.
PROBE_VARIANTS = (
    ("model", "the model's raw scores"),
    ("train_shares", "constant: the labelled train scenes' winner shares"),
    ("unlabelled_shares", "constant: the unlabelled train scenes' winner shares"),
    ("temperature_bias_train", "calibrated (T, b_k) on the labelled train scenes"),
    ("temperature_bias_unlabelled", "calibrated (T, b_k) on the unlabelled train scenes"),
    ("stored_calibration", "the scores as the model file gives them (its calibration)"),
    ("probe", "probe on the frozen features, trained on the labelled train scenes"),
    ("probe_unlabelled", "probe on the frozen features, trained on the unlabelled train scenes"),
    ("probe_cv", "probe on the frozen features, 5-fold on val"),
    ("marginal_loo", "constant: val's own winner shares, leave-one-out"),
)


def score_probe_table(probe: Mapping[str, Any]) -> str:
    """Per variant of the world scores, over every model of a score-probe snapshot: the score
    cross-entropy on k* minus the leave-one-out marginal's (per model, then the mean), the
    top-1 hit minus the most frequent world's share, and the Brier penalty
    (avgBrierMinFDE − AvgMinFDE) of the scores' softmax and of the probabilities
    ``eval.probabilities: brier`` reports for them."""
    models = probe["models"]
    names = [_probe_name(path) for path in models]
    head = (
        "| variant | score CE − leave-one-out marginal's, per model ("
        + ", ".join(names)
        + ") | mean | top-1 hit − most frequent world's share, mean | Brier penalty, mean: "
        "softmax / Brier-optimal |"
    )
    lines = [head, "|---|---|---|---|---|"]
    for key, label in PROBE_VARIANTS:
        if any(f"{key}_ce" not in m for m in models.values()):
            continue  # a snapshot from before the variant
        ce = [m[f"{key}_ce"] - m["marginal_ce_loo"] for m in models.values()]
        hit = [m[f"{key}_top1"] - m["majority_share"] for m in models.values()]
        brier = [m[f"{key}_brier"] for m in models.values()]
        optimal = [m[f"{key}_brier_optimal"] for m in models.values()]
        lines.append(
            f"| {label} | {' / '.join(f'{x:+.3f}' for x in ce)} | {_mean(ce):+.3f} "
            f"| {_mean(hit):+.3f} | {_mean(brier):.3f} / {_mean(optimal):.3f} |"
        )
    return "\n".join(lines)


def _probe_name(path: str) -> str:
    """``models/s0/finetune-pretrained.pt`` -> ``s0 pretrained``."""
    parts = path.split("/")
    stem = parts[-1].removesuffix(".pt").removeprefix("finetune-")
    return f"{parts[-2]} {stem}" if len(parts) >= 2 else stem


def _mean(xs: Sequence[float]) -> float:
    return sum(xs) / len(xs)
