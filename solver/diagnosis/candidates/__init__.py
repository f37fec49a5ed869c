"""The fit candidates of the diagnosis, one module per effect unit (`solver.effects`).

`base` says what a candidate is (parameters, what they change, the SPEC §7 report and the
search's hooks); each other module holds the candidates of one unit or a few small ones.
`CANDIDATES` lists them by name in the order `hrm diagnose` tries them.  Adding an effect
to the diagnosis is adding its candidates here (see docs/diagnose.md).
"""

from . import friction, gravity, inputs, joint_stiffness, robot_values
from .base import Candidate, Change

#: every fit candidate, by name, in the order `hrm diagnose` tries them
CANDIDATES: dict[str, Candidate] = {c.name: c for c in (
    *friction.CANDIDATES, *gravity.CANDIDATES, robot_values.STIFFNESS, robot_values.PRETENSION_VALUE,
    robot_values.HOLE_RADIUS_VALUE, *joint_stiffness.CANDIDATES, inputs.BIAS, inputs.DELAY, inputs.OFFSET)}

__all__ = ["CANDIDATES", "Candidate", "Change"]
