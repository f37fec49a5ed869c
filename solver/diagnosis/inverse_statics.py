"""Beyond the effect library: which extra moments would make the measured shapes
equilibria, read on a dictionary of physically named terms.

At the final model's equilibrium θ* of each sample an extra joint moment m (n,) moves the
shape by dθ = -K⁻¹·m (K = ∂M/∂θ on the free joints), the predicted tip by J_tipᵀ·dθ, the
markers by J_mᵀ·dθ and the tensions by k·∂l/∂θ·dθ (plus any direct tension change).
The residual the final model leaves, r ≈ -C·m, therefore *is* the data about the missing
moments: with markers, m̂ = -(CᵀC)⁻¹Cᵀr is the inverse statics of the measured shape
(the measured markers give the measured joint angles), and regressing m̂ on candidate
moment patterns φ with weight CᵀC is the same as regressing r on -C·φ.  That is done
sparsely: orthogonal matching pursuit over the dictionary, a term added while it lowers
the BIC by more than 10, at most `MAX_TERMS`.

Dictionary (φ per sample; coefficient units in brackets; g_j = ∂l_j/∂θ, s_j the slide,
u_j = max(T_j - T_pre, 0)/k the stretch, t the time since the recording's start):

- look-alikes of library effects: a restoring moment at joint i, -θ_i (N·m/rad); a
  tension offset on cable j, which also changes the measured tension (N); capstan
  friction on cable j, s_j·T_j·β·g_j (-); a constant tip force along x, y, z (N); a weight
  on every marker point along x, y, z (N);
- outside the library, each one a term the `discovered` effect unit runs
  (`effects.discovered`): a constant moment at joint i (N·m); a stiffening cable j,
  -u_j²·g_j and u_j² on its tension (N/m²); a load-cell offset on cable j, its tension
  reading alone (N); a lumped dry friction on cable j alone against its slide, s_j·g_j on
  a taut cable (N: the whole cable's tension shifted by -s_j·f_j, friction at a sheath
  entry or a pulley; the library's lumped law has one f for every cable); a pretension
  drift, -t·Σ_taut g_j and t on every taut tension (N/s); a stiffness drift,
  -t·Σ_taut (T_j - T_pre)·g_j and t·(T_j - T_pre) on the taut tensions (1/s); a tip-load
  scale, J_tip·F (-).

The terms propose; the fitted effects (and the discovered terms fitted through the full
replay, `solver.diagnosis.discover`) decide the verdict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..effects.discovered import terms_of
from ..kinematics import cross
from ..model import State
from ..sqp import joints_on_stops
from ..statics import combine_terms, configuration_terms
from .fit import Fit
from .parameters import build
from .problem import FitProblem
from .registration import map_derivatives
from .replay import inputs_at, slide_directions

MAX_TERMS = 4
BIC_STEP = 10.0
AXES = "xyz"


@dataclass(frozen=True)
class Term:
    """A dictionary term: its name, what it means, the unit of its coefficient, the cable
    (0-3) or joint (1-n) it belongs to, and whether the `discovered` unit can run it."""

    name: str
    meaning: str
    unit: str
    cable: int | None = None
    joint: int | None = None
    modelable: bool = False


def dictionary(n: int) -> list[Term]:
    """The candidate terms for a robot of n joints (in the column order of `_patterns`)."""
    terms = [Term(f"joint_{i}_stiffness", f"a restoring moment at joint {i} (joint {i} stiffer "
                  "than the rest)", "N·m/rad", joint=i) for i in range(1, n + 1)]
    terms += [Term(f"cable_{j}_tension", f"cable {j}'s tension off by a constant (a zeroing or "
                   "length offset)", "N", cable=j) for j in range(4)]
    terms += [Term(f"cable_{j}_capstan", f"friction proportional to cable {j}'s tension and wrap "
                   "(capstan)", "-", cable=j) for j in range(4)]
    terms += [Term(f"tip_force_{a}", f"a constant tip force along {a} (a force-sensor bias or a "
                   "tip mass)", "N") for a in AXES]
    terms += [Term(f"weight_{a}", f"a weight along {a} on every segment (gravity-like)", "N")
              for a in AXES]
    return terms + [Term(t.name, t.meaning, t.unit, t.cable, t.joint, True) for t in terms_of(n)]


def _patterns(
    theta: np.ndarray, T: np.ndarray, G: np.ndarray, J_tip: np.ndarray, F: np.ndarray,
    s: np.ndarray, Jm: np.ndarray, stretch: np.ndarray, spring: np.ndarray, t: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Moment patterns Φ (n, m) and direct tension changes (4, m) of every term at one sample:
    θ (n,), tensions (4,), ∂l/∂θ (n,4), J_tip (n,3), F (3,), slides s (4,), marker point
    Jacobians Jm[s, b] = ω_b × (m_s - c_b) (n,n,3), stretches u (4,) m beyond the
    pretension state, spring tensions T - T_pre (4,) N, time t (s) since the recording's
    start."""
    n = theta.shape[0]
    taut = (T > 0).astype(float)
    wrap = np.cumsum(np.abs(theta)) - np.abs(theta) / 2
    drifts = np.column_stack([taut * t, taut * spring * t])  # (4, 2): ΔT per unit coefficient
    phi = [np.diag(-theta), -G, (s * T)[None, :] * wrap[:, None] * G, J_tip, Jm.sum(axis=0),
           np.eye(n), -G * stretch**2, np.zeros((n, 4)), (s * taut)[None, :] * G, -G @ drifts,
           (J_tip @ F)[:, None]]
    direct = [np.zeros((4, n)), np.eye(4), np.zeros((4, 10 + n)), np.diag(stretch**2), np.eye(4),
              np.zeros((4, 4)), drifts, np.zeros((4, 1))]
    return np.concatenate(phi, axis=1), np.concatenate(direct, axis=1)


def explain_residual(problem: FitProblem, final: Fit) -> list[dict[str, object]]:
    """The few dictionary terms that explain the residual the final fit leaves on the
    problem's samples (its fitting subsample), with their coefficients and the fraction of
    the residual (normalised SSE) each removes."""
    p, data, idx, slide, noise = (problem.robot, problem.recording, problem.samples, problem.slide,
                                  problem.noise)
    var = build(p, final.names, final.values)
    q = var.params
    n = q.n_joints
    L_all, F_all = inputs_at(data, idx, var.effects.time_delay)
    state = State(var)
    s_cmd = slide_directions(data.L)[idx]
    lower_tri = np.tril(np.ones((n, n), dtype=bool))
    nu = final.registration
    rows = []
    for k in range(idx.size):
        geo = configuration_terms(q, final.channels.theta[k])
        state.set(slide=slide[idx[k]], elapsed=data.t[idx[k]] - data.t[0])
        L, F = var.inputs(L_all[k], F_all[k])
        terms = combine_terms(var, geo, L, F, "base", state)
        fk = geo.frames
        Jm = cross(fk.axes[None, :, :], fk.markers[:, None, :] - fk.contacts[None, :, :])
        Jm = np.where(lower_tri[:, :, None], Jm, 0.0)  # (s, b, 3)
        stretch = np.maximum(terms.tensions - q.pretension, 0.0) / q.k
        Phi, direct = _patterns(geo.theta, terms.tensions, geo.dg, geo.tip_jacobian, F,
                                s_cmd[k], Jm, stretch, terms.tensions - q.pretension,
                                data.t[idx[k]] - data.t[0])
        free = ~joints_on_stops(terms.moments, geo.theta, q.joint_limit)
        dth = np.zeros_like(Phi)
        Kf = terms.stiffness.dense()[np.ix_(free, free)]
        try:
            dth[free] = -np.linalg.solve(Kf, Phi[free])
        except np.linalg.LinAlgError:
            dth[free] = -np.linalg.lstsq(Kf, Phi[free], rcond=None)[0]
        parts = [map_derivatives((geo.tip_jacobian.T @ dth)[None], nu)[0] / noise.tip]
        if noise.markers is not None:
            dm = np.einsum("sbx,bp->sxp", Jm, dth)
            parts.append(map_derivatives(dm, nu).reshape(-1, Phi.shape[1]) / noise.markers)
        if noise.tensions is not None:
            taut = terms.tensions > 0
            parts.append((direct + (q.k * taut)[:, None] * (geo.dg.T @ dth)) / noise.tensions)
        rows.append(np.concatenate(parts, axis=0))
    X = np.concatenate(rows, axis=0)  # (samples·m, terms): predicted residual change per unit
    r = final.residual.reshape(-1)
    X = X * (r != 0)[:, None]  # missing measurements carry no information
    return _pursuit(X, r, dictionary(n))


def _pursuit(X: np.ndarray, r: np.ndarray, terms: list[Term]) -> list[dict[str, object]]:
    """Orthogonal matching pursuit of r on the columns of X with a BIC stop."""
    m = int(np.count_nonzero(r)) or 1
    norms = np.linalg.norm(X, axis=0)
    usable = norms > 1e-12 * max(norms.max(), 1e-300)
    chosen: list[int] = []
    sse = float(r @ r)
    total = sse
    out = []
    coef = np.zeros(0)
    while len(chosen) < MAX_TERMS:
        res = r - (X[:, chosen] @ coef if chosen else 0.0)
        score = np.where(usable, np.abs(X.T @ res) / np.maximum(norms, 1e-300), -1.0)
        score[chosen] = -1.0
        j = int(np.argmax(score))
        if score[j] <= 0:
            break
        trial = [*chosen, j]
        c = np.linalg.lstsq(X[:, trial] / norms[trial], r, rcond=None)[0] / norms[trial]
        sse_new = float(np.sum((r - X[:, trial] @ c) ** 2))
        bic_gain = m * np.log(max(sse_new, 1e-300) / max(sse, 1e-300)) + np.log(m)
        if bic_gain > -BIC_STEP:
            break
        out.append((j, (sse - sse_new) / max(total, 1e-300)))
        chosen, coef, sse = trial, c, sse_new
    return [{"term": terms[j].name, "meaning": terms[j].meaning, "value": float(coef[i]),
             "unit": terms[j].unit, "cable": terms[j].cable, "joint": terms[j].joint,
             "modelable": terms[j].modelable, "explained": float(frac)}
            for i, (j, frac) in enumerate(out)]
