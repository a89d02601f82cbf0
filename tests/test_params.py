"""Typed params: the repo's params.yaml, overrides, and the one-line errors (exit code 2)."""

from __future__ import annotations

import dataclasses
import typing
from enum import StrEnum
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from decamp import choices
from decamp.cli import app
from decamp.params import (
    ADDED_LATER,
    Params,
    ParamsError,
    describe,
    load_params,
    parse_override,
)
from decamp.presets import preset_params
from tests.conftest import PARAMS_FILE

#: The ``str`` params that are free text, not a choice.
FREE_TEXT_KEYS = {"data.path", "data.bucket", "data.endpoint"}


def _leaf_fields(cls: type = Params, prefix: str = "") -> list[tuple[str, Any, dataclasses.Field]]:
    """(dotted key, type, field) of every leaf param, nested sections walked."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        key, tp = f"{prefix}{f.name}", hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += _leaf_fields(tp, f"{key}.")
        else:
            out.append((key, tp, f))
    return out


STR_FIELDS = [(key, f) for key, tp, f in _leaf_fields() if tp is str]
CHOICE_FIELDS = [(key, f) for key, f in STR_FIELDS if key not in FREE_TEXT_KEYS]
CHOICE_KEYS = [key for key, _ in CHOICE_FIELDS]


def _get(params: Params, key: str) -> Any:
    node: Any = params
    for part in key.split("."):
        node = getattr(node, part)
    return node


def test_repo_params_load(params) -> None:
    assert params.data.source == "synthetic"
    assert params.mask.history == pytest.approx(0.3)
    assert params.finetune.modes >= 1


@pytest.mark.parametrize(
    ("override", "key", "value"),
    [
        ("mask.history=0.5", ("mask", "history"), 0.5),
        ("model.dim=128", ("model", "dim"), 128),
        ("pretrain.alignment=false", ("pretrain", "alignment"), False),
        ("data.synthetic.val=7", ("data", "synthetic", "val"), 7),
        ("data.source=local", ("data", "source"), "local"),
        ("pretrain.lr=3e-3", ("pretrain", "lr"), 0.003),
        ("transform.radius=100", ("transform", "radius"), 100.0),  # int accepted for float
    ],
    ids=["float", "int", "bool", "nested", "choice", "sci-notation", "int-as-float"],
)
def test_override_applies(override: str, key: tuple[str, ...], value: object) -> None:
    p = load_params(PARAMS_FILE, [override])
    node: object = p
    for part in key:
        node = getattr(node, part)
    assert node == value
    assert type(node) is type(value)


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("mask.histroy=0.5", "mask.histroy: unknown key; allowed here: future, history"),
        ("nosection.x=1", "nosection: unknown key"),
        ("mask.history=1.5", "mask.history: expected a value in (0, 1], got 1.5"),
        ("mask.history=0", "mask.history: expected a value in (0, 1], got 0"),
        ("model.dim=abc", "model.dim: expected an integer, got 'abc'"),
        ("model.dim=12.5", "model.dim: expected an integer, got 12.5"),
        ("pretrain.motion=3", "pretrain.motion: expected true or false, got 3"),
        ("data.source=ftp", "data.source: expected one of synthetic, local, av2, got 'ftp'"),
        ("finetune.modes=0", "finetune.modes: expected a value in [1, 64], got 0"),
        ("mask.history.x=1", "mask.history: unknown section"),
        ("novalue", "an override is written key=value"),
    ],
    ids=[
        "typo-key",
        "unknown-section",
        "above-range",
        "open-lower-bound",
        "not-int",
        "float-for-int",
        "not-bool",
        "bad-choice",
        "below-range",
        "scalar-as-section",
        "no-equals",
    ],
)
def test_override_errors_name_the_key(override: str, expected: str) -> None:
    with pytest.raises(ParamsError) as err:
        load_params(PARAMS_FILE, [override])
    assert expected in str(err.value)
    assert "\n" not in str(err.value)


def test_every_choice_field_is_backed_by_an_enum_of_decamp_choices() -> None:
    """Each str param but the free-text ones validates against a StrEnum of decamp.choices,
    and its allowed values are exactly that enum's, in its order."""
    assert {key for key, _ in STR_FIELDS} >= FREE_TEXT_KEYS
    for key, f in CHOICE_FIELDS:
        enum = f.metadata.get("enum")
        assert isinstance(enum, type) and issubclass(enum, StrEnum), key
        assert getattr(choices, enum.__name__) is enum, key
        assert f.metadata["choices"] == tuple(m.value for m in enum), key
    for key, f in STR_FIELDS:
        if key in FREE_TEXT_KEYS:
            assert "choices" not in f.metadata, key


@pytest.mark.parametrize("key", CHOICE_KEYS)
def test_repo_and_paper_choice_values_are_enum_members(key: str) -> None:
    """params.yaml's value, the paper preset's and an ADDED_LATER default are members of the
    field's enum, and stay plain strings in the typed params."""
    enum = dict(CHOICE_FIELDS)[key].metadata["enum"]
    for params in (load_params(PARAMS_FILE), preset_params("paper", PARAMS_FILE)):
        value = _get(params, key)
        assert type(value) is str
        assert value in {m.value for m in enum}
    if key in ADDED_LATER:
        assert type(ADDED_LATER[key]) is str and enum(ADDED_LATER[key]).value == ADDED_LATER[key]


@pytest.mark.parametrize("key", CHOICE_KEYS)
def test_choice_error_lists_the_enum_values(key: str) -> None:
    enum = dict(CHOICE_FIELDS)[key].metadata["enum"]
    for member in enum:
        assert _get(load_params(PARAMS_FILE, [f"{key}={member.value}"]), key) == member
    with pytest.raises(ParamsError) as err:
        load_params(PARAMS_FILE, [f"{key}=not_a_choice"])
    values = ", ".join(m.value for m in enum)
    assert str(err.value) == f"{key}: expected one of {values}, got 'not_a_choice'"


def test_missing_key_is_named(tmp_path: Path) -> None:
    raw = yaml.safe_load(PARAMS_FILE.read_text())
    del raw["mask"]["seed"]
    f = tmp_path / "params.yaml"
    f.write_text(yaml.safe_dump(raw))
    with pytest.raises(ParamsError, match=r"mask\.seed: missing from params"):
        load_params(f)


def test_parse_override_types() -> None:
    assert parse_override("a.b=1") == (["a", "b"], 1)
    assert parse_override("a=") == (["a"], "")


@pytest.mark.parametrize("command", ["download", "transform"], ids=str)
def test_cli_bad_param_exits_2_and_writes_nothing(tmp_path: Path, command: str) -> None:
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app,
        [
            command,
            "--split",
            "val",
            "--out",
            str(out),
            "--params",
            str(PARAMS_FILE),
            "-S",
            "transform.radius=-1",
            "-S",
            "data.limit=-3",
        ],
    )
    assert result.exit_code == 2
    assert "data.limit: expected a value in [0, inf], got -3" in result.output
    assert not out.exists()


def test_cli_unknown_split_exits_2(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app,
        ["download", "--split", "dev", "--out", str(tmp_path / "o"), "--params", str(PARAMS_FILE)],
    )
    assert result.exit_code == 2
    assert "--split: expected one of train, val, test" in result.output


def test_from_stored_fills_params_added_later() -> None:
    """A model file written before finetune.world_prior existed loads with the value that
    reproduces how it was trained (false: no prior); other gaps still fail."""
    from decamp.params import from_stored

    raw = dataclasses.asdict(load_params(PARAMS_FILE, ["finetune.world_prior=true"]))
    del raw["finetune"]["world_prior"]
    assert ADDED_LATER["finetune.world_prior"] is False
    assert from_stored(raw).finetune.world_prior is False
    assert "world_prior" not in raw["finetune"]  # the caller's dict is left as it was
    del raw["pretrain"]["alpha"]
    with pytest.raises(ParamsError, match=r"pretrain\.alpha: missing"):
        from_stored(raw)


#: Every removed lever at the value the code now runs, as a model file from 0bcd68b stored it.
AT_THE_FIXED_VALUE = {
    "model": {"linear_init": "xavier", "anchor_scale": 1.0},
    "pretrain": {"target": "siamese", "ema_momentum": 0.99, "vc_weight": 0.0, "output_scale": 1.0},
    "finetune": {
        "output_frame": "ego",
        "mode_init_std": 0.02,
        "freeze_encoder_epochs": 0,
        "layer_decay": 1.0,
        "output_scale": 1,
    },
}


def _stored(removed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Today's params as a model file stores them, with ``removed`` keys laid in."""
    raw = dataclasses.asdict(load_params(PARAMS_FILE))
    for section, keys in removed.items():
        raw[section].update(keys)
    return raw


def test_a_stored_file_with_removed_levers_at_the_fixed_values_loads() -> None:
    """A model file from before the removal, every removed lever at the value the code now
    runs (ema_momentum at any value: only the removed EMA target read it), loads as today's
    params; the caller's dict is left as it was."""
    from decamp.params import REMOVED, from_stored

    flat = {f"{s}.{k}" for s, keys in AT_THE_FIXED_VALUE.items() for k in keys}
    assert flat == set(REMOVED)
    raw = _stored(AT_THE_FIXED_VALUE)
    assert from_stored(raw) == load_params(PARAMS_FILE)
    assert raw["model"]["linear_init"] == "xavier"


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("model.linear_init", "trunc_normal"),
        ("model.anchor_scale", 50.0),
        ("pretrain.target", "ema"),
        ("pretrain.vc_weight", 1.0),
        ("pretrain.output_scale", 10.0),
        ("finetune.output_frame", "agent"),
        ("finetune.mode_init_std", 1.0),
        ("finetune.freeze_encoder_epochs", 5),
        ("finetune.layer_decay", 0.7),
        ("finetune.output_scale", 10.0),
        ("finetune.layer_decay", True),  # not the number 1
    ],
)
def test_a_stored_file_that_used_a_removed_lever_is_refused_in_one_line(
    key: str, value: Any
) -> None:
    from decamp.params import REMOVED_AFTER, from_stored

    section, leaf = key.split(".")
    old = _stored(AT_THE_FIXED_VALUE)
    old[section][leaf] = value
    with pytest.raises(ParamsError) as err:
        from_stored(old)
    message = str(err.value)
    assert "\n" not in message and REMOVED_AFTER == "0bcd68b"
    assert message.startswith(f"{key}: {value!r} was a lever removed after commit 0bcd68b")


def test_a_stored_file_from_before_linear_init_was_trunc_normal_and_is_refused() -> None:
    """A file from before model.linear_init existed (it holds pretrain.target, which is
    older) was trained with trunc_normal; a file from after the removal holds neither."""
    from decamp.params import from_stored

    old = _stored(AT_THE_FIXED_VALUE)
    del old["model"]["linear_init"]
    with pytest.raises(ParamsError) as err:
        from_stored(old)
    assert str(err.value).startswith(
        "model.linear_init: absent (a file from before the key: 'trunc_normal') was a lever "
        "removed after commit 0bcd68b"
    )
    assert from_stored(_stored({})) == load_params(PARAMS_FILE)


def test_a_removed_lever_in_params_or_an_override_names_the_commit() -> None:
    with pytest.raises(ParamsError) as err:
        load_params(PARAMS_FILE, ["finetune.layer_decay=1.0"])
    assert str(err.value) == (
        "finetune.layer_decay: a lever removed after commit 0bcd68b, the last commit that has "
        "it (docs/findings.md)"
    )


def test_describe_covers_every_key_of_params_yaml() -> None:
    """The docs' params tables list what validation accepts for every key params.yaml has,
    in the words of the validation's own ranges and choices."""
    allowed = describe()

    def leaves(tree: dict, prefix: str = "") -> list[str]:
        out: list[str] = []
        for key, value in tree.items():
            name = f"{prefix}{key}"
            out += leaves(value, f"{name}.") if isinstance(value, dict) else [name]
        return out

    assert set(allowed) == set(leaves(yaml.safe_load(PARAMS_FILE.read_text())))
    assert allowed["mask.history"] == "a number in (0, 1]"
    assert allowed["finetune.modes"] == "an integer in [1, 64]"
    assert allowed["mask.span"] == "one of random, block, token"
    assert allowed["transform.drop_offroad"] == "true or false"
    assert allowed["data.path"] == "a string"
    assert allowed["seeds"] == "a non-empty list of distinct integers in [0, 4294967295]"


# ----------------------------------------------------------------------- numbers at the boundary
@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("transform.radius=nan", "transform.radius: expected a finite number, got nan"),
        ("transform.radius=.nan", "transform.radius: expected a finite number, got nan"),
        ("transform.radius=inf", "transform.radius: expected a finite number, got inf"),
        ("transform.radius=.inf", "transform.radius: expected a finite number, got inf"),
        ("pretrain.lr=nan", "pretrain.lr: expected a finite number, got nan"),
        ("finetune.grad_clip=1e400", "finetune.grad_clip: expected a finite number, got inf"),
        ("mask.history=-.inf", "mask.history: expected a finite number, got -inf"),
        (f"eval.miss_threshold={10**400}", "eval.miss_threshold: expected a finite number"),
        ("data.seed=4294967296", "data.seed: expected a value in [0, 4294967295], got 4294967296"),
        ("mask.seed=-1", "mask.seed: expected a value in [0, 4294967295], got -1"),
        ("pretrain.seed=18446744073709551616", "pretrain.seed: expected a value in [0,"),
        ("finetune.seed=4294967296", "finetune.seed: expected a value in [0, 4294967295]"),
        ("seeds=[0, 4294967296]", "seeds[1]: expected a value in [0, 4294967295]"),
    ],
    ids=lambda v: v if "=" in v else "",
)
def test_non_finite_numbers_and_seeds_past_32_bits_are_refused(
    override: str, expected: str
) -> None:
    with pytest.raises(ParamsError) as err:
        load_params(PARAMS_FILE, [override])
    assert expected in str(err.value) and "\n" not in str(err.value)


def test_the_largest_seed_is_accepted() -> None:
    p = load_params(PARAMS_FILE, ["seeds=[0, 4294967295]", "data.seed=4294967295"])
    assert p.seeds == (0, 2**32 - 1) and p.data.seed == 2**32 - 1


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["transform", "--split", "val", "-S", "transform.radius=nan"], "transform.radius"),
        (["transform", "--split", "val", "-S", "transform.radius=inf"], "transform.radius"),
        (["pretrain", "-S", "pretrain.lr=nan"], "pretrain.lr: expected a finite number"),
        (["download", "--split", "val", "--seed", "4294967296"], "data.seed: expected a value"),
        (["mask", "-S", "mask.seed=4294967296"], "mask.seed: expected a value in [0,"),
        (
            ["pretrain", "-S", "model.dim=4096", "-S", "model.encoder_depth=64"],
            "parameters, more than the 1e+09 allowed",
        ),
    ],
    ids=["radius-nan", "radius-inf", "lr-nan", "seed-2**32", "mask-seed-2**32", "model-size"],
)
def test_cli_refuses_them_in_one_line_with_exit_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], expected: str
) -> None:
    monkeypatch.chdir(tmp_path)  # any output would land here
    result = CliRunner().invoke(app, [*args, "--params", str(PARAMS_FILE)])
    assert result.exit_code == 2, result.output
    (line,) = result.output.strip().splitlines()
    assert line.startswith("decamp: error: ") and expected in line
    assert list(tmp_path.iterdir()) == []


def test_the_same_checks_apply_to_stored_params() -> None:
    import dataclasses

    from decamp.params import from_stored

    raw = dataclasses.asdict(load_params(PARAMS_FILE))
    for section, key, value, expected in [
        ("pretrain", "lr", float("nan"), "pretrain.lr: expected a finite number, got nan"),
        ("transform", "radius", float("inf"), "transform.radius: expected a finite number"),
        ("finetune", "seed", 2**32, "finetune.seed: expected a value in [0,"),
        ("model", "dim", 4096, "parameters, more than the 1e+09 allowed"),
    ]:
        bad = yaml.safe_load(yaml.safe_dump(raw))
        bad[section][key] = value
        if section == "model":
            bad["model"]["encoder_depth"] = 64
        with pytest.raises(ParamsError) as err:
            from_stored(bad)
        assert expected in str(err.value)


MODEL_SIZES = [
    # dim, encoder / regressor / spatial / motion depths, mlp_ratio
    (8, (1, 1, 1, 1), 1.0),  # the smallest dim allowed
    (16, (1, 1, 1, 1), 4.0),
    (64, (2, 1, 1, 1), 4.0),  # params.yaml
    (128, (4, 2, 4, 2), 4.0),  # the paper
    (64, (1, 3, 1, 2), 1.0),
    (32, (1, 1, 1, 1), 16.0),
]


@pytest.mark.parametrize(("dim", "depths", "ratio"), MODEL_SIZES, ids=str)
def test_the_size_estimate_bounds_the_built_models(
    dim: int, depths: tuple[int, int, int, int], ratio: float
) -> None:
    """The estimate is at least every model's count (pre-training, the
    forecaster) and at most twice the largest: a cap on it is a cap on the weights."""
    import dataclasses

    from decamp.model.forecast import MultiWorldForecaster
    from decamp.model.pretrain import DecampPretrain
    from decamp.params import estimated_parameters

    p = load_params(PARAMS_FILE)
    model = dataclasses.replace(
        p.model,
        dim=dim,
        heads=2,
        encoder_depth=depths[0],
        regressor_depth=depths[1],
        spatial_decoder_depth=depths[2],
        motion_decoder_depth=depths[3],
        mlp_ratio=ratio,
    )
    pretrain = DecampPretrain(model, 20)
    forecaster = MultiWorldForecaster.from_params(model, p.finetune)
    counts = [sum(t.numel() for t in m.parameters()) for m in (pretrain, forecaster)]
    assert max(counts) <= estimated_parameters(model) <= 2 * max(counts)


def test_a_model_file_from_before_the_ingest_caps_still_loads() -> None:
    import dataclasses

    from decamp.params import from_stored

    raw = dataclasses.asdict(load_params(PARAMS_FILE))
    for key in ("max_track_rows", "max_track_bytes", "max_map_bytes"):
        del raw["transform"][key]
    assert from_stored(raw).transform == load_params(PARAMS_FILE).transform
