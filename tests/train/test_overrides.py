"""TrainConfig as the one schema of a run: the train CLIs' flags and --set map onto its fields
(train/overrides.py), with its defaults, and every field, the model's included, can be set."""

import dataclasses

import pytest

from dm_jax.config import EncoderConfig, ModelConfig
from train.cli import build_parser, train_config
from train.loop import PHASE_DEFAULTS, TrainConfig
from train.overrides import NOT_SET, set_fields


def cli_config(phase, *extra):
    args = build_parser(phase).parse_args(["--workdir", "w", "--data", "a", "b", "--steps", "3", *extra])
    return train_config(phase, args)


@pytest.mark.parametrize("phase", [1, 2])
def test_flags_left_out_are_trainconfigs_defaults(phase):
    expected = TrainConfig(workdir="w", data=("a", "b"), phase=phase, steps=3)
    assert cli_config(phase) == expected
    assert (expected.lr, expected.batch_size) == (PHASE_DEFAULTS[phase]["lr"], PHASE_DEFAULTS[phase]["batch_size"])


def test_flags_and_set_reach_every_kind_of_field():
    cfg = cli_config(
        2,
        "--variant", "il_only", "--lr", "3e-4", "--no-augment", "--tail-windows", "--tokenization", "single",
        "--set", "curriculum_stages=5", "clip_norm=none", "b2=0.99", "bf16=true", "data_weights=1,2",
        "model.privileged_state=3", "model.encoder.gelu=tanh", "model.d_model=64",
    )  # fmt: skip
    assert (cfg.variant, cfg.lr, cfg.augment, cfg.tail_windows) == ("il_only", 3e-4, False, True)
    assert (cfg.curriculum_stages, cfg.clip_norm, cfg.b2, cfg.bf16, cfg.data_weights) == (
        5,
        None,
        0.99,
        True,
        (1.0, 2.0),
    )
    assert cfg.model_overrides == {
        "tokenization": "single",
        "privileged_state": 3,
        "d_model": 64,
        "encoder": {"gelu": "tanh"},
    }


def test_every_trainconfig_and_model_field_reads_back_from_its_text():
    """Each field's default, written as --set writes it, reads back as that default: no field
    is out of reach of the command line."""
    for f in dataclasses.fields(TrainConfig):
        if f.name in NOT_SET or f.default is dataclasses.MISSING or f.default is None:
            continue
        text = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else str(f.default).lower()
        assert set_fields({}, [(f.name, text)]) == {f.name: f.default}, f.name
    for cls, prefix in ((ModelConfig, "model."), (EncoderConfig, "model.encoder.")):
        for f in dataclasses.fields(cls):
            if f.name == "encoder":
                continue
            got = set_fields({}, [(prefix + f.name, str(f.default))])["model_overrides"]
            assert (got["encoder"] if cls is EncoderConfig else got) == {f.name: f.default}, f.name


def test_bad_keys_and_values_are_named():
    with pytest.raises(ValueError, match="TrainConfig has no field 'lr_max'"):
        set_fields({}, [("lr_max", "1")])
    with pytest.raises(ValueError, match="--set steps=many: expected an integer"):
        set_fields({}, [("steps", "many")])
    with pytest.raises(ValueError, match="--set bf16=maybe: expected true or false"):
        set_fields({}, [("bf16", "maybe")])
    with pytest.raises(ValueError, match="ModelConfig has no field 'depth'"):
        set_fields({}, [("model.depth", "2")])
    with pytest.raises(ValueError, match="expected one of multi, single, state_only"):
        set_fields({}, [("model.tokenization", "many")])
    with pytest.raises(SystemExit):
        build_parser(1).parse_args(["--workdir", "w", "--data", "a", "--steps", "1", "--set", "no-equals-sign"])
