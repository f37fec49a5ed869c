"""Fit candidates of `joint_stiffness`: uniform (one κ) and per joint (n values, tried
where the markers point at one joint); the search chooses between them like between
effects."""

from __future__ import annotations

from typing import Any

import numpy as np

from ...effects import JOINT_STIFFNESS
from ...params import RobotParams
from .base import Candidate, Change


def _realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.add("joint_stiffness", np.maximum(v, 0.0) if v.size > 1 else max(float(v[0]), 0.0))


def _per_joint(v: np.ndarray, s: np.ndarray) -> dict[str, Any]:
    return {"joint_stiffness": v.tolist(), "joint_stiffness_std": s.tolist()}


CANDIDATES = (
    Candidate("joint_stiffness", JOINT_STIFFNESS.name, ("joint_stiffness",), (1e-6,), (0.0,),
              "a restoring moment at every joint", _realise),
    Candidate("joint_stiffness_per_joint", JOINT_STIFFNESS.name, ("joint_stiffness",), (1e-6,), (0.0,),
              "a restoring moment at every joint, its own at each", _realise,
              report=_per_joint, per_joint=True, located="joint"),
)
