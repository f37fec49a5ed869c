"""Whether the compiled kernels run: numba importable and HRM_NO_JIT not set.

`solver.kernels` (the tick's frames and statics) and `solver.structured` (the O(n) step's
factorisations) compile with numba when `NUMBA` is not None; without it their functions run
as plain Python (kernels) or the estimator takes the dense reference step (structured).
"""

from __future__ import annotations

import os
from types import ModuleType

#: environment variable that switches the compiled kernels off ("1"): the numpy path runs
NO_JIT_VARIABLE = "HRM_NO_JIT"


def _numba() -> ModuleType | None:  # the numba module, or None when it is missing or switched off
    if os.environ.get(NO_JIT_VARIABLE, "").strip() not in ("", "0"):
        return None
    try:
        import numba
    except ImportError:
        return None
    return numba


NUMBA = _numba()


def available() -> bool:
    """True when the compiled kernels run (numba importable and HRM_NO_JIT not set)."""
    return NUMBA is not None
