"""RobotParams: SPEC §1 defaults, derived quantities, TOML round trip, validation."""

import math

import pytest

from solver import RobotParams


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
