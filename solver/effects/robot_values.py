"""Effects that are other values of SPEC §1 parameters than the robot file's: the cables'
effective stiffness, the pretension and the hole radius.  Their values live in
`RobotParams` (a model file's robot keys), so these units own no `[effects]` keys and
contribute to the statics through the robot they change."""

from __future__ import annotations

from .base import Effect


class CableStiffness(Effect):
    """An effective cable stiffness other than E·A/l: factor on Young's modulus."""

    name = "cable_stiffness"


class Pretension(Effect):
    """A pretension other than the robot file's (N); also carries a common cable offset."""

    name = "pretension"


class HoleRadius(Effect):
    """A hole radius other than the robot file's (m)."""

    name = "hole_radius"


CABLE_STIFFNESS = CableStiffness()
PRETENSION = Pretension()
HOLE_RADIUS = HoleRadius()
