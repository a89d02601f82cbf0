"""The training stages on two Gloo ranks, through the real tasks and the real launcher.

``DECAMP_NPROC=2 python stages/train.py <stage> ...`` is what ``dvc repro`` runs on a CPU
machine when asked for two ranks, and what ``torchrun`` runs on GPU nodes: these tests run it
on a tiny synthetic store. The first-step gradient test builds the stages' own tasks
(:func:`decamp.train.tasks.pretrain_task` / ``finetune_task``) in two or three forked Gloo
ranks. tests/test_launch.py has three ranks, two "nodes" and the failure paths.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from decamp.distributed import global_batch_means, init_distributed, teardown
from decamp.params import load_params
from decamp.train import checkpoint as ckpt
from decamp.train.loop import seed_everything
from decamp.train.tasks import StagePaths, finetune_task, pretrain_task
from tests.stage_runs import (
    DDP_TIMEOUT_S,
    GLOBAL_PARAMS,
    SCORE_NORM_PARAMS,
    STEPS,
    WORLD,
    equal,
    finish,
    kill_run,
    launch,
    ok,
    stores,
    wait_mid_epoch_2,
    weights,
)

__all__ = ["stores"]  # the fixture, imported for pytest


def test_two_ranks_train_both_stages_kill_resume_and_refuse_another_world_size(
    stores: dict[str, Path], tmp_path: Path
) -> None:
    """Two ranks of 2 scenes (a global batch of 4): pre-training completes and its checkpoint
    records the share; a copy killed with SIGKILL in the middle of epoch 2 resumes to the
    uninterrupted run's weights bit for bit; a resume with one rank is refused with an error
    naming both world sizes and both global batches (``DECAMP_RESTART=1`` starts over on
    purpose); fine-tuning from the pre-trained model completes on two ranks too."""
    whole = tmp_path / "whole"
    out = ok(launch(stores, whole, "pretrain"))
    assert "global batch 4 = 2 per rank x 2 ranks" in out
    last = ckpt.load_checkpoint(whole / "ckpt" / "last.pt")
    assert (last["epoch"], last["world_size"], last["global_step"]) == (3, WORLD, 3 * STEPS)
    assert last["steps_per_epoch"] == STEPS, out
    assert last["batch"] == {"scope": "rank", "world_size": 2, "per_rank": [2, 2], "global": 4}

    parts = tmp_path / "parts"
    proc = launch(stores, parts, "pretrain")
    wait_mid_epoch_2(proc, parts)
    kill_run(proc)
    killed = ckpt.load_checkpoint(parts / "ckpt" / "last.pt")
    assert killed["epoch"] == 1, "the kill came after epoch 2's checkpoint: not mid-epoch"
    assert not (parts / "model.pt").exists()

    other = tmp_path / "other-world"
    shutil.copytree(parts, other)
    code, message = finish(launch(stores, other, "pretrain", nproc=0))
    assert code != 0
    named = "world size 2 -> 1 (global batch 4 -> global batch 2 = 2 per rank x 1 rank)"
    assert named in message and "--restart" in message, message[-2000:]
    fresh = ok(launch(stores, other, "pretrain", nproc=0, DECAMP_RESTART="1"))
    assert "restart asked for" in fresh

    resumed = ok(launch(stores, parts, "pretrain"))
    assert "resuming from" in resumed and "epoch 1/3" in resumed
    equal(weights(parts / "model.pt"), weights(whole / "model.pt"))

    shutil.copy(whole / "model.pt", tmp_path / "pre.pt")
    fine = tmp_path / "fine"
    ok(launch(stores, fine, "finetune"))
    last = ckpt.load_checkpoint(fine / "ckpt" / "last.pt")
    assert (last["epoch"], last["world_size"]) == (2, WORLD)
    assert (fine / "metrics.json").is_file()


# --- the first step's gradients: 2 or 3 ranks at global batch B = 1 rank at B ---------------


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
    rank: int,
    world: int,
    port: int,
    stage: str,
    params_key: str,
    stores: dict[str, Path],
    out: str,
) -> None:
    os.environ.update(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    info = init_distributed("cpu")
    try:
        grads = first_step_gradients(stage, stores[params_key], stores, rank, world)
    finally:
        teardown(info)
    torch.save(grads, Path(out) / f"rank{rank}.pt")


@pytest.mark.parametrize(
    ("stage", "params_key", "world"),
    [
        ("pretrain", GLOBAL_PARAMS, 2),
        ("finetune", GLOBAL_PARAMS, 2),
        ("finetune", SCORE_NORM_PARAMS, 2),
        ("pretrain", GLOBAL_PARAMS, 3),
        ("finetune", SCORE_NORM_PARAMS, 3),
    ],
    ids=["pretrain", "finetune", "finetune-score-norm", "pretrain-3", "finetune-score-norm-3"],
)
def test_first_step_gradients_on_several_ranks_equal_one_rank_s(
    stores: dict[str, Path], tmp_path: Path, stage: str, params_key: str, world: int
) -> None:
    """Without dropout and with ``batch_scope=global``, the gradient the ranks average over
    their shares of a global batch of 4 (2 + 2, or 2 + 1 + 1 on three ranks) is the one
    process's gradient on the whole batch, to 1e-5: the ranks share every global batch and
    every loss term is a mean over the global batch whatever each rank's share (and the
    score context's BatchNorm, with ``finetune.score_norm=batch``, standardises by the
    global batch's statistics)."""
    ctx = torch.multiprocessing.start_processes(
        _grad_worker,
        args=(world, _free_port(), stage, params_key, stores, str(tmp_path)),
        nprocs=world,
        join=False,
        start_method="fork",
    )
    deadline = time.monotonic() + DDP_TIMEOUT_S
    while not ctx.join(timeout=1):
        if time.monotonic() > deadline:
            for proc in ctx.processes:
                proc.kill()
            pytest.fail(f"the {world}-rank step did not finish in {DDP_TIMEOUT_S} s")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = first_step_gradients(stage, stores[params_key], stores, 0, 1)
    finally:
        torch.set_num_threads(threads)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(world)]
    assert all(one.keys() == r.keys() for r in ranks)
    for name, grad in one.items():
        for got in ranks:
            torch.testing.assert_close(got[name], grad, rtol=1e-5, atol=1e-5, msg=name)
    assert max(float(g.abs().max()) for g in one.values()) > 1e-3  # a real gradient
