"""Fit candidates of the effects that are other values of SPEC §1 parameters: the cables'
effective stiffness (a factor on Young's modulus), the pretension and the hole radius."""

from __future__ import annotations

import numpy as np

from ...effects import CABLE_STIFFNESS, HOLE_RADIUS, PRETENSION
from ...params import RobotParams
from .base import Candidate, Change


def _stiffness(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.robot["cable_youngs_modulus"] = p.cable_youngs_modulus * v[0]


def _pretension(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.robot["pretension"] = min(max(float(v[0]), 0.0), 0.99 * p.cable_rated_tension)


def _hole_radius(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.robot["hole_radius"] = min(float(v[0]), 0.95 * p.rolling_radius)


STIFFNESS = Candidate("cable_stiffness", CABLE_STIFFNESS.name, ("stiffness_factor",), (1e-5,), (0.05,),
                      "an effective cable stiffness other than E·A/l", _stiffness,
                      nominal=lambda p: np.ones(1))
PRETENSION_VALUE = Candidate("pretension", PRETENSION.name, ("pretension",), (1e-4,), (0.0,),
                             "a pretension other than the robot file's", _pretension,
                             nominal=lambda p: np.array([p.pretension]),
                             separated_by={"cable_stiffness": "cable tensions: a load cell reads a "
                                                              "pretension change directly"})
HOLE_RADIUS_VALUE = Candidate("hole_radius", HOLE_RADIUS.name, ("hole_radius",), (1e-8,), (1e-5,),
                              "a hole radius other than the robot file's", _hole_radius,
                              nominal=lambda p: np.array([p.hole_radius]))
