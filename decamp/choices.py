"""Every choice value of ``params.yaml`` (and of ``decamp bench``), once, as a StrEnum.

:mod:`decamp.params` validates each choice field against its enum here; the data and model
modules compare against the same members (several re-export them under their old homes,
e.g. ``decamp.model.forecast.Task``). A params value stays a plain ``str``; a member equals
its value (``Task.SINGLE_AGENT == "single_agent"``). This module imports nothing but
:mod:`enum`, so the params, the CLI and the benchmarks' child processes load it cheaply.
"""

from __future__ import annotations

from enum import StrEnum


class DataSource(StrEnum):
    """Where scenarios come from (``data.source``)."""

    SYNTHETIC = "synthetic"
    LOCAL = "local"
    AV2 = "av2"


class DataScope(StrEnum):
    """Which stages of dvc.yaml download and transform a data source (``--scope``).

    A synthetic source is a world per seed (``data/s<seed>/...``); a real data set (a local
    AV2 copy, the bucket) does not depend on the seed and is stored once (``data/raw``,
    ``data/scenes``), whatever the number of seeds. The stages of the other scope write a
    placeholder (an empty raw split; a scene store that points at the shared one, or none).
    """

    #: by hand: always do the work
    ANY = "any"
    #: the per-seed stages: do the work for a per-seed source
    SEED = "seed"
    #: the seed-free stages: do the work for a shared source
    SHARED = "shared"


#: The scope whose stages download and transform each ``data.source``.
SOURCE_SCOPE = {
    DataSource.SYNTHETIC: DataScope.SEED,
    DataSource.LOCAL: DataScope.SHARED,
    DataSource.AV2: DataScope.SHARED,
}


def works_in(source: str, scope: str) -> bool:
    """Whether a stage of ``scope`` downloads and transforms ``source`` (or writes a
    placeholder)."""
    return scope == DataScope.ANY or SOURCE_SCOPE.get(DataSource(source)) == scope


class MaskSpan(StrEnum):
    """How a token's masked steps are placed (``mask.span``)."""

    RANDOM = "random"
    BLOCK = "block"
    TOKEN = "token"


class Precision(StrEnum):
    """Arithmetic of the training forward pass (``pretrain.precision``, ``finetune.precision``)."""

    FP32 = "fp32"
    #: bf16 autocast; the layers that read or write metres stay fp32
    BF16 = "bf16"


class BatchScope(StrEnum):
    """What ``pretrain.batch_size`` / ``finetune.batch_size`` counts (``*.batch_scope``)."""

    #: scenes per rank: the global batch is batch_size x ranks (Lightning, Forecast-MAE)
    RANK = "rank"
    #: scenes per step over every rank, shared out (the same steps at any rank count)
    GLOBAL = "global"


class TargetNorm(StrEnum):
    """Normalisation of E_m before the alignment MSE (``pretrain.target_norm``)."""

    NONE = "none"
    LAYER = "layer"
    INSTANCE = "instance"


class Task(StrEnum):
    """What is forecast (``finetune.task``)."""

    MULTI_WORLD = "multi_world"
    SINGLE_AGENT = "single_agent"


class Winner(StrEnum):
    """Error that picks the winner world k* (``finetune.winner``)."""

    FDE = "fde"
    ADE = "ade"


class AgentSet(StrEnum):
    """Agents a loss term covers (``finetune.winner_agents`` / ``regress_agents``)."""

    ALL = "all"
    SCORED = "scored"


class OffsetBase(StrEnum):
    """What the generator's offsets are added to (``finetune.offsets_from``)."""

    ANCHOR = "anchor"
    CONSTANT_VELOCITY = "constant_velocity"


class ScoreInput(StrEnum):
    """What the score head reads (``finetune.score_input``)."""

    SCENE = "scene"
    WORLD = "world"


class ScoreTarget(StrEnum):
    """The world the score head learns to pick (``finetune.score_target``)."""

    WINNER = "winner"
    METRIC = "metric"


class ScoreCalibration(StrEnum):
    """What fine-tuning fits on the world scores after its last epoch
    (``finetune.score_calibration``)."""

    NONE = "none"
    TEMPERATURE_BIAS = "temperature_bias"


class CalibrationScenes(StrEnum):
    """The train scenes the score calibration is fitted on (``finetune.calibration_scenes``)."""

    #: the train scenes fine-tuning did not label: held out from the fit the scores came from
    UNLABELLED = "unlabelled"
    #: the labelled scenes fine-tuning trained on (in-sample for the model)
    LABELLED = "labelled"


class Probabilities(StrEnum):
    """The world probabilities evaluation and the submission report (``eval.probabilities``,
    :mod:`decamp.eval.probabilities`)."""

    #: the least expected Brier penalty under the scores (sharper than their softmax)
    BRIER = "brier"
    #: the scores' softmax itself
    SCORES = "scores"


class ScoreNorm(StrEnum):
    """How the score head's scene context is normalised (``finetune.score_norm``)."""

    NONE = "none"
    BATCH = "batch"


class StepKind(StrEnum):
    """The training stage a step benchmark times (``decamp bench <kind>-step``)."""

    PRETRAIN = "pretrain"
    FINETUNE = "finetune"
