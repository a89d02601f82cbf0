"""The dependency lock (requirements/): complete for pyproject.toml, the same versions in the
runtime and the test lock, torch's block installed first equal to the lock's, and the helper
that compares a venv with it (tools/lock.py)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from tests.conftest import REPO
from tools import lock

REQUIREMENTS = REPO / "requirements"
RUNTIME, TEST, TORCH = (REQUIREMENTS / f"{n}.txt" for n in ("runtime", "test", "torch"))


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _requirement_names(specs: list[str]) -> set[str]:
    return {lock.canonical(re.split(r"[\s\[<>=!~;]", s, maxsplit=1)[0]) for s in specs}


@pytest.fixture(scope="module")
def project() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def test_every_dependency_is_locked_with_hashes(project: dict) -> None:
    runtime, test = lock.pins(_lines(RUNTIME)), lock.pins(_lines(TEST))
    assert _requirement_names(project["dependencies"]) <= runtime.keys()
    assert _requirement_names(project["optional-dependencies"]["test"]) <= test.keys()
    # what builds and installs decamp itself (--no-build-isolation) is locked too
    assert {"pip", "setuptools", "wheel"} <= runtime.keys()
    for path in (RUNTIME, TEST):
        text = path.read_text()
        entries = re.findall(r"^\S+==\S+ \\\n(?:    --hash=sha256:[0-9a-f]{64}.*\n)+", text, re.M)
        assert len(entries) == len(lock.pins(text.splitlines())), f"{path.name}: a pin without hash"


def test_the_test_lock_keeps_every_runtime_version() -> None:
    runtime, test = lock.pins(_lines(RUNTIME)), lock.pins(_lines(TEST))
    assert {name: test.get(name) for name in runtime} == runtime


def test_torch_is_pinned_as_pyproject_says_and_its_block_is_the_locks(project: dict) -> None:
    (torch_spec,) = [s for s in project["dependencies"] if s.startswith("torch")]
    pinned = torch_spec.split("==")[1]
    assert lock.pins(_lines(TORCH)) == {"torch": lock.pins(_lines(RUNTIME))["torch"]}
    assert lock.pins(_lines(TORCH))["torch"].split("+")[0] == pinned
    body = [line for line in _lines(TORCH) if not line.startswith("#")]
    assert body == lock.block(_lines(RUNTIME), "torch")


@pytest.mark.parametrize(
    ("name", "canonical"),
    [
        ("PyYAML", "pyyaml"),
        ("ruamel.yaml", "ruamel-yaml"),
        ("typing_extensions", "typing-extensions"),
    ],
)
def test_names_compare_as_pep_503_normalises_them(name: str, canonical: str) -> None:
    assert lock.canonical(name) == canonical


def test_differences_name_every_package_that_is_not_the_lock() -> None:
    locked = lock.pins(["numpy==2.4.6 \\", "    --hash=sha256:00", "PyYAML==6.0.5", "zarr==3.1.6"])
    installed = lock.pins(["numpy==2.4.6", "pyyaml==6.0.5", "zarr==3.1.5", "extra==1.0"])
    assert lock.differences(locked, locked) == []
    assert lock.differences(locked, installed) == [
        "extra: locked (absent), installed 1.0",
        "zarr: locked 3.1.6, installed 3.1.5",
    ]


def test_a_block_missing_from_the_lock_is_an_error() -> None:
    with pytest.raises(SystemExit, match="numpy: no `numpy==` line"):
        lock.block(["torch==2.13.0 \\", "    --hash=sha256:00"], "numpy")
