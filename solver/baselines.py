"""The two reference models the estimator is compared with.

- The paper's kinematic model: every pan joint bends Θ_x/(n/2), every tilt joint
  Θ_y/(n/2), with (Θ_x, Θ_y) read off the command (`kinematic_shape`).
- The paper's own static method: minimise Σ|M_i(θ)| with a general NLP solver from the
  kinematic guess.  The paper used MATLAB's fmincon; scipy's SLSQP stands in for it
  here (`slsqp_equilibrium`), with the exact gradient sign(M)ᵀ·K.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from .effects import NOMINAL, Effects
from .kinematics import forward_kinematics
from .params import RobotParams
from .sqp import Estimate, kinematic_guess, moment_residual
from .statics import check_vector, moments_and_stiffness


def kinematic_shape(p: RobotParams, L: np.ndarray) -> np.ndarray:
    """Joint angles (rad) of the equal-angle kinematic model for command L (m)."""
    return kinematic_guess(p, check_vector("cable lengths", L, 4))


def slsqp_equilibrium(
    p: RobotParams,
    L: np.ndarray,
    F: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    effects: Effects = NOMINAL,
    tolerance: float = 1e-12,
    max_iterations: int = 200,
) -> Estimate:
    """Equilibrium by the paper's method: SLSQP on Σ|M_i| within the joint limits."""
    t0 = time.perf_counter()
    L = check_vector("cable lengths", L, 4)
    F = np.zeros(3) if F is None else check_vector("tip force", F, 3)
    x0 = kinematic_shape(p, L) if theta0 is None else check_vector("theta0", theta0, p.n_joints)
    lim = p.joint_limit

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        t = moments_and_stiffness(p, theta, L, F, effects=effects)
        return float(np.abs(t.moments).sum()), np.sign(t.moments) @ t.stiffness.dense()

    res = minimize(
        objective, x0, jac=True, method="SLSQP", bounds=[(-lim, lim)] * p.n_joints,
        options={"ftol": tolerance, "maxiter": max_iterations},
    )
    theta = np.clip(res.x, -lim, lim)
    terms = moments_and_stiffness(p, theta, L, F, effects=effects)
    fk = forward_kinematics(p, theta)
    residual = moment_residual(terms.moments, theta, lim)
    return Estimate(
        theta, fk.tip, fk.tip_rotation, fk.markers, terms.tensions, terms.moments, residual,
        int(res.nit), "ok" if res.success else "not_converged", time.perf_counter() - t0,
    )
