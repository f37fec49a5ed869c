"""Physics beyond the seed paper's model, as named terms of the statics (SPEC §7 names).

Effects that are only other values of SPEC §1 parameters (`gravity`,
`cable_stiffness`, `pretension`, `hole_radius`) live in `RobotParams`; the rest
are held here:

- `joint_stiffness` κ (N·m/rad): a restoring moment -κ·θ_i on every joint.
- `cable_friction` μ: capstan friction at the holes.  Span i of cable j carries
  T_ij = T_j · exp(-μ·s_j·β_i), with T_j the actuator-side tension of the spring law,
  β_i = Σ_{m<i}|θ_m| + |θ_i|/2 the wrap angle from the base to span i, and
  s_j = +1 while cable j is hauled in, -1 while paid out, 0 while it sticks.
  `cable_friction_slide` says how the slide is known: "holes" (at every hole, from the
  command change, the change of the path to that hole and of the cable's stretch,
  `hole_slides`) or "command" (one direction per cable, the command change's).
- `force_bias` b (N): the force sensor reads F + b, so the model uses F_read - b.
- `time_delay` τ (s): measurements lag the commands by τ.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .params import RobotParams

#: how a cable's sliding direction is inferred: from the command and the stretch, or the command
SLIDE_RULES = ("holes", "command")
#: |θ| is smoothed as √(θ² + ε²) so the friction term has a continuous Jacobian (rad).
WRAP_SMOOTHING = 1e-4


@dataclass(frozen=True)
class Effects:
    """Parameters of the effects that are not SPEC §1 keys; zeros are the nominal model."""

    joint_stiffness: float = 0.0
    cable_friction: float = 0.0
    force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_delay: float = 0.0
    cable_friction_slide: str = "holes"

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


    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Effects:
        """Effects from a mapping of the names above; unknown names are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown effect(s): {', '.join(unknown)}")
        return cls(**data)


NOMINAL = Effects()


def hole_paths(span_lengths: np.ndarray) -> np.ndarray:
    """x_q: cable path from the base to each hole q (2n-1, 4), m, from the spans g (n, 4).

    Hole q = 2i is the exit from segment i into span i, q = 2i+1 the entry into segment
    i+1 from span i, so x_q is the sum of the spans before index (q+1)//2.
    """
    before = np.vstack([np.zeros((1, 4)), np.cumsum(span_lengths, axis=0)])
    return before[(np.arange(hole_count(span_lengths.shape[0])) + 1) // 2]


def hole_slides(
    p: RobotParams, dL: np.ndarray, x: np.ndarray, dx: np.ndarray, dT: np.ndarray
) -> np.ndarray:
    """How far the cable material moves towards the actuator at every hole (2n-1, 4), m.

    The material at hole q sits at ρ_q = C - L + (l_free + x_q)/(1 + ε) along the cable
    (l_free = l_ini - robot length outside the robot, ε = T/(k·l_ini) its strain), so a
    step moves it by Δρ_q ≈ -ΔL + Δx_q - (l_free + x_q)·ΔT/(k·l_ini): the command hauls
    the cable in, a longer path to the hole pulls material through it, stretch lets less
    through.  Near the anchor at the tip the first two cancel and the cable hardly slides.
    Leading sample axes broadcast: dL, dT (..., 4), x, dx (..., 2n-1, 4).
    """
    free = p.cable_length - p.straight_tip_z
    return -dL[..., None, :] + dx - (free + x) * (dT / (p.k * p.cable_length))[..., None, :]


def slide_after(last: np.ndarray, haul: np.ndarray, threshold: float = 1e-9) -> np.ndarray:
    """Sliding direction per cable (+1 hauled in, -1 paid out) after a move of `haul` (m):
    its sign where the cable moved by more than `threshold`, else the last direction."""
    return np.where(np.abs(haul) > threshold, np.sign(haul), last)


def smooth_abs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """√(θ² + ε²) - ε and its derivative: |θ| with a continuous slope (rad, -)."""
    root = np.sqrt(theta * theta + WRAP_SMOOTHING**2)
    return root - WRAP_SMOOTHING, theta / root


def hole_count(n_joints: int) -> int:
    """Holes a cable passes before its last span: per joint the exit from segment i-1 and
    the entry into segment i, 2n - 1 in all (the entry into the last segment carries no span)."""
    return 2 * n_joints - 1


def friction_factors(
    theta: np.ndarray, mu: float, slide: np.ndarray, with_derivative: bool = True
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Capstan factors exp(-μ E_ij) (n,4) of every span and cable and the generators
    (both, first) (n,4 each) of ∂E_ij/∂θ_m (None unless `with_derivative`):
    ∂E_ij/∂θ_m = both_mj for m < i, first_ij for m = i, 0 for m > i.

    Hole q (0..2n-2) wraps w_q = |θ_{q//2}|/2; span i lies beyond holes q <= 2i, so its
    exposure is E_ij = Σ_{q<=2i} s_qj·w_q with s_qj the cable's sliding direction at the
    hole: `slide` (4,) is one direction per cable, the same at every hole (then
    E_ij = s_j·(Σ_{m<i}|θ_m| + |θ_i|/2)), or (2n-1, 4) one per hole.
    """
    n = theta.shape[0]
    a, da = smooth_abs(theta)
    s = np.broadcast_to(np.asarray(slide, dtype=float), (hole_count(n), 4))
    w = np.repeat(a / 2, 2)[: hole_count(n)]
    E = np.cumsum(s * w[:, None], axis=0)[0::2]
    if not with_derivative:
        return np.exp(-mu * E), None
    # hole q = 2m and 2m+1 wrap joint m: both lie before span i > m, only q = 2m before span m
    s_pad = np.vstack([s, np.zeros((1, 4))])
    both = (s_pad[0::2] + s_pad[1::2]) * (da / 2)[:, None]  # (n,4): joint m's two holes
    first = s_pad[0::2] * (da / 2)[:, None]  # (n,4): joint m's exit hole only
    return np.exp(-mu * E), (both, first)
