"""Launcher of the training stages: ``python stages/train.py <decamp subcommand> [args...]``.

- CUDA GPUs visible: ``torchrun`` (run as ``python -m torch.distributed.run``, the module
  behind the ``torchrun`` script, so the same interpreter and venv are used) with one
  process per GPU, running ``-m decamp <subcommand> ...``. Several nodes through the usual
  variables: ``NNODES`` (> 1), ``NODE_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``
  (static rendezvous); one node uses ``--standalone`` (a free local port).
- No GPU: a plain ``python -m decamp <subcommand> ...`` (one process).
- ``DECAMP_NPROC=N`` overrides the process count per node (``N`` CPU processes on Gloo when
  there is no GPU); ``DECAMP_NPROC=0`` forces the plain single process.

The command is printed to stderr, then ``exec``-ed (this process becomes it).
"""

from __future__ import annotations

import glob
import os
import sys
from collections.abc import Mapping, Sequence

NPROC_ENV = "DECAMP_NPROC"
NNODES_ENV = "NNODES"
NODE_RANK_ENV = "NODE_RANK"
MASTER_ADDR_ENV = "MASTER_ADDR"
MASTER_PORT_ENV = "MASTER_PORT"
#: torchrun's own default port, used when several nodes give no MASTER_PORT.
DEFAULT_MASTER_PORT = 29500
TORCHRUN_MODULE = "torch.distributed.run"
PACKAGE = "decamp"
USAGE_EXIT = 2
#: Device nodes of the GPU drivers ``torch.cuda`` runs on (NVIDIA's, and ROCm's ``/dev/kfd``).
#: Where none exists no GPU can be visible, so the launcher skips the torch import (~2 s of
#: each training stage on these CPUs).
GPU_DEVICE_PATTERNS = ("/dev/nvidia[0-9]*", "/dev/kfd")


class LaunchError(ValueError):
    """Arguments or environment that cannot be turned into a launch command."""


def _env_int(env: Mapping[str, str], key: str, default: int, lo: int) -> int:
    raw = env.get(key, "").strip()
    if not raw:
        return default
    try:
        value = int(raw)
    except ValueError as exc:
        raise LaunchError(f"environment {key}={raw!r}: expected an integer >= {lo}") from exc
    if value < lo:
        raise LaunchError(f"environment {key}={raw!r}: expected an integer >= {lo}")
    return value


def launch_command(
    argv: Sequence[str], env: Mapping[str, str], gpu_count: int, python: str = sys.executable
) -> list[str]:
    """The command that runs ``decamp <argv...>`` on this machine.

    Args:
        argv: the decamp subcommand and its arguments, e.g. ``["pretrain", "-S", "x=1"]``.
        env: the environment (``DECAMP_NPROC``, ``NNODES``, ``NODE_RANK``, ``MASTER_ADDR``,
            ``MASTER_PORT``).
        gpu_count: CUDA devices visible to this process.
        python: the interpreter to run.

    Returns:
        ``[python, "-m", "decamp", *argv]`` for one plain process, or
        ``[python, "-m", "torch.distributed.run", <torchrun options>, "-m", "decamp", *argv]``.

    Raises:
        LaunchError: no subcommand, a malformed variable, or several nodes without
            ``MASTER_ADDR``.
    """
    if not argv or argv[0].startswith("-"):
        raise LaunchError("usage: python stages/train.py <decamp subcommand> [args...]")
    if gpu_count < 0:
        raise LaunchError(f"gpu_count must be >= 0, got {gpu_count}")
    nproc = _env_int(env, NPROC_ENV, gpu_count, 0)
    nnodes = _env_int(env, NNODES_ENV, 1, 1)
    program = ["-m", PACKAGE, *argv]
    if nproc == 0:
        if nnodes > 1:
            raise LaunchError(
                f"{NNODES_ENV}={nnodes} needs at least one process per node "
                f"(a GPU, or {NPROC_ENV}=N)"
            )
        return [python, *program]
    run = [python, "-m", TORCHRUN_MODULE, f"--nproc_per_node={nproc}"]
    if nnodes == 1:
        return [*run, "--standalone", *program]
    addr = env.get(MASTER_ADDR_ENV, "").strip()
    if not addr:
        raise LaunchError(
            f"{NNODES_ENV}={nnodes}: set {MASTER_ADDR_ENV} (host of node 0) on every node"
        )
    node_rank = _env_int(env, NODE_RANK_ENV, 0, 0)
    if node_rank >= nnodes:
        raise LaunchError(
            f"{NODE_RANK_ENV}={node_rank}: expected a value below {NNODES_ENV}={nnodes}"
        )
    port = _env_int(env, MASTER_PORT_ENV, DEFAULT_MASTER_PORT, 1)
    return [
        *run,
        f"--nnodes={nnodes}",
        f"--node_rank={node_rank}",
        f"--master_addr={addr}",
        f"--master_port={port}",
        *program,
    ]


def visible_gpus(device_patterns: Sequence[str] = GPU_DEVICE_PATTERNS) -> int:
    """CUDA devices torch sees (honours ``CUDA_VISIBLE_DEVICES``); 0 without importing torch
    when no GPU device node matches ``device_patterns``."""
    if not any(glob.glob(pattern) for pattern in device_patterns):
        return 0
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def main(argv: Sequence[str] | None = None) -> None:
    """Build the command for ``argv`` (default ``sys.argv[1:]``) and exec it."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        # DECAMP_NPROC decides the count alone: skip the (slow) torch import then.
        gpus = 0 if os.environ.get(NPROC_ENV, "").strip() else visible_gpus()
        cmd = launch_command(args, os.environ, gpus)
    except LaunchError as exc:
        print(f"stages/train.py: error: {exc}", file=sys.stderr)
        raise SystemExit(USAGE_EXIT) from exc
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    os.execv(cmd[0], cmd)


if __name__ == "__main__":
    main()
