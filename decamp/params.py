"""One typed view of ``params.yaml``.

``params.yaml`` is the single place where defaults live; this module only declares each
key's type and allowed range, reads the file, applies ``-S key=value`` overrides (the
spelling of ``dvc exp run -S``) and validates everything before any stage writes anything.

A bad key or value raises :class:`ParamsError` with a one-line message naming the key and
what is allowed; the CLI turns it into exit code 2. Numbers are checked by the same rules
wherever params come from (``params.yaml``, ``-S``, or a model file through
:func:`from_stored`): floats are finite (NaN and infinities pass no range check, so they are
refused first), every seed (each ``*.seed`` and ``seeds``) lies in [0, 2**32), and the
model's estimated size (:func:`estimated_parameters`) is at most
:data:`MAX_MODEL_PARAMETERS`, checked before any weight is built.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, TypeVar

import yaml

from decamp.choices import (
    AgentSet,
    BatchScope,
    CalibrationScenes,
    DataSource,
    MaskSpan,
    OffsetBase,
    Precision,
    Probabilities,
    ScoreCalibration,
    ScoreInput,
    ScoreNorm,
    ScoreTarget,
    TargetNorm,
    Task,
    Winner,
)

DEFAULT_PARAMS_FILE = Path("params.yaml")
#: Largest seed: numpy's and torch's seeding take [0, 2**32).
MAX_SEED = 2**32 - 1
#: Largest model a params file or a model file may describe, in parameters estimated from
#: ``model.*`` (:func:`estimated_parameters`) before any weight is built: 1e9 is 4 GB of
#: float32 weights (16 GB with AdamW's state), ~400x the paper's model (D=128: ~2.5M).
MAX_MODEL_PARAMETERS = 1_000_000_000


class ParamsError(ValueError):
    """A params file or override that does not fit the schema."""


def _rng(
    lo: float | None = None, hi: float | None = None, *, lo_open: bool = False
) -> dict[str, Any]:
    """Field metadata: inclusive range [lo, hi] (lo exclusive when ``lo_open``)."""
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


def _choice(choices: type[StrEnum]) -> dict[str, Any]:
    """Field metadata: one of the values of ``choices`` (an enum of :mod:`decamp.choices`)."""
    return {"choices": tuple(member.value for member in choices), "enum": choices}


def _seed() -> dict[str, Any]:
    """Field metadata of a seed: an integer in [0, :data:`MAX_SEED`]."""
    return _rng(0, MAX_SEED)


@dataclass(frozen=True)
class SyntheticSizes:
    """Number of synthetic scenarios written per split."""

    train: int = field(metadata=_rng(0))
    val: int = field(metadata=_rng(0))
    test: int = field(metadata=_rng(0))


@dataclass(frozen=True)
class DataParams:
    """Where scenarios come from (``decamp download``)."""

    source: str = field(metadata=_choice(DataSource))
    #: local: an AV2 motion-forecasting root holding <split>/<scenario_id>/.
    path: str = field()
    #: 0 = every scenario; otherwise a deterministic subset of this many per split.
    limit: int = field(metadata=_rng(0))
    seed: int = field(metadata=_seed())
    synthetic: SyntheticSizes = field()
    #: av2: the bucket prefix holding <split>/<scenario_id>/.
    bucket: str = field()
    #: av2: an S3 endpoint URL; empty = AWS (or $DECAMP_S3_ENDPOINT when set).
    endpoint: str = field()
    #: av2: parallel s5cmd workers.
    download_workers: int = field(metadata=_rng(1, 1024))


@dataclass(frozen=True)
class TransformParams:
    """Ego-centric transform (Algorithm 1) and agent/lane selection."""

    radius: float = field(metadata=_rng(0.0, lo_open=True))
    lane_points: int = field(metadata=_rng(2, 1000))
    drop_offroad: bool = field()
    offroad_distance: float = field(metadata=_rng(0.0, lo_open=True))
    #: scenes per zarr chunk of the scenes store (rows are chunked to match on average).
    chunk_scenes: int = field(metadata=_rng(1))
    #: scenes per shard file, in chunks (zarr v3 sharding).
    shard_chunks: int = field(metadata=_rng(1))
    #: bounded ingest (decamp.data.av2io.IngestLimits): a scenario past one of these, read
    #: from the file's metadata / size before it is decoded, is a ``too_large`` reject.
    max_track_rows: int = field(metadata=_rng(1))
    max_track_bytes: int = field(metadata=_rng(1))
    max_map_bytes: int = field(metadata=_rng(1))


@dataclass(frozen=True)
class MaskParams:
    """Temporal random masking of pre-training (the masking cache)."""

    history: float = field(metadata=_rng(0.0, 1.0, lo_open=True))
    future: float = field(metadata=_rng(0.0, 1.0, lo_open=True))
    lane: float = field(metadata=_rng(0.0, 1.0, lo_open=True))
    views: int = field(metadata=_rng(1, 1000))
    seed: int = field(metadata=_seed())
    #: placement of a token's masked steps: uniform among its valid steps (``random``, the
    #: paper), one run of consecutive valid steps (``block``, span masking), or the whole
    #: token with probability = its ratio (``token``, Forecast-MAE).
    span: str = field(metadata=_choice(MaskSpan))


@dataclass(frozen=True)
class ModelParams:
    """Sizes of the DECAMP model (paper: D=128, depths 4/2/4/2, dropout 0.1)."""

    dim: int = field(metadata=_rng(8, 4096))
    heads: int = field(metadata=_rng(1, 64))
    encoder_depth: int = field(metadata=_rng(1, 64))
    regressor_depth: int = field(metadata=_rng(1, 64))
    spatial_decoder_depth: int = field(metadata=_rng(1, 64))
    motion_decoder_depth: int = field(metadata=_rng(1, 64))
    dropout: float = field(metadata=_rng(0.0, 0.9))
    mlp_ratio: float = field(metadata=_rng(1.0, 16.0))


@dataclass(frozen=True)
class TrainParams:
    """Optimisation of one training stage (shared by pre-training and fine-tuning)."""

    epochs: int = field(metadata=_rng(1))
    #: scenes per rank (``batch_scope=rank``: the global batch is batch_size x ranks) or per
    #: step over every rank (``batch_scope=global``: shared out, ranks differ by <= 1 scene).
    batch_size: int = field(metadata=_rng(1))
    #: what batch_size counts: ``rank`` (adding GPUs adds throughput) or ``global`` (the same
    #: steps at any rank count, for bit-for-bit comparisons across GPU counts).
    batch_scope: str = field(metadata=_choice(BatchScope))
    lr: float = field(metadata=_rng(0.0, lo_open=True))
    weight_decay: float = field(metadata=_rng(0.0))
    warmup_epochs: float = field(metadata=_rng(0.0))
    min_lr_ratio: float = field(metadata=_rng(0.0, 1.0))
    grad_clip: float = field(metadata=_rng(0.0))
    #: loader processes per rank (0: batches are built in the training process). The
    #: batches and their order do not depend on it.
    num_workers: int = field(metadata=_rng(0, 256))
    #: hand over pinned batches, copied to the GPU without blocking (CUDA only).
    pin_memory: bool = field()
    #: windows each loader worker builds ahead (DataLoader's prefetch_factor).
    prefetch: int = field(metadata=_rng(1, 64))
    #: ``fp32``, or ``bf16`` autocast (the embedders' first layers and the regression heads
    #: stay fp32: they read and write metres).
    precision: str = field(metadata=_choice(Precision))
    seed: int = field(metadata=_seed())
    #: validate every this many epochs (and always after the last one).
    val_every: int = field(metadata=_rng(1))
    #: read the losses off the device every this many steps (a host sync on a GPU); the
    #: dvclive series get one row per read, the mean of its steps.
    log_every: int = field(metadata=_rng(1))
    #: torch intra-op threads per node, split evenly over the node's ranks (at least one
    #: each). Fixed, not "all cores": a float sum's order depends on the thread count, so a
    #: fixed count computes the same bits on any machine of the same CPU type.
    threads: int = field(metadata=_rng(1, 256))
    #: ``torch.compile`` the training step's loss function (forward and backward), its
    #: batches padded to bucketed shapes (decamp/model/shapes.py): for GPU nodes, where an
    #: eager step is bound by its operator calls; CPU runs keep eager (docs/gpu.md).
    compile: bool = field()
    #: seconds any collective may wait for the other ranks before it fails the run (a rank
    #: that raises ends the job at once; this bounds a rank that hangs or a lost node).
    collective_timeout_s: int = field(metadata=_rng(1, 86_400))


@dataclass(frozen=True)
class PretrainParams(TrainParams):
    """Pre-training objective ``alpha * L_a + L_s + L_m`` and its switches (Table IV)."""

    alpha: float = field(metadata=_rng(0.0))
    alignment: bool = field()
    spatial: bool = field()
    motion: bool = field()
    #: normalisation of E_m before the MSE: ``none`` (the paper's literal MSE), ``layer``
    #: (parameter-free LayerNorm per token, I-JEPA) or ``instance`` (each feature over the
    #: scene's target tokens, data2vec).
    target_norm: str = field(metadata=_choice(TargetNorm))
    #: stop with an error when an epoch's mean per-feature std of the raw target E_m falls
    #: below this (data2vec's min_target_var); 0 = never.
    min_target_std: float = field(metadata=_rng(0.0))


#: ``finetune.*`` keys that only a pre-trained encoder reads (transfer recipes); the scratch
#: twin ignores them, so its DVC stage does not list them (a test holds dvc.yaml to it).
TRANSFER_ONLY_KEYS = ("encoder_lr_scale",)
#: Leaf keys that never change what a run computes (loader, logging and validation cadence):
#: a resume ignores them, and an experiment's table does not list them as overrides.
NEUTRAL_LEAVES = frozenset(
    {
        "num_workers",
        "pin_memory",
        "prefetch",
        "log_every",
        "download_workers",
        "val_every",
        "collective_timeout_s",
    }
)


@dataclass(frozen=True)
class FinetuneParams(TrainParams):
    """Multi-world fine-tuning."""

    #: ``multi_world``: K scene-level worlds of every agent (the paper's Table I);
    #: ``single_agent``: K trajectories of the focal track alone (its Table II).
    task: str = field(metadata=_choice(Task))
    modes: int = field(metadata=_rng(1, 64))
    #: fraction of the train scenes with labels (deterministic subset).
    label_fraction: float = field(metadata=_rng(0.0, 1.0, lo_open=True))
    huber_delta: float = field(metadata=_rng(0.0, lo_open=True))
    #: the winner world k*: least mean FDE (the paper, eq. 16) or least mean ADE
    #: (Forecast-MAE's multi-agent trainer) over ``winner_agents``.
    winner: str = field(metadata=_choice(Winner))
    #: agents whose error picks k*: every agent with a valid future, or SCORED ∪ FOCAL only.
    winner_agents: str = field(metadata=_choice(AgentSet))
    #: agents whose future is regressed in the winner world.
    regress_agents: str = field(metadata=_choice(AgentSet))
    #: relaxed winner-takes-all: this share of the regression weight is spread over every
    #: world (Rupprecht et al. 2017), so losing worlds keep learning; 0 = the paper's WTA.
    relaxed_wta: float = field(metadata=_rng(0.0, 1.0))
    #: what the offsets are added to: the agent's anchor (the paper), or its constant-velocity
    #: extrapolation from the anchor (a kinematic prior the generator learns around).
    offsets_from: str = field(metadata=_choice(OffsetBase))
    #: score head input: (pooled scene token ⊕ mode) or also the world's own agent features.
    score_input: str = field(metadata=_choice(ScoreInput))
    #: the world the score head is trained to pick: the regression's k* (``winner``, the
    #: paper: one k* for both terms), or the world AV2's multi-world metrics pick (``metric``:
    #: least mean FDE over SCORED ∪ FOCAL, the world avgBrierMinFDE reads the probability of).
    score_target: str = field(metadata=_choice(ScoreTarget))
    #: a learnable log-prior per world added to the score logits (the paper: none).
    world_prior: bool = field()
    #: the score head's scene context as it is (``none``) or standardised over the batch
    #: (``batch``: BatchNorm without affine, running statistics in eval).
    score_norm: str = field(metadata=_choice(ScoreNorm))
    #: after the last epoch, a temperature and a per-world bias of the score logits fitted
    #: by cross-entropy on train scenes against the world AV2's metrics pick
    #: (``temperature_bias``; applied in eval, stored in the model file), or none.
    score_calibration: str = field(metadata=_choice(ScoreCalibration))
    #: the train scenes that calibration is fitted on: those fine-tuning did not label
    #: (``unlabelled``, held out; the labelled ones when every scene is labelled) or the
    #: labelled ones themselves (``labelled``).
    calibration_scenes: str = field(metadata=_choice(CalibrationScenes))
    #: lr of a pre-trained encoder relative to ``lr`` (the generator and score head get
    #: ``lr``). A transfer recipe: the scratch twin ignores it.
    encoder_lr_scale: float = field(metadata=_rng(0.0, 1.0))


@dataclass(frozen=True)
class EvalParams:
    """Evaluation and figures."""

    miss_threshold: float = field(metadata=_rng(0.0, lo_open=True))
    batch_size: int = field(metadata=_rng(1))
    figure_scenes: int = field(metadata=_rng(0, 100))
    #: torch intra-op threads of evaluation, submission and figures (see ``pretrain.threads``).
    threads: int = field(metadata=_rng(1, 256))
    #: the world probabilities the Brier metrics and the submission read: the least expected
    #: Brier penalty under the scores (``brier``) or the scores' softmax (``scores``)
    probabilities: str = field(metadata=_choice(Probabilities))


@dataclass(frozen=True)
class Params:
    """Every section of params.yaml.

    ``seeds``: the DAG runs data → pre-training → fine-tuning → evaluation once per seed,
    with ``data.seed``, ``mask.seed``, ``pretrain.seed`` and ``finetune.seed`` all set to it,
    and reports mean ± std over them; a ``decamp`` command run by hand uses the sections'
    own seeds.
    """

    seeds: tuple[int, ...] = field(metadata={**_seed(), "unique": True})
    data: DataParams
    transform: TransformParams
    mask: MaskParams
    model: ModelParams
    pretrain: PretrainParams
    finetune: FinetuneParams
    eval: EvalParams

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


T = TypeVar("T")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, value: Any, tp: Any, meta: Mapping[str, Any]) -> Any:
    """Check one scalar (or a tuple of them) against its declared type and range."""
    if typing.get_origin(tp) is tuple:
        (item_tp, _) = typing.get_args(tp)
        if not isinstance(value, list | tuple) or not value:
            raise ParamsError(f"{key}: expected a non-empty list, got {value!r}")
        items = tuple(_coerce(f"{key}[{i}]", v, item_tp, meta) for i, v in enumerate(value))
        if meta.get("unique") and len(set(items)) != len(items):
            raise ParamsError(f"{key}: expected distinct values, got {list(value)!r}")
        return items
    if tp is bool:
        if not isinstance(value, bool):
            raise ParamsError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{key}: expected an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 3e-3 as a string
            with contextlib.suppress(ValueError):
                value = float(value)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamsError(f"{key}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float's range
            raise ParamsError(f"{key}: expected a finite number, got {value!r}") from None
        if not math.isfinite(value):  # NaN passes every comparison of a range check
            raise ParamsError(f"{key}: expected a finite number, got {value!r}")
    elif tp is str:
        if value is None:
            value = ""
        if not isinstance(value, str):
            raise ParamsError(f"{key}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ParamsError(f"{key}: expected one of {', '.join(choices)}, got {value!r}")
        return value
    else:  # pragma: no cover - schema error, not user error
        raise TypeError(f"unsupported params type {tp} for {key}")
    lo, hi, lo_open = meta.get("lo"), meta.get("hi"), meta.get("lo_open", False)
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and value > hi
    if below or above:
        raise ParamsError(f"{key}: expected a value in {_range_text(meta)}, got {value!r}")
    return value


def _range_text(meta: Mapping[str, Any]) -> str:
    """A field's range as ``[lo, hi]`` (``(`` when lo is exclusive, ``inf`` when open)."""
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open", False) else "["
    lo_s = "-inf" if lo is None else _bound(lo)
    hi_s = "inf" if hi is None else _bound(hi)
    return f"{left}{lo_s}, {hi_s}]"


def _allowed(tp: Any, meta: Mapping[str, Any]) -> str:
    """What :func:`_coerce` accepts for a field, in words."""
    if typing.get_origin(tp) is tuple:
        (item_tp, _) = typing.get_args(tp)
        distinct = "distinct " if meta.get("unique") else ""
        items = "integers" if item_tp is int else "numbers"
        return f"a non-empty list of {distinct}{items} in {_range_text(meta)}"
    if tp is bool:
        return "true or false"
    if tp is str:
        choices = meta.get("choices")
        return f"one of {', '.join(choices)}" if choices else "a string"
    ranged = meta.get("lo") is not None or meta.get("hi") is not None
    name = "an integer" if tp is int else "a number"
    return f"{name} in {_range_text(meta)}" if ranged else name


def describe(cls: type[Any] | None = None, prefix: str = "") -> dict[str, str]:
    """Every params key (dotted, in declaration order) with what its validation accepts, e.g.
    ``{"mask.history": "a number in (0, 1]", ...}`` (docs/pipeline.md's tables)."""
    cls = Params if cls is None else cls
    hints = typing.get_type_hints(cls)
    out: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(describe(tp, key))  # type: ignore[arg-type]
        else:
            out[key] = _allowed(tp, f.metadata)
    return out


def _bound(value: float) -> str:
    """A range bound as written: integers in full (2**32 - 1, not 4.29497e+09)."""
    return str(value) if isinstance(value, int) else f"{value:g}"


def _build(cls: type[T], raw: Any, prefix: str) -> T:
    if not isinstance(raw, Mapping):
        raise ParamsError(f"{prefix or 'params'}: expected a mapping, got {raw!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        if key in REMOVED:
            raise ParamsError(
                f"{key}: a lever removed after commit {REMOVED_AFTER}, the last commit that has "
                "it (docs/findings.md)"
            )
        raise ParamsError(f"{key}: unknown key; allowed here: {', '.join(sorted(fields))}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in raw:
            raise ParamsError(f"{key}: missing from params")
        tp = hints[name]
        if isinstance(tp, types.UnionType):  # pragma: no cover - no optional params yet
            raise TypeError(f"unsupported union type for {key}")
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, raw[name], key)  # type: ignore[arg-type]
        else:
            kwargs[name] = _coerce(key, raw[name], tp, f.metadata)
    return cls(**kwargs)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``a.b.c=value`` into its key path and a YAML-typed value."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ParamsError(f"{text!r}: an override is written key=value (e.g. mask.history=0.3)")
    try:
        parsed = yaml.safe_load(value) if value.strip() else ""
    except yaml.YAMLError as exc:
        raise ParamsError(f"{key}: value {value!r} is not valid YAML ({exc})") from exc
    return key.split("."), parsed


def apply_overrides(raw: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Set each ``key=value`` in a nested dict (a copy); unknown keys are caught by validation."""
    out: dict[str, Any] = yaml.safe_load(yaml.safe_dump(raw))  # deep copy of plain data
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for i, part in enumerate(path[:-1]):
            child = node.setdefault(part, {})  # a new section is named by validation
            if not isinstance(child, dict):
                raise ParamsError(f"{'.'.join(path[: i + 1])}: unknown section in {'.'.join(path)}")
            node = child
        node[path[-1]] = value  # an unknown leaf is named by validation
    return out


def read_raw(path: Path) -> dict[str, Any]:
    """Read a params YAML file into plain data."""
    if not path.is_file():
        raise ParamsError(
            f"params file {path} not found (run from the project root or pass --params)"
        )
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParamsError(f"params file {path}: not valid YAML ({exc})") from exc
    if not isinstance(raw, dict):
        raise ParamsError(f"params file {path}: expected a mapping of sections")
    return raw


#: Terms of :func:`estimated_parameters`: D² per block for its norms and biases, D² and D
#: multiples for the embedders and heads (their fixed-width layers are linear in D).
_BLOCK_EXTRA = 1
_EMBEDDER_SQUARES = 40
_EMBEDDER_LINEAR = 400


def estimated_parameters(model: ModelParams) -> int:
    """An upper estimate of the parameters of the largest model ``model.*`` builds (the
    pre-training model), from the sizes alone.

    Each transformer block holds about (4 + 2 * mlp_ratio) * D² weights (attention's qkv and
    output projections, the MLP) plus norms and biases, counted as one D² more; the embedders
    and heads hold about 40 * D² + 400 * D. Measured against the built models, it lies
    between 1x and 2x the true count (tests/test_params.py).
    """
    D = model.dim
    blocks = (
        model.encoder_depth
        + model.regressor_depth
        + model.spatial_decoder_depth
        + model.motion_decoder_depth
    )
    per_block = (4 + 2 * model.mlp_ratio + _BLOCK_EXTRA) * D * D
    return int(per_block * blocks + _EMBEDDER_SQUARES * D * D + _EMBEDDER_LINEAR * D)


def _check_model_size(model: ModelParams) -> None:
    estimate = estimated_parameters(model)
    if estimate > MAX_MODEL_PARAMETERS:
        raise ParamsError(
            f"model: dim {model.dim}, depths {model.encoder_depth}/{model.regressor_depth}/"
            f"{model.spatial_decoder_depth}/{model.motion_decoder_depth}, mlp_ratio "
            f"{model.mlp_ratio:g} make ~{estimate:.3g} parameters, more than the "
            f"{MAX_MODEL_PARAMETERS:.0e} allowed (MAX_MODEL_PARAMETERS); nothing was built"
        )


def from_dict(raw: Mapping[str, Any]) -> Params:
    """Validate plain data (e.g. the params stored in a checkpoint) into :class:`Params`:
    every key and value, then the model's estimated size."""
    params = _build(Params, raw, "")
    _check_model_size(params.model)
    return params


#: Params added after checkpoints were first written, each with the value that reproduces
#: the behaviour before it existed: a model file that lacks one was trained that way.
ADDED_LATER: dict[str, Any] = {
    "pretrain.pin_memory": False,
    "pretrain.prefetch": 2,
    "pretrain.precision": Precision.FP32.value,
    "pretrain.log_every": 1,
    "pretrain.threads": 2,
    "finetune.pin_memory": False,
    "finetune.prefetch": 2,
    "finetune.precision": Precision.FP32.value,
    "finetune.log_every": 1,
    "finetune.threads": 2,
    "pretrain.compile": False,
    "finetune.compile": False,
    # before batch_scope, batch_size was the global batch (a world of one: the same)
    "pretrain.batch_scope": BatchScope.GLOBAL.value,
    "finetune.batch_scope": BatchScope.GLOBAL.value,
    "pretrain.collective_timeout_s": 300,
    "finetune.collective_timeout_s": 300,
    "eval.threads": 2,
    "eval.probabilities": Probabilities.SCORES.value,
    "mask.span": MaskSpan.RANDOM.value,
    "finetune.score_target": ScoreTarget.WINNER.value,
    "finetune.score_calibration": ScoreCalibration.NONE.value,
    "finetune.calibration_scenes": CalibrationScenes.LABELLED.value,
    "finetune.world_prior": False,
    "finetune.score_norm": ScoreNorm.NONE.value,
    # the ingest caps change no model; a file written before them gets params.yaml's values
    "transform.max_track_rows": 220_000,
    "transform.max_track_bytes": 64 << 20,
    "transform.max_map_bytes": 8 << 20,
}


#: The last commit with the levers of :data:`REMOVED` (check it out to run one again).
REMOVED_AFTER = "0bcd68b"


@dataclass(frozen=True)
class RemovedKey:
    """A lever removed after :data:`REMOVED_AFTER` (docs/findings.md records its results).

    Attributes:
        fixed: the value the code now always runs; None: no value changed what was run
            (the setting of another removed lever, which is checked on its own).
        when_absent: the value a file from before the key existed was trained with (it was
            once in :data:`ADDED_LATER`); None: absence changes nothing.
    """

    fixed: Any
    when_absent: Any = None

    def ran(self, value: Any) -> bool:
        """Whether a run with the key at ``value`` ran what the code now runs (true/false
        never equal the numbers 1/0)."""
        if self.fixed is None:
            return True
        return isinstance(value, bool) == isinstance(self.fixed, bool) and value == self.fixed


#: Levers tried and not adopted (docs/findings.md), removed from params after
#: :data:`REMOVED_AFTER`: a stored file that has one at its ``fixed`` value loads without
#: it; any other value is refused (the code no longer runs it).
REMOVED: dict[str, RemovedKey] = {
    "model.linear_init": RemovedKey("xavier", when_absent="trunc_normal"),
    "model.anchor_scale": RemovedKey(1.0),
    "pretrain.target": RemovedKey("siamese"),
    "pretrain.ema_momentum": RemovedKey(None),  # read only with pretrain.target=ema
    "pretrain.vc_weight": RemovedKey(0.0),
    "pretrain.output_scale": RemovedKey(1.0),
    "finetune.output_frame": RemovedKey("ego"),
    "finetune.mode_init_std": RemovedKey(0.02),
    "finetune.freeze_encoder_epochs": RemovedKey(0),
    "finetune.layer_decay": RemovedKey(1.0),
    "finetune.output_scale": RemovedKey(1.0),
}


#: What :func:`_pop_removed` returns for a key the file does not hold.
_ABSENT = object()


def _pop_removed(filled: dict[str, Any], dotted: str) -> Any:
    """Take the dotted key out of ``filled`` and return its value (:data:`_ABSENT`: none)."""
    *sections, leaf = dotted.split(".")
    node: Any = filled
    for part in sections:
        node = node.get(part) if isinstance(node, dict) else None
    return node.pop(leaf, _ABSENT) if isinstance(node, dict) else _ABSENT


def _drop_removed(filled: dict[str, Any]) -> None:
    """Take every key of :data:`REMOVED` out of ``filled`` (stored params, in place).

    Every file that loaded before the removal holds the oldest of these keys
    (``pretrain.target``, ``finetune.layer_decay``, ...); a file that holds none of them was
    written after the removal, so a key it lacks tells nothing.

    Raises:
        ParamsError: a key (or, in a file from before the removal, its absence) that stands
            for another value than the one the code now runs.
    """
    found = {dotted: _pop_removed(filled, dotted) for dotted in REMOVED}
    before_removal = any(value is not _ABSENT for value in found.values())
    for dotted, value in found.items():
        removed = REMOVED[dotted]
        how = repr(value)
        if value is _ABSENT:
            if not before_removal or removed.when_absent is None:
                continue
            value = removed.when_absent
            how = f"absent (a file from before the key: {value!r})"
        if not removed.ran(value):
            raise ParamsError(
                f"{dotted}: {how} was a lever removed after commit {REMOVED_AFTER}, the last "
                f"commit that has it (docs/findings.md); this code runs {removed.fixed!r} only"
            )


def from_stored(raw: Mapping[str, Any]) -> Params:
    """The params stored in a model file or checkpoint, validated; a key of
    :data:`ADDED_LATER` that an older file lacks gets its old-behaviour value, and a key of
    :data:`REMOVED` is dropped if the file ran its fixed value (refused if not)."""
    filled: dict[str, Any] = yaml.safe_load(yaml.safe_dump(dict(raw)))  # deep copy
    for dotted, value in ADDED_LATER.items():
        *sections, leaf = dotted.split(".")
        node = filled
        for part in sections:
            node = node.get(part) if isinstance(node, dict) else None  # type: ignore[assignment]
        if isinstance(node, dict):
            node.setdefault(leaf, value)
    _drop_removed(filled)
    return from_dict(filled)


def load_params(path: Path | str = DEFAULT_PARAMS_FILE, overrides: Iterable[str] = ()) -> Params:
    """Read ``path``, apply ``key=value`` overrides, validate, return the typed params."""
    return from_dict(apply_overrides(read_raw(Path(path)), overrides))
