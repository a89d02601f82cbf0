"""The generated blocks of README.md and docs/*.md: each block's generator and its inputs.

A block is the text between ``<!-- NAME:BEGIN -->`` and ``<!-- NAME:END -->``. Every block
is rendered from committed files only, so a test can regenerate each one on a fresh clone and
fail when a file no longer says what its inputs say:

- ``metrics/eval_detail.json``: the default DAG's results (``dvc repro``), beside
  ``params.yaml``'s setting;
- ``metrics/experiments.json``: the snapshot of ``dvc exp show --json`` that
  ``python -m tools.results --save-experiments`` writes after the experiment targets
  (``make table4``, ``make sweeps``, ...); DVC's experiment refs are local to a clone, the
  snapshot is not;
- ``metrics/console/<name>.txt``: a console transcript a make target recorded
  (``make expout``);
- ``params.yaml`` and :func:`decamp.params.describe`: the params tables of docs/pipeline.md.

:data:`BLOCKS` is the registry: a new block is one entry (a render function of
:class:`Inputs`). The table functions themselves are pure (:mod:`tools.results.tables`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import yaml

from decamp import atomic
from decamp.params import Params, describe
from tools.results.bench import (
    compile_table,
    derive_table,
    lr_table,
    provenance_line,
    step_calls_table,
)
from tools.results.tables import (
    Experiment,
    block_names,
    console_blocks,
    experiments_from_dvc,
    experiments_from_snapshot,
    experiments_table,
    latest_run,
    merge_snapshots,
    newest_per_name,
    params_lines,
    params_table,
    per_seed_table,
    provenance,
    replace_block,
    results_table,
    score_probe_table,
    score_table,
    setting_line,
    single_agent_table,
    snapshot_from_dvc,
    sweep_baseline,
    sweep_table,
    table_iv,
)

DETAIL_FILE = Path("metrics/eval_detail.json")
PARAMS_FILE = Path("params.yaml")
EXPERIMENTS_FILE = Path("metrics/experiments.json")
#: The score probe of the DAG's fine-tuned models (`make score-probe`).
PROBE_FILE = Path("metrics/score_probe.json")
CONSOLE_DIR = Path("metrics/console")
#: The benchmark records (``--out`` of benchmarks/step_calls_ab.py, compile_ab.py, lr_batch.py,
#: derive_ab.py).
BENCH_DIR = Path("metrics/bench")
BENCH_FILES = {
    "STEP_CALLS": BENCH_DIR / "step_calls.json",
    "COMPILE": BENCH_DIR / "compile.json",
    "LR_BATCH": BENCH_DIR / "lr_batch.json",
    "DERIVE": BENCH_DIR / "derive.json",
}
README = Path("README.md")
DOCS_DIR = Path("docs")
#: Characters of an md5 shown as a file's provenance.
SHORT_MD5 = 8
#: The command that writes a snapshot, and the one that lists the experiments.
EXP_SHOW = ("dvc", "exp", "show", "--json", "--all-commits")


class InputError(ValueError):
    """A block's input file is missing or unreadable."""


@dataclass(frozen=True)
class Family:
    """A family of DVC experiments: the names ``<prefix>*`` that make targets queue."""

    prefix: str
    #: the make target(s) that run it, as Markdown
    make: str


TABLE4 = Family("table4-", "`make table4`")
LABELS = Family("labels-", "`make sweeps`")
BUDGET = Family("budget-", "`make sweeps`")
SINGLE = Family("single-", "`make single-agent`")
#: The single-agent task's scene count against its step count.
STEPS = Family("steps-", "`make single-agent-steps`")
MASKS = Family("mask-", "`make mask-ratios`")
POOLS = Family("pool-", "the `make pool-…` targets or `dvc exp run -n pool-…`")
#: The default (or `make untried UNTRIED_SET=...`'s budget) on seeds nobody tuned on, natively
#: and, on an AVX-512 CPU, with an AVX2-only CPU's numerics.
UNTRIED = Family("seeds-", "`make untried`")
UNTRIED_AVX2 = Family("avx2-", "`make untried`, with the AVX2 settings")
#: Single levers tried on the default, one `dvc exp run -n lever-<name> -S ...` each.
LEVERS = Family("lever-", "`dvc exp run -n lever-… -S …`")
#: Every family a snapshot keeps.
FAMILIES = (TABLE4, LABELS, BUDGET, SINGLE, STEPS, MASKS, POOLS, UNTRIED, UNTRIED_AVX2, LEVERS)


class Inputs:
    """The committed files blocks are rendered from, each read once, on first use."""

    def __init__(self, root: Path = Path("."), experiments: Path = EXPERIMENTS_FILE) -> None:
        self.root = root
        self.experiments_file = experiments

    def _read(self, rel: Path, hint: str) -> str:
        path = self.root / rel
        try:
            return path.read_text()
        except FileNotFoundError as exc:
            raise InputError(f"{rel} not found ({hint})") from exc

    def _json(self, rel: Path, hint: str) -> Any:
        try:
            return json.loads(self._read(rel, hint))
        except json.JSONDecodeError as exc:
            raise InputError(f"{rel}: not valid JSON ({exc})") from exc

    @cached_property
    def probe(self) -> dict[str, Any]:
        """``metrics/score_probe.json``."""
        probe: dict[str, Any] = self._json(PROBE_FILE, "`make score-probe` writes it")
        return probe

    @cached_property
    def detail(self) -> dict[str, Any]:
        """``metrics/eval_detail.json``."""
        detail: dict[str, Any] = self._json(DETAIL_FILE, "run `dvc repro` first")
        return detail

    @cached_property
    def params_text(self) -> str:
        """``params.yaml`` as written (its comments document the keys)."""
        return self._read(PARAMS_FILE, "the project root holds it")

    @cached_property
    def params(self) -> dict[str, Any]:
        """``params.yaml``, as plain data."""
        try:
            raw = yaml.safe_load(self.params_text)
        except yaml.YAMLError as exc:
            raise InputError(f"{PARAMS_FILE}: not valid YAML ({exc})") from exc
        if not isinstance(raw, dict):
            raise InputError(f"{PARAMS_FILE}: expected a mapping of sections")
        return raw

    @cached_property
    def detail_md5(self) -> str:
        """The md5 of ``metrics/eval_detail.json`` (what ``dvc.lock`` records for it)."""
        return hashlib.md5((self.root / DETAIL_FILE).read_bytes()).hexdigest()

    @cached_property
    def snapshot(self) -> tuple[list[Experiment], dict[str, Experiment]]:
        """The experiments and baselines of ``metrics/experiments.json``."""
        raw = self._json(
            self.experiments_file, "`python -m tools.results --save-experiments` writes it"
        )
        try:
            return experiments_from_snapshot(raw)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{self.experiments_file}: not a snapshot ({exc})") from exc

    def bench(self, name: str) -> dict[str, Any]:
        """``metrics/bench/<file>.json`` of block ``name``."""
        path = BENCH_FILES[name]
        record: dict[str, Any] = self._json(path, "its benchmark's --out writes it")
        return record

    def transcript(self, name: str) -> str:
        """``metrics/console/<name>.txt``."""
        return self._read(CONSOLE_DIR / f"{name}.txt", f"`make {name}` records it")


def _from_detail(inputs: Inputs) -> str:
    return (
        f"*Generated by `make results` from `{DETAIL_FILE}` (md5 "
        f"`{inputs.detail_md5[:SHORT_MD5]}`, the output of `dvc repro`'s `summarize` stage).*"
    )


def _from_snapshot(inputs: Inputs, family: Family, rows: Sequence[Experiment]) -> str:
    if not rows:
        return (
            f"*No `{family.prefix}*` experiment in `{inputs.experiments_file}` yet (run by "
            f"{family.make}; then `make results` fills this block).*"
        )
    return (
        f"*Generated by `make results` from `{inputs.experiments_file}`: experiments "
        f"`{family.prefix}*` (run by {family.make}) on commit {provenance(rows)}.*"
    )


def _experiment_block(
    inputs: Inputs, family: Family, rows: Sequence[Experiment], table: str
) -> str:
    """The table and its provenance; the provenance alone while the family has no run."""
    note = _from_snapshot(inputs, family, rows)
    return f"{table}\n\n{note}" if rows else note


def _results(inputs: Inputs) -> str:
    table, setting = results_table(inputs.detail), setting_line(inputs.params)
    return f"{table}\n{setting}\n\n{_from_detail(inputs)}"


def _scores(inputs: Inputs) -> str:
    return f"{score_table(inputs.detail)}\n\n{_from_detail(inputs)}"


def _score_probe(inputs: Inputs) -> str:
    probe = inputs.probe
    src = probe["source"]
    return (
        f"{score_probe_table(probe)}\n\n*Generated by `make results` from `{PROBE_FILE}` "
        f"(`make score-probe`: tools/score_probe.py on the DAG's fine-tuned models of commit "
        f"`{src['commit']}`, on an {src['cpu']}).*"
    )


def _default_seeds(inputs: Inputs) -> str:
    return f"{per_seed_table(inputs.detail)}\n\n{_from_detail(inputs)}"


def _table4(inputs: Inputs) -> str:
    exps, _ = inputs.snapshot
    rows = latest_run(exps, TABLE4.prefix)
    return _experiment_block(inputs, TABLE4, rows, table_iv(exps, TABLE4.prefix))


def _sweep(family: Family, param: str) -> Callable[[Inputs], str]:
    def render(inputs: Inputs) -> str:
        exps, baselines = inputs.snapshot
        rows = latest_run(exps, family.prefix)
        default = sweep_baseline(exps, family.prefix, baselines)
        table = sweep_table(exps, family.prefix, param, default)
        block = _experiment_block(inputs, family, rows, table)
        if default is not None:
            block += (
                f" *The (default) row is commit `{default.name}`'s own `dvc repro`, the default"
                " of that commit.*"
            )
        return block

    return render


def _single(family: Family) -> Callable[[Inputs], str]:
    def render(inputs: Inputs) -> str:
        exps, _ = inputs.snapshot
        rows = latest_run(exps, family.prefix)
        return _experiment_block(inputs, family, rows, single_agent_table(exps, family.prefix))

    return render


def _family_table(family: Family, *, last_run: bool = False) -> Callable[[Inputs], str]:
    """One row per experiment of ``family`` (:func:`experiments_table`), its overrides on
    today's params.yaml; with ``last_run`` only those of the commit its newest ran on
    (:func:`latest_run`)."""

    def render(inputs: Inputs) -> str:
        exps, baselines = inputs.snapshot
        rows = (latest_run if last_run else newest_per_name)(exps, family.prefix)
        table = experiments_table(rows, family.prefix, baselines, inputs.params)
        return _experiment_block(inputs, family, rows, table)

    return render


def _console(name: str) -> Callable[[Inputs], str]:
    def render(inputs: Inputs) -> str:
        try:
            return console_blocks(inputs.transcript(name))
        except ValueError as exc:
            raise InputError(f"{CONSOLE_DIR / name}.txt: {exc}") from exc

    return render


def _params(section: str) -> Callable[[Inputs], str]:
    def render(inputs: Inputs) -> str:
        try:
            lines = params_lines(inputs.params_text)
            table = params_table(lines, describe(), section)
        except ValueError as exc:
            raise InputError(str(exc)) from exc
        note = (
            f"*Generated by `make results` from `{PARAMS_FILE}` (defaults and notes) and "
            "`decamp/params.py` (what validation accepts).*"
        )
        return f"{table}\n\n{note}"

    return render


def _bench(name: str, table: Callable[[dict[str, Any]], str]) -> Callable[[Inputs], str]:
    def render(inputs: Inputs) -> str:
        record = inputs.bench(name)
        try:
            body = table(record)
        except (KeyError, TypeError, ValueError, StopIteration) as exc:
            raise InputError(f"{BENCH_FILES[name]}: not a benchmark record ({exc!r})") from exc
        return f"{body}\n\n{provenance_line(record, str(BENCH_FILES[name]))}"

    return render


@dataclass(frozen=True)
class Block:
    """A generated block: its render function and the committed files it reads."""

    render: Callable[[Inputs], str]
    inputs: tuple[Path, ...]


#: Every generated block, by name.
BLOCKS: dict[str, Block] = {
    "RESULTS": Block(_results, (DETAIL_FILE, PARAMS_FILE)),
    "DEFAULT_SEEDS": Block(_default_seeds, (DETAIL_FILE,)),
    "SCORES": Block(_scores, (DETAIL_FILE,)),
    "SCORE_PROBE": Block(_score_probe, (PROBE_FILE,)),
    "TABLE4": Block(_table4, (EXPERIMENTS_FILE,)),
    "LABELS": Block(_sweep(LABELS, "finetune.label_fraction"), (EXPERIMENTS_FILE,)),
    "BUDGET": Block(_sweep(BUDGET, "pretrain.epochs"), (EXPERIMENTS_FILE,)),
    "SINGLE": Block(_single(SINGLE), (EXPERIMENTS_FILE,)),
    "SINGLE_STEPS": Block(_single(STEPS), (EXPERIMENTS_FILE,)),
    "MASKS": Block(_sweep(MASKS, "mask.history"), (EXPERIMENTS_FILE,)),
    "POOLS": Block(_family_table(POOLS), (EXPERIMENTS_FILE,)),
    "UNTRIED": Block(_family_table(UNTRIED), (EXPERIMENTS_FILE,)),
    # the AVX2 settings' runs of one default; older defaults' runs stay in the snapshot
    "UNTRIED_AVX2": Block(_family_table(UNTRIED_AVX2, last_run=True), (EXPERIMENTS_FILE,)),
    "LEVERS": Block(_family_table(LEVERS), (EXPERIMENTS_FILE,)),
    "EXPOUT": Block(_console("expout"), (CONSOLE_DIR / "expout.txt",)),
    "STEP_CALLS": Block(
        _bench("STEP_CALLS", lambda r: step_calls_table(r["rows"])), (BENCH_FILES["STEP_CALLS"],)
    ),
    "COMPILE": Block(_bench("COMPILE", compile_table), (BENCH_FILES["COMPILE"],)),
    "DERIVE": Block(_bench("DERIVE", lambda r: derive_table(r["rows"])), (BENCH_FILES["DERIVE"],)),
    "LR_BATCH": Block(
        _bench("LR_BATCH", lambda r: lr_table(r["rows"])), (BENCH_FILES["LR_BATCH"],)
    ),
    # one table per params.yaml section (and the top-level seeds): PARAMS_DATA, ...
    **{
        f"PARAMS_{f.name.upper()}": Block(_params(f.name), (PARAMS_FILE,))
        for f in dataclasses.fields(Params)
    },
}


def render_text(text: str, inputs: Inputs, where: str) -> str:
    """``text`` with every generated block it holds rewritten by its generator.

    Raises:
        ValueError: a block without a generator, a malformed block, or a missing input
            (the message names ``where`` and the block).
    """
    try:
        names = block_names(text)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc
    for name in names:
        block = BLOCKS.get(name)
        if block is None:
            raise ValueError(f"{where}: block {name} has no generator (known: {', '.join(BLOCKS)})")
        try:
            content = block.render(inputs)
        except InputError as exc:
            raise ValueError(f"{where}: block {name}: {exc}") from exc
        text = replace_block(text, name, content)
    return text


def default_files(root: Path = Path(".")) -> list[Path]:
    """README.md and every docs/*.md under ``root`` that exist."""
    files = [root / README] if (root / README).is_file() else []
    return files + sorted((root / DOCS_DIR).glob("*.md"))


def write_file(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` atomically (:func:`decamp.atomic.write_text`)."""
    atomic.write_text(path, text)


def update_files(paths: Iterable[Path], inputs: Inputs, *, check: bool = False) -> list[Path]:
    """Regenerate the blocks of every file in ``paths``; returns the files that changed.

    Every file is rendered before any is written, so a bad block or a missing input leaves
    every file as it was; each file is then replaced atomically. With ``check`` nothing is
    written.

    Raises:
        ValueError: see :func:`render_text`; a file that does not exist.
    """
    new: dict[Path, str] = {}
    for path in paths:
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        text = path.read_text()
        rendered = render_text(text, inputs, str(path))
        if rendered != text:
            new[path] = rendered
    if not check:
        for path, text in new.items():
            write_file(path, text)
    return list(new)


def _run(cmd: Sequence[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``cmd`` in ``cwd``, its output captured; a missing program is exit code 127."""
    try:
        return subprocess.run(list(cmd), cwd=cwd, capture_output=True, text=True, check=False)
    except FileNotFoundError as exc:
        return subprocess.CompletedProcess(list(cmd), 127, "", f"{cmd[0]}: not found ({exc})")


def exp_show(root: Path = Path(".")) -> list[dict[str, Any]]:
    """``dvc exp show --json --all-commits`` of the repository at ``root`` (every commit's
    experiments: a queue started before the last commit hangs off its parent).

    Raises:
        ValueError: dvc failed or printed no JSON.
    """
    run = _run(EXP_SHOW, root)
    if run.returncode != 0:
        raise ValueError(f"{' '.join(EXP_SHOW)} failed: {run.stderr.strip()}")
    try:
        shown: list[dict[str, Any]] = json.loads(run.stdout)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{' '.join(EXP_SHOW)}: not JSON ({exc})") from exc
    return shown


def committed_detail(rev: str, root: Path = Path(".")) -> dict[str, Any] | None:
    """``metrics/eval_detail.json`` as committed in ``rev`` (an experiment's commit holds the
    files its run wrote); None when that commit has none."""
    run = _run(["git", "show", f"{rev}:{DETAIL_FILE.as_posix()}"], root)
    if run.returncode != 0:
        return None
    try:
        detail: dict[str, Any] = json.loads(run.stdout)
    except json.JSONDecodeError:
        return None
    return detail if isinstance(detail.get("methods"), Mapping) else None


def save_experiments(
    shown: Sequence[Mapping[str, Any]],
    out: Path,
    detail_of: Callable[[str], Mapping[str, Any] | None],
) -> dict[str, Any]:
    """Write the snapshot of ``shown`` (``dvc exp show --json`` output) that the experiment
    tables read to ``out`` (:func:`tools.results.tables.snapshot_from_dvc`), with every kept
    experiment's detail from ``detail_of(rev)``, merged over the snapshot already in ``out``
    (:func:`tools.results.tables.merge_snapshots`: experiments run in other clones stay);
    returns it."""
    prefixes = [f.prefix for f in FAMILIES]
    every = experiments_from_dvc(shown)
    kept = {e.rev for p in prefixes for e in newest_per_name(every, p)}
    snapshot = snapshot_from_dvc(shown, prefixes, {rev: detail_of(rev) for rev in kept})
    if out.exists():
        snapshot = merge_snapshots(json.loads(out.read_text()), snapshot)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_file(out, json.dumps(snapshot, indent=1, sort_keys=True) + "\n")
    return snapshot
