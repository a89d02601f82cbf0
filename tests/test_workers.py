"""decamp.workers.ordered_map: results in task order, a task's exception raised as itself,
and a worker that dies (at any moment) an immediate WorkerDiedError, never a hang."""

from __future__ import annotations

import os
import signal

import pytest

from decamp.workers import WorkerDiedError, ordered_map


def square(x: int) -> int:
    return x * x


def env_value(name: str) -> str | None:
    return os.environ.get(name)


def fails_on(x: int, bad: int) -> int:
    if x == bad:
        raise KeyError(f"task {x}")
    return x


def dies_on(x: int, bad: int) -> int:
    if x == bad:
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def big(x: int) -> bytes:
    """A result far larger than a pipe's buffer, so a worker is busy sending it."""
    return bytes([x % 256]) * (8 << 20)


@pytest.mark.parametrize(("workers", "depth"), [(1, 1), (2, 1), (2, 2), (3, 4), (8, 2)])
def test_results_come_in_task_order(workers: int, depth: int) -> None:
    tasks = [(i,) for i in range(11)]
    assert list(ordered_map(square, tasks, workers, depth)) == [i * i for i in range(11)]


def test_no_tasks_no_workers() -> None:
    assert list(ordered_map(square, [], 4)) == []


def test_workers_start_with_the_environment_given() -> None:
    name = "DECAMP_TEST_WORKERS_ENV"
    assert list(ordered_map(env_value, [(name,)] * 3, 2, env={name: "1"})) == ["1"] * 3
    assert name not in os.environ  # the parent's own environment is put back


def test_a_tasks_exception_is_raised_as_itself_with_the_workers_traceback() -> None:
    with pytest.raises(KeyError, match="task 3") as caught:
        list(ordered_map(fails_on, [(i, 3) for i in range(6)], 2))
    assert any("in a worker process" in note for note in caught.value.__notes__)


@pytest.mark.parametrize("bad", [0, 3, 5])
def test_a_worker_that_dies_mid_task_is_named_at_once(bad: int) -> None:
    with pytest.raises(WorkerDiedError, match=f"task {bad + 1} of 6 was in flight") as caught:
        list(ordered_map(dies_on, [(i, bad) for i in range(6)], 2))
    assert caught.value.task == bad


def test_a_worker_killed_while_it_sends_a_large_result_is_named() -> None:
    """The case ProcessPoolExecutor hangs on: SIGKILL halfway through a result's bytes."""
    results = ordered_map(big, [(i,) for i in range(6)], 2)
    assert next(results)[:1] == b"\x00"
    # the generator is paused in the parent: both workers are busy sending their 8 MB results
    frame = results.gi_frame
    assert frame is not None
    workers = frame.f_locals["pool"]
    os.kill(workers[1].process.pid, signal.SIGKILL)
    with pytest.raises(WorkerDiedError, match="of 6 was in flight"):
        list(results)
    assert all(not w.process.is_alive() for w in workers)


@pytest.mark.parametrize(("workers", "depth"), [(0, 1), (1, 0)])
def test_bad_pool_sizes_are_refused(workers: int, depth: int) -> None:
    with pytest.raises(ValueError, match="must be >= 1"):
        list(ordered_map(square, [(1,)], workers, depth))
