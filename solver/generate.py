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
  stick longer, and tip loads make cables slip although the command is still;
- gravity: each segment's mass is spread over several points between its contact
  points, the tip mass sits at the tip point; the load is computed point by point;
- time delay: measurements at t show the state for the continuous command at t - τ;
- force bias, joint stiffness, cable stiffness, pretension and hole radius are
  values of the true robot that the nominal robot file does not know.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .cables import cable_lengths, span_terms
from .effects import Effects
from .identify import MOMENT_TOLERANCE
from .kinematics import Frames, cross, kinematic_angles
from .params import RobotParams
from .sqp import LIMIT_SLACK
from .statics import combine_terms, configuration_terms

#: the effect names a recording can hide, with their parameter keys (SPEC §7).
EFFECT_KEYS = {
    "cable_friction": "mu", "cable_stiffness": "stiffness_factor", "pretension": "pretension",
    "hole_radius": "hole_radius", "joint_stiffness": "joint_stiffness", "force_bias": "force_bias",
    "time_delay": "time_delay", "gravity": "gravity",
}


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
) -> tuple[np.ndarray, np.ndarray]:
    """Stable equilibrium M(θ) = 0 near θ with |θ_i| <= `limit`; `fun(θ)` -> (M, K=∂M/∂θ).

    Newton steps on the free joints with the Hessian -K made positive definite, a step
    bounded by `max_step` rad, joints pushed into a limit held there.  Returns θ and
    the boolean mask of free joints.
    """
    theta = np.clip(np.asarray(theta, dtype=float), -limit, limit)
    for _ in range(max_iter):
        M, K = fun(theta)
        pinned = ((theta >= limit - LIMIT_SLACK) & (M > 0)) | ((theta <= -limit + LIMIT_SLACK) & (M < 0))
        free = ~pinned
        if np.max(np.abs(M[free]), initial=0.0) < tol:
            return theta, free
        step = descent_step(K[np.ix_(free, free)], M[free])
        big = np.max(np.abs(step))
        if big > max_step:
            step *= max_step / big
        theta = theta.copy()
        theta[free] = np.clip(theta[free] + step, -limit, limit)
    M, _ = fun(theta)
    return theta, ~(((theta >= limit - LIMIT_SLACK) & (M > 0)) | ((theta <= -limit + LIMIT_SLACK) & (M < 0)))



@dataclass(frozen=True)
class Truth:
    """Hidden physics of the simulated robot; defaults are the nominal robot.

    mu: capstan coefficient; slip_length δ (m) of the per-hole stick-slip state;
    gravity (3,) m/s², segment_mass, tip_mass (kg), mass_points per segment;
    stiffness_factor (-); pretension (N) and hole_radius (m), None = robot file's;
    joint_stiffness κ (N·m/rad); force_bias (3,) N (recorded minus true);
    time_delay τ (s).
    """

    mu: float = 0.0
    slip_length: float = 2e-5
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    segment_mass: float = 0.0
    tip_mass: float = 0.0
    mass_points: int = 5
    stiffness_factor: float = 1.0
    pretension: float | None = None
    hole_radius: float | None = None
    joint_stiffness: float = 0.0
    force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_delay: float = 0.0

    def robot(self, p: RobotParams) -> RobotParams:
        """The true robot's SPEC §1 values (masses are handled here, not in `p`)."""
        return p.replace(
            cable_youngs_modulus=p.cable_youngs_modulus * self.stiffness_factor,
            pretension=p.pretension if self.pretension is None else self.pretension,
            hole_radius=p.hole_radius if self.hole_radius is None else self.hole_radius,
            segment_mass=0.0, tip_mass=0.0, gravity=(0.0, 0.0, 0.0),
        )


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
        self._spring_effects = Effects(joint_stiffness=truth.joint_stiffness)
        # distal[q, i]: span i lies beyond hole q (0-based span i follows holes q <= 2i)
        q, i = np.arange(self.holes)[:, None], np.arange(n)[None, :]
        self.distal = (2 * i >= q).astype(float)
        self.free_length = self.p.cable_length - self.p.straight_tip_z
        self._last_L: np.ndarray | None = None
        frac = (np.arange(truth.mass_points) + 0.5) / truth.mass_points
        self.mass_z = -self.p.rolling_radius + self.p.segment_height * frac
        self.EA = self.p.k * self.p.cable_length

    def _hole_factors(self, theta: np.ndarray, s: np.ndarray) -> np.ndarray:
        """exp(-μ Σ_{holes before span i} s_qj w_q) per span and cable (n,4)."""
        wrap = np.repeat(np.abs(theta) / 2, 2)[: self.holes]  # hole q wraps |θ_{q//2}|/2
        return np.exp(-self.truth.mu * self.distal.T @ (s * wrap[:, None]))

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
        terms = combine_terms(p, geo, L, F, "base", self._spring_effects)
        M, K = terms.moments.copy(), terms.stiffness.copy()
        T = terms.tensions
        if self.truth.mu > 0:
            extra = self._hole_factors(theta, s) - 1.0
            M -= (T * extra * geo.dg).sum(axis=1)
            K -= (extra * geo.dg * p.k * (T > 0)) @ geo.dg.T + np.diag((T * extra * geo.d2g).sum(axis=1))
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
        x0 = self._proximal_paths(theta)
        T0 = self.moments(theta, L, F, self.state)[2]
        dL = L - self._last_L if self._last_L is not None else np.zeros(4)
        self._last_L = L.copy()
        s = self.state
        for _ in range(3 if self.truth.mu > 0 else 1):
            theta_new, _ = projected_newton(lambda th, s=s: self.moments(th, L, F, s)[:2], theta, lim)
            T, fk = self.moments(theta_new, L, F, s)[2:]
            if self.truth.mu <= 0:
                break
            x1 = self._proximal_paths(theta_new)
            haul = -dL[None, :] + (x1 - x0) - (self.free_length + x1) * (T - T0)[None, :] / self.EA
            sign = np.sign(haul)
            relax = np.exp(-np.abs(haul) / self.truth.slip_length)
            s = sign + (self.state - sign) * relax
        self.state = s
        return theta_new, T, fk


def simulate(
    p_nominal: RobotParams,
    truth: Truth,
    schedule: Schedule | None = None,
    dt: float = 0.05,
    noise: float = 1e-4,
    tension_noise: float = 0.02,
    seed: int = 0,
) -> Simulated:
    """Record the true robot along `schedule` (default `paper_protocol()`).

    Commands are kinematic commands of the *nominal* robot, L = l(θ_kin); recorded
    forces are the true load plus `truth.force_bias`; tip, markers (m) and tensions
    (N) get seeded Gaussian noise of std `noise` and `tension_noise`.
    """
    sched = paper_protocol() if schedule is None else schedule
    t = np.arange(0.0, sched.times[-1] + 1e-12, dt)
    bend_cmd, load_cmd = sched.at(t)
    bend_true, load_true = sched.at(t - truth.time_delay)
    n = p_nominal.n_joints

    def command(bend: np.ndarray) -> np.ndarray:
        return np.array([cable_lengths(p_nominal, kinematic_angles(p_nominal, b[0], b[1])) for b in bend])

    L_rec = command(bend_cmd)
    L_true = command(bend_true)
    robot = TrueRobot(p_nominal, truth)
    N = t.shape[0]
    tip, T, markers = np.empty((N, 3)), np.empty((N, 4)), np.empty((N, n, 3))
    theta = np.zeros(n)
    for k in range(N):
        theta, T[k], fk = robot.step(theta, L_true[k], load_true[k])
        tip[k], markers[k] = fk.tip, fk.markers
    rng = np.random.default_rng(seed)
    return Simulated(
        t, L_rec, load_cmd + np.asarray(truth.force_bias),
        tip + rng.normal(0, noise, tip.shape), T + rng.normal(0, tension_noise, T.shape),
        markers + rng.normal(0, noise, markers.shape),
    )


def truth_from_effects(effects: dict[str, object]) -> Truth:
    """A `Truth` from SPEC §7 effect names: cable_friction=μ, gravity=[gx,gy,gz] (with
    tip_mass/segment_mass keys, defaults 5 g and 0.5 g), cable_stiffness=factor,
    pretension, hole_radius, joint_stiffness, force_bias=[bx,by,bz], time_delay;
    slip_length and mass_points tune the richer physics."""
    kw: dict[str, object] = {}
    for name, value in effects.items():
        if name == "cable_friction":
            kw["mu"] = float(value)
        elif name == "cable_stiffness":
            kw["stiffness_factor"] = float(value)
        elif name == "gravity":
            kw["gravity"] = tuple(float(v) for v in value)
            kw.setdefault("tip_mass", 5e-3)
            kw.setdefault("segment_mass", 5e-4)
        elif name in ("gravity", "force_bias"):
            kw[name] = tuple(float(v) for v in value)
        elif name in ("mass_points",):
            kw[name] = int(value)
        elif name in ("pretension", "hole_radius", "joint_stiffness", "time_delay", "tip_mass",
                      "segment_mass", "slip_length"):
            kw[name] = float(value)
        else:
            raise ValueError(f"unknown effect {name!r}; known: {', '.join(EFFECT_KEYS)}")
    return Truth(**kw)
