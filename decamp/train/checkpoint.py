"""Self-describing, atomically written training checkpoints and model files.

A checkpoint (``last.pt`` / ``best.pt``) is a plain dict loadable with
``torch.load(path, weights_only=True)``:

============== ==============================================================
``format``     ``"decamp-checkpoint"`` (model files: ``"decamp-model"``)
``version``    :data:`FORMAT_VERSION`
``model``      state dict of the unwrapped model
``optimizer``  optimizer state dict
``scheduler``  LambdaLR state dict
``epoch``      epochs completed
``global_step`` optimizer steps completed
``rng``        RNG states of rank 0 (python ``random``, numpy, torch CPU, CUDA)
``params``     the whole params dict of the run
``train``      the train section actually used (a ``TrainParams`` as a dict)
``best``       ``{"metric", "value", "epoch"}`` of the best epoch so far
``metrics``    the last epoch's metrics (``train/epoch/<term>``, ``val/<term>``)
``world_size`` ranks of the run; ``torch`` the torch version
============== ==============================================================

Every file is written to a temporary name in its directory, fsynced, then renamed over the
target (``os.replace``), so a run killed while writing never leaves a truncated file.
"""

from __future__ import annotations

import random
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from decamp import atomic
from decamp.params import NEUTRAL_LEAVES

CHECKPOINT_FORMAT = "decamp-checkpoint"
MODEL_FORMAT = "decamp-model"
FORMAT_VERSION = 1
#: Params sections that never change what a run computes.
RESUME_IGNORED_SECTIONS = frozenset({"eval"})
#: Differing keys shown in full in an error message before the rest are counted.
SHOWN_KEYS = 12


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read, or does not belong to this run."""


def save_atomic(obj: Mapping[str, Any], path: Path) -> None:
    """``torch.save(obj)`` to ``path`` atomically (:func:`decamp.atomic.atomic_file`)."""
    with atomic.atomic_file(path) as tmp, tmp.open("wb") as fh:
        torch.save(dict(obj), fh)


def copy_atomic(src: Path, dst: Path) -> None:
    """Copy ``src`` over ``dst`` atomically (:func:`decamp.atomic.atomic_file`)."""
    with atomic.atomic_file(dst) as tmp:
        shutil.copyfile(src, tmp)


def load_file(
    path: Path, expected_format: str, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load a checkpoint or model file and check its ``format``, ``version`` and the keys
    every reader needs (``model``, and ``params`` as a mapping).

    Raises:
        CheckpointError: missing, unreadable, not a ``expected_format`` file of this version,
            or lacking a required key (the file and the key are named).
    """
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file
        raise CheckpointError(f"{path}: cannot be read as a torch file ({exc})") from exc
    if not isinstance(obj, dict) or obj.get("format") != expected_format:
        found = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(f"{path}: expected a {expected_format!r} file, found {found!r}")
    if obj.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: {expected_format} version {obj.get('version')!r}, "
            f"this code reads {FORMAT_VERSION}"
        )
    required = ("model", "params")  # the weights, and the params that say what they are
    missing = [key for key in required if key not in obj]
    if missing:
        raise CheckpointError(f"{path}: a {expected_format} file without {missing[0]!r}")
    if not isinstance(obj["params"], Mapping):
        found = type(obj["params"]).__name__
        raise CheckpointError(f"{path}: 'params' is a {found}, expected a mapping of sections")
    return obj


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a training checkpoint (see the module docstring for its keys)."""
    return load_file(path, CHECKPOINT_FORMAT, map_location)


def load_model_file(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a stage's final model file (``model``, ``params``, ``train``, ``epoch``, ...)."""
    return load_file(path, MODEL_FORMAT, map_location)


def capture_rng() -> dict[str, Any]:
    """RNG states of python ``random``, numpy's global generator, torch CPU and every CUDA device.

    Returns:
        A dict of plain values and tensors (safe for ``weights_only`` loading).
    """
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {
            "name": str(name),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng`. CUDA states are restored when the device count matches."""
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))
    npy = state["numpy"]
    keys = npy["keys"].numpy().astype(np.uint32)
    np.random.set_state((npy["name"], keys, npy["pos"], npy["has_gauss"], npy["cached_gaussian"]))
    torch.set_rng_state(state["torch"].cpu())
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            out.update(flatten(value, name))
        else:
            out[name] = value
    return out


def _matters(key: str, sections: Iterable[str] | None) -> bool:
    head, _, _ = key.partition(".")
    leaf = key.rsplit(".", 1)[-1]
    if leaf in NEUTRAL_LEAVES:
        return False
    if sections is None:
        return head not in RESUME_IGNORED_SECTIONS
    return head in set(sections)


def params_differences(
    stored: Mapping[str, Any], current: Mapping[str, Any], sections: Iterable[str] | None = None
) -> list[str]:
    """Dotted keys whose values differ between two params dicts, as ``key: old -> new``.

    Args:
        stored: params saved in a checkpoint.
        current: params of this run.
        sections: top-level sections compared; ``None`` = every section but
            :data:`RESUME_IGNORED_SECTIONS`. Leaves in :data:`decamp.params.NEUTRAL_LEAVES`
            (worker counts, validation cadence) are never compared.

    Returns:
        Sorted descriptions; empty when the runs agree. A key present on one side only shows
        ``<missing>`` on the other.
    """
    old, new = flatten(stored), flatten(current)
    missing = "<missing>"
    sections = None if sections is None else tuple(sections)
    keys = sorted(k for k in set(old) | set(new) if _matters(k, sections))
    return [
        f"{k}: {old.get(k, missing)!r} -> {new.get(k, missing)!r}"
        for k in keys
        if old.get(k, missing) != new.get(k, missing)
    ]


def describe_differences(path: Path, diffs: list[str]) -> str:
    """One error message naming the differing keys and the two ways out."""
    shown = "; ".join(diffs[:SHOWN_KEYS])
    more = f" (and {len(diffs) - SHOWN_KEYS} more)" if len(diffs) > SHOWN_KEYS else ""
    return (
        f"{path} was written with other params, so it cannot be resumed: {shown}{more}. "
        f"Delete {path.parent} to train from scratch with the new params, or restore the old ones."
    )
