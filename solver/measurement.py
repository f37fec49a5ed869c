"""The measuring system, apart from the physics (SPEC §7 `measurement`).

A tracker reports positions in its own frame.  Its registration to the robot's base
frame {s} is a rigid motion,

    p_tracker = R · p_base + t,        R = exp([ρ]×)  (ρ the rotation vector, rad; t in m),

and its noise is a standard deviation per coordinate of each measured channel.  The
estimator always works in the base frame: measured data is mapped in with `to_base`,
never the estimate out.  A model file keeps both in a `[measurement]` table:

    [measurement.registration]
    translation = [0.001, 0.0, -0.0005]   # m
    rotation = [0.0, 0.02, 0.0]           # rad, rotation vector (axis × angle)
    [measurement.noise]
    tip = 5e-5                            # m, per coordinate
    markers = 5e-5                        # m, per coordinate
    tensions = 0.05                       # N
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[v]×, the matrix of the cross product v × · (3,3)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_matrix(rotation: np.ndarray) -> np.ndarray:
    """R = exp([ρ]×) of a rotation vector ρ (rad) by Rodrigues' formula (3,3)."""
    rho = np.asarray(rotation, dtype=float)
    angle = float(np.linalg.norm(rho))
    K = skew(rho)
    if angle < 1e-8:  # series to second order: exact to round-off here
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(angle) / angle * K + (1 - math.cos(angle)) / angle**2 * K @ K


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """ρ with exp([ρ]×) = R (rad), the inverse of `rotation_matrix` for angles below π."""
    cos = min(max((float(np.trace(R)) - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(cos)
    axis2 = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-8:
        return 0.5 * axis2
    return angle / (2.0 * math.sin(angle)) * axis2


def _vector3(name: str, value: Any) -> tuple[float, float, float]:
    v = np.asarray(value, dtype=float)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class Registration:
    """Tracker frame relative to the base: p_tracker = R·p_base + translation (m, rad)."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "translation", _vector3("registration translation", self.translation))
        object.__setattr__(self, "rotation", _vector3("registration rotation", self.rotation))

    @cached_property
    def matrix(self) -> np.ndarray:
        """R (3,3), computed once (the live health maps every measurement with it)."""
        return rotation_matrix(np.asarray(self.rotation))

    @property
    def is_identity(self) -> bool:
        """True when the tracker is the base frame."""
        return not any(self.translation) and not any(self.rotation)

    def to_tracker(self, p_base: np.ndarray) -> np.ndarray:
        """Base-frame points (..., 3) as the tracker sees them (m)."""
        return np.asarray(p_base) @ self.matrix.T + np.asarray(self.translation)

    def to_base(self, p_tracker: np.ndarray) -> np.ndarray:
        """Tracker points (..., 3) in the base frame, Rᵀ·(p - t) (m); nan stays nan."""
        return (np.asarray(p_tracker) - np.asarray(self.translation)) @ self.matrix

    def to_dict(self) -> dict[str, list[float]]:
        """SPEC §7 `registration` parameters."""
        return {"translation": list(self.translation), "rotation": list(self.rotation)}


IDENTITY = Registration()


@dataclass(frozen=True)
class NoiseLevels:
    """Noise standard deviation per coordinate of each measured channel: tip (m), markers
    (m), tensions (N); None where unknown (the live monitor then learns it)."""

    tip: float | None = None
    markers: float | None = None
    tensions: float | None = None

    def __post_init__(self) -> None:
        for name in ("tip", "markers", "tensions"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"measurement noise {name} must be a positive number, got {v!r}")
            object.__setattr__(self, name, float(v))

    def to_dict(self) -> dict[str, float]:
        """The known levels."""
        return {k: v for k, v in (("tip", self.tip), ("markers", self.markers),
                                  ("tensions", self.tensions)) if v is not None}


@dataclass(frozen=True)
class Measurement:
    """What a model file says of the measuring system: the tracker's registration and the
    channels' noise levels."""

    registration: Registration = IDENTITY
    noise: NoiseLevels = NoiseLevels()

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Measurement:
        """From a model file's `[measurement]` table; unknown keys are an error."""
        unknown = sorted(set(data) - {"registration", "noise"})
        if unknown:
            raise ValueError(f"unknown measurement table(s): {', '.join(unknown)}")
        for name in ("registration", "noise"):
            if not isinstance(data.get(name, {}), dict):
                raise ValueError(f"`measurement.{name}` must be a table, got {data[name]!r}")
        reg = dict(data.get("registration", {}))
        bad = sorted(set(reg) - {"translation", "rotation"})
        if bad:
            raise ValueError(f"unknown registration key(s): {', '.join(bad)}")
        noise = dict(data.get("noise", {}))
        bad = sorted(set(noise) - {"tip", "markers", "tensions"})
        if bad:
            raise ValueError(f"unknown measurement noise key(s): {', '.join(bad)}")
        return cls(Registration(**reg), NoiseLevels(**noise))

    def to_toml(self) -> str:
        """The `[measurement...]` tables (empty text when there is nothing to say)."""
        out = ""
        if not self.registration.is_identity:
            r = self.registration
            out += ("\n[measurement.registration]\n"
                    f"translation = [{', '.join(repr(x) for x in r.translation)}]\n"
                    f"rotation = [{', '.join(repr(x) for x in r.rotation)}]\n")
        levels = self.noise.to_dict()
        if levels:
            out += "\n[measurement.noise]\n" + "".join(f"{k} = {v!r}\n" for k, v in levels.items())
        return out


NO_MEASUREMENT = Measurement()
