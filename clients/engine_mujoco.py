"""An independent simulator of the robot on MuJoCo (`hrm generate --engine mujoco`).

A second engine for look-alike recordings, so that `hrm diagnose` is not judged only on
the generator that shares its view of the world (`solver.generate`).  It is a tool, not
the estimator's physics: nothing in `solver/` or `service/` imports it, and `mujoco`
is a development dependency, imported only here (a clear error when it is missing).

The robot as MuJoCo sees it (SPEC §1-§4, built from `RobotParams` by `robot_mjcf`):

- each rolling joint i is two hinges of θ_i/2 about parallel axes 2r apart (axis x for
  odd, y for even joints): one at segment i-1's upper centre of curvature U_{i-1}, one at
  segment i's lower centre D_i, with a massless link between; a joint `equality` holds
  the second hinge at the first's angle (polycoef 0 1 0 0 0);
- each cable is a spatial tendon through sites at the hole points of SPEC §3: leaving
  segment i-1 at U_{i-1}·(hx, hy, c), entering segment i at D_i·(hx, hy, -c).  Its
  spring has stiffness k and a `springlength` deadband [0, rest]: tension only when
  stretched, rest = L_j - T_pre/k plus the tendon's constant in-segment pieces, which
  MuJoCo's tendon length includes and SPEC's path length leaves out (measured from the
  sites, `in_segment_lengths`).  Holes are recessed by `RECESS` into their segments, so
  a span in a joint's axis plane is not of zero length on the straight robot (there the
  length's gradient has a kink that makes the soft equality chatter);
- joint springs κ_i on each hinge as 2κ_i (two half angles), a kinked joint as a spring
  whose reference angle is offset, so that κ_i·θ_0 is its constant moment;
- segment masses at D_i·(0, 0, h/2 - r), the tip mass at the tip point, gravity; the
  link bodies and massless segments carry a token mass that `gravcomp` cancels;
- the tip force is a force applied at the tip point (`xfrc_applied`, world frame);
- lumped tendon friction is the tendon's `frictionloss`: a dry-friction force up to f
  against the rate of the tendon's whole length (see docs/engine_mujoco.md for what
  that does and does not share with our friction laws).

Quasi-static: every sample is settled to rest by MuJoCo's own damped dynamics (hinge
damping and armature change the path to rest, not the rest): the command moves to the
sample's value over `RAMP_STEPS` steps, then the model steps until the joint velocities,
and the change of the angles over one and over two steps (a period-2 oscillation keeps
velocities small but flips), are all below tolerance.  A sample that does not settle is
counted (`Settled.unsettled`) and raises unless allowed.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from solver.generate import Rest, Truth
from solver.params import RobotParams

#: m, how far each hole point is moved into its segment along the segment axis
RECESS = 1e-8
#: s, MuJoCo time step of the settling dynamics (not physical time)
TIMESTEP = 1e-3
#: kg·m², armature of every hinge: the inertia of the settling dynamics
ARMATURE = 1e-5
#: N·m·s/rad, damping of every hinge (overdamped settling)
DAMPING = 1e-2
#: steps over which a sample's command and load move from the previous sample's: slow against
#: the robot's settling, so that it follows its command quasi-statically as a real robot does.
#: Over 20 steps a heavy tip overshot and rebounded, and the rebound, not the command, set
#: the direction of the tendon friction (measured on the lumped+gravity case: the friction's
#: tension shift had the opposite sign of the command's in most sweep samples)
RAMP_STEPS = 300
#: rad: a sample is at rest when |q̇|·TIMESTEP and the change of q over 1 and 2 steps are below it
REST_TOLERANCE = 1e-10
#: steps between two checks of the rest (the last two steps of each are compared)
CHECK_EVERY = 25
#: steps a sample may take to come to rest
MAX_SETTLE_STEPS = 60000
#: steps a sample of a robot with tendon friction settles at most: MuJoCo's soft dry friction
#: can leave a sliding cable creeping for a long time (a rate that decays over ~10⁵ steps);
#: the sample is then taken as it is and counted (`Settled.unsettled`, `Settled.creep`)
FRICTION_SETTLE_STEPS = 2000
#: the soft constraints (equality, limits, friction) made as hard as MuJoCo allows: time
#: constant 2 steps, impedance 0.9999 (a constraint then yields by about
#: (1 - 0.9999)·(2 steps)²·force/armature)
SOLREF = f"{2 * TIMESTEP} 1"
SOLIMP = "0.9999 0.9999 0.001 0.5 2"
#: a token mass (kg) for bodies without mass; cancelled by gravcomp
TOKEN_MASS = 1e-6
#: the nominal robot: no hidden effect
NOMINAL = Truth()
#: options of `hrm generate --effect` this engine cannot realise, and why
UNSUPPORTED = {
    "mu": "capstan friction (cable_friction): a MuJoCo tendon has one dry friction on its "
          "whole length (friction_force), not a friction that grows with wrap",
    "stiffening": "stiffening_cable: MuJoCo's tendon spring is linear",
}


def import_mujoco() -> Any:
    """The `mujoco` module, or a clear error saying how to get it."""
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("the MuJoCo engine needs the `mujoco` package: pip install "
                           "'hrm-estimator[dev]' (or pip install mujoco)") from exc
    return mujoco


def check_truth(truth: Truth) -> None:
    """ValueError when `truth` asks for what this engine cannot realise."""
    if truth.mu:
        raise ValueError(f"--engine mujoco: {UNSUPPORTED['mu']}")
    if truth.stiffening:
        raise ValueError(f"--engine mujoco: {UNSUPPORTED['stiffening']}")


def _vec(v: Any) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(v))


def _hole_height(p: RobotParams, joint: int, hole: np.ndarray) -> float:
    """c = sqrt(r² - p²) of SPEC §3 for joint (1-based) and a hole (hx, hy)."""
    off_axis = hole[1] if joint % 2 == 1 else hole[0]
    return float(np.sqrt(p.rolling_radius**2 - off_axis**2))


def robot_mjcf(p: RobotParams, truth: Truth = NOMINAL) -> str:
    """The MJCF text of the true robot: `truth.robot(p)`'s geometry and cables, the
    truth's joint springs, masses and gravity, and its friction as tendon frictionloss.
    Rest lengths start at the straight command and are set per sample (`MujocoRobot`)."""
    check_truth(truth)
    q = truth.robot(p)
    n, r, d, h = q.n_joints, q.rolling_radius, q.d, q.segment_height
    kappa = truth.joint_stiffnesses(n)
    moments = truth.constant_moments(n)
    if np.any((moments != 0) & (kappa <= 0)):
        raise ValueError("--engine mujoco: a kinked joint is a joint spring with an offset rest "
                         "angle; give that joint a stiffness (stiff_joint or joint_stiffness)")
    rest_angle = np.divide(moments, kappa, out=np.zeros(n), where=kappa > 0)
    holes = q.holes
    seg_mass = truth.segment_mass

    def inertial(pos: tuple[float, float, float], mass: float) -> str:
        m = mass if mass > 0 else TOKEN_MASS
        i = max(m * 1e-6, 1e-12)
        return f'<inertial pos="{_vec(pos)}" mass="{m:.17g}" diaginertia="{i} {i} {i}"/>'

    def gravcomp(mass: float) -> str:
        return "" if mass > 0 else ' gravcomp="1"'

    lines = ['<mujoco model="hrm">',
             '<compiler angle="radian" autolimits="true"/>',
             f'<option timestep="{TIMESTEP}" integrator="RK4" gravity="{_vec(truth.gravity)}" '
             'iterations="200" tolerance="1e-15" ls_iterations="50" noslip_iterations="50">',
             '<flag contact="disable"/></option>',
             f'<default><joint armature="{ARMATURE}" damping="{DAMPING}" '
             f'limited="true" range="{-q.joint_limit / 2:.17g} {q.joint_limit / 2:.17g}" '
             f'solreflimit="{SOLREF}" solimplimit="{SOLIMP}"/></default>',
             "<worldbody>"]
    for j, hole in enumerate(holes):
        lines.append(f'<site name="c{j}_0u" pos="{_vec((*hole, _hole_height(q, 1, hole) - RECESS))}"/>')
    close = []
    for i in range(1, n + 1):
        axis = "1 0 0" if i % 2 == 1 else "0 1 0"
        ref = rest_angle[i - 1] / 2
        spring = f'stiffness="{2 * kappa[i - 1]:.17g}" springref="{ref:.17g}"'
        link_pos = (0.0, 0.0, 0.0) if i == 1 else (0.0, 0.0, -d)
        lines.append(f'<body name="link{i}" pos="{_vec(link_pos)}"{gravcomp(0.0)}>'
                     f'{inertial((0.0, 0.0, r), 0.0)}'
                     f'<joint name="a{i}" axis="{axis}" {spring}/>')
        lines.append(f'<body name="seg{i}" pos="0 0 {2 * r:.17g}"{gravcomp(seg_mass)}>'
                     f'{inertial((0.0, 0.0, h / 2 - r), seg_mass)}'
                     f'<joint name="b{i}" axis="{axis}" limited="false" {spring}/>'
                     f'<site name="marker{i}" pos="0 0 {-r:.17g}"/>')
        for j, hole in enumerate(holes):
            down = -_hole_height(q, i, hole) + RECESS
            lines.append(f'<site name="c{j}_{i}d" pos="{_vec((*hole, down))}"/>')
            if i < n:
                up = -d + _hole_height(q, i + 1, hole) - RECESS
                lines.append(f'<site name="c{j}_{i}u" pos="{_vec((*hole, up))}"/>')
        close.append("</body></body>")
    tip_z = q.tip_offset - r
    lines.append(f'<site name="tip" pos="0 0 {tip_z:.17g}"/>')
    lines.append(f'<body name="tip" pos="0 0 {tip_z:.17g}"{gravcomp(truth.tip_mass)}>'
                 f'{inertial((0.0, 0.0, 0.0), truth.tip_mass)}</body>')
    lines += close[::-1]
    lines.append("</worldbody><equality>")
    for i in range(1, n + 1):
        lines.append(f'<joint joint1="b{i}" joint2="a{i}" polycoef="0 1 0 0 0" '
                     f'solref="{SOLREF}" solimp="{SOLIMP}"/>')
    lines.append("</equality><tendon>")
    rest = q.pretension / q.k
    for j in range(4):
        sites = [f"c{j}_0u"] + [s for i in range(1, n + 1)
                                for s in ((f"c{j}_{i}d", f"c{j}_{i}u") if i < n else (f"c{j}_{i}d",))]
        lines.append(f'<spatial name="cable{j}" stiffness="{q.k:.17g}" springlength="0 {rest:.17g}" '
                     f'frictionloss="{truth.friction_force:.17g}" '
                     f'solreffriction="{SOLREF}" solimpfriction="{SOLIMP}">'
                     + "".join(f'<site site="{s}"/>' for s in sites) + "</spatial>")
    lines.append("</tendon></mujoco>")
    return "\n".join(lines)


@dataclass
class Settled:
    """Counters of the settling: samples, steps taken, samples that did not come to rest and
    the largest joint-angle change per step (rad) such a sample was left with."""

    samples: int = 0
    steps: int = 0
    unsettled: int = 0
    creep: float = 0.0


class MujocoRobot:
    """The MuJoCo model of a true robot and its state, settled sample by sample.

    `rest(L, F)` moves the cable commands L (path lengths, m) and the tip force F (N,
    base frame) to a new sample and returns the joint angles θ_i (sum of each hinge
    pair), the cable tensions (N, the springs'), the tip and the markers (m) at rest.
    """

    def __init__(self, p: RobotParams, truth: Truth = NOMINAL, allow_unsettled: bool | None = None) -> None:
        mj = self.mj = import_mujoco()
        self.truth = truth
        self.p = truth.robot(p)
        self.model = mj.MjModel.from_xml_string(robot_mjcf(p, truth))
        self.data = mj.MjData(self.model)
        friction = truth.friction_force > 0
        self.allow_unsettled = friction if allow_unsettled is None else allow_unsettled
        self.max_steps = FRICTION_SETTLE_STEPS if friction else MAX_SETTLE_STEPS
        n = self.p.n_joints
        self.hinge_a = np.array([self.model.joint(f"a{i}").qposadr[0] for i in range(1, n + 1)])
        self.hinge_b = np.array([self.model.joint(f"b{i}").qposadr[0] for i in range(1, n + 1)])
        self.tip_body = self.model.body("tip").id
        self.tip_site = self.model.site("tip").id
        self.marker_sites = np.array([self.model.site(f"marker{i}").id for i in range(1, n + 1)])
        mj.mj_forward(self.model, self.data)
        self.in_segment = self.in_segment_lengths()
        self.counters = Settled()
        self._L: np.ndarray | None = None
        self._F = np.zeros(3)

    def in_segment_lengths(self) -> np.ndarray:
        """Per cable the constant part of MuJoCo's tendon length (4,), m: the pieces inside
        segments 1..n-1 (between a segment's lower and upper hole) and the recesses."""
        n = self.p.n_joints
        out = np.zeros(4)
        for j in range(4):
            for i in range(1, n):
                a = self.data.site(f"c{j}_{i}d").xpos
                b = self.data.site(f"c{j}_{i}u").xpos
                out[j] += np.linalg.norm(b - a)
        return out + 2 * RECESS * n

    def path_lengths(self) -> np.ndarray:
        """SPEC §3 path lengths l_j (4,) m as MuJoCo measures them (its tendon lengths
        less their in-segment pieces)."""
        return self.data.ten_length[:4] - self.in_segment

    def set_inputs(self, L: np.ndarray, F: np.ndarray) -> None:
        """Rest lengths for commands L (path lengths, m) and the tip force F (N)."""
        rest = np.asarray(L, dtype=float) - self.p.pretension / self.p.k + self.in_segment
        self.model.tendon_lengthspring[:4, 1] = rest
        self.data.xfrc_applied[self.tip_body, :3] = F

    def angles(self) -> np.ndarray:
        """θ_i (n,) rad: each joint's two half angles summed."""
        q = self.data.qpos
        return q[self.hinge_a] + q[self.hinge_b]

    def tensions(self) -> np.ndarray:
        """Tension of every cable's spring (4,) N: k·max(0, stretch beyond rest)."""
        stretch = self.data.ten_length[:4] - self.model.tendon_lengthspring[:4, 1]
        return self.p.k * np.maximum(stretch, 0.0)

    def _settle(self) -> bool:
        """Step until at rest (see the module docstring); True when it came to rest.  Steps
        run in chunks of `CHECK_EVERY` in MuJoCo; the last two of each chunk are checked."""
        mj, m, dat = self.mj, self.model, self.data
        for chunk in range(self.max_steps // CHECK_EVERY):
            mj.mj_step(m, dat, nstep=CHECK_EVERY - 2)
            q2 = dat.qpos.copy()
            mj.mj_step(m, dat)
            q1 = dat.qpos.copy()
            mj.mj_step(m, dat)
            q = dat.qpos
            if (np.max(np.abs(dat.qvel)) * TIMESTEP < REST_TOLERANCE
                    and np.max(np.abs(q - q1)) < REST_TOLERANCE and np.max(np.abs(q - q2)) < REST_TOLERANCE):
                self.counters.steps += (chunk + 1) * CHECK_EVERY
                return True
        self.counters.steps += self.max_steps
        rate = np.max(np.abs((q - q1)[self.hinge_a] + (q - q1)[self.hinge_b]))
        self.counters.creep = max(self.counters.creep, float(rate))
        return False

    def rest(self, L: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Move to inputs (L, F) and settle; (θ (n,), T (4,), tip (3,), markers (n,3))."""
        L, F = np.asarray(L, dtype=float), np.asarray(F, dtype=float)
        L0 = L if self._L is None else self._L
        F0 = self._F
        for s in range(1, RAMP_STEPS + 1):
            w = s / RAMP_STEPS
            self.set_inputs(L0 + w * (L - L0), F0 + w * (F - F0))
            self.mj.mj_step(self.model, self.data)
        self._L, self._F = L.copy(), F.copy()
        ok = self._settle()
        self.counters.samples += 1
        if not ok:
            self.counters.unsettled += 1
            if not self.allow_unsettled:
                raise RuntimeError(f"MuJoCo sample {self.counters.samples} did not come to rest in "
                                   f"{self.max_steps} steps (max |q̇| {np.max(np.abs(self.data.qvel)):.3g})")
        self.mj.mj_forward(self.model, self.data)
        return (self.angles(), self.tensions(), self.data.site_xpos[self.tip_site].copy(),
                self.data.site_xpos[self.marker_sites].copy())


@contextmanager
def mujoco_rest(p_nominal: RobotParams, truth: Truth) -> Iterator[Rest]:
    """The MuJoCo robot as a `solver.generate.Rest`, for `solver.generate.simulate` to record
    along a schedule as it records its own (the same commands, delay, offsets, biases and
    noise); on leaving, says on stderr how many samples were still creeping (friction only)."""
    robot = MujocoRobot(p_nominal, truth)
    yield lambda L, F: robot.rest(L, F)[1:]
    c = robot.counters
    if c.unsettled:
        print(f"mujoco: {c.unsettled} of {c.samples} samples still creeping after {robot.max_steps} "
              f"steps (at most {c.creep:.2g} rad per step; MuJoCo's soft tendon friction)", file=sys.stderr)
