"""The parameter table of the diagnosis: the fit candidates' parameters π laid out in one
vector, and the model (robot file and `Effects`) they make.

A model of the diagnosis is a tuple of candidate names (`candidates.CANDIDATES`) and one
vector π holding each candidate's parameters in that order; a per-joint candidate takes
the values the others leave.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..effects import Effects
from ..model import Model
from ..params import RobotParams
from .candidates import CANDIDATES, Change


def sizes_of(names: Sequence[str], total: int) -> list[int]:
    """Parameter count of each of `names` in a vector of `total` values (a per-joint
    candidate takes what the others leave)."""
    fixed = [0 if CANDIDATES[n].per_joint else CANDIDATES[n].size for n in names]
    rest = total - sum(fixed)
    return [rest if CANDIDATES[n].per_joint else f for n, f in zip(names, fixed, strict=True)]


def nominal_values(p: RobotParams, names: Sequence[str]) -> np.ndarray:
    """Parameter vector π of effects `names` at which the model is the robot file `p`."""
    return np.concatenate([CANDIDATES[n].nominal_for(p) for n in names]) if names else np.zeros(0)


def lower_bounds(p: RobotParams, names: Sequence[str]) -> np.ndarray:
    """Lower bounds of π."""
    return np.concatenate([CANDIDATES[n].lower_for(p.n_joints) for n in names]) if names else np.zeros(0)


def _change(p: RobotParams, names: Sequence[str], values: np.ndarray, physical: bool) -> Model:
    change = Change()
    i = 0
    for name, size in zip(names, sizes_of(names, values.size), strict=True):
        c = CANDIDATES[name]
        realise = c.physical if physical and c.physical is not None else c.realise
        realise(values[i:i + size], p, change)
        i += size
    q = p.replace(**change.robot) if change.robot else p
    return Model(q, Effects(**change.effects))


def build(p: RobotParams, names: Sequence[str], values: np.ndarray) -> Model:
    """The model of robot `p` with effects `names` at parameters `values`, as fitted (gravity
    as weights: a segment weight and a tip force)."""
    return _change(p, names, values, physical=False)


def physical_model(p: RobotParams, names: Sequence[str], values: np.ndarray) -> tuple[RobotParams, Effects]:
    """The fitted model as a robot file and `Effects` (what `hrm serve --model` runs).

    Gravity becomes SPEC §1 gravity and masses; a time delay is kept in `Effects` (the
    live estimator cannot undo it, a replay can).
    """
    model = _change(p, names, values, physical=True)
    return model.params, model.effects


def slice_of(names: Sequence[str], total: int, name: str) -> slice:
    """Where the parameters of candidate `name` lie in a vector π of `total` values."""
    i = 0
    for n, size in zip(names, sizes_of(names, total), strict=True):
        if n == name:
            return slice(i, i + size)
        i += size
    raise KeyError(name)


def values_of(names: Sequence[str], values: np.ndarray, name: str) -> np.ndarray:
    """The slice of π that belongs to candidate `name`."""
    return values[slice_of(names, values.size, name)]


def slide_keys(names: Sequence[str]) -> tuple[str, ...]:
    """The `[effects]` keys naming the slide rule the candidates `names` follow
    (`Candidate.slide_key`; none when no candidate follows the cables' slide)."""
    return tuple(dict.fromkeys(CANDIDATES[n].slide_key for n in names if CANDIDATES[n].slide_key))


def report_parameters(
    names: Sequence[str], values: np.ndarray, std: np.ndarray, name: str
) -> dict[str, object]:
    """SPEC §7 parameters of effect `name` fitted among `names`, with `<name>_std`."""
    return CANDIDATES[name].parameters(values_of(names, values, name), values_of(names, std, name))
