"""Bounded ingest: a scenario past a cap of ``transform.max_*`` is a ``too_large`` reject
found in the file's metadata or size, before it is decoded (so it costs no memory); a worker
process that dies makes the transform fail at once, naming the task, with no store left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from decamp.bench.transform import replicate_scenarios
from decamp.constants import scenario_filenames
from decamp.data.av2io import IngestLimits, RejectReason, TransformError, read_scenario
from decamp.data.store import SceneStore
from decamp.data.transform import transform_split
from tests.conftest import PARAMS_FILE, SAMPLE_DIR, SAMPLE_ID, SAMPLE_SPLIT

#: What the transform's Arrow allocations may peak at when every big file is refused: far
#: below what decoding any of them takes (hundreds of MB), above a few real scenes.
REFUSED_PEAK_BYTES = 32 << 20
#: Guard against a hang (the bug: the transform waited for a dead worker for ever).
HANG_GUARD_S = 180


def _scenario_dir(root: Path, sid: str) -> Path:
    """A scenario dir holding the real sample's map (the track table is written by the test)."""
    path = root / sid
    path.mkdir(parents=True)
    (path / scenario_filenames(sid)[1]).write_bytes(
        (SAMPLE_DIR / scenario_filenames(SAMPLE_ID)[1]).read_bytes()
    )
    return path


def _constant_table(sid: str, rows: int, object_type: str = "vehicle") -> pa.Table:
    """``rows`` rows of one constant AV row, strings dictionary-encoded: a few KB as zstd."""

    def text(value: str) -> pa.DictionaryArray:
        return pa.DictionaryArray.from_arrays(np.zeros(rows, np.int32), pa.array([value]))

    zeros = np.zeros(rows)
    return pa.table(
        {
            "scenario_id": text(sid),
            "track_id": text("AV"),
            "object_type": text(object_type),
            "object_category": np.full(rows, 3, np.int64),
            "timestep": np.full(rows, 50, np.int64),
            "position_x": zeros,
            "position_y": zeros,
            "heading": zeros,
            "velocity_x": zeros,
            "velocity_y": zeros,
            "focal_track_id": text("AV"),
            "city": text("austin"),
        }
    )


def _write_rows(path: Path, sid: str, rows: int, row_group: int = 1_000_000) -> None:
    """A zstd Parquet file of ``rows`` constant rows, written a row group at a time."""
    table = _constant_table(sid, min(rows, row_group))
    with pq.ParquetWriter(path, table.schema, compression="zstd") as writer:
        for start in range(0, rows, row_group):
            writer.write_table(table.slice(0, min(row_group, rows - start)))


# A child: the `decamp transform` command on a raw split, then Arrow's peak allocation.
_TRANSFORM_AND_PEAK = """
import json, sys
import pyarrow as pa
from decamp.cli import app
raw, out, params = sys.argv[1:4]
try:
    app(["transform", "--split", "train", "--raw", raw, "--out", out, "--workers", "1",
         "--params", params, "--no-progress"], standalone_mode=False)
finally:
    print(json.dumps({"peak": pa.default_memory_pool().max_memory()}))
"""


def test_millions_of_rows_are_refused_from_the_metadata(tmp_path: Path) -> None:
    """The issue's case: a small zstd file of millions of constant rows took the transform to
    GBs before its reject. Now: a ``too_large`` reject from the metadata, nothing decoded."""
    raw = tmp_path / "raw"
    big = "0000000a-0000-4000-8000-00000000000a"
    path = _scenario_dir(raw, big) / scenario_filenames(big)[0]
    _write_rows(path, big, 3_000_000)
    assert path.stat().st_size < 1 << 20  # tiny on disk
    out = tmp_path / "scenes"
    args = [sys.executable, "-c", _TRANSFORM_AND_PEAK, str(raw), str(out), str(PARAMS_FILE)]
    done = subprocess.run(args, capture_output=True, text=True, check=True, timeout=HANG_GUARD_S)
    peak = json.loads(done.stdout.strip().splitlines()[-1])["peak"]
    assert peak < REFUSED_PEAK_BYTES, f"Arrow peaked at {peak} bytes: the rows were decoded"
    (reject,) = SceneStore(out).rejects_table().rows(named=True)
    assert reject["scenario_id"] == big and reject["reason"] == RejectReason.TOO_LARGE
    assert "3000000 rows" in reject["detail"] and "transform.max_track_rows" in reject["detail"]


LIMITS = IngestLimits(max_track_rows=220_000, max_track_bytes=64 << 20, max_map_bytes=8 << 20)


def _reason(path: Path, limits: IngestLimits) -> TransformError:
    with pytest.raises(TransformError) as info:
        read_scenario(path, limits)
    return info.value


def test_a_short_dictionary_of_long_strings_is_counted_before_it_is_expanded(
    tmp_path: Path,
) -> None:
    """100 rows whose object_type is one 1 MB dictionary entry: 100 MB once decoded, a
    megabyte in the metadata. It is counted as indices, never expanded."""
    sid = "0000000b-0000-4000-8000-00000000000b"
    path = _scenario_dir(tmp_path, sid)
    pq.write_table(_constant_table(sid, 100, "v" * (1 << 20)), path / scenario_filenames(sid)[0])
    before = pa.default_memory_pool().max_memory()
    error = _reason(path, LIMITS)
    assert error.reason == RejectReason.TOO_LARGE
    assert "dictionary strings are decoded" in error.detail and "max_track_bytes" in error.detail
    if before < 100 << 20:  # the pool's peak is process-wide: only meaningful below it
        assert pa.default_memory_pool().max_memory() < 100 << 20


@pytest.mark.parametrize(
    ("limits", "needle"),
    [
        (IngestLimits(2_433, 64 << 20, 8 << 20), "2434 rows, more than transform.max_track_rows"),
        (IngestLimits(220_000, 300_000, 8 << 20), "more than transform.max_track_bytes = 300000"),
        (IngestLimits(220_000, 64 << 20, 99_873), "99874 bytes, more than transform.max_map_bytes"),
    ],
    ids=["rows", "bytes", "map"],
)
def test_each_cap_refuses_the_real_sample_just_past_it(limits: IngestLimits, needle: str) -> None:
    """The real sample has 2,434 rows, 335,761 uncompressed bytes in the read columns and a
    99,874-byte map: one below each is refused, naming the param; at the defaults it reads."""
    error = _reason(SAMPLE_DIR, limits)
    assert error.reason == RejectReason.TOO_LARGE and needle in error.detail
    assert read_scenario(SAMPLE_DIR, LIMITS).num_tracks == 58


def test_the_caps_are_params_recorded_with_the_store(params: object, tmp_path: Path) -> None:
    from decamp.params import Params

    assert isinstance(params, Params)
    t = params.transform
    limits = IngestLimits(t.max_track_rows, t.max_track_bytes, t.max_map_bytes)
    assert limits == LIMITS  # params.yaml's values, sized in its comments
    out = tmp_path / "scenes"
    summary = transform_split(SAMPLE_SPLIT, out, split="train", limits=limits)
    assert summary.scenes == 1
    stored = SceneStore(out).summary()["params"]
    assert {k: stored[k] for k in ("max_track_rows", "max_track_bytes", "max_map_bytes")} == {
        "max_track_rows": 220_000,
        "max_track_bytes": 64 << 20,
        "max_map_bytes": 8 << 20,
    }


# --------------------------------------------------------------------------- a worker that dies
# A child: the transform with 2 workers. When the first task's result arrives it prints
# "result" and waits for a line on stdin: the parent sends no task meanwhile, and both workers
# still hold tasks (6 tasks, 2 in flight per worker: tasks 1-4 are sent, and only task 0 is
# done), so the test kills a worker that holds a task whatever the machine's speed or load.
_TRANSFORM_TWO_WORKERS = """
import sys
from pathlib import Path
from decamp.data import store
from decamp.data.transform import transform_split
append = store.SceneStoreWriter.append
def told(self, rows):
    print("result", flush=True)
    sys.stdin.readline()
    append(self, rows)
store.SceneStoreWriter.append = told
transform_split(Path(sys.argv[1]), Path(sys.argv[2]), split="train", workers=2)
print("finished", flush=True)
"""


def _spawned_workers(pid: int) -> list[int]:
    """The multiprocessing workers among the children of ``pid`` (Linux /proc)."""
    children: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        children += [int(c) for c in text]
    workers = []
    for child in children:
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline:
            workers.append(child)
    return workers


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("victim", [0, 1], ids=["first-worker", "second-worker"])
def test_a_killed_worker_fails_the_transform_naming_the_task(tmp_path: Path, victim: int) -> None:
    raw, out = tmp_path / "raw", tmp_path / "scenes"
    replicate_scenarios(SAMPLE_SPLIT, raw, 6 * 64, jitter=0.0)  # 6 tasks of 64 scenes
    child = subprocess.Popen(
        [sys.executable, "-c", _TRANSFORM_TWO_WORKERS, str(raw), str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert child.stdout is not None and child.stdin is not None
        assert child.stdout.readline().strip() == "result"  # paused, both workers hold tasks
        workers = _spawned_workers(child.pid)
        assert len(workers) == 2, workers  # started with the pool, alive until its end
        os.kill(workers[victim], signal.SIGKILL)
        started = time.monotonic()
        _, stderr = child.communicate("go\n", timeout=HANG_GUARD_S)
        waited = time.monotonic() - started
    except subprocess.TimeoutExpired:
        os.killpg(child.pid, signal.SIGKILL)
        child.communicate()
        pytest.fail(f"the transform still waited {HANG_GUARD_S} s after its worker was killed")
    assert child.returncode != 0
    assert "worker process died" in stderr and "task " in stderr and " of 6 " in stderr, stderr
    assert waited < HANG_GUARD_S
    assert not out.exists()  # no partial store
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]  # no temp dir left


def test_the_cli_names_a_dead_worker_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from decamp.cli import app
    from decamp.data import transform

    def dies(*args: object, **kwargs: object) -> object:
        raise transform.WorkerDiedError(2, ["a", "b"], 5)

    monkeypatch.setattr(transform, "transform_split", dies)
    done = CliRunner().invoke(
        app, ["transform", "--split", "train", "--params", str(PARAMS_FILE), "--no-progress"]
    )
    assert done.exit_code == 1
    assert done.output.strip().splitlines() == [
        "decamp: error: a transform worker process died (killed by a signal, e.g. by the OOM "
        "killer) while task 3 of 5 (entries a .. b) was in flight; nothing was written"
    ]
    assert pl is not None  # polars is imported by the store reader above
