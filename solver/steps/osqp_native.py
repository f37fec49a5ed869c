"""The OSQP 1.x calls the OSQP-based steps make on every QP, without the wrapper's overhead."""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp

#: OSQP outcomes whose iterate is a usable step: ADMM stopped at its iteration cap still
#: holds a box-feasible, descent-direction iterate that the SQP's energy test then judges.
USABLE = (
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
)


def native(solver: osqp.OSQP) -> Any:
    """The OSQP 1.x extension object behind `solver` (its private `_solver`): its
    `update_data_mat`, `update_data_vec` and `solve` are what the Python wrapper calls, and
    the wrapper's own `update` and `solve` rebuild dictionaries on every call (3x a small
    step's solve)."""
    return solver._solver


def last_iterate(solver: osqp.OSQP) -> tuple[np.ndarray, np.ndarray]:
    """Copies of the primal and dual iterate (x, y) the next warm-started solve starts from."""
    solution = native(solver).solution
    return solution.x.copy(), solution.y.copy()
