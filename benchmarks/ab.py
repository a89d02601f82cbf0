"""What the paired A/B harnesses share: their common arguments and one child run.

A child is ``python -c CODE ARGS...`` with ``PYTHONPATH`` = a checkout, so it imports that
checkout's ``decamp``; its last stdout line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any


def checkouts_parser(description: str) -> argparse.ArgumentParser:
    """The arguments every A/B harness has: the two checkouts."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--a", type=Path, required=True, help="baseline checkout")
    p.add_argument("--b", type=Path, required=True, help="candidate checkout")
    return p


def parser(description: str) -> argparse.ArgumentParser:
    """The arguments of the training-path harnesses: the two checkouts, a store, its masks."""
    p = checkouts_parser(description)
    p.add_argument("--store", required=True)
    p.add_argument("--masks", required=True)
    return p


def run_child(checkout: Path, code: str, args: list[str]) -> Any:
    """Run ``code`` with ``checkout`` first on the import path; its last stdout line, parsed."""
    env = dict(os.environ, PYTHONPATH=str(checkout))
    cmd = [sys.executable, "-c", code, *args]
    done = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])
