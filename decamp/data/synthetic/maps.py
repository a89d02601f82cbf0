"""The AV2 log-map archive (map JSON) of the road network, in city coordinates.

The JSON needs one dict per point and per element: they are built by comprehensions over
already-transformed coordinate lists.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from decamp.data.synthetic.constants import (
    AREA_ID_RANGE,
    LANE_ID_RANGE,
    LANE_TYPES,
    MAP_DECIMALS,
    MAP_ID_MAX_GAP,
)
from decamp.data.synthetic.frame import CityFrame
from decamp.data.synthetic.roads import Road


def _element_ids(rng: np.random.Generator, id_range: tuple[int, int], n: int) -> list[int]:
    """``n`` distinct increasing ids within ``id_range``."""
    first = int(rng.integers(id_range[0], id_range[1] - MAP_ID_MAX_GAP * (n + 1)))
    return (first + np.cumsum(rng.integers(1, MAP_ID_MAX_GAP, size=n))).tolist()


def map_json(rng: np.random.Generator, road: Road, frame: CityFrame) -> dict[str, Any]:
    """AV2's log-map archive of the road, in city coordinates, with random element ids."""
    lanes = road.lanes
    L, C, D = len(lanes.centerline), len(road.crossings), len(road.areas)
    polylines = [
        *lanes.centerline,
        *lanes.left,
        *lanes.right,
        *road.crossings.reshape(-1, 2, 2),
        *road.areas,
    ]
    sizes = np.array([len(p) for p in polylines])
    xy = np.concatenate(polylines)
    on_ground = np.repeat(np.arange(len(polylines)) >= L, sizes)  # AV2 centerlines: z = 0
    z = on_ground * (frame.z0 + xy @ frame.slope)
    # Columns, not rows: three flat lists (no list per point) zipped into the point dicts.
    xs, ys, zs = np.round(np.column_stack([frame.points(xy), z]), MAP_DECIMALS).T.tolist()
    points = [{"x": x, "y": y, "z": z} for x, y, z in zip(xs, ys, zs, strict=True)]
    bounds = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    lists = [points[a:b] for a, b in itertools.pairwise(bounds)]
    center, left, right = lists[:L], lists[L : 2 * L], lists[2 * L : 3 * L]
    edges, areas = lists[3 * L : 3 * L + 2 * C], lists[3 * L + 2 * C :]
    ids = _element_ids(rng, LANE_ID_RANGE, L)
    other = _element_ids(rng, AREA_ID_RANGE, C + D)
    successors = [[ids[j] for j in succ] for succ in lanes.successors]
    predecessors: list[list[int]] = [[] for _ in range(L)]
    for i, succ in enumerate(lanes.successors):
        for j in succ:
            predecessors[j].append(ids[i])
    left_nb = [ids[k] if k >= 0 else None for k in lanes.left_neighbor]
    right_nb = [ids[k] if k >= 0 else None for k in lanes.right_neighbor]
    lane_types = [LANE_TYPES[k].value for k in lanes.lane_type]
    lane_segments = {
        str(ids[i]): {
            "centerline": center[i],
            "id": ids[i],
            "is_intersection": lanes.is_intersection[i],
            "lane_type": lane_types[i],
            "left_lane_boundary": left[i],
            "left_lane_mark_type": lanes.left_mark[i],
            "left_neighbor_id": left_nb[i],
            "predecessors": predecessors[i],
            "right_lane_boundary": right[i],
            "right_lane_mark_type": lanes.right_mark[i],
            "right_neighbor_id": right_nb[i],
            "successors": successors[i],
        }
        for i in range(L)
    }
    crossings = {
        str(other[k]): {"edge1": edges[2 * k], "edge2": edges[2 * k + 1], "id": other[k]}
        for k in range(C)
    }
    drivable = {
        str(other[C + k]): {"area_boundary": areas[k], "id": other[C + k]} for k in range(D)
    }
    return {
        "drivable_areas": drivable,
        "lane_segments": lane_segments,
        "pedestrian_crossings": crossings,
    }
