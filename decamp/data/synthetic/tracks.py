"""The AV2 scenario table of the simulated agents: categories, track ids, city coordinates.

The AV (track ``AV``, category UNSCORED as in the real data) is observed at every step; the
FOCAL track and the SCORED tracks are fully observed, dynamic, moving and near the AV at the
current step; other fully observed tracks are UNSCORED; partially observed ones are
TRACK_FRAGMENTs.
"""

from __future__ import annotations

import uuid
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl
import pyarrow as pa

from decamp.constants import AV_TRACK_ID, CURRENT_STEP, HISTORY_STEPS, TrackCategory
from decamp.data.synthetic.agents import Agents
from decamp.data.synthetic.arrays import IntArray
from decamp.data.synthetic.constants import (
    HEADING_DECIMALS,
    MAP_ID_RANGE,
    MIN_TRACK_STEPS,
    SCORED_MIN_PATH_M,
    SCORED_RADIUS_M,
    START_NS_RANGE,
    STEP_NS,
    SYNTHETIC_NAMESPACE,
    TRACK_DECIMALS,
    TRACK_ID_MAX_GAP,
    TRACK_ID_RANGE,
)
from decamp.data.synthetic.frame import CityFrame
from decamp.geometry import wrap_angle


def _categories(rng: np.random.Generator, agents: Agents) -> tuple[IntArray, int]:
    """AV2-like track categories (A,) and the focal agent's index.

    Candidates are fully observed, dynamic, moving tracks other than the AV's; those near the
    AV at the current step are SCORED, and the FOCAL track is drawn among them (vehicles
    preferred), else among all candidates, else the anchored focal seed.
    """
    valid = agents.valid
    full = valid.all(axis=1)
    step = np.linalg.norm(np.diff(agents.position, axis=1), axis=-1)
    path = (step * (valid[:, 1:] & valid[:, :-1])).sum(axis=1)
    here = agents.position[:, CURRENT_STEP]
    near = np.linalg.norm(here - here[agents.av], axis=1) <= SCORED_RADIUS_M
    mover = full & agents.dynamic & (path >= SCORED_MIN_PATH_M)
    mover[agents.av] = False
    scored = mover & near
    focal = 1  # the anchored focal seed
    for pool in (scored & agents.vehicle, scored, mover):
        if pool.any():
            focal = int(rng.choice(np.flatnonzero(pool)))
            break
    category = np.where(
        full, TrackCategory.UNSCORED_TRACK.value, TrackCategory.TRACK_FRAGMENT.value
    )
    category[scored] = TrackCategory.SCORED_TRACK.value
    category[focal] = TrackCategory.FOCAL_TRACK.value
    return category.astype(np.int64), focal


def tracks_table(
    rng: np.random.Generator,
    agents: Agents,
    frame: CityFrame,
    scenario_id: str,
    city: str,
    steps: int,
) -> pl.DataFrame:
    """AV2's scenario table over the first ``steps`` steps, in city coordinates."""
    category, focal = _categories(rng, agents)
    A = len(category)
    valid = agents.valid[:, :steps]
    keep = valid.sum(axis=1) >= MIN_TRACK_STEPS
    keep[[agents.av, focal]] = True
    first_id = int(rng.integers(*TRACK_ID_RANGE))
    numbers = first_id + np.cumsum(rng.integers(1, TRACK_ID_MAX_GAP, size=A))
    names = rng.permutation(numbers).astype(str).astype(object)
    names[agents.av] = AV_TRACK_ID
    order = np.argsort(names.astype(str), kind="stable")
    order = order[keep[order]]
    agent_idx, t_idx = np.nonzero(valid[order])
    rows = order[agent_idx]
    # rounded, so that the bytes do not depend on the CPU's SIMD kernels (TRACK_DECIMALS);
    # wrapped after rounding (exact operations), so a heading stays in (−π, π]
    pos = np.round(frame.points(agents.position[rows, t_idx]), TRACK_DECIMALS)
    vel = np.round(frame.vectors(agents.velocity[rows, t_idx]), TRACK_DECIMALS)
    heading = wrap_angle(np.round(agents.heading[rows, t_idx] + frame.theta, HEADING_DECIMALS))
    start = float(rng.integers(*START_NS_RANGE))
    map_id = int(rng.integers(*MAP_ID_RANGE))
    slice_id = str(uuid.uuid5(SYNTHETIC_NAMESPACE, f"slice/{scenario_id}"))
    n = len(rows)

    def constant(name: str, value: str) -> pl.Series:
        return pl.Series(name, [value], dtype=pl.String).new_from_index(0, n)

    counts = valid[order].sum(axis=1)

    def per_track(name: str, values: npt.NDArray[Any]) -> pl.Series:
        return pl.Series(name, _repeated_strings(values[order].tolist(), counts))

    return pl.DataFrame(
        [
            pl.Series("observed", t_idx < HISTORY_STEPS),
            per_track("track_id", names),
            per_track("object_type", agents.object_type),
            pl.Series("object_category", category[rows]),
            pl.Series("timestep", t_idx.astype(np.int64)),
            pl.Series("position_x", pos[:, 0]),
            pl.Series("position_y", pos[:, 1]),
            pl.Series("heading", heading),
            pl.Series("velocity_x", vel[:, 0]),
            pl.Series("velocity_y", vel[:, 1]),
            constant("scenario_id", scenario_id),
            pl.Series("start_timestamp", np.full(n, start)),
            pl.Series("end_timestamp", np.full(n, start + (steps - 1) * STEP_NS)),
            pl.Series("num_timestamps", np.full(n, steps, dtype=np.int64)),
            constant("focal_track_id", str(names[focal])),
            constant("city", city),
            pl.Series("map_id", np.full(n, map_id, dtype=np.uint64)),
            constant("slice_id", slice_id),
        ]
    )


def _repeated_strings(values: list[str], counts: IntArray) -> pa.Array:
    """A string array holding ``values[k]`` ``counts[k]`` times in a row, for each k."""
    encoded = [v.encode() for v in values]
    lengths = np.repeat([len(e) for e in encoded], counts)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    data = b"".join([e * int(c) for e, c in zip(encoded, counts, strict=True)])
    return pa.StringArray.from_buffers(len(lengths), pa.py_buffer(offsets), pa.py_buffer(data))
