"""Everything distributed, in one place: where this process sits, the process group (with a
timeout, and an abort path on failure), the collectives, how a batch is shared out over the
ranks, and the loss means over the global batch.

**Ranks.** Under ``torchrun`` (``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` in the
environment) :func:`init_distributed` starts the process group, NCCL on a CUDA device
``cuda:LOCAL_RANK``, Gloo on CPU, with ``timeout_s`` on every collective; without those
variables everything runs as one plain process (rank 0 of 1) and the collectives below are
no-ops. A rank that fails calls :func:`abort` rather than :func:`teardown`: it leaves the
group without waiting for its peers (which may sit in a collective it will never join) and
exits, so the launcher sees the failure at once and ends the other ranks of its node; ranks
on other nodes see their peer's sockets close (Gloo), or their collective time out after
``timeout_s`` (NCCL), and fail in turn.

**The batch share** (:class:`BatchScope`, :func:`batch_share`). ``batch_size`` counts the
scenes of one rank (``rank``, the default: the global batch is ``batch_size x world``, as in
Lightning and Forecast-MAE, so adding GPUs adds throughput), or of the whole step
(``global``: ``batch_size`` scenes shared out over the ranks, which differ by at most one
scene, so 1, 3 or 8 ranks take the same steps). A world of one is the same in both.

**Means over the global batch** (:func:`weighted_mean`, :func:`global_batch_means`). A loss
term such as "L1 over the masked, valid steps" is ``sum(err · w) / sum(w)``. Under DDP each
rank sees a share of the global batch and DDP averages the ranks' gradients, so a per-rank
mean would weigh a step of a sparse (or small) share more than one of a dense share. Inside
:func:`global_batch_means` (the training loop's step), :func:`weighted_mean` sums the
weights over the ranks instead (one scalar all-reduce) and scales by the world size, so the
averaged gradient is exactly the global batch's, whatever each rank's share:
``(1/W) Σ_r ∂(W · s_r / Σ_r' w_r') = ∂(Σ_r s_r) / Σ_r w_r``. Outside that scope (one process,
validation, evaluation) it is the plain local mean, so a single-process run computes what it
always did, bit for bit.
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Iterator, Mapping
from contextvars import ContextVar
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn

from decamp.choices import BatchScope

#: Environment variables ``torchrun`` sets in every worker.
TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
DEVICE_CHOICES = ("auto", "cpu", "cuda")
#: The collective timeout when none is given (``*.collective_timeout_s`` sets the stages').
DEFAULT_TIMEOUT_S = 300.0
#: The smallest weight a mean divides by (an empty selection gives 0, not NaN).
MIN_WEIGHT = 1.0


class DistributedError(RuntimeError):
    """A distributed set-up that cannot work (bad env, device or batch share)."""


# --------------------------------------------------------------------------- ranks


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int
    local_rank: int
    world_size: int
    device: torch.device
    #: True when this call initialised the process group (and so must tear it down).
    owns_group: bool
    #: ranks on this node (``LOCAL_WORLD_SIZE``; 1 for a plain process).
    local_world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1 or self.owns_group

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def under_torchrun(env: Mapping[str, str] | None = None) -> bool:
    """True when every variable ``torchrun`` sets is present."""
    env = os.environ if env is None else env
    return all(key in env for key in TORCHRUN_ENV)


def _env_int(env: Mapping[str, str], key: str) -> int:
    try:
        return int(env[key])
    except ValueError as exc:
        raise DistributedError(f"environment {key}={env[key]!r}: expected an integer") from exc


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """The torch device of ``device`` for this rank.

    ``auto`` → ``cuda:local_rank`` when CUDA is available, else ``cpu``; ``cuda`` →
    ``cuda:local_rank``; ``cpu`` and ``cuda:N`` as given.

    Raises:
        DistributedError: CUDA asked for but not available, or an unknown device string.
    """
    kind = device.split(":", 1)[0]
    if device not in DEVICE_CHOICES and kind != "cuda":
        raise DistributedError(
            f"device: expected one of {', '.join(DEVICE_CHOICES)} or cuda:N, got {device!r}"
        )
    if device == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise DistributedError(f"device {device!r} asked for, but no CUDA device is available")
    if device.startswith("cuda:"):
        return torch.device(device)
    return torch.device("cuda", local_rank)


def init_distributed(
    device: str = "auto",
    env: Mapping[str, str] | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> DistInfo:
    """Initialise the process group when launched by ``torchrun``; describe a plain run otherwise.

    Args:
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
        env: the environment (default ``os.environ``).
        timeout_s: how long any collective may wait for its peers before it raises (and, on
            NCCL, the watchdog ends the process).

    Returns:
        This process's :class:`DistInfo`. When a process group already exists (a caller set
        it up) it is reused and left alone at teardown.

    Raises:
        DistributedError: a malformed variable, a bad device, a LOCAL_RANK without its GPU,
            or a timeout that is not positive.
    """
    if not timeout_s > 0:
        raise DistributedError(f"collective timeout must be > 0 s, got {timeout_s}")
    env = os.environ if env is None else env
    local_world = _env_int(env, "LOCAL_WORLD_SIZE") if "LOCAL_WORLD_SIZE" in env else 1
    if dist.is_available() and dist.is_initialized():
        local = _env_int(env, "LOCAL_RANK") if "LOCAL_RANK" in env else 0
        dev = resolve_device(device, local)
        return DistInfo(dist.get_rank(), local, dist.get_world_size(), dev, False, local_world)
    if not under_torchrun(env):
        return DistInfo(0, 0, 1, resolve_device(device, 0), False)
    rank, world, local = (_env_int(env, key) for key in TORCHRUN_ENV)
    dev = resolve_device(device, local)
    timeout = datetime.timedelta(seconds=timeout_s)
    if dev.type == "cuda":
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DistributedError(
                f"LOCAL_RANK={local} needs {dev}, but only "
                f"{torch.cuda.device_count()} GPUs are visible"
            )
        torch.cuda.set_device(dev)
        dist.init_process_group("nccl", rank=rank, world_size=world, device_id=dev, timeout=timeout)
    else:
        dist.init_process_group("gloo", rank=rank, world_size=world, timeout=timeout)
    return DistInfo(rank, local, world, dev, True, local_world)


def teardown(info: DistInfo) -> None:
    """Destroy the process group if :func:`init_distributed` created it (every rank, after
    the last collective)."""
    if info.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def abort(info: DistInfo) -> None:
    """Leave the process group of a failed rank without waiting for its peers.

    :func:`teardown` would wait for collectives the peers are blocked in (NCCL's destroy
    waits for pending work); aborting frees this rank to exit non-zero at once, which is
    what ends the job (the launcher reaps the node's other ranks; see the module text).
    """
    if not (info.owns_group and dist.is_initialized()):
        return
    from torch.distributed.distributed_c10d import _abort_process_group

    # nothing left to abort raises; the process exits either way
    with contextlib.suppress(RuntimeError, ValueError):
        _abort_process_group()


@contextlib.contextmanager
def distributed(device: str = "auto", timeout_s: float = DEFAULT_TIMEOUT_S) -> Iterator[DistInfo]:
    """``with distributed() as info:`` — :func:`init_distributed`, then :func:`teardown`, or
    :func:`abort` when the body raises."""
    info = init_distributed(device, timeout_s=timeout_s)
    try:
        yield info
    except BaseException:
        abort(info)
        raise
    teardown(info)


def _active() -> bool:
    return dist.is_available() and dist.is_initialized()


def get_rank() -> int:
    """This process's global rank (0 outside a process group)."""
    return dist.get_rank() if _active() else 0


def get_world_size() -> int:
    """Number of processes in the job (1 outside a process group)."""
    return dist.get_world_size() if _active() else 1


def is_main() -> bool:
    """True on rank 0 — the only rank that logs, checkpoints and writes outputs."""
    return get_rank() == 0


def barrier() -> None:
    """Wait for every rank (no-op in a single process)."""
    if _active():
        dist.barrier()


def all_reduce_sum(tensor: Tensor) -> Tensor:
    """Sum ``tensor`` over ranks in place and return it (unchanged in a single process)."""
    if _active():
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` wrapper (the model itself otherwise)."""
    inner = getattr(model, "module", None)
    if isinstance(model, nn.parallel.DistributedDataParallel) and isinstance(inner, nn.Module):
        return inner
    return model


# --------------------------------------------------------------------------- the batch share


def split_sizes(total: int, world: int) -> tuple[int, ...]:
    """``total`` items shared out over ``world`` ranks, the first ``total mod world`` ranks one
    more: the sizes of ``items[rank::world]`` and of :func:`split_bounds`' parts."""
    if world < 1 or total < 0:
        raise DistributedError(f"cannot share {total} items over {world} ranks")
    base, extra = divmod(total, world)
    return tuple(base + (1 if r < extra else 0) for r in range(world))


def split_bounds(total: int, world: int, rank: int) -> tuple[int, int]:
    """``[start, stop)`` of rank ``rank``'s contiguous part of ``total`` items
    (:func:`split_sizes`)."""
    if not 0 <= rank < world:
        raise DistributedError(f"rank {rank} outside a world of {world}")
    sizes = split_sizes(total, world)
    start = sum(sizes[:rank])
    return start, start + sizes[rank]


@dataclass(frozen=True)
class BatchShare:
    """How one training step's scenes are shared out over the ranks."""

    scope: BatchScope
    world: int
    #: scenes of every rank, rank by rank
    per_rank: tuple[int, ...]

    @property
    def global_batch(self) -> int:
        """Scenes of one optimizer step over every rank."""
        return sum(self.per_rank)

    def describe(self) -> str:
        """e.g. ``global batch 64 = 32 per rank x 2 ranks`` or ``global batch 10 over 3
        ranks (4, 3, 3)``."""
        if len(set(self.per_rank)) == 1:
            return (
                f"global batch {self.global_batch} = {self.per_rank[0]} per rank x "
                f"{self.world} rank{'s' if self.world > 1 else ''}"
            )
        shares = ", ".join(str(n) for n in self.per_rank)
        return f"global batch {self.global_batch} over {self.world} ranks ({shares})"

    def as_dict(self) -> dict[str, object]:
        """What a checkpoint records (plain types)."""
        return {
            "scope": str(self.scope),
            "world_size": self.world,
            "per_rank": list(self.per_rank),
            "global": self.global_batch,
        }


def batch_share(batch_size: int, scope: str, world: int) -> BatchShare:
    """The share of ``batch_size`` under ``scope`` at ``world`` ranks.

    Raises:
        DistributedError: a world below 1, a batch below 1, an unknown scope, or a global
            batch too small to give every rank a scene.
    """
    if world < 1:
        raise DistributedError(f"world size must be >= 1, got {world}")
    if batch_size < 1:
        raise DistributedError(f"batch_size must be >= 1, got {batch_size}")
    try:
        kind = BatchScope(scope)
    except ValueError as exc:
        choices = ", ".join(s.value for s in BatchScope)
        raise DistributedError(f"batch_scope: expected one of {choices}, got {scope!r}") from exc
    if kind == BatchScope.RANK:
        return BatchShare(kind, world, (batch_size,) * world)
    if batch_size < world:
        raise DistributedError(
            f"batch_size={batch_size} (batch_scope=global) cannot give each of the {world} "
            f"ranks a scene; use a global batch of at least {world}, or batch_scope=rank"
        )
    return BatchShare(kind, world, split_sizes(batch_size, world))


# --------------------------------------------------------------------------- global means

_GLOBAL: ContextVar[bool] = ContextVar("decamp_global_batch_means", default=False)


def _world() -> int:
    if _GLOBAL.get() and _active():
        return dist.get_world_size()
    return 1


def weighted_mean(total: Tensor, weight: Tensor) -> Tensor:
    """``total / max(weight, 1)``, the weight summed over the ranks inside
    :func:`global_batch_means`.

    Args:
        total: () the weighted sum of a term over this rank's batch (carries the gradient).
        weight: () the sum of the weights (a count; no gradient flows through it).

    Returns:
        () the mean; under DDP, ``world · total / Σ_ranks weight`` so that DDP's gradient
        average is the gradient of the global batch's mean.
    """
    world = _world()
    if world == 1:
        return total / weight.clamp(min=MIN_WEIGHT)
    summed = weight.detach().clone()
    dist.all_reduce(summed, op=dist.ReduceOp.SUM)
    return total * world / summed.clamp(min=MIN_WEIGHT)


def batch_world() -> int:
    """How many ranks share the global batch: the world size inside
    :func:`global_batch_means` under DDP, else 1."""
    return _world()


def global_sum(x: Tensor) -> Tensor:
    """``x`` summed over the ranks inside :func:`global_batch_means` (autograd flows back to
    every rank's ``x``, so a statistic of the global batch trains like the one process's);
    ``x`` itself outside it."""
    if _world() == 1:
        return x
    from torch.distributed.nn.functional import all_reduce

    return all_reduce(x, op=dist.ReduceOp.SUM)


@contextlib.contextmanager
def global_batch_means() -> Iterator[None]:
    """Make :func:`weighted_mean` a mean over the global batch (every rank must enter it and
    compute the same terms, since each mean is a collective)."""
    token = _GLOBAL.set(True)
    try:
        yield
    finally:
        _GLOBAL.reset(token)
