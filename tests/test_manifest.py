"""The raw split's manifest (decamp.data.manifest): a function of the tree's names and bytes,
changed by every changed, added or removed file, unchanged by a touch or a copy elsewhere;
the state re-hashes only what changed; a tree that is not what its download left fails."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest

from decamp.constants import scenario_filenames
from decamp.data.manifest import (
    MANIFEST_HEADER,
    DownloadRecord,
    EntryKind,
    ManifestError,
    build_manifest,
    escape,
    ids_digest,
    manifest_path,
    record_path,
    state_path,
    unescape,
)

IDS = [f"{i:08x}-0000-4000-8000-{i:012x}" for i in (3, 1, 2)]


def _write_split(raw: Path, ids: list[str] = IDS) -> None:
    """A raw split: each scenario's two files with distinct bytes, and its download record."""
    for k, sid in enumerate(ids):
        (raw / sid).mkdir(parents=True)
        for j, name in enumerate(scenario_filenames(sid)):
            (raw / sid / name).write_bytes(bytes([k, j]) * (100 + 10 * k + j))
    _record(raw)


def _record(raw: Path) -> None:
    ids = sorted(p.name for p in raw.iterdir() if p.is_dir())
    DownloadRecord("train", "synthetic", "any", False, len(ids), ids_digest(ids)).write(raw)


def _lines(raw: Path) -> list[str]:
    return manifest_path(raw).read_text().splitlines()


def test_the_manifest_lists_every_file_with_its_size_and_md5(tmp_path: Path) -> None:
    raw = tmp_path / "train"
    _write_split(raw)
    summary = build_manifest(raw)
    lines = _lines(raw)
    assert lines[0] + "\n" == MANIFEST_HEADER
    want = []
    for sid in sorted(IDS):
        for name in sorted(scenario_filenames(sid)):
            data = (raw / sid / name).read_bytes()
            want.append(f"{sid}\t{name}\t{len(data)}\t{hashlib.md5(data).hexdigest()}")
    assert lines[1:] == want
    assert (summary.scenarios, summary.files, summary.hashed, summary.reused) == (3, 6, 6, 0)


def test_a_touch_or_a_copy_elsewhere_keeps_the_manifest_and_reuses_the_state(
    tmp_path: Path,
) -> None:
    raw = tmp_path / "train"
    _write_split(raw)
    build_manifest(raw)
    first = manifest_path(raw).read_bytes()
    again = build_manifest(raw)
    assert (again.hashed, again.reused) == (0, 6)
    touched = raw / IDS[0] / scenario_filenames(IDS[0])[0]
    os.utime(touched, ns=(1, 1))
    after_touch = build_manifest(raw)
    assert (after_touch.hashed, after_touch.reused) == (1, 5)  # its stat changed
    copy = tmp_path / "elsewhere" / "train"
    shutil.copytree(raw, copy)
    shutil.copy(record_path(raw), record_path(copy))
    build_manifest(copy)  # no state there: every file hashed, the same manifest
    assert manifest_path(raw).read_bytes() == first == manifest_path(copy).read_bytes()


def _change_a_byte(raw: Path) -> None:
    f = raw / IDS[1] / scenario_filenames(IDS[1])[1]
    data = bytearray(f.read_bytes())
    data[7] ^= 1
    f.write_bytes(bytes(data))


def _add_a_scenario(raw: Path) -> None:
    sid = f"{9:08x}-0000-4000-8000-{9:012x}"
    (raw / sid).mkdir()
    for name in scenario_filenames(sid):
        (raw / sid / name).write_bytes(b"new")
    _record(raw)


def _remove_a_scenario(raw: Path) -> None:
    shutil.rmtree(raw / IDS[2])
    _record(raw)


def _remove_a_file(raw: Path) -> None:
    (raw / IDS[0] / scenario_filenames(IDS[0])[1]).unlink()


@pytest.mark.parametrize(
    "change", [_change_a_byte, _add_a_scenario, _remove_a_scenario, _remove_a_file], ids=str
)
def test_every_changed_added_or_removed_file_changes_the_manifest(
    tmp_path: Path, change: object
) -> None:
    raw = tmp_path / "train"
    _write_split(raw)
    build_manifest(raw)
    before = manifest_path(raw).read_bytes()
    assert callable(change)
    change(raw)
    build_manifest(raw)
    assert manifest_path(raw).read_bytes() != before


def test_only_what_the_transform_reads_counts(tmp_path: Path) -> None:
    """A scenario's two files count by their bytes; another file in its directory (never read)
    does not; a top-level entry that is no scenario counts by name and kind alone."""
    raw = tmp_path / "train"
    _write_split(raw)
    build_manifest(raw)
    before = _lines(raw)
    (raw / IDS[0] / "notes.txt").write_text("never read")
    build_manifest(raw)
    assert _lines(raw) == before
    (raw / "README").write_text("not a scenario")
    build_manifest(raw)
    assert _lines(raw)[1:] == sorted([*before[1:], f"README\t\t{EntryKind.FILE.value}\t-"])


def test_links_are_followed_to_their_target_s_bytes_and_a_dangling_one_is_named(
    tmp_path: Path,
) -> None:
    """The local source's raw split: real directories of file links into the user's copy."""
    copy, raw = tmp_path / "copy", tmp_path / "train"
    _write_split(copy)
    for sid in IDS:
        (raw / sid).mkdir(parents=True)
        for name in scenario_filenames(sid):
            (raw / sid / name).symlink_to(copy / sid / name)
    _record(raw)
    build_manifest(raw)
    build_manifest(copy)
    assert _lines(raw) == _lines(copy)
    target = copy / IDS[0] / scenario_filenames(IDS[0])[0]
    target.write_bytes(b"the user's copy changed")  # through the link
    build_manifest(raw)
    line = next(ln for ln in _lines(raw) if ln.startswith(f"{IDS[0]}\t{target.name}"))
    assert line.split("\t")[3] == hashlib.md5(b"the user's copy changed").hexdigest()
    target.unlink()
    build_manifest(raw)
    line = next(ln for ln in _lines(raw) if ln.startswith(f"{IDS[0]}\t{target.name}"))
    assert line.split("\t")[2:] == [EntryKind.MISSING.value, "-"]


def test_a_tree_other_than_its_download_left_is_refused(tmp_path: Path) -> None:
    raw = tmp_path / "train"
    _write_split(raw)
    shutil.rmtree(raw / IDS[0])  # by hand: the record still names it
    with pytest.raises(ManifestError, match=r"holds 2 scenarios, not the 3 its download"):
        build_manifest(raw)
    record_path(raw).unlink()
    with pytest.raises(ManifestError, match="no download record"):
        build_manifest(raw)
    with pytest.raises(ManifestError, match="not found"):
        build_manifest(tmp_path / "nothing")


def test_a_placeholder_s_missing_directory_is_made_empty(tmp_path: Path) -> None:
    """A placeholder download restored from DVC's run cache brings its record, not its empty
    directory (no DVC output): the manifest is that of the empty directory, which it makes."""
    raw = tmp_path / "train"
    DownloadRecord("train", "synthetic", "shared", True, 0, ids_digest([])).write(raw)
    summary = build_manifest(raw)
    assert (raw.is_dir(), summary.scenarios, _lines(raw)) == (True, 0, [MANIFEST_HEADER.strip()])
    other = tmp_path / "val"
    DownloadRecord("val", "synthetic", "any", False, 0, ids_digest([])).write(other)
    with pytest.raises(ManifestError, match=r"not found, though its download record .* run cache"):
        build_manifest(other)  # a real download's directory is never made up
    assert not other.exists()


def test_a_damaged_state_only_costs_hashing_again(tmp_path: Path) -> None:
    raw = tmp_path / "train"
    _write_split(raw)
    build_manifest(raw)
    first = manifest_path(raw).read_bytes()
    state_path(raw).write_text("garbage\n")
    again = build_manifest(raw)
    assert (again.hashed, manifest_path(raw).read_bytes()) == (6, first)


@pytest.mark.parametrize("name", ["plain", "tab\there", "new\nline", "back\\slash", "é", "\udcff"])
def test_any_name_is_one_field_and_back(name: str) -> None:
    field = escape(name)
    assert "\t" not in field and "\n" not in field and field.isascii()
    assert unescape(field) == name
