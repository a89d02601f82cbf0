"""Whole-file checksums of a store directory, and the error every corrupt store raises.

Every store the pipeline writes (the scene store, the mask cache) ends with a
``checksums.json``: the size and CRC32C of every other file below the directory, sorted by
relative path. Beside the chunk checksums inside the zarr arrays (zarr's ``crc32c`` codec,
checked on every read) and the page checksums inside the Parquet sidecars, it covers the bytes
nothing else does: the zarr metadata (``zarr.json``), ``summary.json``, the Parquet footers,
the gaps between chunks, and missing or extra files. :func:`verify_dir` reads every byte once
(~18 GB/s of CRC32C, so it runs at the disk's speed).

``checksums.json`` checks itself: its text must be exactly the canonical JSON of its content
(sorted keys, no spaces), and the content holds the CRC32C of the canonical ``files`` mapping,
so *any* byte changed in it (a digit, a quote, even a space) is an error.

A check that fails raises :class:`StoreCorruptError`, a one-line message naming the store,
the file (and, where the caller can tell, the array and chunk) and what to re-run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import google_crc32c

CHECKSUMS_FILE = "checksums.json"
CHECKSUMS_FORMAT = 1
#: Bytes read at a time when a file is checksummed.
READ_BLOCK_BYTES = 1 << 22
_FORMAT_KEY, _FILES_KEY, _SELF_KEY = "format", "files", "files_crc32c"


class StoreCorruptError(ValueError):
    """Stored bytes that do not match their checksum, or a store that is not whole.

    The message is one line: the store, the array or file, the chunk where known, what was
    expected, and what to re-run.
    """


class StoreFormatError(ValueError):
    """A store of another format version than this code reads (re-run the stage that wrote
    it)."""


@dataclass(frozen=True)
class Owner:
    """Who a store directory is, for error messages.

    Attributes:
        name: e.g. ``"scene store data/s0/scenes/train"``.
        remedy: e.g. ``"re-run `decamp transform`"``.
    """

    name: str
    remedy: str

    def error(self, what: str) -> StoreCorruptError:
        """``<name>: <what>; the store is corrupt, <remedy>`` as the exception."""
        return StoreCorruptError(f"{self.name}: {what}; the store is corrupt, {self.remedy}")


@dataclass(frozen=True)
class FileSum:
    """Size and CRC32C of one file."""

    size: int
    crc32c: int


def crc32c_file(path: Path) -> FileSum:
    """Size and CRC32C of a file, read in blocks of :data:`READ_BLOCK_BYTES`."""
    crc, size = 0, 0
    with open(path, "rb", buffering=0) as f:
        while block := f.read(READ_BLOCK_BYTES):
            crc = google_crc32c.extend(crc, block)
            size += len(block)
    return FileSum(size, crc)


def canonical_json(obj: object) -> bytes:
    """``obj`` as JSON with sorted keys and no spaces: one text per content, so a reader can
    tell any changed byte (:func:`read_canonical_json`)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def read_canonical_json(raw: bytes) -> object:
    """Parse what :func:`canonical_json` wrote.

    Raises:
        ValueError: not JSON, or not in its canonical form (a byte was changed).
    """
    obj = json.loads(raw)
    if canonical_json(obj) != raw:
        raise ValueError("not in canonical form")
    return obj


def _files_below(root: Path) -> list[str]:
    """Every regular file below ``root`` but :data:`CHECKSUMS_FILE`, as sorted POSIX paths
    relative to it."""
    found: list[str] = []
    for dirpath, _dirs, files in os.walk(root):
        rel_dir = Path(dirpath).relative_to(root)
        found.extend((rel_dir / name).as_posix() for name in files)
    return sorted(f for f in found if f != CHECKSUMS_FILE)


def write_checksums(root: Path) -> dict[str, FileSum]:
    """Checksum every file below ``root`` into ``root/checksums.json`` (replacing it).

    Returns:
        relative path -> its :class:`FileSum`.
    """
    sums = {rel: crc32c_file(root / rel) for rel in _files_below(root)}
    files = {rel: [s.size, s.crc32c] for rel, s in sums.items()}
    doc = {
        _FORMAT_KEY: CHECKSUMS_FORMAT,
        _FILES_KEY: files,
        _SELF_KEY: google_crc32c.value(canonical_json(files)),
    }
    (root / CHECKSUMS_FILE).write_bytes(canonical_json(doc))
    return sums


def read_checksums(root: Path, owner: Owner) -> dict[str, FileSum]:
    """The checked content of ``root/checksums.json``.

    Raises:
        StoreCorruptError: the file is missing, is not its canonical JSON, or its content
            does not match its own CRC32C.
    """
    path = root / CHECKSUMS_FILE
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise owner.error(f"no {CHECKSUMS_FILE} (the store is incomplete)") from None
    try:
        doc = json.loads(raw)
        files = doc[_FILES_KEY]
        stored = int(doc[_SELF_KEY])
        ok = (
            isinstance(files, dict)
            and doc[_FORMAT_KEY] == CHECKSUMS_FORMAT
            and canonical_json(doc) == raw
            and google_crc32c.value(canonical_json(files)) == stored
        )
        sums = {str(rel): FileSum(int(v[0]), int(v[1])) for rel, v in files.items()} if ok else {}
    except (ValueError, KeyError, TypeError, IndexError):
        ok = False
    if not ok:
        raise owner.error(f"{CHECKSUMS_FILE} does not match its own checksum")
    return sums


def _mismatch(rel: str, expected: FileSum, got: FileSum) -> str:
    if got.size != expected.size:
        return f"{rel} has {got.size} bytes, expected {expected.size}"
    return f"{rel}: CRC32C {got.crc32c:#010x} does not match the recorded {expected.crc32c:#010x}"


def read_checked(root: Path, rel: str, sums: Mapping[str, FileSum], owner: Owner) -> bytes:
    """The bytes of ``root/rel``, checked against its recorded size and CRC32C.

    Raises:
        StoreCorruptError: the file is not recorded, missing, or its bytes differ.
    """
    expected = sums.get(rel)
    if expected is None:
        raise owner.error(f"{rel} is not in {CHECKSUMS_FILE}")
    try:
        data = (root / rel).read_bytes()
    except FileNotFoundError:
        raise owner.error(f"{rel} is missing") from None
    got = FileSum(len(data), google_crc32c.value(data))
    if got != expected:
        raise owner.error(_mismatch(rel, expected, got))
    return data


def verify_dir(
    root: Path,
    owner: Owner,
    locate: Callable[[str], None] | None = None,
) -> dict[str, FileSum]:
    """Check every byte of a store directory against its ``checksums.json``.

    Args:
        root: the store directory.
        owner: names the store in errors.
        locate: called with the relative path of a file whose bytes differ, before the
            whole-file error is raised: it may raise a more precise error (the array and
            chunk of a zarr shard).

    Returns:
        The checked sums.

    Raises:
        StoreCorruptError: a file missing, extra, or with other bytes than recorded.
    """
    sums = read_checksums(root, owner)
    present = _files_below(root)
    extra = sorted(set(present) - set(sums))
    if extra:
        raise owner.error(f"{extra[0]} is not in {CHECKSUMS_FILE} ({len(extra)} such files)")
    for rel, expected in sums.items():
        try:
            got = crc32c_file(root / rel)
        except FileNotFoundError:
            raise owner.error(f"{rel} is missing") from None
        if got != expected:
            if locate is not None:
                locate(rel)
            raise owner.error(_mismatch(rel, expected, got))
    return sums
