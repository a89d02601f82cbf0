"""An ordered map over worker processes that fails fast when a worker dies.

Each worker is a spawned process with a pipe of its own, so a worker killed at any moment
(SIGKILL, the OOM killer), even halfway through sending a result, closes its pipe, and the
parent reads end-of-file and stops with :class:`WorkerDiedError`. A
:class:`concurrent.futures.ProcessPoolExecutor` shares one result queue, with one lock,
between its workers: a worker killed while holding that lock, halfway through a large result,
leaves the pool waiting for the rest of the message for ever (seen in the transform's own
test, about one run in ten under load).
"""

from __future__ import annotations

import multiprocessing
import os
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any, Generic, TypeVar

__all__ = ["WorkerDiedError", "ordered_map"]

R = TypeVar("R")

#: Seconds a worker is given to exit after the last task before it is killed.
_EXIT_GRACE_S = 5.0
#: The message that tells a worker to exit.
_STOP = None


class WorkerDiedError(RuntimeError):
    """A worker process died with a task in flight.

    Args:
        task: the index of the first task it held (0-based), or of the first unfinished task.
        tasks: the number of tasks.
    """

    def __init__(self, task: int, tasks: int) -> None:
        super().__init__(f"a worker process died while task {task + 1} of {tasks} was in flight")
        self.task = task
        self.tasks = tasks


@dataclass
class _RemoteError:
    """An exception raised by a task, carried back to the parent with its traceback."""

    error: BaseException
    trace: str


def _serve(conn: Connection, fn: Callable[..., Any]) -> None:
    """A worker's loop: ``(index, args)`` in, ``(index, result or _RemoteError)`` out."""
    while (message := conn.recv()) is not _STOP:
        index, args = message
        try:
            reply: Any = fn(*args)
        except BaseException as exc:
            reply = _RemoteError(exc, traceback.format_exc())
        try:
            conn.send((index, reply))
        except Exception as exc:  # an unpicklable result or exception
            conn.send((index, _RemoteError(RuntimeError(repr(exc)), traceback.format_exc())))
    conn.close()


@dataclass
class _Worker(Generic[R]):
    process: BaseProcess
    conn: Connection
    held: list[int] = field(default_factory=list)  # task indices sent, in order


@contextmanager
def _environment(env: dict[str, str]) -> Iterator[None]:
    """``os.environ`` updated by ``env`` for the block (spawned workers inherit it)."""
    saved = {name: os.environ.get(name) for name in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _stop(workers: list[_Worker[Any]], kill: bool) -> None:
    """End every worker: a stop message and a short wait, or (``kill``) SIGKILL at once."""
    for worker in workers:
        if not kill:
            with suppress(OSError):
                worker.conn.send(_STOP)
    for worker in workers:
        if kill:
            worker.process.kill()
        worker.process.join(None if kill else _EXIT_GRACE_S)
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join()
        worker.conn.close()


def ordered_map(
    fn: Callable[..., R],
    tasks: Sequence[tuple[Any, ...]],
    workers: int,
    in_flight_per_worker: int = 2,
    env: dict[str, str] | None = None,
) -> Iterator[R]:
    """``fn(*args)`` for each ``args`` of ``tasks`` in ``workers`` spawned processes, yielded
    in task order; at most ``in_flight_per_worker`` tasks per worker are sent and not yet
    yielded, so memory stays bounded by the window, not by the number of tasks.

    ``fn`` must be importable (a module-level function). A task's exception is raised here,
    as itself, with the worker's traceback as its ``__cause__`` note. With ``env`` the
    workers start with those environment variables set.

    Raises:
        WorkerDiedError: a worker died; every other worker is killed at once.
        ValueError: ``workers`` or ``in_flight_per_worker`` < 1.
    """
    if workers < 1 or in_flight_per_worker < 1:
        raise ValueError(
            f"workers and in_flight_per_worker must be >= 1, got {workers}, {in_flight_per_worker}"
        )
    context = multiprocessing.get_context("spawn")
    pool: list[_Worker[R]] = []
    with _environment(env or {}):
        for _ in range(min(workers, len(tasks))):
            parent_end, child_end = context.Pipe(duplex=True)
            process = context.Process(target=_serve, args=(child_end, fn), daemon=True)
            process.start()
            child_end.close()  # only the worker holds its end: its death is our EOF
            pool.append(_Worker(process, parent_end))
    killed = True
    try:
        yield from _drive(pool, tasks, in_flight_per_worker)
        killed = False
    finally:
        _stop(pool, kill=killed)


def _drive(pool: list[_Worker[R]], tasks: Sequence[tuple[Any, ...]], depth: int) -> Iterator[R]:
    """Send tasks round the pool, read replies as they come, yield them in task order."""
    done: dict[int, R] = {}
    sent = 0
    for next_out in range(len(tasks)):
        while True:
            while sent < len(tasks) and sent - next_out < depth * len(pool):
                worker = min(pool, key=lambda w: len(w.held))
                worker.conn.send((sent, tasks[sent]))
                worker.held.append(sent)
                sent += 1
            if next_out in done:
                break
            by_conn = {w.conn: w for w in pool}
            by_sentinel = {w.process.sentinel: w for w in pool}
            for ready in wait([*by_conn, *by_sentinel]):
                worker = by_conn[ready] if ready in by_conn else by_sentinel[ready]  # type: ignore[index]
                _receive(worker, done, next_out, len(tasks))
        yield done.pop(next_out)


def _receive(worker: _Worker[R], done: dict[int, R], next_out: int, tasks: int) -> None:
    """Read every reply waiting on ``worker``'s pipe into ``done``; a closed pipe or an exited
    process with nothing left to read is a dead worker."""
    try:
        while worker.conn.poll():
            index, reply = worker.conn.recv()
            worker.held.remove(index)
            if isinstance(reply, _RemoteError):
                reply.error.add_note(f"in a worker process:\n{reply.trace}")
                raise reply.error
            done[index] = reply
    except (EOFError, OSError):
        pass
    else:
        if worker.process.exitcode is None:
            return
    raise WorkerDiedError(worker.held[0] if worker.held else next_out, tasks) from None
