"""The measuring system: registration algebra and its model-file tables."""

from __future__ import annotations

import numpy as np
import pytest

from solver.effects import Effects
from solver.measurement import Measurement, NoiseLevels, Registration, rotation_matrix, rotation_vector
from solver.model_file import load_measurement, load_model, model_toml
from solver.params import RobotParams

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def test_rotation_matrix_is_rodrigues_and_inverts():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        rho = axis / np.linalg.norm(axis) * rng.uniform(1e-9, 3.0)  # angles below π
        R = rotation_matrix(rho)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R @ rho, rho, atol=1e-14)  # the axis is fixed
        assert np.allclose(rotation_vector(R), rho, atol=1e-9)
    # a quarter turn about z takes x to y
    assert np.allclose(rotation_matrix([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_registration_round_trip_keeps_nan():
    reg = Registration((1e-3, -2e-3, 5e-4), (0.01, -0.02, 0.03))
    p = np.array([[0.0, 0.01, 0.06], [np.nan, np.nan, np.nan]])
    q = reg.to_tracker(p)
    assert np.allclose(q[0], reg.matrix @ p[0] + np.array(reg.translation))
    back = reg.to_base(q)
    assert np.allclose(back[0], p[0], atol=1e-15)
    assert np.isnan(back[1]).all()


def test_model_file_measurement_tables(tmp_path):
    m = Measurement(Registration((1e-3, 0, 0), (0, 0.02, 0)), NoiseLevels(tip=5e-5, tensions=0.05))
    path = tmp_path / "fit.toml"
    path.write_text(model_toml(RobotParams(), Effects(joint_stiffness=0.01), "test", m))
    assert load_measurement(path) == m
    assert load_model(path) == (RobotParams(), Effects(joint_stiffness=0.01))
    plain = tmp_path / "plain.toml"
    plain.write_text(RobotParams().to_toml())
    assert load_measurement(plain) == Measurement()


def test_bad_measurement_tables_are_clear_errors(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[measurement.registration]\ntranslation = [1, 2]\n")
    with pytest.raises(ValueError, match="translation must be 3 finite numbers"):
        load_measurement(path)
    path.write_text("[measurement.noise]\ntip = -1.0\n")
    with pytest.raises(ValueError, match="noise tip must be a positive number"):
        load_measurement(path)
    path.write_text("[measurement]\nscale = 2\n")
    with pytest.raises(ValueError, match="unknown measurement table"):
        load_measurement(path)
