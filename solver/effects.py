"""Physics beyond the seed paper's model, as named terms of the statics (SPEC §7 names).

Effects that are only other values of SPEC §1 parameters (`gravity`,
`cable_stiffness`, `pretension`, `hole_radius`) live in `RobotParams`; the rest
are held here:

- `joint_stiffness` κ (N·m/rad): a restoring moment -κ·θ_i on every joint.
- `cable_friction` μ: capstan friction at the holes.  Span i of cable j carries
  T_ij = T_j · exp(-μ·s_j·β_i), with T_j the actuator-side tension of the spring law,
  β_i = Σ_{m<i}|θ_m| + |θ_i|/2 the wrap angle from the base to span i, and
  s_j = +1 while cable j is hauled in, -1 while paid out, 0 while it sticks.
  `cable_friction_slide` says how the slide is known: "stretch" (the command change and
  the cable's change of stretch, `base_hole_slide`) or "command" (the command alone).
- `force_bias` b (N): the force sensor reads F + b, so the model uses F_read - b.
- `time_delay` τ (s): measurements lag the commands by τ.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

#: how a cable's sliding direction is inferred: from the command and the stretch, or the command
SLIDE_RULES = ("stretch", "command")
#: |θ| is smoothed as √(θ² + ε²) so the friction term has a continuous Jacobian (rad).
WRAP_SMOOTHING = 1e-4


@dataclass(frozen=True)
class Effects:
    """Parameters of the effects that are not SPEC §1 keys; zeros are the nominal model."""

    joint_stiffness: float = 0.0
    cable_friction: float = 0.0
    force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_delay: float = 0.0
    cable_friction_slide: str = "stretch"

    def __post_init__(self) -> None:
        if self.cable_friction_slide not in SLIDE_RULES:
            raise ValueError(f"cable_friction_slide must be one of {SLIDE_RULES}, "
                             f"got {self.cable_friction_slide!r}")
        for name in ("joint_stiffness", "cable_friction", "time_delay"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and non-negative, got {v}")
            object.__setattr__(self, name, v)
        bias = tuple(float(b) for b in self.force_bias)
        if len(bias) != 3 or not all(np.isfinite(bias)):
            raise ValueError(f"force_bias must be 3 finite numbers, got {self.force_bias!r}")
        object.__setattr__(self, "force_bias", bias)

    @property
    def is_nominal(self) -> bool:
        """True when no effect is switched on."""
        return self == Effects()

    def to_dict(self) -> dict[str, Any]:
        """The effects switched on (and friction's slide rule when not the default), for
        TOML and status."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "cable_friction_slide":
                if self.cable_friction and v != SLIDE_RULES[0]:
                    out[f.name] = v
            elif any(v) if isinstance(v, tuple) else v:
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @property
    def stretch_weight(self) -> float:
        """1 when a friction slide counts the cable's change of stretch, 0 when not."""
        return 1.0 if self.cable_friction_slide == "stretch" else 0.0

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Effects:
        """Effects from a mapping of the names above; unknown names are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown effect(s): {', '.join(unknown)}")
        return cls(**data)


NOMINAL = Effects()


def base_hole_slide(
    cable_length: float, robot_length: float, dL: np.ndarray, dl: np.ndarray,
    stretch_weight: float = 1.0,
) -> np.ndarray:
    """How far each cable's material moves towards the actuator at the base hole (m).

    -ΔL (the command hauls in) less the change of stretch of the cable outside the
    robot: with strain change Δε = (Δl - ΔL)/l_ini over the free length
    l_free = l_ini - robot length, the base hole sees -ΔL - l_free·Δε.  So a tip load that
    stretches a cable whose command stands still still makes it slide.  `stretch_weight`
    0 leaves the stretch out (the slide is the command change alone).
    """
    return -dL - stretch_weight * (cable_length - robot_length) * (dl - dL) / cable_length


def slide_after(last: np.ndarray, haul: np.ndarray, threshold: float = 1e-9) -> np.ndarray:
    """Sliding direction per cable (+1 hauled in, -1 paid out) after a move of `haul` (m):
    its sign where the cable moved by more than `threshold`, else the last direction."""
    return np.where(np.abs(haul) > threshold, np.sign(haul), last)


def smooth_abs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """√(θ² + ε²) - ε and its derivative: |θ| with a continuous slope (rad, -)."""
    root = np.sqrt(theta * theta + WRAP_SMOOTHING**2)
    return root - WRAP_SMOOTHING, theta / root


def friction_factors(
    theta: np.ndarray, mu: float, slide: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capstan factors exp(-μ s_j β_i) (n,4), the wrap angles β (n,) and ∂β_i/∂θ_m (n,n)."""
    a, da = smooth_abs(theta)
    beta = np.cumsum(a) - a / 2
    n = theta.shape[0]
    dbeta = np.tril(np.broadcast_to(da, (n, n)), -1) + np.diag(da / 2)
    factors = np.exp(-mu * np.outer(beta, slide))
    return factors, beta, dbeta
