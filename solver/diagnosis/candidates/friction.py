"""Fit candidates of `cable_friction`: its laws, capstan (μ), constant (a force per cable
shared by its holes) and lumped (a force per cable at its entry, on its whole length),
fitted alone or together; all follow the cables' slide (`cable_friction_slide`)."""

from __future__ import annotations

import numpy as np

from ...effects import FRICTION
from ...params import RobotParams
from .base import Candidate, Change


def _mu(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.effects["cable_friction"] = max(float(v[0]), 0.0)


def _force(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.effects["cable_friction_force"] = max(float(v[0]), 0.0)


CAPSTAN = Candidate(
    "cable_friction", FRICTION.name, ("mu",), (1e-4,), (0.0,),
    "capstan friction at the holes (hauling and paying out differ)", _mu,
    report=lambda v, s: {"mu": float(v[0]), "mu_std": float(s[0]), "law": "capstan"},
    law="capstan", combinable=True, slide_key="cable_friction_slide")
CONSTANT = Candidate(
    "cable_friction_constant", FRICTION.name, ("friction_force",), (1e-4,), (0.0,),
    "a constant (Coulomb) friction force per cable at the holes (hauling and paying out differ "
    "by a fixed force)", _force,
    report=lambda v, s: {"friction_force": float(v[0]), "friction_force_std": float(s[0]),
                         "law": "constant"},
    law="constant", combinable=True, slide_key="cable_friction_slide")

def _lumped(v: np.ndarray, p: RobotParams, change: Change) -> None:
    _force(v, p, change)
    change.effects["cable_friction_law"] = "lumped"


LUMPED = Candidate(
    "cable_friction_lumped", FRICTION.name, ("friction_force",), (1e-4,), (0.0,),
    "a friction force per cable at its entry, on its whole length (the robot sees the cable's "
    "spring tension minus f hauling in, plus f paying out)", _lumped,
    report=lambda v, s: {"friction_force": float(v[0]), "friction_force_std": float(s[0]),
                         "law": "lumped"},
    searched=False, law="lumped", combinable=True, slide_key="cable_friction_slide")

CANDIDATES = (CAPSTAN, CONSTANT, LUMPED)
