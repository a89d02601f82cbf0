"""Rewrite every stage's code deps in dvc.yaml to the files its command runs.

    python tools/dvc_deps.py          # rewrite dvc.yaml in place, print what changed
    python tools/dvc_deps.py --check  # exit 1 if dvc.yaml is not up to date

The file set is the one tests/test_dvc_deps.py derives from the import graph (the command's
module-level and function-level imports, their closure, the launcher for training stages);
that test fails when dvc.yaml misses one or lists one more. Only the lines naming a file under
``decamp/`` or ``stages/`` are rewritten, in place and sorted; comments, params and data deps
stay as they are.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.test_dvc_deps import CODE_ROOTS, stage_code, stages  # noqa: E402

STAGE = re.compile(r"^  ([A-Za-z0-9_-]+):\s*$")
CODE_DEP = re.compile(r"^(\s+)- (\S+)\s*$")


def _is_code_dep(line: str) -> bool:
    return bool((dep := CODE_DEP.match(line)) and dep[2].startswith(CODE_ROOTS))


def rewrite(text: str) -> str:
    """``dvc.yaml``'s text with each stage's code-dep lines replaced by its sorted file set."""
    wanted = {n: sorted(p.as_posix() for p in stage_code(s["cmd"])) for n, s in stages().items()}
    out: list[str] = []
    stage: str | None = None
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if match := STAGE.match(line):
            stage = match[1]
        dep = CODE_DEP.match(line)
        if stage in wanted and dep and dep[2].startswith(CODE_ROOTS):
            indent = dep[1]
            while i < len(lines) and _is_code_dep(lines[i]):
                i += 1
            out += [f"{indent}- {path}" for path in wanted[stage]]
            continue
        out.append(line)
        i += 1
    return "\n".join(out) + "\n"


def main(argv: list[str]) -> int:
    path = REPO / "dvc.yaml"
    old = path.read_text()
    new = rewrite(old)
    if "--check" in argv:
        return int(new != old)
    if new != old:
        path.write_text(new)
        print("dvc.yaml: code deps rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
