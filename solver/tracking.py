"""What a position tracker does to a simulated recording (the measurement side of
`hrm generate`), applied after the physics simulation.

- registration: the tracker's frame is not the base frame, p_tracker = R·p_base + t;
- dropouts: a fraction of rows lose the tip and every marker (empty cells);
- outliers: a fraction of samples have the tip, and one marker, a few mm off (a
  mis-identified marker or a reflection).

The rows are chosen by a seeded generator, disjoint for dropouts and outliers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np

from .measurement import IDENTITY, Registration

R = TypeVar("R")


@dataclass(frozen=True)
class TrackerFaults:
    """registration; dropout and outlier fractions of the samples; outlier distances (m)."""

    registration: Registration = IDENTITY
    dropout: float = 0.0
    outliers: float = 0.0
    outlier_size: tuple[float, float] = (3e-3, 8e-3)

    def __post_init__(self) -> None:
        for name in ("dropout", "outliers"):
            v = getattr(self, name)
            if not 0.0 <= v < 0.5:
                raise ValueError(f"{name} must be a fraction in [0, 0.5), got {v}")
        lo, hi = self.outlier_size
        if not 0 < lo <= hi:
            raise ValueError(f"outlier_size must be 0 < min <= max (m), got {self.outlier_size}")


def outlier_and_dropout_rows(n: int, faults: TrackerFaults, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted row indices of the dropouts and of the outliers (disjoint)."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    k_drop, k_out = round(faults.dropout * n), round(faults.outliers * n)
    return np.sort(order[:k_drop]), np.sort(order[k_drop:k_drop + k_out])


def track(sim: R, faults: TrackerFaults, seed: int = 0) -> R:
    """A copy of simulated recording `sim` (fields tip (N,3), markers (N,n,3)) as the tracker
    of `faults` reports it."""
    tip = faults.registration.to_tracker(np.asarray(sim.tip, dtype=float))
    markers = faults.registration.to_tracker(np.asarray(sim.markers, dtype=float))
    n = tip.shape[0]
    drop, out = outlier_and_dropout_rows(n, faults, seed)
    rng = np.random.default_rng(seed + 1)
    u = rng.normal(size=(out.size, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    size = rng.uniform(*faults.outlier_size, size=out.size)
    tip[out] += u * size[:, None]
    which = rng.integers(0, markers.shape[1], size=out.size)
    markers[out, which] += u[:, ::-1] * size[:, None]
    tip[drop] = np.nan
    markers[drop] = np.nan
    return replace(sim, tip=tip, markers=markers)
