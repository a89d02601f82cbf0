"""What the multi-rank stage tests share: a tiny synthetic store with its params files, and
``stages/train.py`` launched in its own process group, waited for, or killed like a node.

The launches run the real launcher (``DECAMP_NPROC=N python stages/train.py <stage>``, the
command ``dvc repro`` runs), so each rank is a ``torchrun`` worker on Gloo.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from decamp.bench.gpu import kill_tree, series
from decamp.train import checkpoint as ckpt
from tests.conftest import REPO, merge, small_transform, tiny_params

WORLD = 2
#: Train scenes of the store: 12 global batches of 4 per epoch (6 chunks of 8 scenes): two
#: ranks of 2 scenes each (``batch_scope=rank``, the default), or 4 shared out (``global``).
TRAIN_SCENES = 48
GLOBAL_BATCH = 4
RANK_BATCH = GLOBAL_BATCH // WORLD
STEPS = TRAIN_SCENES // GLOBAL_BATCH
LAUNCH_TIMEOUT_S = 300
DDP_TIMEOUT_S = 120
#: How often the kill test looks at the run's progress.
POLL_S = 0.005

#: The stores' keys of the params files with ``batch_scope=global`` (a global batch of 4,
#: and that with ``finetune.score_norm=batch``).
GLOBAL_PARAMS = "params_global"
SCORE_NORM_PARAMS = "params_score_norm"
OVERRIDES: dict[str, Any] = {
    "model": {"dropout": 0.0},
    "pretrain": {"epochs": 3, "batch_size": RANK_BATCH, "warmup_epochs": 0.5},
    "finetune": {"epochs": 2, "batch_size": RANK_BATCH, "label_fraction": 1.0},
}
GLOBAL = {
    stage: {"batch_size": GLOBAL_BATCH, "batch_scope": "global"}
    for stage in ("pretrain", "finetune")
}


@pytest.fixture(scope="session")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A train store of 48 scenes (chunks of 8), a val store of 8, masks, a params file."""
    from decamp.data.masking import build_mask_cache
    from decamp.data.synthetic import write_synthetic_split
    from decamp.data.transform import transform_with_params
    from decamp.params import MaskParams

    root = tmp_path_factory.mktemp("ddp")
    out: dict[str, Path] = {}
    for split, count in (("train", TRAIN_SCENES), ("val", 8)):
        raw = root / "raw" / split
        write_synthetic_split(raw, split, count, seed=3)
        transform_with_params(raw, root / "scenes" / split, small_transform(), split=split)
        out[split] = root / "scenes" / split
    out["masks"] = root / "masks"
    mask = MaskParams(history=0.3, future=0.7, lane=0.5, views=2, seed=0, span="random")
    build_mask_cache(out["train"], out["masks"], mask)
    out["params"] = root / "params.yaml"
    out["params"].write_text(yaml.safe_dump(tiny_params(OVERRIDES), sort_keys=False))
    out[GLOBAL_PARAMS] = root / "params-global.yaml"
    out[GLOBAL_PARAMS].write_text(
        yaml.safe_dump(tiny_params(merge(OVERRIDES, GLOBAL)), sort_keys=False)
    )
    # the score head's context standardised over the (global) batch
    normed = tiny_params(merge(merge(OVERRIDES, GLOBAL), {"finetune": {"score_norm": "batch"}}))
    out[SCORE_NORM_PARAMS] = root / "params-score-norm.yaml"
    out[SCORE_NORM_PARAMS].write_text(yaml.safe_dump(normed, sort_keys=False))
    return out


def stage_args(
    stores: Mapping[str, Path], run: Path, stage: str, params_key: str = "params"
) -> list[str]:
    common = [
        "--params",
        str(stores[params_key]),
        "--scenes",
        str(stores["train"]),
        "--val",
        str(stores["val"]),
        "--checkpoints",
        str(run / "ckpt"),
        "--live",
        str(run / "live"),
        "--out",
        str(run / "model.pt"),
        "--metrics",
        str(run / "metrics.json"),
        "--no-progress",
    ]
    if stage == "pretrain":
        return ["pretrain", "--masks", str(stores["masks"]), *common]
    return ["finetune", "--init", "pretrained", "--pretrained", str(run.parent / "pre.pt"), *common]


def launch_env(nproc: int, python_path: str = "", **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(
        DECAMP_NPROC=str(nproc),
        PYTHONPATH=os.pathsep.join(p for p in (python_path, str(REPO)) if p),
        OMP_NUM_THREADS="1",
        CUDA_VISIBLE_DEVICES="",
        **extra,
    )
    return env


def launch(
    stores: Mapping[str, Path],
    run: Path,
    stage: str,
    nproc: int = WORLD,
    *,
    params_key: str = "params",
    extra: tuple[str, ...] = (),
    cwd: Path | None = None,
    python_path: str = "",
    **env: str,
) -> subprocess.Popen[str]:
    """``stages/train.py <stage>`` (with ``extra`` arguments, e.g. ``-S`` overrides) in its own
    process group (so a kill reaches every rank); ``python_path`` goes before the repo on
    ``PYTHONPATH`` (a ``sitecustomize`` there runs in every rank)."""
    run.mkdir(parents=True, exist_ok=True)
    args = [*stage_args(stores, run, stage, params_key), *extra]
    return subprocess.Popen(
        [sys.executable, str(REPO / "stages" / "train.py"), *args],
        cwd=cwd or run,
        env=launch_env(nproc, python_path, **env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def kill_run(proc: subprocess.Popen[str]) -> None:
    """SIGKILL the launcher and every rank under it, as a node failure would."""
    kill_tree(proc.pid)
    proc.communicate()


def finish(proc: subprocess.Popen[str]) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=LAUNCH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        kill_run(proc)
        pytest.fail(f"the run did not finish in {LAUNCH_TIMEOUT_S} s")
    return proc.returncode, out


def ok(proc: subprocess.Popen[str]) -> str:
    code, out = finish(proc)
    assert code == 0, out[-4000:]
    return out


def weights(path: Path) -> dict[str, torch.Tensor]:
    return ckpt.load_model_file(path)["model"]


def equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def rows(run: Path) -> int:
    return len(series(run / "live", "train/loss"))


def wait_mid_epoch_2(proc: subprocess.Popen[str], run: Path) -> None:
    """Return once epoch 1 is checkpointed and epoch 2 under way (3 steps logged past it)."""
    deadline = time.monotonic() + LAUNCH_TIMEOUT_S
    while rows(run) < STEPS + 3:
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline, "the run made no progress"
        time.sleep(POLL_S)
