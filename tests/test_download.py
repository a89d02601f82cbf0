"""Download stage: local links, a mocked synthetic writer, and the av2 source through s5cmd
against a real S3 server (moto) on loopback, including a resume after a kill.

Nothing here addresses anything but 127.0.0.1: every s5cmd call gets the loopback endpoint,
and ``S3_ENDPOINT_URL`` (s5cmd's own fallback) points at a closed loopback port as a guard.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from decamp.constants import scenario_filenames
from decamp.data import download
from decamp.data.download import (
    STAGING_DIRNAME,
    DownloadError,
    DownloadSummary,
    download_split,
    list_local_scenarios,
    parse_listing,
    resolve_endpoint,
    select_ids,
    verify_scenario_dir,
)
from decamp.params import DataParams, SyntheticSizes
from tests.conftest import REPO, SAMPLE_DIR, SAMPLE_ID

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


def test_parse_listing_keeps_scenario_files_only() -> None:
    prefix = f"{BUCKET_URL}/train/"
    rows = [
        {"key": f"{prefix}id0/scenario_id0.parquet", "type": "file", "size": 10, "etag": "e"},
        {"key": f"{prefix}id0/deeper/x.json", "type": "file", "size": 3},
        {"key": f"{prefix}stray.txt", "type": "file", "size": 4},
    ]
    out = parse_listing("".join(json.dumps(r) + "\n" for r in rows).encode(), prefix)
    assert out.rows() == [("id0", "scenario_id0.parquet", 10)]
    assert parse_listing(b"", prefix).height == 0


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
        link = out / sid
        assert os.path.islink(link) and os.path.isabs(os.readlink(link))
        for name in scenario_filenames(sid):
            assert (link / name).stat().st_ino == (root / "train" / sid / name).stat().st_ino
        assert verify_scenario_dir(link, sid) is None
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
    summary = download_split(_data(source="local", path=str(root)), "train", out, progress=False)
    assert summary.linked == len(ids)
    for sid in ids:
        assert Path(os.readlink(out / sid)) == (root / "train" / sid).resolve()
    assert elsewhere.is_dir()  # replaced link's old target untouched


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
    ) -> list[str]:
        calls.append((split, count, seed))
        ids = [f"{split}-{seed}-{i}" for i in range(count)]
        for k, sid in enumerate(ids):
            _write_scenario(split_dir, sid, _tiny_files(sid, k))
            if on_written is not None:
                on_written(sid)
        return ids

    module = types.ModuleType("decamp.data.synthetic")
    module.write_synthetic_split = fake_writer  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "decamp.data.synthetic", module)
    out = tmp_path / "raw" / "val"
    _write_scenario(out, "stale", _tiny_files("stale", 0))
    summary = download_split(_data(source="synthetic", seed=4), "val", out, progress=False)
    assert calls == [("val", 3, 4)]  # synthetic.val
    assert (summary.written, summary.removed, summary.failed) == (3, 1, [])
    assert list_local_scenarios(out) == ["val-4-0", "val-4-1", "val-4-2"]
    capped = download_split(_data(source="synthetic", limit=2), "val", out, progress=False)
    assert calls[-1] == ("val", 2, 0) and capped.written == 2
    assert list_local_scenarios(out) == ["val-0-0", "val-0-1"]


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
    boto3 = pytest.importorskip("boto3")
    server_mod = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        endpoint = f"http://{host}:{port}"
        client = boto3.client(
            "s3",
            endpoint_url=endpoint,
            region_name="us-east-1",
            aws_access_key_id="testing",  # moto's dummy credentials, for the uploader only
            aws_secret_access_key="testing",
        )
        client.create_bucket(Bucket=BUCKET)
        public = {
            "Version": "2012-10-17",
            "Statement": [
                {
                    "Effect": "Allow",
                    "Principal": "*",
                    "Action": ["s3:GetObject", "s3:ListBucket"],
                    "Resource": [f"arn:aws:s3:::{BUCKET}", f"arn:aws:s3:::{BUCKET}/*"],
                }
            ],
        }
        client.put_bucket_policy(Bucket=BUCKET, Policy=json.dumps(public))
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
    assert (summary.written, summary.skipped) == (len(complete), 0)
    assert [sid for sid, _ in summary.failed] == [lacking]
    assert scenario_filenames(lacking)[1] in summary.failed[0][1]
    assert list_local_scenarios(out) == complete and not (out / STAGING_DIRNAME).exists()
    for sid in complete:
        for name, blob in s3.uploaded["val"][sid].items():
            assert (out / sid / name).read_bytes() == blob

    before = {sid: _file_ids(out, sid) for sid in complete}
    again = download_split(data, "val", out, progress=False)
    assert (again.written, again.skipped) == (0, len(complete))
    assert {sid: _file_ids(out, sid) for sid in complete} == before

    # a truncated file is fetched again, the untouched ones are not; strays are pruned
    victim = complete[1]
    parquet = out / victim / scenario_filenames(victim)[0]
    parquet.write_bytes(parquet.read_bytes()[:-1])
    (out / "stray-dir").mkdir()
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
