"""Levenberg-Marquardt on the physics parameters π and the tracker registration ν together.

One replay of the model (`replay.replay`) gives the base-frame predictions and
dp/dπ from the implicit-function sensitivities; the registration maps them into the
tracker frame, y = R·p + t, with its analytic Jacobian (`registration`).  Residuals are
(measured - y)/σ per channel; a missing measurement (gap or outlier, `nan`) contributes
nothing, and the counts used by the BIC are of the residuals that exist.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..recording import Recording
from .candidates import CANDIDATES
from .noise import Noise
from .parameters import lower_bounds, nominal_values, sizes_of
from .problem import FitProblem
from .registration import kabsch, map_derivatives, map_points, registration_jacobian
from .replay import Channels, Replay, replay
from .workers import run_all

#: registration parameters
N_REG = 6
#: a physics parameter whose std grows by more than this factor when the registration is
#: fitted with it cannot be told apart from the registration
CONFOUNDED = 3.0


def mapped(ch: Channels, nu: np.ndarray) -> Channels:
    """The predicted channels with tip and markers in the tracker frame of ν."""
    marks = map_points(ch.markers, nu) if ch.markers.size else ch.markers
    return Channels(map_points(ch.tip, nu), marks, ch.tensions, ch.theta)


def residual_vector(
    data: Recording, idx: np.ndarray, rep: Replay, noise: Noise, nu: np.ndarray,
    jacobian: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Normalised residuals (measured - mapped prediction)/σ (N, m), 0 where missing;
    ∂r/∂(π, ν) (N, m, P+6); the mask of residuals that exist (N, m)."""
    ch = rep.channels
    N = len(idx)
    parts, jac = [], []

    def points(measured: np.ndarray, pred: np.ndarray, d_pred: np.ndarray | None, sigma: float) -> None:
        parts.append(((measured - map_points(pred, nu)) / sigma).reshape(N, -1))
        if jacobian:
            dreg = registration_jacobian(pred, nu)
            dphys = (map_derivatives(d_pred, nu) if d_pred is not None
                     else np.zeros((*pred.shape, 0)))
            jac.append(-np.concatenate([dphys, dreg], axis=-1).reshape(N, -1, dphys.shape[-1] + N_REG)
                       / sigma)

    points(data.tip[idx], ch.tip, rep.d_tip, noise.tip)
    if noise.markers is not None:
        points(data.markers[idx], ch.markers, rep.d_markers, noise.markers)
    if noise.tensions is not None:
        parts.append((data.T[idx] - ch.tensions) / noise.tensions)
        if jacobian:
            P = rep.d_tensions.shape[-1] if rep.d_tensions is not None else 0
            dT = rep.d_tensions if rep.d_tensions is not None else np.zeros((N, 4, 0))
            jac.append(-np.concatenate([dT, np.zeros((N, 4, N_REG))], axis=-1)[:, :, :P + N_REG]
                       / noise.tensions)
    r = np.concatenate(parts, axis=1)
    valid = np.isfinite(r)
    r = np.where(valid, r, 0.0)
    J = None
    if jacobian:
        J = np.concatenate(jac, axis=1) * valid[:, :, None]
    return r, J, valid


def initial_registration(
    data: Recording, idx: np.ndarray, sel: np.ndarray, ch: Channels, noise: Noise
) -> np.ndarray:
    """ν of the weighted Kabsch fit of the predicted tip and markers of samples idx[sel]
    to the measured ones (weights 1/σ²; gaps left out)."""
    model = [ch.tip[sel]]
    meas = [data.tip[idx][sel]]
    w = [np.full(int(sel.sum()), noise.tip ** -2)]
    if noise.markers is not None:
        model.append(ch.markers[sel].reshape(-1, 3))
        meas.append(data.markers[idx][sel].reshape(-1, 3))
        w.append(np.full(model[-1].shape[0], noise.markers ** -2))
    P, Q, W = np.vstack(model), np.vstack(meas), np.concatenate(w)
    ok = np.isfinite(Q).all(axis=1)
    if ok.sum() < 3:
        return np.zeros(N_REG)
    return kabsch(P[ok], Q[ok], W[ok])


@dataclass
class Fit:
    """A fitted model: effects, parameters π and registration ν with their std (and π's
    covariance), scores on the training and held-out residuals (counts of existing
    residuals)."""

    names: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    registration: np.ndarray
    registration_std: np.ndarray
    sse_train: float
    n_train: int
    sse_held: float
    n_held: int
    heldout_tip_error: float
    iterations: int
    channels: Channels | None = field(default=None, repr=False)
    residual: np.ndarray | None = field(default=None, repr=False)
    confounded: tuple[str, ...] = ()
    #: covariance (P, P) of π, the registration marginalised (std = √diag)
    covariance: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_params(self) -> int:
        """Number of physical degrees of freedom (gravity: direction and two masses); the
        registration is in every model and not counted."""
        sizes = sizes_of(self.names, self.values.size)
        return sum(CANDIDATES[n].degrees_of_freedom(size) for n, size in zip(self.names, sizes, strict=True))

    @property
    def bic(self) -> float:
        """n·ln(SSE/n) + P·ln(n) on the training residuals."""
        n = max(self.n_train, 1)
        return n * np.log(max(self.sse_train, 1e-300) / n) + self.n_params * np.log(n)

    @property
    def held_rms(self) -> float:
        """RMS of the normalised held-out residuals (1 = noise)."""
        return float(np.sqrt(self.sse_held / max(self.n_held, 1)))


def _confounded(names: Sequence[str], A: np.ndarray) -> tuple[str, ...]:
    """Effects whose parameters' std grows by more than `CONFOUNDED` when ν is fitted too."""
    P = A.shape[0] - N_REG
    if P == 0:
        return ()
    full = np.diag(np.linalg.pinv(A))[:P]
    alone = np.diag(np.linalg.pinv(A[:P, :P]))
    ratio = np.sqrt(np.maximum(full, 0) / np.maximum(alone, 1e-300))
    out, i = [], 0
    for n, size in zip(names, sizes_of(names, P), strict=True):
        if np.any(ratio[i:i + size] > CONFOUNDED):
            out.append(n)
        i += size
    return tuple(out)


def fit(
    problem: FitProblem,
    names: Sequence[str],
    start: np.ndarray | None = None,
    registration: np.ndarray | None = None,
    max_iter: int = 8,
    progress: Callable[[int], None] | None = None,
    theta_start: np.ndarray | None = None,
) -> Fit:
    """Levenberg-Marquardt on (π, ν) of effects `names`, residuals of the problem's training
    samples.

    Every iteration is one replay (residual and IFT Jacobian); without effects the replay
    is done once and ν is its weighted Kabsch fit refined by Gauss-Newton.  The std of
    (π, ν) is √diag((JᵀJ)⁻¹·SSE/(n-P)) at the optimum.
    """
    names = tuple(names)
    p, data, idx, train, slide, noise = (problem.robot, problem.recording, problem.samples,
                                         problem.train, problem.slide, problem.noise)
    want_m = noise.markers is not None
    P = sum(CANDIDATES[n].size_for(p.n_joints) for n in names)
    pi = nominal_values(p, names) if start is None else np.asarray(start, dtype=float).copy()
    rep = replay(p, names, pi, data, idx, slide, bool(names), want_m, progress, theta_start)
    nu = (initial_registration(data, idx, train, rep.channels, noise) if registration is None
          else np.asarray(registration, dtype=float).copy())
    x = np.concatenate([pi, nu])
    lower = np.concatenate([lower_bounds(p, names), np.full(N_REG, -np.inf)])
    r, J, valid = residual_vector(data, idx, rep, noise, nu)
    cost = float(np.sum(r[train] ** 2))
    lam, iterations = 1e-3, 0
    for it in range(1, max_iter + 1):
        iterations = it
        Jt = J[train].reshape(-1, x.size)
        A, g = Jt.T @ Jt, Jt.T @ r[train].ravel()
        D = np.diag(np.diag(A)) + 1e-12 * np.eye(x.size)
        improved, rel = False, 0.0
        for _ in range(6):
            dx = np.linalg.solve(A + lam * D, -g)
            xn = np.maximum(x + dx, lower)
            # a step that moves only the registration (the physics at a bound) keeps the replay
            same = not P or np.array_equal(xn[:P], x[:P])
            rep_n = rep if same else replay(p, names, xn[:P], data, idx, slide, True, want_m,
                                            progress, rep.channels.theta)
            rn, Jn, vn = residual_vector(data, idx, rep_n, noise, xn[P:])
            cn = float(np.sum(rn[train] ** 2))
            if cn < cost:
                rel = (cost - cn) / cost
                x, rep, r, J, valid, cost = xn, rep_n, rn, Jn, vn, cn
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-4:
            break
    held = ~train
    n_tr = int(valid[train].sum())
    Jt = J[train].reshape(-1, x.size)
    A = Jt.T @ Jt
    # on the parameters scaled to unit curvature, so that a coefficient of a large unit (a
    # cable stiffening in N/m²) is not cut off by pinv's cut-off relative to the largest
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    cov = np.linalg.pinv(A / np.outer(d, d)) / np.outer(d, d) * cost / max(n_tr - x.size, 1)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    tip_err = np.linalg.norm(data.tip[idx] - map_points(rep.channels.tip, x[P:]), axis=1)
    use = held & np.isfinite(tip_err)
    return Fit(
        names, x[:P], std[:P], x[P:], std[P:], cost, n_tr, float(np.sum(r[held] ** 2)),
        int(valid[held].sum()), float(tip_err[use].mean()) if use.any() else float("nan"),
        iterations, rep.channels, r, _confounded(names, A), cov[:P, :P],
    )


@dataclass(frozen=True)
class Job:
    """One `fit` of a batch: the effects, the start of π (None: nominal), of ν (None: the
    weighted Kabsch fit) and of the equilibria (None: continuation), and the slide
    directions when they are not the batch's."""

    names: tuple[str, ...]
    start: np.ndarray | None = None
    registration: np.ndarray | None = None
    theta_start: np.ndarray | None = None
    slide: np.ndarray | None = None


def fit_all(
    problem: FitProblem, jobs: Sequence[Job], progress: Callable[[int], None] | None = None,
) -> list[Fit]:
    """`fit` of every job, in the jobs' order, side by side in `workers.run_all`."""
    return run_all(fit, [((problem.with_slide(j.slide), j.names, j.start, j.registration),
                          {"theta_start": j.theta_start}) for j in jobs], progress)
