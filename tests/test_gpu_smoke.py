"""The parts of ``make gpu-smoke`` a machine without a GPU can check: the fresh work dir, the
kill of a stage's whole process tree on a timeout, the steady-state rate from the loop's
per-read rows, the scaling summary and its note under 2 GPUs, and the data it sizes.

The whole sequence runs on CPU Gloo ranks with a tiny model as ``make gpu-smoke-dry``
(minutes: not part of ``make test``); without CUDA the real one fails at once
(tests/test_cli_e2e.py).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import psutil
import pytest

from decamp.bench.gpu import (
    FEW_GPUS_NOTE,
    MARKER,
    STEPS_SERIES,
    GpuSmokeError,
    Rate,
    SmokePlan,
    fresh_work_dir,
    run_stage,
    scaling,
    smoke_train_scenes,
    steady_rate,
)


def test_a_fresh_work_dir_is_made_or_wiped_but_another_run_s_is_refused(tmp_path: Path) -> None:
    made = fresh_work_dir(tmp_path / "new")
    assert sorted(p.name for p in made.iterdir()) == [MARKER]
    (made / "pretrain").mkdir()
    (made / "pretrain" / "last.pt").write_text("an old run's checkpoint")
    again = fresh_work_dir(made)  # its own: wiped, so no old last.pt is resumed
    assert sorted(p.name for p in again.iterdir()) == [MARKER]

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(GpuSmokeError, match="not made by gpu-smoke"):
        fresh_work_dir(foreign)
    assert (foreign / "thesis.tex").read_text() == "keep me"
    assert fresh_work_dir(tmp_path / "empty-ok") == (tmp_path / "empty-ok").resolve()


#: A stage that starts a child in a session of its own (as torchrun starts its ranks), writes
#: the child's pid, and hangs.
HANGING_STAGE = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"],
                         start_new_session=True)
open(sys.argv[1], "w").write(str(child.pid))
time.sleep(600)
"""


def test_a_stage_past_its_timeout_is_killed_with_every_process_under_it(tmp_path: Path) -> None:
    pid_file = tmp_path / "child.pid"
    cmd = [sys.executable, "-c", HANGING_STAGE, str(pid_file)]
    with pytest.raises(GpuSmokeError, match="still running after 5 s; killed it and every"):
        run_stage(cmd, tmp_path, {}, "pre-training", timeout_s=5)
    child = int(pid_file.read_text())
    deadline = time.monotonic() + 10
    while psutil.pid_exists(child) and psutil.Process(child).status() != "zombie":
        assert time.monotonic() < deadline, "the stage's child (a rank) is still running"
        time.sleep(0.1)


def test_a_failing_stage_fails_loudly_with_its_output(tmp_path: Path) -> None:
    cmd = [sys.executable, "-c", "print('CUDA error: out of memory'); raise SystemExit(3)"]
    with pytest.raises(GpuSmokeError, match=r"fine-tuning failed \(exit 3\):\nCUDA error"):
        run_stage(cmd, tmp_path, {}, "fine-tuning", timeout_s=60)


def _rows(reads: list[tuple[int, float]]) -> list[dict[str, str]]:
    return [{"step": str(step), STEPS_SERIES: str(rate)} for step, rate in reads]


def test_steady_rate_leaves_the_warm_up_out() -> None:
    """Reads after steps 9, 19, 29, 39, 44 (0-based) at 1, 2, 4, 4 and 5 steps/s: with a
    warm-up of 20 steps the windows 20-29, 30-39 and 40-44 count: 25 steps in 2.5 + 2.5 +
    1 s."""
    rows = _rows([(9, 1.0), (19, 2.0), (29, 4.0), (39, 4.0), (44, 5.0)])
    rate = steady_rate(rows, warmup_steps=20)
    assert (rate.steps, rate.seconds) == (25, pytest.approx(6.0))
    assert rate.steps_per_s == pytest.approx(25 / 6)
    assert steady_rate(rows, warmup_steps=0).steps == 45


def test_scaling_is_the_steps_per_s_ratio_and_says_when_there_is_one_gpu() -> None:
    one, eight = Rate(100, 4.0), Rate(100, 5.0)  # 25 and 20 steps/s
    got = scaling(one, eight, 8)
    assert got["efficiency"] == pytest.approx(0.8)
    assert got["8"] == {"steps_per_s": 20.0, "timed_steps": 100}
    alone = scaling(one, None, 1)
    assert alone["efficiency"] is None and alone["note"] == FEW_GPUS_NOTE


def test_the_data_gives_every_rank_its_timed_steps(tmp_path: Path) -> None:
    """32 scenes per GPU on 8 GPUs: (20 + 100 + 2 x 10) steps x 256 scenes x 1.15."""
    plan = SmokePlan(work=tmp_path, params_file=tmp_path / "params.yaml", ranks=8)
    assert smoke_train_scenes(32, 8, plan) == 41216
