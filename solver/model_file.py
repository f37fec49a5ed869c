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

from pathlib import Path

from .effects import Effects
from .measurement import NO_MEASUREMENT, Measurement
from .params import RobotParams
from .toml_file import located, read_toml, table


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


def read_model_file(path: str | Path) -> tuple[RobotParams, Effects, Measurement]:
    """Robot parameters, effects and measuring system of a model file, read once (a plain
    robot file has no effects and an identity registration with unknown noise).
    ValueError naming the file, the line and the key of the first thing wrong."""
    data, text = read_toml(path)
    effects = table(data, "effects", path)
    measurement = table(data, "measurement", path)
    robot = {k: v for k, v in data.items() if k not in ("effects", "measurement")}
    if "robot" in robot:
        robot = table(robot, "robot", path)
    keys = [*robot, *effects, *measurement]
    keys += [k for sub in measurement.values() if isinstance(sub, dict) for k in sub]
    try:
        return (RobotParams.from_dict(robot), Effects.from_dict(effects),
                Measurement.from_dict(measurement))
    except (ValueError, TypeError) as exc:
        raise located(path, text, keys, ValueError(str(exc))) from None


def load_measurement(path: str | Path) -> Measurement:
    """The measuring system a model file describes (identity registration, unknown noise
    when it has no `[measurement]` table)."""
    return read_model_file(path)[2]


def load_model(path: str | Path) -> tuple[RobotParams, Effects]:
    """Robot parameters and effects of a model file (a plain robot file has no effects);
    its `[measurement]` tables are `load_measurement`'s."""
    return read_model_file(path)[:2]
