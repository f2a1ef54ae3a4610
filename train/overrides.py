"""KEY=VALUE overrides of a TrainConfig and of the model config it trains: the train CLIs' `--set`.

    set_fields({}, [("curriculum_stages", "10"), ("model.privileged_state", "3"), ("model.encoder.gelu", "tanh")])
    -> {"curriculum_stages": 10, "model_overrides": {"privileged_state": 3, "encoder": {"gelu": "tanh"}}}

A key is a TrainConfig field, or `model.` and a ModelConfig field (`model.encoder.` and an
EncoderConfig field): every setting of a run, the model's included, can be given. A value is
read as its field's type says (`none` for None, `true` / `false` for a flag, commas between
the items of a tuple); an unknown key or a value of the wrong type is an error naming both.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any

from dm_jax.config import EncoderConfig, ModelConfig
from train.loop import TrainConfig

MODEL = "model."
# the TrainConfig fields that --set does not take: model_overrides is written as model.KEY
NOT_SET = ("model_overrides",)


def parse_pair(text: str) -> tuple[str, str]:
    """KEY=VALUE -> (KEY, VALUE), for argparse's `type=`."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        import argparse

        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, e.g. curriculum_stages=10")
    return key, value


@functools.cache
def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def read_value(hint, text: str, what: str):
    """`text` as a value of type `hint` (int, float, bool, str, a Literal, X | None, tuple[X, ...])."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if text.lower() == "none" and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return read_value(arg, text, what)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0])
    if origin is tuple:
        return tuple(read_value(args[0], item.strip(), what) for item in text.split(",") if item.strip())
    if origin is typing.Literal:
        if text not in args:
            raise ValueError(f"{what}: expected one of {', '.join(map(str, args))}, got {text!r}")
        return text
    if hint is bool:
        if text.lower() not in ("true", "false"):
            raise ValueError(f"{what}: expected true or false, got {text!r}")
        return text.lower() == "true"
    if hint in (int, float, str):
        try:
            return hint(text)
        except ValueError:
            raise ValueError(f"{what}: expected {'an integer' if hint is int else 'a number'}, got {text!r}") from None
    raise ValueError(f"{what}: a {hint} cannot be given as KEY=VALUE")


def _model_field(path: list[str], text: str, what: str) -> dict:
    """The model_overrides entry of `model.<path>=text`, e.g. {"encoder": {"gelu": "tanh"}}."""
    cls, head = ModelConfig, path[0]
    if head == "encoder" and len(path) == 2:
        cls, head = EncoderConfig, path[1]
    elif len(path) != 1 or head == "encoder":
        raise ValueError(f"{what}: a model key is model.FIELD or model.encoder.FIELD")
    names = [f.name for f in dataclasses.fields(cls) if f.name != "encoder"]
    if head not in names:
        raise ValueError(f"{what}: {cls.__name__} has no field {head!r}; its fields: {', '.join(names)}")
    value = read_value(_hints(cls)[head], text, what)
    return {"encoder": {head: value}} if cls is EncoderConfig else {head: value}


def set_fields(values: dict, pairs) -> dict:
    """`values` (TrainConfig keyword arguments) with the (KEY, VALUE) pairs applied, later pairs
    winning; model keys go into values["model_overrides"]."""
    out = dict(values)
    fields = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in NOT_SET]
    for key, text in pairs:
        what = f"--set {key}={text}"
        if key.startswith(MODEL):
            entry = _model_field(key.removeprefix(MODEL).split("."), text, what)
            model = dict(out.get("model_overrides") or {})
            if "encoder" in entry:
                entry = {"encoder": {**model.get("encoder", {}), **entry["encoder"]}}
            out["model_overrides"] = {**model, **entry}
        elif key in fields:
            out[key] = read_value(_hints(TrainConfig)[key], text, what)
        else:
            raise ValueError(f"{what}: TrainConfig has no field {key!r}; its fields: {', '.join(fields)}")
    return out
