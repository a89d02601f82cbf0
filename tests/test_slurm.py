"""The SLURM scripts (slurm/*.sbatch), run by bash with stand-ins for ``srun``, ``scontrol``
and the venv's python: each node gets dvc.yaml's command of its stage for the seed, with
``NNODES``, ``NODE_RANK`` and ``MASTER_ADDR`` (the first host) set; the job is requeueable;
and USR1 (SLURM's warning before the time limit) requeues the job.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO

SLURM = REPO / "slurm"
NODES = 2
JOB_ID = "4242"
#: ``srun``: runs its command once per node (SLURM_NODEID 0..N-1), as one task per node.
SRUN = """#!/bin/bash
while [[ "$1" == --* ]]; do shift; done
for ((node = 0; node < SLURM_NNODES; node++)); do SLURM_NODEID=$node "$@" & done
wait
"""
#: ``scontrol``: two hosts (then ``FAKE_EXTRA_HOSTS`` more), and a log of requeues.
SCONTROL = """#!/bin/bash
case "$1" in
  show) printf 'node-a\\nnode-b\\n'; seq -f 'node-%g' "${FAKE_EXTRA_HOSTS:-0}" ;;
  requeue) echo "requeue $2" >> "$FAKE_LOG" ;;
esac
"""
#: The venv's python: logs its node's variables and arguments (then sleeps, if asked).
PYTHON = """#!/bin/bash
echo "NNODES=$NNODES NODE_RANK=$NODE_RANK MASTER_ADDR=$MASTER_ADDR :: $*" >> "$FAKE_LOG"
sleep "${FAKE_SLEEP:-0}"
"""


def _tools(tmp_path: Path) -> Path:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("srun", SRUN), ("scontrol", SCONTROL), ("python", PYTHON)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    return bin_dir


def _env(tmp_path: Path, bin_dir: Path, **extra: str) -> dict[str, str]:
    return {
        **os.environ,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
        "PYTHON": str(bin_dir / "python"),
        "FAKE_LOG": str(tmp_path / "log"),
        "SLURM_NNODES": str(NODES),
        "SLURM_JOB_NODELIST": "node-[a-b]",
        "SLURM_JOB_ID": JOB_ID,
        **extra,
    }


def _dvc_command(stage: str, seed: int) -> list[str]:
    """dvc.yaml's command of ``stage`` for ``seed``, without the leading ``python``."""
    cmd = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"][stage]["do"]["cmd"]
    words = shlex.split(cmd.replace("${item}", str(seed)))
    assert words[0] == "python"
    return words[1:]


@pytest.mark.parametrize(
    ("script", "env", "stage"),
    [
        ("pretrain.sbatch", {}, "pretrain"),
        ("finetune.sbatch", {}, "finetune-pretrained"),
        ("finetune.sbatch", {"INIT": "scratch"}, "finetune-scratch"),
    ],
    ids=["pretrain", "finetune-pretrained", "finetune-scratch"],
)
def test_every_node_runs_dvc_yaml_s_command(
    tmp_path: Path, script: str, env: dict[str, str], stage: str
) -> None:
    bin_dir = _tools(tmp_path)
    seed = 1
    done = subprocess.run(
        ["bash", str(SLURM / script)],
        cwd=tmp_path,
        env=_env(tmp_path, bin_dir, SEED=str(seed), **env),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    lines = sorted((tmp_path / "log").read_text().splitlines())
    expected = " ".join(_dvc_command(stage, seed))
    assert lines == [
        f"NNODES={NODES} NODE_RANK={node} MASTER_ADDR=node-a :: {expected}" for node in (0, 1)
    ]
    header = (SLURM / script).read_text()
    assert "#SBATCH --requeue" in header and "#SBATCH --signal=B:USR1@" in header


@pytest.mark.parametrize("script", ["pretrain.sbatch", "finetune.sbatch"])
def test_a_long_host_list_still_names_the_first_host_master(tmp_path: Path, script: str) -> None:
    """A host list longer than one pipe buffer: the script reads it all (``| head`` would end
    the job with SIGPIPE, exit 141, under ``pipefail``)."""
    bin_dir = _tools(tmp_path)
    done = subprocess.run(
        ["bash", str(SLURM / script)],
        cwd=tmp_path,
        env=_env(tmp_path, bin_dir, FAKE_EXTRA_HOSTS="100000"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    lines = (tmp_path / "log").read_text().splitlines()
    assert len(lines) == NODES and all("MASTER_ADDR=node-a " in line for line in lines)


def test_usr1_before_the_time_limit_requeues_the_job(tmp_path: Path) -> None:
    bin_dir = _tools(tmp_path)
    proc = subprocess.Popen(
        ["bash", str(SLURM / "pretrain.sbatch")],
        cwd=tmp_path,
        env=_env(tmp_path, bin_dir, FAKE_SLEEP="8"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    log = tmp_path / "log"
    deadline = time.monotonic() + 30
    while not (log.exists() and len(log.read_text().splitlines()) == NODES):
        assert time.monotonic() < deadline, "the nodes never started"
        time.sleep(0.05)
    proc.send_signal(signal.SIGUSR1)
    out, _ = proc.communicate(timeout=60)
    assert f"requeue {JOB_ID}" in log.read_text().splitlines(), out
    assert "requeueing job" in out
