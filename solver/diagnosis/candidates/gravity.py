"""Fit candidate of `gravity`: the two weights (w_tip, w_seg) (N, base frame) fitted
linearly, the direction unknown (`solver.effects.gravity`)."""

from __future__ import annotations

import numpy as np

from ...effects import GRAVITY, gravity_from_weights
from ...params import RobotParams
from .base import Candidate, Change


def _realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.add("force_bias", -v[:3])  # the tip weight is a tip force: F_read - b
    if np.any(v[3:]):
        change.robot.update(gravity=tuple(v[3:]), segment_mass=1.0, tip_mass=0.0)


def _physical(v: np.ndarray, p: RobotParams, change: Change) -> None:
    g = gravity_from_weights(v)
    change.robot.update(gravity=tuple(g["gravity"]), tip_mass=g["tip_mass"],
                        segment_mass=g["segment_mass"])


def _report(v: np.ndarray, s: np.ndarray) -> dict[str, object]:
    return gravity_from_weights(v) | {"weights_std": s.tolist()}


CANDIDATES = (Candidate(
    "gravity", GRAVITY.name, ("w_tip_x", "w_tip_y", "w_tip_z", "w_seg_x", "w_seg_y", "w_seg_z"),
    (1e-4,) * 6, (-np.inf,) * 6, "segment and tip masses under gravity", _realise,
    report=_report, physical=_physical, dof=4, contains=("force_bias",),
    separated_by={"force_bias": "markers, or a load test at a 90° bend, where the segments carry "
                                "mass (a weight spread along the body bends the robot unlike one "
                                "force at its tip); a mass at the tip alone is a constant tip force "
                                "as a sensor bias is: weigh the tip, or zero the force sensor with "
                                "the robot turned"}),)
