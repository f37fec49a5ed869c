"""The wire schema (SPEC §5) as pure functions: round trips and every kind of bad payload."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from service import schema
from service.schema import SchemaError, SeqGuard
from solver.cables import cable_lengths
from solver.params import RobotParams
from solver.sqp import Estimator

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def pack(obj: object) -> bytes:
    return msgpack.packb(obj)


def test_keys_follow_spec() -> None:
    k = schema.Keys("hrm0")
    assert k.cable_lengths == "hrm/hrm0/cmd/cable_lengths"
    assert k.tip_force == "hrm/hrm0/sensor/tip_force"
    assert k.shape == "hrm/hrm0/estimate/shape"
    assert k.status == "hrm/hrm0/estimator/status"
    assert k.errors == "hrm/hrm0/estimator/errors"
    assert k.alive == "hrm/hrm0/estimator/alive"
    with pytest.raises(ValueError):
        schema.Keys("a/b")


def test_cable_lengths_round_trip() -> None:
    L = np.array([0.1, 0.2, 0.3, 0.4])
    cmd = schema.decode_cable_lengths(schema.encode_cable_lengths(12.5, 7, L, [1, 2, 3, 4]))
    assert cmd.t == 12.5 and cmd.seq == 7
    np.testing.assert_array_equal(cmd.lengths, L)
    np.testing.assert_array_equal(cmd.tensions, [1, 2, 3, 4])
    assert schema.decode_cable_lengths(schema.encode_cable_lengths(1.0, 0, L)).tensions is None


def test_tip_force_round_trip_and_default_frame() -> None:
    f = schema.decode_tip_force(schema.encode_tip_force(3.0, 2, [0.0, 0.5, -1.0], "tip"))
    assert f.frame == "tip" and f.seq == 2
    np.testing.assert_array_equal(f.force, [0.0, 0.5, -1.0])
    f = schema.decode_tip_force(pack({"t": 1, "seq": 0, "force": [0, 0, 1]}))
    assert f.frame == "base" and f.t == 1.0


GOOD = {"t": 1.0, "seq": 3, "lengths": [0.1, 0.1, 0.1, 0.1]}


@pytest.mark.parametrize(("payload", "words"), [
    (b"\xc1garbage", "not msgpack"),
    (pack([1, 2, 3]), "must be a msgpack map"),
    (pack({**GOOD, "colour": "red"}), "unknown field(s) colour"),
    (pack({"t": 1.0, "seq": 3}), "missing field(s) lengths"),
    (pack({**GOOD, "lengths": [0.1, 0.1, 0.1]}), "must have 4 entries"),
    (pack({**GOOD, "lengths": [0.1, 0.1, 0.1, "x"]}), "only numbers"),
    (pack({**GOOD, "lengths": [0.1, 0.1, 0.1, True]}), "only numbers"),
    (pack({**GOOD, "lengths": 0.1}), "must be an array"),
    (pack({**GOOD, "lengths": [0.1, math.nan, 0.1, 0.1]}), "finite"),
    (pack({**GOOD, "lengths": [0.1, math.inf, 0.1, 0.1]}), "finite"),
    (pack({**GOOD, "tensions": [1.0, 2.0]}), "tensions must have 4"),
    (pack({**GOOD, "t": "now"}), "t must be a finite number"),
    (pack({**GOOD, "t": math.nan}), "t must be a finite number"),
    (pack({**GOOD, "seq": 1.5}), "seq must be a non-negative integer"),
    (pack({**GOOD, "seq": -1}), "seq must be a non-negative integer"),
])
def test_bad_cable_lengths_are_rejected_with_a_clear_text(payload: bytes, words: str) -> None:
    with pytest.raises(SchemaError) as info:
        schema.decode_cable_lengths(payload)
    assert words in str(info.value)


def test_error_keeps_the_seq_when_readable() -> None:
    with pytest.raises(SchemaError) as info:
        schema.decode_cable_lengths(pack({**GOOD, "lengths": [1.0]}))
    assert info.value.seq == 3


@pytest.mark.parametrize(("obj", "words"), [
    ({"t": 1.0, "seq": 0, "force": [0, 0]}, "must have 3 entries"),
    ({"t": 1.0, "seq": 0, "force": [0, 0, math.nan]}, "finite"),
    ({"t": 1.0, "seq": 0, "force": [0, 0, 0], "frame": "world"}, "frame must be"),
    ({"t": 1.0, "seq": 0, "force": [0, 0, 0], "torque": [0, 0, 0]}, "unknown field(s) torque"),
])
def test_bad_tip_force_is_rejected(obj: dict, words: str) -> None:
    with pytest.raises(SchemaError) as info:
        schema.decode_tip_force(pack(obj))
    assert words in str(info.value)


def test_markers_decode_checks_the_number_of_points() -> None:
    m = np.zeros((10, 3))
    obs = schema.decode_markers(schema.encode_markers(1.0, 0, [0, 0, 0.06], m), 10)
    assert obs.markers.shape == (10, 3) and obs.tip is not None
    with pytest.raises(SchemaError, match="10"):
        schema.decode_markers(schema.encode_markers(1.0, 0, None, m[:9]), 10)


def test_shape_has_exactly_the_spec_fields() -> None:
    p = RobotParams()
    est = Estimator(p).update(cable_lengths(p, np.zeros(p.n_joints)), np.zeros(3))
    shape = schema.decode_shape(schema.encode_shape(5.0, 0, est, (4, -1), 4.5, "nominal"))
    assert shape["input_seq"] == {"cable_lengths": 4, "tip_force": -1}
    assert len(shape["joint_angles"]) == p.n_joints
    assert len(shape["markers"]) == p.n_joints and len(shape["markers"][0]) == 3
    assert len(shape["tip_quaternion"]) == 4 and len(shape["tensions"]) == 4
    assert shape["tip_quaternion"][3] == pytest.approx(1.0)
    assert shape["tip_position"][2] == pytest.approx(p.straight_tip_z)
    with pytest.raises(SchemaError):
        schema.decode_shape(pack({**shape, "extra": 1}))


def test_seq_guard_rejects_backwards_and_repeats_but_forgets_after_quiet() -> None:
    g = SeqGuard(timeout=1.0)
    g.check("k", 5, now=0.0)
    with pytest.raises(SchemaError, match="does not increase"):
        g.check("k", 4, now=0.1)
    with pytest.raises(SchemaError):
        g.check("k", 5, now=0.2)
    g.check("other", 0, now=0.2)  # per key
    g.check("k", 6, now=0.3)
    g.check("k", 0, now=2.0)  # a restarted publisher after a quiet second


def test_seq_far_ahead_does_not_lock_out_the_stream_but_a_confirmed_restart_is_taken() -> None:
    """2**64-1 beside a stream is rejected and the stream goes on; so is a run of far seqs
    that do not increase; SEQ_CONFIRM increasing far seqs are a restarted publisher."""
    g = SeqGuard(timeout=1.0)
    g.check("k", 1000, now=0.0)
    for k in range(10):
        with pytest.raises(SchemaError, match="new stream"):
            g.check("k", 2**64 - 1, now=0.01 * k)
        assert g.check("k", 1001 + k, now=0.01 * k + 0.005) == 1000 + k
    start = 2**40
    for k in range(schema.SEQ_CONFIRM - 1):
        with pytest.raises(SchemaError, match="new stream"):
            g.check("k", start + k, now=0.2)
    assert g.check("k", start + schema.SEQ_CONFIRM - 1, now=0.2) is None  # taken
    with pytest.raises(SchemaError, match="new stream"):
        g.check("k", 1011, now=0.3)  # the old stream is now the far one


@pytest.mark.parametrize("n", [10, 20, 200])
def test_shape_bytes_equal_msgpack_of_the_plain_map(n: int) -> None:
    """The numpy-packed shape is byte for byte msgpack's packing of the same plain map
    (so any msgpack reader sees float64 arrays), at n < 16 (fixarray) and n ≥ 16 (array 16)."""
    p = RobotParams(n_joints=n)
    rng = np.random.default_rng(n)
    est = Estimator(p).update(cable_lengths(p, rng.uniform(-0.2, 0.2, n)), np.array([0.0, 0.1, 0.0]))
    plain = {
        "t": 1.7e9 + 0.125, "seq": 70_000, "input_seq": {"cable_lengths": 69_999, "tip_force": -1},
        "input_t": 1.7e9, "joint_angles": est.joint_angles.tolist(), "tip_position": est.tip.tolist(),
        "tip_quaternion": est.tip_quaternion.tolist(), "markers": est.markers.tolist(),
        "tensions": np.asarray(est.tensions, dtype=float).tolist(),
        "moment_residual": float(est.moment_residual), "iterations": int(est.iterations),
        "solve_time": float(est.solve_time), "status": est.status, "model": "nominal+x",
    }
    packed = schema.encode_shape(plain["t"], plain["seq"], est, (69_999, -1), plain["input_t"],
                                 "nominal+x")
    assert packed == msgpack.packb(plain, use_bin_type=True)
    assert schema.decode_shape(packed)["markers"] == plain["markers"]


def test_vectorised_marker_decode_agrees_with_the_point_by_point_rules() -> None:
    """Good points, missing (all-nan) points, ints, and every kind of bad point: the fast
    path returns what the point-by-point check returns, or the same error."""
    n = 10
    base = np.arange(3 * n, dtype=float).reshape(n, 3) * 1e-3
    good = base.tolist()
    missing = [*good[:3], [math.nan] * 3, *good[4:]]
    ints = [[round(x * 1e3) for x in row] for row in good]
    obs = schema.decode_markers(pack({"t": 1.0, "seq": 1, "markers": missing}), n)
    assert np.isnan(obs.markers[3]).all() and np.array_equal(obs.markers[:3], base[:3])
    np.testing.assert_array_equal(
        schema.decode_markers(pack({"t": 1.0, "seq": 1, "markers": ints}), n).markers,
        np.arange(3 * n).reshape(n, 3))
    bad = {
        "partly nan": [*good[:3], [math.nan, 0.0, math.nan], *good[4:]],
        "inf": [*good[:3], [math.inf, 0.0, 0.0], *good[4:]],
        "bool": [*good[:3], [True, 0.0, 0.0], *good[4:]],
        "text": [*good[:3], [0.0, "x", 0.0], *good[4:]],
        "short row": [*good[:3], [0.0, 0.0], *good[4:]],
        "scalar row": [*good[:3], 0.0, *good[4:]],
        "too few": good[:-1],
    }
    for name, rows in bad.items():
        with pytest.raises(SchemaError) as info:
            schema.decode_markers(pack({"t": 1.0, "seq": 1, "markers": rows}), n)
        assert info.value.seq == 1 and ("finite" in str(info.value) or "numbers" in str(info.value)
                                        or "entries" in str(info.value) or "points" in str(info.value)
                                        or "array" in str(info.value)), name
