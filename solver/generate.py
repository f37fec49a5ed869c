"""Simulated recordings with hidden physics, for proving `hrm diagnose` (SPEC §6, §7).

The test protocol follows the seed paper: quasi-static sweeps of the kinematic
command Θ = 0 → 90° → 0 in several bending planes, then tip loads 0 → 100 → 0 g in
20 g steps with the command held at 0, 30, 60 and 90°.  The command is a function
of continuous time; samples are taken every `dt`.

The "true" robot realises the effects more richly than the fit models them, and by
its own code rather than the fit's:

- friction: every hole of every cable has its own stick-slip state s ∈ [-1, 1]
  (a Dahl model: s relaxes towards the sign of the cable's slide through that hole
  over a slip length δ).  The slide through a hole is computed from the change of
  the cable path distal to it and of the cable's strain, so holes near the tip
  stick longer, and tip loads make cables slip although the command is still.  At a
  hole the tension drops by the capstan factor e^(-μ·s·w) (w the hole's wrap) and by
  s·f/(2n-1), a share of the constant (Coulomb) friction force f per cable;
- lumped friction (a sheath entry, an actuator pulley, a rigid-body engine's tendon
  friction): a dry-friction force of at most f on each cable's path length as a whole,
  against its rate.  Each cable's friction is an elastoplastic element anchored where the
  path last slipped: it sticks while the path length l_j stays within the slip length δ
  of the anchor (a spring of stiffness f/δ) and slips, carrying ±min(f, T_j) on the whole
  cable, beyond it.  It follows the robot's own path with friction, not the command, so a
  load on a held command makes the cables stick and slip too;
- gravity: each segment's mass is spread over several points between its contact
  points, the tip mass sits at the tip point; the load is computed point by point;
- time delay: measurements at t show the state for the continuous command at t - τ;
- cable offsets: cable j really gets L_j + o_j (actuator zeroing error);
- a stiff joint: joint i alone has a restoring moment -κ_i·θ_i (a fouled joint);
- a stiffening cable (outside the fitted library, for "unexplained"): cable j's tension
  grows faster than linearly once stretched beyond its pretension state,
  T_j = T_pre + k·u·(1 + max(u, 0)/u_0), u = l_j - L_j: a braided cable whose strands
  settle, or a cable whose stiffness rises with load;
- a kinked joint (outside the fitted library): joint i alone is pushed by a constant
  moment m_i, whatever its angle (a bent flexure, or a cable snagged at that joint): no
  library unit has a moment that does not vanish on the straight robot at one joint;
- pretension creep (outside the fitted library): the pretension grows by a N/s over the
  recording, T_pre(t) = T_pre + a·t (t from the recording's start; a cable settling or
  creeping, a < 0), realised as every cable getting L_j - a·t/k;
- a load cell off (outside the fitted library, a measurement fault): cable j's recorded
  tension is the true one plus a constant o_j (a load cell whose zero drifted);
- force bias, joint stiffness, cable stiffness, pretension and hole radius are
  values of the true robot that the nominal robot file does not know.

`OPTIONS` lists what `hrm generate --effect NAME=VALUE` can hide, one row per option.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .cables import cable_lengths, span_terms
from .diagnosis.replay import MOMENT_TOLERANCE
from .effects import Effects
from .kinematics import Frames, cross, kinematic_angles
from .model import Model
from .params import RobotParams
from .statics import combine_terms, configuration_terms
from .stops import joints_on_stops


# ---------------------------------------------------------------------------------------
# the simulated robot's own equilibrium solver, independent of the estimator's SQP
# ---------------------------------------------------------------------------------------
def descent_step(K: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Newton step H⁻¹M on the energy, H = -sym(K) shifted to be positive definite (rad)."""
    H = -0.5 * (K + K.T)
    scale = max(float(np.trace(H)) / max(H.shape[0], 1), 1e-12)
    try:
        c = np.linalg.cholesky(H - 1e-6 * scale * np.eye(H.shape[0]))
    except np.linalg.LinAlgError:
        H = H + (1e-3 * scale - np.linalg.eigvalsh(H)[0]) * np.eye(H.shape[0])
        c = np.linalg.cholesky(H)
    return np.linalg.solve(c.T, np.linalg.solve(c, M))


def projected_newton(
    fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    theta: np.ndarray,
    limit: float,
    tol: float = MOMENT_TOLERANCE,
    max_iter: int = 40,
    max_step: float = 0.1,
    halvings: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Stable equilibrium M(θ) = 0 near θ with |θ_i| <= `limit`; `fun(θ)` -> (M, K=∂M/∂θ).

    Newton steps on the free joints with the Hessian -K made positive definite, a step
    bounded by `max_step` rad and halved (up to `halvings` times) until it lowers max |M|
    (a kink of the moments, a cable going slack or a friction element slipping, would
    otherwise make the iterates jump between its two sides), joints pushed into a limit
    held there.  Returns θ and the boolean mask of free joints.
    """
    theta = np.clip(np.asarray(theta, dtype=float), -limit, limit)
    M, K = fun(theta)
    for _ in range(max_iter):
        free = ~joints_on_stops(M, theta, limit)
        res = np.max(np.abs(M[free]), initial=0.0)
        if res < tol:
            return theta, free
        step = descent_step(K[np.ix_(free, free)], M[free])
        big = np.max(np.abs(step))
        if big > max_step:
            step *= max_step / big
        for _ in range(halvings + 1):
            trial = theta.copy()
            trial[free] = np.clip(theta[free] + step, -limit, limit)
            M_trial, K_trial = fun(trial)
            if np.max(np.abs(M_trial[free]), initial=0.0) < res:
                break
            step = 0.5 * step
        theta, M, K = trial, M_trial, K_trial
    return theta, ~joints_on_stops(M, theta, limit)


@dataclass(frozen=True)
class Truth:
    """Hidden physics of the simulated robot; defaults are the nominal robot.

    mu: capstan coefficient; friction_force f (N): constant (Coulomb) friction per cable;
    lumped_friction (N): a dry-friction force on each cable's whole path length, which also
    holds a slack cable when lumped_held (a tendon that can push); slip_length
    δ (m) of the per-hole stick-slip state and of the lumped friction's stick band; gravity
    (3,) m/s², segment_mass, tip_mass (kg), mass_points per segment; stiffness_factor (-);
    pretension (N) and hole_radius (m), None = robot file's; joint_stiffness κ (N·m/rad) for every joint;
    stiff_joints {joint (from 1): κ} extra restoring moments of single joints;
    force_bias (3,) N (recorded minus true); time_delay τ (s); cable_offset (4,) m (what
    cable j really gets minus its command); stiffening {cable (from 0): u_0 (m)};
    joint_moments {joint (from 1): m (N·m)} constant moments of single joints;
    load_cell_offset {cable (from 0): o (N)} recorded minus true tension of single cables;
    pretension_creep a (N/s): the pretension's rate of change over the recording.
    """

    mu: float = 0.0
    friction_force: float = 0.0
    lumped_friction: float = 0.0
    lumped_held: bool = False
    slip_length: float = 2e-5
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    segment_mass: float = 0.0
    tip_mass: float = 0.0
    mass_points: int = 5
    stiffness_factor: float = 1.0
    pretension: float | None = None
    hole_radius: float | None = None
    joint_stiffness: float = 0.0
    stiff_joints: dict[int, float] = field(default_factory=dict)
    force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_delay: float = 0.0
    cable_offset: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    stiffening: dict[int, float] = field(default_factory=dict)
    joint_moments: dict[int, float] = field(default_factory=dict)
    load_cell_offset: dict[int, float] = field(default_factory=dict)
    pretension_creep: float = 0.0

    @property
    def has_friction(self) -> bool:
        """True when the cables rub at the holes."""
        return self.mu > 0 or self.friction_force > 0

    def robot(self, p: RobotParams) -> RobotParams:
        """The true robot's SPEC §1 values (masses are handled here, not in `p`)."""
        return p.replace(
            cable_youngs_modulus=p.cable_youngs_modulus * self.stiffness_factor,
            pretension=p.pretension if self.pretension is None else self.pretension,
            hole_radius=p.hole_radius if self.hole_radius is None else self.hole_radius,
            segment_mass=0.0, tip_mass=0.0, gravity=(0.0, 0.0, 0.0),
        )

    def joint_stiffnesses(self, n: int) -> np.ndarray:
        """κ_i of every joint (n,), N·m/rad."""
        return per_joint(np.full(n, self.joint_stiffness), self.stiff_joints, "stiff joint")

    def tension_offsets(self) -> np.ndarray:
        """Recorded minus true tension of every cable (4,), N."""
        out = np.zeros(4)
        for j, value in self.load_cell_offset.items():
            if not 0 <= j < 4:
                raise ValueError(f"load cell {j} is not one of cables 0..3")
            out[j] += value
        return out

    def constant_moments(self, n: int) -> np.ndarray:
        """The constant moments m_i of the kinked joints (n,), N·m."""
        return per_joint(np.zeros(n), self.joint_moments, "kinked joint")


def per_joint(base: np.ndarray, extra: dict[int, float], what: str) -> np.ndarray:
    """`base` (n,) with `extra` {joint from 1: value} added at those joints."""
    out = base.copy()
    n = out.size
    for joint, value in extra.items():
        if not 1 <= joint <= n:
            raise ValueError(f"{what} {joint} is not one of joints 1..{n}")
        out[joint - 1] += value
    return out


@dataclass(frozen=True)
class Schedule:
    """Waypoints of the protocol: times (W,) s, bend (W,2) rad (Θ_x, Θ_y), load (W,3) N.

    The bend is linear between waypoints; the load changes stepwise at a waypoint.
    """

    times: np.ndarray
    bend: np.ndarray
    load: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bend (N,2) rad and tip load (N,3) N at times t (s)."""
        bend = np.column_stack([np.interp(t, self.times, self.bend[:, i]) for i in range(2)])
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1)
        return bend, self.load[k]


def paper_protocol(
    planes_deg: tuple[float, ...] = (0.0, 90.0, 45.0, 180.0),
    load_planes_deg: tuple[float, ...] = (0.0, 90.0),
    sweep_time: float = 4.0,
    step_time: float = 0.5,
    max_bend_deg: float = 90.0,
    load_angles_deg: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0),
    loads_g: tuple[float, ...] = (0, 20, 40, 60, 80, 100),
) -> Schedule:
    """The seed paper's protocol as waypoints.

    Each plane φ (deg, from +x towards +y of the bend vector (Θ_x, Θ_y)) is swept
    0 → max → 0 in `sweep_time` per leg.  For each load plane and angle the command
    moves there, holds while the load rises and falls in `loads_g` (g, each level
    held `step_time`), and returns to straight.  The load acts in the bending plane,
    in the direction the tip moves as it bends.
    """
    t, bends, loads = [0.0], [np.zeros(2)], [np.zeros(3)]

    def go(bend: np.ndarray, dt: float, load: np.ndarray) -> None:
        t.append(t[-1] + dt)
        bends.append(bend)
        loads.append(load)

    for phi in np.deg2rad(planes_deg):
        u = np.array([np.cos(phi), np.sin(phi)])
        go(np.deg2rad(max_bend_deg) * u, sweep_time, np.zeros(3))
        go(np.zeros(2), sweep_time, np.zeros(3))
    levels = list(loads_g) + list(loads_g[-2::-1])
    for phi in np.deg2rad(load_planes_deg):
        u = np.array([np.cos(phi), np.sin(phi)])
        direction = np.array([u[1], -u[0], 0.0])  # pan (Θ_x > 0) moves the tip to -y
        for ang in np.deg2rad(load_angles_deg):
            bend = ang * u
            go(bend, sweep_time * max(ang / np.deg2rad(max_bend_deg), 0.25), np.zeros(3))
            for g in levels:
                go(bend, step_time, g * 1e-3 * 9.81 * direction)
            go(np.zeros(2), sweep_time * max(ang / np.deg2rad(max_bend_deg), 0.25), np.zeros(3))
    return Schedule(np.asarray(t), np.asarray(bends), np.asarray(loads))


@dataclass(frozen=True)
class Simulated:
    """A recording as arrays (SPEC §6 columns): t, L, F, tip, T, markers."""

    t: np.ndarray
    L: np.ndarray
    F: np.ndarray
    tip: np.ndarray
    T: np.ndarray
    markers: np.ndarray


class TrueRobot:
    """The simulated robot: its statics with the hidden effects and its friction state."""

    def __init__(self, p_nominal: RobotParams, truth: Truth) -> None:
        self.truth = truth
        self.p = truth.robot(p_nominal)
        n = self.p.n_joints
        self.holes = 2 * n - 1  # hole q: even q = upper face of segment q/2, odd = lower face
        self.state = np.zeros((self.holes, 4))
        kappa = truth.joint_stiffnesses(n)
        self._springs = Model(self.p, Effects(joint_stiffness=kappa.tolist() if kappa.any() else 0.0))
        self._kinks = truth.constant_moments(n)
        for j in truth.stiffening:
            if not 0 <= j < 4:
                raise ValueError(f"stiffening cable {j} is not one of cables 0..3")
        # distal[q, i]: span i lies beyond hole q (0-based span i follows holes q <= 2i)
        q, i = np.arange(self.holes)[:, None], np.arange(n)[None, :]
        self.distal = (2 * i >= q).astype(float)
        self.free_length = self.p.cable_length - self.p.straight_tip_z
        self._last_L: np.ndarray | None = None
        frac = (np.arange(truth.mass_points) + 0.5) / truth.mass_points
        self.mass_z = -self.p.rolling_radius + self.p.segment_height * frac
        self.EA = self.p.k * self.p.cable_length
        #: path lengths (4,) m where the lumped friction last slipped (None before the first step)
        self.anchor: np.ndarray | None = None

    def _hole_tensions(
        self, theta: np.ndarray, s: np.ndarray, T: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tension of every span (n,4) N from the actuator-side T (4,) and the hole states
        s, and its capstan factor exp(-μ Σ_{holes before span i} s_qj w_q) (n,4); the
        Coulomb shares take min(f, T_j)/(2n-1)·Σ_{holes before span i} s_qj."""
        tr = self.truth
        wrap = np.repeat(np.abs(theta) / 2, 2)[: self.holes]  # hole q wraps |θ_{q//2}|/2
        factor = np.exp(-tr.mu * self.distal.T @ (s * wrap[:, None]))
        span = T * factor
        if tr.friction_force:
            span = span - np.minimum(tr.friction_force, T) / self.holes * (self.distal.T @ s)
        return span, factor

    def _stiffening(self, geo: object, L: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Extra tension ΔT (4,) N of the stiffening cables and its slope ∂ΔT/∂l (4,) N/m."""
        dT, slope = np.zeros(4), np.zeros(4)
        for j, u0 in self.truth.stiffening.items():
            u = geo.lengths[j] - L[j]
            if u > 0 and T[j] > 0:
                dT[j] = self.p.k * u * u / u0
                slope[j] = 2 * self.p.k * u / u0
        return dT, slope

    def _lumped(self, lengths: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tension the lumped friction adds to the whole of every cable (4,) N, its slope
        in the path length (4,) N/m, and the raw element force (4,) N: k_s·(l_j - a_j) for
        path lengths l (4,) m from the anchors a, k_s = f/δ, capped at ±min(f, T_j) (±f when
        `lumped_held`)."""
        tr = self.truth
        f = tr.lumped_friction
        band = np.full(4, f) if tr.lumped_held else np.minimum(f, T)
        ks = f / tr.slip_length
        raw = ks * (lengths - self.anchor)
        stuck = np.abs(raw) < band
        capped = (T < f) & (T > 0) & (not tr.lumped_held)
        slope = np.where(stuck, ks, np.sign(raw) * self.p.k * capped)
        return np.clip(raw, -band, band), slope, raw

    def _gravity(self, fk: Frames) -> np.ndarray:
        """Joint moments of the point masses (n,), N·m."""
        tr = self.truth
        g = np.asarray(tr.gravity)
        d = self.p.d
        # points D_s·(0,0,z) = o_up[s] + R_up[s][:,2]·(d + z), s = 1..n
        pts = fk.o_up[1:, None, :] + fk.R_up[1:, None, :, 2] * (d + self.mass_z)[None, :, None]
        f_pt = tr.segment_mass * g / tr.mass_points
        S = np.cumsum(pts.sum(axis=1)[::-1], axis=0)[::-1]
        C = tr.mass_points * np.arange(self.p.n_joints, 0, -1)[:, None]
        M = cross(fk.axes, S - C * fk.contacts) @ f_pt
        M += cross(fk.axes, fk.tip - fk.contacts) @ (tr.tip_mass * g)
        return M

    def moments(
        self, theta: np.ndarray, L: np.ndarray, F: np.ndarray, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Frames]:
        """(M, K≈∂M/∂θ, tensions, frames) of the true robot at θ with hole states s."""
        p = self.p
        geo = configuration_terms(p, theta)
        terms = combine_terms(self._springs, geo, L, F)
        M, K = terms.moments + self._kinks, terms.stiffness.dense().copy()
        T = terms.tensions
        G = geo.dg
        if self.truth.stiffening:
            dT, slope = self._stiffening(geo, L, T)
            T = T + dT
            M -= G @ dT
            K -= (G * slope) @ G.T + np.diag(geo.d2g @ dT)
        if self.truth.has_friction:
            span, factor = self._hole_tensions(theta, s, T)
            extra = span - T  # (n,4) span tension change
            M -= (extra * G).sum(axis=1)
            K -= ((factor - 1.0) * G * p.k * (T > 0)) @ G.T + np.diag((extra * geo.d2g).sum(axis=1))
        if self.truth.lumped_friction and self.anchor is not None:
            phi, slope = self._lumped(geo.lengths, T)[:2]
            M -= G @ phi
            K -= (G * slope) @ G.T + np.diag(geo.d2g @ phi)
        if self.truth.segment_mass or self.truth.tip_mass:
            M += self._gravity(geo.frames)
        return M, K, T, geo.frames

    def _proximal_paths(self, theta: np.ndarray) -> np.ndarray:
        """Cable path from the base to each hole (holes, 4), m."""
        return (1.0 - self.distal) @ span_terms(self.p, theta)[0]

    def step(
        self, theta: np.ndarray, L: np.ndarray, F: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, Frames]:
        """Equilibrium for inputs (L, F) from θ, updating the stick-slip state.

        The cable material at hole q has coordinate ρ_q = C - L + (l_free + x_q)/(1 + ε)
        (x_q: path from the base to the hole, l_free: free length outside the robot,
        ε = T/EA), so it slides towards the actuator by Δρ_q ≈ -ΔL + Δx_q - (l_free + x_q)·ΔT/EA.
        """
        lim = self.p.joint_limit
        if self.truth.lumped_friction and self.anchor is None:
            self.anchor = cable_lengths(self.p, theta)
        x0 = self._proximal_paths(theta)
        T0 = self.moments(theta, L, F, self.state)[2]
        dL = L - self._last_L if self._last_L is not None else np.zeros(4)
        self._last_L = L.copy()
        s = self.state
        friction = self.truth.has_friction
        for _ in range(3 if friction else 1):
            theta_new, _ = projected_newton(lambda th, s=s: self.moments(th, L, F, s)[:2], theta, lim)
            T, fk = self.moments(theta_new, L, F, s)[2:]
            if not friction:
                break
            x1 = self._proximal_paths(theta_new)
            haul = -dL[None, :] + (x1 - x0) - (self.free_length + x1) * (T - T0)[None, :] / self.EA
            sign = np.sign(haul)
            relax = np.exp(-np.abs(haul) / self.truth.slip_length)
            s = sign + (self.state - sign) * relax
        self.state = s
        if self.truth.lumped_friction:
            # the element slips where its force would leave the band: the anchor follows
            lengths = cable_lengths(self.p, theta_new)
            phi, _, raw = self._lumped(lengths, T)
            ks = self.truth.lumped_friction / self.truth.slip_length
            self.anchor = np.where(raw != phi, lengths - phi / ks, self.anchor)
        return theta_new, T, fk


#: a true robot's rest for the inputs it gets (L (4,) m, F (3,) N), by continuation from
#: its previous rest: tensions (4,) N, tip (3,) m, markers (n,3) m
Rest = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def generator_rest(p_nominal: RobotParams, truth: Truth) -> Rest:
    """This generator's true robot (`TrueRobot`) as a `Rest`, starting straight."""
    robot = TrueRobot(p_nominal, truth)
    theta = np.zeros(p_nominal.n_joints)

    def rest(L: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nonlocal theta
        theta, T, fk = robot.step(theta, L, F)
        return T, fk.tip, fk.markers
    return rest


def simulate(
    p_nominal: RobotParams,
    truth: Truth,
    schedule: Schedule | None = None,
    dt: float = 0.05,
    noise: float = 1e-4,
    tension_noise: float = 0.02,
    seed: int = 0,
    rest: Rest | None = None,
) -> Simulated:
    """Record the true robot along `schedule` (default `paper_protocol()`); `rest` is the
    true robot (default this generator's, `generator_rest`; another engine's for
    `hrm generate --engine`).

    Commands are kinematic commands of the *nominal* robot, L = l(θ_kin); the robot gets
    the command at t - `truth.time_delay` plus `truth.cable_offset` (less a·t/k for a
    `truth.pretension_creep` a); recorded forces are the
    true load plus `truth.force_bias`, recorded tensions the true ones plus
    `truth.load_cell_offset`; tip, markers (m) and tensions (N) get seeded Gaussian noise of
    std `noise` and `tension_noise`.
    """
    sched = paper_protocol() if schedule is None else schedule
    t = np.arange(0.0, sched.times[-1] + 1e-12, dt)
    bend_cmd, load_cmd = sched.at(t)
    bend_true, load_true = sched.at(t - truth.time_delay)
    n = p_nominal.n_joints

    def command(bend: np.ndarray) -> np.ndarray:
        return np.array([cable_lengths(p_nominal, kinematic_angles(p_nominal, b[0], b[1])) for b in bend])

    L_rec = command(bend_cmd)
    rest = generator_rest(p_nominal, truth) if rest is None else rest
    offsets = truth.tension_offsets()
    creep = (truth.pretension_creep * (t - truth.time_delay) / truth.robot(p_nominal).k)[:, None]
    L_true = command(bend_true) + np.asarray(truth.cable_offset) - creep
    N = t.shape[0]
    tip, T, markers = np.empty((N, 3)), np.empty((N, 4)), np.empty((N, n, 3))
    for k in range(N):
        T[k], tip[k], markers[k] = rest(L_true[k], load_true[k])
    rng = np.random.default_rng(seed)
    return Simulated(
        t, L_rec, load_cmd + np.asarray(truth.force_bias),
        tip + rng.normal(0, noise, tip.shape), T + offsets + rng.normal(0, tension_noise, T.shape),
        markers + rng.normal(0, noise, markers.shape),
    )


# ---------------------------------------------------------------------------------------
# the options of `hrm generate --effect NAME=VALUE`, one row each
# ---------------------------------------------------------------------------------------
def _number(name: str, value: Any) -> float:
    if isinstance(value, list | tuple):
        raise ValueError(f"{name} wants one number, got {value!r}")
    return float(value)


def _numbers(name: str, value: Any, size: int) -> tuple[float, ...]:
    vals = tuple(float(v) for v in (value if isinstance(value, list | tuple) else [value]))
    if len(vals) != size:
        raise ValueError(f"{name} wants {size} comma-separated numbers, got {value!r}")
    return vals


def _index_and_value(name: str, value: Any) -> tuple[int, float]:
    i, v = _numbers(name, value, 2)
    if i != int(i):
        raise ValueError(f"{name} wants an index and a value, got {value!r}")
    return int(i), v


@dataclass(frozen=True)
class Option:
    """One `--effect NAME=VALUE` option: what it simulates (`help`), the `Truth` fields it
    sets from VALUE (`fields`: name, value -> {field: value}), and the defaults of other
    fields it implies (kept when the user sets them too)."""

    help: str
    fields: Callable[[str, Any], dict[str, Any]]
    defaults: dict[str, Any] = field(default_factory=dict)


def _scalar(truth_field: str) -> Callable[[str, Any], dict[str, Any]]:
    return lambda name, v: {truth_field: _number(name, v)}


def _vector(truth_field: str, size: int) -> Callable[[str, Any], dict[str, Any]]:
    return lambda name, v: {truth_field: _numbers(name, v, size)}


def _keyed(truth_field: str) -> Callable[[str, Any], dict[str, Any]]:
    return lambda name, v: {truth_field: dict([_index_and_value(name, v)])}


#: every option of `hrm generate --effect`, by name
OPTIONS: dict[str, Option] = {
    "cable_friction": Option("capstan friction μ, stick-slip per hole (cable_friction=0.1)", _scalar("mu")),
    "friction_force": Option("constant (Coulomb) friction force per cable, N, shared by its holes, "
                             "stick-slip per hole (friction_force=0.5)", _scalar("friction_force")),
    "lumped_friction": Option("friction force per cable on its whole length, N, against its path's "
                              "rate (a sheath entry, a pulley), stick-slip per cable, none on a "
                              "slack cable (lumped_friction=0.3)", _scalar("lumped_friction")),
    "lumped_friction_held": Option("the same, but also holding a slack cable, which may then push "
                                   "(MuJoCo's tendon frictionloss) (lumped_friction_held=1.0)",
                                   lambda name, v: {"lumped_friction": _number(name, v),
                                                    "lumped_held": True}),
    "slip_length": Option("stick-slip length of the friction at a hole or of a cable's path, m "
                          "(slip_length=2e-5)", _scalar("slip_length")),
    "gravity": Option("gravity in the base frame, m/s² (gravity=0,-9.81,0; masses default 5 g tip, "
                      "0.5 g per segment)", _vector("gravity", 3),
                      {"tip_mass": 5e-3, "segment_mass": 5e-4}),
    "tip_mass": Option("tip mass, kg (tip_mass=8e-3)", _scalar("tip_mass")),
    "segment_mass": Option("mass per segment, kg (segment_mass=1e-3)", _scalar("segment_mass")),
    "mass_points": Option("points a segment's mass is spread over (mass_points=5)",
                          lambda name, v: {"mass_points": int(_number(name, v))}),
    "cable_stiffness": Option("cable stiffness factor (cable_stiffness=0.8)", _scalar("stiffness_factor")),
    "pretension": Option("pretension, N (pretension=6.5)", _scalar("pretension")),
    "hole_radius": Option("hole radius, m (hole_radius=1.7e-3)", _scalar("hole_radius")),
    "joint_stiffness": Option("restoring moment at every joint, N·m/rad (joint_stiffness=0.02)",
                              _scalar("joint_stiffness")),
    "stiff_joint": Option("one joint (from 1) stiffer by κ N·m/rad, a fouled joint (stiff_joint=4,0.05)",
                          _keyed("stiff_joints")),
    "force_bias": Option("force sensor bias, N (force_bias=0,0.05,0)", _vector("force_bias", 3)),
    "time_delay": Option("measurements lag the commands, s (time_delay=0.1)", _scalar("time_delay")),
    "cable_offset": Option("per-cable zeroing error: cable j gets L_j + o_j, m "
                           "(cable_offset=2.5e-4,0,0,0)", _vector("cable_offset", 4)),
    "stiffening_cable": Option("not in the fitted library: cable j (from 0) stiffens once stretched, "
                               "T = T_pre + k·u·(1 + u/u0) for u > 0 (stiffening_cable=1,1e-4)",
                               _keyed("stiffening")),
    "kinked_joint": Option("not in the fitted library: joint i (from 1) pushed by a constant moment "
                           "m N·m at every angle, a bent flexure (kinked_joint=5,2e-3)",
                           _keyed("joint_moments")),
    "load_cell_offset": Option("not in the fitted library, a measurement fault: cable j's (from 0) "
                               "load cell reads o N high (load_cell_offset=1,1.0)",
                               _keyed("load_cell_offset")),
    "pretension_creep": Option("not in the fitted library: the pretension drifts by a N/s over the "
                               "recording, T_pre + a·t (pretension_creep=-0.02)",
                               _scalar("pretension_creep")),
}


def options_help() -> str:
    """One line per `--effect` option, for `hrm generate --help`."""
    return "; ".join(f"{name}: {opt.help}" for name, opt in OPTIONS.items())


def truth_from_effects(effects: dict[str, object]) -> Truth:
    """A `Truth` from `--effect` options (`OPTIONS`): name -> number or list of numbers."""
    kw: dict[str, Any] = {}
    defaults: dict[str, Any] = {}
    for name, value in effects.items():
        opt = OPTIONS.get(name)
        if opt is None:
            raise ValueError(f"unknown effect {name!r}; known: {', '.join(OPTIONS)}")
        for key, v in opt.fields(name, value).items():
            kw[key] = {**kw[key], **v} if isinstance(v, dict) and key in kw else v
        defaults.update(opt.defaults)
    return Truth(**(defaults | kw))
