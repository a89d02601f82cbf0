"""Scale simulation of the data stages through DVC (issues 10 and 33). Run by hand, never a test.

A scratch git + DVC repo per size under ``--root`` (default /work/scale) holds a copy of this
repo's pipeline (decamp/, stages/, dvc.yaml, params.yaml, .dvcignore, .gitignore) with
``seeds: [0]`` and ``data.synthetic.train`` = N. Every ``decamp`` command DVC runs goes through a
shim on PATH that wraps it in ``/usr/bin/time -v`` (wall time, peak RSS of the command itself) and
runs the scratch repo's own copy of the code (``python -m decamp`` from the repo root), so an edit
of /work/main during a long run changes nothing. Everything runs under the caller's niceness
(start it with ``nice -n 15``).

    python benchmarks/scale_dvc.py setup N          # scratch repo for N train scenes
    python benchmarks/scale_dvc.py sync N           # copy decamp/, stages/ again (code change)
    python benchmarks/scale_dvc.py repro N STAGE... # timed `dvc repro STAGE...`, per command too
    python benchmarks/scale_dvc.py measure N        # du, dvc status (warm / cold state), lock
    python benchmarks/scale_dvc.py cache-types N    # commit / checkout / disk per cache.type

The data stages of one seed: ``repro N download@0-train transform@0-train mask@0`` (DVC runs
the manifest and the seed-free placeholder stages they need); run it a second time for the
cost of a repro with nothing to do (the manifest stage stats every raw file, re-hashes none).

Each command appends one JSON object to ``<root>/n<N>/results.jsonl`` and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
COPIED = ("decamp", "stages", "dvc.yaml", "params.yaml", ".dvcignore", ".gitignore")
VENV_BIN = Path(sys.executable).parent
STATUS_REPEATS = 3
CACHE_TYPES = ("copy", "hardlink", "symlink", "reflink")
SHIM = """#!/bin/bash
# decamp under /usr/bin/time -v, from the scratch repo's own copy of the code
log="${DECAMP_TIME_LOG:?}"
mkdir -p "$log"
exec /usr/bin/time -v -o "$log/$(date +%s%N)-$1.txt" python -m decamp "$@"
"""


def _env(root: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{root / 'bin'}{os.pathsep}{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env.update(GIT_AUTHOR_NAME="s", GIT_AUTHOR_EMAIL="s@s", GIT_COMMITTER_NAME="s")
    env.update(GIT_COMMITTER_EMAIL="s@s", DVC_NO_ANALYTICS="1")
    env.pop("PYTHONPATH", None)
    return env


#: Peak RSS (MB, VmHWM) of the last command :func:`_run` ran, that process alone (not its
#: children: for ``dvc repro`` DVC's own memory, without the stage commands').
LAST_PEAK_RSS_MB: list[float] = [0.0]
#: CPU seconds (user + sys) of the last command :func:`_run` ran and everything it waited for.
LAST_CPU_S: list[float] = [0.0]


def _vm_hwm_kb(pid: int) -> int:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    m = re.search(r"VmHWM:\s+(\d+) kB", text)
    return int(m.group(1)) if m else 0


def _run(cwd: Path, root: Path, *args: str, check: bool = True, **extra: str) -> tuple[float, str]:
    env = _env(root)
    env.update(extra)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(args, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
        peak = 0
        while proc.poll() is None:  # VmHWM only grows: the last reading before exit is the peak
            peak = max(peak, _vm_hwm_kb(proc.pid))
            time.sleep(0.2)
        dt = time.perf_counter() - t0
        out.seek(0)
        text = out.read()
    LAST_PEAK_RSS_MB[0] = peak / 1024
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    LAST_CPU_S[0] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed:\n{text[-6000:]}")
    return dt, text


def _copy_code(repo: Path, names: tuple[str, ...] = COPIED) -> None:
    for name in names:
        src, dst = REPO / name, repo / name
        if src.is_dir():
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, dst)


def setup(root: Path, n: int) -> dict[str, Any]:
    work = root / f"n{n}"
    repo = work / "repo"
    if repo.exists():
        raise SystemExit(f"{repo} exists; remove it first")
    repo.mkdir(parents=True)
    (root / "bin").mkdir(parents=True, exist_ok=True)
    shim = root / "bin" / "decamp"
    shim.write_text(SHIM)
    shim.chmod(0o755)
    _copy_code(repo)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["seeds"] = [0]
    params["data"]["synthetic"]["train"] = n
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    _run(repo, root, "git", "init", "-q")
    _run(repo, root, "dvc", "init", "-q")
    _run(repo, root, "git", "add", "-A")
    _run(repo, root, "git", "commit", "-qm", "pipeline")
    return {"setup": n, "repo": str(repo)}


def _time_file(path: Path) -> dict[str, Any]:
    text = path.read_text()

    def field(label: str) -> str:
        m = re.search(rf"{re.escape(label)}: (.+)", text)
        return m.group(1).strip() if m else ""

    wall = field("Elapsed (wall clock) time (h:mm:ss or m:ss)")
    parts = [float(x) for x in wall.split(":")] if wall else [0.0]
    seconds = 0.0
    for p in parts:
        seconds = seconds * 60 + p
    cmd = field("Command being timed").strip('"')
    return {
        "command": cmd,
        "wall_s": seconds,
        "user_s": float(field("User time (seconds)") or 0),
        "sys_s": float(field("System time (seconds)") or 0),
        "peak_rss_mb": int(field("Maximum resident set size (kbytes)") or 0) / 1024,
        "exit": int(field("Exit status") or 0),
    }


def repro(root: Path, n: int, stages: list[str]) -> dict[str, Any]:
    repo = root / f"n{n}" / "repo"
    log = root / f"n{n}" / f"time-{time.strftime('%H%M%S')}"
    t0 = time.time()
    dt, out = _run(repo, root, "dvc", "repro", *stages, DECAMP_TIME_LOG=str(log))
    files = sorted(log.glob("*.txt")) if log.exists() else []
    commands = [_time_file(p) for p in files]
    cmd_s = sum(c["wall_s"] for c in commands)
    return {
        "repro": stages,
        "n": n,
        "dvc_repro_wall_s": dt,
        "dvc_repro_cpu_s": LAST_CPU_S[0],
        "commands_wall_s": cmd_s,
        "dvc_overhead_s": dt - cmd_s,
        "dvc_gaps_s": _gaps(t0, dt, files, commands),
        "dvc_peak_rss_mb": LAST_PEAK_RSS_MB[0],
        "commands": commands,
        "dvc_output_tail": out[-600:],
    }


def _gaps(
    t0: float, total: float, files: list[Path], commands: list[dict[str, Any]]
) -> list[float]:
    """DVC's own time before the first command, between commands and after the last (s): the
    time file of a command is named by its start (ns since the epoch)."""
    starts = [int(p.name.split("-", 1)[0]) / 1e9 for p in files]
    edges = [t0] + [x for s, c in zip(starts, commands, strict=True) for x in (s, s + c["wall_s"])]
    edges.append(t0 + total)
    return [round(b - a, 2) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _du_kb(*paths: Path) -> int:
    """Disk used by ``paths`` together (a hard-linked file counted once)."""
    existing = [str(p) for p in paths if p.exists() or p.is_symlink()]
    if not existing:
        return 0
    out = subprocess.run(["du", "-sck", *existing], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1].split()[0])


def _count_files(path: Path) -> int:
    if not path.exists():
        return 0
    return sum(len(files) for _, _, files in os.walk(path))


def _lock_summary(repo: Path) -> dict[str, Any]:
    lock_path = repo / "dvc.lock"
    if not lock_path.exists():
        return {}
    lock = yaml.safe_load(lock_path.read_text())
    out: dict[str, Any] = {"dvc_lock_bytes": lock_path.stat().st_size}
    for stage, body in lock.get("stages", {}).items():
        for kind in ("deps", "outs"):
            for entry in body.get(kind, []):
                if entry["path"].startswith("data/"):
                    key = f"{stage}:{kind}:{entry['path']}"
                    out[key] = {k: entry.get(k) for k in ("nfiles", "size")}
    return out


def _disk(repo: Path) -> dict[str, Any]:
    data = repo / "data" / "s0"
    parts = {
        "raw_train": data / "raw" / "train",
        "raw_train_manifest": data / "raw" / "train.manifest.tsv",
        "scenes_train": data / "scenes" / "train",
        "masks": data / "masks",
    }
    result: dict[str, Any] = {f"{k}_kb": _du_kb(p) for k, p in parts.items()}
    result.update({f"{k}_files": _count_files(p) for k, p in parts.items()})
    result["dvc_cache_kb"] = _du_kb(repo / ".dvc" / "cache")
    result["dvc_cache_files"] = _count_files(repo / ".dvc" / "cache")
    result["dvc_tmp_kb"] = _du_kb(repo / ".dvc" / "tmp")
    # together: a file hard-linked between the workspace and the cache is counted once
    result["data_plus_cache_kb"] = _du_kb(repo / "data", repo / ".dvc" / "cache")
    return result


def _status_times(
    repo: Path, root: Path, repeats: int = STATUS_REPEATS, cpu: list[float] | None = None
) -> tuple[list[float], str]:
    """Wall seconds of ``repeats`` runs of ``dvc status`` (their CPU seconds into ``cpu``)."""
    times, out = [], ""
    for _ in range(repeats):
        dt, out = _run(repo, root, "dvc", "status")
        times.append(dt)
        if cpu is not None:
            cpu.append(LAST_CPU_S[0])
    return times, out


def measure(root: Path, n: int) -> dict[str, Any]:
    repo = root / f"n{n}" / "repo"
    warm_cpu: list[float] = []
    warm, out = _status_times(repo, root, cpu=warm_cpu)
    status_rss = LAST_PEAK_RSS_MB[0]
    # cold: without DVC's state db (hash cache by inode/mtime), as on a fresh clone
    state = [p for p in (repo / ".dvc" / "tmp").glob("*") if p.name.startswith(("hashes", "btime"))]
    for p in state:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    cold, _ = _run(repo, root, "dvc", "status")
    cold_cpu = LAST_CPU_S[0]
    warm_after, _ = _status_times(repo, root, 1)
    return {
        "measure": n,
        "dvc_status_warm_s": statistics.median(warm),
        "dvc_status_warm_runs": warm,
        "dvc_status_warm_cpu_s": statistics.median(warm_cpu),
        "dvc_status_warm_cpu_runs": warm_cpu,
        "dvc_status_cold_cpu_s": cold_cpu,
        "dvc_status_peak_rss_mb": status_rss,
        "dvc_status_cold_s": cold,
        "dvc_status_after_cold_s": warm_after[0],
        "status_output": out.strip()[-300:],
        "disk": _disk(repo),
        "lock": _lock_summary(repo),
    }


def cache_types(root: Path, n: int) -> dict[str, Any]:
    """Per cache.type: commit the scene store and masks into an empty cache, check the store out
    again from the cache, and the disk of workspace + cache together."""
    repo = root / f"n{n}" / "repo"
    stages = ["transform@0-train", "mask@0"]
    rows: dict[str, Any] = {}
    saved = repo / ".dvc" / "cache.saved"
    if not saved.exists():
        os.replace(repo / ".dvc" / "cache", saved)  # keep the real one aside
    try:
        for kind in CACHE_TYPES:
            shutil.rmtree(repo / ".dvc" / "cache", ignore_errors=True)
            _run(repo, root, "dvc", "config", "--local", "cache.type", kind)
            dt, out = _run(repo, root, "dvc", "commit", "-f", *stages, check=False)
            ok = "ERROR" not in out
            row: dict[str, Any] = {"commit_s": dt, "ok": ok}
            if ok:
                row["data_plus_cache_kb"] = _du_kb(repo / "data", repo / ".dvc" / "cache")
                row["cache_kb"] = _du_kb(repo / ".dvc" / "cache")
                shutil.rmtree(repo / "data" / "s0" / "scenes" / "train")
                row["checkout_s"], _ = _run(repo, root, "dvc", "checkout", "transform@0-train")
                row["status_s"], _ = _run(repo, root, "dvc", "status")
            else:
                row["error"] = out.strip().splitlines()[-1][-300:]
            rows[kind] = row
    finally:
        _run(repo, root, "dvc", "config", "--local", "--unset", "cache.type", check=False)
        shutil.rmtree(repo / ".dvc" / "cache", ignore_errors=True)
        os.replace(saved, repo / ".dvc" / "cache")
        # back to real copies in the workspace (a later repro removes and rewrites them anyway)
        shutil.rmtree(repo / "data" / "s0" / "scenes" / "train", ignore_errors=True)
        shutil.rmtree(repo / "data" / "s0" / "masks", ignore_errors=True)
        _run(repo, root, "dvc", "checkout", *stages)
    return {"cache_types": n, "types": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action")
    parser.add_argument("n", type=int)
    parser.add_argument("stages", nargs="*")
    parser.add_argument("--root", type=Path, default=Path("/work/scale"))
    ns = parser.parse_args()
    root: Path = ns.root
    if ns.action == "setup":
        result = setup(root, ns.n)
    elif ns.action == "sync":
        _copy_code(root / f"n{ns.n}" / "repo", ("decamp", "stages"))
        result = {"sync": ns.n}
    elif ns.action == "repro":
        result = repro(root, ns.n, ns.stages)
    elif ns.action == "measure":
        result = measure(root, ns.n)
    elif ns.action == "cache-types":
        result = cache_types(root, ns.n)
    else:
        raise SystemExit(f"unknown action {ns.action!r}")
    result["time"] = time.strftime("%Y-%m-%d %H:%M:%S")
    result["loadavg"] = os.getloadavg()
    line = json.dumps(result)
    work = root / f"n{ns.n}"
    work.mkdir(parents=True, exist_ok=True)
    with (work / "results.jsonl").open("a") as f:
        f.write(line + "\n")
    print(line)


if __name__ == "__main__":
    main()
