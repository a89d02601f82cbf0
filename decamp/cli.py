"""The ``decamp`` command line: one thin command per pipeline stage.

Every command reads its defaults from ``params.yaml`` (``--params FILE``) and takes
``-S key=value`` overrides with the spelling of ``dvc exp run -S``. Params are validated
before anything is written; a bad one is a one-line error and exit code 2.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, NoReturn

import typer

from decamp.choices import DataScope, StepKind
from decamp.constants import SPLITS
from decamp.params import DEFAULT_PARAMS_FILE, Params, ParamsError, load_params

#: Set before torch (and so MKL and OpenMP) loads, which no import above does: the libraries
#: may otherwise use fewer threads than asked on a loaded machine. (CUDA runs are not asked to
#: be deterministic, :mod:`decamp.train.loop`, so cuBLAS keeps its own workspace.) A value the
#: user set is kept.
DETERMINISM_ENV = {
    "MKL_DYNAMIC": "FALSE",
    "OMP_DYNAMIC": "FALSE",
}
for _key, _value in DETERMINISM_ENV.items():
    os.environ.setdefault(_key, _value)

app = typer.Typer(
    name="decamp",
    help="DECAMP pre-training and multi-world motion forecasting on Argoverse 2.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks; each prints one JSON object.", no_args_is_help=True)
viz_app = typer.Typer(help="Figures (PNG).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(viz_app, name="viz")

ParamsOpt = Annotated[
    Path, typer.Option("--params", help="params file (defaults of every option)", show_default=True)
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("-S", "--set", help="override a param: -S mask.history=0.5 (repeatable)"),
]
SplitOpt = Annotated[str, typer.Option("--split", help=f"one of {', '.join(SPLITS)}")]
ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="progress bars")]
ScopeOpt = Annotated[
    DataScope,
    typer.Option(
        help="dvc.yaml's stages: seed (per seed: a synthetic source) or shared (seed-free: a "
        "real data set, stored once); the other scope's stage writes a placeholder. any: always"
    ),
]


def fail(message: str, code: int = 1) -> NoReturn:
    """Print a one-line error and exit."""
    typer.echo(f"decamp: error: {message}", err=True)
    raise typer.Exit(code)


#: The params a run's seed sets (``--seed``): data, masks and both trainings vary together.
SEEDED_PARAMS = ("data.seed", "mask.seed", "pretrain.seed", "finetune.seed")

SeedOpt = Annotated[
    int | None,
    typer.Option(
        "--seed",
        min=0,
        help=f"set {', '.join(SEEDED_PARAMS)} at once (the DAG's per-seed runs); before -S",
    ),
]


def resolve(params_file: Path, overrides: list[str] | None, seed: int | None = None) -> Params:
    """Read and validate params; exit 2 with a one-line message when they are bad.

    ``seed`` sets every key of :data:`SEEDED_PARAMS` first; ``-S`` overrides come after it.
    """
    seeded = [] if seed is None else [f"{key}={seed}" for key in SEEDED_PARAMS]
    try:
        return load_params(params_file, [*seeded, *(overrides or [])])
    except ParamsError as exc:
        fail(str(exc), code=2)


def _one_line(exc: BaseException) -> str:
    """The message of a store error as one line (a loader worker's re-raised error holds its
    traceback: its last line is the original message)."""
    lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    last = lines[-1] if lines else type(exc).__name__
    name = f"{type(exc).__module__}.{type(exc).__name__}: "
    return last.removeprefix(name)


def verify_inputs(scenes: Sequence[Path | None] = (), masks: Sequence[Path] = ()) -> None:
    """Check every byte of the stores a command reads before it writes anything
    (:meth:`decamp.data.store.SceneStore.verify`); exit 1 with a one-line error naming the
    store, array and chunk of a damaged one, or saying what to re-run for an outdated one."""
    from decamp.data.checksums import StoreCorruptError, StoreFormatError
    from decamp.data.masking import MaskStore
    from decamp.data.store import SceneStore

    try:
        for path in scenes:
            if path is not None:
                SceneStore(path).verify()
        for path in masks:
            MaskStore(path).verify()
    except (StoreCorruptError, StoreFormatError, FileNotFoundError) as exc:
        fail(_one_line(exc))


@contextmanager
def store_errors() -> Iterator[None]:
    """A store found damaged while a command runs (after :func:`verify_inputs`: bytes that
    changed under it) ends the command with its one-line error."""
    from decamp.data.checksums import StoreCorruptError, StoreFormatError

    try:
        yield
    except (StoreCorruptError, StoreFormatError) as exc:
        fail(_one_line(exc))


def check_split(split: str) -> str:
    if split not in SPLITS:
        fail(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}", code=2)
    return split


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@app.command()
def download(
    split: SplitOpt,
    out: Annotated[Path | None, typer.Option(help="output dir [data/raw/<split>]")] = None,
    workers: Annotated[
        int, typer.Option(help="processes generating synthetic scenarios; 0 = all cores")
    ] = 0,
    seed: SeedOpt = None,
    scope: ScopeOpt = DataScope.ANY,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
    progress: ProgressOpt = True,
) -> None:
    """Fetch one split's scenarios (data.source: synthetic, local AV2 copy, or the AV2 bucket),
    and record what is there (<out>.download.json)."""
    p = resolve(params, set_, seed)
    check_split(split)
    from decamp.data.download import DownloadError, download_split

    out_dir = out or Path("data/raw") / split
    try:
        summary = download_split(
            p.data,
            split,
            out_dir,
            progress=progress,
            workers=workers or default_workers(),
            scope=scope,
        )
    except DownloadError as exc:
        fail(str(exc))
    typer.echo(summary.line())
    if summary.failed:
        for scenario_id, reason in summary.failed[:20]:
            typer.echo(f"  failed {scenario_id}: {reason}", err=True)
        fail(f"{len(summary.failed)} scenarios of {split} failed to download")


@app.command()
def manifest(
    raw: Annotated[Path, typer.Option(help="raw split dir, as its download left it")],
    out: Annotated[Path | None, typer.Option(help="manifest file [<raw>.manifest.tsv]")] = None,
) -> None:
    """Fingerprint a raw split (every file's name, size and MD5) into the small file DVC
    tracks instead of the files; re-hashes only files whose stat changed."""
    from decamp.data.manifest import ManifestError, build_manifest

    try:
        summary = build_manifest(raw, out)
    except ManifestError as exc:
        fail(str(exc))
    typer.echo(summary.line())


@app.command()
def transform(
    split: SplitOpt,
    raw: Annotated[Path | None, typer.Option(help="raw split dir [data/raw/<split>]")] = None,
    out: Annotated[Path | None, typer.Option(help="scene store dir [data/scenes/<split>]")] = None,
    workers: Annotated[int, typer.Option(help="processes; 0 = all cores")] = 0,
    strict: Annotated[bool, typer.Option(help="fail on the first bad scenario")] = False,
    scope: ScopeOpt = DataScope.ANY,
    shared: Annotated[
        Path | None, typer.Option(help="the shared store a per-seed stage points at (--scope seed)")
    ] = None,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
    progress: ProgressOpt = True,
) -> None:
    """Ego-centric transform (Algorithm 1) of one split into a Zarr scene store."""
    p = resolve(params, set_)
    check_split(split)
    if workers < 0:
        fail("--workers: expected 0 (all cores) or a positive count", code=2)
    from decamp.choices import works_in
    from decamp.data.checksums import StoreCorruptError, StoreFormatError
    from decamp.data.transform import (
        TransformError,
        WorkerDiedError,
        scoped_store,
        transform_with_params,
    )

    if not works_in(p.data.source, scope):
        try:
            line = scoped_store(
                out or Path("data/scenes") / split,
                scope=scope,
                source=p.data.source,
                split=split,
                shared=shared,
            )
        except (FileNotFoundError, StoreCorruptError, StoreFormatError) as exc:
            fail(_one_line(exc))
        typer.echo(line)
        return
    try:
        summary = transform_with_params(
            raw or Path("data/raw") / split,
            out or Path("data/scenes") / split,
            p.transform,
            split=split,
            workers=workers or default_workers(),
            strict=strict,
            progress=progress,
        )
    except (TransformError, WorkerDiedError, FileNotFoundError) as exc:
        fail(str(exc))
    typer.echo(summary.line())


@app.command()
def mask(
    scenes: Annotated[Path, typer.Option(help="scene store dir")] = Path("data/scenes/train"),
    out: Annotated[Path, typer.Option(help="mask cache dir")] = Path("data/masks/train"),
    seed: SeedOpt = None,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Pre-compute the temporal random masks of pre-training (mask.views views per token)."""
    p = resolve(params, set_, seed)
    from decamp.data.masking import build_mask_cache

    if not scenes.is_dir():
        fail(f"scene store {scenes} not found; run `decamp transform --split train` first")
    verify_inputs([scenes])
    with store_errors():
        summary = build_mask_cache(scenes, out, p.mask)
    typer.echo(summary.line())


DeviceOpt = Annotated[str, typer.Option(help="auto (CUDA when present), cpu, cuda or cuda:N")]
#: Environment variable of ``--restart``, so ``DECAMP_RESTART=1 dvc repro`` starts over too.
RESTART_ENV = "DECAMP_RESTART"
RestartOpt = Annotated[
    bool,
    typer.Option(
        "--restart/--resume",
        envvar=RESTART_ENV,
        help="delete the stage's checkpoint and train from scratch (default: resume it)",
    ),
]


@app.command()
def pretrain(
    scenes: Annotated[Path, typer.Option(help="train scene store")] = Path("data/scenes/train"),
    masks: Annotated[Path, typer.Option(help="mask cache")] = Path("data/masks/train"),
    val: Annotated[Path, typer.Option(help="val scene store ('' = no validation)")] = Path(
        "data/scenes/val"
    ),
    checkpoints: Annotated[Path, typer.Option(help="checkpoint dir")] = Path(
        "checkpoints/pretrain"
    ),
    live: Annotated[Path, typer.Option(help="dvclive dir")] = Path("dvclive/pretrain"),
    out: Annotated[Path, typer.Option(help="model file")] = Path("models/pretrain.pt"),
    metrics: Annotated[Path, typer.Option(help="headline metrics JSON")] = Path(
        "metrics/run/pretrain.json"
    ),
    device: DeviceOpt = "auto",
    restart: RestartOpt = False,
    seed: SeedOpt = None,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
    progress: ProgressOpt = True,
) -> None:
    """DECAMP pre-training; resumes from the last checkpoint after a crash (torchrun-ready)."""
    p = resolve(params, set_, seed)
    from decamp.train.checkpoint import CheckpointError
    from decamp.train.tasks import StagePaths, run_pretrain

    for path, stage in ((scenes, "transform --split train"), (masks, "mask")):
        if not path.is_dir():
            fail(f"{path} not found; run `decamp {stage}` first")
    paths = StagePaths(scenes, _optional_dir(val), checkpoints, live, out, masks, metrics)
    verify_inputs([scenes, paths.val_scenes], [masks])
    try:
        with store_errors():
            result = run_pretrain(p, paths, device=device, progress=progress, restart=restart)
    except CheckpointError as exc:
        fail(str(exc))
    _echo_main(_fit_line("pretrain", result))


@app.command()
def finetune(
    init: Annotated[
        str, typer.Option(help="pretrained or scratch (random encoder)")
    ] = "pretrained",
    pretrained: Annotated[Path, typer.Option(help="pre-trained model file")] = Path(
        "models/pretrain.pt"
    ),
    scenes: Annotated[Path, typer.Option(help="train scene store")] = Path("data/scenes/train"),
    val: Annotated[Path, typer.Option(help="val scene store ('' = no validation)")] = Path(
        "data/scenes/val"
    ),
    checkpoints: Annotated[Path | None, typer.Option(help="[checkpoints/finetune-<init>]")] = None,
    live: Annotated[Path | None, typer.Option(help="dvclive dir [dvclive/finetune-<init>]")] = None,
    out: Annotated[Path | None, typer.Option(help="model file [models/finetune-<init>.pt]")] = None,
    metrics: Annotated[
        Path | None, typer.Option(help="headline metrics JSON [metrics/run/finetune-<init>.json]")
    ] = None,
    device: DeviceOpt = "auto",
    restart: RestartOpt = False,
    seed: SeedOpt = None,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
    progress: ProgressOpt = True,
) -> None:
    """Multi-world fine-tuning from the pre-trained encoder, or from scratch (the baseline)."""
    p = resolve(params, set_, seed)
    if init not in ("pretrained", "scratch"):
        fail(f"--init: expected pretrained or scratch, got {init!r}", code=2)
    from decamp.train.checkpoint import CheckpointError
    from decamp.train.tasks import InitError, StagePaths, run_finetune

    if not scenes.is_dir():
        fail(f"{scenes} not found; run `decamp transform --split train` first")
    source = pretrained if init == "pretrained" else None
    if source is not None and not source.is_file():
        fail(f"{source} not found; run `decamp pretrain` first (or --init scratch)")
    paths = StagePaths(
        scenes,
        _optional_dir(val),
        checkpoints or Path(f"checkpoints/finetune-{init}"),
        live or Path(f"dvclive/finetune-{init}"),
        out or Path(f"models/finetune-{init}.pt"),
        metrics=metrics or Path(f"metrics/run/finetune-{init}.json"),
    )
    verify_inputs([scenes, paths.val_scenes])
    try:
        with store_errors():
            result = run_finetune(
                p, paths, source, device=device, progress=progress, restart=restart
            )
    except (InitError, CheckpointError) as exc:
        fail(str(exc))
    _echo_main(_fit_line(f"finetune ({init})", result))


ModelsOpt = Annotated[
    list[str] | None,
    typer.Option("--model", help="NAME=FILE of a fine-tuned model (repeatable)"),
]


def _named_paths(items: list[str] | None, defaults: dict[str, Path], what: str) -> dict[str, Path]:
    if not items:
        return defaults
    named: dict[str, Path] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            fail(f"--{what}: expected NAME=PATH, got {item!r}", code=2)
        named[name] = Path(path)
    return named


DEFAULT_MODELS = {
    "pretrained": Path("models/finetune-pretrained.pt"),
    "scratch": Path("models/finetune-scratch.pt"),
}


@app.command()
def evaluate(
    scenes: Annotated[Path, typer.Option(help="val scene store")] = Path("data/scenes/val"),
    model: ModelsOpt = None,
    live: Annotated[
        list[str] | None, typer.Option(help="NAME=DVCLIVE_DIR of fine-tuning runs, for curves")
    ] = None,
    metrics: Annotated[Path, typer.Option(help="headline metrics JSON")] = Path(
        "metrics/run/eval.json"
    ),
    detail: Annotated[Path, typer.Option(help="every metric, and the winner histograms")] = Path(
        "metrics/run/eval_detail.json"
    ),
    per_scene: Annotated[Path, typer.Option(help="per-scene Parquet")] = Path(
        "metrics/run/eval_scenes.parquet"
    ),
    figures: Annotated[Path, typer.Option(help="figure dir")] = Path("plots/run/eval"),
    device: DeviceOpt = "auto",
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Metrics of every model and constant velocity on the val split, plus figures."""
    p = resolve(params, set_)
    models = _named_paths(model, DEFAULT_MODELS, "model")
    for path in [scenes, *models.values()]:
        if not path.exists():
            fail(f"{path} not found; run the stages before evaluate (dvc repro)")
    from decamp.eval.report import write_evaluation
    from decamp.train.checkpoint import CheckpointError

    _eval_threads(p)
    lives = _named_paths(live, {name: Path(f"dvclive/finetune-{name}") for name in models}, "live")
    verify_inputs([scenes])
    try:
        with store_errors():
            summary = write_evaluation(
                p,
                scenes,
                models,
                lives,
                metrics_path=metrics,
                detail_path=detail,
                per_scene_path=per_scene,
                figure_dir=figures,
                device=device,
            )
    except CheckpointError as exc:
        fail(str(exc))
    typer.echo(summary)


@app.command()
def preset(
    name: Annotated[str, typer.Argument(help="the preset (paper)")] = "paper",
    write: Annotated[
        Path | None,
        typer.Option(help="rewrite this params file with the preset applied (comments kept)"),
    ] = None,
) -> None:
    """Print a preset's params overrides as `-S 'key=value'` arguments (for dvc exp run), or
    write them into a params file (--write params.yaml)."""
    from decamp.presets import shell_args, write_preset

    try:
        if write is None:
            typer.echo(shell_args(name))
        else:
            write_preset(name, write)
            typer.echo(f"wrote preset {name} into {write}")
    except ParamsError as exc:
        fail(str(exc), code=2)


@app.command()
def summarize(
    root: Annotated[Path, typer.Option(help="dir of the per-seed dirs s<seed>/")] = Path(
        "metrics/seeds"
    ),
    out: Annotated[Path, typer.Option(help="where eval.json, eval_detail.json go")] = Path(
        "metrics"
    ),
    pretrain: Annotated[bool, typer.Option(help="also average the seeds' pretrain.json")] = True,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Mean ± std over ``seeds`` of the per-seed evaluations (``<root>/s<seed>/``)."""
    p = resolve(params, set_)
    from decamp.eval.summary import GAIN, STD, summarize_dirs

    dirs = {seed: root / f"s{seed}" for seed in p.seeds}
    try:
        metrics = summarize_dirs(dirs, out, pretrain=pretrain)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    first = next(iter(metrics[STD][next(iter(metrics[STD]))]))
    parts = [
        f"{m} {v[first]:.3f} ± {metrics[STD][m][first]:.3f}"
        for m, v in metrics.items()
        if m not in (STD, GAIN) and v[first] is not None
    ]
    gain = metrics.get(GAIN)
    if gain:
        parts.append(f"gain {gain[first]:+.1f}% (worst seed {gain[f'{first}_worst_seed']:+.1f}%)")
    typer.echo(f"summarize ({len(dirs)} seeds, {first}): " + "; ".join(parts))


@app.command()
def submit(
    scenes: Annotated[Path, typer.Option(help="test scene store")] = Path("data/scenes/test"),
    raw: Annotated[Path, typer.Option(help="raw test split (expected tracks)")] = Path(
        "data/raw/test"
    ),
    model: Annotated[Path, typer.Option(help="fine-tuned model file")] = Path(
        "models/finetune-pretrained.pt"
    ),
    out: Annotated[Path, typer.Option(help="submission parquet")] = Path("submission/test.parquet"),
    device: DeviceOpt = "auto",
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Write an AV2 multi-agent submission (city coordinates), validated by av2 before it lands."""
    p = resolve(params, set_)
    for path in (scenes, raw, model):
        if not path.exists():
            fail(f"{path} not found; run the stages before submit (dvc repro)")
    from decamp.eval.run import make_submission
    from decamp.eval.submission import SubmissionError
    from decamp.train.checkpoint import CheckpointError

    _eval_threads(p)
    verify_inputs([scenes])
    try:
        with store_errors():
            path, count, rows = make_submission(
                scenes,
                raw,
                model,
                out,
                batch_size=p.eval.batch_size,
                device=device,
                probabilities=p.eval.probabilities,
            )
    except SubmissionError as exc:
        fail(f"submission rejected: {exc}")
    except CheckpointError as exc:
        fail(str(exc))
    typer.echo(f"submit: {count} scenarios, {rows} rows -> {path} (validated by av2)")


@app.command()
def predict(
    scenario: Annotated[
        str,
        typer.Option(help="a raw AV2 scenario directory (<id>/), or a scenario id of --store"),
    ],
    out: Annotated[
        list[Path],
        typer.Option(
            help=".png: the K worlds over the lanes; .parquet: one row per (world, track), "
            "city coordinates (repeatable)"
        ),
    ],
    model: Annotated[Path, typer.Option(help="fine-tuned model file")] = Path(
        "models/s0/finetune-pretrained.pt"
    ),
    store: Annotated[Path, typer.Option(help="scene store a scenario id is looked up in")] = Path(
        "data/s0/scenes/val"
    ),
    agents: Annotated[
        str,
        typer.Option(
            help="the Parquet's tracks: scored (SCORED ∪ FOCAL, as submitted; a single-agent "
            "model's focal track) or all (every track the model forecasts)"
        ),
    ] = "scored",
    device: DeviceOpt = "cpu",
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Forecast one scenario: its K worlds, with their probabilities, as a figure and/or a
    Parquet of city coordinates. The model's own stored params transform a raw scenario."""
    p = resolve(params, set_)
    from decamp.distributed import DistributedError
    from decamp.predict import AgentRows, PredictError, load_predictor, output_kind, write_outputs
    from decamp.train.checkpoint import CheckpointError

    if agents not in set(AgentRows):
        fail(f"--agents: expected one of {', '.join(AgentRows)}, got {agents!r}", code=2)
    try:
        for path in out:
            output_kind(path)
    except PredictError as exc:
        fail(f"--out: {exc}", code=2)
    _eval_threads(p)
    try:
        pred = load_predictor(model, device).predict(scenario, store)
        written = write_outputs(pred, out, AgentRows(agents))
    except (PredictError, CheckpointError, DistributedError) as exc:
        fail(str(exc))
    worlds = ", ".join(f"{pred.probability[k]:.2f}" for k in pred.order)
    typer.echo(
        f"predict: scenario {pred.scenario_id} ({pred.city}), {pred.modes} worlds "
        f"(p = {worlds}), {int(pred.scored.sum())} scored of {pred.track_id.shape[0]} tracks "
        f"-> {', '.join(str(w) for w in written)}"
    )


@viz_app.command("reconstruction")
def viz_reconstruction(
    model: Annotated[Path, typer.Option(help="pre-training model file")] = Path(
        "models/pretrain.pt"
    ),
    scenes: Annotated[Path, typer.Option(help="scene store")] = Path("data/scenes/val"),
    out: Annotated[Path, typer.Option(help="PNG")] = Path("plots/reconstruction.png"),
    count: Annotated[int, typer.Option(help="scenes")] = 4,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Original / masked / reconstructed trajectories and lanes (the paper's Fig. 4)."""
    p = resolve(params, set_)
    for path in (model, scenes):
        if not path.exists():
            fail(f"{path} not found")
    from decamp.eval.report import reconstruction_figure
    from decamp.train.checkpoint import CheckpointError

    _eval_threads(p)
    verify_inputs([scenes])
    try:
        with store_errors():
            figure = reconstruction_figure(p, model, scenes, out, count)
    except CheckpointError as exc:
        fail(str(exc))
    typer.echo(f"wrote {figure}")


ThreadsOpt = Annotated[int, typer.Option(help="torch / BLAS threads")]
RepeatsOpt = Annotated[int, typer.Option(help="repeats (the median is reported)")]
BenchDeviceOpt = Annotated[str, typer.Option(help="cpu or cuda")]


def _emit(result: dict[str, object]) -> None:
    import json

    typer.echo(json.dumps(result, default=str))


@bench_app.command("transform")
def bench_transform_cmd(
    raw_split_dir: Annotated[Path, typer.Argument(help="a raw split dir (scenarios to replicate)")],
    sizes: Annotated[
        str, typer.Option(help="two scene counts N1,N2 (marginal = Δt/ΔN)")
    ] = "1024,4096",
    repeats: RepeatsOpt = 3,
    threads: ThreadsOpt = 1,
) -> None:
    """Marginal ms/scene of the transform (write included), peak RSS, KB/scene on disk."""
    from decamp.bench.transform import bench_transform

    counts = [int(x) for x in sizes.split(",") if x.strip()]
    if len(counts) != 2 or not 0 < counts[0] < counts[1]:
        fail(f"--sizes: expected two counts N1,N2 with 0 < N1 < N2, got {sizes!r}", code=2)
    _emit(
        bench_transform(
            raw_split_dir, sizes=(counts[0], counts[1]), repeats=repeats, threads=threads
        )
    )


@bench_app.command("loader")
def bench_loader_cmd(
    store: Annotated[Path, typer.Argument(help="a scene store dir")],
    batch_size: Annotated[int, typer.Option(help="scenes per batch")] = 32,
    masks: Annotated[Path | None, typer.Option(help="mask cache to gather too")] = None,
    workers: Annotated[str, typer.Option(help="loader worker counts to measure")] = "0,1,2",
    repeats: RepeatsOpt = 3,
    threads: ThreadsOpt = 1,
) -> None:
    """Scenes/s of training batches (shuffled, bucketed, persistent workers) per worker count."""
    from decamp.bench.loader import bench_loader

    try:
        counts = [int(x) for x in workers.split(",") if x.strip()]
    except ValueError:
        counts = []
    if not counts or min(counts) < 0:
        fail(f"--workers: expected counts >= 0 like 0,1,2, got {workers!r}", code=2)
    _emit(bench_loader(store, batch_size, repeats, threads, masks, counts))


#: The preset the model benchmarks run under: the paper's sizes and settings.
BENCH_PRESET = "paper"


def bench_params(params_file: Path, overrides: list[str] | None) -> Params:
    """``params_file`` with :data:`BENCH_PRESET` applied, then ``-S`` overrides; exit 2 when
    they are bad."""
    from decamp.presets import preset_params

    try:
        return preset_params(BENCH_PRESET, params_file, overrides or [])
    except ParamsError as exc:
        fail(str(exc), code=2)


def _register_train_step(kind: StepKind, what: str) -> None:
    """``decamp bench <kind>-step``: one command per training stage, same options."""

    def command(
        store: Annotated[Path, typer.Argument(help="a scene store dir")],
        batch_size: Annotated[int, typer.Option()] = 32,
        threads: ThreadsOpt = 1,
        steps: Annotated[int, typer.Option(help="timed steps after warm-up")] = 10,
        device: BenchDeviceOpt = "cpu",
        params: ParamsOpt = DEFAULT_PARAMS_FILE,
        set_: SetOpt = None,
    ) -> None:
        from decamp.bench.model import bench_train_step

        p = bench_params(params, set_)
        _emit(bench_train_step(store, kind, p, batch_size, threads, steps, device=device))

    command.__doc__ = (
        f"Forward + backward + AdamW of the paper-sized {what} (samples/s); the params "
        "file with the paper preset applied (then -S) sets the model, lr and loss."
    )
    bench_app.command(f"{kind}-step")(command)


_register_train_step(StepKind.PRETRAIN, "pre-training model")
_register_train_step(StepKind.FINETUNE, "multi-world model")


@bench_app.command("gpu-smoke")
def bench_gpu_smoke_cmd(
    work: Annotated[
        Path, typer.Option(help="a new or empty dir, or one gpu-smoke made (it is wiped)")
    ] = Path("gpu-smoke"),
    cpu_ranks: Annotated[
        int, typer.Option(help="a dry run on this many CPU Gloo ranks (0: the visible GPUs)")
    ] = 0,
    warmup_steps: Annotated[int, typer.Option(help="steps left out of the throughput")] = 20,
    timed_steps: Annotated[int, typer.Option(help="steps the throughput times, at least")] = 100,
    val_scenes: Annotated[int, typer.Option(help="synthetic val scenes")] = 256,
    timeout_s: Annotated[float, typer.Option(help="the most each stage may take")] = 900.0,
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """The paper-sized path on the visible GPUs in minutes: steady-state steps/s on 1 GPU
    and on all of them (the scaling efficiency), a kill and a resume, fine-tuning, GPU
    evaluation; one JSON line. Fails at once without CUDA (unless --cpu-ranks)."""
    from decamp.bench.gpu import GpuSmokeError, SmokePlan, gpu_smoke

    if min(warmup_steps, timed_steps, cpu_ranks) < 0 or val_scenes < 1:
        fail("--warmup-steps, --timed-steps, --cpu-ranks must be >= 0, --val-scenes >= 1", code=2)
    try:
        import torch

        ranks = cpu_ranks or (torch.cuda.device_count() if torch.cuda.is_available() else 0)
        plan = SmokePlan(
            work=work,
            params_file=params,
            ranks=max(ranks, 1),
            cpu=cpu_ranks > 0,
            extra=tuple(set_ or ()),
            warmup_steps=warmup_steps,
            timed_steps=timed_steps,
            val_scenes=val_scenes,
            timeout_s=timeout_s,
        )
        _emit(gpu_smoke(plan))
    except GpuSmokeError as exc:
        fail(str(exc))


@bench_app.command("infer")
def bench_infer_cmd(
    store: Annotated[Path, typer.Argument(help="a scene store dir")],
    threads: ThreadsOpt = 1,
    steps: Annotated[int, typer.Option(help="timed forwards after warm-up")] = 20,
    device: BenchDeviceOpt = "cpu",
    params: ParamsOpt = DEFAULT_PARAMS_FILE,
    set_: SetOpt = None,
) -> None:
    """Latency of one-scene inference of the paper-sized multi-world model; the params file
    with the paper preset applied (then -S) sets the model."""
    from decamp.bench.model import bench_infer

    _emit(bench_infer(store, bench_params(params, set_), threads, steps, device=device))


def _optional_dir(path: Path) -> Path | None:
    if str(path) in ("", "."):
        return None
    if not path.is_dir():
        fail(f"{path} not found (pass --val '' to train without validation)")
    return path


def _eval_threads(p: Params) -> None:
    """torch's intra-op threads for inference: ``eval.threads`` (fixed, so the bits repeat)."""
    import torch

    torch.set_num_threads(p.eval.threads)


def _echo_main(line: str) -> None:
    """Print on rank 0 only (every rank of a torchrun job runs the command)."""
    if os.environ.get("RANK", "0") == "0":
        typer.echo(line)


def _fit_line(stage: str, result: object) -> str:
    from decamp.train.loop import FitResult

    assert isinstance(result, FitResult)
    resumed = f", resumed from epoch {result.resumed_from}" if result.resumed_from else ""
    return (
        f"{stage}: {result.epochs_done} epochs, {result.global_step} steps{resumed}; "
        f"best {result.best_metric} {result.best_value:.4f} (epoch {result.best_epoch}); "
        f"wrote {result.final_path}"
    )


def main() -> None:  # pragma: no cover - console entry
    app(prog_name="decamp")


if __name__ == "__main__":  # pragma: no cover
    main()
