"""Wire contract of SPEC §5: key expressions and msgpack payloads, decoded and validated.

Pure functions, no Zenoh: every decoder takes the raw payload bytes and returns a
typed message or raises `SchemaError` with a text that says what is wrong and how
it should be.  Encoders produce exactly the SPEC fields (plain lists of floats, since
msgpack cannot serialise numpy arrays).  All quantities are SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

DEFAULT_ROBOT = "hrm0"
FRAMES = ("base", "tip")
STATUSES = ("ok", "not_converged", "degraded")


class SchemaError(ValueError):
    """A payload that breaks the wire contract; `seq` is its seq when it could be read."""

    def __init__(self, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.seq = seq


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot id (SPEC §5, plus the `sensor/markers` extension)."""

    robot: str

    def __post_init__(self) -> None:
        if not self.robot or any(c in self.robot for c in "/*$?#"):
            raise ValueError(f"robot id must be a non-empty key chunk without / * $ ? #, "
                             f"got {self.robot!r}")

    @property
    def cable_lengths(self) -> str:
        return f"hrm/{self.robot}/cmd/cable_lengths"

    @property
    def tip_force(self) -> str:
        return f"hrm/{self.robot}/sensor/tip_force"

    @property
    def markers(self) -> str:
        """Measured tip and markers (tracker frame): visualised and judged against the
        estimate (live health), never estimated from."""
        return f"hrm/{self.robot}/sensor/markers"

    @property
    def shape(self) -> str:
        return f"hrm/{self.robot}/estimate/shape"

    @property
    def status(self) -> str:
        return f"hrm/{self.robot}/estimator/status"

    @property
    def errors(self) -> str:
        return f"hrm/{self.robot}/estimator/errors"

    @property
    def alive(self) -> str:
        return f"hrm/{self.robot}/estimator/alive"

    @property
    def health(self) -> str:
        """Live model health (SPEC §5): published, and a queryable."""
        return f"hrm/{self.robot}/estimator/health"

    @property
    def capture(self) -> str:
        """Queryable (extension): write the last seconds of inputs and measurements (§6)."""
        return f"hrm/{self.robot}/estimator/capture"

    @property
    def reload(self) -> str:
        """Queryable (extension): load a model file, swapped in between ticks."""
        return f"hrm/{self.robot}/estimator/reload"

    @property
    def ping(self) -> str:
        """Echo request (extension): the service republishes the payload on `pong` as is."""
        return f"hrm/{self.robot}/estimator/ping"

    @property
    def pong(self) -> str:
        return f"hrm/{self.robot}/estimator/pong"

    @property
    def all(self) -> str:
        """Every key of this robot (what `hrm record` subscribes to)."""
        return f"hrm/{self.robot}/**"


@dataclass(frozen=True)
class CableCommand:
    """`cmd/cable_lengths`: commanded path lengths (4,) m, optional load-cell tensions (4,) N."""

    t: float
    seq: int
    lengths: np.ndarray
    tensions: np.ndarray | None = None


@dataclass(frozen=True)
class TipForce:
    """`sensor/tip_force`: tip force (3,) N in `frame` ("base" or "tip")."""

    t: float
    seq: int
    force: np.ndarray
    frame: str = "base"


@dataclass(frozen=True)
class MarkerObservation:
    """`sensor/markers`: measured tip (3,) m and/or segment markers (n, 3) m."""

    t: float
    seq: int
    tip: np.ndarray | None
    markers: np.ndarray | None


# -- field checks -----------------------------------------------------------------------
def _unpack(payload: bytes) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise SchemaError(f"payload is not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise SchemaError(f"payload must be a msgpack map, got {type(obj).__name__}")
    return obj


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _header(obj: dict[str, Any], required: set[str], optional: set[str]) -> tuple[float, int]:
    """Check the field names, then `t` (s since the epoch) and `seq` (int >= 0)."""
    seq = obj.get("seq")
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None
    names = set(obj)
    allowed = required | optional | {"t", "seq"}
    unknown = sorted(str(k) for k in names - allowed)
    if unknown:
        raise SchemaError(f"unknown field(s) {', '.join(unknown)}; allowed fields are "
                          f"{', '.join(sorted(allowed))}", seq)
    missing = sorted((required | {"t", "seq"}) - names)
    if missing:
        raise SchemaError(f"missing field(s) {', '.join(missing)}", seq)
    if seq is None or seq < 0:
        raise SchemaError(f"seq must be a non-negative integer, got {obj['seq']!r}")
    t = obj["t"]
    if not _is_number(t) or not math.isfinite(t):
        raise SchemaError(f"t must be a finite number of seconds since the UNIX epoch, "
                          f"got {t!r}", seq)
    return float(t), seq


def _vector(obj: dict[str, Any], name: str, size: int, unit: str, seq: int) -> np.ndarray:
    v = obj[name]
    if not isinstance(v, list | tuple):
        raise SchemaError(f"{name} must be an array of {size} numbers ({unit}), "
                          f"got {type(v).__name__}", seq)
    if len(v) != size:
        raise SchemaError(f"{name} must have {size} entries ({unit}), got {len(v)}", seq)
    if not all(_is_number(x) for x in v):
        raise SchemaError(f"{name} must hold only numbers ({unit}), got {v!r}", seq)
    arr = np.array(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise SchemaError(f"{name} must be finite (no NaN or inf), got {arr.tolist()}", seq)
    return arr


def _matrix(obj: dict[str, Any], name: str, rows: int, seq: int) -> np.ndarray:
    """(rows, 3) points (m); a point of nan is a missing one (a marker out of view)."""
    v = obj[name]
    if not isinstance(v, list | tuple) or len(v) != rows:
        raise SchemaError(f"{name} must be an array of {rows} [x, y, z] points (m)", seq)
    pts = []
    for row in v:
        if isinstance(row, list | tuple) and len(row) == 3 and all(
                _is_number(x) and math.isnan(x) for x in row):
            pts.append(np.full(3, np.nan))
        else:
            pts.append(_vector({name: row}, name, 3, "m", seq))
    return np.stack(pts)


# -- decoders ---------------------------------------------------------------------------
def decode_cable_lengths(payload: bytes) -> CableCommand:
    """Decode and validate a `cmd/cable_lengths` payload."""
    obj = _unpack(payload)
    t, seq = _header(obj, {"lengths"}, {"tensions"})
    lengths = _vector(obj, "lengths", 4, "m", seq)
    tensions = _vector(obj, "tensions", 4, "N", seq) if "tensions" in obj else None
    return CableCommand(t, seq, lengths, tensions)


def decode_tip_force(payload: bytes) -> TipForce:
    """Decode and validate a `sensor/tip_force` payload."""
    obj = _unpack(payload)
    t, seq = _header(obj, {"force"}, {"frame"})
    force = _vector(obj, "force", 3, "N", seq)
    frame = obj.get("frame", "base")
    if frame not in FRAMES:
        raise SchemaError(f"frame must be 'base' or 'tip', got {frame!r}", seq)
    return TipForce(t, seq, force, frame)


def decode_markers(payload: bytes, n_joints: int) -> MarkerObservation:
    """Decode and validate a `sensor/markers` payload (`tip` [3], `markers` [n][3], m)."""
    obj = _unpack(payload)
    t, seq = _header(obj, set(), {"tip", "markers"})
    tip = _vector(obj, "tip", 3, "m", seq) if "tip" in obj else None
    markers = _matrix(obj, "markers", n_joints, seq) if "markers" in obj else None
    return MarkerObservation(t, seq, tip, markers)


SHAPE_FIELDS = (
    "t", "seq", "input_seq", "input_t", "joint_angles", "tip_position", "tip_quaternion",
    "markers", "tensions", "moment_residual", "iterations", "solve_time", "status", "model",
)


def decode_shape(payload: bytes) -> dict[str, Any]:
    """Decode an `estimate/shape` payload and check it holds exactly the SPEC fields."""
    obj = _unpack(payload)
    if set(obj) != set(SHAPE_FIELDS):
        raise SchemaError(f"shape fields {sorted(obj)} differ from {sorted(SHAPE_FIELDS)}")
    if set(obj["input_seq"]) != {"cable_lengths", "tip_force"}:
        raise SchemaError(f"input_seq must name cable_lengths and tip_force, "
                          f"got {obj['input_seq']!r}")
    if obj["status"] not in STATUSES:
        raise SchemaError(f"status must be one of {STATUSES}, got {obj['status']!r}")
    return obj


def decode_map(payload: bytes) -> dict[str, Any]:
    """Any msgpack map (status replies, error messages)."""
    return _unpack(payload)


# -- encoders ---------------------------------------------------------------------------
def _pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def encode_cable_lengths(
    t: float, seq: int, lengths: np.ndarray, tensions: np.ndarray | None = None
) -> bytes:
    """A `cmd/cable_lengths` payload: lengths (4,) m, optional tensions (4,) N."""
    obj: dict[str, Any] = {"t": float(t), "seq": int(seq),
                           "lengths": np.asarray(lengths, dtype=float).tolist()}
    if tensions is not None:
        obj["tensions"] = np.asarray(tensions, dtype=float).tolist()
    return _pack(obj)


def encode_tip_force(t: float, seq: int, force: np.ndarray, frame: str = "base") -> bytes:
    """A `sensor/tip_force` payload: force (3,) N in `frame`."""
    return _pack({"t": float(t), "seq": int(seq),
                  "force": np.asarray(force, dtype=float).tolist(), "frame": frame})


def encode_markers(
    t: float, seq: int, tip: np.ndarray | None = None, markers: np.ndarray | None = None
) -> bytes:
    """A `sensor/markers` payload: measured tip (3,) m and/or markers (n, 3) m."""
    obj: dict[str, Any] = {"t": float(t), "seq": int(seq)}
    if tip is not None:
        obj["tip"] = np.asarray(tip, dtype=float).tolist()
    if markers is not None:
        obj["markers"] = np.asarray(markers, dtype=float).tolist()
    return _pack(obj)


def encode_shape(
    t: float,
    seq: int,
    estimate: Any,
    input_seq: tuple[int, int],
    input_t: float,
    model: str,
) -> bytes:
    """An `estimate/shape` payload from a `solver.sqp.Estimate`.

    input_seq = (cable_lengths seq, tip_force seq or -1 when no force has arrived);
    input_t is the t of the newest input used (s).
    """
    return _pack({
        "t": float(t),
        "seq": int(seq),
        "input_seq": {"cable_lengths": int(input_seq[0]), "tip_force": int(input_seq[1])},
        "input_t": float(input_t),
        "joint_angles": estimate.joint_angles.tolist(),
        "tip_position": estimate.tip.tolist(),
        "tip_quaternion": estimate.tip_quaternion.tolist(),
        "markers": estimate.markers.tolist(),
        "tensions": np.asarray(estimate.tensions, dtype=float).tolist(),
        "moment_residual": float(estimate.moment_residual),
        "iterations": int(estimate.iterations),
        "solve_time": float(estimate.solve_time),
        "status": estimate.status,
        "model": model,
    })


def encode_error(t: float, error: str, key: str, seq: int | None) -> bytes:
    """An `estimator/errors` payload: the text, the input's key and its seq (nil if unknown)."""
    return _pack({"t": float(t), "error": error, "key": key, "seq": seq})


def encode_map(obj: dict[str, Any]) -> bytes:
    """Any msgpack map of plain Python values (the status reply)."""
    return _pack(obj)


class SeqGuard:
    """Rejects a `seq` that does not increase, per key; forgets a key after `timeout` s of quiet.

    The timeout lets a restarted publisher begin again at seq 0 (a new session) while a
    seq going backwards within a running stream is still an error.
    """

    def __init__(self, timeout: float = 1.0) -> None:
        self.timeout = float(timeout)
        self._last: dict[str, tuple[int, float]] = {}

    def check(self, key: str, seq: int, now: float) -> int | None:
        """Raise SchemaError unless `seq` exceeds the last accepted one on `key`; then record
        it.  Returns the seq it was compared with (None: none, or forgotten after quiet)."""
        last = self._last.get(key)
        prev = last[0] if last is not None and now - last[1] <= self.timeout else None
        if prev is not None and seq <= prev:
            raise SchemaError(f"seq {seq} does not increase (last accepted seq on this key "
                              f"was {prev})", seq)
        self._last[key] = (seq, now)
        return prev
