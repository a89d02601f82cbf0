"""The dependency lock's two helpers (stdlib only, so any Python runs them).

    python tools/lock.py torch-block requirements/runtime.txt   # torch's block, installed first
    python tools/lock.py check requirements/test.txt            # this venv's pip freeze == lock

The lock itself is written by pip-compile (`make lock`); nothing here edits it.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

#: A pinned requirement at the start of a lock line: ``name==version``.
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)")
#: The package installed before every other one.
FIRST = "torch"


def canonical(name: str) -> str:
    """PEP 503's normalised project name: ``PyYAML`` and ``pyyaml``, ``a_b`` and ``a-b`` agree."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(lines: list[str]) -> dict[str, str]:
    """``{canonical name: version}`` of every ``name==version`` line (continuations skipped)."""
    found: dict[str, str] = {}
    for line in lines:
        match = PIN.match(line)
        if match:
            found[canonical(match[1])] = match[2]
    return found


def block(lock_lines: list[str], package: str) -> list[str]:
    """The lines of ``package``'s entry in a hashed lock: its pin and its ``--hash`` lines."""
    out: list[str] = []
    for line in lock_lines:
        match = PIN.match(line)
        if match:
            if out:
                break
            if canonical(match[1]) == canonical(package):
                out.append(line.rstrip())
        elif out and line.lstrip().startswith("--hash"):
            out.append(line.rstrip())
        elif out:
            break
    if not out:
        raise SystemExit(f"{package}: no `{package}==` line in the lock")
    return out


def differences(locked: dict[str, str], installed: dict[str, str]) -> list[str]:
    """One line per package whose installed version is not the locked one, or that only one
    side has; empty when the venv is exactly the lock."""
    lines = []
    for name in sorted(locked.keys() | installed.keys()):
        want, have = locked.get(name), installed.get(name)
        if want != have:
            lines.append(f"{name}: locked {want or '(absent)'}, installed {have or '(absent)'}")
    return lines


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in {"torch-block", "check"}:
        print(__doc__, file=sys.stderr)
        return 2
    command, lock = argv[0], Path(argv[1])
    lines = lock.read_text().splitlines()
    if command == "torch-block":
        print(f"# {FIRST}'s entry of {lock.as_posix()}, installed first (`make lock` writes it).")
        print("\n".join(block(lines, FIRST)))
        return 0
    freeze = subprocess.run(
        [sys.executable, "-m", "pip", "freeze", "--all", "--exclude-editable"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.splitlines()
    wrong = differences(pins(lines), pins(freeze))
    if wrong:
        print(f"this venv is not {lock.as_posix()} ({len(wrong)} differ):", file=sys.stderr)
        print("\n".join(f"  {w}" for w in wrong), file=sys.stderr)
        return 1
    print(f"this venv is exactly {lock.as_posix()}: {len(pins(lines))} packages")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
