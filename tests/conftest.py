"""Shared fixtures: the repo's params, the real AV2 sample scenario.

The sample lives in ``tests/data/av2-sample/`` (one Argoverse 2 scenario, CC BY-NC-SA 4.0,
© Argo AI; see its NOTICE.md), so a fresh clone runs every test with nothing beside it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from decamp.params import Params, load_params

REPO = Path(__file__).resolve().parents[1]
PARAMS_FILE = REPO / "params.yaml"
SAMPLE_ROOT = REPO / "tests" / "data" / "av2-sample"
SAMPLE_SPLIT = SAMPLE_ROOT / "train"
SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SAMPLE_DIR = SAMPLE_SPLIT / SAMPLE_ID


@pytest.fixture(scope="session")
def params() -> Params:
    return load_params(PARAMS_FILE)


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    assert SAMPLE_DIR.is_dir(), f"the real AV2 sample is part of the repository: {SAMPLE_DIR}"
    return SAMPLE_DIR


@pytest.fixture(scope="session")
def synthetic_stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A few synthetic scenes per split, downloaded, transformed and masked (small chunks).

    Returns:
        ``raw/<split>``, ``scenes/<split>`` and ``masks`` paths keyed ``raw_train``,
        ``train``, ``val``, ``test``, ``masks``.
    """
    from decamp.data.masking import build_mask_cache
    from decamp.data.synthetic import write_synthetic_split
    from decamp.data.transform import transform_split
    from decamp.params import MaskParams

    root = tmp_path_factory.mktemp("synthetic")
    counts = {"train": 24, "val": 8, "test": 6}
    out: dict[str, Path] = {}
    for split, count in counts.items():
        raw = root / "raw" / split
        write_synthetic_split(raw, split, count, seed=0)
        scenes = root / "scenes" / split
        transform_split(
            raw,
            scenes,
            split=split,
            radius=150.0,
            lane_points=20,
            drop_offroad=False,
            offroad_distance=5.0,
            chunk_scenes=8,
            shard_chunks=2,
            workers=1,
            strict=False,
            progress=False,
        )
        out[split] = scenes
        out[f"raw_{split}"] = raw
    out["masks"] = root / "masks" / "train"
    mask = MaskParams(history=0.3, future=0.7, lane=0.5, views=2, seed=0, span="random")
    build_mask_cache(out["train"], out["masks"], mask)
    return out
