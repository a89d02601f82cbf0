"""tools/provenance.py: a benchmark record names its command, commit and CPU."""

from __future__ import annotations

import json
from pathlib import Path

from tools.provenance import write_record

REPO = Path(__file__).resolve().parents[1]


def test_a_record_holds_its_command_source_and_body(tmp_path: Path) -> None:
    path = tmp_path / "bench" / "x.json"
    write_record(path, "python benchmarks/x.py", REPO, rows=[{"a": 1}])
    record = json.loads(path.read_text())
    assert record["command"] == "python benchmarks/x.py" and record["rows"] == [{"a": 1}]
    assert record["source"]["commit"] not in ("", "unknown")
    assert record["source"]["cpu"].endswith(("(AVX-512)", "(AVX2)"))


def test_a_given_commit_replaces_the_checkout_s(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    write_record(path, "cmd", REPO, commit="adb1424", rows=[])
    assert json.loads(path.read_text())["source"]["commit"] == "adb1424"
