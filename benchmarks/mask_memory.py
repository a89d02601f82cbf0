"""Peak memory of the mask stage at any size: a scene store replicated to N scenes, then
``decamp mask`` on it under ``/usr/bin/time -v``. Run by hand, never by a test:

    python benchmarks/mask_memory.py --store data/s0/scenes/train --scenes 250000 --work /tmp/mm

The replica repeats the source store's scenes in order (new scenario ids; the arrays as they
are), written by the scene store's own writer, so its chunks and shards are those of a real
store of N scenes. Prints one JSON object: scenes, agent and lane rows, the mask command's
wall and CPU seconds and peak RSS.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from decamp.data.store import SceneRows, SceneStore, SceneStoreWriter


def _rows(store: SceneStore, lo: int, hi: int, copy: int) -> SceneRows:
    """Scenes [lo, hi) of ``store`` as writer input, their ids made unique per ``copy``."""
    arrays = store.read_scenes(lo, hi)
    scenes = store.scenes_table().slice(lo, hi - lo)
    agents = store.agents_table()
    a0, a1 = int(store.agent_offset[lo]), int(store.agent_offset[hi])
    return SceneRows(
        position=arrays["position"],
        heading=arrays["heading"],
        velocity=arrays["velocity"],
        valid=arrays["valid"],
        type=arrays["type"],
        category=arrays["category"],
        lane_points=arrays["lane_points"],
        lane_type=arrays["lane_type"],
        lane_width=arrays["lane_width"],
        lane_intersection=arrays["lane_intersection"],
        num_agents=np.diff(arrays["agent_offset"]),
        num_lanes=np.diff(arrays["lane_offset"]),
        origin=arrays["origin"],
        theta=arrays["theta"],
        focal_row=scenes["focal_row"].to_numpy().astype(np.int64),
        scenario_id=[f"{copy:08x}{sid[8:]}" for sid in scenes["scenario_id"].to_list()],
        city=scenes["city"].to_list(),
        track_id=agents["track_id"].slice(a0, a1 - a0).to_list(),
    )


def replicate(source: Path, out: Path, scenes: int) -> SceneStore:
    """Write a store of ``scenes`` scenes: the source's, repeated in order."""
    store = SceneStore(source)
    step = store.chunk_scenes
    writer = SceneStoreWriter(
        out,
        split=store.split,
        lane_points=store.lane_points,
        params=store.params,
        chunk_scenes=store.chunk_scenes,
        shard_chunks=int(store.attrs["shard_chunks"]),
    )
    with writer:
        written, copy = 0, 0
        while written < scenes:
            for lo in range(0, store.num_scenes, step):
                hi = min(lo + step, store.num_scenes, lo + scenes - written)
                writer.append(_rows(store, lo, hi, copy))
                written += hi - lo
                if written >= scenes:
                    break
            copy += 1
        writer.commit({})
    return SceneStore(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True)
    parser.add_argument("--scenes", type=int, required=True)
    parser.add_argument("--work", type=Path, required=True)
    args = parser.parse_args()
    big = replicate(args.store, args.work / "scenes", args.scenes)
    cmd = [sys.executable, "-m", "decamp", "mask", "--scenes", str(args.work / "scenes")]
    cmd += ["--out", str(args.work / "masks")]
    done = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True, check=True)

    def field(label: str) -> float:
        m = re.search(rf"{re.escape(label)}: ([0-9.:]+)", done.stderr)
        assert m, label
        return float(m.group(1).split(":")[-1])

    print(
        json.dumps(
            {
                "scenes": big.num_scenes,
                "agent_rows": big.num_agents,
                "lane_rows": big.num_lanes,
                "mask_cpu_s": field("User time (seconds)") + field("System time (seconds)"),
                "mask_peak_rss_mb": field("Maximum resident set size (kbytes)") / 1024,
                "mask_output": done.stdout.strip(),
            }
        )
    )


if __name__ == "__main__":
    main()
