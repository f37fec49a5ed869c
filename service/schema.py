"""Wire contract of SPEC §5: key expressions and msgpack payloads, decoded and validated.

Pure functions, no Zenoh: every decoder takes the raw payload bytes and returns a
typed message or raises `SchemaError` with a text that says what is wrong and how
it should be.  Encoders produce exactly the SPEC fields (plain lists of floats, since
msgpack cannot serialise numpy arrays).  All quantities are SI.
"""

from __future__ import annotations

import functools
import itertools
import math
import re
import struct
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


#: the types msgpack decodes a number to (a bool is not a number here)
_NUMBERS = frozenset((int, float))


@dataclass(frozen=True)
class _Fields:
    """The field names of one message type: those it must have and all it may have."""

    required: frozenset[str]
    allowed: frozenset[str]

    @classmethod
    def of(cls, required: set[str], optional: set[str]) -> _Fields:
        return cls(frozenset(required | {"t", "seq"}), frozenset(required | optional | {"t", "seq"}))


def _header(obj: dict[str, Any], fields: _Fields) -> tuple[float, int]:
    """Check the field names, then `t` (s since the epoch) and `seq` (int >= 0)."""
    names = obj.keys()
    seq = obj.get("seq")
    if names - fields.allowed or fields.required - names:
        seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None
        unknown = sorted(str(k) for k in names - fields.allowed)
        if unknown:
            raise SchemaError(f"unknown field(s) {', '.join(unknown)}; allowed fields are "
                              f"{', '.join(sorted(fields.allowed))}", seq)
        raise SchemaError(f"missing field(s) {', '.join(sorted(fields.required - names))}", seq)
    if type(seq) is not int or seq < 0:  # a bool's type is bool
        raise SchemaError(f"seq must be a non-negative integer, got {seq!r}")
    t = obj["t"]
    if type(t) not in _NUMBERS or not math.isfinite(t):
        raise SchemaError(f"t must be a finite number of seconds since the UNIX epoch, "
                          f"got {t!r}", seq)
    return float(t), seq


def _vector(obj: dict[str, Any], name: str, size: int, unit: str, seq: int) -> np.ndarray:
    v = obj[name]
    # the common case in one pass of C: a list of `size` numbers whose sum is finite (a NaN
    # or an inf makes the sum NaN or inf); anything else is looked at entry by entry
    if type(v) is list and len(v) == size and set(map(type, v)) <= _NUMBERS \
            and math.isfinite(sum(v)):
        return np.array(v, dtype=float)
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
    """(rows, 3) points (m); a point of nan is a missing one (a marker out of view).

    Vectorised for the common case, a list of `rows` lists of three numbers: one C pass
    over the types, one array, and each point finite or all nan; anything else is checked
    point by point for the error's text."""
    v = obj[name]
    if type(v) is list and len(v) == rows and set(map(type, v)) <= _LIST \
            and set(map(len, v)) <= _THREE \
            and set(map(type, itertools.chain.from_iterable(v))) <= _NUMBERS:
        pts = np.fromiter(itertools.chain.from_iterable(v), float, 3 * rows).reshape(rows, 3)
        finite = np.isfinite(pts).all(axis=1)
        if finite.all() or (finite | np.isnan(pts).all(axis=1)).all():
            return pts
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


_LIST, _THREE = frozenset((list,)), frozenset((3,))


# -- decoders ---------------------------------------------------------------------------
_CABLE_FIELDS = _Fields.of({"lengths"}, {"tensions"})
_FORCE_FIELDS = _Fields.of({"force"}, {"frame"})
_MARKER_FIELDS = _Fields.of(set(), {"tip", "markers"})


def decode_cable_lengths(payload: bytes) -> CableCommand:
    """Decode and validate a `cmd/cable_lengths` payload."""
    obj = _unpack(payload)
    t, seq = _header(obj, _CABLE_FIELDS)
    lengths = _vector(obj, "lengths", 4, "m", seq)
    tensions = _vector(obj, "tensions", 4, "N", seq) if "tensions" in obj else None
    return CableCommand(t, seq, lengths, tensions)


def decode_tip_force(payload: bytes) -> TipForce:
    """Decode and validate a `sensor/tip_force` payload."""
    obj = _unpack(payload)
    t, seq = _header(obj, _FORCE_FIELDS)
    force = _vector(obj, "force", 3, "N", seq)
    frame = obj.get("frame", "base")
    if frame not in FRAMES:
        raise SchemaError(f"frame must be 'base' or 'tip', got {frame!r}", seq)
    return TipForce(t, seq, force, frame)


def decode_markers(payload: bytes, n_joints: int) -> MarkerObservation:
    """Decode and validate a `sensor/markers` payload (`tip` [3], `markers` [n][3], m)."""
    obj = _unpack(payload)
    t, seq = _header(obj, _MARKER_FIELDS)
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


def _array_header(n: int) -> bytes:
    """msgpack array header for n entries."""
    if n < 16:
        return bytes((0x90 | n,))
    return (b"\xdc" + n.to_bytes(2, "big")) if n < 1 << 16 else (b"\xdd" + n.to_bytes(4, "big"))


#: the packed field names of estimate/shape, and its map header
_SHAPE_KEYS = {name: _pack(name) for name in SHAPE_FIELDS}
_SHAPE_MAP = bytes((0x80 | len(SHAPE_FIELDS),))
#: the shape's arrays, in order, and how many floats each has for n joints
_SHAPE_ARRAYS = (("joint_angles", 1), ("tip_position", 0), ("tip_quaternion", 0), ("markers", 3),
                 ("tensions", 0))
_FLOAT64 = struct.Struct(">Bd")


#: one msgpack float 64 (0xcb, big-endian value), and one [x, y, z] point of them
_F64 = np.dtype([("tag", "u1"), ("value", ">f8")])
_POINT = np.dtype([("tag", "u1"), ("xyz", _F64, (3,))])


@functools.lru_cache(maxsize=8)
def _shape_layout(n: int) -> tuple[bytes, tuple[tuple[int, int, bool], ...]]:
    """The msgpack bytes of the shape's array fields for n joints with every float zero,
    and per array (in `_SHAPE_ARRAYS` order) where its entries start, how many there are
    and whether they are [x, y, z] points (`_POINT`) rather than floats (`_F64`)."""
    parts: list[bytes] = []
    spans = []
    size = 0
    for name, per in _SHAPE_ARRAYS:
        count = {"tip_position": 3, "tip_quaternion": 4, "tensions": 4}.get(name, n)
        head = _SHAPE_KEYS[name] + _array_header(count)
        item = b"\x93" + (b"\xcb" + bytes(8)) * 3 if per == 3 else b"\xcb" + bytes(8)
        parts += [head, item * count]
        spans.append((size + len(head), count, per == 3))
        size += len(head) + len(item) * count
    return b"".join(parts), tuple(spans)


@functools.lru_cache(maxsize=64)
def _packed(value: str) -> bytes:
    """msgpack of a status or model name (a handful of distinct strings)."""
    return _pack(value)


def _packed_int(v: int) -> bytes:
    """msgpack of an int, as `msgpack.packb` packs it (the smallest form)."""
    if 0 <= v < 0x80:
        return _FIXINT[v]
    if v >= 0:
        for tag, width in _UINTS:
            if v < 1 << (8 * width):
                return tag + v.to_bytes(width, "big")
    return _pack(v)


_FIXINT = tuple(bytes((v,)) for v in range(0x80))
_UINTS = ((b"\xcc", 1), (b"\xcd", 2), (b"\xce", 4), (b"\xcf", 8))
_INPUT_SEQ = (_pack("cable_lengths"), _pack("tip_force"))


def encode_shape(
    t: float,
    seq: int,
    estimate: Any,
    input_seq: tuple[int, int],
    input_t: float,
    model_name: str,
) -> bytes:
    """An `estimate/shape` payload from a `solver.sqp.Estimate`.

    input_seq = (cable_lengths seq, tip_force seq or -1 when no force has arrived);
    input_t is the t of the newest input used (s).  The same bytes as `msgpack.packb` of
    the map of SHAPE_FIELDS in order; the arrays are written by numpy into a template
    (`_shape_layout`) through views of msgpack's float layout, no Python float per entry,
    and the scalars by `struct` (it runs on the estimator thread between solve and publish).
    """
    k, f = _SHAPE_KEYS, _FLOAT64.pack
    template, spans = _shape_layout(len(estimate.joint_angles))
    buf = bytearray(template)
    values = (estimate.joint_angles, estimate.tip, estimate.tip_quaternion, estimate.markers,
              estimate.tensions)
    for (start, count, points), v in zip(spans, values, strict=True):
        view = np.frombuffer(buf, _POINT if points else _F64, count, start)
        (view["xyz"]["value"] if points else view["value"])[...] = v
    return b"".join((
        _SHAPE_MAP,
        k["t"], f(0xCB, t),
        k["seq"], _packed_int(seq),
        k["input_seq"], b"\x82", _INPUT_SEQ[0], _packed_int(input_seq[0]),
        _INPUT_SEQ[1], _packed_int(input_seq[1]),
        k["input_t"], f(0xCB, input_t),
        buf,
        k["moment_residual"], f(0xCB, estimate.moment_residual),
        k["iterations"], _packed_int(estimate.iterations),
        k["solve_time"], f(0xCB, estimate.solve_time),
        k["status"], _packed(estimate.status),
        k["model"], _packed(model_name),
    ))


def encode_error(t: float, error: str, key: str, seq: int | None) -> bytes:
    """An `estimator/errors` payload: the text, the input's key and its seq (nil if unknown)."""
    return _pack({"t": float(t), "error": error, "key": key, "seq": seq})


def encode_map(obj: dict[str, Any]) -> bytes:
    """Any msgpack map of plain Python values (the status reply)."""
    return _pack(obj)


#: a seq more than this far from the last accepted one on its key is a new stream (s)
SEQ_JUMP = 2**32
#: consecutive increasing messages of a new stream before it replaces the running one
SEQ_CONFIRM = 3


class SeqGuard:
    """The seq rule, per key: each accepted `seq` exceeds the last one accepted.

    Two exceptions let a restarted publisher in without letting one stray message lock the
    real publisher out.  After `timeout` s without an accepted message the key is forgotten
    (any seq starts a stream).  A seq more than `SEQ_JUMP` away from the last accepted one
    (e.g. 2**64-1 beside a stream at 1,000) is a candidate new stream: rejected, and taken
    only when `SEQ_CONFIRM` consecutive candidates increase by at most `SEQ_JUMP` each (a
    publisher restarted at another count); the running stream goes on meanwhile, and a
    candidate's messages never refresh the key's quiet time.
    """

    def __init__(self, timeout: float = 1.0) -> None:
        self.timeout = float(timeout)
        self._last: dict[str, tuple[int, float]] = {}
        self._candidate: dict[str, tuple[int, int]] = {}  # key -> (last candidate seq, count)

    def check(self, key: str, seq: int, now: float) -> int | None:
        """Raise SchemaError unless `seq` is accepted on `key`; then record it.  Returns the
        seq it was compared with (None: none, forgotten after quiet, or a new stream)."""
        last = self._last.get(key)
        prev = last[0] if last is not None and now - last[1] <= self.timeout else None
        if prev is not None and abs(seq - prev) > SEQ_JUMP:
            cand = self._candidate.get(key)
            count = cand[1] + 1 if cand is not None and 0 < seq - cand[0] <= SEQ_JUMP else 1
            if count < SEQ_CONFIRM:
                self._candidate[key] = (seq, count)
                raise SchemaError(
                    f"seq {seq} is {seq - prev:+d} from the last accepted seq {prev} on this "
                    f"key (more than {SEQ_JUMP}): a new stream is taken after {SEQ_CONFIRM} "
                    f"consecutive increasing messages, or after {self.timeout:g} s of quiet; "
                    "rejected", seq)
            prev = None  # a confirmed new stream (a restarted publisher)
        elif prev is not None and seq <= prev:
            raise SchemaError(f"seq {seq} does not increase (last accepted seq on this key "
                              f"was {prev})", seq)
        self._candidate.pop(key, None)
        self._last[key] = (seq, now)
        return prev


#: a file name a client may send (a capture's, a model's): no separator, no leading dot
FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
FILE_NAME_RULE = "letters, digits, '.', '_', '-'; at most 64; no '/', no '..', no leading '.'"


def is_file_name(value: object) -> bool:
    """True for a plain file name (FILE_NAME, no `..`): one that cannot leave a directory."""
    return isinstance(value, str) and FILE_NAME.fullmatch(value) is not None and ".." not in value
