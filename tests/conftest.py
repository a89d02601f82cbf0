"""Shared fixtures and config: the repo's params, the tiny pipeline config, the real AV2
sample scenario, one-thread torch.

The sample lives in ``tests/data/av2-sample/`` (one Argoverse 2 scenario, CC BY-NC-SA 4.0,
© Argo AI; see its NOTICE.md), so a fresh clone runs every test with nothing beside it.
The model tests' tiny model and batch builders are in :mod:`tests.batches`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from decamp.params import Params, TransformParams, load_params

REPO = Path(__file__).resolve().parents[1]
PARAMS_FILE = REPO / "params.yaml"
SAMPLE_ROOT = REPO / "tests" / "data" / "av2-sample"
SAMPLE_SPLIT = SAMPLE_ROOT / "train"
SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SAMPLE_DIR = SAMPLE_SPLIT / SAMPLE_ID

#: The tiny pipeline: params.yaml with these overrides runs every stage, end to end, in
#: seconds (a few synthetic scenes, a 16-wide one-block model, one epoch).
TINY: dict[str, Any] = {
    "data": {"synthetic": {"train": 16, "val": 6, "test": 4}},
    "transform": {"chunk_scenes": 8, "shard_chunks": 2},
    "mask": {"views": 2},
    "model": {
        "dim": 16,
        "heads": 2,
        "encoder_depth": 1,
        "regressor_depth": 1,
        "spatial_decoder_depth": 1,
        "motion_decoder_depth": 1,
    },
    "pretrain": {"epochs": 1, "batch_size": 4},
    "finetune": {"epochs": 1, "batch_size": 4, "label_fraction": 0.5},
    "eval": {"batch_size": 4, "figure_scenes": 2},
}


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` laid on top: a mapping in both merges key by key, any other
    value of ``over`` replaces (or adds) the key. Neither argument is changed."""
    out = dict(base)
    for key, value in over.items():
        both = isinstance(value, Mapping) and isinstance(base.get(key), Mapping)
        out[key] = merge(base[key], value) if both else value
    return out


def small_transform() -> TransformParams:
    """params.yaml's transform in chunks of 8 scenes and shards of 2 chunks: the tests' small
    synthetic stores, so that a few dozen scenes still span several chunks and shards."""
    return replace(load_params(PARAMS_FILE).transform, chunk_scenes=8, shard_chunks=2)


def tiny_params(over: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The repo's params.yaml as plain data with :data:`TINY`, then ``over``, laid on top."""
    return merge(merge(yaml.safe_load(PARAMS_FILE.read_text()), TINY), over or {})


@pytest.fixture(scope="session")
def params() -> Params:
    return load_params(PARAMS_FILE)


@pytest.fixture
def one_thread() -> Iterator[None]:
    """torch on one intra-op thread for the test (restored after): tiny models gain nothing
    from threads, and lose a lot on a busy machine. Use it module-wide with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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
    from decamp.data.transform import transform_with_params
    from decamp.params import MaskParams

    root = tmp_path_factory.mktemp("synthetic")
    counts = {"train": 24, "val": 8, "test": 6}
    out: dict[str, Path] = {}
    for split, count in counts.items():
        raw = root / "raw" / split
        write_synthetic_split(raw, split, count, seed=0)
        scenes = root / "scenes" / split
        transform_with_params(raw, scenes, small_transform(), split=split)
        out[split] = scenes
        out[f"raw_{split}"] = raw
    out["masks"] = root / "masks" / "train"
    mask = MaskParams(history=0.3, future=0.7, lane=0.5, views=2, seed=0, span="random")
    build_mask_cache(out["train"], out["masks"], mask)
    return out
