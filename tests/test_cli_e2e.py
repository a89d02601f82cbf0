"""Every CLI command, end to end, on a few synthetic scenes (tiny model, one epoch)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import polars as pl
import pytest
import torch
import yaml
from typer.testing import CliRunner

from decamp.cli import app
from decamp.eval.report import EVAL_HEADLINE, SINGLE_AGENT_HEADLINE
from tests.conftest import PARAMS_FILE, TINY, tiny_params
from tools.results.__main__ import main as results_main


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("e2e")
    (root / "params.yaml").write_text(yaml.safe_dump(tiny_params()))
    return root


def run(workdir: Path, monkeypatch: pytest.MonkeyPatch, *args: str) -> str:
    monkeypatch.chdir(workdir)
    result = CliRunner().invoke(app, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def test_pipeline_end_to_end(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for split in ("train", "val", "test"):
        out = run(workdir, monkeypatch, "download", "--split", split, "--no-progress")
        assert "written" in out
        run(workdir, monkeypatch, "transform", "--split", split, "--workers", "1", "--no-progress")
    assert len(list((workdir / "data/raw/train").iterdir())) == TINY["data"]["synthetic"]["train"]
    assert (workdir / "data/scenes/test/store.zarr").is_dir()

    out = run(workdir, monkeypatch, "mask")
    assert "masked share" in out
    out = run(workdir, monkeypatch, "pretrain", "--no-progress")
    assert (workdir / "models/pretrain.pt").is_file()
    pre = json.loads((workdir / "metrics/run/pretrain.json").read_text())
    assert set(pre) == {"val", "health"}
    assert {
        "token_std",
        "token_std_ratio",
        "effective_rank",
        "effective_rank_init",
        "agent_token_std",
        "agent_token_std_ratio",
    } == set(pre["health"])
    assert pre["health"]["token_std"] > 0
    run(workdir, monkeypatch, "viz", "reconstruction")
    assert (workdir / "plots/reconstruction.png").stat().st_size > 0

    out = run(workdir, monkeypatch, "finetune", "--init", "pretrained", "--no-progress")
    assert "finetune (pretrained)" in out
    run(workdir, monkeypatch, "finetune", "--init", "scratch", "--no-progress")
    for init in ("pretrained", "scratch"):
        fine = json.loads((workdir / f"metrics/run/finetune-{init}.json").read_text())
        assert set(fine["val"]) == {"loss", "min_fde", "classification"}

    out = run(workdir, monkeypatch, "evaluate")
    metrics = json.loads((workdir / "metrics/run/eval.json").read_text())
    assert set(metrics) == {"pretrained", "scratch", "constant_velocity"}
    assert all(set(m) == set(EVAL_HEADLINE) for m in metrics.values())
    detail = json.loads((workdir / "metrics/run/eval_detail.json").read_text())
    assert detail["constant_velocity"]["num_scenes"] == TINY["data"]["synthetic"]["val"]
    shares = detail["pretrained"]["winner_share"]
    assert len(shares) == yaml.safe_load((workdir / "params.yaml").read_text())["finetune"]["modes"]
    assert sum(shares) == pytest.approx(1.0)
    table = pl.read_parquet(workdir / "metrics/run/eval_scenes.parquet")
    assert table.height == 3 * TINY["data"]["synthetic"]["val"]
    assert (workdir / "plots/run/eval/worlds_pretrained.png").is_file()
    assert (workdir / "plots/run/eval/finetune_curves.png").is_file()

    out = run(workdir, monkeypatch, "submit")
    assert "validated by av2" in out
    sub = pl.read_parquet(workdir / "submission/test.parquet")
    assert sub["scenario_id"].n_unique() == TINY["data"]["synthetic"]["test"]

    # a by-hand run is one seed: summarise it as seed 0, then render the README table
    shutil.copytree(workdir / "metrics/run", workdir / "metrics/seeds/s0")
    out = run(workdir, monkeypatch, "summarize", "-S", "seeds=[0]")
    assert "gain" in out
    readme = workdir / "README.md"
    readme.write_text(
        "# x\n<!-- RESULTS:BEGIN -->\n<!-- RESULTS:END -->\n"
        "<!-- SCORES:BEGIN -->\n<!-- SCORES:END -->\n"
    )
    assert results_main(["--file", str(readme)], root=workdir) == 0  # `make results`
    text = readme.read_text()
    assert "| pretrained |" in text and "Mean ± std over 1 seeds (0)" in text
    assert "| world spread (m) |" in text and text.count("| pretrained |") == 2


def test_single_agent_task_end_to_end(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """finetune.task=single_agent: both inits train, evaluate reports the focal metrics,
    and submit writes the single-agent file (the focal track of every test scenario)."""
    if not (workdir / "models/pretrain.pt").is_file():
        pytest.skip("needs the end-to-end run")
    task = ["-S", "finetune.task=single_agent"]
    models = []
    for init in ("pretrained", "scratch"):
        out = [
            "--out", f"models/sa-{init}.pt", "--checkpoints", f"checkpoints/sa-{init}",
            "--live", f"dvclive/sa-{init}", "--metrics", f"metrics/sa-{init}.json",
        ]  # fmt: skip
        run(workdir, monkeypatch, "finetune", "--init", init, "--no-progress", *out, *task)
        models += ["--model", f"{init}=models/sa-{init}.pt"]
    run(
        workdir, monkeypatch, "evaluate", *models, "--metrics", "metrics/sa-eval.json",
        "--detail", "metrics/sa-detail.json", "--per-scene", "metrics/sa-scenes.parquet",
        "--figures", "plots/sa", *task,
    )  # fmt: skip
    metrics = json.loads((workdir / "metrics/sa-eval.json").read_text())
    assert all(set(m) == set(SINGLE_AGENT_HEADLINE) for m in metrics.values())
    out = run(
        workdir, monkeypatch, "submit", "--model", "models/sa-pretrained.pt",
        "--out", "submission/single-agent.parquet",
    )  # fmt: skip
    assert "validated by av2" in out
    sub = pl.read_parquet(workdir / "submission/single-agent.parquet")
    per_scene = sub.group_by("scenario_id").agg(pl.col("track_id").n_unique())
    assert per_scene.height == TINY["data"]["synthetic"]["test"]
    assert (per_scene["track_id"] == 1).all()


def test_resume_after_a_finished_run_restarts(
    workdir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """DVC re-running a finished stage (e.g. code changed) trains again, it does not resume."""
    if not (workdir / "models/pretrain.pt").is_file():
        pytest.skip("needs the end-to-end run")
    out = run(workdir, monkeypatch, "pretrain", "--no-progress")
    assert "resumed" not in out


@pytest.mark.parametrize(
    "command",
    [
        [
            "bench",
            "loader",
            "data/scenes/train",
            "--repeats",
            "1",
            "--batch-size",
            "4",
            "--workers",
            "0,1",
        ],
        ["bench", "pretrain-step", "data/scenes/train", "--batch-size", "2", "--steps", "1"],
        ["bench", "finetune-step", "data/scenes/train", "--batch-size", "2", "--steps", "1"],
        ["bench", "infer", "data/scenes/val", "--steps", "2"],
    ],
    ids=["loader", "pretrain-step", "finetune-step", "infer"],
)
def test_bench_commands_print_json(
    workdir: Path, monkeypatch: pytest.MonkeyPatch, command: list[str]
) -> None:
    if not (workdir / "data/scenes/train").is_dir():
        pytest.skip("needs the end-to-end run")
    out = run(workdir, monkeypatch, *command)
    result = json.loads(out.strip().splitlines()[-1])
    assert result["benchmark"] == command[1]
    if command[1] == "loader":
        assert set(result["scenes_per_s"]) == {"0", "1"}
        assert all(rate > 0 for rate in result["scenes_per_s"].values())


def test_gpu_smoke_fails_loudly_without_cuda(tmp_path: Path) -> None:
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is visible: make gpu-smoke runs for real")
    result = CliRunner().invoke(app, ["bench", "gpu-smoke", "--work", str(tmp_path / "w")])
    assert result.exit_code == 1
    assert "gpu-smoke needs CUDA" in result.output
    assert not (tmp_path / "w").exists()


def test_missing_inputs_fail_clearly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copy(PARAMS_FILE, tmp_path / "params.yaml")
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["pretrain", "--no-progress"])
    assert result.exit_code == 1
    assert (
        "data/scenes/train not found; run `decamp transform --split train` first" in result.output
    )


def test_a_stage_run_twice_writes_the_same_model_and_metrics(
    workdir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Bit-identical reruns: the same fine-tuning stage (2 torch threads, ``finetune.threads``),
    run twice into fresh directories, writes the same weights and the same metrics file."""
    if not (workdir / "models/pretrain.pt").is_file():
        pytest.skip("needs the end-to-end run")
    outputs = []
    for run_dir in ("again-1", "again-2"):
        run(
            workdir,
            monkeypatch,
            "finetune",
            "--init",
            "pretrained",
            "--no-progress",
            "--checkpoints",
            f"{run_dir}/ckpt",
            "--live",
            f"{run_dir}/live",
            "--out",
            f"{run_dir}/model.pt",
            "--metrics",
            f"{run_dir}/metrics.json",
            "-S",
            "finetune.threads=2",
        )
        outputs.append(workdir / run_dir)
    a, b = (torch.load(d / "model.pt", weights_only=True) for d in outputs)
    assert a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert (outputs[0] / "metrics.json").read_bytes() == (outputs[1] / "metrics.json").read_bytes()


#: Every command that reads a store, each pointed at a damaged copy ("{bad}": of the store
#: it reads, or of the masks) and at outputs under bad-out/, which must never appear.
READERS = {
    "mask": ("train", ["mask", "--scenes", "{bad}", "--out", "bad-out/masks"]),
    "pretrain": (
        "train",
        [
            "pretrain",
            "--scenes",
            "{bad}",
            "--checkpoints",
            "bad-out/ckpt",
            "--live",
            "bad-out/live",
            "--out",
            "bad-out/m.pt",
            "--metrics",
            "bad-out/m.json",
            "--no-progress",
        ],
    ),
    "pretrain-masks": (
        "masks",
        [
            "pretrain",
            "--masks",
            "{bad}",
            "--checkpoints",
            "bad-out/ckpt",
            "--live",
            "bad-out/live",
            "--out",
            "bad-out/m.pt",
            "--metrics",
            "bad-out/m.json",
            "--no-progress",
        ],
    ),
    "finetune": (
        "val",
        [
            "finetune",
            "--init",
            "scratch",
            "--val",
            "{bad}",
            "--checkpoints",
            "bad-out/ckpt",
            "--live",
            "bad-out/live",
            "--out",
            "bad-out/f.pt",
            "--metrics",
            "bad-out/f.json",
            "--no-progress",
        ],
    ),
    "evaluate": (
        "val",
        [
            "evaluate",
            "--scenes",
            "{bad}",
            "--metrics",
            "bad-out/eval.json",
            "--detail",
            "bad-out/detail.json",
            "--per-scene",
            "bad-out/scenes.parquet",
            "--figures",
            "bad-out/figures",
        ],
    ),
    "submit": ("test", ["submit", "--scenes", "{bad}", "--out", "bad-out/submission.parquet"]),
    "viz": ("val", ["viz", "reconstruction", "--scenes", "{bad}", "--out", "bad-out/r.png"]),
}


@pytest.mark.parametrize("command", READERS)
def test_a_damaged_store_fails_every_reading_command_before_it_writes_anything(
    workdir: Path, monkeypatch: pytest.MonkeyPatch, command: str
) -> None:
    """One byte changed in a chunk: the command exits 1 with one line naming the store, the
    array and the chunk, and writes no model, checkpoint, mask, metric or figure."""
    if not (workdir / "models/finetune-pretrained.pt").is_file():
        pytest.skip("needs the end-to-end run")
    what, args = READERS[command]
    source = workdir / ("data/masks/train" if what == "masks" else f"data/scenes/{what}")
    bad = workdir / "bad-in" / command
    shutil.rmtree(bad, ignore_errors=True)
    shutil.copytree(source, bad)
    array = "masks.zarr/history" if what == "masks" else "store.zarr/agents/position"
    chunk = next(p for p in sorted((bad / array).rglob("*")) if p.is_file() and "/c/" in str(p))
    data = bytearray(chunk.read_bytes())
    data[3] ^= 0x5A
    chunk.write_bytes(bytes(data))
    monkeypatch.chdir(workdir)
    argv = [a.replace("{bad}", str(bad.relative_to(workdir))) for a in args]
    result = CliRunner().invoke(app, argv, catch_exceptions=False)
    assert result.exit_code == 1, result.output
    (line,) = result.output.strip().splitlines()
    kind = "mask cache" if what == "masks" else "scene store"
    array_name = "history" if what == "masks" else "agents/position"
    assert line.startswith(f"decamp: error: {kind} {bad.relative_to(workdir)}: ")
    assert f"array {array_name}, chunk 0 (rows" in line and "the store is corrupt" in line
    assert not (workdir / "bad-out").exists()
