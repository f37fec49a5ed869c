"""The model the service runs: its estimator, robot parameters, effects and name, held in
one slot and swapped whole between ticks (a reload).

A tick holds `ModelSlot.lock` while it estimates; `swap` takes the same lock, so a tick
never sees half of a reloaded model.  `estimate` is the tick with the rated-tension rule:
inputs whose equilibrium needs more than the rated tension are rejected, and the
estimator's state kept, whatever the tick's status.  A tick that is `ok` within the rating
is published as it is; any other (over the rating, `not_converged`, `degraded`) is judged
by the equilibrium solved from the previous state (`RATED_CHECK_ITERATIONS`): accepted if
that converges within the rating, else rejected.

A reload is all or nothing: `load` reads and builds the file, then test-solves the new
model at the inputs of the last estimate (the straight robot without a load before any)
and refuses it unless that equilibrium converges, is finite and within the new rating.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from solver.cables import cable_lengths
from solver.effects import Effects
from solver.measurement import Measurement
from solver.model_file import load_measurement, load_model
from solver.params import RobotParams
from solver.sqp import Estimate, Estimator, solve_equilibrium

#: SQP iterations of the equilibrium that confirms a tick outside the rating or not `ok`
#: (a reachable equilibrium takes under 10 from the previous state; a load no tension
#: can hold never converges, and is rejected after these)
RATED_CHECK_ITERATIONS = 30


def model_name(effects: Effects) -> str:
    """Name of the physics model: "nominal", or the SPEC §7 names of the effects switched on."""
    on = sorted(unit.name for unit in effects.units)
    return "nominal" if not on else "nominal+" + "+".join(on)


def rated_tension_problem(ref: Estimate, rated: float) -> str | None:
    """What is wrong with equilibrium `ref` for a cable rating of `rated` N (None: nothing):
    not converged, not finite, or a cable over the rating."""
    if not (np.all(np.isfinite(ref.joint_angles)) and np.all(np.isfinite(ref.tensions))):
        return "has no finite equilibrium"
    worst = float(np.max(ref.tensions))
    if worst > rated:
        j = int(np.argmax(ref.tensions))
        return (f"needs {worst:.1f} N in cable {j} at equilibrium, more than the rated "
                f"{rated:.1f} N")
    if ref.status != "ok":
        return (f"has no equilibrium the solver reaches in {ref.iterations} iterations "
                f"({ref.status}, residual {ref.moment_residual:.2g} N·m), so none within the rated "
                "tension is known")
    return None


@dataclass(frozen=True)
class LoadedModel:
    """A model file read and built, not yet running: what `ModelSlot.swap` puts in."""

    path: str
    params: RobotParams
    effects: Effects
    measurement: Measurement
    estimator: Estimator


class ModelSlot:
    """The running model; `load` a file, then `swap` it in (between ticks)."""

    def __init__(self, params: RobotParams, effects: Effects,
                 make_estimator: Callable[[RobotParams, Effects], Estimator],
                 model_path: str | None) -> None:
        """`make_estimator(params, effects)`: the tracker with the service's budget and QP."""
        self.lock = threading.Lock()  # held by a tick; a swap waits for it
        self._make_estimator = make_estimator
        self.params, self.effects = params, effects
        self.model_name, self.model_path = model_name(effects), model_path
        self.estimator = make_estimator(params, effects)
        self.reloads = 0
        #: (L, F, frame) of the last estimate, where a reload test-solves the new model
        self.last_inputs: tuple[np.ndarray, np.ndarray, str] | None = None

    def estimate(self, L: np.ndarray, F: np.ndarray, frame: str) -> Estimate:
        """One tick at cable lengths L (4,) m and tip force F (3,) N in `frame`.  ValueError
        (the estimator's state kept) if the solver refuses the inputs or their equilibrium
        needs more than the rated tension.  The caller holds `lock`."""
        # the whole tick state (warm start, trust radius, predictor, friction's slides, the
        # QP's warm start), put back on a refusal: the next estimates are as if it never came
        saved = self.estimator.snapshot()
        try:
            est = self.estimator.update(L, F, frame=frame)
            self._check_rated_tension(est, L, F, frame, saved.state.theta)
        except ValueError:
            self.estimator.restore(saved)
            raise
        self.last_inputs = (L, F, frame)
        return est

    def _check_rated_tension(self, est: Estimate, L: np.ndarray, F: np.ndarray, frame: str,
                             saved: np.ndarray | None) -> None:
        """ValueError unless the equilibrium at (L, F) is within the rated tension.

        A tick that is `ok` within the rating passes at no cost; any other is confirmed by
        the equilibrium solved from the previous state (see the module doc).
        """
        rated = self.params.cable_rated_tension
        if est.status == "ok" and max(est.tensions.tolist()) <= rated:  # 4 floats: 6x np.max
            return
        ref = solve_equilibrium(self.params, L, F, theta0=saved, frame=frame,
                                effects=self.effects, max_iterations=RATED_CHECK_ITERATIONS)
        problem = rated_tension_problem(ref, rated)
        if problem is not None:
            raise ValueError(f"command {problem} (the tick was {est.status} with "
                             f"{float(np.max(est.tensions)):.1f} N); rejected, state kept")

    def load(self, path: str | None = None) -> LoadedModel:
        """Read and build model file `path` (default: the current one, re-read).  ValueError
        if there is none, the file is bad, or it has another number of joints."""
        path = path or self.model_path
        if not path:
            raise ValueError("no model file to reload: the service runs the default model "
                             "(start it with --model FILE, or name one)")
        params, effects = load_model(path)
        measurement = load_measurement(path)
        if params.n_joints != self.params.n_joints:
            raise ValueError(f"{path}: {params.n_joints} joints, the running model has "
                             f"{self.params.n_joints}; restart the service for another robot")
        estimator = self._make_estimator(params, effects)
        self._test_solve(path, params, effects)
        return LoadedModel(str(path), params, effects, measurement, estimator)

    def _test_solve(self, path: str, params: RobotParams, effects: Effects) -> None:
        """ValueError unless the model of `path` reaches a finite equilibrium within its
        rating at the last estimate's inputs (from the running angles)."""
        theta = self.estimator.joint_angles
        if self.last_inputs is None:
            L, F, frame = cable_lengths(params, np.zeros(params.n_joints)), np.zeros(3), "base"
            where = "the straight robot without a load (no command estimated yet)"
        else:
            L, F, frame = self.last_inputs
            where = "the current inputs"
        try:
            ref = solve_equilibrium(params, L, F, theta0=theta, frame=frame, effects=effects,
                                    max_iterations=RATED_CHECK_ITERATIONS)
            problem = rated_tension_problem(ref, params.cable_rated_tension)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            problem = f"cannot be solved ({type(exc).__name__}: {str(exc)[:200]})"
        if problem is not None:
            raise ValueError(f"{path}: the model was not swapped in: at {where} it {problem}")

    def swap(self, new: LoadedModel) -> None:
        """Run `new` from the current angles (the warm start kept).  The caller holds `lock`."""
        theta = self.estimator.joint_angles
        if theta is not None:
            new.estimator.reset(theta0=theta)
        self.estimator, self.params, self.effects = new.estimator, new.params, new.effects
        self.model_name, self.model_path = model_name(new.effects), new.path
        self.reloads += 1

    def describe(self) -> dict[str, Any]:
        """The status reply's model fields (plain values)."""
        return {"params": self.params.to_dict(), "model": self.model_name,
                "effects": self.effects.to_dict(), "model_path": self.model_path,
                "reloads": self.reloads}
