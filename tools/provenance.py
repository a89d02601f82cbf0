"""Where a measured figure comes from: the checkout's commit and the CPU (one helper for every
tool and benchmark that writes a committed JSON)."""

from __future__ import annotations

import json
import platform
import subprocess
from pathlib import Path
from typing import Any

from decamp import atomic

CPUINFO = Path("/proc/cpuinfo")
#: The code a figure depends on (the rest of a checkout is data, docs and DVC outputs).
CODE = ("decamp", "stages", "tools", "benchmarks", "tests", "params.yaml", "requirements")


def source(repo: Path | None = None) -> dict[str, str]:
    """``{"commit": short hash of HEAD (with "+dirty" when a tracked file of the code,
    :data:`CODE`, differs from it; DVC outputs do not count), "cpu": model name (AVX-512 |
    AVX2)}``."""

    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=False)
        return done.stdout.strip()

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    if git("status", "--porcelain", "--untracked-files=no", "--", *CODE):
        commit += "+dirty"
    text = CPUINFO.read_text() if CPUINFO.exists() else ""
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in text.splitlines()
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    return {"commit": commit, "cpu": f"{cpu} ({'AVX-512' if ' avx512f' in text else 'AVX2'})"}


def write_record(
    path: Path, command: str, repo: Path | None = None, commit: str | None = None, **body: Any
) -> None:
    """Write a committed benchmark record atomically: ``{"command", "source", **body}``, its
    source from :func:`source` (``commit`` overrides the commit, for code run from an export)."""
    src = source(repo)
    if commit:
        src["commit"] = commit
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(
        path, json.dumps({"command": command, "source": src, **body}, indent=1) + "\n"
    )
