"""The AV2 writer: a scenario's parquet and map JSON in AV2's layout, and whole splits.

A split's scenarios are generated in chunks, in one process or a pool; every scenario is a
pure function of (seed, split, index), so the bytes do not depend on the number of workers.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from decamp import atomic
from decamp.constants import scenario_filenames
from decamp.data.synthetic.constants import SCENARIO_ARROW_SCHEMA
from decamp.data.synthetic.scenario import SyntheticScenario, check_triple, generate_scenario
from decamp.workers import ordered_map

try:  # ~20x faster; writes exactly the bytes of json.dumps(..., separators=(",", ":")) here.
    import orjson

    def _dump_json(obj: Any) -> bytes:
        return orjson.dumps(obj)

except ImportError:  # pragma: no cover - depends on the environment

    def _dump_json(obj: Any) -> bytes:
        return json.dumps(obj, separators=(",", ":")).encode()


_STRING_COLUMNS = [f.name for f in SCENARIO_ARROW_SCHEMA if f.type == pa.string()]


def write_scenario(scenario: SyntheticScenario, split_dir: Path) -> Path:
    """Write one scenario in AV2's layout: ``<split_dir>/<id>/`` with its parquet and map JSON.

    Each file is written under a temporary name in the scenario directory, then renamed, so a
    killed run never leaves a truncated file under a final name.

    Args:
        scenario: from :func:`generate_scenario`.
        split_dir: the split's raw directory (created if missing).

    Returns:
        The scenario directory.
    """
    scenario_dir = Path(split_dir) / scenario.scenario_id
    scenario_dir.mkdir(parents=True, exist_ok=True)
    parquet_name, map_name = scenario_filenames(scenario.scenario_id)
    buffer = io.BytesIO()
    # Without the Arrow schema in the footer, readers see AV2's types (string, not polars'
    # large_string); dictionaries only for the repetitive strings, no statistics: fastest.
    pq.write_table(
        scenario.tracks.to_arrow(),
        buffer,
        store_schema=False,
        use_dictionary=_STRING_COLUMNS,
        write_statistics=False,
    )
    _write_atomic(scenario_dir / parquet_name, buffer.getvalue())
    _write_atomic(scenario_dir / map_name, _dump_json(scenario.map_json))
    return scenario_dir


#: Scenarios one worker process generates per task (amortises the hand-over).
SYNTHETIC_CHUNK = 64


def _write_range(split_dir: Path, split: str, seed: int, start: int, stop: int) -> list[str]:
    """Generate and write scenarios ``start..stop-1``; their ids in index order."""
    ids = []
    for index in range(start, stop):
        scenario = generate_scenario(seed, split, index)
        write_scenario(scenario, split_dir)
        ids.append(scenario.scenario_id)
    return ids


def write_synthetic_split(
    split_dir: Path,
    split: str,
    count: int,
    seed: int,
    on_written: Callable[[str], None] | None = None,
    workers: int = 1,
) -> list[str]:
    """Generate and write scenarios ``0..count-1`` of one split.

    Every scenario is a pure function of (seed, split, index), so the files are the same
    bytes for any number of ``workers``.

    Args:
        split_dir: the split's raw directory (created if missing).
        split: one of :data:`decamp.constants.SPLITS`.
        count: number of scenarios (>= 0).
        seed: non-negative base seed.
        on_written: called with each scenario id once its files are in place.
        workers: processes generating scenarios (chunks of :data:`SYNTHETIC_CHUNK`).

    Returns:
        The scenario ids, in index order.
    """
    check_triple(seed, split, 0)
    if count < 0:
        raise ValueError(f"synthetic {split} split: count must be >= 0, got {count}")
    if workers < 1:
        raise ValueError(f"synthetic {split} split: workers must be >= 1, got {workers}")
    ranges = [(i, min(i + SYNTHETIC_CHUNK, count)) for i in range(0, count, SYNTHETIC_CHUNK)]
    ids: list[str] = []

    def done(chunk: list[str]) -> None:
        ids.extend(chunk)
        if on_written is not None:
            for scenario_id in chunk:
                on_written(scenario_id)

    if workers == 1 or len(ranges) < 2:
        for start, stop in ranges:
            done(_write_range(split_dir, split, seed, start, stop))
        return ids
    # spawned workers (polars' thread pool does not survive fork()), results in index order
    args = [(split_dir, split, seed, a, b) for a, b in ranges]
    for chunk in ordered_map(_write_range, args, min(workers, len(ranges))):
        done(chunk)
    return ids


def _write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a unique temporary sibling (removed on any error),
    not fsynced: the download verifies every scenario on a rerun (:mod:`decamp.atomic`)."""
    atomic.write_bytes(path, data, durable=False)
