"""The DVC pipeline as a researcher drives it, on tiny data: `dvc repro`, commit the
baseline (its metrics beside dvc.lock), `dvc exp run -S mask.history=0.5`, then
`dvc metrics diff --json` shows numeric old → new values of the evaluation metrics."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from decamp.train import checkpoint as ckpt
from tests.conftest import REPO, merge, tiny_params

#: What a clone holds that the pipeline needs (the package is copied so `python -m decamp`
#: from the clone's root runs this very code).
COPIED = ("decamp", "stages", "dvc.yaml", "params.yaml", ".dvcignore", ".gitignore")
#: The tiny pipeline (tests.conftest.TINY) over two seeds and fewer scenes.
DVC_TINY = {
    "seeds": [0, 1],
    "data": {"synthetic": {"train": 12, "val": 4, "test": 3}},
    "eval": {"figure_scenes": 1},
}
SPLITS = ("train", "val")


def _run(cwd: Path, *args: str, **extra_env: str) -> str:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t")
    env.update(GIT_COMMITTER_EMAIL="t@t", OMP_NUM_THREADS="1", DVC_NO_ANALYTICS="1")
    env.update(extra_env)
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(args)}\n{result.stdout}\n{result.stderr}"
    return result.stdout


def _clone(tmp_path: Path, over: dict[str, Any]) -> Path:
    """A git + DVC repo of the pipeline with :func:`tiny_params` of ``over``, committed."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    repo = tmp_path / "clone"
    repo.mkdir()
    for name in COPIED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, repo / name)
    (repo / "params.yaml").write_text(yaml.safe_dump(tiny_params(over), sort_keys=False))
    _run(repo, "git", "init", "-q")
    _run(repo, "dvc", "init", "-q")
    shutil.copy(REPO / ".dvc/config", repo / ".dvc/config")  # the project's cache.type
    _run(repo, "git", "add", "-A")
    _run(repo, "git", "commit", "-qm", "pipeline")
    return repo


#: The small DAG on three ranks: one seed; pre-training 2 scenes per rank (a global batch
#: of 6: each rank its own part of the 12 scenes), fine-tuning a global batch of 4 shared
#: out (2, 1, 1).
RANKS = 3
DAG_RANKS = merge(
    DVC_TINY,
    {
        "seeds": [0],
        "pretrain": {"batch_size": 2, "batch_scope": "rank"},
        "finetune": {"batch_size": 4, "batch_scope": "global"},
    },
)


@pytest.mark.slow
def test_the_small_dag_on_three_ranks(tmp_path: Path) -> None:
    """``DECAMP_NPROC=3 dvc repro``: every training stage runs on three Gloo ranks (its
    checkpoint says so, with its batch share) and the DAG completes to the summary."""
    repo = _clone(tmp_path, DAG_RANKS)
    _run(repo, "dvc", "repro", DECAMP_NPROC=str(RANKS))
    shares = {
        "pretrain": {"scope": "rank", "per_rank": [2, 2, 2], "global": 6},
        "finetune-pretrained": {"scope": "global", "per_rank": [2, 1, 1], "global": 4},
        "finetune-scratch": {"scope": "global", "per_rank": [2, 1, 1], "global": 4},
    }
    for stage, share in shares.items():
        last = ckpt.load_checkpoint(repo / "checkpoints" / "s0" / stage / "last.pt")
        assert last["world_size"] == RANKS, stage
        assert last["batch"] == {**share, "world_size": RANKS}, stage
    summary = json.loads((repo / "metrics/eval.json").read_text())
    assert set(summary) >= {"pretrained", "scratch", "constant_velocity"}


@pytest.mark.slow
def test_experiment_and_metrics_diff(tmp_path: Path) -> None:
    repo = _clone(tmp_path, DVC_TINY)

    _run(repo, "dvc", "repro")
    # the synthetic source keeps a world per seed; its seed-free stages store nothing
    stores = sorted(p.parent.relative_to(repo).as_posix() for p in repo.rglob("store.zarr"))
    per_seed = [f"data/s{s}/scenes/{split}" for s in DVC_TINY["seeds"] for split in SPLITS]
    assert stores == sorted([*per_seed, "data/test/scenes"])
    for split in SPLITS:
        assert os.listdir(repo / "data/scenes" / split) == ["placeholder.json"]
    committed = json.loads((repo / "metrics/eval.json").read_text())
    assert set(committed) >= {"pretrained", "scratch", "constant_velocity", "std", "gain"}
    _run(repo, "git", "add", "-A")
    _run(repo, "git", "commit", "-qm", "baseline metrics beside dvc.lock")
    assert _run(repo, "git", "status", "--porcelain").strip() == ""

    _run(repo, "dvc", "exp", "run", "-S", "mask.history=0.5")
    diff = json.loads(_run(repo, "dvc", "metrics", "diff", "--json"))
    changed = diff["metrics/eval.json"]
    old_new = changed["pretrained.AvgMinFDE"]
    assert isinstance(old_new["old"], float) and isinstance(old_new["new"], float)
    assert old_new["old"] == pytest.approx(committed["pretrained"]["AvgMinFDE"])
    assert old_new["new"] != old_new["old"]
    # the scratch twin does not depend on the masks: it is not re-run, so it does not move
    assert "scratch.AvgMinFDE" not in changed

    # `make restore` (what the table targets run after each experiment): the workspace is
    # HEAD's again, checkpoints included, so the next experiment re-runs nothing it does not
    # touch
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    bin_dir = Path(sys.executable).parent
    _run(repo, "make", "-f", str(REPO / "Makefile"), "restore", f"BIN={bin_dir}")
    assert _run(repo, "git", "status", "--porcelain").strip() == ""
    # nothing to re-run but the manifests, which always run (decamp.data.manifest)
    status = json.loads(_run(repo, "dvc", "status", "--json"))
    assert status and all(v == ["always changed"] for v in status.values()), status
    assert {name.split("@")[0] for name in status} == {
        "manifest",
        "manifest-shared",
        "manifest-test",
    }


def test_scratch_stage_lists_every_finetune_key_but_the_transfer_recipes() -> None:
    """A new ``finetune.*`` key must re-run the scratch twin too, unless only a pre-trained
    encoder reads it (``TRANSFER_ONLY_KEYS``); the pre-trained twin depends on the whole
    section."""
    from dataclasses import fields

    from decamp.params import TRANSFER_ONLY_KEYS, FinetuneParams

    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    scratch = {p for p in stages["finetune-scratch"]["do"]["params"] if isinstance(p, str)}
    wanted = {f"finetune.{f.name}" for f in fields(FinetuneParams)} - {
        f"finetune.{k}" for k in TRANSFER_ONLY_KEYS
    }
    assert {p for p in scratch if p.startswith("finetune")} == wanted
    assert "finetune" in stages["finetune-pretrained"]["do"]["params"]
