"""The launch paths a cluster uses, through the real launcher on Gloo ranks: a rank that raises
or hangs ends the whole job within 60 s, and two "nodes" on loopback (``NNODES=2``, one rank
each) pre-train, lose a node to SIGKILL and resume as a pair to the weights of one node's two
ranks, bit for bit.

A fault is injected with a ``sitecustomize`` module on ``PYTHONPATH`` (Python imports it in
every process at start-up): in the process whose ``RANK`` is 1 it wraps the pre-training
loss so that its third call raises, or sleeps for an hour (a rank that hangs); the shipped
code has no fault hook.
"""

from __future__ import annotations

import socket
import subprocess
import time
from pathlib import Path

import psutil

from decamp.train import checkpoint as ckpt
from tests.stage_runs import (
    LAUNCH_TIMEOUT_S,
    STEPS,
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

#: The most a failure may take to end every rank (the issue's bound, a correctness bound:
#: the launcher's reaping and Gloo's closed sockets take seconds).
END_WITHIN_S = 60
#: The hang test's collective timeout (the params' default is 300 s).
HANG_TIMEOUT_S = 10
#: The training step (1-based call of the loss on rank 1) the fault fires at.
FAULT_STEP = 3
FAULT = """
import os
if os.environ.get("RANK") == "1":
    import time
    from pathlib import Path
    from decamp.train import tasks

    _loss = tasks.PretrainTask.loss
    _calls = [0]

    def loss(self, model, batch):
        _calls[0] += 1
        if _calls[0] == {step}:
            Path({mark!r}).write_text(repr(time.time()))
            {action}
        return _loss(self, model, batch)

    tasks.PretrainTask.loss = loss
"""
RAISE = 'raise RuntimeError("injected fault on rank 1")'
HANG = "time.sleep(3600)"


def _fault(tmp_path: Path, action: str) -> tuple[Path, Path]:
    """A dir holding the ``sitecustomize`` of ``action``, and the file its fault writes."""
    site, mark = tmp_path / "site", tmp_path / "fault-at"
    site.mkdir()
    code = FAULT.format(step=FAULT_STEP, mark=str(mark), action=action)
    (site / "sitecustomize.py").write_text(code)
    return site, mark


def _descendants(proc: subprocess.Popen[str]) -> set[int]:
    try:
        return {p.pid for p in psutil.Process(proc.pid).children(recursive=True)}
    except psutil.NoSuchProcess:
        return set()


def _ends_within(proc: subprocess.Popen[str], mark: Path, bound_s: float) -> str:
    """Wait for the launch to end; assert it failed, and within ``bound_s`` of the fault
    (``mark``'s time), with every rank it started gone."""
    pids: set[int] = set()
    deadline = time.monotonic() + LAUNCH_TIMEOUT_S
    while proc.poll() is None and time.monotonic() < deadline:
        pids |= _descendants(proc)
        time.sleep(0.2)
    code, out = finish(proc)
    ended = time.time()
    assert mark.exists(), f"the fault never fired:\n{out[-3000:]}"
    assert code != 0, out[-3000:]
    took = ended - float(mark.read_text())
    assert took < bound_s, f"the job ended {took:.0f} s after the fault:\n{out[-3000:]}"
    alive = [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != "zombie"]
    assert not alive, f"ranks left running: {alive}"
    assert len(pids) >= 3, f"expected the 3 ranks among the launcher's processes, saw {pids}"
    return out


def test_a_rank_that_raises_ends_every_rank(stores: dict[str, Path], tmp_path: Path) -> None:
    """Rank 1 of 3 raises in its third step, while ranks 0 and 2 wait in a collective: it
    logs, aborts its process group and exits; the launcher ends the others; all within
    60 s, with the default collective timeout (300 s), so the abort path did it."""
    site, mark = _fault(tmp_path, RAISE)
    out = _ends_within(
        launch(stores, tmp_path / "run", "pretrain", nproc=3, python_path=str(site)),
        mark,
        END_WITHIN_S,
    )
    assert "rank 1/3: RuntimeError: injected fault on rank 1" in out, out[-3000:]


def test_a_rank_that_hangs_times_out_every_rank(stores: dict[str, Path], tmp_path: Path) -> None:
    """Rank 1 of 3 hangs in its third step: ranks 0 and 2 give up on their collective after
    ``collective_timeout_s`` (10 s here), abort and exit; the launcher ends rank 1; all
    within 60 s."""
    site, mark = _fault(tmp_path, HANG)
    extra = ("-S", f"pretrain.collective_timeout_s={HANG_TIMEOUT_S}")
    proc = launch(stores, tmp_path / "run", "pretrain", nproc=3, extra=extra, python_path=str(site))
    out = _ends_within(proc, mark, END_WITHIN_S)
    assert "leaving the process group" in out, out[-3000:]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


#: Both runs of the node test: two epochs (the kill comes in the second), and one torch
#: thread per rank. The thread count sets the float sums' order: a node's ranks share
#: ``pretrain.threads`` (2 threads over one node's 2 ranks is 1 each, over 2 nodes' single
#: ranks 2 each), so the same bits need the same count per rank.
NODE_RUN = ("-S", "pretrain.epochs=2", "-S", "pretrain.threads=1")


def _nodes(stores: dict[str, Path], run: Path) -> list[subprocess.Popen[str]]:
    """Two launches of ``stages/train.py pretrain`` as nodes 0 and 1 of ``NNODES=2``
    (``MASTER_ADDR=127.0.0.1``, a free port, one Gloo rank each) sharing ``run``'s files, as
    nodes share a filesystem."""
    env = {"NNODES": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port())}
    return [
        launch(stores, run, "pretrain", nproc=1, extra=NODE_RUN, NODE_RANK=str(node), **env)
        for node in (0, 1)
    ]


def test_two_nodes_on_loopback_pretrain_and_resume_after_a_node_is_killed(
    stores: dict[str, Path], tmp_path: Path
) -> None:
    """Two nodes of one rank each start a pre-training; node 1 is SIGKILLed (its launcher and
    rank) in the middle of epoch 2; node 0's rank sees its peer's sockets close, and its
    launcher fails within 60 s; both nodes launched again resume from epoch 1's checkpoint
    and finish with the weights of an uninterrupted run of two ranks on one node, bit for
    bit (the same ranks, batches, reductions and threads per rank)."""
    whole = tmp_path / "one-node"
    ok(launch(stores, whole, "pretrain", extra=NODE_RUN))

    run = tmp_path / "two-nodes"
    node0, node1 = _nodes(stores, run)
    wait_mid_epoch_2(node0, run)
    kill_run(node1)
    killed_at = time.monotonic()
    code, out = finish(node0)
    assert code != 0, out[-3000:]
    assert time.monotonic() - killed_at < END_WITHIN_S, out[-3000:]
    assert ckpt.load_checkpoint(run / "ckpt" / "last.pt")["epoch"] == 1
    assert not (run / "model.pt").exists()

    node0, node1 = _nodes(stores, run)
    resumed = ok(node0)
    ok(node1)
    assert "resuming from" in resumed and "epoch 1/2" in resumed, resumed[-3000:]
    last = ckpt.load_checkpoint(run / "ckpt" / "last.pt")
    assert (last["epoch"], last["world_size"], last["global_step"]) == (2, 2, 2 * STEPS)
    equal(weights(run / "model.pt"), weights(whole / "model.pt"))
