"""The step QP solvers of the SQP, behind one protocol (`base.Step`, `base.StepResult`).

- `structured`: O(n), H in generator form and an LDLᵀ active-set solve (the default);
- `lifted`: O(n) on OSQP, a sparse QP lifted on H's LDLᵀ factor (`hrm serve --qp osqp`);
- `dense`: the dense H on OSQP, O(n³): the reference the others are checked against, and
  the default when numba is off.
"""

from __future__ import annotations

from ..jit import available
from .base import Step, StepResult
from .dense import DenseStep
from .lifted import LiftedStep
from .structured import StructuredStep

#: the step QP solvers by name
STEPS: dict[str, type[Step]] = {"structured": StructuredStep, "dense": DenseStep, "lifted": LiftedStep}


def new_step(name: str | None, n: int) -> Step:
    """The step QP solver `name` (`STEPS`; None: "structured", or "dense" without numba)
    for n joints, or a ValueError naming the choices."""
    if name is None:
        name = "structured" if available() else "dense"
    if name not in STEPS:
        raise ValueError(f"step must be one of {sorted(STEPS)}, got {name!r}")
    return STEPS[name](n)


__all__ = ["STEPS", "DenseStep", "LiftedStep", "Step", "StepResult", "StructuredStep", "new_step"]
