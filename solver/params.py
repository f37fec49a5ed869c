"""Robot parameters (SPEC §1): the immutable model every algorithm reads.

`RobotParams` holds the geometry, cable and load parameters of a rolling-joint
hyper-redundant manipulator in SI units, with the seed paper's prototype as the
defaults, plus the derived quantities (`d`, `k`, hole coordinates) the
algorithms use on every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .toml_file import located, read_toml


def _as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _as_vector(name: str, value: Any, size: int | None) -> tuple[float, ...]:
    if isinstance(value, str | bytes) or not hasattr(value, "__len__"):
        raise ValueError(f"{name} must be a list of numbers, got {value!r}")
    if size is not None and len(value) != size:
        raise ValueError(f"{name} must have {size} entries, got {len(value)}")
    return tuple(_as_float(f"{name}[{i}]", v) for i, v in enumerate(value))


#: most joints a robot may have: the longest robot the solver is benchmarked and tested on
#: (4.3 m of the prototype's segments); the service's rings are bounded in bytes, not joints
MAX_JOINTS = 1000
#: closed range of each scalar parameter (SI units): wide enough for any rolling-joint robot
#: from a catheter to a manipulator arm, narrow enough that no product of them overflows
PARAMETER_RANGES: dict[str, tuple[float, float]] = {
    "rolling_radius": (1e-6, 1.0),
    "segment_height": (1e-6, 2.0),
    "hole_radius": (1e-7, 1.0),
    "cable_diameter": (1e-7, 0.1),
    "cable_length": (1e-4, 100.0),
    "cable_youngs_modulus": (1e6, 1e13),
    "pretension": (0.0, 1e6),
    "cable_rated_tension": (1e-3, 1e6),
    "tip_offset": (0.0, 10.0),
    "segment_mass": (0.0, 100.0),
    "tip_mass": (0.0, 100.0),
}
UNITS = {"cable_youngs_modulus": "Pa", "pretension": "N", "cable_rated_tension": "N",
         "segment_mass": "kg", "tip_mass": "kg"}
UNITS.update({k: "m" for k in PARAMETER_RANGES if k not in UNITS})
#: largest gravity component (m/s²)
MAX_GRAVITY = 100.0
#: largest gap between neighbouring cable angles (deg): at 180° or more, all the holes lie
#: in a half-plane and the tension-only cables cannot bend a joint one of the ways
MAX_CABLE_GAP = 180.0


def largest_cable_gap(cable_angles: tuple[float, ...]) -> float:
    """The largest angle (deg) between neighbouring cables around the segment axis."""
    a = np.sort(np.mod(np.asarray(cable_angles, dtype=float), 360.0))
    return float(np.max(np.diff(np.append(a, a[0] + 360.0))))


@dataclass(frozen=True)
class RobotParams:
    """Parameters of one robot (SPEC §1), SI units; angles of `cable_angles` in degrees."""

    n_joints: int = 10
    rolling_radius: float = 7.0e-3
    segment_height: float = 4.3e-3
    hole_radius: float = 1.8e-3
    cable_angles: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    cable_diameter: float = 0.228e-3
    cable_length: float = 0.350
    cable_youngs_modulus: float = 193e9
    pretension: float = 5.0
    cable_rated_tension: float = 44.5
    joint_limit: float = 0.35
    tip_offset: float = 15e-3
    segment_mass: float = 0.0
    tip_mass: float = 0.0
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # derived, filled in __post_init__
    holes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if isinstance(self.n_joints, bool) or not isinstance(self.n_joints, int | np.integer):
            raise ValueError(f"n_joints must be an integer, got {self.n_joints!r}")
        set_(self, "n_joints", int(self.n_joints))
        for f in fields(self):
            if f.name in ("n_joints", "holes", "cable_angles", "gravity"):
                continue
            set_(self, f.name, _as_float(f.name, getattr(self, f.name)))
        set_(self, "cable_angles", _as_vector("cable_angles", self.cable_angles, 4))
        set_(self, "gravity", _as_vector("gravity", self.gravity, 3))
        self._validate()
        phi = np.deg2rad(np.asarray(self.cable_angles))
        holes = np.stack([self.hole_radius * np.cos(phi), self.hole_radius * np.sin(phi)], axis=1)
        holes.setflags(write=False)
        set_(self, "holes", holes)

    def _validate(self) -> None:
        """ValueError naming the key, its value and the valid range, for the first bad one."""
        if not 2 <= self.n_joints <= MAX_JOINTS or self.n_joints % 2:
            raise ValueError(f"n_joints must be even, between 2 and {MAX_JOINTS} (MAX_JOINTS: "
                             f"the largest robot the service and the live health allocate), "
                             f"got {self.n_joints}")
        for name, (low, high) in PARAMETER_RANGES.items():
            v = getattr(self, name)
            if not low <= v <= high:
                kind = "positive, " if low > 0 else "non-negative, "
                raise ValueError(f"{name} must be {kind}between {low:g} and {high:g} "
                                 f"{UNITS[name]}, got {v!r}")
        for i, g in enumerate(self.gravity):
            if abs(g) > MAX_GRAVITY:
                raise ValueError(f"gravity[{i}] must be within ±{MAX_GRAVITY:g} m/s², got {g!r}")
        r = self.rolling_radius
        if self.hole_radius >= r:
            raise ValueError(f"hole_radius ({self.hole_radius}) must be < rolling_radius ({r})")
        if self.segment_height > 2 * r:
            raise ValueError(f"segment_height ({self.segment_height}) must be <= 2*rolling_radius")
        if not 0 < self.joint_limit < math.pi / 2:
            raise ValueError(f"joint_limit must be between 0 and pi/2 rad (exclusive), got "
                             f"{self.joint_limit!r}")
        if self.pretension >= self.cable_rated_tension:
            raise ValueError("pretension must be below cable_rated_tension")
        gap = largest_cable_gap(self.cable_angles)
        if gap >= MAX_CABLE_GAP:
            raise ValueError(
                f"cable_angles {list(self.cable_angles)} leave a gap of {gap:g} deg between "
                f"neighbouring cables; it must be below {MAX_CABLE_GAP:g} deg, so that the "
                "tension-only cables can bend every joint both ways (with all cables on one "
                "side, or on one line, the joint stiffness is singular and nothing estimates)")

    # -- derived quantities ---------------------------------------------------------------
    @property
    def d(self) -> float:
        """Overlap d = 2r - h between a segment's two rolling-surface centres (m)."""
        return 2 * self.rolling_radius - self.segment_height

    @property
    def k(self) -> float:
        """Cable stiffness k = E·π·D²/(4·l_ini) (N/m)."""
        return self.cable_youngs_modulus * math.pi * self.cable_diameter**2 / (4 * self.cable_length)

    @property
    def straight_tip_z(self) -> float:
        """Tip height of the straight robot, (n-1)h + r + L_ee (m)."""
        return (self.n_joints - 1) * self.segment_height + self.rolling_radius + self.tip_offset

    @property
    def has_gravity(self) -> bool:
        """True when some mass meets a non-zero gravity vector."""
        return (self.segment_mass > 0 or self.tip_mass > 0) and any(g != 0 for g in self.gravity)

    def replace(self, **changes: Any) -> RobotParams:
        """A copy with some parameters changed (validated again)."""
        return RobotParams(**{**self.to_dict(), **changes})

    # -- TOML ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every SPEC §1 key with its value (tuples as lists)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name == "holes":
                continue
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RobotParams:
        """Parameters from a mapping of SPEC §1 keys; unknown keys are an error."""
        known = {f.name for f in fields(cls) if f.name != "holes"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown robot parameter(s): {', '.join(unknown)}")
        return cls(**data)

    @classmethod
    def from_toml(cls, path: str | Path) -> RobotParams:
        """Load a robot TOML file (top-level keys of SPEC §1, or a `[robot]` table);
        ValueError naming the file, the line and the key of what is wrong."""
        data, text = read_toml(path)
        if "robot" in data and isinstance(data["robot"], dict):
            data = data["robot"]
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise located(path, text, list(data), exc) from None

    def to_toml(self) -> str:
        """TOML text of every parameter, readable back by `from_toml`."""
        return "".join(f"{k} = {_toml_value(v)}\n" for k, v in self.to_dict().items())


def _toml_value(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, int):
        return str(v)
    return repr(float(v))
