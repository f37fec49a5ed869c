"""Fit candidates of the effects on the inputs: `cable_offset` (three zero-mean
coordinates, the common mode is `pretension`'s), `force_bias` and `time_delay`, which
must agree with the holds (`holds.delay_contradicted`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ...effects import CABLE_OFFSET, FORCE_BIAS, TIME_DELAY, ZERO_MEAN_OFFSETS, offsets_of
from ...params import RobotParams
from ..holds import delay_contradicted
from .base import Candidate, Change


def _offset(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.add("cable_offset", offsets_of(v))


def _offset_report(v: np.ndarray, s: np.ndarray) -> dict[str, Any]:
    # std of o = B·c is √diag(B·diag(s²)·Bᵀ) (the coordinates' covariance taken diagonal)
    std = np.sqrt((ZERO_MEAN_OFFSETS**2) @ (s**2))
    return {"cable_offset": offsets_of(v).tolist(), "cable_offset_std": std.tolist(),
            "common_mode": "in pretension"}


def _bias(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.add("force_bias", v)


def _delay(v: np.ndarray, p: RobotParams, change: Change) -> None:
    change.effects["time_delay"] = max(float(v[0]), 0.0)


OFFSET = Candidate("cable_offset", CABLE_OFFSET.name, ("offset_a", "offset_b", "offset_c"),
                   (1e-7,) * 3, (-np.inf,) * 3,
                   "actuator zeroing errors that differ between the cables", _offset,
                   report=_offset_report, located="cable")
BIAS = Candidate("force_bias", FORCE_BIAS.name, ("force_bias_x", "force_bias_y", "force_bias_z"),
                 (1e-4,) * 3, (-np.inf,) * 3, "a constant offset of the force sensor", _bias,
                 report=lambda v, s: {"force_bias": v.tolist(), "force_bias_std": s.tolist()})
DELAY = Candidate("time_delay", TIME_DELAY.name, ("time_delay",), (1e-4,), (0.0,),
                  "measurements lagging the commands", _delay,
                  contradiction=lambda v, fit, problem: delay_contradicted(float(v[0]), fit, problem))
