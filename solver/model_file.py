"""Fitted model files: a robot TOML (SPEC §1 keys) plus an `[effects]` table.

`hrm diagnose --model-out` writes one, `hrm serve --model` runs it:

    n_joints = 10
    pretension = 6.1
    ...
    [effects]
    cable_friction = 0.1
    force_bias = [0.0, 0.0, 0.02]
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from .effects import Effects
from .measurement import NO_MEASUREMENT, Measurement
from .params import RobotParams


def _value(v: object) -> str:
    """A TOML literal of a number, a word or a list of numbers."""
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(float(v))


def model_toml(
    p: RobotParams, effects: Effects, comment: str = "", measurement: Measurement = NO_MEASUREMENT
) -> str:
    """TOML text of robot `p` with an `[effects]` table of the non-zero effects and the
    `[measurement]` tables (tracker registration, noise levels) when known."""
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    table = "".join(f"{k} = {_value(v)}\n" for k, v in effects.to_dict().items())
    return head + p.to_toml() + ("\n[effects]\n" + table if table else "") + measurement.to_toml()


def _read(path: str | Path) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def load_measurement(path: str | Path) -> Measurement:
    """The measuring system a model file describes (identity registration, unknown noise
    when it has no `[measurement]` table)."""
    try:
        return Measurement.from_dict(_read(path).get("measurement", {}))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def load_model(path: str | Path) -> tuple[RobotParams, Effects]:
    """Robot parameters and effects of a model file (a plain robot file has no effects);
    its `[measurement]` tables are `load_measurement`'s."""
    data = _read(path)
    effects = data.pop("effects", {})
    data.pop("measurement", None)
    if "robot" in data and isinstance(data["robot"], dict):
        data = data["robot"]
    try:
        return RobotParams.from_dict(data), Effects.from_dict(effects)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
