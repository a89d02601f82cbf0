"""Paired A/B of the synthetic generator: two checkouts write the same scenarios, interleaved.

Each round runs one child process per checkout (``PYTHONPATH`` = that checkout, so each
imports its own ``decamp``), alternating the order; each child writes ``--count`` scenarios of
``--split`` with ``--seed`` in one process into a fresh directory and reports its wall
seconds; the harness digests what it wrote (:func:`decamp.bench.transform.tree_digest`). Prints
per checkout the median ms per scenario over the rounds and whether both wrote the same
bytes, as one JSON line. Run by hand,
never by a test:

    python benchmarks/synthetic_ab.py --a /path/to/old/checkout --b . --count 300 --rounds 3
"""

from __future__ import annotations

import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import ab  # benchmarks/ab.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from decamp.bench.transform import tree_digest

#: What a child runs: the checkout's own writer into ``out``, timed.
CHILD = r"""
import json, sys, time
from pathlib import Path
from decamp.data.synthetic.writer import write_synthetic_split
out, split, count, seed = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
t = time.perf_counter()
write_synthetic_split(out, split, count, seed)
print(json.dumps({"wall_s": time.perf_counter() - t}))
"""

MS_PER_S = 1e3


def main() -> None:
    parser = ab.checkouts_parser(__doc__.split("\n\n")[0])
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
            out = Path(tempfile.mkdtemp(prefix="decamp-synthetic-ab-")) / args.split
            try:
                result = ab.run_child(checkouts[name], CHILD, [str(out), *argv])
                walls[name].append(result["wall_s"])
                digests[name].add(tree_digest(out))
            finally:
                shutil.rmtree(out.parent)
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
