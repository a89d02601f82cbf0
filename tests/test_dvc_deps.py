"""Every DVC stage lists the code it runs, exactly: its ``deps`` are the files of the static
import graph of its command (:mod:`tools.dvc_deps` walks it; `python tools/dvc_deps.py`
rewrites dvc.yaml to it), and every path dvc.yaml names exists."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO
from tools import dvc_deps
from tools.dvc_deps import code_deps, import_closure, stage_code, stages, uncovered

STAGES = stages()


@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_deps_cover_the_code_it_imports(name: str) -> None:
    missing = uncovered(STAGES[name])
    assert not missing, f"stage {name}: deps miss {missing}"


@pytest.mark.parametrize("name", sorted(STAGES))
def test_every_code_dep_exists(name: str) -> None:
    gone = [d for d in code_deps(STAGES[name]) if not (REPO / d).exists()]
    assert not gone, f"stage {name}: deps name missing paths {gone}"


@pytest.mark.parametrize("name", sorted(STAGES))
def test_code_deps_are_files_the_stage_runs(name: str) -> None:
    """The granularity dvc.yaml chose (see its header): files, and only those the command
    runs, so an edit re-runs exactly the stages that import the file."""
    runs = {p.as_posix() for p in stage_code(STAGES[name]["cmd"])}
    extra = sorted(set(code_deps(STAGES[name])) - runs)
    assert not extra, f"stage {name}: deps list code it does not run (or a folder): {extra}"


# ----------------------------------------------------------------------- the walk itself
def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_the_walk_follows_function_level_relative_and_from_imports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A hand-checkable package: what the walk must find (and skip)."""
    _write(
        tmp_path,
        {
            "decamp/__init__.py": "",
            "decamp/a.py": "def f():\n    from decamp.sub import c\n",
            "decamp/sub/__init__.py": "",
            "decamp/sub/c.py": "from . import d\nfrom .e import thing\n",
            "decamp/sub/d.py": "import os\n",
            "decamp/sub/e.py": "thing = 1\n",
            "decamp/typing_only.py": "",
            "decamp/t.py": "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    import decamp.typing_only\nelse:\n    import decamp.a\n",
            "decamp/unused.py": "",
        },
    )
    monkeypatch.setattr(dvc_deps, "REPO", tmp_path)
    found = {p.as_posix() for p in import_closure({"decamp.t"})}
    assert found == {
        "decamp/__init__.py",
        "decamp/t.py",
        "decamp/a.py",
        "decamp/sub/__init__.py",
        "decamp/sub/c.py",
        "decamp/sub/d.py",
        "decamp/sub/e.py",
    }


def test_only_the_chosen_command_and_its_helpers_count() -> None:
    """``cli.py`` imports each command's modules inside it: the transform does not get the
    training code, pre-training does (``_fit_line`` imports the loop)."""
    transform = {p.as_posix() for p in stage_code("decamp transform --split train")}
    assert "decamp/data/transform.py" in transform
    assert "decamp/geometry.py" in transform  # through transform.py
    assert not any(p.startswith(("decamp/train/", "decamp/model/")) for p in transform)
    pretrain = {p.as_posix() for p in stage_code("python stages/train.py pretrain --seed 0")}
    assert {"stages/train.py", "decamp/__main__.py", "decamp/train/loop.py"} <= pretrain


def test_a_missing_dep_is_named() -> None:
    stage = {"cmd": "decamp transform --split train", "deps": ["decamp/data/transform.py"]}
    missing = uncovered(stage)
    assert "decamp/geometry.py" in missing and "decamp/cli.py" in missing
    assert "decamp/data/transform.py" not in missing


# ------------------------------------------------------------- no stale path in dvc.yaml or docs
#: Top-level folders of the repository whose paths a text may name; data/, models/,
#: checkpoints/ and submission/ are DVC outputs, absent from a clone.
TRACKED_ROOTS = (
    "decamp",
    "stages",
    "tests",
    "tools",
    "benchmarks",
    "docs",
    "requirements",
    "plots",
    "metrics",
    "dvclive",
    "slurm",
)
#: Where a command run by hand writes (README, Development): made on the first such run.
WRITTEN_BY_HAND_RUNS = {"metrics/run", "plots/run"}
#: A repository path in a text: under one of TRACKED_ROOTS, ending in a file name or a slash.
PATH_IN_TEXT = re.compile(
    rf"(?<![\w/.-])((?:{'|'.join(TRACKED_ROOTS)})/[\w./-]*[\w/])(?![\w<{{*$-])"
)
TEXTS = [
    "dvc.yaml",
    "README.md",
    "Makefile",
    "experiments.mk",
    *sorted(p.relative_to(REPO).as_posix() for p in (REPO / "docs").glob("*.md")),
]


def named_paths(text: str) -> set[str]:
    """The repository paths a text names (placeholders such as ``s<seed>`` or ``${item}``
    and globs end a match before them, so such a path is not taken)."""
    return {m.rstrip("/.") for m in PATH_IN_TEXT.findall(text)}


@pytest.mark.parametrize(
    ("text", "paths"),
    [
        (
            "see `decamp/model/bench.py` and decamp/data/store.py.",
            {"decamp/model/bench.py", "decamp/data/store.py"},
        ),
        ("outs: data/s0/raw and plots/s${item.seed}/eval", set()),
        ("[the record](docs/findings.md#levers), tests/data/", {"docs/findings.md", "tests/data"}),
    ],
)
def test_named_paths_by_hand(text: str, paths: set[str]) -> None:
    assert named_paths(text) == paths


@pytest.mark.parametrize("name", TEXTS)
def test_every_path_a_text_names_exists(name: str) -> None:
    """dvc.yaml (its deps and comments), the Makefiles and the docs name only paths that exist."""
    named = named_paths((REPO / name).read_text()) - WRITTEN_BY_HAND_RUNS
    gone = sorted(p for p in named if not (REPO / p).exists())
    assert not gone, f"{name} names paths that do not exist: {gone}"


def _template_regex(path: str) -> re.Pattern[str]:
    """A dvc.yaml output path as a regex of the paths it and the paths under it take: each
    ``${...}`` (``${item}``, ``${item.seed}``) stands for one path component."""
    parts = re.split(r"\$\{[^}]*\}", path.rstrip("/"))
    return re.compile("[^/]+".join(map(re.escape, parts)) + "(/.*)?")


def test_every_data_dep_is_a_stage_output() -> None:
    """A stage's data deps are other stages' outputs, or folders of them (so `dvc repro`
    makes them)."""
    raw = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    out_paths = [
        next(iter(out)) if isinstance(out, dict) else out
        for body in raw.values()
        for out in body.get("do", body).get("outs", [])
    ]
    outs = [_template_regex(path) for path in out_paths]
    for name, stage in stages().items():
        data = [
            d for d in stage.get("deps", []) if isinstance(d, str) and d not in code_deps(stage)
        ]
        dep_path = [re.sub(r"\$\{[^}]*\}", "x", d) for d in data]
        loose = [
            d
            for d in dep_path
            if not any(o.fullmatch(d) for o in outs)  # an output or a path under one
            and not any(o.startswith(d.rstrip("/") + "/") for o in out_paths)  # a folder of outs
        ]
        assert not loose, f"stage {name}: deps {loose} are no stage's output"
