"""Fit candidates of `discovered`: one per dictionary term outside the library
(`effects.discovered`), named `discovered:<term>`, its coefficient the one parameter.
They are made when asked for (`candidate`), not searched: the inverse statics of a
residual proposes them (`solver.diagnosis.discover`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ...effects import DISCOVERED
from ...effects.discovered import KINDS, term
from ...params import RobotParams
from .base import Candidate, Change

#: prefix of a discovered term's fit candidate name
PREFIX = "discovered:"


def candidate(name: str) -> Candidate:
    """The fit candidate `discovered:<term>`: the term's coefficient, one parameter (SI),
    reported as a one-term list of SPEC §7 `terms`."""
    t = term(name.removeprefix(PREFIX))

    def realise(v: np.ndarray, p: RobotParams, change: Change) -> None:
        change.effects.setdefault("discovered", {})[t.name] = float(v[0])

    def report(v: np.ndarray, s: np.ndarray) -> dict[str, Any]:
        return {"terms": [{"term": t.name, "coefficient": float(v[0]), "coefficient_std": float(s[0]),
                           "unit": t.unit, "joint": t.joint, "cable": t.cable, "meaning": t.meaning}]}

    return Candidate(PREFIX + t.name, DISCOVERED.name, (t.name,), (t.step,), (KINDS[t.kind].lower,),
                     t.meaning, realise, report=report, searched=False)
