"""Cable friction (SPEC §7 `cable_friction`): one unit, three laws.

The spring law gives the actuator-side tension T_j of cable j.  Friction at the 2n-1
holes q the cable passes before its last span lowers the tension distally while the
cable is hauled in (s_qj = +1, it slides towards the actuator) and raises it while it is
paid out (s_qj = -1); s_qj is the last direction held while the cable stands still.
Span i lies beyond the holes q <= 2i and carries

    T_ij = T_j·exp(-μ·E_ij) - min(f, T_j)·C_ij,
    E_ij = Σ_{q<=2i} s_qj·w_q   (w_q = |θ_{q//2}|/2, the wrap of hole q),
    C_ij = Σ_{q<=2i} s_qj / (2n-1),

- `capstan` law (key `cable_friction` = μ): the tension falls by the capstan factor
  e^(-μ·w) at every hole, so it scales with the tension and the wrap;
- `constant` (Coulomb) law (key `cable_friction_force` = f, N): a dry-friction force of
  f per cable, shared equally by its holes (f/(2n-1) each), independent of tension and
  wrap; a cable sliding the same way at every hole loses f from the actuator to its
  last span.  Below f of actuator tension the friction is min(f, T_j): a cable that
  carries less cannot be held by more (continuous at T_j = 0, where a slack cable carries
  no friction, and never a pushing span when hauled).
- `lumped` law (`cable_friction_force` = f with `cable_friction_law = "lumped"`): a
  dry-friction force f at the cable's entry into the robot (a sheath entry, an actuator
  pulley), so the whole cable beyond it carries T_ij = T_j - s_j·min(f, T_j), s_j the
  cable's direction at its entry hole (q = 0): hauled in (s = +1) the robot sees less than
  the spring pulls, paid out or drawn out by the robot (s = -1) more.  This is what a
  rigid-body engine's tendon friction does (MuJoCo's `frictionloss`: a force of at most f
  on the tendon's length, against its rate; docs/decisions.md).  Key
  `cable_friction_slack` (`SLACK_RULES`) says what a slack cable does: "free" (the
  default) carries no friction, as a real cable; "held" keeps the band ±f below f of
  spring tension, T_ij = T_j - s_j·f, so a nearly slack cable is held by its friction and
  may even push: a tendon that can carry compression, as a rigid-body engine's tendon
  does (MuJoCo's `frictionloss` acts whatever the spring's tension) or a push-pull wire;
- `both`: capstan and constant; `capstan+lumped`: capstan and lumped.

How the slide is known is part of the model (key `cable_friction_slide`, `SLIDE_RULES`):
"holes" follows every hole, "command" one direction per cable (`advance_slide`, the one
rule that the live estimator and the diagnosis' replay share).  At hole q the cable
material moves towards the actuator by h_qj = -ΔL_j + Δx_qj - (l_free + x_qj)·ΔT_j/(k·l_ini)
(`hole_hauls`), with the path x_q and tensions T of the robot's equilibrium *without*
friction for the same inputs (the live estimator tracks it beside its own, `Model.free_effects`;
the replay takes the nominal model's): a reversal of the friction cannot feed back into
the slides it follows.  The "command" rule takes h_j = -ΔL_j.  The lumped law reads the
direction at the entry hole (q = 0, x_0 = 0: h_0j = -ΔL_j - l_free·ΔT_j/(k·l_ini), which has
the sign of -Δl_j, the cable's path shortening Δl_j = ΔL_j + ΔT_j/k, whenever the command
holds or moves with the path; `entry_slide`).  The friction reverses over a slip length δ
(key `cable_friction_slip`, m; Dahl's pre-sliding): s ← σ + (s - σ)·e^(-|h|/δ), σ = sign(h),
so s runs continuously from -1 to +1 while the cable slides a few δ (the stick band), and
a hole that barely moves (near the tip anchor) keeps its direction.  The slide history is
the unit's state (`FrictionState`), kept per tick beside the model, not in the solver.
Only the capstan factor depends on θ beyond the spans' own terms; the constant and lumped
laws add diagonal stiffness and their tension gain ∂T_ij/∂T_j only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..cables import span_lengths
from ..params import RobotParams
from .base import CompiledForm, Effect, Effects, SpanLaw

if TYPE_CHECKING:
    from ..geometry import Geometry

#: how a cable's sliding direction is inferred: from the command and the stretch, or the command
SLIDE_RULES = ("holes", "command")
#: slip length δ (m) over which a hole's friction reverses, the default of `cable_friction_slip`
SLIP_LENGTH = 2e-5
#: a cable that moves less than this (m) at a hole keeps its direction there when δ = 0
STILL = 1e-9
#: |θ| is smoothed as √(θ² + ε²) so the friction term has a continuous Jacobian (rad).
WRAP_SMOOTHING = 1e-4
#: what lumped friction does on a slack cable (key `cable_friction_slack`): nothing, or hold it
SLACK_RULES = ("free", "held")
#: where the friction force f (`cable_friction_force`) acts (key `cable_friction_law`):
#: shared by the holes, or on the whole cable at its entry
FORCE_LAWS = ("constant", "lumped")
#: friction laws (SPEC §7 `law`)
LAWS = ("capstan", "constant", "lumped", "both", "capstan+lumped")


def hole_paths(span_lengths: np.ndarray) -> np.ndarray:
    """x_q: cable path from the base to each hole q (2n-1, 4), m, from the spans g (n, 4).

    Hole q = 2i is the exit from segment i into span i, q = 2i+1 the entry into segment
    i+1 from span i, so x_q is the sum of the spans before index (q+1)//2.
    """
    before = np.vstack([np.zeros((1, 4)), np.cumsum(span_lengths, axis=0)])
    return before[(np.arange(hole_count(span_lengths.shape[0])) + 1) // 2]


def hole_hauls(
    p: RobotParams, dL: np.ndarray, x: np.ndarray, x_last: np.ndarray, dT: np.ndarray,
    dl: np.ndarray | None = None, slack: np.ndarray | None = None,
) -> np.ndarray:
    """How far the cable material moves towards the actuator at every hole (2n-1, 4), m,
    when the command changes by dL (4,), the path to the holes from x_last to x (2n-1, 4)
    and the tensions by dT (4,); the cables `slack` (4,) before and after follow their
    whole path's change dl (4,) m instead.

    The material at hole q sits at ρ_q = C - L + (l_free + x_q)/(1 + ε) along the cable
    (l_free = l_ini - robot length outside the robot, ε = T/(k·l_ini) its strain), so a
    step moves it by Δρ_q ≈ -ΔL + Δx_q - (l_free + x_q)·ΔT/(k·l_ini): the command hauls
    the cable in, a longer path to the hole pulls material through it, stretch lets less
    through.  Near the anchor at the tip the first two cancel and the cable hardly slides.
    A slack cable is not pulled by its command (the slack takes it up): it lies along the
    path from its tip anchor, so hole q sees it move by Δx_q - Δl_j, at the entry by -Δl_j.
    """
    free = p.cable_length - p.straight_tip_z
    haul = -dL[None, :] + (x - x_last) - (free + x) * (dT / (p.k * p.cable_length))[None, :]
    if slack is not None and dl is not None and slack.any():
        haul[:, slack] = (x - x_last)[:, slack] - dl[slack]
    return haul


def slide_after(last: np.ndarray, haul: np.ndarray, slip: float) -> np.ndarray:
    """Sliding direction s after a move of `haul` (m), +1 hauled in, -1 paid out, from
    `last`: s = σ + (last - σ)·e^(-|haul|/δ), σ = sign(haul), for slip length δ = `slip`
    (m); with δ = 0, σ where the cable moved by more than `STILL`, else `last`."""
    sign = np.sign(haul)
    if slip <= 0.0:
        return np.where(np.abs(haul) > STILL, sign, last)
    return sign + (last - sign) * np.exp(-np.abs(haul) / slip)


def smooth_abs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """√(θ² + ε²) - ε and its derivative: |θ| with a continuous slope (rad, -)."""
    root = np.sqrt(theta * theta + WRAP_SMOOTHING**2)
    return root - WRAP_SMOOTHING, theta / root


def hole_count(n_joints: int) -> int:
    """Holes a cable passes before its last span: per joint the exit from segment i-1 and
    the entry into segment i, 2n - 1 in all (the entry into the last segment carries no span)."""
    return 2 * n_joints - 1


def friction_factors(
    theta: np.ndarray, mu: float, slide: np.ndarray, with_derivative: bool = True
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Capstan factors exp(-μ E_ij) (n,4) of every span and cable and the generators
    (both, first) (n,4 each) of ∂E_ij/∂θ_m (None unless `with_derivative`):
    ∂E_ij/∂θ_m = both_mj for m < i, first_ij for m = i, 0 for m > i.

    Hole q (0..2n-2) wraps w_q = |θ_{q//2}|/2; span i lies beyond holes q <= 2i, so its
    exposure is E_ij = Σ_{q<=2i} s_qj·w_q with s_qj the cable's sliding direction at the
    hole: `slide` (4,) is one direction per cable, the same at every hole (then
    E_ij = s_j·(Σ_{m<i}|θ_m| + |θ_i|/2)), or (2n-1, 4) one per hole.
    """
    n = theta.shape[0]
    a, da = smooth_abs(theta)
    s = np.broadcast_to(np.asarray(slide, dtype=float), (hole_count(n), 4))
    w = np.repeat(a / 2, 2)[: hole_count(n)]
    E = np.cumsum(s * w[:, None], axis=0)[0::2]
    if not with_derivative:
        return np.exp(-mu * E), None
    # hole q = 2m and 2m+1 wrap joint m: both lie before span i > m, only q = 2m before span m
    s_pad = np.vstack([s, np.zeros((1, 4))])
    both = (s_pad[0::2] + s_pad[1::2]) * (da / 2)[:, None]  # (n,4): joint m's two holes
    first = s_pad[0::2] * (da / 2)[:, None]  # (n,4): joint m's exit hole only
    return np.exp(-mu * E), (both, first)

def coulomb_shares(slide: np.ndarray, n: int) -> np.ndarray:
    """C_ij = Σ_{q<=2i} s_qj/(2n-1) (n,4): the share of the constant friction force that
    span i of cable j has lost, from `slide` (4,) per cable or (2n-1, 4) per hole."""
    s = np.broadcast_to(np.asarray(slide, dtype=float), (hole_count(n), 4))
    return np.cumsum(s, axis=0)[0::2] / hole_count(n)


def entry_slide(slide: np.ndarray) -> np.ndarray:
    """The cables' sliding directions at their entry into the robot (4,): `slide` itself
    when given per cable (4,), else its entry hole's row (q = 0) of the per-hole (2n-1, 4)."""
    s = np.asarray(slide, dtype=float)
    return s if s.ndim == 1 else s[0]


def lumped_friction_shift(
    T: np.ndarray, slide: np.ndarray, force: float | np.ndarray, held: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """What lumped friction takes off the tension of the whole cable (4,) N, s_j·min(f_j, T_j),
    and its derivative in the actuator tension T_j (4,): actuator-side tensions T (4,) N,
    directions at the entry s (4,) (+1 hauled in, -1 paid out, between while sticking) and
    friction forces f (N, one or one per cable).

    The cable beyond the entry carries T_j - s_j·min(f_j, T_j): with s = -1 (the robot draws
    the cable out) it pulls harder than its spring, with s = +1 less, and a slack cable
    (T_j = 0) carries none; below f the friction is the tension (continuous at T_j = 0, and
    a hauled cable never pushes).  `held` (slack rule "held"): s_j·f_j whatever the
    tension, a tendon that its friction holds even when slack (and that may push)."""
    f = np.broadcast_to(np.asarray(force, dtype=float), T.shape)
    if held:
        return slide * f, np.zeros_like(T)
    return slide * np.minimum(f, T), slide * (T < f)


def friction_law(mu: float, force: float, where: str = FORCE_LAWS[0]) -> str:
    """SPEC §7 `law` of friction with capstan coefficient μ and a friction force f (N) that
    acts `where` (`FORCE_LAWS`)."""
    if not force:
        return "capstan"
    return combined_law("capstan", where) if mu else where


def combined_law(a: str, b: str) -> str:
    """SPEC §7 `law` of two friction laws fitted together: `both` for capstan and constant
    (SPEC's name), else the two joined by "+" (`capstan+lumped`)."""
    pair = sorted({a, b}, key=LAWS.index)
    return "both" if pair == ["capstan", "constant"] else "+".join(pair)


@dataclass
class FrictionState:
    """Friction's slide history: the directions s (4,) or (2n-1, 4), the last command L
    (m) and, for the "holes" rule, the hole paths x_q (2n-1, 4) m, tensions (4,) N and
    whole path lengths l_j (4,) m of its friction-free equilibrium."""

    slide: np.ndarray
    last_L: np.ndarray | None = None
    path: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def copy(self) -> FrictionState:
        """An independent copy."""
        return FrictionState(self.slide.copy(), None if self.last_L is None else self.last_L.copy(),
                             self.path)


def new_slide_state(n_joints: int, rule: str) -> FrictionState:
    """The slide state before the first command: no direction yet (0), per hole or per cable."""
    return FrictionState(np.zeros((hole_count(n_joints), 4) if rule == "holes" else 4))


def advance_slide(
    p: RobotParams | None, state: FrictionState, L: np.ndarray, rule: str, slip: float,
    free: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Follow command L (4,) m: the slides after the move from the last command, by rule
    `rule` (`SLIDE_RULES`) and slip length `slip` (m); the "holes" rule reads robot `p` and
    `free` = (θ (n,) rad, tensions (4,) N), the equilibrium without friction for L.  The
    live estimator and the diagnosis' replay (`diagnosis.replay.slide_directions`) both step this,
    one command at a time."""
    path = None
    if rule == "holes":
        if free is None:
            raise ValueError('the "holes" slide rule needs the friction-free equilibrium')
        spans = span_lengths(p, free[0])
        path = (hole_paths(spans), np.array(free[1], dtype=float), spans.sum(axis=0))
    if state.last_L is not None:
        dL = L - state.last_L
        haul = -dL if path is None else hole_hauls(
            p, dL, path[0], state.path[0], path[1] - state.path[1], path[2] - state.path[2],
            (path[1] <= 0.0) & (state.path[1] <= 0.0))
        state.slide = slide_after(state.slide, haul, slip)
    state.last_L = np.array(L, dtype=float)
    state.path = path


class CableFriction(Effect):
    """Capstan friction at the holes and/or a friction force per cable (shared by its holes
    or lumped at its entry), with its slide state."""

    name = "cable_friction"
    keys: ClassVar[dict[str, Any]] = {
        "cable_friction": 0.0, "cable_friction_force": 0.0, "cable_friction_law": FORCE_LAWS[0],
        "cable_friction_slide": SLIDE_RULES[0], "cable_friction_slip": SLIP_LENGTH,
        "cable_friction_slack": SLACK_RULES[0]}
    has_span_law = True
    stateful = True
    state_keys = ("slide",)
    conservative = False

    def check(self, key: str, value: Any) -> Any:
        if key == "cable_friction_slide":
            if value not in SLIDE_RULES:
                raise ValueError(f"cable_friction_slide must be one of {SLIDE_RULES}, got {value!r}")
            return value
        if key == "cable_friction_slack":
            if value not in SLACK_RULES:
                raise ValueError(f"cable_friction_slack says what lumped friction does on a slack "
                                 f"cable, one of {SLACK_RULES}, got {value!r}")
            return value
        if key == "cable_friction_law":
            if value not in FORCE_LAWS:
                raise ValueError(f"cable_friction_law says where cable_friction_force acts, one of "
                                 f"{FORCE_LAWS}, got {value!r} (capstan friction is cable_friction = μ)")
            return value
        if key == "cable_friction_slip":
            value = float(value)
            if not value >= 0.0 or not np.isfinite(value):
                raise ValueError(f"cable_friction_slip must be a finite length >= 0 m, got {value!r}")
            return value
        return super().check(key, value)

    def active(self, values: Effects) -> bool:
        return bool(values.cable_friction or values.cable_friction_force)

    def span_law(
        self, p: RobotParams, values: Effects, geo: Geometry, state: FrictionState,
        T: np.ndarray | None, derivative: bool,
    ) -> SpanLaw | None:
        slide = state.slide
        if not slide.any():
            return None
        mu, force = values.cable_friction, values.cable_friction_force
        factor = dlog = shift = dshift = None
        if mu:
            factor, dE = friction_factors(geo.theta, mu, slide, derivative)
            dlog = None if dE is None else (-mu * dE[0], -mu * dE[1])
        if force and values.cable_friction_law == "lumped":
            shape = (geo.theta.shape[0], 4)
            shift, dshift = (np.broadcast_to(v, shape)
                             for v in lumped_friction_shift(T, entry_slide(slide), force,
                                                            values.cable_friction_slack == "held"))
        elif force:
            C = coulomb_shares(slide, geo.theta.shape[0])
            shift = C * np.minimum(force, T)
            dshift = C * (T < force)
        return SpanLaw(factor, shift, dshift, dlog)

    def compiled_form(self, p: RobotParams, values: Effects) -> CompiledForm | None:
        """The capstan law is a tension factor, the lumped law a tension offset per cable; the
        constant law's shift, which grows along the cable, is not compiled."""
        if not values.cable_friction_force:
            return CompiledForm(tension_factor=True)
        if values.cable_friction_law == "lumped":
            return CompiledForm(tension_factor=bool(values.cable_friction), tension_offset=True)
        return None

    # -- state -----------------------------------------------------------------------------
    def new_state(self, p: RobotParams, values: Effects) -> FrictionState:
        return new_slide_state(p.n_joints, values.cable_friction_slide)

    def set_state(self, p: RobotParams, values: Effects, state: FrictionState, key: str,
                  value: Any) -> FrictionState:
        holes = hole_count(p.n_joints)
        s = np.asarray(value, dtype=float)
        if s.shape not in ((4,), (holes, 4)) or not np.all(np.isfinite(s)):
            raise ValueError(f"slide must be finite, (4,) or ({holes}, 4), got shape {s.shape}")
        return FrictionState(s.copy(), state.last_L, state.path)

    def follows_free_equilibrium(self, values: Effects) -> bool:
        return self.active(values) and values.cable_friction_slide == "holes"

    def advance(self, p: RobotParams, values: Effects, state: FrictionState, L: np.ndarray,
                free: tuple[np.ndarray, np.ndarray] | None) -> None:
        """The slides after command L (`advance_slide`, the model's rule and slip length)."""
        advance_slide(p, state, L, values.cable_friction_slide, values.cable_friction_slip, free)

    def copy_state(self, state: FrictionState) -> FrictionState:
        return state.copy()


FRICTION = CableFriction()
