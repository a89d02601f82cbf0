"""decamp.constants spells av2's enums itself (so the CLI does not import av2): they must be
av2's, member by member and in order."""

from __future__ import annotations

from enum import Enum

import pytest
from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory
from av2.map.lane_segment import LaneMarkType, LaneType

from decamp import constants


@pytest.mark.parametrize(
    ("ours", "theirs"),
    [
        (constants.ObjectType, ObjectType),
        (constants.TrackCategory, TrackCategory),
        (constants.LaneType, LaneType),
        (constants.LaneMarkType, LaneMarkType),
    ],
    ids=["ObjectType", "TrackCategory", "LaneType", "LaneMarkType"],
)
def test_the_enums_are_av2_s(ours: type[Enum], theirs: type[Enum]) -> None:
    assert [(m.name, m.value) for m in ours] == [(m.name, m.value) for m in theirs]
    for mine, its in zip(ours, theirs, strict=True):
        assert mine == its.value  # a member compares equal to av2's value


@pytest.mark.parametrize(
    "module",
    # the CLI (every command's start) and the synthetic writer (every spawned generator worker)
    ["decamp.cli", "decamp.data.synthetic.writer"],
)
def test_importing_does_not_import_av2_or_torch(module: str) -> None:
    import subprocess
    import sys

    code = f"import sys, {module}; print(sorted(m for m in ('av2', 'torch') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_submission_columns_are_av2_s() -> None:
    from av2.datasets.motion_forecasting.eval.submission import SUBMISSION_COL_NAMES

    from decamp.eval.submission import SUBMISSION_COL_NAMES as OURS

    assert list(SUBMISSION_COL_NAMES) == OURS
