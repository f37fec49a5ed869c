"""Effects that are other values of SPEC §1 parameters than the robot file's: the cables'
effective stiffness, the pretension and the hole radius.  Their values live in
`RobotParams` (a model file's robot keys), so these units own no `[effects]` keys and
contribute to the statics through the robot they change."""

from __future__ import annotations

import numpy as np

from ..params import RobotParams
from .base import Candidate, Change, Effect


class CableStiffness(Effect):
    """An effective cable stiffness other than E·A/l: factor on Young's modulus."""

    name = "cable_stiffness"

    def candidates(self) -> tuple[Candidate, ...]:
        def realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
            change.robot["cable_youngs_modulus"] = p.cable_youngs_modulus * v[0]

        return (Candidate("cable_stiffness", self.name, ("stiffness_factor",), (1e-5,), (0.05,),
                          "an effective cable stiffness other than E·A/l", realise,
                          nominal=lambda p: np.ones(1)),)


class Pretension(Effect):
    """A pretension other than the robot file's (N); also carries a common cable offset."""

    name = "pretension"

    def candidates(self) -> tuple[Candidate, ...]:
        def realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
            change.robot["pretension"] = min(max(float(v[0]), 0.0), 0.99 * p.cable_rated_tension)

        return (Candidate("pretension", self.name, ("pretension",), (1e-4,), (0.0,),
                          "a pretension other than the robot file's", realise,
                          nominal=lambda p: np.array([p.pretension])),)


class HoleRadius(Effect):
    """A hole radius other than the robot file's (m)."""

    name = "hole_radius"

    def candidates(self) -> tuple[Candidate, ...]:
        def realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
            change.robot["hole_radius"] = min(float(v[0]), 0.95 * p.rolling_radius)

        return (Candidate("hole_radius", self.name, ("hole_radius",), (1e-8,), (1e-5,),
                          "a hole radius other than the robot file's", realise,
                          nominal=lambda p: np.array([p.hole_radius])),)


CABLE_STIFFNESS = CableStiffness()
PRETENSION = Pretension()
HOLE_RADIUS = HoleRadius()
