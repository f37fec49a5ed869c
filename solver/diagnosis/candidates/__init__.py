"""The fit candidates of the diagnosis, one module per effect unit (`solver.effects`).

`base` says what a candidate is (parameters, what they change, the SPEC §7 report and the
search's hooks); each other module holds the candidates of one unit or a few small ones.
`CANDIDATES` lists them by name in the order `hrm diagnose` tries them.  Adding an effect
to the diagnosis is adding its candidates here (see docs/diagnose.md).
"""

from . import discovered, friction, gravity, inputs, joint_stiffness, robot_values
from .base import Candidate, Change
from .discovered import PREFIX


class Candidates(dict):
    """Fit candidates by name; a discovered term's (`discovered:<term>`) is made when first
    asked for, since which terms a recording needs is found, not listed."""

    def __missing__(self, name: str) -> Candidate:
        if not isinstance(name, str) or not name.startswith(PREFIX):
            raise KeyError(name)
        made = self[name] = discovered.candidate(name)
        return made


#: every fit candidate, by name, in the order `hrm diagnose` tries them (and the discovered
#: terms' on demand)
CANDIDATES: dict[str, Candidate] = Candidates({c.name: c for c in (
    *friction.CANDIDATES, *gravity.CANDIDATES, robot_values.STIFFNESS, robot_values.PRETENSION_VALUE,
    robot_values.HOLE_RADIUS_VALUE, *joint_stiffness.CANDIDATES, inputs.BIAS, inputs.DELAY, inputs.OFFSET)})

__all__ = ["CANDIDATES", "PREFIX", "Candidate", "Candidates", "Change"]
