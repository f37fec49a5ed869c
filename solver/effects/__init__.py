"""Physics beyond the seed paper's model, one unit per effect (SPEC §7 names).

`base` says what a unit is and holds `Effects` (a model's effect values) and the
registry `UNITS`; each other module is one unit (or a few small ones):

- `friction`: `cable_friction`, capstan and/or a friction force per cable (constant:
  shared by the holes; lumped: on the whole cable), with its slide state;
- `gravity`; `robot_values`: `cable_stiffness`, `pretension`, `hole_radius`;
- `joint_stiffness`: uniform or per joint;
- `inputs`: `force_bias`, `time_delay`, `cable_offset`;
- `discovered`: terms of the diagnosis' dictionary outside the library (a constant moment
  at a joint, a stiffening cable, a load-cell offset, drifts over time), fitted on demand.

Adding an effect is adding a unit module, registering it here, and its tests; its fit
candidates are the diagnosis' (`solver.diagnosis.candidates`).
"""

from .base import UNITS, CompiledForm, Effect, Effects, SpanLaw, register, unit_of_key
from .discovered import DISCOVERED
from .friction import (
    FORCE_LAWS,
    FRICTION,
    LAWS,
    SLACK_RULES,
    SLIDE_RULES,
    SLIP_LENGTH,
    WRAP_SMOOTHING,
    CableFriction,
    FrictionState,
    advance_slide,
    combined_law,
    coulomb_shares,
    entry_slide,
    friction_factors,
    friction_law,
    hole_count,
    hole_hauls,
    hole_paths,
    lumped_friction_shift,
    new_slide_state,
    slide_after,
    smooth_abs,
)
from .gravity import G0, GRAVITY, gravity_from_weights
from .inputs import CABLE_OFFSET, FORCE_BIAS, TIME_DELAY, ZERO_MEAN_OFFSETS, offsets_of
from .joint_stiffness import JOINT_STIFFNESS
from .robot_values import CABLE_STIFFNESS, HOLE_RADIUS, PRETENSION

for _unit in (FRICTION, GRAVITY, CABLE_STIFFNESS, PRETENSION, HOLE_RADIUS, JOINT_STIFFNESS,
              FORCE_BIAS, TIME_DELAY, CABLE_OFFSET, DISCOVERED):
    register(_unit)

NOMINAL = Effects()


__all__ = [
    "FORCE_LAWS", "G0", "LAWS", "NOMINAL", "SLACK_RULES", "SLIDE_RULES", "SLIP_LENGTH", "UNITS",
    "WRAP_SMOOTHING", "ZERO_MEAN_OFFSETS",
    "CableFriction", "CompiledForm", "Effect", "Effects", "FrictionState", "SpanLaw",
    "advance_slide", "combined_law", "coulomb_shares", "entry_slide", "friction_factors", "friction_law",
    "gravity_from_weights",
    "hole_count", "hole_hauls", "hole_paths", "lumped_friction_shift", "new_slide_state", "offsets_of",
    "register", "slide_after",
    "smooth_abs", "unit_of_key",
]
