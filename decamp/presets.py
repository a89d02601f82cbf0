"""Named sets of params overrides: one source for the paper's setting.

A preset is a nested mapping of ``params.yaml`` keys to values. It is applied as
``-S key=value`` overrides on top of ``params.yaml`` (``dvc exp run``, any ``decamp``
command), so the defaults stay in ``params.yaml`` and the preset names only what differs:

- ``paper``: every value the DECAMP paper (section IV) states, on real AV2 with GPUs, with
  two departures that are marked: the alignment target is instance-normalised (the paper's
  literal MSE against the raw siamese target collapses the encoder; ``docs/findings.md``),
  and each training stage runs the way a GPU node wants it (:data:`GPU_LOADER`: loader
  workers, pinned memory, bf16 autocast, the losses read every 50 steps), which the paper
  does not state and which changes none of the batches.

``decamp preset paper`` prints the overrides as ``-S 'key=value'`` arguments; ``make paper``
runs them as one DVC experiment. The benchmarks take the paper's model size from here.
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from decamp.choices import (
    BatchScope,
    DataSource,
    MaskSpan,
    OffsetBase,
    Precision,
    Probabilities,
    ScoreCalibration,
    TargetNorm,
    Task,
    Winner,
)
from decamp.params import DEFAULT_PARAMS_FILE, Params, ParamsError, load_params

#: How a training stage runs on a GPU node, per rank (not in the paper): loader workers with
#: pinned memory (``decamp bench loader`` measures their scenes/s; each rank decodes only its
#: own part of the scenes, so 3 per rank are 24 on a node of 8 GPUs), bf16 autocast, and the
#: losses read off the GPU every 50 steps. None of them changes the batches or their order.
GPU_LOADER: dict[str, Any] = {
    "num_workers": 3,
    "pin_memory": True,
    "prefetch": 4,
    "precision": Precision.BF16.value,
    "log_every": 50,
}

#: The paper's setting (DECAMP, section IV) as overrides of params.yaml.
PAPER: dict[str, Any] = {
    # the paper reports one run
    "seeds": [0],
    "data": {"source": DataSource.AV2.value},
    "model": {
        "dim": 128,
        "heads": 8,
        "encoder_depth": 4,
        "regressor_depth": 2,
        "spatial_decoder_depth": 4,
        "motion_decoder_depth": 2,
        "dropout": 0.1,
    },
    "mask": {"history": 0.3, "future": 0.7, "lane": 0.5, "span": MaskSpan.RANDOM.value},
    "pretrain": {
        "epochs": 100,
        # the paper's "batch size of 32" on two A100s is per GPU, as `batch_size` is in the
        # Forecast-MAE code it builds on (whose `sync_bn` is the paper's "synchronous batch
        # normalization"): a global batch of 64 on 2 GPUs, at the paper's lr. Other GPU
        # counts: docs/gpu.md (the lr rule; batch_scope=global keeps the global batch)
        "batch_size": 32,
        "batch_scope": BatchScope.RANK.value,
        "lr": 3e-3,
        "weight_decay": 1e-2,
        "warmup_epochs": 10.0,
        "alpha": 2.0,
        "alignment": True,
        "spatial": True,
        "motion": True,
        # departure: the paper's literal target (none) collapses the encoder
        "target_norm": TargetNorm.INSTANCE.value,
        **GPU_LOADER,
    },
    "finetune": {
        "task": Task.MULTI_WORLD.value,
        "epochs": 60,
        "batch_size": 32,  # per GPU, as in pre-training
        "batch_scope": BatchScope.RANK.value,
        "lr": 3e-3,
        "weight_decay": 1e-2,
        "warmup_epochs": 10.0,
        "val_every": 1,
        "modes": 6,
        "label_fraction": 1.0,
        "winner": Winner.FDE.value,
        "offsets_from": OffsetBase.ANCHOR.value,
        "relaxed_wta": 0.0,
        "encoder_lr_scale": 1.0,
        "score_calibration": ScoreCalibration.NONE.value,
        **GPU_LOADER,
    },
    "eval": {"batch_size": 128, "probabilities": Probabilities.SCORES.value},
}

PRESETS: dict[str, dict[str, Any]] = {"paper": PAPER}


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping):
            out.update(_flatten(value, name))
        else:
            out[name] = value
    return out


def preset(name: str) -> dict[str, Any]:
    """The overrides of preset ``name`` as a nested mapping.

    Raises:
        ParamsError: no preset of that name.
    """
    if name not in PRESETS:
        raise ParamsError(f"preset {name!r}: expected one of {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def overrides(name: str) -> list[str]:
    """``key=value`` strings of preset ``name``, in the spelling of ``-S`` (YAML values)."""
    return [f"{key}={_yaml_value(value)}" for key, value in _flatten(preset(name)).items()]


def _yaml_value(value: Any) -> str:
    """One value in YAML flow style, as ``-S`` reads it (``3e-3`` -> ``0.003``, ``[0]``)."""
    text = yaml.safe_dump(value, default_flow_style=True, explicit_end=False)
    return text.removesuffix("\n...\n").strip()


def shell_args(name: str) -> str:
    """The overrides of preset ``name`` as shell-quoted ``-S 'key=value'`` arguments."""
    return " ".join(f"-S {shlex.quote(o)}" for o in overrides(name))


#: One ``key: value  # comment`` line of a params file (value and comment optional).
_LEAF = re.compile(
    r"^(?P<indent> *)(?P<key>[A-Za-z_]\w*):(?P<gap> *)(?P<value>[^#\n]*?)(?P<rest> *(#.*)?)$"
)


def apply_to_text(text: str, name: str) -> str:
    """``params.yaml``'s text with preset ``name``'s values written in, comments kept.

    Each leaf ``key: value`` line whose dotted path (from the indentation) the preset names
    gets the preset's value; nothing else changes.

    Raises:
        ParamsError: a preset key that is not a leaf line of ``text``.
    """
    wanted = _flatten(preset(name))
    lines = text.split("\n")
    path: list[tuple[int, str]] = []  # (indent, key) of the enclosing sections
    found: set[str] = set()
    for i, line in enumerate(lines):
        m = _LEAF.match(line)
        if not m:
            continue
        indent = len(m["indent"])
        while path and path[-1][0] >= indent:
            path.pop()
        dotted = ".".join([*(k for _, k in path), m["key"]])
        if not m["value"].strip():  # a section
            path.append((indent, m["key"]))
            continue
        if dotted in wanted:
            value = _yaml_value(wanted[dotted])
            lines[i] = f"{m['indent']}{m['key']}:{m['gap'] or ' '}{value}{m['rest']}"
            found.add(dotted)
    missing = sorted(set(wanted) - found)
    if missing:
        raise ParamsError(f"preset {name!r}: no line for {', '.join(missing)} in the params file")
    return "\n".join(lines)


def write_preset(name: str, params_file: Path = DEFAULT_PARAMS_FILE) -> Params:
    """Rewrite ``params_file`` with preset ``name`` applied (comments kept), atomically, after
    checking that the result validates and equals the preset's overrides."""
    from decamp import atomic
    from decamp.params import from_dict

    text = apply_to_text(params_file.read_text(), name)
    params = from_dict(yaml.safe_load(text))
    if params != preset_params(name, params_file):
        raise ParamsError(f"preset {name!r}: writing it into {params_file} changed other keys")
    atomic.write_text(params_file, text)
    return params


def preset_params(
    name: str, params_file: Path = DEFAULT_PARAMS_FILE, extra: Iterable[str] = ()
) -> Params:
    """``params_file`` with preset ``name`` (then ``extra`` overrides) applied, validated."""
    return load_params(params_file, [*overrides(name), *extra])
