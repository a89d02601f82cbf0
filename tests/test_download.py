"""Download stage: local links, a mocked synthetic writer, and the av2 source through s5cmd
against a real S3 server (moto) on loopback, including a resume after a kill.

Nothing here addresses anything but 127.0.0.1: every s5cmd call gets the loopback endpoint,
and ``S3_ENDPOINT_URL`` (s5cmd's own fallback) points at a closed loopback port as a guard.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import types
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import polars as pl
import pytest

from decamp.constants import scenario_filenames
from decamp.data import download
from decamp.data.av2io import MAX_SCENARIO_FILE_BYTES, is_scenario_id
from decamp.data.download import (
    STAGING_DIRNAME,
    DownloadError,
    DownloadSummary,
    IgnoreReason,
    Listing,
    UnsafePathError,
    download_split,
    list_local_scenarios,
    parse_listing,
    resolve_endpoint,
    select_ids,
    verify_scenario_dir,
)
from decamp.data.manifest import (
    DownloadRecord,
    build_manifest,
    ids_digest,
    load_state,
    record_path,
    state_path,
)
from decamp.params import DataParams, SyntheticSizes
from tests.conftest import REPO, SAMPLE_DIR, SAMPLE_ID
from tests.moto_s3 import public_bucket

BUCKET = "decamp-av2-test"
BUCKET_URL = f"s3://{BUCKET}/datasets/av2/motion-forecasting"
DEAD_ENDPOINT = "http://127.0.0.1:9"  # discard port: nothing listens
TINY_BYTES = 64  # size unit of generated files
RESUME_SCENARIOS = 60  # enough work at one worker that the kill lands midway
KILL_DEADLINE_S = 40.0
POLL_S = 0.005


def _data(**overrides: object) -> DataParams:
    base = DataParams(
        source="av2",
        path="",
        limit=0,
        seed=0,
        synthetic=SyntheticSizes(train=5, val=3, test=2),
        bucket=BUCKET_URL,
        endpoint="",
        download_workers=4,
    )
    return dataclasses.replace(base, **overrides)  # type: ignore[arg-type]


def _fake_id(i: int) -> str:
    """A UUID-shaped scenario id (AV2 ids are UUIDs)."""
    return f"{i:08x}-0000-4000-8000-{i:012x}"


def _tiny_files(sid: str, k: int) -> dict[str, bytes]:
    """Generated scenario files of distinct sizes (k-dependent), named as AV2 names them."""
    parquet, archive = scenario_filenames(sid)
    return {parquet: b"P" * (TINY_BYTES * (k + 1)), archive: b"{}" + b" " * (TINY_BYTES + k)}


def _sample_files(sid: str) -> dict[str, bytes]:
    """The real AV2 sample's bytes under another id's file names."""
    src = (SAMPLE_DIR / n for n in scenario_filenames(SAMPLE_ID))
    return dict(zip(scenario_filenames(sid), (p.read_bytes() for p in src), strict=True))


def _write_scenario(split_dir: Path, sid: str, files: dict[str, bytes]) -> None:
    (split_dir / sid).mkdir(parents=True)
    for name, blob in files.items():
        (split_dir / sid / name).write_bytes(blob)


def _file_ids(path: Path, sid: str) -> list[tuple[int, int]]:
    """(inode, mtime_ns) of a scenario's two files: changes if a file is fetched again."""
    stats = [(path / sid / n).stat() for n in scenario_filenames(sid)]
    return [(s.st_ino, s.st_mtime_ns) for s in stats]


@pytest.fixture(autouse=True)
def _loopback_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("S3_ENDPOINT_URL", DEAD_ENDPOINT)
    monkeypatch.delenv(download.ENDPOINT_ENV, raising=False)


# ---------------------------------------------------------------------------------------------
# Pure helpers
# ---------------------------------------------------------------------------------------------


def test_summary_line() -> None:
    s = DownloadSummary("val", "local", linked=3, skipped=1, failed=[("x", "missing y")])
    assert s.line() == "val (local): written 0 / linked 3 / skipped 1 / failed 1"
    assert dataclasses.replace(s, removed=2).line().endswith(" / removed 2")
    ignored = dataclasses.replace(s, ignored={"unsafe_key": 2, "bad_size": 1})
    assert ignored.line().endswith(" / ignored 3 listed objects (bad_size: 1, unsafe_key: 2)")


@pytest.mark.parametrize(
    ("param", "env", "expected"),
    [
        ("http://127.0.0.1:1", {"DECAMP_S3_ENDPOINT": "http://127.0.0.1:2"}, "http://127.0.0.1:1"),
        ("", {"DECAMP_S3_ENDPOINT": "http://127.0.0.1:2"}, "http://127.0.0.1:2"),
        ("  ", {}, None),
        ("", {"DECAMP_S3_ENDPOINT": ""}, None),
    ],
    ids=["param-wins", "env", "neither", "empty-env"],
)
def test_resolve_endpoint(param: str, env: dict[str, str], expected: str | None) -> None:
    assert resolve_endpoint(param, env) == expected


@pytest.mark.parametrize(
    ("limit", "expected"), [(0, ["a", "b", "c"]), (2, ["a", "b"]), (9, ["a", "b", "c"])]
)
def test_select_ids_sorted_prefix(limit: int, expected: list[str]) -> None:
    assert select_ids(["c", "a", "b"], limit) == expected


LISTED = f"{BUCKET_URL}/train/"
GOOD = SAMPLE_ID
OTHER = "00000001-0000-4000-8000-000000000001"


def _ndjson(rows: list[dict[str, object]]) -> bytes:
    return "".join(json.dumps(r) + "\n" for r in rows).encode()


def _obj(rel: str, size: object = 10, kind: str = "file") -> dict[str, object]:
    """One s5cmd ``ls --json`` line for the key ``LISTED + rel``."""
    return {"key": f"{LISTED}{rel}", "type": kind, "size": size, "etag": "e"}


def _pair(sid: str, sizes: tuple[object, object] = (10, 5)) -> list[dict[str, object]]:
    return [
        _obj(f"{sid}/{n}", size) for n, size in zip(scenario_filenames(sid), sizes, strict=True)
    ]


def test_parse_listing_keeps_complete_scenarios_only() -> None:
    rows = [
        *_pair(GOOD),
        _obj(f"{GOOD}/deeper/x.json", 3),
        _obj("stray.txt", 4),
        _obj(f"{OTHER}/{scenario_filenames(OTHER)[0]}"),  # its map is not listed
    ]
    out = parse_listing(_ndjson(rows), LISTED)
    assert out.files.rows() == sorted(  # the listed ETag ("e") is kept beside the size
        (GOOD, n, s, "e") for n, s in zip(scenario_filenames(GOOD), (10, 5), strict=True)
    )
    assert out.ids == [GOOD]
    assert out.ignored == {"incomplete_scenario": 1, "wrong_depth": 2}
    assert out.examples["wrong_depth"] == sorted(
        [f"{LISTED}{GOOD}/deeper/x.json", f"{LISTED}stray.txt"]
    )
    empty = parse_listing(b"", LISTED)
    assert (empty.files.height, empty.ignored, empty.ids) == (0, {}, [])


#: (case id, relative key or full key, reason): one hostile object next to a good scenario.
HOSTILE_KEYS = [
    ("dotdot-id", "../scenario_...parquet", IgnoreReason.UNSAFE_KEY),
    ("dot-id", "./scenario_..parquet", IgnoreReason.UNSAFE_KEY),
    ("etc-passwd", "../../etc/passwd", IgnoreReason.UNSAFE_KEY),
    ("good-then-up", f"{GOOD}/../../x", IgnoreReason.UNSAFE_KEY),
    ("good-then-dotdot-file", f"{GOOD}/..", IgnoreReason.UNSAFE_KEY),
    ("url-encoded-dotdot", "%2e%2e/scenario_%2e%2e.parquet", IgnoreReason.UNSAFE_KEY),
    ("url-encoded-slash", f"{GOOD}%2f..%2fx/scenario_x.parquet", IgnoreReason.UNSAFE_KEY),
    ("backslash", f"..\\{GOOD}/scenario_{GOOD}.parquet", IgnoreReason.UNSAFE_KEY),
    ("nul", f"{GOOD}\x00/scenario_{GOOD}.parquet", IgnoreReason.UNSAFE_KEY),
    ("newline", f"{GOOD}/scenario_{GOOD}.parquet\n", IgnoreReason.UNSAFE_KEY),
    ("double-slash", f"{GOOD}//scenario_{GOOD}.parquet", IgnoreReason.UNSAFE_KEY),
    ("absolute", f"/{GOOD}/scenario_{GOOD}.parquet", IgnoreReason.UNSAFE_KEY),
    ("empty-rel", "", IgnoreReason.UNSAFE_KEY),
    ("trailing-slash", f"{GOOD}/", IgnoreReason.UNSAFE_KEY),
    ("top-level-file", f"scenario_{GOOD}.parquet", IgnoreReason.WRONG_DEPTH),
    ("deeper", f"{GOOD}/sub/scenario_{GOOD}.parquet", IgnoreReason.WRONG_DEPTH),
    ("not-a-uuid", "not-a-uuid/scenario_not-a-uuid.parquet", IgnoreReason.NOT_A_SCENARIO_ID),
    (
        "upper-uuid",
        f"{GOOD.upper()}/scenario_{GOOD.upper()}.parquet",
        IgnoreReason.NOT_A_SCENARIO_ID,
    ),
    ("extra-file", f"{GOOD}/extra.txt", IgnoreReason.NOT_A_SCENARIO_FILE),
    ("foreign-file", f"{GOOD}/scenario_{OTHER}.parquet", IgnoreReason.NOT_A_SCENARIO_FILE),
    ("dir-marker", "somewhere/", IgnoreReason.NOT_A_FILE),
]


@pytest.mark.parametrize(
    ("rel", "reason"), [c[1:] for c in HOSTILE_KEYS], ids=[c[0] for c in HOSTILE_KEYS]
)
def test_parse_listing_ignores_a_hostile_key(rel: str, reason: IgnoreReason) -> None:
    kind = "directory" if reason == IgnoreReason.NOT_A_FILE else "file"
    out = parse_listing(_ndjson([*_pair(GOOD), _obj(rel, 7, kind)]), LISTED)
    assert out.ids == [GOOD] and out.files.height == 2
    assert out.ignored == {reason.value: 1}
    (example,) = out.examples[reason.value]
    assert example.isprintable() and "\n" not in example


def test_parse_listing_ignores_keys_outside_the_prefix() -> None:
    rows = [*_pair(GOOD), {"key": f"s3://{BUCKET}/elsewhere/{GOOD}/x", "type": "file", "size": 1}]
    assert parse_listing(_ndjson(rows), LISTED).ignored == {"outside_prefix": 1}


@pytest.mark.parametrize(
    ("sid", "accepted"),
    [
        (SAMPLE_ID, True),  # the real AV2 sample's id
        (str(uuid.uuid5(uuid.NAMESPACE_URL, "decamp")), True),  # the synthetic source's kind
        (_fake_id(7), True),
        ("00000000-0000-0000-0000-000000000000", True),
        (SAMPLE_ID.upper(), False),
        (SAMPLE_ID.replace("-", ""), False),
        (f"{{{SAMPLE_ID}}}", False),
        (f"urn:uuid:{SAMPLE_ID}", False),
        (SAMPLE_ID[:-1], False),
        (SAMPLE_ID + "0", False),
        (SAMPLE_ID[:-1] + "g", False),
        (SAMPLE_ID.replace("-", "_"), False),
        (" " + SAMPLE_ID, False),
        (SAMPLE_ID + " ", False),
        ("0a1e6f0a-1817-4a98-b02e-db8c9327d15\u0661", False),  # an Arabic-Indic digit
        ("..", False),
        (".", False),
        ("", False),
        ("not-a-uuid", False),
    ],
    ids=lambda v: repr(v) if isinstance(v, str) else str(v),
)
def test_parse_listing_accepts_exactly_scenario_ids(sid: str, accepted: bool) -> None:
    out = parse_listing(_ndjson(_pair(sid)), LISTED)
    assert out.ids == ([sid] if accepted else [])
    assert sum(out.ignored.values()) == (0 if accepted else 2)
    assert is_scenario_id(sid) == accepted


@pytest.mark.parametrize(
    ("sizes", "reasons"),
    [
        ((10, -1), {"bad_size": 1, "incomplete_scenario": 1}),
        ((0, 5), {"bad_size": 1, "incomplete_scenario": 1}),
        ((MAX_SCENARIO_FILE_BYTES + 1, 5), {"bad_size": 1, "incomplete_scenario": 1}),
        ((2**62, 2**62), {"bad_size": 2}),
        ((None, 5), {"bad_size": 1, "incomplete_scenario": 1}),
        ((MAX_SCENARIO_FILE_BYTES, 1), {}),
    ],
    ids=["negative", "zero", "over-max", "absurd", "missing", "largest-allowed"],
)
def test_parse_listing_sizes(sizes: tuple[object, object], reasons: dict[str, int]) -> None:
    out = parse_listing(_ndjson(_pair(GOOD, sizes)), LISTED)
    assert out.ignored == reasons
    assert out.ids == ([] if reasons else [GOOD])


def test_parse_listing_duplicate_keys_are_all_ignored() -> None:
    rows = [*_pair(GOOD), _pair(GOOD)[0], *_pair(OTHER)]
    out = parse_listing(_ndjson(rows), LISTED)
    assert out.ids == [OTHER]
    assert out.ignored == {"duplicate_key": 2, "incomplete_scenario": 1}


def test_parse_listing_malformed_lines_are_counted() -> None:
    text = _ndjson(_pair(GOOD)) + b'not json\n[1, 2]\n{"key": 5, "type": "file"}\n'
    text += json.dumps({**_obj("x/y"), "size": "12"}).encode() + b"\n"  # a string size
    text += json.dumps({**_pair(OTHER)[0], "size": 1.5}).encode() + b"\n"
    text += json.dumps(_pair(OTHER)[1]).encode() + b"\n"
    out = parse_listing(text, LISTED)
    assert out.ids == [GOOD]
    assert out.ignored == {
        "bad_size": 1,
        "incomplete_scenario": 1,
        "malformed_entry": 3,
        "not_a_scenario_id": 1,
    }


def _hostile_listing_rows() -> list[dict[str, object]]:
    rows = [*_pair(GOOD), *_pair(OTHER), *_pair(_fake_id(3), (1, 2))]
    return rows + [_obj(rel, 7) for _case, rel, reason in HOSTILE_KEYS if reason != "not_a_file"]


@pytest.mark.parametrize("seed", range(4))
def test_parse_listing_is_independent_of_listing_order(seed: int) -> None:
    rows = _hostile_listing_rows()
    base = parse_listing(_ndjson(rows), LISTED)
    random.Random(seed).shuffle(rows)
    shuffled = parse_listing(_ndjson(rows), LISTED)
    assert shuffled.files.equals(base.files)
    assert (shuffled.ignored, shuffled.examples) == (base.ignored, base.examples)
    assert select_ids(shuffled.ids, 2) == select_ids(base.ids, 2) == sorted(base.ids)[:2]


_SID = "sid"
_PARQUET, _ARCHIVE = scenario_filenames(_SID)


@pytest.mark.parametrize(
    ("files", "sizes", "expected"),
    [
        ({_PARQUET: b"ab", _ARCHIVE: b"{}"}, None, None),
        ({_PARQUET: b"ab", _ARCHIVE: b"{}"}, {_PARQUET: 2, _ARCHIVE: 2}, None),
        ({_PARQUET: b"ab"}, None, f"missing {_ARCHIVE}"),
        ({_ARCHIVE: b"{}"}, None, f"missing {_PARQUET}"),
        ({_PARQUET: b"", _ARCHIVE: b"{}"}, None, f"empty {_PARQUET}"),
        ({_PARQUET: b"ab", _ARCHIVE: b"{}"}, {_PARQUET: 5}, f"{_PARQUET} in"),
    ],
    ids=["complete", "sizes-match", "no-map", "no-parquet", "empty", "size-differs"],
)
def test_verify_scenario_dir(
    tmp_path: Path, files: dict[str, bytes], sizes: dict[str, int] | None, expected: str | None
) -> None:
    _write_scenario(tmp_path, _SID, files)
    reason = verify_scenario_dir(tmp_path / _SID, _SID, sizes)
    if expected is None:
        assert reason is None
    else:
        assert reason is not None and expected in reason


def test_verify_scenario_dir_not_a_dir(tmp_path: Path) -> None:
    reason = verify_scenario_dir(tmp_path / "nope", "nope")
    assert reason is not None and "not a directory" in reason


def test_list_local_scenarios_dirs_only(tmp_path: Path) -> None:
    for name in ("b", "a", ".partial", "c-real"):
        (tmp_path / name).mkdir()
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "z-link").symlink_to(tmp_path / "c-real")
    assert list_local_scenarios(tmp_path) == ["a", "b", "c-real", "z-link"]


# ---------------------------------------------------------------------------------------------
# source=local
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def local_root(tmp_path: Path) -> tuple[Path, list[str]]:
    """An AV2-shaped root: train/ with the real sample under one id plus three tiny ones."""
    root = tmp_path / "av2"
    ids = [_fake_id(i) for i in (7, 3, 5, 1)]  # created out of order on purpose
    _write_scenario(root / "train", ids[0], _sample_files(ids[0]))
    for k, sid in enumerate(ids[1:]):
        _write_scenario(root / "train", sid, _tiny_files(sid, k))
    return root, ids


def test_local_links_not_copies(local_root: tuple[Path, list[str]], tmp_path: Path) -> None:
    root, ids = local_root
    out = tmp_path / "raw" / "train"
    summary = download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert (summary.linked, summary.skipped, summary.failed) == (len(ids), 0, [])
    assert list_local_scenarios(out) == sorted(ids)
    for sid in ids:
        entry = out / sid
        # a real directory of file links: DVC hashes what they point to (a directory link
        # would be recorded as nothing, nfiles: 0)
        assert entry.is_dir() and not entry.is_symlink()
        assert sorted(p.name for p in entry.iterdir()) == sorted(scenario_filenames(sid))
        for name in scenario_filenames(sid):
            assert os.path.islink(entry / name) and os.path.isabs(os.readlink(entry / name))
            assert (entry / name).stat().st_ino == (root / "train" / sid / name).stat().st_ino
        assert verify_scenario_dir(entry, sid) is None
    again = download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert (again.linked, again.skipped, again.removed) == (0, len(ids), 0)


def test_local_limit_is_sorted_prefix_and_prunes(
    local_root: tuple[Path, list[str]], tmp_path: Path
) -> None:
    root, ids = local_root
    out = tmp_path / "raw" / "train"
    first = download_split(_data(source="local", path=str(root), limit=2), "train", out)
    assert first.linked == 2 and list_local_scenarios(out) == sorted(ids)[:2]
    smaller = download_split(_data(source="local", path=str(root), limit=1), "train", out)
    assert (smaller.skipped, smaller.removed) == (1, 1)
    assert list_local_scenarios(out) == sorted(ids)[:1]
    # the pruned link was unlinked, never followed: the user's copy is intact
    assert all(verify_scenario_dir(root / "train" / sid, sid) is None for sid in ids)


def test_local_replaces_stale_links(local_root: tuple[Path, list[str]], tmp_path: Path) -> None:
    root, ids = local_root
    out = tmp_path / "raw" / "train"
    out.mkdir(parents=True)
    elsewhere = tmp_path / "old-root" / "train" / ids[0]
    elsewhere.mkdir(parents=True)
    (out / ids[0]).symlink_to(elsewhere)  # stale: another root
    (out / ids[1]).symlink_to(tmp_path / "gone")  # stale: dangling
    (out / ids[2]).mkdir()  # stale: a real directory with a file link to another root
    (elsewhere / "x").write_text("keep")
    (out / ids[2] / scenario_filenames(ids[2])[0]).symlink_to(elsewhere / "x")
    summary = download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert summary.linked == len(ids)
    for sid in ids:
        assert not (out / sid).is_symlink()
        for name in scenario_filenames(sid):
            assert Path(os.readlink(out / sid / name)) == (root / "train" / sid / name).resolve()
    assert elsewhere.is_dir() and (elsewhere / "x").read_text() == "keep"  # old targets intact


def test_local_scenario_missing_a_file_is_named(
    local_root: tuple[Path, list[str]], tmp_path: Path
) -> None:
    root, ids = local_root
    broken = ids[2]
    (root / "train" / broken / scenario_filenames(broken)[1]).unlink()
    out = tmp_path / "raw" / "train"
    summary = download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert [sid for sid, _ in summary.failed] == [broken]
    assert scenario_filenames(broken)[1] in summary.failed[0][1]
    assert summary.linked == len(ids) - 1
    assert not os.path.lexists(out / broken)


@pytest.mark.parametrize(
    ("make_path", "needle"),
    [
        (lambda root: "", "data.path is empty"),
        (lambda root: str(root / "absent"), "absent"),
        (lambda root: str(root), str(Path("av2") / "val")),  # root exists, no val split
    ],
    ids=["empty", "missing-root", "missing-split"],
)
def test_local_bad_root_raises_naming_path(
    local_root: tuple[Path, list[str]],
    tmp_path: Path,
    make_path: Callable[[Path], str],
    needle: str,
) -> None:
    root, _ = local_root
    with pytest.raises(DownloadError, match=r"data\.path") as info:
        download_split(_data(source="local", path=make_path(root)), "val", tmp_path / "out")
    assert needle in str(info.value)
    assert not (tmp_path / "out").exists()  # nothing written on a bad source


# ---------------------------------------------------------------------------------------------
# source=synthetic (writer replaced by a fake until decamp.data.synthetic lands)
# ---------------------------------------------------------------------------------------------


def test_synthetic_clears_out_dir_and_caps_count(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[tuple[str, int, int]] = []

    def fake_writer(
        split_dir: Path,
        split: str,
        count: int,
        seed: int,
        on_written: Callable[[str], None] | None = None,
        workers: int = 1,
    ) -> list[str]:
        calls.append((split, count, seed))
        ids = [_fake_id(1000 * seed + i) for i in range(count)]
        for k, sid in enumerate(ids):
            _write_scenario(split_dir, sid, _tiny_files(sid, k))
            if on_written is not None:
                on_written(sid)
        return ids

    module = types.ModuleType("decamp.data.synthetic")
    module.write_synthetic_split = fake_writer  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "decamp.data.synthetic", module)
    out = tmp_path / "raw" / "val"
    stale = _fake_id(99)  # a scenario of an earlier run
    _write_scenario(out, stale, _tiny_files(stale, 0))
    summary = download_split(_data(source="synthetic", seed=4), "val", out, progress=False)
    assert calls == [("val", 3, 4)]  # synthetic.val
    assert (summary.written, summary.removed, summary.failed) == (3, 1, [])
    assert list_local_scenarios(out) == [_fake_id(4000 + i) for i in range(3)]
    capped = download_split(_data(source="synthetic", limit=2), "val", out, progress=False)
    assert calls[-1] == ("val", 2, 0) and capped.written == 2
    assert list_local_scenarios(out) == [_fake_id(0), _fake_id(1)]


def test_synthetic_real_writer(tmp_path: Path) -> None:
    pytest.importorskip("decamp.data.synthetic")
    out = tmp_path / "raw" / "test"
    summary = download_split(_data(source="synthetic", limit=2), "test", out, progress=False)
    assert (summary.written, summary.failed) == (2, [])
    ids = list_local_scenarios(out)
    assert len(ids) == 2 and all(verify_scenario_dir(out / sid, sid) is None for sid in ids)


# ---------------------------------------------------------------------------------------------
# source=av2 against moto's S3 server on loopback
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class S3:
    endpoint: str
    client: Any
    #: split -> scenario id -> file name -> bytes uploaded
    uploaded: dict[str, dict[str, dict[str, bytes]]]

    def put(self, split: str, sid: str, files: dict[str, bytes]) -> None:
        for name, blob in files.items():
            key = f"{BUCKET_URL.removeprefix(f's3://{BUCKET}/')}/{split}/{sid}/{name}"
            self.client.put_object(Bucket=BUCKET, Key=key, Body=blob)
        self.uploaded.setdefault(split, {})[sid] = files

    def sizes(self, split: str, sid: str) -> dict[str, int]:
        return {n: len(b) for n, b in self.uploaded[split][sid].items()}


@pytest.fixture(scope="module")
def s3() -> Iterator[S3]:
    """A public-read bucket (like AV2's) on a moto server at 127.0.0.1:<free port>."""
    pytest.importorskip("boto3")
    server_mod = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        endpoint = f"http://{host}:{port}"
        client = public_bucket(endpoint, BUCKET)
        store = S3(endpoint, client, {})
        val = [_fake_id(i) for i in (40, 10, 30, 50)]  # 50: sorts last
        store.put("val", val[0], _sample_files(val[0]))
        for k, sid in enumerate(val[1:3]):
            store.put("val", sid, _tiny_files(sid, k))
        parquet_only = dict(list(_tiny_files(val[3], 0).items())[:1])
        store.put("val", val[3], parquet_only)  # lacks its map json
        for i in range(RESUME_SCENARIOS):
            sid = _fake_id(1000 + i)
            store.put("train", sid, _sample_files(sid) if i < 2 else _tiny_files(sid, i))
        yield store
    finally:
        server.stop()


def test_av2_download_verify_and_rerun(s3: S3, tmp_path: Path) -> None:
    out = tmp_path / "raw" / "val"
    data = _data(endpoint=s3.endpoint)
    summary = download_split(data, "val", out, progress=False)
    ids = sorted(s3.uploaded["val"])
    complete = [sid for sid in ids if len(s3.uploaded["val"][sid]) == len(_tiny_files("x", 0))]
    (lacking,) = sorted(set(ids) - set(complete))
    assert (summary.written, summary.skipped, summary.failed) == (len(complete), 0, [])
    # the scenario lacking its map in the bucket is never fetched: ignored, and counted
    assert summary.ignored == {"incomplete_scenario": 1}
    assert lacking in summary.ignored_examples["incomplete_scenario"][0]
    assert "ignored 1 listed objects (incomplete_scenario: 1)" in summary.line()
    assert list_local_scenarios(out) == complete and not (out / STAGING_DIRNAME).exists()
    for sid in complete:
        for name, blob in s3.uploaded["val"][sid].items():
            assert (out / sid / name).read_bytes() == blob

    before = {sid: _file_ids(out, sid) for sid in complete}
    again = download_split(data, "val", out, progress=False)
    assert (again.written, again.skipped) == (0, len(complete))
    assert {sid: _file_ids(out, sid) for sid in complete} == before

    # a truncated file is fetched again, the untouched ones are not; a scenario the bucket no
    # longer lists is pruned
    victim = complete[1]
    parquet = out / victim / scenario_filenames(victim)[0]
    parquet.write_bytes(parquet.read_bytes()[:-1])
    gone = _fake_id(999)
    _write_scenario(out, gone, _tiny_files(gone, 0))
    third = download_split(data, "val", out, progress=False)
    assert (third.written, third.skipped, third.removed) == (1, len(complete) - 1, 1)
    assert parquet.read_bytes() == s3.uploaded["val"][victim][parquet.name]
    assert _file_ids(out, complete[0]) == before[complete[0]]


def test_av2_limit_and_endpoint_from_env(
    s3: S3, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(download.ENDPOINT_ENV, s3.endpoint)
    out = tmp_path / "raw" / "val"
    summary = download_split(_data(limit=2), "val", out, progress=False)
    assert list_local_scenarios(out) == sorted(s3.uploaded["val"])[:2] and summary.written == 2
    # the param wins over the environment
    monkeypatch.setenv(download.ENDPOINT_ENV, DEAD_ENDPOINT)
    again = download_split(_data(limit=2, endpoint=s3.endpoint), "val", out, progress=False)
    assert again.skipped == 2


def test_av2_replaces_links_of_a_local_run(s3: S3, tmp_path: Path) -> None:
    """Switching local -> av2 must never write through a link into the user's AV2 copy."""
    sid = sorted(s3.uploaded["val"])[0]
    user_copy = tmp_path / "user" / sid
    _write_scenario(user_copy.parent, sid, _tiny_files(sid, 0))
    out = tmp_path / "raw" / "val"
    out.mkdir(parents=True)
    (out / sid).symlink_to(user_copy)
    download_split(_data(endpoint=s3.endpoint, limit=1), "val", out, progress=False)
    assert not (out / sid).is_symlink() and verify_scenario_dir(out / sid, sid) is None
    assert (user_copy / scenario_filenames(sid)[0]).read_bytes() == _tiny_files(sid, 0)[
        scenario_filenames(sid)[0]
    ]


def test_av2_replaces_file_links_of_a_local_run(s3: S3, tmp_path: Path) -> None:
    """The local source's layout (a real <id>/ dir of file links): av2 replaces the links,
    never writes through them into the user's copy."""
    sid = sorted(s3.uploaded["val"])[0]
    user_copy = tmp_path / "user" / sid
    _write_scenario(user_copy.parent, sid, _tiny_files(sid, 0))
    out = tmp_path / "raw" / "val"
    (out / sid).mkdir(parents=True)
    for name in scenario_filenames(sid):
        (out / sid / name).symlink_to(user_copy / name)
    download_split(_data(endpoint=s3.endpoint, limit=1), "val", out, progress=False)
    assert verify_scenario_dir(out / sid, sid, s3.sizes("val", sid), inside=out) is None
    for name in scenario_filenames(sid):
        assert not (out / sid / name).is_symlink()
        assert (out / sid / name).read_bytes() == s3.uploaded["val"][sid][name]
        assert (user_copy / name).read_bytes() == _tiny_files(sid, 0)[name]


def test_av2_failing_s5cmd_raises_with_stderr(s3: S3, tmp_path: Path) -> None:
    data = _data(endpoint=s3.endpoint, bucket="s3://no-such-bucket-decamp/x")
    with pytest.raises(DownloadError, match="s5cmd ls") as info:
        download_split(data, "val", tmp_path / "out", progress=False)
    assert "status code: 404" in str(info.value)  # s5cmd's own stderr


def test_av2_object_vanishing_mid_run_raises_and_keeps_progress(
    s3: S3, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failing ``s5cmd run`` raises with its stderr; files that landed stay for a resume."""
    ids = sorted(s3.uploaded["val"])[:3]
    gone = ids[1]
    gone_key = (
        f"{BUCKET_URL.removeprefix(f's3://{BUCKET}/')}/val/{gone}/{scenario_filenames(gone)[1]}"
    )
    real_list = download.list_bucket

    def list_then_delete(data: DataParams, prefix: str) -> object:
        listing = real_list(data, prefix)
        s3.client.delete_object(Bucket=BUCKET, Key=gone_key)
        return listing

    monkeypatch.setattr(download, "list_bucket", list_then_delete)
    out = tmp_path / "raw" / "val"
    try:
        with pytest.raises(DownloadError, match="s5cmd run failed") as info:
            download_split(_data(endpoint=s3.endpoint, limit=3), "val", out, progress=False)
    finally:
        s3.put("val", gone, s3.uploaded["val"][gone])
    assert "NoSuchKey" in str(info.value)
    for sid in (ids[0], ids[2]):
        assert verify_scenario_dir(out / sid, sid, s3.sizes("val", sid)) is None
    assert not (out / gone / scenario_filenames(gone)[1]).exists()


_RUN_DOWNLOAD = """
import json, sys
from pathlib import Path
from decamp.data.download import download_split
from decamp.params import DataParams, SyntheticSizes
kw = json.loads(sys.argv[1])
kw["synthetic"] = SyntheticSizes(**kw["synthetic"])
download_split(DataParams(**kw), sys.argv[2], Path(sys.argv[3]), progress=False)
"""


def _complete(out: Path, s3: S3, split: str) -> list[str]:
    return [
        sid
        for sid in sorted(s3.uploaded[split])
        if verify_scenario_dir(out / sid, sid, s3.sizes(split, sid)) is None
    ]


def test_av2_resumes_after_kill_without_refetching(s3: S3, tmp_path: Path) -> None:
    out = tmp_path / "raw" / "train"
    data = _data(endpoint=s3.endpoint, download_workers=1)
    proc = subprocess.Popen(
        [sys.executable, "-c", _RUN_DOWNLOAD, json.dumps(dataclasses.asdict(data)), "train", out],
        cwd=REPO,
        start_new_session=True,  # its own process group: the kill takes s5cmd with it
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + KILL_DEADLINE_S
    try:
        while not (out.is_dir() and _complete(out, s3, "train")):
            assert proc.poll() is None, f"download ended before the kill: {proc.stderr!r}"
            assert time.monotonic() < deadline, "no scenario landed in time"
            time.sleep(POLL_S)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert proc.stderr is not None
        proc.stderr.close()
    landed = _complete(out, s3, "train")
    assert 1 <= len(landed) < RESUME_SCENARIOS, "the kill must land midway"
    # nothing under a final name is partial
    for sid in list_local_scenarios(out):
        for name in os.listdir(out / sid):
            assert (out / sid / name).stat().st_size == s3.sizes("train", sid)[name]
    before = {sid: _file_ids(out, sid) for sid in landed}

    summary = download_split(data, "train", out, progress=False)
    assert (summary.skipped, summary.written) == (len(landed), RESUME_SCENARIOS - len(landed))
    assert summary.failed == []
    assert _complete(out, s3, "train") == sorted(s3.uploaded["train"])
    assert {sid: _file_ids(out, sid) for sid in landed} == before
    assert not (out / STAGING_DIRNAME).exists()
    shutil.rmtree(out)


# ---------------------------------------------------------------------------------------------
# A hostile bucket (any S3 server can be data.endpoint): moto on loopback
# ---------------------------------------------------------------------------------------------

HOSTILE_PREFIX = "hostile"  # a bucket URL of its own on the same server: s3://BUCKET/hostile
HOSTILE_URL = f"s3://{BUCKET}/{HOSTILE_PREFIX}"


@dataclasses.dataclass
class Hostile:
    good: dict[str, dict[str, bytes]]  # scenario id -> file name -> bytes
    ignored: dict[str, int]  # what the download must report


@pytest.fixture(scope="module")
def hostile(s3: S3) -> Hostile:
    """``hostile/train/``: good scenarios among keys that try to escape the split dir."""
    good = {_fake_id(i): _tiny_files(_fake_id(i), i) for i in (201, 202)}
    good[_fake_id(200)] = _sample_files(_fake_id(200))
    extra, lacking, empty = _fake_id(203), _fake_id(204), _fake_id(205)
    good[extra] = _tiny_files(extra, 3)
    objects: dict[str, bytes] = {
        f"{sid}/{name}": blob for sid, files in good.items() for name, blob in files.items()
    }
    blob = b"x" * TINY_BYTES
    hostile_keys = {
        # the id ".." with both of "its" files: the bug that removed the parent of out_dir
        "../scenario_...parquet": ("unsafe_key", blob),
        "../log_map_archive_...json": ("unsafe_key", blob),
        "./scenario_..parquet": ("unsafe_key", blob),
        "../../etc/passwd": ("unsafe_key", blob),
        f"{extra}/../../x": ("unsafe_key", blob),
        f"{extra}/../{scenario_filenames(extra)[0]}": ("unsafe_key", blob),
        "%2e%2e/scenario_%2e%2e.parquet": ("unsafe_key", blob),
        "..\\etc/x": ("unsafe_key", blob),
        f"{extra}//{scenario_filenames(extra)[0]}": ("unsafe_key", blob),
        "not-a-uuid/scenario_not-a-uuid.parquet": ("not_a_scenario_id", blob),
        "not-a-uuid/log_map_archive_not-a-uuid.json": ("not_a_scenario_id", blob),
        f"{extra.upper()}/scenario_{extra.upper()}.parquet": ("not_a_scenario_id", blob),
        f"{extra}/extra.txt": ("not_a_scenario_file", blob),
        f"{extra}/deeper/{scenario_filenames(extra)[0]}": ("wrong_depth", blob),
        f"scenario_{extra}.parquet": ("wrong_depth", blob),
        f"{lacking}/{scenario_filenames(lacking)[0]}": ("incomplete_scenario", blob),
        f"{empty}/{scenario_filenames(empty)[0]}": ("bad_size", b""),
        f"{empty}/{scenario_filenames(empty)[1]}": ("incomplete_scenario", blob),
        "a-folder/": ("not_a_file", b""),
    }
    for key, (_reason, body) in hostile_keys.items():
        objects[key] = body
    for key, body in objects.items():
        s3.client.put_object(Bucket=BUCKET, Key=f"{HOSTILE_PREFIX}/train/{key}", Body=body)
    ignored: dict[str, int] = {}
    for reason, _body in hostile_keys.values():
        ignored[reason] = ignored.get(reason, 0) + 1
    return Hostile(good, dict(sorted(ignored.items())))


def _tree(root: Path) -> dict[str, bytes | str]:
    """Every path under root (not following links): file bytes, link targets, dirs."""
    out: dict[str, bytes | str] = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = f"-> {os.readlink(path)}"
        elif path.is_file():
            out[rel] = path.read_bytes()
        else:
            out[rel] = "dir"
    return out


@pytest.fixture
def surroundings(tmp_path: Path) -> tuple[Path, Path]:
    """(tmp_path, out_dir = tmp_path/raw/train), with things around out_dir that must survive:
    a sibling split, sentinel files beside and above it, and a scenario-named dir above."""
    raw = tmp_path / "raw"
    _write_scenario(raw / "val", _fake_id(9), _tiny_files(_fake_id(9), 0))
    (raw / "SENTINEL").write_text("next to out_dir")
    (tmp_path / "SENTINEL").write_text("above out_dir")
    (raw / "x").write_text("the target of train/<id>/../../x")
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc" / "passwd").write_text("root:x:0:0")
    return tmp_path, raw / "train"


def _outside(tmp_path: Path, out: Path) -> dict[str, bytes | str]:
    """The tree around ``out``, less ``out`` and the download's own files beside it (its
    record and the manifest's state)."""
    own = {str(p.relative_to(tmp_path)) for p in (record_path(out), state_path(out))}
    return {
        k: v
        for k, v in _tree(tmp_path).items()
        if not k.startswith(str(out.relative_to(tmp_path))) and k not in own
    }


def test_av2_hostile_listing_fetches_only_good_scenarios(
    s3: S3, hostile: Hostile, surroundings: tuple[Path, Path]
) -> None:
    tmp_path, out = surroundings
    before = _outside(tmp_path, out)
    data = _data(endpoint=s3.endpoint, bucket=HOSTILE_URL)
    summary = download_split(data, "train", out, progress=False)
    assert (summary.written, summary.skipped, summary.failed) == (len(hostile.good), 0, [])
    assert summary.ignored == hostile.ignored
    assert f"ignored {sum(hostile.ignored.values())} listed objects (" in summary.line()
    assert all(len(keys) <= download.IGNORED_EXAMPLES for keys in summary.ignored_examples.values())
    # exactly the good scenarios, byte for byte; nothing else inside out_dir
    assert sorted(os.listdir(out)) == sorted(hostile.good)
    for sid, files in hostile.good.items():
        assert sorted(os.listdir(out / sid)) == sorted(files)
        for name, blob in files.items():
            assert (out / sid / name).read_bytes() == blob
    # and nothing outside out_dir changed
    assert _outside(tmp_path, out) == before

    again = download_split(data, "train", out, progress=False)
    assert (again.written, again.skipped, again.ignored) == (0, len(hostile.good), hostile.ignored)
    assert _outside(tmp_path, out) == before


def test_av2_hostile_listing_with_a_limit(
    s3: S3, hostile: Hostile, surroundings: tuple[Path, Path]
) -> None:
    """Hostile keys never take a place in the ``data.limit`` subset."""
    tmp_path, out = surroundings
    before = _outside(tmp_path, out)
    data = _data(endpoint=s3.endpoint, bucket=HOSTILE_URL, limit=2)
    summary = download_split(data, "train", out, progress=False)
    assert summary.written == 2 and sorted(os.listdir(out)) == sorted(hostile.good)[:2]
    assert _outside(tmp_path, out) == before


def test_av2_limit_is_the_same_in_any_listing_order(
    s3: S3, hostile: Hostile, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_parse = download.parse_listing
    chosen = []
    for seed in range(3):

        def shuffled(ndjson: bytes, prefix: str, seed: int = seed) -> Listing:
            lines = ndjson.splitlines(keepends=True)
            random.Random(seed).shuffle(lines)
            return real_parse(b"".join(lines), prefix)

        monkeypatch.setattr(download, "parse_listing", shuffled)
        out = tmp_path / f"run{seed}" / "train"
        data = _data(endpoint=s3.endpoint, bucket=HOSTILE_URL, limit=3)
        summary = download_split(data, "train", out, progress=False)
        assert summary.ignored == hostile.ignored
        chosen.append(sorted(os.listdir(out)))
    assert chosen == [sorted(hostile.good)[:3]] * 3


@pytest.mark.parametrize(
    ("sid", "name"),
    [
        ("..", "scenario_...parquet"),
        (".", "scenario_..parquet"),
        ("../val", "x"),
        (_fake_id(1), "../../x"),
        (_fake_id(1), "scenario_x.parquet"),
    ],
    ids=["dotdot", "dot", "up-and-over", "name-escapes", "foreign-name"],
)
def test_av2_paths_are_guarded_even_past_a_broken_listing(
    s3: S3,
    surroundings: tuple[Path, Path],
    monkeypatch: pytest.MonkeyPatch,
    sid: str,
    name: str,
) -> None:
    """Were parse_listing ever to let a bad id or name through, the path guards still refuse
    it before anything outside out_dir is touched."""
    tmp_path, out = surroundings
    (out / "kept").mkdir(parents=True)  # refused before anything is pruned
    before = _outside(tmp_path, out)
    other = scenario_filenames(sid)[1] if name != scenario_filenames(sid)[1] else "y"
    files = pl.DataFrame(
        {"id": [sid, sid], "name": sorted([name, other]), "size": [3, 3], "etag": [None, None]},
        schema={"id": pl.String, "name": pl.String, "size": pl.Int64, "etag": pl.String},
    )
    monkeypatch.setattr(download, "list_bucket", lambda data, prefix: Listing(files))
    with pytest.raises(UnsafePathError, match="refusing"):
        download_split(_data(endpoint=s3.endpoint), "train", out, progress=False)
    assert _outside(tmp_path, out) == before
    assert os.listdir(out) == ["kept"]


# ---------------------------------------------------------------------------------------------
# The path guards themselves
# ---------------------------------------------------------------------------------------------


def test_remove_refuses_everything_outside_its_root(tmp_path: Path) -> None:
    root = tmp_path / "raw" / "train"
    (root / "a").mkdir(parents=True)
    (tmp_path / "raw" / "val").mkdir()
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "keep").write_text("k")
    (root / "escape").symlink_to(tmp_path / "outside", target_is_directory=True)
    refused = [
        root,
        root / "..",
        root / ".",
        tmp_path / "raw" / "val",
        root / ".." / "val",
        root / "escape" / "keep",  # through a symlinked parent
        Path("/"),
    ]
    for path in refused:
        with pytest.raises(UnsafePathError):
            download._remove(path, root)
    assert (tmp_path / "raw" / "val").is_dir() and (tmp_path / "outside" / "keep").is_file()
    download._remove(root / "escape", root)  # the link itself is inside: unlinked, not followed
    assert not os.path.lexists(root / "escape") and (tmp_path / "outside" / "keep").is_file()
    download._remove(root / "a", root)
    assert os.listdir(root) == []


@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "../x", "a\\b", "a\x00b", "/etc"])
def test_child_refuses_names_that_are_not_one_plain_entry(tmp_path: Path, name: str) -> None:
    with pytest.raises(UnsafePathError):
        download._child(tmp_path, name)


def test_verify_inside_refuses_symlinks(tmp_path: Path) -> None:
    sid = _fake_id(4)
    real = tmp_path / "elsewhere"
    _write_scenario(real, sid, _tiny_files(sid, 0))
    out = tmp_path / "out"
    out.mkdir()
    (out / sid).symlink_to(real / sid, target_is_directory=True)
    assert verify_scenario_dir(out / sid, sid) is None  # fine for a local link...
    reason = verify_scenario_dir(out / sid, sid, inside=out)  # ...not for a download
    assert reason is not None and "symlink" in reason
    (out / sid).unlink()
    (out / sid).mkdir()
    parquet, archive = scenario_filenames(sid)
    (out / sid / parquet).symlink_to(real / sid / parquet)
    (out / sid / archive).write_bytes((real / sid / archive).read_bytes())
    reason = verify_scenario_dir(out / sid, sid, inside=out)
    assert reason is not None and f"{parquet} in" in reason and "symlink" in reason
    with pytest.raises(UnsafePathError):
        verify_scenario_dir(real / sid, sid, inside=out)


def test_av2_refetches_a_file_that_is_a_symlink(s3: S3, tmp_path: Path) -> None:
    """A planted link under a final name is replaced by a fetched file, never read through."""
    sid = sorted(s3.uploaded["val"])[0]
    out = tmp_path / "raw" / "val"
    download_split(_data(endpoint=s3.endpoint, limit=1), "val", out, progress=False)
    parquet = out / sid / scenario_filenames(sid)[0]
    decoy = tmp_path / "decoy"
    decoy.write_bytes(parquet.read_bytes())  # the right size
    parquet.unlink()
    parquet.symlink_to(decoy)
    summary = download_split(_data(endpoint=s3.endpoint, limit=1), "val", out, progress=False)
    assert summary.written == 1
    assert not parquet.is_symlink() and parquet.read_bytes() == decoy.read_bytes()
    assert decoy.is_file()


# ---------------------------------------------------------------------------------------------
# The download owns only what it writes
# ---------------------------------------------------------------------------------------------


def _snapshot(root: Path) -> dict[str, object]:
    """Every path under ``root``: file bytes, link targets, or "dir"."""
    out: dict[str, object] = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_symlink():
            out[rel] = ("link", os.readlink(path))
        elif path.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = path.read_bytes()
    return out


def _fake_synthetic(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Replace the synthetic writer by one writing tiny files; returns its call counts."""
    calls: list[int] = []

    def writer(split_dir: Path, split: str, count: int, seed: int, **_: object) -> list[str]:
        calls.append(count)
        ids = [_fake_id(i) for i in range(count)]
        for k, sid in enumerate(ids):
            _write_scenario(split_dir, sid, _tiny_files(sid, k))
        return ids

    module = types.ModuleType("decamp.data.synthetic")
    module.write_synthetic_split = writer  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "decamp.data.synthetic", module)
    return calls


_HELD_ID = _fake_id(77)
#: What an output dir may hold that the download did not write (all of it must survive).
FOREIGN: dict[str, dict[str, bytes]] = {
    "git-and-a-document": {".git/HEAD": b"ref: refs/heads/main\n", "thesis.md": b"# draft\n"},
    "a-checkout (--out .)": {"dvc.yaml": b"stages: {}\n", "decamp/cli.py": b"x = 1\n"},
    "a-file-named-by-an-id": {_fake_id(5): b"not a scenario directory"},
    "a-scenario-dir-holding-more": {
        f"{_HELD_ID}/{scenario_filenames(_HELD_ID)[0]}": b"P",
        f"{_HELD_ID}/notes.txt": b"mine",
    },
    "a-dir-inside-a-scenario-dir": {f"{_HELD_ID}/sub/keep.txt": b"mine"},
}


@pytest.mark.parametrize("source", ["synthetic", "local"])
@pytest.mark.parametrize("case", list(FOREIGN))
def test_an_output_dir_holding_foreign_entries_is_refused_untouched(
    case: str,
    source: str,
    local_root: tuple[Path, list[str]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls = _fake_synthetic(monkeypatch)
    out = tmp_path / "out"
    for rel, blob in FOREIGN[case].items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(blob)
    stale = _fake_id(88)  # the download's own, from an earlier run: removable, but not now
    _write_scenario(out, stale, _tiny_files(stale, 0))
    before = _snapshot(out)
    data = _data(source=source, path=str(local_root[0]))
    with pytest.raises(DownloadError, match="did not write") as info:
        download_split(data, "train", out, progress=False)
    assert _snapshot(out) == before  # nothing removed, nothing written
    assert calls == []
    for top in {rel.split("/")[0] for rel in FOREIGN[case]}:
        assert repr(top) in str(info.value)
    assert repr(stale) not in str(info.value)


def test_av2_refuses_foreign_entries_before_fetching(s3: S3, tmp_path: Path) -> None:
    out = tmp_path / "raw" / "val"
    (out / ".git").mkdir(parents=True)
    (out / "thesis.md").write_text("# draft\n")
    before = _snapshot(out)
    with pytest.raises(DownloadError, match="did not write"):
        download_split(_data(endpoint=s3.endpoint), "val", out, progress=False)
    assert _snapshot(out) == before


def test_cli_download_into_a_checkout_fails_and_keeps_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``decamp download --out .`` in a project, and ``--out DIR`` on a DIR with .git/."""
    from typer.testing import CliRunner

    from decamp.cli import app

    _fake_synthetic(monkeypatch)
    project = tmp_path / "project"
    (project / ".git").mkdir(parents=True)
    (project / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    (project / "README.md").write_text("# mine\n")
    before = _snapshot(project)
    monkeypatch.chdir(project)
    params = str(REPO / "params.yaml")
    for out in (".", str(project)):
        done = CliRunner().invoke(
            app, ["download", "--split", "val", "--out", out, "--params", params, "--no-progress"]
        )
        assert done.exit_code == 1, done.output
        assert "did not write" in done.output and "'.git'" in done.output
        assert _snapshot(project) == before


def test_own_leftovers_are_removed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A killed run's partial scenario, temporary names and staging dir, and a stale link,
    are the download's own: removed (the link unlinked, its target kept)."""
    _fake_synthetic(monkeypatch)
    out = tmp_path / "out"
    partial, temp = _fake_id(90), _fake_id(91)
    parquet = scenario_filenames(partial)[0]
    (out / partial).mkdir(parents=True)
    (out / partial / parquet).write_bytes(b"P")  # its map never landed
    (out / temp).mkdir()
    (out / temp / f".{scenario_filenames(temp)[1]}.123.tmp").write_bytes(b"{")
    (out / temp / f".{scenario_filenames(temp)[0]}.tmp-123-0a1b2c3d").write_bytes(b"P")
    (out / STAGING_DIRNAME / partial).mkdir(parents=True)
    user = tmp_path / "user-copy"
    user.mkdir()
    (out / _fake_id(92)).symlink_to(user)
    summary = download_split(_data(source="synthetic"), "val", out, progress=False)
    assert summary.removed == 3 and summary.written == 3
    assert sorted(os.listdir(out)) == [_fake_id(i) for i in range(3)]
    assert user.is_dir()


def test_local_source_inside_the_output_dir_is_refused(
    local_root: tuple[Path, list[str]], tmp_path: Path
) -> None:
    """The prune used to delete such a source and count the dangling links as linked."""
    root, _ = local_root
    out = tmp_path / "raw"
    out.mkdir()
    inside = out / "av2"
    shutil.move(root, inside)
    before = _snapshot(inside)
    with pytest.raises(DownloadError, match="inside the output dir"):
        download_split(_data(source="local", path=str(inside)), "train", out, progress=False)
    assert _snapshot(inside) == before and os.listdir(out) == ["av2"]


def test_output_dir_inside_the_local_source_is_refused(
    local_root: tuple[Path, list[str]], tmp_path: Path
) -> None:
    root, _ = local_root
    before = _snapshot(root)
    for out in (root / "derived" / "train", root / "train" / "raw", root / "train"):
        with pytest.raises(DownloadError, match="inside the local source"):
            download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert _snapshot(root) == before


def test_a_link_that_does_not_resolve_is_failed_not_linked(
    local_root: tuple[Path, list[str]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whatever makes a link dangle (a source changing under the run), the summary never
    counts it as linked."""
    root, ids = local_root
    victim = sorted(ids)[1]
    real = Path.symlink_to

    def link(self: Path, target: str | Path, target_is_directory: bool = False) -> None:
        gone = victim in str(target)
        real(self, f"{target}.vanished" if gone else target, target_is_directory)

    monkeypatch.setattr(Path, "symlink_to", link)
    out = tmp_path / "raw" / "train"
    summary = download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert (summary.linked, [sid for sid, _ in summary.failed]) == (len(ids) - 1, [victim])
    assert "does not resolve" in summary.failed[0][1]
    assert not os.path.lexists(out / victim)
    assert f"linked {len(ids) - 1} / skipped 0 / failed 1" in summary.line()


# ---------------------------------------------------------------------------------------------
# The bucket's ETags, the download record, scopes
# ---------------------------------------------------------------------------------------------


def test_av2_checks_each_fetched_file_against_its_etag_and_seeds_the_state(
    s3: S3, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """moto's ETag of an object is the MD5 of its bytes (S3's, for a single-part upload): a
    file whose bytes do not hash to it is failed, named; the others' MD5s go to the
    manifest's state, so the manifest stage does not read them again."""
    out = tmp_path / "raw" / "train"
    real = download.list_bucket
    victim = sorted(s3.uploaded["train"])[0]
    wrong = "0" * 32

    def lying(data: DataParams, prefix: str) -> Listing:
        listing = real(data, prefix)
        files = listing.files.with_columns(
            pl.when(pl.col("id") == victim).then(pl.lit(wrong)).otherwise("etag").alias("etag")
        )
        return Listing(files, listing.ignored, listing.examples)

    monkeypatch.setattr(download, "list_bucket", lying)
    summary = download_split(_data(endpoint=s3.endpoint), "train", out, progress=False)
    ((sid, reason),) = summary.failed
    assert sid == victim and f"does not match the bucket's ETag {wrong}" in reason
    assert victim not in list_local_scenarios(out)
    state = load_state(out)
    landed = list_local_scenarios(out)
    assert sorted(state) == sorted(f"{s}/{n}" for s in landed for n in scenario_filenames(s))
    for rel, (_stat, md5) in state.items():
        assert md5 == hashlib.md5((out / rel).read_bytes()).hexdigest()
    built = build_manifest(out)
    assert (built.hashed, built.reused) == (0, 2 * len(landed))


@pytest.mark.parametrize(
    ("source", "scope", "works"),
    [
        ("local", "shared", True),
        ("local", "seed", False),
        ("synthetic", "seed", True),
        ("synthetic", "shared", False),
        ("local", "any", True),
        ("synthetic", "any", True),
    ],
)
def test_a_stage_of_the_other_scope_empties_its_dir_and_records_a_placeholder(
    local_root: tuple[Path, list[str]], tmp_path: Path, source: str, scope: str, works: bool
) -> None:
    root, ids = local_root
    out = tmp_path / "raw" / "train"
    data = _data(source=source, path=str(root))
    _write_scenario(out, ids[0], _tiny_files(ids[0], 9))  # an earlier run's scenario
    summary = download_split(data, "train", out, progress=False, scope=scope)
    record = DownloadRecord.read(out)
    left = list_local_scenarios(out)
    assert (summary.placeholder, record.placeholder) == (not works, not works)
    assert (record.source, record.scope, record.split) == (source, scope, "train")
    assert (record.scenarios, record.ids_md5) == (len(left), ids_digest(left))
    if works:
        assert len(left) == (len(ids) if source == "local" else data.synthetic.train)
    else:
        assert left == [] and summary.removed == 1
        assert f"nothing to download in a {scope} stage" in summary.line()
    with pytest.raises(DownloadError, match="scope: expected one of any, seed, shared"):
        download_split(data, "train", out, progress=False, scope="both")
