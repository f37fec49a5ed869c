"""Discovered terms (SPEC §7 `discovered`): physics outside the effect library, named by the
diagnosis' sparse inverse-statics dictionary and fitted like any effect.

Key `discovered` holds {term: coefficient} (SI); a model file's `[discovered]` table.
The terms, for joint i (from 1) and cable j (from 0), with u_j = max(T_j - T_pre, 0)/k the
cable's stretch beyond its pretension state (T_j the spring law's actuator tension) and t
the time since the recording's start (the unit's state, `elapsed`):

| term | coefficient | what it does |
| --- | --- | --- |
| `joint_{i}_moment` | m N·m | a constant moment m at joint i (a kinked or pre-bent joint) |
| `cable_{j}_stiffening` | c N/m² | cable j carries ΔT = c·u_j² more (strands settling) |
| `cable_{j}_load_cell` | o N | cable j's load cell reads o too much (measurement only) |
| `cable_{j}_lumped` | f N | cable j alone rubs: beyond its entry it carries T_j - s_j·min(f, T_j) |
| `pretension_drift` | a N/s | every taut cable carries ΔT = a·t more (pretension creep) |
| `stiffness_drift` | b 1/s | k grows by 1 + b·t: ΔT = b·t·(T_j - T_pre), taut cables (a warming cable) |
| `load_scale` | s (-) | the robot gets the tip force (1 + s)·F read (a force-sensor gain) |

The tension terms change the tension uniformly along the cable (a `SpanLaw` shift of
-ΔT_j, its derivative ∂ΔT_j/∂T_j) and the tension the load cell reads
(`tension_reading`: T_j + ΔT_j + o_j).  A cable's lumped friction is the friction unit's
lumped law (`friction.lumped_friction_shift`) on that cable alone, with the cable's
sliding direction s_j from its command (the unit's `slide` state: the command rule of
`friction.advance_slide`, or what a replay gives, like friction's).  A recording replays
the drifts at each sample's time; the live estimator, which has no recording clock, runs them frozen at
`discovered_frozen_at` (s after the recording's start; `hrm diagnose` writes the
recording's end: the state the robot was last seen in, see docs/decisions.md).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..params import RobotParams
from .base import Effect, SpanLaw
from .friction import (
    SLIDE_RULES,
    SLIP_LENGTH,
    FrictionState,
    advance_slide,
    entry_slide,
    lumped_friction_shift,
    new_slide_state,
)

if TYPE_CHECKING:
    from ..geometry import Geometry
    from .base import Effects

@dataclass(frozen=True)
class TermKind:
    """One kind of discovered term: its name pattern, coefficient unit, finite-difference
    step (SI) for a fit, meaning ({joint}/{cable} filled in) and lowest coefficient."""

    pattern: str
    unit: str
    step: float
    meaning: str
    lower: float = -np.inf


#: the kinds of terms, by kind name
KINDS: dict[str, TermKind] = {
    "moment": TermKind("joint_{joint}_moment", "N·m", 1e-6,
                       "a constant moment at joint {joint}: a kinked or pre-bent joint"),
    "stiffening": TermKind("cable_{cable}_stiffening", "N/m²", 1e3,
                           "cable {cable} stiffening with stretch (tension ∝ stretch²): strands "
                           "settling, a stiffness rising with load"),
    "load_cell": TermKind("cable_{cable}_load_cell", "N", 1e-4,
                          "cable {cable}'s load cell reading a constant too much (a zero offset)"),
    "lumped": TermKind("cable_{cable}_lumped", "N", 1e-4,
                       "a lumped dry friction on cable {cable} alone against its slide (at its "
                       "sheath entry or pulley)", 0.0),
    "pretension_drift": TermKind("pretension_drift", "N/s", 1e-5,
                                 "the pretension drifting over the recording (creep, settling)"),
    "stiffness_drift": TermKind("stiffness_drift", "1/s", 1e-7,
                                "the cable stiffness drifting over the recording (a warming cable)"),
    "load_scale": TermKind("load_scale", "-", 1e-5,
                           "the tip load scaled (a force-sensor gain error)"),
}
_NAME = re.compile(r"^(?:joint_(?P<joint>\d+)_moment"
                   r"|cable_(?P<cable>[0-3])_(?P<ckind>stiffening|load_cell|lumped)"
                   r"|(?P<glob>pretension_drift|stiffness_drift|load_scale))$")


@dataclass(frozen=True)
class Term:
    """A discovered term by name: its kind, joint (from 1) or cable (from 0), unit, meaning."""

    name: str
    kind: str
    joint: int | None = None
    cable: int | None = None

    @property
    def unit(self) -> str:
        return KINDS[self.kind].unit

    @property
    def step(self) -> float:
        return KINDS[self.kind].step

    @property
    def meaning(self) -> str:
        return KINDS[self.kind].meaning.format(joint=self.joint, cable=self.cable)


def term(name: str) -> Term:
    """The term called `name`, or a ValueError listing the forms a name takes."""
    m = _NAME.match(str(name))
    if m is None:
        raise ValueError(f"unknown discovered term {name!r}; known: "
                         + ", ".join(k.pattern for k in KINDS.values()))
    if m["joint"] is not None:
        return Term(name, "moment", joint=int(m["joint"]))
    if m["cable"] is not None:
        return Term(name, m["ckind"], cable=int(m["cable"]))
    return Term(name, m["glob"])


def terms_of(n: int) -> list[Term]:
    """Every discovered term of a robot of n joints."""
    out = [term(f"joint_{i}_moment") for i in range(1, n + 1)]
    out += [term(f"cable_{j}_{kind}") for kind in ("stiffening", "load_cell", "lumped")
            for j in range(4)]
    return out + [term(k) for k in ("pretension_drift", "stiffness_drift", "load_scale")]


def coefficients(values: tuple[tuple[str, float], ...], kind: str) -> dict[Term, float]:
    """The terms of one kind among a model's `discovered` values, with their coefficients."""
    return {t: c for name, c in values if (t := term(name)).kind == kind}


def cable_vector(values: tuple[tuple[str, float], ...], kind: str) -> np.ndarray:
    """The coefficients (4,) of the per-cable terms of one kind (0 for the others)."""
    out = np.zeros(4)
    for t, c in coefficients(values, kind).items():
        out[t.cable] = c
    return out


def tension_change(
    p: RobotParams, values: tuple[tuple[str, float], ...], T: np.ndarray, elapsed: float
) -> tuple[np.ndarray, np.ndarray]:
    """ΔT (4,) N that the tension terms add to actuator tensions T (4,) N at time `elapsed`
    s, and ∂ΔT/∂T (4,): stiffening c·u² (u = max(T - T_pre, 0)/k, stretched cables only),
    pretension drift a·t, stiffness drift b·t·(T - T_pre) (taut cables; slack ones carry
    none).  A change that would make a cable push slackens it (T + ΔT >= 0), so a falling
    pretension slackens the cables where the robot's would; a rising one cannot tighten a
    cable the spring law left slack (its tension there is not known), a first-order error
    within a·t of the slack edge."""
    taut = T > 0
    u = np.maximum(T - p.pretension, 0.0) / p.k
    c = cable_vector(values, "stiffening")
    glob = dict(values)
    a, b = glob.get("pretension_drift", 0.0), glob.get("stiffness_drift", 0.0)
    raw = c * u * u + taut * (a + b * (T - p.pretension)) * elapsed
    slack = raw < -T
    return np.where(slack, -T, raw), np.where(slack, -1.0, 2 * c * u / p.k + taut * b * elapsed)


@dataclass
class Clock:
    """The unit's state: the time (s) since the recording's start at which the drifts act,
    and the cables' sliding directions (for a cable's lumped friction)."""

    elapsed: float
    cables: FrictionState

    def copy(self) -> Clock:
        return Clock(self.elapsed, self.cables.copy())


class Discovered(Effect):
    """Terms of the diagnosis' dictionary, fitted like any effect (module docstring)."""

    name = "discovered"
    keys: ClassVar[dict[str, Any]] = {"discovered": (), "discovered_frozen_at": 0.0}
    transforms_inputs = True
    has_joint_terms = True
    has_span_law = True
    stateful = True
    state_keys = ("elapsed", "slide")
    conservative = False  # the drifts depend on the time
    reads_tensions = True

    def check(self, key: str, value: Any) -> Any:
        if key == "discovered_frozen_at":
            return super().check(key, value)
        items = value.items() if isinstance(value, dict) else value
        try:
            pairs = {str(name): float(c) for name, c in items}
        except (TypeError, ValueError):
            raise ValueError(f"discovered must map term names to numbers, got {value!r}") from None
        for name, c in pairs.items():
            term(name)
            if not np.isfinite(c):
                raise ValueError(f"discovered term {name} must be finite, got {c}")
        return tuple(sorted((k, v) for k, v in pairs.items() if v != 0.0))

    def active(self, effects: Any) -> bool:
        return bool(effects.discovered)

    def plain(self, key: str, value: Any) -> Any:
        return dict(value) if key == "discovered" else value

    def validate(self, p: RobotParams, effects: Any) -> None:
        for name, c in effects.discovered:
            t = term(name)
            if c < KINDS[t.kind].lower:
                raise ValueError(f"discovered term {name} must be >= {KINDS[t.kind].lower}, got {c}")
            if t.joint is not None and not 1 <= t.joint <= p.n_joints:
                raise ValueError(f"discovered term {name}: joint {t.joint} is not one of 1..{p.n_joints}")

    # -- physics ---------------------------------------------------------------------------
    def inputs(
        self, p: RobotParams, values: Effects, L: np.ndarray, F: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        s = dict(values.discovered).get("load_scale", 0.0)
        return L, (F * (1.0 + s) if s else F)

    def joint_terms(
        self, p: RobotParams, values: Effects, geo: Geometry, state: Clock, with_stiffness: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        M = np.zeros(geo.theta.shape)
        for t, m in coefficients(values.discovered, "moment").items():
            M[t.joint - 1] += m
        return M, (np.zeros(geo.theta.shape) if with_stiffness else None)

    def energy(self, p: RobotParams, values: Effects, geo: Geometry) -> float:
        return -float(self.joint_terms(p, values, geo, None, False)[0] @ geo.theta)

    def span_law(
        self, p: RobotParams, values: Effects, geo: Geometry, state: Clock, T: np.ndarray | None,
        derivative: bool,
    ) -> SpanLaw | None:
        dT, slope = tension_change(p, values.discovered, T, state.elapsed)
        friction, dfriction = lumped_friction_shift(
            T, entry_slide(state.cables.slide), cable_vector(values.discovered, "lumped"))
        shift, dshift = friction - dT, dfriction - slope
        if not shift.any() and not dshift.any():
            return None
        shape = (geo.theta.shape[0], 4)
        return SpanLaw(None, np.broadcast_to(shift, shape), np.broadcast_to(dshift, shape))

    def tension_reading(
        self, p: RobotParams, values: Effects, state: Clock, T: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        dT, slope = tension_change(p, values.discovered, T, state.elapsed)
        return T + dT + cable_vector(values.discovered, "load_cell"), 1.0 + slope

    # -- state -----------------------------------------------------------------------------
    def new_state(self, p: RobotParams, values: Effects) -> Clock:
        return Clock(values.discovered_frozen_at, new_slide_state(p.n_joints, SLIDE_RULES[1]))

    def set_state(self, p: RobotParams, values: Effects, state: Clock, key: str, value: Any) -> Clock:
        if key == "slide":  # per cable (4,), or per hole (2n-1, 4): its entry is the cable's
            s = np.asarray(value, dtype=float)
            if s.shape[-1:] != (4,) or s.ndim > 2 or not np.all(np.isfinite(s)):
                raise ValueError(f"slide must be finite, (4,) or (holes, 4), got shape {s.shape}")
            state.cables.slide = entry_slide(s)
            return state
        t = float(value)
        if not np.isfinite(t):
            raise ValueError(f"elapsed must be a finite time in s, got {value!r}")
        state.elapsed = t
        return state

    def advance(self, p: RobotParams, values: Effects, state: Clock, L: np.ndarray,
                free: tuple[np.ndarray, np.ndarray] | None) -> None:
        """The cables' sliding directions after command L (the command rule)."""
        advance_slide(p, state.cables, L, SLIDE_RULES[1], SLIP_LENGTH, None)

    def copy_state(self, state: Clock) -> Clock:
        return state.copy()


DISCOVERED = Discovered()
