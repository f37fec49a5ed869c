"""Joint stiffness (SPEC §7 `joint_stiffness`): a restoring moment -κ_i·θ_i at every joint.

κ is one value for every joint (key `joint_stiffness` = κ, N·m/rad) or a list of n values,
one per joint (`joint_stiffness` = [κ_1, ..., κ_n]), when the joints differ (a fouled or
damaged joint).  Energy Σ κ_i/2·θ_i²; the stiffness is diagonal, -κ_i; ∂M_i/∂κ_i = -θ_i.

Two fit candidates: `joint_stiffness` (uniform, one parameter) and
`joint_stiffness_per_joint` (n parameters, reported as `joint_stiffness` with a list);
the diagnosis chooses between them by the same BIC and held-out rule as between effects.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..params import RobotParams
from .base import CompiledForm, Effect, Effects, _non_negative

if TYPE_CHECKING:
    from ..geometry import Geometry


def stiffness_of(values: Effects) -> np.ndarray | float:
    """κ (N·m/rad): a float, or (n,) per joint."""
    kappa = values.joint_stiffness
    return np.asarray(kappa) if isinstance(kappa, tuple) else kappa


class JointStiffness(Effect):
    """A linear spring at every joint, one value or one per joint."""

    name = "joint_stiffness"
    keys: ClassVar[dict[str, Any]] = {"joint_stiffness": 0.0}
    has_joint_terms = True

    def check(self, key: str, value: Any) -> Any:
        if isinstance(value, list | tuple | np.ndarray):
            vals = tuple(_non_negative(key, v) for v in value)
            if not vals:
                raise ValueError(f"{key} must be a number or a list of n numbers")
            return vals if any(vals) else 0.0
        return _non_negative(key, value)

    def validate(self, p: RobotParams, values: Effects) -> None:
        kappa = values.joint_stiffness
        if isinstance(kappa, tuple) and len(kappa) != p.n_joints:
            raise ValueError(f"joint_stiffness has {len(kappa)} values for {p.n_joints} joints")

    def joint_terms(
        self, p: RobotParams, values: Effects, geo: Geometry, state: Any, with_stiffness: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        kappa = stiffness_of(values)
        diag = -np.broadcast_to(kappa, geo.theta.shape) if with_stiffness else None
        return -kappa * geo.theta, diag

    def energy(self, p: RobotParams, values: Effects, geo: Geometry) -> float:
        return 0.5 * float(np.sum(stiffness_of(values) * geo.theta * geo.theta))

    def compiled_form(self, p: RobotParams, values: Effects) -> CompiledForm | None:
        """One κ for every joint is the kernels' joint spring; one per joint is not compiled."""
        kappa = values.joint_stiffness
        return None if isinstance(kappa, tuple) else CompiledForm(joint_spring=float(kappa))


JOINT_STIFFNESS = JointStiffness()
