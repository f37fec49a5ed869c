"""Fit candidates of `cable_friction`: its laws, capstan (μ), constant (a force per cable
shared by its holes) and lumped (a force per cable at its entry, on its whole length),
fitted alone or together; all follow the cables' slide (`cable_friction_slide`).  The
lumped law has a twin that also holds a slack cable (`cable_friction_slack = "held"`),
tried in its place once the law is chosen."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ...effects import FRICTION
from ...params import RobotParams
from .base import Candidate, Change

#: what tells the laws of cable friction apart
LAWS_SEPARATED_BY = {FRICTION.name: "cable tensions, or sweeps under several tip loads and bends: "
                                    "capstan friction grows with the tension and the wrap, a "
                                    "constant force does not, and a lumped one acts on the whole "
                                    "cable at once"}


def _mu(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.effects["cable_friction"] = max(float(v[0]), 0.0)


def _force(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.effects["cable_friction_force"] = max(float(v[0]), 0.0)


def _lumped(v: np.ndarray, p: RobotParams, change: Change) -> None:
    _force(v, p, change)
    change.effects["cable_friction_law"] = "lumped"


def _held(v: np.ndarray, p: RobotParams, change: Change) -> None:
    _lumped(v, p, change)
    change.effects["cable_friction_slack"] = "held"


def _law(name: str, law: str, label: str, meaning: str,
         realise: Callable[[np.ndarray, RobotParams, Change], None], slack: str | None = None,
         **more: Any) -> Candidate:
    """The candidate of one friction law, of one parameter `label` (reported with `law`, and
    with its `slack` rule when it has one)."""
    extra = {} if slack is None else {"slack": slack}
    return Candidate(
        name, FRICTION.name, (label,), (1e-4,), (0.0,), meaning, realise,
        report=lambda v, s: {label: float(v[0]), f"{label}_std": float(s[0]), "law": law, **extra},
        law=law, combinable=True, slide_key="cable_friction_slide",
        separated_by=LAWS_SEPARATED_BY, **more)


CAPSTAN = _law("cable_friction", "capstan", "mu",
               "capstan friction at the holes (hauling and paying out differ)", _mu)
CONSTANT = _law("cable_friction_constant", "constant", "friction_force",
                "a constant (Coulomb) friction force per cable at the holes (hauling and paying "
                "out differ by a fixed force)", _force)
LUMPED_HELD = _law("cable_friction_lumped_held", "lumped", "friction_force",
                   "a friction force per cable at its entry, on its whole length, that also "
                   "holds a slack cable (a tendon that can push, as a rigid-body engine's)",
                   _held, slack="held", searched=False)
LUMPED = _law("cable_friction_lumped", "lumped", "friction_force",
              "a friction force per cable at its entry, on its whole length (the robot sees the "
              "cable's spring tension minus f hauling in, plus f paying out)", _lumped,
              slack="free", variants=(LUMPED_HELD.name,))

CANDIDATES = (CAPSTAN, CONSTANT, LUMPED, LUMPED_HELD)
