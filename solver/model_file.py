"""Fitted model files: a robot TOML (SPEC §1 keys) plus `[effects]` and `[discovered]` tables.

`hrm diagnose --model-out` writes one, `hrm serve --model` runs it:

    n_joints = 10
    pretension = 6.1
    ...
    [effects]
    cable_friction = 0.1
    force_bias = [0.0, 0.0, 0.02]
    [discovered]
    joint_5_moment = 0.0098
    frozen_at = 84.2

`[discovered]` holds the coefficients (SI) of the diagnosis' dictionary terms outside the
library (SPEC §7 `discovered`, `solver.effects.discovered`), and `frozen_at`: the time (s
after the recording's start) at which the live estimator runs the drift terms.
"""

from __future__ import annotations

from pathlib import Path

from .effects import Effects
from .measurement import NO_MEASUREMENT, Measurement
from .params import RobotParams
from .toml_file import located, read_toml, table

#: the `[discovered]` key of the time (s after the recording's start) the drifts are frozen at
FROZEN_AT = "frozen_at"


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
    values = effects.to_dict()
    terms = values.pop("discovered", {})
    frozen = values.pop("discovered_frozen_at", 0.0)
    table = "".join(f"{k} = {_value(v)}\n" for k, v in values.items())
    found = "".join(f"{k} = {_value(v)}\n" for k, v in terms.items())
    if found:
        found = ("\n[discovered]\n" + found + f"{FROZEN_AT} = {_value(frozen)}\n")
    return (head + p.to_toml() + ("\n[effects]\n" + table if table else "") + found
            + measurement.to_toml())


def read_model_file(path: str | Path) -> tuple[RobotParams, Effects, Measurement]:
    """Robot parameters, effects and measuring system of a model file, read once (a plain
    robot file has no effects and an identity registration with unknown noise).
    ValueError naming the file, the line and the key of the first thing wrong."""
    data, text = read_toml(path)
    effects = table(data, "effects", path)
    found = dict(table(data, "discovered", path))
    measurement = table(data, "measurement", path)
    robot = {k: v for k, v in data.items() if k not in ("effects", "discovered", "measurement")}
    if "robot" in robot:
        robot = table(robot, "robot", path)
    keys = [*robot, *effects, *found, *measurement]
    keys += [k for sub in measurement.values() if isinstance(sub, dict) for k in sub]
    if found:  # the terms and the time the drifts are frozen at, as the unit's two keys
        effects = {**effects, "discovered_frozen_at": found.pop(FROZEN_AT, 0.0), "discovered": found}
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
