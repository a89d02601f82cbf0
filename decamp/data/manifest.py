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
from decamp.constants import is_scenario_id, scenario_filenames

MANIFEST_FORMAT = 1
MANIFEST_HEADER = f"# decamp raw manifest {MANIFEST_FORMAT}: entry, file, size, md5\n"
STATE_HEADER = f"# decamp manifest state {MANIFEST_FORMAT}: path, size:mtime_ns:ino:dev, md5\n"
STATE_FIELDS = 3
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
    """The size field of a manifest row that is not a hashed file."""

    #: a regular file the transform never reads (a top-level file, any name)
    FILE = "file"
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


def stat_key(st: os.stat_result) -> str:
    """What the state keys a file's hash by (its target's, for a symlink): size, mtime (ns),
    inode and device, as one string (compared, never parsed)."""
    return f"{st.st_size}:{st.st_mtime_ns}:{st.st_ino}:{st.st_dev}"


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


#: The state: path relative to the raw split -> (:func:`stat_key`, md5 hex).
State = dict[str, tuple[str, str]]


def load_state(raw_dir: Path) -> State:
    """The state beside ``raw_dir``; empty when there is none or it cannot be read (a cache:
    the manifest is then computed from the bytes)."""
    try:
        lines = state_path(raw_dir).read_text().split("\n")
    except (OSError, UnicodeDecodeError):
        return {}
    if not lines or lines[0] + "\n" != STATE_HEADER:
        return {}
    state: State = {}
    for line in lines[1:]:
        fields = line.split(SEP)
        if len(fields) != STATE_FIELDS:
            if line:
                return {}
            continue
        state[fields[0]] = (fields[1], fields[2])
    return state


def save_state(raw_dir: Path, state: State) -> None:
    """Write the state beside ``raw_dir`` (atomically, not fsynced: it is a cache). Keys are
    ``<scenario id>/<file name>`` (names that need no escaping)."""
    body = "".join(f"{rel}{SEP}{key}{SEP}{md5}\n" for rel, (key, md5) in sorted(state.items()))
    atomic.write_bytes(state_path(raw_dir), (STATE_HEADER + body).encode(), durable=False)


def seed_state(raw_dir: Path, hashed: Sequence[tuple[str, str]]) -> None:
    """Add files already hashed (by the download) to the state: (path relative to
    ``raw_dir``, md5) each, keyed by the file's stat now."""
    state = load_state(raw_dir)
    for rel, md5 in hashed:
        state[rel] = (stat_key(os.stat(raw_dir / rel)), md5)
    save_state(raw_dir, state)


def md5_file(path: str) -> str:
    """MD5 (hex) of a file's bytes."""
    digest = hashlib.md5()
    with open(path, "rb", buffering=0) as f:
        while block := f.read(HASH_BLOCK_BYTES):
            digest.update(block)
    return digest.hexdigest()


def _kind(path: str) -> str:
    """The size field of a path that is not hashed: its :class:`EntryKind` (or ``file``)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return EntryKind.MISSING.value
    if stat.S_ISDIR(st.st_mode):
        return EntryKind.DIRECTORY.value
    return EntryKind.FILE.value if stat.S_ISREG(st.st_mode) else EntryKind.OTHER.value


def scan(raw_dir: Path) -> tuple[list[tuple[str, str, str]], int]:
    """What the transform reads of a raw split, sorted by (entry, file).

    An entry named by a scenario id that is a directory (or a link to one) gives one row per
    file of its two (the transform checks for and reads only those, by name: another file in
    the directory changes nothing), with the path to stat; any other entry gives one row of its
    kind (the transform rejects it for its name or kind alone, reading nothing). Two stats per
    scenario, no listing of its directory.

    Returns:
        (entry, file name or "", path to stat or "") rows, and the number of scenario
        directories.
    """
    root = os.fspath(raw_dir)
    with os.scandir(root) as top:
        entries = sorted(
            (e.name, e.is_dir()) for e in top
        )  # is_dir follows links, as the transform
    rows: list[tuple[str, str, str]] = []
    scenarios = 0
    for entry, is_dir in entries:  # one pass, two stats per scenario (in build_manifest)
        if is_dir and is_scenario_id(entry):
            scenarios += 1
            parquet, archive = scenario_filenames(entry)
            rows.append((entry, archive, f"{root}/{entry}/{archive}"))  # sorted: "l" < "s"
            rows.append((entry, parquet, f"{root}/{entry}/{parquet}"))
        else:
            rows.append((entry, "", ""))
    return rows, scenarios


def _check_record(raw_dir: Path, rows: Sequence[tuple[str, str, str]]) -> None:
    """Check that the scenario directories of ``raw_dir`` are those its download recorded.

    Raises:
        ManifestError: no record, or other scenarios than recorded.
    """
    record = DownloadRecord.read(raw_dir)
    ids = sorted({entry for entry, name, _ in rows if name})
    if len(ids) != record.scenarios or ids_digest(ids) != record.ids_md5:
        raise ManifestError(
            f"raw split {raw_dir} holds {len(ids)} scenarios, not the {record.scenarios} its "
            f"download recorded in {record_path(raw_dir)} (changed by hand?): run the "
            "download again (dvc repro -f the split's download stage)"
        )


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
        ManifestError: no such directory (but for a placeholder's, made empty), no download
            record, or other scenarios than the record names.
    """
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        if not record_path(raw_dir).is_file():
            raise ManifestError(f"raw split dir {raw_dir} not found: run `decamp download`")
        if not DownloadRecord.read(raw_dir).placeholder:
            raise ManifestError(
                f"raw split dir {raw_dir} not found, though its download record "
                f"{record_path(raw_dir)} is there: DVC restored the download from its run cache, "
                "which keeps no raw tree. Run the download again (`dvc repro -f` its stage; "
                "`dvc exp run --temp -f`)"
            )
        # A placeholder's directory is empty and no DVC output: a download restored from DVC's
        # run cache (`dvc exp run --temp`, a fresh clone sharing a cache) brings only its record.
        raw_dir.mkdir(parents=True)
    rows, scenarios = scan(raw_dir)
    _check_record(raw_dir, rows)
    old = load_state(raw_dir)
    state: State = {}
    fields: list[tuple[str, str, str, str]] = []  # entry, name, size or kind, md5 or "-"
    todo: list[tuple[int, str, str, str]] = []  # (row, rel, stat key, path) to hash
    total = 0
    for entry, name, path in rows:
        if not path:  # any name: escaped (a scenario's entry and file names need not be)
            fields.append((escape(entry), "", _kind(f"{raw_dir}/{entry}"), NO_HASH))
            continue
        rel = f"{entry}/{name}"
        try:
            st = os.stat(path)
        except FileNotFoundError:
            fields.append((entry, name, EntryKind.MISSING.value, NO_HASH))
            continue
        if not stat.S_ISREG(st.st_mode):
            fields.append((entry, name, _kind(path), NO_HASH))
            continue
        key, total = stat_key(st), total + st.st_size
        known = old.get(rel)
        if known is not None and known[0] == key:
            state[rel] = known
            fields.append((entry, name, str(st.st_size), known[1]))
        else:
            todo.append((len(fields), rel, key, path))
            fields.append((entry, name, str(st.st_size), NO_HASH))
    with ThreadPoolExecutor(max(1, threads)) as pool:
        digests = list(pool.map(md5_file, (path for _, _, _, path in todo)))
    for (i, rel, key, _path), md5 in zip(todo, digests, strict=True):
        state[rel] = (key, md5)
        entry, name, size, _ = fields[i]
        fields[i] = (entry, name, size, md5)
    text = MANIFEST_HEADER + "".join(SEP.join(f) + "\n" for f in fields)
    atomic.write_bytes(out or manifest_path(raw_dir), text.encode())
    if state != old:
        save_state(raw_dir, state)
    files = len(state)
    return ManifestSummary(
        raw_dir=raw_dir,
        scenarios=scenarios,
        files=files,
        bytes=total,
        hashed=len(todo),
        reused=files - len(todo),
    )
