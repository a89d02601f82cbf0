"""Paired A/B of the synthetic generator: two checkouts write the same scenarios, interleaved.

Each round runs one child process per checkout (``PYTHONPATH`` = that checkout, so each
imports its own ``decamp``), alternating the order; each child writes ``--count`` scenarios of
``--split`` with ``--seed`` in one process and reports its wall seconds and the sha256 of the
files it wrote (sorted relative paths and contents). Prints per checkout the median ms per
scenario over the rounds and whether both wrote the same bytes, as one JSON line. Run by hand,
never by a test:

    python benchmarks/synthetic_ab.py --a /path/to/old/checkout --b . --count 300 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import ab  # benchmarks/ab.py, beside this script

#: What a child runs: the checkout's own writer, timed, and a digest of what it wrote.
CHILD = r"""
import hashlib, json, sys, tempfile, time
from pathlib import Path
from decamp.data.synthetic.writer import write_synthetic_split
split, count, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
with tempfile.TemporaryDirectory() as tmp:
    out = Path(tmp) / split
    t = time.perf_counter()
    write_synthetic_split(out, split, count, seed)
    wall = time.perf_counter() - t
    digest = hashlib.sha256()
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        digest.update(path.relative_to(out).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
print(json.dumps({"wall_s": wall, "sha256": digest.hexdigest()}))
"""

MS_PER_S = 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--a", type=Path, required=True, help="baseline checkout")
    parser.add_argument("--b", type=Path, required=True, help="candidate checkout")
    parser.add_argument("--split", default="train")
    parser.add_argument("--count", type=int, default=300)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    checkouts = {"a": args.a.resolve(), "b": args.b.resolve()}
    argv = [args.split, str(args.count), str(args.seed)]
    walls: dict[str, list[float]] = {"a": [], "b": []}
    digests: dict[str, set[str]] = {"a": set(), "b": set()}
    for r in range(args.rounds):
        for name in ("a", "b") if r % 2 == 0 else ("b", "a"):
            result = ab.run_child(checkouts[name], CHILD, argv)
            walls[name].append(result["wall_s"])
            digests[name].add(result["sha256"])
    ms = {n: statistics.median(w) * MS_PER_S / args.count for n, w in walls.items()}
    report = {
        "ms_per_scene": {n: round(v, 2) for n, v in ms.items()},
        "speedup": round(ms["a"] / ms["b"], 3),
        "same_bytes": len(digests["a"] | digests["b"]) == 1,
        "count": args.count,
        "rounds": args.rounds,
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
