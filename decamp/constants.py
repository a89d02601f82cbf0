"""Named constants of the Argoverse 2 motion-forecasting format and of this pipeline.

Mirrors av2's ``motion_forecasting`` constants: 110 steps at 10 Hz, the first 50 observed,
the last 60 to forecast; the "current" step is the last observed one.
"""

from __future__ import annotations

import re
from enum import IntEnum, StrEnum

# av2's enums, spelled here so that importing the pipeline's constants does not import av2
# (its map module pulls in matplotlib and scipy: ~3 s per process, and the synthetic
# generator's spawned workers are processes too). tests/test_constants.py
# holds each one equal to av2's own, member by member and in order.


class ObjectType(StrEnum):
    """av2 ``ObjectType``: the type of a track (``data_schema.ObjectType``)."""

    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    MOTORCYCLIST = "motorcyclist"
    CYCLIST = "cyclist"
    BUS = "bus"
    STATIC = "static"
    BACKGROUND = "background"
    CONSTRUCTION = "construction"
    RIDERLESS_BICYCLE = "riderless_bicycle"
    UNKNOWN = "unknown"


class TrackCategory(IntEnum):
    """av2 ``TrackCategory``: how a track is scored (``data_schema.TrackCategory``)."""

    TRACK_FRAGMENT = 0
    UNSCORED_TRACK = 1
    SCORED_TRACK = 2
    FOCAL_TRACK = 3


class LaneType(StrEnum):
    """av2 ``LaneType`` of a lane segment (``map.lane_segment.LaneType``)."""

    VEHICLE = "VEHICLE"
    BIKE = "BIKE"
    BUS = "BUS"


class LaneMarkType(StrEnum):
    """av2 ``LaneMarkType`` of a lane boundary (``map.lane_segment.LaneMarkType``)."""

    DASH_SOLID_YELLOW = "DASH_SOLID_YELLOW"
    DASH_SOLID_WHITE = "DASH_SOLID_WHITE"
    DASHED_WHITE = "DASHED_WHITE"
    DASHED_YELLOW = "DASHED_YELLOW"
    DOUBLE_SOLID_YELLOW = "DOUBLE_SOLID_YELLOW"
    DOUBLE_SOLID_WHITE = "DOUBLE_SOLID_WHITE"
    DOUBLE_DASH_YELLOW = "DOUBLE_DASH_YELLOW"
    DOUBLE_DASH_WHITE = "DOUBLE_DASH_WHITE"
    SOLID_YELLOW = "SOLID_YELLOW"
    SOLID_WHITE = "SOLID_WHITE"
    SOLID_DASH_WHITE = "SOLID_DASH_WHITE"
    SOLID_DASH_YELLOW = "SOLID_DASH_YELLOW"
    SOLID_BLUE = "SOLID_BLUE"
    NONE = "NONE"
    UNKNOWN = "UNKNOWN"


SAMPLE_RATE_HZ = 10
DT = 1.0 / SAMPLE_RATE_HZ
HISTORY_STEPS = 50
FUTURE_STEPS = 60
TOTAL_STEPS = HISTORY_STEPS + FUTURE_STEPS
CURRENT_STEP = HISTORY_STEPS - 1
AV_TRACK_ID = "AV"
SPLITS = ("train", "val", "test")

#: Order of av2's ObjectType values; a track's ``type`` code is its index here.
OBJECT_TYPES: tuple[ObjectType, ...] = tuple(ObjectType)
OBJECT_TYPE_CODE: dict[str, int] = {t.value: i for i, t in enumerate(OBJECT_TYPES)}
#: av2's TrackCategory is already an IntEnum-like Enum with values 0..3.
TRACK_CATEGORY_CODE: dict[int, int] = {c.value: c.value for c in TrackCategory}
LANE_TYPES: tuple[LaneType, ...] = tuple(LaneType)
LANE_TYPE_CODE: dict[str, int] = {t.value: i for i, t in enumerate(LANE_TYPES)}

#: Track categories AV2 scores (SCORED ∪ FOCAL): what is evaluated and submitted.
SCORED_CATEGORIES: tuple[int, ...] = (
    TrackCategory.SCORED_TRACK.value,
    TrackCategory.FOCAL_TRACK.value,
)
FOCAL_CATEGORY: int = TrackCategory.FOCAL_TRACK.value

#: Object types that move; the rest (static, background, construction, riderless bicycle,
#: unknown) are kept as context tokens but are never scored by AV2.
DYNAMIC_OBJECT_TYPES = frozenset(
    {
        ObjectType.VEHICLE,
        ObjectType.PEDESTRIAN,
        ObjectType.MOTORCYCLIST,
        ObjectType.CYCLIST,
        ObjectType.BUS,
    }
)


class Split(IntEnum):
    """Dataset splits, in the order of :data:`SPLITS`."""

    TRAIN = 0
    VAL = 1
    TEST = 2


def scenario_filenames(scenario_id: str) -> tuple[str, str]:
    """AV2's two file names of one scenario directory: (parquet, map json)."""
    return f"scenario_{scenario_id}.parquet", f"log_map_archive_{scenario_id}.json"


#: An AV2 scenario id: a UUID in its canonical lowercase 8-4-4-4-12 hex form, as AV2's own
#: directories (and ``str(uuid.UUID)``, the synthetic source) spell it. Nothing else names a
#: scenario directory.
SCENARIO_ID_PATTERN = r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}"
_SCENARIO_ID = re.compile(SCENARIO_ID_PATTERN)


def is_scenario_id(name: object) -> bool:
    """Whether ``name`` is an AV2 scenario id (:data:`SCENARIO_ID_PATTERN`, exactly)."""
    return isinstance(name, str) and _SCENARIO_ID.fullmatch(name) is not None
