"""The data stages through DVC on a local AV2 copy holding the real sample scenario: with
three seeds the data set is linked (never copied), fingerprinted, transformed and stored
once; every seed's store points at that one store; a changed or a removed scenario of the
copy re-runs the transform and every seed's masks; a second repro re-runs nothing but the
manifests (the synthetic source's per-seed worlds: tests/test_dvc_pipeline.py)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from decamp.bench.transform import replicate_scenarios
from decamp.data.masking import MaskArray, MaskStore
from decamp.data.store import STORE_ZARR, SceneStore
from tests.conftest import REPO, SAMPLE_ID, SAMPLE_SPLIT, tiny_params

COPIED = ("decamp", "stages", "dvc.yaml", "params.yaml", ".dvcignore", ".gitignore")
SEEDS = [0, 1, 2]
SPLITS = ("train", "val")
#: Every data stage of every seed (DVC runs what they need first).
TARGETS = [f"mask@{s}" for s in SEEDS] + [f"transform@{s}-val" for s in SEEDS]


def _run(cwd: Path, *args: str) -> str:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t")
    env.update(GIT_COMMITTER_EMAIL="t@t", OMP_NUM_THREADS="1", DVC_NO_ANALYTICS="1")
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(args)}\n{result.stdout}\n{result.stderr}"
    return result.stdout


def _ran(out: str) -> list[str]:
    """The stages a `dvc repro` ran, in order."""
    return [ln.split("'")[1] for ln in out.splitlines() if ln.startswith("Running stage '")]


@pytest.fixture
def av2_copy(tmp_path: Path) -> Path:
    """A user's AV2 root: train holds the real sample and a jittered copy of it, val a copy."""
    root = tmp_path / "av2"
    shutil.copytree(SAMPLE_SPLIT / SAMPLE_ID, root / "train" / SAMPLE_ID)
    replicate_scenarios(SAMPLE_SPLIT, root / "train", 1, seed=0)
    replicate_scenarios(SAMPLE_SPLIT, root / "val", 1, seed=1)
    return root


@pytest.fixture
def repo(tmp_path: Path, av2_copy: Path) -> Path:
    """A git + DVC clone of the pipeline with three seeds on the local copy."""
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
    over = {"seeds": SEEDS, "data": {"source": "local", "path": str(av2_copy)}}
    (repo / "params.yaml").write_text(yaml.safe_dump(tiny_params(over), sort_keys=False))
    _run(repo, "git", "init", "-q")
    _run(repo, "dvc", "init", "-q")
    shutil.copy(REPO / ".dvc/config", repo / ".dvc/config")
    _run(repo, "git", "add", "-A")
    _run(repo, "git", "commit", "-qm", "pipeline")
    return repo


def _stores(repo: Path) -> list[str]:
    """Every scene store (a store.zarr) under data/, by directory."""
    return sorted(p.parent.relative_to(repo).as_posix() for p in (repo / "data").rglob(STORE_ZARR))


def _history(repo: Path, seed: int) -> np.ndarray:
    masks = MaskStore(repo / f"data/s{seed}/masks")
    return masks.read(MaskArray.HISTORY, 0, int(masks.attrs["num_agents"]))


def _positions(repo: Path, seed: int) -> np.ndarray:
    store = SceneStore(repo / f"data/s{seed}/scenes/train")
    return store.read_scenes(0, store.num_scenes)["position"]


@pytest.mark.slow
def test_three_seeds_on_a_local_copy_download_and_transform_once(
    repo: Path, av2_copy: Path
) -> None:
    ran = _ran(_run(repo, "dvc", "repro", *TARGETS))
    for split in SPLITS:  # the work: once per split
        for stage in ("download-shared", "manifest-shared", "transform-shared"):
            assert ran.count(f"{stage}@{split}") == 1, ran
    assert _stores(repo) == ["data/scenes/train", "data/scenes/val"]  # stored once
    for seed in SEEDS:
        for split in SPLITS:
            # each seed's raw split is empty, its store a pointer to the one store
            assert os.listdir(repo / f"data/s{seed}/raw/{split}") == []
            view = SceneStore(repo / f"data/s{seed}/scenes/{split}")
            assert view.path.resolve() == (repo / f"data/scenes/{split}").resolve()
            assert os.listdir(repo / f"data/s{seed}/scenes/{split}") == ["shared.json"]
    # the user's copy is linked, never copied
    for split in SPLITS:
        for entry in (repo / "data/raw" / split).iterdir():
            for f in entry.iterdir():
                assert f.is_symlink() and f.samefile(av2_copy / split / entry.name / f.name)
    assert SceneStore(repo / "data/scenes/train").num_scenes == 2
    # the masks depend on the seed: one cache per seed, each its own draw
    histories = [_history(repo, s) for s in SEEDS]
    assert not np.array_equal(histories[0], histories[1])

    before = _positions(repo, 0)
    again = _ran(_run(repo, "dvc", "repro", *TARGETS))
    assert {s.split("@")[0] for s in again} == {"manifest", "manifest-shared"}, again
    status = json.loads(_run(repo, "dvc", "status", "--json", "--with-deps", *TARGETS))
    assert all(v == ["always changed"] for v in status.values()), status

    # a changed scenario of the copy (new bytes under the same id): the transform re-runs,
    # each seed's pointer follows the new store, and every seed's mask stage runs again
    (copy_id,) = sorted({p.name for p in (av2_copy / "train").iterdir()} - {SAMPLE_ID})
    assert replicate_scenarios(SAMPLE_SPLIT, av2_copy / "train", 1, seed=7) == [copy_id]
    changed = _ran(_run(repo, "dvc", "repro", *TARGETS))
    want = {"transform-shared@train", *(f"transform@{s}-train" for s in SEEDS)}
    assert want | {f"mask@{s}" for s in SEEDS} <= set(changed), changed
    assert "transform-shared@val" not in changed
    assert not np.array_equal(_positions(repo, 0), before)  # through the seed's pointer

    # a removed scenario: its links dangle, the manifest says so, the store loses it
    shutil.rmtree(av2_copy / "train" / copy_id)
    removed = _ran(_run(repo, "dvc", "repro", *TARGETS))
    assert want | {f"mask@{s}" for s in SEEDS} <= set(removed), removed
    store = SceneStore(repo / "data/s2/scenes/train")
    assert store.num_scenes == 1 and store.rejects_table()["scenario_id"].to_list() == [copy_id]
    assert _stores(repo) == ["data/scenes/train", "data/scenes/val"]
