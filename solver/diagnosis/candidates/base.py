"""What a fit candidate is: one way the diagnosis fits an effect unit (`solver.effects`).

A candidate owns everything the diagnosis needs to know about one parameterisation of an
effect: its parameters π (SI units) with labels, finite-difference steps and lower bounds,
what they do to the robot file and the `[effects]` table (`realise`, `physical`), the SPEC
§7 report, and the hooks by which the search treats it without testing its name:

- `contradiction(π, fit, problem)`: why fitted values contradict the data the fit did
  not weigh (a time delay against the holds), or None; a contradicted fit is not
  admissible;
- `law`, `combinable`: the candidates of one effect that are its laws (friction: capstan,
  constant) are chosen among after the search, and fitted together when `combinable`;
- `slide_key`: the `[effects]` key of the slide rule the fitted model runs, for
  candidates whose physics follows the cables' sliding directions;
- `contains`: smaller candidates that are this one with some of its parameters at nominal
  (a tip weight without segment masses is a constant tip force, a force bias), put in its
  place when the findings are re-tested unless what it adds is itself a finding
  (`findings.reduced_model`);
- `variants`: unsearched twins with the same parameters and another rule of the unit
  (lumped friction that also holds a slack cable), each tried in its place once the law
  is chosen and kept when the data prefer it;
- `separated_by`: for a rival effect that can look like this one, the measurement that
  tells them apart (reported with an `alternative`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ...params import RobotParams

if TYPE_CHECKING:
    from ..fit import Fit
    from ..problem import FitProblem


@dataclass
class Change:
    """What a set of fitted parameters does: SPEC §1 changes of the robot file and values
    of `[effects]` keys, built up candidate by candidate."""

    robot: dict[str, Any] = field(default_factory=dict)
    effects: dict[str, Any] = field(default_factory=dict)

    def add(self, key: str, value: np.ndarray) -> None:
        """Add a vector to an `[effects]` value (two candidates acting on one input)."""
        self.effects[key] = np.asarray(self.effects.get(key, 0.0), dtype=float) + value


@dataclass(frozen=True)
class Candidate:
    """One way to fit a unit: parameters π (SI), their labels, finite-difference steps and
    lower bounds; `realise(π, p, change)` says what they do to robot file `p`;
    `physical(π, p, change)` the same for the model that is served (default `realise`);
    `report(π, std)` gives the SPEC §7 parameters; `dof` counts the physical degrees of
    freedom for the BIC (default: the parameters).  `per_joint`: labels, steps and bounds
    are one joint's, repeated n times.  `searched`: tried by default by `hrm diagnose`;
    `located`: tried only where the current model's residual points at one part, "cable"
    (one cable's tension off, the common mode removed) or "joint" (the markers diverging
    after one joint), see `solver.diagnosis.select.located`.  The search's hooks
    (`contradiction`, `law`, `combinable`, `slide_key`, `contains`, `variants`,
    `separated_by`) are described in the module."""

    name: str
    effect: str
    labels: tuple[str, ...]
    steps: tuple[float, ...]
    lower: tuple[float, ...]
    meaning: str
    realise: Callable[[np.ndarray, RobotParams, Change], None]
    nominal: Callable[[RobotParams], np.ndarray] | None = None
    report: Callable[[np.ndarray, np.ndarray], dict[str, Any]] | None = None
    physical: Callable[[np.ndarray, RobotParams, Change], None] | None = None
    dof: int | None = None
    per_joint: bool = False
    searched: bool = True
    located: str | None = None
    contradiction: Callable[[np.ndarray, Fit, FitProblem], str | None] | None = None
    law: str | None = None
    combinable: bool = False
    slide_key: str | None = None
    contains: tuple[str, ...] = ()
    variants: tuple[str, ...] = ()
    separated_by: Mapping[str, str] = field(default_factory=dict)

    @property
    def size(self) -> int:
        """Number of parameters (per joint when `per_joint`)."""
        return len(self.labels)

    def size_for(self, n_joints: int) -> int:
        """Number of parameters for a robot of `n_joints` joints."""
        return self.size * (n_joints if self.per_joint else 1)

    def steps_for(self, n_joints: int) -> np.ndarray:
        """Finite-difference steps of the parameters."""
        return np.tile(self.steps, n_joints if self.per_joint else 1)

    def lower_for(self, n_joints: int) -> np.ndarray:
        """Lower bounds of the parameters."""
        return np.tile(self.lower, n_joints if self.per_joint else 1)

    def nominal_for(self, p: RobotParams) -> np.ndarray:
        """Parameters at which the model is the robot file `p`."""
        if self.nominal is not None:
            return np.asarray(self.nominal(p), dtype=float)
        return np.zeros(self.size_for(p.n_joints))

    def parameters(self, values: np.ndarray, std: np.ndarray) -> dict[str, Any]:
        """SPEC §7 parameters with `<name>_std` uncertainties."""
        if self.report is not None:
            return self.report(values, std)
        label = self.labels[0]
        if self.size == 1 and not self.per_joint:
            return {label: float(values[0]), f"{label}_std": float(std[0])}
        return {label: values.tolist(), f"{label}_std": std.tolist()}

    def degrees_of_freedom(self, size: int) -> int:
        """Physical degrees of freedom of `size` fitted parameters."""
        return size if self.dof is None else self.dof
