"""The model the service runs: its estimator, robot parameters, effects and name, held in
one slot and swapped whole between ticks (a reload).

A tick holds `ModelSlot.lock` while it estimates; `swap` takes the same lock, so a tick
never sees half of a reloaded model.  `estimate` is the tick with the rated-tension rule
(SPEC §4: a command whose equilibrium needs more than the rated tension is rejected, and
the estimator's state kept).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from solver.effects import Effects
from solver.measurement import Measurement
from solver.model_file import load_measurement, load_model
from solver.params import RobotParams
from solver.sqp import Estimate, Estimator, solve_equilibrium


def model_name(effects: Effects) -> str:
    """Name of the physics model: "nominal", or the SPEC §7 names of the effects switched on."""
    on = sorted(unit.name for unit in effects.units)
    return "nominal" if not on else "nominal+" + "+".join(on)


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

    def estimate(self, L: np.ndarray, F: np.ndarray, frame: str) -> Estimate:
        """One tick at cable lengths L (4,) m and tip force F (3,) N in `frame`.  ValueError
        (the estimator's state kept) if the solver refuses the inputs or their equilibrium
        needs more than the rated tension.  The caller holds `lock`."""
        saved = self.estimator.joint_angles
        try:
            est = self.estimator.update(L, F, frame=frame)
            self._check_rated_tension(est, L, F, frame, saved)
        except ValueError:
            self.estimator.reset(theta0=saved)
            raise
        return est

    def _check_rated_tension(self, est: Estimate, L: np.ndarray, F: np.ndarray, frame: str,
                             saved: np.ndarray | None) -> None:
        """ValueError if the equilibrium at (L, F) needs more than the rated tension.

        The tick estimate is a cheap first test; only when it exceeds the rating is the
        equilibrium solved to convergence (from the previous state) to confirm.
        """
        rated = self.params.cable_rated_tension
        if float(np.max(est.tensions)) <= rated:
            return
        ref = solve_equilibrium(self.params, L, F, theta0=saved, frame=frame,
                                effects=self.effects)
        worst = float(np.max(ref.tensions))
        if worst > rated:
            j = int(np.argmax(ref.tensions))
            raise ValueError(f"command needs {worst:.1f} N in cable {j} at equilibrium, more "
                             f"than the rated {rated:.1f} N; rejected, state kept")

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
        return LoadedModel(str(path), params, effects, measurement,
                           self._make_estimator(params, effects))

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
