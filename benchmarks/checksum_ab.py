"""The cost of the chunk checksums on the reader and the training loader, side by side in one
process. Run by hand, never by a test:

    python benchmarks/checksum_ab.py --store data/s0/scenes/train --masks data/s0/masks

The baseline is a copy of the store and the masks with every array re-encoded without the
CRC32C codec (Blosc only: format version 1's chain) and ``checksums.json`` rewritten, so both
sides are read by the same code (:class:`decamp.data.store.RowReader` decodes either chain
directly) and differ only by the checksums. Each repeat times, for both sides in alternating
order, (1) the reader: every scene of the store read chunk by chunk through a fresh
:class:`SceneStore` (``read_scenes``) and every mask row through a fresh :class:`MaskStore`,
and (2) the loader: one shuffled, bucketed epoch of batch ``--batch`` through
``make_loader`` (no worker processes). Prints one JSON object: medians, all runs, and the
one-time :meth:`SceneStore.verify` (every byte's CRC32C, which the reading commands run first)
per scene.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import zarr

from decamp.data.checksums import write_checksums
from decamp.data.dataset import RankShare, SceneDataset, make_loader
from decamp.data.masking import MASK_COMPRESSORS, MASKS_ZARR, MaskArray, MaskStore
from decamp.data.store import COMPRESSOR, STORE_ZARR, SceneStore

SIDES = ("baseline", "checksums")


def _without_checksums(src: Path, dst: Path, zarr_dir: str, compressors: Any) -> None:
    """Copy a store with every array of its zarr group re-encoded with ``compressors`` (the
    same chunks, shards, filters and fill value), and its checksums.json rewritten."""
    shutil.copytree(src, dst)
    group = zarr.open_group(src / zarr_dir, mode="r")
    out = zarr.open_group(dst / zarr_dir, mode="r+")
    for name, node in group.arrays():
        _rewrite(out, name, node, compressors)
    for name, sub in group.groups():
        for child, node in sub.arrays():
            _rewrite(out, f"{name}/{child}", node, compressors)
    write_checksums(dst)


def _rewrite(out: zarr.Group, name: str, node: zarr.Array, compressors: Any) -> None:
    data = node[...]
    del out[name]
    new = out.create_array(
        name,
        shape=node.shape,
        dtype=node.dtype,
        chunks=node.chunks,
        shards=node.shards,
        filters=node.filters,
        compressors=compressors,
        fill_value=node.fill_value,
    )
    new[...] = data
    new.attrs.update(dict(node.attrs))


def _read_all(store_dir: Path, masks_dir: Path) -> tuple[float, int]:
    """Seconds to read every scene and every mask row, chunk by chunk; the scene count."""
    t0 = time.perf_counter()
    store = SceneStore(store_dir)
    step = store.chunk_scenes
    for lo in range(0, store.num_scenes, step):
        store.read_scenes(lo, min(lo + step, store.num_scenes))
    masks = MaskStore(masks_dir)
    rows = {MaskArray.HISTORY: store.num_agents, MaskArray.LANE: store.num_lanes}
    rows[MaskArray.FUTURE] = store.num_agents
    for array, n in rows.items():
        for lo in range(0, n, 65536):
            masks.read(array, lo, min(lo + 65536, n))
    return time.perf_counter() - t0, store.num_scenes


def _epoch(store_dir: Path, masks_dir: Path, batch: int) -> float:
    """Scenes per second of one shuffled, bucketed epoch (after building the loader)."""
    ds = SceneDataset(store_dir, masks_dir)
    loader = make_loader(
        ds,
        None,
        batch,
        share=RankShare.SLICE,
        shuffle=True,
        seed=0,
        num_workers=0,
        drop_last=True,
        bucket=True,
    )
    t0 = time.perf_counter()
    n = sum(b.batch_size for b in loader.epoch(0))
    return n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True)
    parser.add_argument("--masks", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="checksum-ab-") as tmp:
        base = Path(tmp)
        dirs = {
            "checksums": (args.store.resolve(), args.masks.resolve()),
            "baseline": (base / "scenes", base / "masks"),
        }
        _without_checksums(args.store, dirs["baseline"][0], STORE_ZARR, [COMPRESSOR])
        _without_checksums(args.masks, dirs["baseline"][1], MASKS_ZARR, MASK_COMPRESSORS[:1])
        read: dict[str, list[float]] = {s: [] for s in SIDES}
        loader: dict[str, list[float]] = {s: [] for s in SIDES}
        scenes = 0
        for r in range(args.repeats + 1):  # the first round warms the page cache, untimed
            for side in SIDES if r % 2 else SIDES[::-1]:
                seconds, scenes = _read_all(*dirs[side])
                rate = _epoch(*dirs[side], args.batch)
                if r:
                    read[side].append(seconds / scenes * 1e3)
                    loader[side].append(rate)
        verify = []
        for _ in range(3):
            t0 = time.perf_counter()
            SceneStore(args.store).verify()
            verify.append((time.perf_counter() - t0) / scenes * 1e3)
    med = {
        k: {s: statistics.median(v[s]) for s in SIDES}
        for k, v in {"read_ms_per_scene": read, "loader_scenes_per_s": loader}.items()
    }
    result = {
        "scenes": scenes,
        **med,
        "read_overhead": med["read_ms_per_scene"]["checksums"]
        / med["read_ms_per_scene"]["baseline"]
        - 1,
        "loader_overhead": med["loader_scenes_per_s"]["baseline"]
        / med["loader_scenes_per_s"]["checksums"]
        - 1,
        "verify_ms_per_scene": statistics.median(verify),
        "runs": {"read_ms_per_scene": read, "loader_scenes_per_s": loader},
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
