"""Effects on the inputs rather than the mechanics: what the robot really gets.

- `cable_offset` [4] m: an actuator zeroing error, cable j really gets L_j + o_j.  A
  common offset on all four cables is exactly a pretension change (T_j = T_pre +
  k·(l_j - L_j - o_j), so o_j = c for all j is T_pre → T_pre - k·c): the fit therefore
  has three parameters, the offsets' components orthogonal to the common mode (their
  mean is zero), and `pretension` carries the common part.
- `force_bias` [3] N: the force sensor reads F + b, so the model uses F_read - b.
- `time_delay` τ s: measurements lag the commands by τ; a replay of a recording reads the
  inputs at t - τ (the live estimator cannot undo it, it only reports it).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ..params import RobotParams
from .base import Effect, Effects, finite_vector

#: an orthonormal basis (4, 3) of cable offsets with zero mean (orthogonal to (1,1,1,1))
ZERO_MEAN_OFFSETS = np.linalg.qr(np.vstack([np.ones(4), np.eye(4)[:3]]).T)[0][:, 1:]


def offsets_of(coordinates: np.ndarray) -> np.ndarray:
    """Cable offsets o (4,) m of zero mean from their coordinates (3,) in `ZERO_MEAN_OFFSETS`."""
    return ZERO_MEAN_OFFSETS @ coordinates


class CableOffset(Effect):
    """Per-cable zeroing error of the actuators."""

    name = "cable_offset"
    keys: ClassVar[dict[str, Any]] = {"cable_offset": (0.0, 0.0, 0.0, 0.0)}
    transforms_inputs = True

    def check(self, key: str, value: Any) -> Any:
        return finite_vector(key, value, 4)

    def inputs(
        self, p: RobotParams, values: Effects, L: np.ndarray, F: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return L + np.asarray(values.cable_offset), F


class ForceBias(Effect):
    """A constant offset of the tip force sensor."""

    name = "force_bias"
    keys: ClassVar[dict[str, Any]] = {"force_bias": (0.0, 0.0, 0.0)}
    transforms_inputs = True

    def check(self, key: str, value: Any) -> Any:
        return finite_vector(key, value, 3)

    def inputs(
        self, p: RobotParams, values: Effects, L: np.ndarray, F: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return L, F - np.asarray(values.force_bias)


class TimeDelay(Effect):
    """Measurements lagging the commands (applied where a recording is replayed)."""

    name = "time_delay"
    keys: ClassVar[dict[str, Any]] = {"time_delay": 0.0}


FORCE_BIAS = ForceBias()
TIME_DELAY = TimeDelay()
CABLE_OFFSET = CableOffset()
