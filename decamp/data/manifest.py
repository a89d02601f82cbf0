"""The manifest of a raw split: what DVC tracks instead of its files (``decamp manifest``).

DVC stats every file of a tracked directory on every ``dvc status`` (~0.5 ms a file here: ~4
min for AV2's 500k raw files) and hashes each one (~25 min). So the raw split directory is no
DVC output. Beside it (``data/.../raw/<split>``) lie three small files:

- ``<split>.download.json`` (:func:`record_path`): the download stage's output, written last
  by :func:`decamp.data.download.download_split`: the source, the scope, and the number and
  digest of the scenario ids it left in the directory (:class:`DownloadRecord`);
- ``<split>.manifest.tsv`` (:func:`manifest_path`): the ``manifest`` stage's output, the
  transform's dependency: one line per file of the tree (entry, file name, size, MD5),
  sorted, after a header line. DVC hashes this one file;
- ``.<split>.manifest-state.tsv`` (:func:`state_path`): the manifest stage's cache of
  (size, mtime, inode, device) -> MD5 per file, like DVC's own state db. Not tracked; lost or
  damaged, every file is hashed again.

The manifest stage runs on every ``dvc repro`` (``always_changed``: only it can tell whether
files changed under DVC). It stats every file (a few µs each), hashes only the files whose
stat differs from the state's (all of them the first time; MD5 at ~0.5 GB/s per thread), and
writes the manifest. The manifest is a function of the tree's names and bytes only, so:

- a changed, added or removed scenario (a file of it) changes the manifest: the transform
  re-runs; a ``local`` source's links are followed, so a changed file of the user's copy
  counts;
- a file rewritten with the same bytes (a ``touch``, a re-download, another clone) does not.

The scenario ids in the directory must be those the download recorded: a directory emptied
or pruned by hand is an error (re-run the download), never an empty or smaller manifest that
would re-run the transform on a part of the split.

MD5 because the bucket's ETag of a single-part object is the MD5 of its bytes: the ``av2``
download checks every file it fetches against it and seeds the state (:func:`seed_state`), so
the manifest stage does not read the files again.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from enum import StrEnum
from pathlib import Path

from decamp import atomic
from decamp.constants import is_scenario_id

MANIFEST_FORMAT = 1
MANIFEST_HEADER = f"# decamp raw manifest {MANIFEST_FORMAT}: entry, file, size, md5\n"
STATE_HEADER = f"# decamp manifest state {MANIFEST_FORMAT}: path, size, mtime_ns, ino, dev, md5\n"
MANIFEST_SUFFIX = ".manifest.tsv"
STATE_SUFFIX = ".manifest-state.tsv"
RECORD_SUFFIX = ".download.json"
RECORD_FORMAT = 1
#: Bytes read at a time when a file is hashed.
HASH_BLOCK_BYTES = 1 << 20
#: Threads hashing files (hashlib releases the GIL on large buffers).
HASH_THREADS = 2
SEP = "\t"
#: The size and md5 fields of a row that is not a regular file.
NO_HASH = "-"


class EntryKind(StrEnum):
    """The size field of a manifest row that is not a regular file."""

    DIRECTORY = "dir"
    #: a symlink whose target is gone (a ``local`` source that lost a file)
    MISSING = "missing"
    #: a socket, a device, a FIFO
    OTHER = "other"


class ManifestError(ValueError):
    """A raw split that cannot be fingerprinted: no such directory, no download record, or
    other scenarios than the download left there."""


def manifest_path(raw_dir: Path) -> Path:
    """``<raw_dir>.manifest.tsv``, beside the raw split directory."""
    return raw_dir.with_name(raw_dir.name + MANIFEST_SUFFIX)


def state_path(raw_dir: Path) -> Path:
    """``.<raw_dir name>.manifest-state.tsv``, beside the raw split directory."""
    return raw_dir.with_name(f".{raw_dir.name}{STATE_SUFFIX}")


def record_path(raw_dir: Path) -> Path:
    """``<raw_dir>.download.json``, beside the raw split directory."""
    return raw_dir.with_name(raw_dir.name + RECORD_SUFFIX)


def escape(name: str) -> str:
    """A file name as one TSV field: backslash, tab, newline and every non-ASCII or
    non-printable character escaped (``unicode_escape``), so any name maps to one field and
    back."""
    return name.encode("unicode_escape").decode("ascii")


def unescape(field: str) -> str:
    """Inverse of :func:`escape`."""
    return field.encode("ascii").decode("unicode_escape")


def ids_digest(ids: Iterable[str]) -> str:
    """MD5 of the sorted scenario ids, one per line (the record's ``ids_md5``)."""
    return hashlib.md5("".join(f"{i}\n" for i in sorted(ids)).encode()).hexdigest()


@dataclass(frozen=True)
class DownloadRecord:
    """What a download left in its raw split directory (``<split>.download.json``).

    Attributes:
        split: the split.
        source: ``data.source``.
        scope: the stage's :class:`decamp.choices.DataScope`.
        placeholder: the stage had no work for this source (the directory is empty).
        scenarios: scenario directories left in the directory.
        ids_md5: :func:`ids_digest` of their ids.
    """

    split: str
    source: str
    scope: str
    placeholder: bool
    scenarios: int
    ids_md5: str

    def write(self, raw_dir: Path) -> Path:
        """Write the record beside ``raw_dir`` (atomically)."""
        return atomic.write_json(record_path(raw_dir), {"format": RECORD_FORMAT, **asdict(self)})

    @classmethod
    def read(cls, raw_dir: Path) -> DownloadRecord:
        """The record beside ``raw_dir``.

        Raises:
            ManifestError: missing or unreadable (run the download).
        """
        path = record_path(raw_dir)
        try:
            doc = json.loads(path.read_text())
            doc.pop("format")
            return cls(**doc)
        except FileNotFoundError:
            raise ManifestError(f"no download record {path}: run `decamp download`") from None
        except (ValueError, TypeError, KeyError) as exc:
            raise ManifestError(f"download record {path} is unreadable ({exc})") from None


@dataclass(frozen=True)
class FileStat:
    """What the state keys a file's hash by (its target's, for a symlink)."""

    size: int
    mtime_ns: int
    ino: int
    dev: int

    @classmethod
    def of(cls, st: os.stat_result) -> FileStat:
        return cls(st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev)


@dataclass(frozen=True)
class Row:
    """One manifest row: ``entry`` (a top-level name), ``name`` (a file inside it, "" for a
    top-level file), ``size`` (bytes, or an :class:`EntryKind`), ``md5`` (hex, or ``-``)."""

    entry: str
    name: str
    size: str
    md5: str

    @property
    def rel(self) -> str:
        return f"{self.entry}/{self.name}" if self.name else self.entry

    def line(self) -> str:
        return SEP.join((escape(self.entry), escape(self.name), self.size, self.md5)) + "\n"


@dataclass(frozen=True)
class ManifestSummary:
    """What one :func:`build_manifest` did."""

    raw_dir: Path
    scenarios: int
    files: int
    bytes: int
    hashed: int
    reused: int

    def line(self) -> str:
        return (
            f"manifest {self.raw_dir}: {self.scenarios} scenarios, {self.files} files, "
            f"{self.bytes / 1e6:.1f} MB (hashed {self.hashed}, reused {self.reused})"
        )


def load_state(raw_dir: Path) -> dict[str, tuple[FileStat, str]]:
    """The state beside ``raw_dir``: relative path -> (stat, md5); empty when there is none
    or it cannot be read (a cache: the manifest is then computed from the bytes)."""
    try:
        lines = state_path(raw_dir).read_text().splitlines()
    except (OSError, UnicodeDecodeError):
        return {}
    if not lines or lines[0] + "\n" != STATE_HEADER:
        return {}
    state: dict[str, tuple[FileStat, str]] = {}
    try:
        for line in lines[1:]:
            rel, size, mtime, ino, dev, md5 = line.split(SEP)
            state[unescape(rel)] = (FileStat(int(size), int(mtime), int(ino), int(dev)), md5)
    except (ValueError, UnicodeDecodeError):
        return {}
    return state


def save_state(raw_dir: Path, state: dict[str, tuple[FileStat, str]]) -> None:
    """Write the state beside ``raw_dir`` (atomically, not fsynced: it is a cache)."""
    body = "".join(
        SEP.join((escape(rel), str(s.size), str(s.mtime_ns), str(s.ino), str(s.dev), md5)) + "\n"
        for rel, (s, md5) in sorted(state.items())
    )
    atomic.write_bytes(state_path(raw_dir), (STATE_HEADER + body).encode(), durable=False)


def seed_state(raw_dir: Path, hashed: Sequence[tuple[str, str]]) -> None:
    """Add files already hashed (by the download) to the state: (path relative to
    ``raw_dir``, md5) each, keyed by the file's stat now."""
    state = load_state(raw_dir)
    for rel, md5 in hashed:
        state[rel] = (FileStat.of(os.stat(raw_dir / rel)), md5)
    save_state(raw_dir, state)


def md5_file(path: Path) -> str:
    """MD5 (hex) of a file's bytes."""
    digest = hashlib.md5()
    with open(path, "rb", buffering=0) as f:
        while block := f.read(HASH_BLOCK_BYTES):
            digest.update(block)
    return digest.hexdigest()


def _stat_row(entry: str, name: str, path: Path) -> tuple[Row, FileStat | None]:
    """The row of one path (symlinks followed) and, for a regular file, its stat; the row's
    md5 is filled in later."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return Row(entry, name, EntryKind.MISSING.value, NO_HASH), None
    if stat.S_ISREG(st.st_mode):
        return Row(entry, name, str(st.st_size), NO_HASH), FileStat.of(st)
    kind = EntryKind.DIRECTORY if stat.S_ISDIR(st.st_mode) else EntryKind.OTHER
    return Row(entry, name, kind.value, NO_HASH), None


def scan(raw_dir: Path) -> list[tuple[Row, FileStat | None]]:
    """Every entry of ``raw_dir`` and every entry inside its sub-directories, sorted: what
    the transform reads. Symlinks are followed for their content (the ``local`` source's
    links), never descended into at the top level."""
    rows: list[tuple[Row, FileStat | None]] = []
    with os.scandir(raw_dir) as top:
        entries = sorted((e.name, e.is_dir(follow_symlinks=False)) for e in top)
    for entry, is_dir in entries:  # one scandir per scenario: the floor of any scan
        if not is_dir:
            rows.append(_stat_row(entry, "", raw_dir / entry))
            continue
        with os.scandir(raw_dir / entry) as inner:
            names = sorted(e.name for e in inner)
        if not names:
            rows.append((Row(entry, "", EntryKind.DIRECTORY.value, NO_HASH), None))
        rows.extend(_stat_row(entry, name, raw_dir / entry / name) for name in names)
    return rows


def _check_record(raw_dir: Path, rows: Sequence[tuple[Row, FileStat | None]]) -> int:
    """Check that the scenario directories of ``raw_dir`` are those its download recorded;
    return their number.

    Raises:
        ManifestError: no record, or other scenarios than recorded.
    """
    record = DownloadRecord.read(raw_dir)
    ids = sorted({r.entry for r, _ in rows if r.name and is_scenario_id(r.entry)})
    if len(ids) != record.scenarios or ids_digest(ids) != record.ids_md5:
        raise ManifestError(
            f"raw split {raw_dir} holds {len(ids)} scenarios, not the {record.scenarios} its "
            f"download recorded in {record_path(raw_dir)} (changed by hand?): run the "
            "download again (dvc repro -f the split's download stage)"
        )
    return len(ids)


def build_manifest(
    raw_dir: Path, out: Path | None = None, *, threads: int = HASH_THREADS
) -> ManifestSummary:
    """Write the manifest of a raw split directory (module docstring).

    Args:
        raw_dir: the raw split directory, as its download left it.
        out: the manifest file [:func:`manifest_path`].
        threads: threads hashing the files whose stat changed.

    Returns:
        The counts.

    Raises:
        ManifestError: no such directory, no download record, or other scenarios than the
            record names.
    """
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise ManifestError(f"raw split dir {raw_dir} not found: run `decamp download`")
    rows = scan(raw_dir)
    scenarios = _check_record(raw_dir, rows)
    old = load_state(raw_dir)
    state: dict[str, tuple[FileStat, str]] = {}
    todo: list[int] = []
    for i, (row, st) in enumerate(rows):
        if st is None:
            continue
        known = old.get(row.rel)
        if known is not None and known[0] == st:
            state[row.rel] = known
        else:
            todo.append(i)
    with ThreadPoolExecutor(max(1, threads)) as pool:
        digests = list(pool.map(md5_file, (raw_dir / rows[i][0].rel for i in todo)))
    for i, md5 in zip(todo, digests, strict=True):
        row, st = rows[i]
        assert st is not None
        state[row.rel] = (st, md5)
    final = [Row(r.entry, r.name, r.size, state[r.rel][1] if st else NO_HASH) for r, st in rows]
    text = MANIFEST_HEADER + "".join(r.line() for r in final)
    atomic.write_bytes(out or manifest_path(raw_dir), text.encode())
    save_state(raw_dir, state)
    sizes = [int(r.size) for r, st in rows if st is not None]
    return ManifestSummary(
        raw_dir=raw_dir,
        scenarios=scenarios,
        files=len(sizes),
        bytes=sum(sizes),
        hashed=len(todo),
        reused=len(sizes) - len(todo),
    )
