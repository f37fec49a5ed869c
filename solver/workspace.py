"""The workspace of a tick: the preallocated data its algorithms fill, chosen once.

In Pinocchio's split an immutable `Model` sits beside a `Data` the algorithms write into;
here the tick (`solver.tick`) runs on a `Workspace`: the statics' workspace (the numpy
reference, `NumpyWorkspace`, or the compiled kernels, `kernels.CompiledWorkspace`, both
`StaticsWorkspace`s), the step QP solver's (`steps.Step`) and, for a model whose units
follow the equilibrium without them (friction's per-hole slides), the workspace of that
friction-free model.  Which ones is decided at construction, never per call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from . import kernels
from .geometry import Geometry, configuration_terms
from .model import Model, State
from .statics import StaticsTerms, combine_terms, spring_tensions, with_stiffness_terms
from .steps import Step, new_step
from .stops import joints_on_stops, moment_residual


class StaticsWorkspace(Protocol):
    """The statics of one model at the tick's configurations (`NumpyWorkspace`,
    `kernels.CompiledWorkspace`).  What a method returns may be a view on the workspace,
    valid until the same call is made again (`configuration`: while passed as `keep`)."""

    model: Model
    #: True for the compiled kernels, False for the numpy reference
    compiled: bool

    def configuration(self, theta: np.ndarray, keep: Geometry | None = None) -> Geometry:
        """`geometry.configuration_terms` at θ (rad), leaving `keep` valid."""

    def terms(self, geo: Geometry, L: np.ndarray, F: np.ndarray, frame: str,
              units: State | None) -> StaticsTerms:
        """M and T at `geo` for the inputs the robot gets, L (m) and F (N) in `frame`, the
        effect units in `units`: `statics.combine_terms` without the stiffness."""

    def stiffened(self, geo: Geometry, terms: StaticsTerms, F: np.ndarray, frame: str,
                  units: State | None) -> StaticsTerms:
        """`terms` (from `terms` at `geo`, same inputs) with K = ∂M/∂θ."""

    def residual(self, moments: np.ndarray, theta: np.ndarray) -> float:
        """`stops.moment_residual` at the robot's joint limit (N·m)."""

    def held(self, moments: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """`stops.joints_on_stops` at the robot's joint limit."""

    def step_frame(self, geo: Geometry, terms: StaticsTerms, L: np.ndarray, theta: np.ndarray,
                   radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The step's box lo <= δ <= hi (joint limits, trust radius Δ rad), the springs' law
        T_pre + k(l - L) before the clamp (4,) N and the mask of taut cables."""

    def cables_crossing(self, T_lin: np.ndarray, step: np.ndarray, geo: Geometry,
                        taut: np.ndarray) -> tuple[bool, np.ndarray]:
        """Whether step δ takes a cable across the kink of max(0, ·) by its linearised
        tension T_lin + k·Gᵀδ, and the mask of the cables taut after it."""


class NumpyWorkspace:
    """The numpy reference statics (`geometry`, `statics`, `stops`): every call returns new
    arrays, so nothing it returns is overwritten later."""

    compiled = False

    def __init__(self, model: Model) -> None:
        self.model = model
        self._p = model.params

    def configuration(self, theta: np.ndarray, keep: Geometry | None = None) -> Geometry:
        return configuration_terms(self._p, theta)

    def terms(self, geo: Geometry, L: np.ndarray, F: np.ndarray, frame: str,
              units: State | None) -> StaticsTerms:
        return combine_terms(self.model, geo, L, F, frame, units, with_stiffness=False)

    def stiffened(self, geo: Geometry, terms: StaticsTerms, F: np.ndarray, frame: str,
                  units: State | None) -> StaticsTerms:
        if terms.stiffness is not None:
            return terms
        return with_stiffness_terms(self.model, geo, terms, F, frame, units)

    def residual(self, moments: np.ndarray, theta: np.ndarray) -> float:
        return moment_residual(moments, theta, self._p.joint_limit)

    def held(self, moments: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return joints_on_stops(moments, theta, self._p.joint_limit)

    def step_frame(self, geo: Geometry, terms: StaticsTerms, L: np.ndarray, theta: np.ndarray,
                   radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        lim = self._p.joint_limit
        lo = np.maximum(-lim - theta, -radius)
        hi = np.minimum(lim - theta, radius)
        return lo, hi, spring_tensions(self._p, geo, L), terms.tensions > 0

    def cables_crossing(self, T_lin: np.ndarray, step: np.ndarray, geo: Geometry,
                        taut: np.ndarray) -> tuple[bool, np.ndarray]:
        ends_taut = T_lin + self._p.k * (step @ geo.dg) > 0
        return not np.array_equal(ends_taut, taut), ends_taut


@dataclass
class Workspace:
    """A tick's workspace: the statics' (`statics`), the step QP solver's (`step`) and the
    friction-free model's (`free`, for `Model.free`; None without one)."""

    statics: StaticsWorkspace
    step: Step
    free: Workspace | None = None

    @property
    def compiled(self) -> bool:
        """True when the statics run on the compiled kernels, False on numpy."""
        return self.statics.compiled

    @classmethod
    def new(cls, model: Model, compiled: bool | None = None, step: str | None = None) -> Workspace:
        """The workspace for `model`: the compiled kernels when `compiled` (None: when numba
        runs and the kernels cover the model's effect units, `kernels.supports`), else the
        numpy reference; the step QP solver `step` (`steps.STEPS`; None: the default).
        ValueError when the choice cannot run."""
        if compiled is None:
            compiled = kernels.available() and kernels.supports(model)
        if compiled and not kernels.available():
            raise ValueError("compiled=True needs numba, and HRM_NO_JIT unset")
        if compiled and not kernels.supports(model):
            raise ValueError(f"the compiled tick does not cover the effects {model.effects!r}")
        statics = kernels.CompiledWorkspace(model) if compiled else NumpyWorkspace(model)
        free = None if model.free is None else cls.new(model.free, None, step)
        return cls(statics, new_step(step, model.params.n_joints), free)
