"""One scenario's forecast, for a user to look at and use: ``decamp predict`` and its API.

A fine-tuned model file and one scenario in; the K worlds back, in the ego frame and in city
coordinates::

    from decamp.predict import load_predictor

    predictor = load_predictor("models/s0/finetune-pretrained.pt")
    pred = predictor.predict("data/s0/raw/val/<scenario_id>")  # a raw AV2 scenario directory
    pred = predictor.predict("<scenario_id>", store="data/s0/scenes/val")  # a stored scene
    pred.probability  # (K,) float64, sums to 1
    pred.trajectory_city  # (K, N, 60, 2) float64 city coordinates; rows: pred.track_id

The scenario is either a raw AV2 scenario directory (``<id>/scenario_<id>.parquet`` and
``log_map_archive_<id>.json``), transformed on the fly by the pipeline's own transform with the
transform params stored in the model file, or a scenario id of a scene store, read by the
pipeline's own loader. Both give the same batch, so the same forecast, for the same scene.
The model runs as ``decamp evaluate`` and ``decamp submit`` run it
(:func:`decamp.eval.run.forecast`), for either task a model file can hold
(``finetune.task``): ``multi_world``, K scene-level worlds of every agent, or
``single_agent``, K trajectories of the focal track (the other rows zero). City coordinates
come from the scene's float64 origin and heading (:func:`decamp.geometry.ego_to_city`), as
in the submission.

Outputs (:func:`write_outputs`, by suffix): ``.parquet``, one row per (world, track) with the
world's probability and the trajectory in city coordinates (float64 lists, the submission's
column names); ``.png``, the K worlds over the scene's lanes with their probabilities
(:func:`decamp.viz.plot_prediction`). Both are written atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl
import pyarrow.parquet as pq
import torch

from decamp.atomic import atomic_file
from decamp.choices import Task
from decamp.constants import FUTURE_STEPS, HISTORY_STEPS, OBJECT_TYPES
from decamp.data.av2io import IngestLimits, TransformError, is_scenario_id
from decamp.data.batch import SceneBatch
from decamp.data.dataset import SceneDataset, token_rows
from decamp.data.store import AGENTS_TABLE, SceneRows, SceneStore
from decamp.data.transform import TransformConfig, transform_scenario_dir
from decamp.distributed import resolve_device
from decamp.eval.run import forecast, forecast_mask, forecaster_of, stored_params
from decamp.geometry import ego_to_city
from decamp.model.forecast import MultiWorldForecaster
from decamp.params import Params
from decamp.train import checkpoint as ckpt

__all__ = [
    "PREDICTION_SCHEMA",
    "AgentRows",
    "OutputKind",
    "PredictError",
    "Prediction",
    "Predictor",
    "Scene",
    "batch_of_rows",
    "load_predictor",
    "load_scene",
    "output_kind",
    "prediction_table",
    "write_outputs",
]

#: The object type name of each ``type`` code (index into ``constants.OBJECT_TYPES``).
_OBJECT_TYPE_NAMES = np.array([t.value for t in OBJECT_TYPES], dtype=object)

# The Parquet columns: the submission's names for the trajectory (city coordinates).
SCENARIO_ID = "scenario_id"
WORLD = "world"
PROBABILITY = "probability"
TRACK_ID = "track_id"
OBJECT_TYPE = "object_type"
OBJECT_CATEGORY = "object_category"
SCORED = "scored"
X = "predicted_trajectory_x"
Y = "predicted_trajectory_y"
PREDICTION_SCHEMA: dict[str, pl.DataType] = {
    SCENARIO_ID: pl.String(),
    WORLD: pl.Int32(),
    PROBABILITY: pl.Float64(),
    TRACK_ID: pl.String(),
    OBJECT_TYPE: pl.String(),
    OBJECT_CATEGORY: pl.Int32(),
    SCORED: pl.Boolean(),
    X: pl.List(pl.Float64()),
    Y: pl.List(pl.Float64()),
}


class PredictError(ValueError):
    """A scenario, store, model file or output that cannot be used; one line naming it."""


class OutputKind(StrEnum):
    """What an output file holds, by its suffix."""

    #: the K worlds over the lanes (:func:`decamp.viz.plot_prediction`)
    PNG = ".png"
    #: one row per (world, track), city coordinates (:func:`prediction_table`)
    PARQUET = ".parquet"


class AgentRows(StrEnum):
    """The tracks of the Parquet output."""

    #: the tracks the forecast is judged on, as ``decamp submit`` writes them: SCORED ∪ FOCAL
    #: for a multi-world model, the focal track for a single-agent one
    SCORED = "scored"
    #: every track the model forecasts: each agent of the scene for a multi-world model (most
    #: of them never scored), the focal track for a single-agent one
    ALL = "all"


def output_kind(path: Path) -> OutputKind:
    """The kind of an output path, by its suffix (case-insensitive).

    Raises:
        PredictError: the suffix is neither ``.png`` nor ``.parquet``.
    """
    suffix = Path(path).suffix.lower()
    kinds = [k for k in OutputKind if k.value == suffix]
    if not kinds:
        allowed = " or ".join(k.value for k in OutputKind)
        raise PredictError(f"output {path}: expected a {allowed} file, got suffix {suffix!r}")
    return kinds[0]


@dataclass(frozen=True)
class Scene:
    """One ego-frame scene as the model reads it, and its labels.

    Attributes:
        batch: a batch of this one scene (B = 1, N agents, L lanes; no padding).
        scenario_id: the AV2 scenario id.
        city: the AV2 city name.
        track_id: (N,) the track id of each agent row (AV, focal, others by track id).
        source: the raw scenario directory or the scene store it came from.
    """

    batch: SceneBatch
    scenario_id: str
    city: str
    track_id: npt.NDArray[np.object_]
    source: Path


@dataclass(frozen=True)
class Prediction:
    """One scenario's K worlds (K = ``finetune.modes``), N agent rows, in the rows' order of
    the scene store (the AV, the focal track, the others by track id); F = FUTURE_STEPS,
    H = HISTORY_STEPS, L lanes of P points.

    Attributes:
        scenario_id: the AV2 scenario id.
        city: the AV2 city name.
        task: ``multi_world`` or ``single_agent`` (``finetune.task`` of the model).
        track_id: (N,) str.
        object_type: (N,) str, av2 ``ObjectType`` values.
        category: (N,) int64, av2 ``TrackCategory`` values (3 = focal).
        scored: (N,) bool, the rows the forecast is judged on (SCORED ∪ FOCAL; the focal
            track alone for a single-agent model).
        focal: (N,) bool, the focal track's row.
        probability: (K,) float64, the worlds' probabilities (model order), sum 1.
        trajectory: (K, N, F, 2) float32, ego frame; for a single-agent model 0 outside
            the focal row.
        trajectory_city: (K, N, F, 2) float64, city coordinates.
        history: (N, H, 2) float32, ego frame, 0 where not valid.
        history_city: (N, H, 2) float64, city coordinates, NaN where not valid.
        history_valid: (N, H) bool.
        future: (N, F, 2) float32, ego frame, the observed future (ground truth) where
            ``future_valid`` (never on the test split).
        future_valid: (N, F) bool.
        lane_points: (L, P, 2) float32, the lanes' centerlines, ego frame.
        origin: (2,) float64, the AV's city position at the current step.
        theta: the AV's city heading at the current step (rad).
        source: the raw scenario directory or scene store the scene came from.
        model: the model file.
    """

    scenario_id: str
    city: str
    task: Task
    track_id: npt.NDArray[np.object_]
    object_type: npt.NDArray[np.object_]
    category: npt.NDArray[np.int64]
    scored: npt.NDArray[np.bool_]
    focal: npt.NDArray[np.bool_]
    probability: npt.NDArray[np.float64]
    trajectory: npt.NDArray[np.float32]
    trajectory_city: npt.NDArray[np.float64]
    history: npt.NDArray[np.float32]
    history_city: npt.NDArray[np.float64]
    history_valid: npt.NDArray[np.bool_]
    future: npt.NDArray[np.float32]
    future_valid: npt.NDArray[np.bool_]
    lane_points: npt.NDArray[np.float32]
    origin: npt.NDArray[np.float64]
    theta: float
    source: Path
    model: Path

    @property
    def modes(self) -> int:
        """K, the number of worlds."""
        return int(self.probability.shape[0])

    @property
    def order(self) -> npt.NDArray[np.int64]:
        """(K,) the worlds from the most probable to the least (ties in model order)."""
        return np.argsort(-self.probability, kind="stable")

    def to_city(self, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Ego-frame points (..., 2) of this scene in city coordinates (float64)."""
        return _to_city(points, self.origin, self.theta)


def _to_city(
    points: npt.ArrayLike, origin: npt.NDArray[np.float64], theta: float
) -> npt.NDArray[np.float64]:
    """(..., 2) ego-frame points of one scene in city coordinates, float64
    (:func:`decamp.geometry.ego_to_city` with the scene's origin (2,) and heading)."""
    p = np.asarray(points, dtype=np.float64)
    return ego_to_city(p[None], origin[None], np.array([theta]))[0]


@dataclass(frozen=True)
class Predictor:
    """A fine-tuned model, ready to forecast one scenario at a time (:func:`load_predictor`).

    Attributes:
        path: the model file.
        model: the forecaster, in eval mode on ``device``.
        params: the params stored in the model file.
        device: where it runs.
    """

    path: Path
    model: MultiWorldForecaster
    params: Params
    device: torch.device

    @property
    def task(self) -> Task:
        """``finetune.task`` of the model."""
        return self.model.task

    @property
    def modes(self) -> int:
        """K, the number of worlds."""
        return int(self.model.modes)

    def transform_config(self) -> TransformConfig:
        """The transform the model was trained on (``transform.*`` stored in its file)."""
        t = self.params.transform
        limits = IngestLimits(t.max_track_rows, t.max_track_bytes, t.max_map_bytes)
        return TransformConfig(t.radius, t.lane_points, t.drop_offroad, t.offroad_distance, limits)

    def predict(self, scenario: str | Path, store: str | Path | None = None) -> Prediction:
        """The K worlds of one scenario (see :func:`load_scene` for ``scenario`` and ``store``).

        Raises:
            PredictError: the scenario cannot be found or read (one line naming it).
        """
        scene = load_scene(scenario, store, self.transform_config())
        return self.predict_scene(scene)

    def predict_scene(self, scene: Scene) -> Prediction:
        """The K worlds of a loaded scene."""
        batch = scene.batch
        pred, prob = forecast(self.model, batch, self.device)  # (1, K, N, F, 2), (1, K)
        _, _, _, F, _ = pred.shape
        if F != FUTURE_STEPS:
            raise PredictError(f"{self.path}: predicts {F} steps, AV2 has {FUTURE_STEPS}")
        p = prob[0].astype(np.float64)
        origin = batch.origin[0].numpy().astype(np.float64)
        theta = float(batch.theta[0])
        position = batch.agent_position[0].numpy()  # (N, T, 2)
        valid = batch.agent_valid[0].numpy()  # (N, T)
        history, history_valid = position[:, :HISTORY_STEPS], valid[:, :HISTORY_STEPS]
        category = batch.agent_category[0].numpy()
        return Prediction(
            scenario_id=scene.scenario_id,
            city=scene.city,
            task=self.task,
            track_id=scene.track_id,
            object_type=_OBJECT_TYPE_NAMES[batch.agent_type[0].numpy()],
            category=category,
            scored=forecast_mask(self.model, batch)[0].numpy(),
            focal=batch.focal_mask()[0].numpy(),
            probability=p / p.sum(),
            trajectory=pred[0],
            trajectory_city=_to_city(pred[0], origin, theta),
            history=history,
            history_city=np.where(
                history_valid[..., None], _to_city(history, origin, theta), np.nan
            ),
            history_valid=history_valid,
            future=position[:, HISTORY_STEPS:],
            future_valid=valid[:, HISTORY_STEPS:],
            lane_points=batch.lane_points[0].numpy(),
            origin=origin,
            theta=theta,
            source=scene.source,
            model=self.path,
        )


def load_predictor(model_path: str | Path, device: str = "cpu") -> Predictor:
    """A fine-tuned model file, loaded for :meth:`Predictor.predict`.

    Args:
        model_path: a ``decamp finetune`` model file (``models/s0/finetune-pretrained.pt``).
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when present).

    Raises:
        CheckpointError: not a readable model file, a pre-training model file, or stored
            params that fail their checks (one line naming the file).
    """
    path = Path(model_path)
    obj = ckpt.load_model_file(path)
    params = stored_params(path, obj)
    dev = resolve_device(device)
    model = forecaster_of(path, obj, params).to(dev).eval()
    return Predictor(path, model, params, dev)


def load_scene(
    scenario: str | Path, store: str | Path | None = None, cfg: TransformConfig | None = None
) -> Scene:
    """One scene: a raw AV2 scenario directory, or a scenario id of a scene store.

    Args:
        scenario: an existing directory is a raw scenario (named by its scenario id, holding
            its two AV2 files), transformed with ``cfg``; anything else must be a scenario id
            of ``store``.
        store: the scene store a scenario id is looked up in.
        cfg: the transform of a raw scenario (a model's: :meth:`Predictor.transform_config`).

    Raises:
        PredictError: not an AV2 scenario directory, not a scenario id, no such store, or
            the id is not in it (one line naming what was given and what was expected).
    """
    path = Path(scenario)
    if path.is_dir():
        return _scene_of_dir(path, cfg or TransformConfig())
    name = str(scenario)
    if not is_scenario_id(name):
        raise PredictError(
            f"scenario {name!r}: no such directory, and not an AV2 scenario id (a lowercase "
            "8-4-4-4-12 hex UUID)"
        )
    if store is None:
        raise PredictError(f"scenario {name}: an id is looked up in a scene store; none given")
    return _scene_of_store(Path(store), name)


def _scene_of_dir(path: Path, cfg: TransformConfig) -> Scene:
    """A raw scenario directory, transformed as the pipeline transforms it."""
    try:
        rows = transform_scenario_dir(path, cfg)
    except TransformError as exc:
        ids = sorted(p.name for p in path.iterdir() if p.is_dir() and is_scenario_id(p.name))
        hint = (
            f"; it holds scenario directories: pass one, e.g. {path / ids[0]}"
            if ids and not is_scenario_id(path.name)
            else ""
        )
        raise PredictError(
            f"{path}: not a usable AV2 scenario directory ({exc.reason}: {exc.detail}){hint}"
        ) from exc
    return Scene(
        batch=batch_of_rows(rows),
        scenario_id=rows.scenario_id[0],
        city=rows.city[0],
        track_id=np.array(rows.track_id, dtype=object),
        source=path,
    )


def _scene_of_store(path: Path, scenario_id: str) -> Scene:
    """A stored scene, read by the pipeline's loader."""
    try:
        store = SceneStore(path)
    except (FileNotFoundError, ValueError) as exc:
        raise PredictError(str(exc)) from exc
    scenes = store.scenes_table()
    found = scenes.filter(pl.col("scenario_id") == scenario_id)
    if found.height == 0:
        rejects = store.rejects_table().filter(pl.col("scenario_id") == scenario_id)
        why = (
            f"; the transform rejected it: {rejects['reason'][0]}: {rejects['detail'][0]}"
            if rejects.height
            else ""
        )
        raise PredictError(
            f"scenario {scenario_id} is not in the scene store {path} "
            f"({store.num_scenes} scenes, split {store.split}){why}"
        )
    index = int(found["scene"][0])
    agents = (
        pl.scan_parquet(path / AGENTS_TABLE)
        .filter(pl.col("scene") == index)
        .sort("row")
        .select("track_id")
        .collect()
    )
    return Scene(
        batch=SceneDataset(path).__getitems__([index]),
        scenario_id=scenario_id,
        city=str(found["city"][0]),
        track_id=agents["track_id"].to_numpy().astype(object),
        source=path,
    )


def batch_of_rows(rows: SceneRows) -> SceneBatch:
    """The batch of one transformed scene (B = 1, no padding): what the loader builds for
    the same scene read from a store (:class:`decamp.data.dataset.SceneDataset`).

    Args:
        rows: one scene (A agents, L lanes) from :func:`decamp.data.transform.transform_scene`.
    """
    if rows.num_scenes != 1:
        raise ValueError(f"expected one scene, got {rows.num_scenes}")
    A, L = rows.position.shape[0], rows.lane_points.shape[0]
    arrays: dict[str, np.ndarray] = {
        "agent_position": rows.position[None],
        "agent_heading": rows.heading[None],
        "agent_velocity": rows.velocity[None],
        "agent_valid": rows.valid[None],
        "agent_type": rows.type[None].astype(np.int64),
        "agent_category": rows.category[None].astype(np.int64),
        "agent_present": np.ones((1, A), dtype=bool),
        "lane_points": rows.lane_points[None],
        "lane_type": rows.lane_type[None].astype(np.int64),
        "lane_width": rows.lane_width[None],
        "lane_intersection": rows.lane_intersection[None],
        "lane_present": np.ones((1, L), dtype=bool),
        "scene_index": np.zeros(1, dtype=np.int64),
        "origin": rows.origin.astype(np.float64),
        "theta": rows.theta.astype(np.float64),
    }
    tensors: dict[str, Any] = {
        k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()
    }
    return SceneBatch(**tensors, rows=token_rows(arrays))


def prediction_table(pred: Prediction, agents: AgentRows = AgentRows.SCORED) -> pl.DataFrame:
    """One row per (world, track): worlds from the most probable, tracks in row order.

    Columns (``PREDICTION_SCHEMA``): ``scenario_id``, ``world`` (the model's world index),
    ``probability`` (float64, the world's), ``track_id``, ``object_type``,
    ``object_category`` (av2 ``TrackCategory``), ``scored`` (the forecast is judged on the
    track), and ``predicted_trajectory_x`` / ``_y``: FUTURE_STEPS float64 city coordinates.

    Args:
        pred: a prediction.
        agents: the tracks written (see :class:`AgentRows`).
    """
    K, N, F, _ = pred.trajectory_city.shape
    forecast_rows = pred.focal if pred.task == Task.SINGLE_AGENT else np.ones(N, dtype=bool)
    rows = np.flatnonzero(pred.scored if AgentRows(agents) == AgentRows.SCORED else forecast_rows)
    R = rows.shape[0]
    worlds = np.repeat(pred.order, R)  # (K * R,) world-major
    tracks = np.tile(rows, K)
    traj = pred.trajectory_city[worlds, tracks]  # (K * R, F, 2)
    return pl.DataFrame(
        {
            SCENARIO_ID: [pred.scenario_id] * (K * R),
            WORLD: worlds,
            PROBABILITY: pred.probability[worlds],
            TRACK_ID: pred.track_id[tracks],
            OBJECT_TYPE: pred.object_type[tracks],
            OBJECT_CATEGORY: pred.category[tracks],
            SCORED: pred.scored[tracks],
            X: pl.Series(X, traj[..., 0], dtype=pl.Array(pl.Float64, F)).cast(pl.List(pl.Float64)),
            Y: pl.Series(Y, traj[..., 1], dtype=pl.Array(pl.Float64, F)).cast(pl.List(pl.Float64)),
        },
        schema=PREDICTION_SCHEMA,
    )


def write_outputs(
    pred: Prediction, outputs: Sequence[Path], agents: AgentRows = AgentRows.SCORED
) -> list[Path]:
    """Write each output by its suffix (:class:`OutputKind`), atomically.

    Raises:
        PredictError: an output suffix that is neither ``.png`` nor ``.parquet`` (checked for
            every output before any is written).
    """
    kinds = [output_kind(path) for path in outputs]
    for path, kind in zip(outputs, kinds, strict=True):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        if kind == OutputKind.PARQUET:
            table = prediction_table(pred, agents).to_arrow()
            with atomic_file(Path(path)) as tmp:
                pq.write_table(table, tmp)
        else:
            from decamp.viz import plot_prediction

            plot_prediction(pred, Path(path))
    return [Path(p) for p in outputs]
