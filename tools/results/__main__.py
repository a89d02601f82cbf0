"""``make results``: regenerate the tables and console blocks of README.md and docs/ from
committed files (metrics/eval_detail.json, metrics/experiments.json, metrics/console/,
params.yaml), never by hand.

    python -m tools.results                     # rewrite every generated block
    python -m tools.results --check             # write nothing; exit 1 when one is stale
    python -m tools.results --save-experiments metrics/experiments.json
                                                # first snapshot `dvc exp show --json`
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tools.results.blocks import (
    EXPERIMENTS_FILE,
    Inputs,
    committed_detail,
    default_files,
    exp_show,
    save_experiments,
    update_files,
)


def main(argv: list[str] | None = None, root: Path = Path(".")) -> int:
    """The command; returns its exit code (1: a stale block or a bad input, 2: bad usage)."""
    parser = argparse.ArgumentParser(prog="python -m tools.results", description=__doc__)
    parser.add_argument(
        "--file",
        action="append",
        type=Path,
        dest="files",
        help="a Markdown file whose blocks to rewrite (repeatable); default README.md, docs/*.md",
    )
    parser.add_argument(
        "--save-experiments",
        type=Path,
        help="first snapshot `dvc exp show --json --all-commits` (the experiment families the "
        "tables read) into this file, e.g. metrics/experiments.json",
    )
    parser.add_argument(
        "--exp-json", type=Path, help="with --save-experiments: a saved `dvc exp show --json`"
    )
    parser.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 when a block is stale"
    )
    args = parser.parse_args(argv)
    if args.exp_json is not None and args.save_experiments is None:
        print("error: --exp-json needs --save-experiments FILE", file=sys.stderr)
        return 2
    if args.save_experiments is not None:
        try:
            shown = (
                json.loads(args.exp_json.read_text())
                if args.exp_json is not None
                else exp_show(root)
            )
        except (OSError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        snapshot = save_experiments(
            shown, args.save_experiments, lambda rev: committed_detail(rev, root)
        )
        print(f"saved {len(snapshot['experiments'])} experiments to {args.save_experiments}")
    inputs = Inputs(root, args.save_experiments or EXPERIMENTS_FILE)
    targets = args.files or default_files(root)
    try:
        changed = update_files(targets, inputs, check=args.check)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.check:
        if changed:
            print(f"out of date: {', '.join(map(str, changed))} (run `make results`)")
            return 1
        print(f"up to date: {', '.join(map(str, targets))}")
        return 0
    print(f"updated {', '.join(map(str, changed)) or 'nothing (all up to date)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
