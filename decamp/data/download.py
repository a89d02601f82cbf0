"""The download stage (``decamp download``): one split's raw scenarios in AV2's own layout.

``out_dir`` (``data/raw/<split>``) ends up holding exactly the selected, complete scenarios,
one directory per scenario id with AV2's two files (:func:`decamp.constants.scenario_filenames`)::

    <out_dir>/<scenario_id>/scenario_<scenario_id>.parquet
    <out_dir>/<scenario_id>/log_map_archive_<scenario_id>.json

Sources (``data.source``):

- ``synthetic``: written by :mod:`decamp.data.synthetic` into a cleared ``out_dir``.
- ``local``: an existing AV2 motion-forecasting root ``data.path`` holding
  ``<split>/<scenario_id>/``; each scenario's two files are *linked* (a real
  ``<out_dir>/<scenario_id>/`` directory holding one symlink per file, absolute target), never
  copied. Links to files, not to the scenario directory: the manifest
  (:mod:`decamp.data.manifest`) hashes what a file link points to, so a changed file of the
  local copy changes it and re-runs the transform (DVC, when it tracked the raw tree, recorded
  a link to a directory as nothing, ``nfiles: 0``).
- ``av2``: the public AV2 bucket ``data.bucket`` through ``s5cmd`` with anonymous requests.
  A file counts as complete when it exists with the size the bucket listing reports; every
  file is fetched into a staging directory and renamed into place once s5cmd reports it
  done, so an interrupted run resumes without re-fetching complete files and a killed run
  never leaves a partial file under a final name. A fetched file whose listed ETag is an MD5
  (a single-part object, as AV2's) must have that MD5, else it is failed; the hashes go to
  the manifest's state (:func:`decamp.data.manifest.seed_state`), so the ``manifest`` stage
  does not read the files again.

Scopes (``--scope``, :class:`decamp.choices.DataScope`): dvc.yaml downloads a synthetic source
in its per-seed stages (a world per seed) and a real one (``local``, ``av2``) once, in its
seed-free stages; a stage of the other scope empties ``out_dir`` (what the download owns) and
records a placeholder. By hand (``any``) the download always runs.

Last, the download writes ``<out_dir>.download.json`` (:class:`decamp.data.manifest.DownloadRecord`,
the DVC output of the stage): the source, the scope, and the number and digest of the
scenario ids left in ``out_dir``. The raw tree itself is no DVC output
(:mod:`decamp.data.manifest`).

The bucket listing is untrusted input (``data.endpoint`` may be any S3 server):
:func:`parse_listing` turns into work only the objects ``<split>/<id>/<file>`` whose ``id`` is
an AV2 scenario id (:func:`decamp.data.av2io.is_scenario_id`) and whose ``file`` is one of that
scenario's two files, of a plausible size, when both files are listed, each once. Every other
listed object is ignored, never fetched, and counted by :class:`IgnoreReason` in
:attr:`DownloadSummary.ignored`. Independently of that, every path this module writes, renames
or removes is checked to lie inside ``out_dir`` (resolved, no symlink escape; :func:`_child`,
:func:`_remove`): nothing outside ``out_dir`` is ever written or removed.

``data.limit`` > 0 takes a deterministic subset: the first ``limit`` scenario ids in sorted
order (synthetic: the first ``limit`` scenarios), the same whatever order the bucket lists them
in. Entries of ``out_dir`` outside the selection (a previous, larger run; another source) are
removed, so a re-run gives what a clean run gives. A scenario that cannot be used is never
dropped silently: it is named, with its reason, in :attr:`DownloadSummary.failed` and left out
of ``out_dir``.

**The download owns only what it writes** (:func:`check_owned`). It may remove only:

- a directory named by a scenario id (:func:`decamp.data.av2io.is_scenario_id`) holding
  nothing but that scenario's two files (regular files, or the ``local`` source's links to
  them), any of them missing, and their temporary names while they are written
  (``.<file>.<pid>.tmp``, ``.<file>.tmp-<pid>-<random>``);
- a symlink named by a scenario id (an older ``local`` layout): unlinked, never followed;
- its staging directory :data:`STAGING_DIRNAME`.

Anything else in ``out_dir`` (a ``.git``, a document, a scenario directory holding another
file, ``--out .`` on a checkout) is **refused**: :class:`DownloadError` names every such entry
before anything is changed. Refused rather than left alone because ``out_dir`` is the DVC
output of the stage: a foreign entry left there would be hashed as part of the raw split and
turned into a reject by the transform, and it most often means a mistaken ``--out``, where
stopping is the only safe answer. Likewise a ``local`` source inside ``out_dir``, or
``out_dir`` inside the source, is refused before any change (the prune would delete the
source, or the links would point into the output). After linking, every link is checked to
resolve: a scenario whose link dangles is failed, never counted as linked.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import polars as pl

from decamp.choices import SOURCE_SCOPE, DataScope, DataSource, works_in
from decamp.constants import SPLITS, scenario_filenames
from decamp.data.av2io import (
    MAX_SCENARIO_FILE_BYTES,
    SCENARIO_ID_PATTERN,
    display_name,
    is_scenario_id,
)
from decamp.data.manifest import DownloadRecord, ids_digest, seed_state
from decamp.params import DataParams

#: Environment variable naming an S3 endpoint; ``data.endpoint`` wins when non-empty.
ENDPOINT_ENV = "DECAMP_S3_ENDPOINT"
#: Staging directory inside ``out_dir`` for files in flight (hidden: never a scenario).
STAGING_DIRNAME = ".partial"
S5CMD = "s5cmd"
S3_SCHEME = "s3://"
#: Lines of a failing s5cmd's stderr quoted in the error message.
STDERR_LINES_SHOWN = 20
#: Fewest items of work that get a progress bar (shorter work finishes before it would draw).
PROGRESS_MIN_ITEMS = 2
#: Ignored keys named per reason in :attr:`DownloadSummary.ignored_examples`.
IGNORED_EXAMPLES = 3
#: An ETag that is the MD5 of the object's bytes (a single-part upload): 32 hex digits.
MD5_ETAG = re.compile(r"[0-9a-f]{32}")


class DownloadError(ValueError):
    """A download that cannot start or cannot finish (bad source, s5cmd failure)."""


class UnsafePathError(DownloadError):
    """A path the download would write or remove lies outside its output dir (refused)."""


class IgnoreReason(StrEnum):
    """Why a listed bucket object is not downloaded (:attr:`DownloadSummary.ignored`)."""

    #: not a JSON object with a string ``key`` and ``type`` (s5cmd never writes one)
    MALFORMED_ENTRY = "malformed_entry"
    #: a directory marker, not a file
    NOT_A_FILE = "not_a_file"
    #: the key is not under the listed prefix
    OUTSIDE_PREFIX = "outside_prefix"
    #: a ``.``, ``..`` or empty path segment, a backslash, ``%`` or a control character (NUL...)
    UNSAFE_KEY = "unsafe_key"
    #: not exactly ``<scenario id>/<file name>`` below the prefix
    WRONG_DEPTH = "wrong_depth"
    #: the directory is not an AV2 scenario id (a lowercase 8-4-4-4-12 hex UUID)
    NOT_A_SCENARIO_ID = "not_a_scenario_id"
    #: neither ``scenario_<id>.parquet`` nor ``log_map_archive_<id>.json`` of its directory's id
    NOT_A_SCENARIO_FILE = "not_a_scenario_file"
    #: the same key listed more than once (every copy is ignored)
    DUPLICATE_KEY = "duplicate_key"
    #: no size, or a size below 1 byte or above ``MAX_SCENARIO_FILE_BYTES``
    BAD_SIZE = "bad_size"
    #: a scenario file whose partner file is absent or ignored
    INCOMPLETE_SCENARIO = "incomplete_scenario"


@dataclass(frozen=True)
class Listing:
    """A parsed bucket listing (:func:`parse_listing`).

    Attributes:
        files: ``id``, ``name``, ``size`` (i64), ``etag`` (str, null where none was listed):
            both files of every usable scenario, sorted by (id, name), so the same objects
            give the same frame in any listing order.
        ignored: reason -> number of listed objects ignored.
        examples: reason -> up to ``IGNORED_EXAMPLES`` ignored keys (sorted, printable).
    """

    files: pl.DataFrame
    ignored: dict[str, int] = field(default_factory=dict)
    examples: dict[str, list[str]] = field(default_factory=dict)

    @property
    def ids(self) -> list[str]:
        """The usable scenario ids, sorted."""
        ids: list[str] = self.files["id"].unique().sort().to_list()
        return ids


@dataclass(frozen=True)
class DownloadSummary:
    """What one :func:`download_split` run did.

    Attributes:
        split: the split downloaded.
        source: ``data.source`` of the run.
        written: scenarios written (synthetic) or fetched in this run (av2).
        linked: scenario directories linked in this run (local).
        skipped: scenarios already complete in ``out_dir``, left untouched.
        failed: (scenario_id, reason) of every selected scenario that is not in ``out_dir``.
        removed: stale entries of ``out_dir`` removed (outside the selection, or replaced).
        ignored: (av2) :class:`IgnoreReason` -> listed objects not downloaded.
        ignored_examples: (av2) reason -> a few of those keys.
        scope: the stage's :class:`DataScope`.
        placeholder: the stage had no work for this source: ``out_dir`` was emptied.
    """

    split: str
    source: str
    written: int = 0
    linked: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    removed: int = 0
    ignored: dict[str, int] = field(default_factory=dict)
    ignored_examples: dict[str, list[str]] = field(default_factory=dict)
    scope: str = DataScope.ANY.value
    placeholder: bool = False

    def line(self) -> str:
        """One-line summary, e.g. ``train (local): written 0 / linked 3 / skipped 0 / failed 1``,
        then `` / removed N`` and `` / ignored N listed objects (reason: n, ...)`` when non-zero."""
        if self.placeholder:
            return (
                f"{self.split} ({self.source}): nothing to download in a {self.scope} stage "
                f"(its {SOURCE_SCOPE[DataSource(self.source)]} stage does it)"
                + (f" / removed {self.removed}" if self.removed else "")
            )
        text = (
            f"{self.split} ({self.source}): written {self.written} / linked {self.linked} / "
            f"skipped {self.skipped} / failed {len(self.failed)}"
        )
        text += f" / removed {self.removed}" if self.removed else ""
        if self.ignored:
            why = ", ".join(f"{r}: {n}" for r, n in sorted(self.ignored.items()))
            text += f" / ignored {sum(self.ignored.values())} listed objects ({why})"
        return text


# ---------------------------------------------------------------------------------------------
# Pure helpers
# ---------------------------------------------------------------------------------------------


def verify_scenario_dir(
    path: Path,
    scenario_id: str,
    sizes: Mapping[str, int] | None = None,
    *,
    inside: Path | None = None,
) -> str | None:
    """Check that ``path`` holds both AV2 files of ``scenario_id``, non-empty.

    Args:
        path: the scenario directory (a symlink to one is fine, unless ``inside``).
        scenario_id: the AV2 scenario id its files are named after.
        sizes: optional expected byte size per file name (e.g. from a bucket listing).
        inside: the output dir ``path`` must be an entry of: then ``path`` and its files must
            be real (no symlink that could lead elsewhere).

    Returns:
        None when complete, else the reason(s), naming each missing or bad file.

    Raises:
        UnsafePathError: ``path`` is not an entry of ``inside``.
    """
    if inside is not None:
        _check_inside(inside, path)
        if path.is_symlink():
            return f"{path} is a symlink (refused: it may lead outside {inside})"
    if not path.is_dir():
        return f"{path} is not a directory"
    reasons = []
    for name in scenario_filenames(scenario_id):
        file = path / name
        if inside is not None and file.is_symlink():
            reasons.append(f"{name} in {path} is a symlink (refused)")
            continue
        if not file.is_file():
            reasons.append(f"missing {name} in {path}")
            continue
        size = file.stat().st_size
        expected = None if sizes is None else sizes.get(name)
        if expected is not None and size != expected:
            reasons.append(f"{name} in {path} has {size} bytes, expected {expected}")
        elif size == 0:
            reasons.append(f"empty {name} in {path}")
    return "; ".join(reasons) or None


def list_local_scenarios(split_dir: Path) -> list[str]:
    """Sorted scenario ids of a split directory: its sub-directories (or links to them).

    Hidden entries (``.partial`` staging, ``.DS_Store``...) and plain files are not scenarios.
    """
    with os.scandir(split_dir) as entries:
        ids = [e.name for e in entries if not e.name.startswith(".") and e.is_dir()]
    return sorted(ids)


def select_ids(ids: Sequence[str], limit: int) -> list[str]:
    """The deterministic subset of ``data.limit``: the first ``limit`` ids in sorted order
    (independent of the order of ``ids``; AV2 ids are random UUIDs, so a sorted prefix is an
    unbiased sample).

    Args:
        ids: scenario ids, any order.
        limit: 0 = every id; otherwise at most this many.
    """
    ordered = sorted(ids)
    return ordered[:limit] if limit > 0 else ordered


def resolve_endpoint(endpoint: str, env: Mapping[str, str]) -> str | None:
    """The S3 endpoint URL: ``data.endpoint`` when non-empty, else ``$DECAMP_S3_ENDPOINT``, else
    None (AWS)."""
    return endpoint.strip() or env.get(ENDPOINT_ENV, "").strip() or None


def find_s5cmd() -> Path:
    """The s5cmd binary: on PATH, else next to this interpreter (the venv's bin)."""
    found = shutil.which(S5CMD)
    if found:
        return Path(found)
    beside = Path(sys.executable).parent / S5CMD
    if beside.is_file() and os.access(beside, os.X_OK):
        return beside
    raise DownloadError(
        f"{S5CMD} not found on PATH nor at {beside}; install it with `pip install s5cmd`"
    )


_LISTING_SCHEMA = {"key": pl.String, "type": pl.String, "size": pl.Int64, "etag": pl.String}
_FILES_SCHEMA = pl.Schema(
    {"id": pl.String(), "name": pl.String(), "size": pl.Int64(), "etag": pl.String()}
)
#: A ``.``/``..``/empty path segment, a backslash, ``%`` (URL-encoded anything) or a control char.
_UNSAFE_KEY = r"(^|/)\.{0,2}(/|$)|[\x00-\x1f\x7f\\%]"


def _read_listing(ndjson: bytes) -> tuple[pl.DataFrame, int]:
    """(key, type, size) rows of s5cmd's NDJSON, and the number of lines that are not such an
    object. Fast path: polars reads it all; on any malformed line, line by line."""
    try:
        return pl.read_ndjson(io.BytesIO(ndjson), schema=_LISTING_SCHEMA), 0
    except (pl.exceptions.PolarsError, ValueError):
        pass
    rows: list[tuple[object, object, object, object]] = []
    malformed = 0
    for line in ndjson.splitlines():
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except ValueError:
            malformed += 1
            continue
        size = entry.get("size") if isinstance(entry, dict) else None
        if not isinstance(entry, dict) or not all(
            isinstance(entry.get(k), str) for k in ("key", "type")
        ):
            malformed += 1
            continue
        ok_size = type(size) is int and -(2**63) <= size < 2**63
        etag = entry.get("etag")
        rows.append((entry["key"], entry["type"], size if ok_size else None, _etag_or_none(etag)))
    return pl.DataFrame(rows, schema=_LISTING_SCHEMA, orient="row"), malformed


def _etag_or_none(etag: object) -> str | None:
    return etag if isinstance(etag, str) else None


def parse_listing(ndjson: bytes, prefix: str) -> Listing:
    """Parse ``s5cmd --json ls <prefix>*`` output into the files of usable AV2 scenarios.

    Untrusted input: only the objects ``<prefix><id>/<name>`` with ``id`` an AV2 scenario id,
    ``name`` one of its two files (:func:`decamp.constants.scenario_filenames`), a size in
    [1, ``MAX_SCENARIO_FILE_BYTES``], listed once, and whose partner file passes too, become
    work; every other object is counted under its :class:`IgnoreReason` (the first that
    applies, in the enum's order). Vectorised (polars): the whole AV2 train split's listing
    (~400k objects) parses in about 2 s on one core.

    Args:
        ndjson: s5cmd's stdout, one JSON object per object ({"key", "type", "size", ...}).
        prefix: the listed prefix, ``s3://bucket/.../<split>/``.

    Returns:
        The usable files (sorted by id, name) and the ignored objects by reason.
    """
    if not ndjson.strip():
        return Listing(pl.DataFrame(schema=_FILES_SCHEMA))
    raw, malformed = _read_listing(ndjson)
    key, rel = pl.col("key"), pl.col("rel")
    sid = rel.str.split("/").list.first()
    name = rel.str.split("/").list.last()
    parquet = pl.concat_str(pl.lit("scenario_"), sid, pl.lit(".parquet"))
    archive = pl.concat_str(pl.lit("log_map_archive_"), sid, pl.lit(".json"))
    R = IgnoreReason
    reason = (
        pl.when(key.is_null() | pl.col("type").is_null())
        .then(pl.lit(R.MALFORMED_ENTRY.value))
        .when(pl.col("type") != "file")
        .then(pl.lit(R.NOT_A_FILE.value))
        .when(~key.str.starts_with(prefix))
        .then(pl.lit(R.OUTSIDE_PREFIX.value))
        .when(rel.str.contains(_UNSAFE_KEY))
        .then(pl.lit(R.UNSAFE_KEY.value))
        .when(rel.str.count_matches("/") != 1)
        .then(pl.lit(R.WRONG_DEPTH.value))
        .when(~sid.str.contains(f"^(?:{SCENARIO_ID_PATTERN})$"))
        .then(pl.lit(R.NOT_A_SCENARIO_ID.value))
        .when((name != parquet) & (name != archive))
        .then(pl.lit(R.NOT_A_SCENARIO_FILE.value))
        .when(pl.len().over("key") > 1)
        .then(pl.lit(R.DUPLICATE_KEY.value))
        .when(
            pl.col("size").is_null()
            | (pl.col("size") < 1)
            | (pl.col("size") > MAX_SCENARIO_FILE_BYTES)
        )
        .then(pl.lit(R.BAD_SIZE.value))
        .otherwise(pl.lit(None, dtype=pl.String))
    )
    rows = (
        raw.with_columns(rel=key.str.strip_prefix(prefix))
        .with_columns(sid.alias("id"), name.alias("name"))
        .with_columns(reason.alias("reason"))
    )
    # A scenario is usable only with both files usable (and so distinct, as the keys are).
    both = pl.col("reason").is_null() & (pl.len().over("id", "reason") == 2)
    rows = rows.with_columns(
        pl.when(pl.col("reason").is_null() & ~both)
        .then(pl.lit(R.INCOMPLETE_SCENARIO.value))
        .otherwise(pl.col("reason"))
        .alias("reason")
    )
    files = rows.filter(pl.col("reason").is_null()).select(_FILES_SCHEMA.names()).sort("id", "name")
    ignored_rows = rows.filter(pl.col("reason").is_not_null())
    ignored = dict(ignored_rows["reason"].value_counts().iter_rows())
    if malformed:
        ignored[R.MALFORMED_ENTRY.value] = ignored.get(R.MALFORMED_ENTRY.value, 0) + malformed
    examples = {
        reason: [display_name(k) for k in keys]
        for reason, keys in ignored_rows.filter(pl.col("key").is_not_null())
        .group_by("reason")
        .agg(pl.col("key").sort().head(IGNORED_EXAMPLES))
        .iter_rows()
    }
    return Listing(files, dict(sorted(ignored.items())), dict(sorted(examples.items())))


# ---------------------------------------------------------------------------------------------
# Filesystem and progress plumbing
# ---------------------------------------------------------------------------------------------


def _check_inside(root: Path, path: Path) -> None:
    """Refuse (raise) a ``path`` that is not strictly inside ``root``.

    ``path``'s own last component is not followed (a symlink there is removed as a link, never
    through), but every directory above it is resolved, so a symlinked parent cannot lead out.

    Raises:
        UnsafePathError: ``path`` lies outside ``root`` or names it, ``.`` or ``..``.
    """
    root_real = root.resolve()
    if path.name in ("", ".", ".."):
        raise UnsafePathError(f"refusing {str(path)!r}: not an entry inside {root}")
    parent = path.parent.resolve()
    if parent != root_real and root_real not in parent.parents:
        raise UnsafePathError(f"refusing {str(path)!r}: it lies outside {root}")


def _child(out_dir: Path, name: str) -> Path:
    """``out_dir / name`` for ``name`` a single plain path component, checked to stay inside.

    Raises:
        UnsafePathError: ``name`` is empty, ``.``, ``..``, or holds a separator or NUL.
    """
    if name in ("", ".", "..") or any(c in name for c in ("/", "\\", "\0", os.sep)):
        raise UnsafePathError(f"refusing entry name {name!r} in {out_dir}")
    path = out_dir / name
    _check_inside(out_dir, path)
    return path


def _scenario_child(out_dir: Path, scenario_id: str) -> Path:
    """:func:`_child` for a scenario id that must be one (bucket input is validated twice)."""
    if not is_scenario_id(scenario_id):
        raise UnsafePathError(f"refusing {scenario_id!r} in {out_dir}: not a scenario id")
    return _child(out_dir, scenario_id)


def _remove(path: Path, root: Path) -> None:
    """Remove a file, a symlink (never what it points to) or a directory tree, only ever
    strictly inside ``root`` (:func:`_check_inside`)."""
    _check_inside(root, path)
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path)


def _complete_file(path: Path, size: int) -> bool:
    """A real file (not a symlink) of ``size`` bytes at ``path``."""
    return not path.is_symlink() and path.is_file() and path.stat().st_size == size


#: Temporary names of a scenario file while it is written (the synthetic writer's, and
#: :mod:`decamp.atomic`'s): ``.<file>.<pid>.tmp`` or ``.<file>.tmp-<pid>-<hex>``.
_TEMP_OF_FILE = re.compile(r"\.(?P<file>.+)\.(?:\d+\.tmp|tmp-\d+-[0-9a-f]{8})")
#: Entries named in a refusal before the rest are counted.
FOREIGN_SHOWN = 5


def _foreign_reason(out_dir: Path, name: str) -> str | None:
    """Why the entry ``name`` of ``out_dir`` is not the download's own (None when it is)."""
    path = out_dir / name
    if name == STAGING_DIRNAME:
        return None
    if not is_scenario_id(name):
        return "not a scenario id"
    if path.is_symlink():
        return None  # an older local layout: unlinked, never followed
    if not path.is_dir():
        return "not a directory"
    own = set(scenario_filenames(name))
    try:
        with os.scandir(path) as scan:
            entries = [(e.name, e.is_dir(follow_symlinks=False)) for e in scan]
    except OSError as exc:
        return f"cannot be listed ({exc.strerror or type(exc).__name__})"
    for entry, is_dir in sorted(entries):
        temp = _TEMP_OF_FILE.fullmatch(entry)
        if is_dir or not (entry in own or (temp is not None and temp["file"] in own)):
            return f"holds {display_name(entry)!r}, not one of its two files"
    return None


def check_owned(out_dir: Path) -> None:
    """Refuse an ``out_dir`` holding anything the download did not write (module docstring).

    Raises:
        DownloadError: naming the foreign entries and why each is not the download's; nothing
            has been changed.
    """
    if not (out_dir.exists() or out_dir.is_symlink()):
        return
    if not out_dir.is_dir():
        raise DownloadError(f"output dir {out_dir} exists and is not a directory")
    with os.scandir(out_dir) as scan:
        names = sorted(e.name for e in scan)
    foreign = [(n, why) for n in names if (why := _foreign_reason(out_dir, n)) is not None]
    if foreign:
        shown = ", ".join(f"{display_name(n)!r} ({why})" for n, why in foreign[:FOREIGN_SHOWN])
        more = len(foreign) - FOREIGN_SHOWN
        raise DownloadError(
            f"output dir {out_dir} holds {len(foreign)} entries that decamp download did not "
            f"write: {shown}{f' and {more} more' if more > 0 else ''}; nothing was changed. "
            "Give an empty or new directory (or remove those entries)."
        )


def _prune(out_dir: Path, keep: set[str], *, drop_links: bool = False) -> int:
    """Remove every entry of ``out_dir`` not named in ``keep`` (and every symlink when
    ``drop_links``), and the staging directory of a killed run; create ``out_dir`` if missing.
    Every entry must be the download's own (:func:`check_owned`), else nothing is removed.

    Returns:
        The number of entries removed, not counting the staging directory.

    Raises:
        DownloadError: ``out_dir`` holds an entry the download did not write.
    """
    check_owned(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = out_dir / STAGING_DIRNAME
    if staging.is_symlink() or staging.exists():
        _remove(staging, out_dir)  # partial files of a killed run: never trusted
    with os.scandir(out_dir) as scan:
        stale = [e.name for e in scan if e.name not in keep or (drop_links and e.is_symlink())]
    for name in stale:
        _remove(_child(out_dir, name), out_dir)
    return len(stale)


@contextmanager
def _progress(enabled: bool, description: str, total: int) -> Iterator[Callable[[int], None]]:
    """A rich progress bar (on stderr) when ``enabled``; yields ``advance(n)``."""
    if not enabled or total < PROGRESS_MIN_ITEMS:
        yield lambda n: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=Console(stderr=True)) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n: bar.advance(task, n)


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise DownloadError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")


# ---------------------------------------------------------------------------------------------
# Sources
# ---------------------------------------------------------------------------------------------


def _verified(out_dir: Path, ids: Sequence[str]) -> list[tuple[str, str]]:
    """(id, reason) of every scenario of ``ids`` in ``out_dir`` that is incomplete."""
    checks = ((sid, verify_scenario_dir(_child(out_dir, sid), sid, inside=out_dir)) for sid in ids)
    return [(sid, reason) for sid, reason in checks if reason is not None]


def _download_synthetic(
    data: DataParams, split: str, out_dir: Path, progress: bool, workers: int = 1
) -> DownloadSummary:
    from decamp.data.synthetic import write_synthetic_split

    count = getattr(data.synthetic, split)
    if data.limit > 0:
        count = min(count, data.limit)
    removed = _prune(out_dir, keep=set())  # stale scenarios must not survive
    with _progress(progress, f"synthetic {split}", count) as advance:
        ids = write_synthetic_split(
            out_dir, split, count, data.seed, on_written=lambda _sid: advance(1), workers=workers
        )
    failed = _verified(out_dir, ids)
    for sid, _reason in failed:
        _remove(_child(out_dir, sid), out_dir)
    return DownloadSummary(
        split, data.source, written=len(ids) - len(failed), failed=failed, removed=removed
    )


def _download_local(data: DataParams, split: str, out_dir: Path, progress: bool) -> DownloadSummary:
    if not data.path.strip():
        raise DownloadError(
            "data.path is empty: source=local needs an AV2 motion-forecasting root holding "
            "<split>/<scenario_id>/"
        )
    root = Path(data.path).expanduser()
    if not root.is_dir():
        raise DownloadError(f"data.path {root}: no such directory (an AV2 motion-forecasting root)")
    split_dir = (root / split).resolve()
    if not split_dir.is_dir():
        raise DownloadError(f"data.path {root} has no {split} split: {root / split} is missing")
    _check_apart(root, split_dir, out_dir)
    ids = select_ids(list_local_scenarios(split_dir), data.limit)
    if not ids:
        raise DownloadError(f"no scenario directories in {split_dir}")

    checks = [(sid, verify_scenario_dir(split_dir / sid, sid)) for sid in ids]
    failed = [(sid, reason) for sid, reason in checks if reason is not None]
    good = [sid for sid, reason in checks if reason is None]
    removed = _prune(out_dir, keep=set(good))
    fresh: set[str] = set()  # linked in this run (the others were in place: skipped)
    with _progress(progress, f"link {split}", len(good)) as advance:
        for sid in good:
            entry, target = _child(out_dir, sid), split_dir / sid
            wanted = {name: str(target / name) for name in scenario_filenames(sid)}
            if not _links_exactly(entry, wanted):
                if entry.is_symlink() or entry.exists():
                    _remove(entry, out_dir)  # a link is unlinked, never followed
                    removed += 1
                entry.mkdir()
                for name, dest in wanted.items():
                    (entry / name).symlink_to(dest)
                fresh.add(sid)
            advance(1)
    # every link must resolve to the file it names (a source that changed under the run)
    resolved = [sid for sid in good if verify_scenario_dir(_child(out_dir, sid), sid) is None]
    for sid in sorted(set(good) - set(resolved)):
        reason = verify_scenario_dir(_child(out_dir, sid), sid)
        _remove(_child(out_dir, sid), out_dir)
        failed.append((sid, f"a link does not resolve: {reason}"))
    failed.sort()
    linked = len(fresh & set(resolved))
    return DownloadSummary(
        split,
        data.source,
        linked=linked,
        skipped=len(resolved) - linked,
        failed=failed,
        removed=removed,
    )


def _within(path: Path, root: Path) -> bool:
    """Whether the resolved ``path`` is ``root`` or lies below it (both resolved)."""
    return path == root or root in path.parents


def _check_apart(root: Path, split_dir: Path, out_dir: Path) -> None:
    """Refuse a local source and an output dir that overlap: the source (its root or its
    resolved split dir) inside ``out_dir``, or ``out_dir`` inside the source.

    Raises:
        DownloadError: naming both paths; nothing has been changed.
    """
    out_real = out_dir.resolve()
    for source in (root.resolve(), split_dir):
        if _within(source, out_real):
            raise DownloadError(
                f"data.path {root}: the source {source} lies inside the output dir {out_dir} "
                "(the download would delete or link into it); keep them apart"
            )
        if _within(out_real, source):
            raise DownloadError(
                f"output dir {out_dir} lies inside the local source {source} (data.path "
                f"{root}); write the raw split outside the AV2 copy"
            )


def _links_exactly(entry: Path, wanted: Mapping[str, str]) -> bool:
    """Whether ``entry`` is a real directory holding exactly the symlinks ``wanted``
    (name -> target), as a previous local run left it."""
    if entry.is_symlink() or not entry.is_dir():
        return False
    try:
        with os.scandir(entry) as scan:
            found = {e.name: os.readlink(e.path) if e.is_symlink() else None for e in scan}
    except OSError:
        return False
    return found == dict(wanted)


def _s5cmd_base(data: DataParams) -> list[str]:
    cmd = [str(find_s5cmd()), "--no-sign-request", "--json"]
    endpoint = resolve_endpoint(data.endpoint, os.environ)
    if endpoint:
        cmd += ["--endpoint-url", endpoint]
    return cmd


def _stderr_excerpt(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    shown = "\n".join(lines[:STDERR_LINES_SHOWN])
    more = len(lines) - STDERR_LINES_SHOWN
    return shown + (f"\n... ({more} more lines)" if more > 0 else "")


def list_bucket(data: DataParams, prefix: str) -> Listing:
    """List every object under ``prefix`` with s5cmd; see :func:`parse_listing`.

    Raises:
        DownloadError: s5cmd failed (unreachable endpoint, no such bucket, nothing listed),
            with its stderr.
    """
    cmd = [*_s5cmd_base(data), "ls", f"{prefix}*"]
    done = subprocess.run(cmd, capture_output=True, check=False)
    if done.returncode != 0:
        raise DownloadError(
            f"s5cmd ls {prefix}* failed (exit {done.returncode}):\n"
            + _stderr_excerpt(done.stderr.decode(errors="replace"))
        )
    return parse_listing(done.stdout, prefix)


def _quote(text: str) -> str:
    if '"' in text or "\n" in text:
        raise DownloadError(f"path {text!r}: s5cmd commands cannot hold quotes or newlines")
    return f'"{text}"'


def _download_av2(data: DataParams, split: str, out_dir: Path, progress: bool) -> DownloadSummary:
    bucket = data.bucket.strip().rstrip("/")
    if not bucket.startswith(S3_SCHEME) or len(bucket) <= len(S3_SCHEME):
        raise DownloadError(f"data.bucket: expected an s3://bucket/prefix URL, got {data.bucket!r}")
    prefix = f"{bucket}/{split}/"
    listing = list_bucket(data, prefix)
    ids = select_ids(listing.ids, data.limit)
    if not ids:
        ignored = sum(listing.ignored.values())
        raise DownloadError(
            f"no scenarios under {prefix}"
            + (f" ({ignored} listed objects ignored: {listing.ignored})" if ignored else "")
        )
    chosen = set(ids)
    sizes: dict[str, dict[str, int]] = {}
    md5s: dict[tuple[str, str], str] = {}  # (id, name) -> the MD5 its ETag states
    for sid, name, size, etag in listing.files.iter_rows():
        if sid in chosen:
            sizes.setdefault(sid, {})[name] = size
            if etag is not None and MD5_ETAG.fullmatch(etag.strip('"')):
                md5s[sid, name] = etag.strip('"')
    for sid, names in sizes.items():  # validated once more, before anything is touched
        _scenario_child(out_dir, sid)
        if not set(names) <= set(scenario_filenames(sid)):
            raise UnsafePathError(f"refusing {sorted(names)}: not the files of scenario {sid}")
    failed: dict[str, str] = {}

    removed = _prune(out_dir, keep=chosen, drop_links=True)
    staging = out_dir / STAGING_DIRNAME
    # Per file: complete when present (not a link) with the listed size; otherwise fetched.
    todo = [
        (sid, name)
        for sid in ids
        for name, size in sizes[sid].items()
        if not _complete_file(_scenario_child(out_dir, sid) / name, size)
    ]
    pending = Counter(sid for sid, _name in todo)  # files still to land, per scenario
    skipped = len(ids) - len(pending)
    bad: dict[str, str] = {}  # id -> why a fetched file was refused
    if todo:
        fetch = _Fetch(prefix, staging, sizes, md5s, pending, bad)
        _fetch(data, out_dir, todo, fetch, progress, split)
        seed_state(out_dir, fetch.hashed)
    if staging.exists():
        _remove(staging, out_dir)

    for sid in ids:
        path = _scenario_child(out_dir, sid)
        reason = verify_scenario_dir(path, sid, sizes[sid], inside=out_dir)
        if reason is not None:
            failed[sid] = bad.get(sid, reason)
            _remove(path, out_dir)
    written = sum(1 for sid in pending if sid not in failed)
    return DownloadSummary(
        split,
        data.source,
        written=written,
        skipped=skipped,
        failed=[(sid, failed[sid]) for sid in ids if sid in failed],
        removed=removed,
        ignored=listing.ignored,
        ignored_examples=listing.examples,
    )


@dataclass
class _Fetch:
    """What one :func:`_fetch` checks each file against, and what it found.

    Attributes:
        prefix: the listed prefix.
        staging: where s5cmd writes.
        sizes: id -> file name -> listed size.
        md5s: (id, name) -> the MD5 its ETag states (single-part objects only).
        pending: id -> files still to land.
        bad: id -> why a fetched file was refused (filled in).
        hashed: (path relative to ``out_dir``, MD5) of every file landed with its MD5 checked
            (filled in, for the manifest's state).
    """

    prefix: str
    staging: Path
    sizes: Mapping[str, Mapping[str, int]]
    md5s: Mapping[tuple[str, str], str]
    pending: Counter[str]
    bad: dict[str, str]
    hashed: list[tuple[str, str]] = field(default_factory=list)

    def refusal(self, sid: str, name: str, part: Path) -> str | None:
        """Why the staged file ``part`` is not ``name`` of scenario ``sid`` (None: it is)."""
        if part.is_symlink() or part.stat().st_size != self.sizes[sid][name]:
            return None if part.is_symlink() else "other size than listed"
        want = self.md5s.get((sid, name))
        if want is None:
            return None
        digest = hashlib.md5(part.read_bytes()).hexdigest()  # a file of at most a few MB
        if digest != want:
            return f"{name}: MD5 {digest} does not match the bucket's ETag {want}"
        self.hashed.append((f"{sid}/{name}", digest))
        return None


def _fetch(
    data: DataParams,
    out_dir: Path,
    todo: Sequence[tuple[str, str]],
    fetch: _Fetch,
    progress: bool,
    split: str,
) -> None:
    """Fetch ``todo`` (scenario id, file name) with one ``s5cmd run``, renaming each file from
    ``staging`` into ``out_dir/<id>/`` as soon as s5cmd reports it complete with the listed
    size (and MD5, where the ETag states one)."""
    prefix, staging, sizes, pending = fetch.prefix, fetch.staging, fetch.sizes, fetch.pending
    _check_inside(out_dir, staging)
    staging.mkdir(parents=True)
    for sid, name in todo:  # checked again here: the destinations s5cmd is given
        if name not in scenario_filenames(sid):
            raise UnsafePathError(f"refusing {name!r}: not a file of scenario {sid}")
        _scenario_child(staging, sid)
    by_source = {f"{prefix}{sid}/{name}": (sid, name) for sid, name in todo}
    commands = staging / "commands.txt"
    commands.write_text(
        "".join(
            f"cp --raw {_quote(src)} {_quote(str(staging / sid / name))}\n"
            for src, (sid, name) in by_source.items()
        )
    )
    cmd = [*_s5cmd_base(data), "--numworkers", str(data.download_workers), "run", str(commands)]
    with (
        tempfile.TemporaryFile() as stderr,
        _progress(progress, f"av2 {split}", len(pending)) as advance,
    ):
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr)
        try:
            assert proc.stdout is not None
            for raw in proc.stdout:
                event = json.loads(raw) if raw.strip().startswith(b"{") else {}
                hit = by_source.get(event.get("source", "")) if event.get("success") else None
                if hit is None:
                    continue
                sid, name = hit
                part, final_dir = staging / sid / name, _scenario_child(out_dir, sid)
                if part.is_symlink() or part.stat().st_size != sizes[sid][name]:
                    continue  # left out; the final check names it
                refused = fetch.refusal(sid, name, part)
                if refused is not None:
                    fetch.bad[sid] = refused
                    continue  # left out, and named
                if final_dir.is_symlink():
                    raise UnsafePathError(f"refusing to write through the symlink {final_dir}")
                final_dir.mkdir(exist_ok=True)
                os.replace(part, final_dir / name)
                pending[sid] -= 1
                if pending[sid] == 0:
                    advance(1)
            rc = proc.wait()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if rc != 0:
            stderr.seek(0)
            raise DownloadError(
                f"s5cmd run failed (exit {rc}) fetching {len(todo)} files under {prefix}:\n"
                + _stderr_excerpt(stderr.read().decode(errors="replace"))
            )


# ---------------------------------------------------------------------------------------------
# Stage entry point
# ---------------------------------------------------------------------------------------------

#: The download of each ``data.source``.
_SOURCES: dict[str, Callable[[DataParams, str, Path, bool], DownloadSummary]] = {
    DataSource.SYNTHETIC: _download_synthetic,
    DataSource.LOCAL: _download_local,
    DataSource.AV2: _download_av2,
}


def download_split(
    data: DataParams,
    split: str,
    out_dir: Path,
    *,
    progress: bool = True,
    workers: int = 1,
    scope: str = DataScope.ANY,
) -> DownloadSummary:
    """Fill ``out_dir`` (``data/raw/<split>``) with the split's scenarios from ``data.source``,
    then write ``<out_dir>.download.json`` (:class:`decamp.data.manifest.DownloadRecord`).

    Args:
        data: the ``data`` params (source, path, limit, seed, synthetic sizes, bucket,
            endpoint, download_workers).
        split: one of :data:`decamp.constants.SPLITS`.
        out_dir: the split's raw directory; created when missing (not on an error).
        progress: draw a rich progress bar on stderr for long work.
        workers: processes generating synthetic scenarios (the other sources ignore it:
            s5cmd has ``data.download_workers``, a local copy is linked).
        scope: the stage's :class:`DataScope`: a stage of another scope than the source's
            empties ``out_dir`` and records a placeholder.

    Returns:
        The summary; scenarios that could not be used are in ``failed`` with their reason.

    Raises:
        DownloadError: the source cannot be read (missing root or split directory, bad
            bucket URL, no s5cmd, a failing s5cmd call, with its stderr), or ``out_dir``
            holds entries the download did not write.
    """
    _check_split(split)
    run = _SOURCES.get(data.source)
    if run is None:
        choices = ", ".join(_SOURCES)
        raise DownloadError(f"data.source: expected one of {choices}, got {data.source!r}")
    if scope not in set(DataScope):
        raise DownloadError(f"scope: expected one of {', '.join(DataScope)}, got {scope!r}")
    if out_dir.is_symlink():
        raise DownloadError(f"output dir {out_dir} is a symlink; give a real directory")
    if not works_in(data.source, scope):
        removed = _prune(out_dir, keep=set(), drop_links=True)
        summary = DownloadSummary(split, data.source, removed=removed, placeholder=True)
    elif data.source == DataSource.SYNTHETIC:
        summary = _download_synthetic(data, split, out_dir, progress, workers)
    else:
        summary = run(data, split, out_dir, progress)
    summary = dataclasses.replace(summary, scope=str(scope))
    ids = [sid for sid in list_local_scenarios(out_dir) if is_scenario_id(sid)]
    DownloadRecord(
        split=split,
        source=data.source,
        scope=str(scope),
        placeholder=summary.placeholder,
        scenarios=len(ids),
        ids_md5=ids_digest(ids),
    ).write(out_dir)
    return summary
