"""Equilibrium by a warm-started sequential QP on the linearised moment balance.

Each SQP iteration linearises M(θ + δ) ≈ M + K·δ and solves

    min_δ  ½ δᵀ H δ - Mᵀ δ     s.t.  max(-θ_max - θ, -Δ) <= δ <= min(θ_max - θ, Δ)

with H = -½(K + Kᵀ) (the Hessian of the potential energy U), joints held by their
stops decoupled, shifted to be positive definite, so every step descends U.  Joint
limits are bounds, Δ a trust region (steps that do not halve the residual must earn a
fair share of the promised energy decrease); slack cables enter through their zero
tension and stiffness.  Under a load an equilibrium can be a saddle of U (buckling): it
is left along its unstable mode, so the iteration settles on a stable equilibrium.

The tick itself is `solver.tick` (free functions over a `Model`, a `Workspace` and a
`TickState`); the step QP solvers are `solver.steps`.  Here: `Estimator`, the object a
program holds (the three together, with `snapshot` and `restore`), and
`solve_equilibrium`, which iterates to max |M| < 1e-9 N·m.
"""

from __future__ import annotations

import numpy as np

from .effects import NOMINAL, Effects
from .geometry import Geometry, configuration_terms
from .model import Model
from .params import RobotParams
from .statics import StaticsTerms, combine_terms
from .steps import STEPS
from .steps.base import convexified_hessian, decoupled_hessian, shifted_to_floor, unstable_direction
from .stops import LIMIT_SLACK, joints_on_stops, moment_residual
from .tick import (
    ACTIVE_SET_ROUNDS,
    CHORD_STEPS,
    EQUILIBRIUM_TOLERANCE,
    ESCAPE_STEP,
    TICK_TOLERANCE,
    TIP_TOLERANCE,
    TRUST_RADIUS,
    Estimate,
    Snapshot,
    TickSettings,
    TickState,
    kinematic_guess,
    restored,
    snapshot,
    tick,
)
from .workspace import Workspace

__all__ = [
    "ACTIVE_SET_ROUNDS", "CHORD_STEPS", "EQUILIBRIUM_TOLERANCE", "ESCAPE_STEP", "LIMIT_SLACK", "STEPS",
    "TICK_TOLERANCE", "TIP_TOLERANCE", "TRUST_RADIUS", "Estimate", "Estimator", "convexified_hessian",
    "decoupled_hessian", "joints_on_stops", "kinematic_guess", "moment_residual", "shifted_to_floor",
    "solve_equilibrium", "unstable_direction",
]


class Estimator:
    """Real-time equilibrium tracker: warm-started SQP with a per-tick iteration budget.

    It holds a `Model` (robot and effects, fixed), its `Workspace` (the compiled kernels
    when `compiled` (None: when they cover the model) or the numpy reference; the step QP
    solver `step`: "structured", O(n), the default with numba; "dense", the OSQP
    reference, the default without; "lifted", O(n) on OSQP), the `TickSettings` and the
    `TickState` that `update` (`tick.tick`) carries from tick to tick: the warm start θ,
    the trust radius (shrunk by a rejected step, doubled by an accepted one up to
    `trust_radius`, and carried to the next tick, so that a budget of one step per tick
    still converges), the predictor's history and the effect units' state (friction's
    slides).  A tick stops when max |M| <= `tolerance` and the next step would move the
    tip by at most `tip_tolerance` (m; default 2e-7 of the robot's length), or when its
    budget of `max_iterations` is spent.  `snapshot()` and `restore()` take and put back
    that state: a restored estimator's next ticks are those it would have made without
    the ticks in between.
    """

    def __init__(
        self,
        params: RobotParams,
        effects: Effects = NOMINAL,
        theta0: np.ndarray | None = None,
        max_iterations: int = 2,
        tolerance: float = TICK_TOLERANCE,
        ok_tolerance: float = TICK_TOLERANCE,
        trust_radius: float = TRUST_RADIUS,
        compiled: bool | None = None,
        step: str | None = None,
        tip_tolerance: float | None = None,
    ) -> None:
        self.settings = TickSettings.of(params, max_iterations, tolerance, ok_tolerance, trust_radius,
                                        tip_tolerance)
        self.model = Model(params, effects)
        self.workspace = Workspace.new(self.model, compiled, step)
        self.state = TickState.new(self.model, self.settings, theta0)

    @property
    def params(self) -> RobotParams:
        """The robot."""
        return self.model.params

    @property
    def effects(self) -> Effects:
        """The effect values the model runs."""
        return self.model.effects

    @property
    def compiled(self) -> bool:
        """True when ticks run on the compiled kernels (`solver.kernels`), False on numpy."""
        return self.workspace.compiled

    @property
    def joint_angles(self) -> np.ndarray | None:
        """Current warm start θ (rad), None before the first update after a reset."""
        return None if self.state.theta is None else self.state.theta.copy()

    @property
    def slide(self) -> np.ndarray:
        """Current sliding directions for friction, +1 hauled in, -1 paid out: (4,) per cable
        ("command" rule) or (2n-1, 4) per hole ("holes" rule)."""
        return self.state.units.get("slide").copy()

    def update(
        self, L: np.ndarray, F: np.ndarray | None = None, frame: str = "base",
        slide: np.ndarray | None = None,
    ) -> Estimate:
        """One tick (`tick.tick`): at most `max_iterations` SQP steps from the previous
        estimate for cable commands L (4,) m and tip force F (3,) N in `frame`; `slide`:
        friction's sliding directions when the caller knows them.  Invalid input raises
        ValueError and changes nothing."""
        return tick(self.model, self.workspace, self.state, self.settings, L, F, frame, slide)

    def snapshot(self) -> Snapshot:
        """An independent copy of the tick-to-tick state (and the step QP solver's warm
        start), for `restore`."""
        return snapshot(self.workspace, self.state)

    def restore(self, snap: Snapshot) -> None:
        """Put back a `snapshot` of this estimator (it can be restored again later)."""
        self.state = restored(self.workspace, snap)

    def reset(self, theta0: np.ndarray | None = None) -> None:
        """Forget the warm start and the effects' state; the next update starts from
        `theta0` or the kinematic guess."""
        self.state = TickState.new(self.model, self.settings, theta0)

    def linearisation(
        self, L: np.ndarray, F: np.ndarray | None = None, frame: str = "base"
    ) -> tuple[Geometry, StaticsTerms]:
        """Configuration terms and statics (with K = ∂M/∂θ) at the current estimate for the
        recorded inputs L, F: what a sensitivity analysis of the equilibrium needs
        (dθ*/dπ = -K⁻¹ ∂M/∂π).  For the last tick's own inputs they are the workspace's
        (valid until the next update), else new arrays."""
        state = self.state
        if state.theta is None:
            raise ValueError("no estimate yet: call update first")
        F = np.zeros(3) if F is None else np.asarray(F, dtype=float)
        L, F = self.model.inputs(np.asarray(L, dtype=float), F)
        if (state.geometry is not None and frame == state.frame and np.array_equal(L, state.L)
                and np.array_equal(F, state.F)):
            return state.geometry, self.workspace.statics.stiffened(state.geometry, state.terms, F, frame,
                                                                    state.units)
        geo = configuration_terms(self.params, state.theta)
        return geo, combine_terms(self.model, geo, L, F, frame, state.units)


def solve_equilibrium(
    p: RobotParams,
    L: np.ndarray,
    F: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    frame: str = "base",
    effects: Effects = NOMINAL,
    tolerance: float = EQUILIBRIUM_TOLERANCE,
    max_iterations: int = 200,
    slide: np.ndarray | None = None,
    step: str | None = None,
) -> Estimate:
    """The stable equilibrium reached from `theta0` (default: the kinematic guess).

    Iterates the SQP until max |M| < `tolerance` N·m; status "ok", else
    "not_converged" (or "degraded" on a numerical failure).  `step` names the QP solver
    (`STEPS`; by default the structured one, the dense one without numba).
    """
    est = Estimator(p, effects, theta0, max_iterations, tolerance, tolerance, step=step)
    return est.update(L, F, frame, slide=slide)
