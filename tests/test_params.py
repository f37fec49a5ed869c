"""RobotParams: SPEC §1 defaults, derived quantities, TOML round trip, validation."""

import math

import numpy as np
import pytest

from solver import RobotParams
from solver.kinematics import forward_kinematics
from solver.model_file import read_model_file
from solver.params import MAX_JOINTS, PARAMETER_RANGES, largest_cable_gap

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def test_defaults_are_the_paper_prototype():
    p = RobotParams()
    assert p.n_joints == 10
    assert p.d == pytest.approx(2 * 7.0e-3 - 4.3e-3)
    assert p.k == pytest.approx(193e9 * math.pi * 0.228e-3**2 / (4 * 0.350))
    assert 22.4e3 < p.k < 22.6e3
    assert p.straight_tip_z == pytest.approx(0.0607)
    assert p.holes[1] == pytest.approx([0.0, 1.8e-3], abs=1e-15)
    assert not p.has_gravity


def test_toml_round_trip(tmp_path):
    p = RobotParams(n_joints=20, pretension=3.5, gravity=(0.0, -9.81, 0.0), tip_mass=0.01)
    path = tmp_path / "robot.toml"
    path.write_text(p.to_toml())
    q = RobotParams.from_toml(path)
    assert q == p
    assert q.has_gravity


def test_toml_partial_keys_take_defaults(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("n_joints = 12\nhole_radius = 2.0e-3\n")
    q = RobotParams.from_toml(path)
    assert q.n_joints == 12 and q.hole_radius == 2.0e-3 and q.rolling_radius == 7.0e-3


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_joints": 9}, "even"),
        ({"n_joints": "10"}, "integer"),
        ({"rolling_radius": -1e-3}, "positive"),
        ({"hole_radius": 7.0e-3}, "hole_radius"),
        ({"pretension": "five"}, "number"),
        ({"cable_angles": [0, 90, 180]}, "4 entries"),
        ({"gravity": [0, float("nan"), 0]}, "finite"),
        ({"joint_limit": 2.0}, "pi/2"),
        ({"segment_mass": -1.0}, "non-negative"),
        ({"rolling_radius": 1e300}, "rolling_radius must be positive, between"),
        ({"cable_youngs_modulus": 1e30}, "cable_youngs_modulus .* Pa"),
        ({"n_joints": 100000}, "MAX_JOINTS"),
        ({"n_joints": MAX_JOINTS + 2}, f"between 2 and {MAX_JOINTS}"),
        ({"gravity": [0, 1e300, 0]}, "gravity\\[1\\]"),
        ({"cable_angles": [0, 0, 0, 0]}, "gap of 360 deg"),
        ({"cable_angles": [0, 180, 0, 180]}, "gap of 180 deg"),
        ({"cable_angles": [0, 45, 90, 135]}, "gap of 225 deg"),
    ],
)
def test_invalid_parameters_are_rejected(changes, message):
    with pytest.raises(ValueError, match=message):
        RobotParams(**changes)


def test_unknown_toml_key_is_rejected(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("n_joint = 10\n")
    with pytest.raises(ValueError, match="unknown robot parameter"):
        RobotParams.from_toml(path)


def test_largest_robot_is_accepted_and_its_extremes_are_finite():
    """The documented limits are usable: MAX_JOINTS joints, every range at its ends."""
    assert RobotParams(n_joints=MAX_JOINTS).n_joints == MAX_JOINTS
    highs = {k: hi for k, (lo, hi) in PARAMETER_RANGES.items()
             if k not in ("pretension", "hole_radius", "segment_height")}
    p = RobotParams(**highs, hole_radius=0.5, segment_height=1.0)
    assert math.isfinite(p.k) and math.isfinite(p.straight_tip_z)
    assert np.isfinite(forward_kinematics(p, np.full(p.n_joints, 0.3)).tip).all()


def test_cable_gap_is_measured_around_the_circle():
    assert largest_cable_gap((0, 90, 180, 270)) == 90
    assert largest_cable_gap((350, 80, 170, 260)) == 90
    assert largest_cable_gap((10, 95, 170, 280)) == 110


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("n_joints = 10\nrolling_radius = 1e300\n", r"line 2: rolling_radius must be positive"),
        ("n_joints = 10\neffects = 5\n", r"`effects` must be a table"),
        ("n_joints = 10\n\n[effects]\ncable_friction = 'x'\n", r"line 4: cable_friction must be a number"),
        ("n_joints = 10\nrolling_radius = \n", r"not valid TOML: .*line 2"),
        ("cable_angles = [0, 0, 0, 0]\n", r"line 1: cable_angles .* gap of 360"),
        ("[measurement]\nnoise = 3\n", r"`measurement.noise` must be a table"),
        ("[measurement.registration]\ntranslation = [1, 2]\n", r"line 2: registration translation"),
        ("\n[effects]\nfoo = 1\n", r"line 3: unknown effect 'foo'"),
        ("n_joint = 10\n", r"line 1: unknown robot parameter"),
    ],
)
def test_bad_model_file_names_file_line_and_key(tmp_path, text, message):
    path = tmp_path / "model.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        read_model_file(path)
    assert str(info.value).startswith(str(path))


@pytest.mark.parametrize(("make", "message"), [
    (lambda d: d, "is a directory"),
    (lambda d: d / "missing.toml", "no such file"),
    (lambda d: (d / "bin.toml").write_bytes(b"\xff\xfe") and d / "bin.toml", "not a text"),
])
def test_unreadable_model_file_is_a_value_error(tmp_path, make, message):
    path = make(tmp_path)
    for read in (read_model_file, RobotParams.from_toml):
        with pytest.raises(ValueError, match=message):
            read(path)
