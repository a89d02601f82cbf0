"""The training stages on two Gloo ranks, through the real tasks and the real launcher.

``DECAMP_NPROC=2 python stages/train.py <stage> ...`` is what ``dvc repro`` runs on a CPU
machine when asked for two ranks, and what ``torchrun`` runs on GPU nodes: these tests run it
on a tiny synthetic store. The first-step gradient test builds the stages' own tasks
(:func:`decamp.train.tasks.pretrain_task` / ``finetune_task``) in two forked Gloo ranks.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from torch import nn

from decamp.bench.gpu import kill_tree, series
from decamp.distributed import global_batch_means, init_distributed, teardown
from decamp.params import load_params
from decamp.train import checkpoint as ckpt
from decamp.train.loop import seed_everything
from decamp.train.tasks import StagePaths, finetune_task, pretrain_task
from tests.conftest import REPO, merge, tiny_params

WORLD = 2
#: Train scenes of the store: 12 global batches of 4 per epoch (6 chunks of 8 scenes).
TRAIN_SCENES = 48
GLOBAL_BATCH = 4
STEPS = TRAIN_SCENES // GLOBAL_BATCH
LAUNCH_TIMEOUT_S = 300
DDP_TIMEOUT_S = 120
#: How often the kill test looks at the run's progress.
POLL_S = 0.005

#: The stores' key of the params file with ``finetune.score_norm=batch``.
SCORE_NORM_PARAMS = "params_score_norm"
OVERRIDES: dict[str, Any] = {
    "model": {"dropout": 0.0},
    "pretrain": {"epochs": 3, "batch_size": GLOBAL_BATCH, "warmup_epochs": 0.5},
    "finetune": {"epochs": 2, "batch_size": GLOBAL_BATCH, "label_fraction": 1.0},
}


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A train store of 48 scenes (chunks of 8), a val store of 8, masks, a params file."""
    from decamp.data.masking import build_mask_cache
    from decamp.data.synthetic import write_synthetic_split
    from decamp.data.transform import transform_split
    from decamp.params import MaskParams

    root = tmp_path_factory.mktemp("ddp")
    out: dict[str, Path] = {}
    for split, count in (("train", TRAIN_SCENES), ("val", 8)):
        raw = root / "raw" / split
        write_synthetic_split(raw, split, count, seed=3)
        transform_split(
            raw,
            root / "scenes" / split,
            split=split,
            radius=150.0,
            lane_points=20,
            drop_offroad=False,
            offroad_distance=5.0,
            chunk_scenes=8,
            shard_chunks=2,
            workers=1,
            strict=False,
            progress=False,
        )
        out[split] = root / "scenes" / split
    out["masks"] = root / "masks"
    mask = MaskParams(history=0.3, future=0.7, lane=0.5, views=2, seed=0, span="random")
    build_mask_cache(out["train"], out["masks"], mask)
    out["params"] = root / "params.yaml"
    out["params"].write_text(yaml.safe_dump(tiny_params(OVERRIDES), sort_keys=False))
    # the score head's context standardised over the (global) batch
    normed = tiny_params(merge(OVERRIDES, {"finetune": {"score_norm": "batch"}}))
    out[SCORE_NORM_PARAMS] = root / "params-score-norm.yaml"
    out[SCORE_NORM_PARAMS].write_text(yaml.safe_dump(normed, sort_keys=False))
    return out


def _stage_args(stores: dict[str, Path], run: Path, stage: str) -> list[str]:
    common = [
        "--params",
        str(stores["params"]),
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


def _env(nproc: int, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(
        DECAMP_NPROC=str(nproc),
        PYTHONPATH=str(REPO),
        OMP_NUM_THREADS="1",
        CUDA_VISIBLE_DEVICES="",
        **extra,
    )
    return env


def _launch(
    stores: dict[str, Path], run: Path, stage: str, nproc: int = WORLD, **env: str
) -> subprocess.Popen[str]:
    """``stages/train.py <stage>`` in its own process group (so a kill reaches every rank)."""
    run.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        [sys.executable, str(REPO / "stages" / "train.py"), *_stage_args(stores, run, stage)],
        cwd=run,
        env=_env(nproc, **env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _kill_tree(proc: subprocess.Popen[str]) -> None:
    """SIGKILL the launcher and every rank under it, as a node failure would."""
    kill_tree(proc.pid)
    proc.communicate()


def _finish(proc: subprocess.Popen[str]) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=LAUNCH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        _kill_tree(proc)
        pytest.fail(f"the run did not finish in {LAUNCH_TIMEOUT_S} s")
    return proc.returncode, out


def _ok(proc: subprocess.Popen[str]) -> str:
    code, out = _finish(proc)
    assert code == 0, out[-4000:]
    return out


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return ckpt.load_model_file(path)["model"]


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def _rows(run: Path) -> int:
    return len(series(run / "live", "train/loss"))


def test_two_ranks_train_both_stages_kill_resume_and_refuse_another_world_size(
    stores: dict[str, Path], tmp_path: Path
) -> None:
    """Two ranks: pre-training completes; a copy killed with SIGKILL in the middle of epoch 2
    resumes to the uninterrupted run's weights bit for bit; a resume with one rank is refused
    with an error naming both world sizes (``DECAMP_RESTART=1`` starts over on purpose);
    fine-tuning from the pre-trained model completes on two ranks too."""
    whole = tmp_path / "whole"
    out = _ok(_launch(stores, whole, "pretrain"))
    last = ckpt.load_checkpoint(whole / "ckpt" / "last.pt")
    assert (last["epoch"], last["world_size"], last["global_step"]) == (3, WORLD, 3 * STEPS)
    assert last["steps_per_epoch"] == STEPS, out

    parts = tmp_path / "parts"
    proc = _launch(stores, parts, "pretrain")
    deadline = time.monotonic() + LAUNCH_TIMEOUT_S
    while _rows(parts) < STEPS + 3:  # epoch 1 checkpointed, epoch 2 under way
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline, "the run made no progress"
        time.sleep(POLL_S)
    _kill_tree(proc)
    killed = ckpt.load_checkpoint(parts / "ckpt" / "last.pt")
    assert killed["epoch"] == 1, "the kill came after epoch 2's checkpoint: not mid-epoch"
    assert not (parts / "model.pt").exists()

    other = tmp_path / "other-world"
    shutil.copytree(parts, other)
    code, message = _finish(_launch(stores, other, "pretrain", nproc=0))
    assert code != 0
    assert "world size 2 -> 1" in message and "--restart" in message, message[-2000:]
    fresh = _ok(_launch(stores, other, "pretrain", nproc=0, DECAMP_RESTART="1"))
    assert "restart asked for" in fresh

    resumed = _ok(_launch(stores, parts, "pretrain"))
    assert "resuming from" in resumed and "epoch 1/3" in resumed
    _equal(_weights(parts / "model.pt"), _weights(whole / "model.pt"))

    shutil.copy(whole / "model.pt", tmp_path / "pre.pt")
    fine = tmp_path / "fine"
    _ok(_launch(stores, fine, "finetune"))
    last = ckpt.load_checkpoint(fine / "ckpt" / "last.pt")
    assert (last["epoch"], last["world_size"]) == (2, WORLD)
    assert (fine / "metrics.json").is_file()


# --- the first step's gradients: 2 ranks at global batch B = 1 rank at B ----------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def first_step_gradients(
    stage: str, params_file: Path, stores: dict[str, Path], rank: int, world: int
) -> dict[str, torch.Tensor]:
    """The gradient of the stage's first optimizer step on this rank (after DDP's average):
    the stage's own task, model, loader and loss, as :func:`~decamp.train.loop.fit` builds
    them."""
    params = load_params(params_file)
    paths = StagePaths(
        stores["train"],
        stores["val"],
        Path("unused"),
        Path("unused"),
        Path("unused"),
        stores["masks"],
    )
    task: Any = (
        pretrain_task(params, paths) if stage == "pretrain" else finetune_task(params, paths, None)
    )
    train = params.pretrain if stage == "pretrain" else params.finetune
    seed_everything(train.seed)
    model = task.build_model()
    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(
            model,
            find_unused_parameters=task.unused_parameters(),
        )
    batch = next(iter(task.train_loader(0, rank, world)))
    with global_batch_means():
        loss = task.loss(net, batch)["loss"]
    loss.backward()
    return {
        name: p.grad.detach().clone() for name, p in model.named_parameters() if p.grad is not None
    }


def _grad_worker(
    rank: int, port: int, stage: str, params_key: str, stores: dict[str, Path], out: str
) -> None:
    os.environ.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(WORLD),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    info = init_distributed("cpu")
    try:
        grads = first_step_gradients(stage, stores[params_key], stores, rank, WORLD)
    finally:
        teardown(info)
    torch.save(grads, Path(out) / f"rank{rank}.pt")


@pytest.mark.parametrize(
    ("stage", "params_key"),
    [("pretrain", "params"), ("finetune", "params"), ("finetune", SCORE_NORM_PARAMS)],
    ids=["pretrain", "finetune", "finetune-score-norm"],
)
def test_first_step_gradients_on_two_ranks_equal_one_rank_s(
    stores: dict[str, Path], tmp_path: Path, stage: str, params_key: str
) -> None:
    """Without dropout, the gradient two ranks average over their halves of a global batch
    is the one process's gradient on the whole batch, to 1e-5: the ranks share every global
    batch and every loss term is a mean over the global batch (and the score context's
    BatchNorm, with ``finetune.score_norm=batch``, standardises by the global batch's
    statistics)."""
    ctx = torch.multiprocessing.start_processes(
        _grad_worker,
        args=(_free_port(), stage, params_key, stores, str(tmp_path)),
        nprocs=WORLD,
        join=False,
        start_method="fork",
    )
    deadline = time.monotonic() + DDP_TIMEOUT_S
    while not ctx.join(timeout=1):
        if time.monotonic() > deadline:
            for proc in ctx.processes:
                proc.kill()
            pytest.fail(f"the {WORLD}-rank step did not finish in {DDP_TIMEOUT_S} s")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = first_step_gradients(stage, stores[params_key], stores, 0, 1)
    finally:
        torch.set_num_threads(threads)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(WORLD)]
    assert one.keys() == ranks[0].keys() == ranks[1].keys()
    for name, grad in one.items():
        for got in ranks:
            torch.testing.assert_close(got[name], grad, rtol=1e-5, atol=1e-5, msg=name)
    assert max(float(g.abs().max()) for g in one.values()) > 1e-3  # a real gradient
