"""Every generated block of README.md and docs/*.md says what its generator writes from the
committed inputs (metrics/eval_detail.json, metrics/experiments.json, metrics/console/).

When one fails: run `make results` (after `dvc repro` or an experiment target) and commit
the files it rewrote.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.results.blocks import BLOCKS, Inputs, default_files, render_text
from tools.results.tables import block_names

ROOT = Path(__file__).resolve().parents[1]
FILES = default_files(ROOT)


def test_the_docs_are_there() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in FILES}
    assert {"README.md", "docs/pipeline.md", "docs/findings.md", "docs/scale.md",
            "docs/reproducibility.md"} <= names  # fmt: skip


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_generated_blocks_are_current(path: Path) -> None:
    text = path.read_text()
    rendered = render_text(text, Inputs(ROOT), str(path.relative_to(ROOT)))
    stale = [n for n in block_names(text) if _block(text, n) != _block(rendered, n)]
    assert rendered == text, f"{path.name}: blocks {stale} differ; run `make results`"


def _block(text: str, name: str) -> str:
    begin, end = f"<!-- {name}:BEGIN -->", f"<!-- {name}:END -->"
    return text[text.index(begin) : text.index(end)]


def test_every_generator_has_a_block() -> None:
    """No generator writes into nothing, and no block appears in two files."""
    seen: dict[str, str] = {}
    for path in FILES:
        for name in block_names(path.read_text()):
            assert name not in seen, f"block {name} in {seen[name]} and {path.name}"
            seen[name] = path.name
    assert sorted(seen) == sorted(BLOCKS)
