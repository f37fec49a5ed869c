"""The diagnosis's own steps, each on its own: the registration's Jacobian against finite
differences, the Kabsch start, outliers, stratified held-out blocks, holds, noise with gaps."""

from __future__ import annotations

import numpy as np
import pytest

from solver.diagnosis.fit import Fit
from solver.diagnosis.heldout import heldout_blocks, strata
from solver.diagnosis.holds import delay_contradicted, held_samples
from solver.diagnosis.noise import Noise
from solver.diagnosis.outliers import point_outliers
from solver.diagnosis.problem import FitProblem
from solver.diagnosis.registration import kabsch, left_jacobian, map_points, registration_jacobian
from solver.diagnosis.select import contradiction
from solver.generate import paper_protocol
from solver.measurement import Registration, rotation_matrix
from solver.params import RobotParams
from solver.recording import Recording
from solver.robust import robust_sigma

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
RNG = np.random.default_rng(0)


@pytest.mark.parametrize("rho", [np.zeros(3), np.array([0.02, -0.01, 0.03]), np.array([0.5, 1.0, -0.7])])
def test_registration_jacobian_matches_finite_differences(rho):
    nu = np.concatenate([[1e-3, -2e-3, 5e-4], rho])
    pts = RNG.normal(size=(5, 4, 3)) * 0.03
    J = registration_jacobian(pts, nu)
    h = 1e-7
    for a in range(6):
        e = np.zeros(6)
        e[a] = h
        fd = (map_points(pts, nu + e) - map_points(pts, nu - e)) / (2 * h)
        np.testing.assert_allclose(J[..., a], fd, atol=1e-8)


def test_left_jacobian_is_the_derivative_of_the_exponential():
    rho = np.array([0.3, -0.8, 0.4])
    d = np.array([1e-6, 2e-6, -1e-6])
    R1 = rotation_matrix(rho + d) @ rotation_matrix(rho).T  # ≈ exp([J_l d]×)
    w = np.array([R1[2, 1] - R1[1, 2], R1[0, 2] - R1[2, 0], R1[1, 0] - R1[0, 1]]) / 2
    np.testing.assert_allclose(w, left_jacobian(rho) @ d, rtol=1e-4)


def test_kabsch_recovers_a_rigid_motion_with_weights():
    reg = Registration((1e-3, 2e-3, -1e-3), (0.01, -0.02, 0.03))
    p = RNG.normal(size=(40, 3)) * 0.02
    q = reg.to_tracker(p)
    q[:5] += 0.01  # heavy errors on points with no weight
    w = np.r_[np.zeros(5), np.ones(35)]
    nu = kabsch(p, q, w)
    np.testing.assert_allclose(nu, [*reg.translation, *reg.rotation], atol=1e-10)


def test_outliers_are_jumps_not_model_error_or_steps():
    n = 300
    t = np.linspace(0, 1, n)
    model = np.column_stack([np.sin(3 * t), np.cos(2 * t), t]) * 0.01
    error = np.column_stack([2e-4 * t, np.where(t > 0.5, 5e-4, 0.0), np.zeros(n)])  # a drift, a step
    noise = RNG.normal(0, 1e-4, (n, 3))
    measured = model + error + noise
    bad = [40, 41, 200]
    measured[bad] += [4e-3, 0.0, 0.0]
    measured[100] = np.nan  # a gap is not an outlier
    found = point_outliers(measured, model, robust_sigma(measured - model))
    assert np.flatnonzero(found).tolist() == bad


def test_noise_with_gaps_is_the_noise():
    r = RNG.normal(0, 1e-4, (2000, 3)) + np.linspace(0, 1e-3, 2000)[:, None]
    r[RNG.choice(2000, 100, replace=False)] = np.nan
    assert abs(robust_sigma(r) / 1e-4 - 1) < 0.05


def test_heldout_blocks_cover_every_part_of_the_protocol():
    from solver.kinematics import kinematic_angles
    sched = paper_protocol(sweep_time=3.0, step_time=0.4)
    t = np.arange(0, sched.times[-1], 0.1)
    bend, F = sched.at(t)
    codes = strata(np.array([kinematic_angles(P, bx, by) for bx, by in bend]), F)
    held = heldout_blocks(codes)
    assert 0.15 < held.mean() < 0.35
    common = [c for c in np.unique(codes) if np.sum(codes == c) >= 20]
    assert len(common) >= 8  # growing and shrinking in 4 quadrants, holds, loads
    for c in common:  # every frequent stratum is held out in part, trained on in part
        frac = held[codes == c].mean()
        assert 0.05 < frac < 0.6, (c, frac)


def test_a_delay_is_judged_on_the_holds():
    t = np.arange(0, 10, 0.1)
    L = np.zeros((t.size, 4))
    L[:, 0] = np.where(t < 5, t, 5.0) * 1e-4  # a ramp, then held
    data = Recording(t, L, np.zeros((t.size, 3)), np.zeros((t.size, 3)))
    idx = np.arange(t.size)
    holds = held_samples(data, idx, 0.05)
    assert not holds[t < 5].any() and holds[t > 5.25].all()

    def fit_with(residual_at_holds: float) -> Fit:
        r = np.ones((t.size, 3))
        r[holds] = residual_at_holds
        return Fit(("time_delay",), np.array([0.05]), np.zeros(1), np.zeros(6), np.zeros(6),
                   0.0, 1, 0.0, 1, 0.0, 1, None, r)

    # the time delay's own test (its candidate's hook), as the search asks it
    problem = FitProblem(RobotParams(), data, idx, np.ones(t.size, dtype=bool), np.zeros((t.size, 4)),
                         Noise(1e-4, None, None))
    assert contradiction(fit_with(1.0), problem) is None
    why = contradiction(fit_with(5.0), problem)
    assert why and "held" in why
    assert why == delay_contradicted(0.05, fit_with(5.0), problem)


def _fit_with_residual(r: np.ndarray) -> Fit:
    return Fit(("pretension",), np.array([5.0]), np.zeros(1), np.zeros(6), np.zeros(6),
               0.0, 1, float(np.sum(r**2)), r.size, 0.0, 1, None, r)


def test_no_channel_is_bought_with_another():
    """Tip (3), markers (3 per marker) and tensions (4) are judged apart on held-out samples:
    a fit that halves the tension residual while the tip residual doubles is refused; one
    that lowers every channel is admissible."""
    from solver.diagnosis.select import _channel_worsened, channel_sse
    noise = Noise(1e-4, 1e-4, 0.1)
    train = np.r_[np.ones(6, dtype=bool), np.zeros(4, dtype=bool)]
    empty = Recording(np.arange(10.0), np.zeros((10, 4)), np.zeros((10, 3)), np.zeros((10, 3)))
    problem = FitProblem(RobotParams(), empty, np.arange(10), train, np.zeros((10, 4)), noise)
    before = np.ones((10, 3 + 6 + 4))
    before[:, 9:] = 10.0  # one load cell off: the tensions far from the model
    sse = channel_sse(_fit_with_residual(before), problem)
    assert sse == {"tip": 12.0, "markers": 24.0, "tensions": 1600.0}
    bought = before.copy()
    bought[:, :3], bought[:, 9:] = 2.0, 5.0
    why = _channel_worsened(_fit_with_residual(bought), _fit_with_residual(before), problem)
    assert why and "tip" in why
    better = before * 0.9
    assert _channel_worsened(_fit_with_residual(better), _fit_with_residual(before), problem) is None


def test_the_location_takes_the_joint_the_inverse_statics_name():
    from solver.diagnosis.locate import unexplained_location
    from solver.diagnosis.noise import Noise
    noise = Noise(1e-4, 1e-4, None)
    seg = np.r_[4e-4, np.full(9, 4.2e-4)]  # a rigid offset reads as growth after joint 1
    loc = {"marker_error_by_segment": seg.tolist()}
    term = {"term": "joint_5_moment", "meaning": "a constant moment at joint 5", "value": 0.01,
            "unit": "N·m", "cable": None, "joint": 5, "explained": 0.3}
    alone = unexplained_location(loc, noise, 5e-4, {"tip": 3.0})
    assert alone["joint"] == 1
    where = unexplained_location(loc, noise, 5e-4, {"tip": 3.0}, [term])
    assert where["joint"] == 5 and "Joint 5" in where["text"] and "constant moment" in where["text"]


def test_no_diagnosis_code_tests_an_effect_by_its_name():
    """What the search does with an effect it learns from the effect's candidates' hooks
    (solver/diagnosis/candidates/): no other module of the diagnosis names an effect unit."""
    import ast
    from pathlib import Path

    from solver.effects import UNITS
    names = {u.name for u in UNITS}
    root = Path(__file__).resolve().parents[1] / "solver" / "diagnosis"
    for path in root.glob("*.py"):
        literals = {node.value for node in ast.walk(ast.parse(path.read_text()))
                    if isinstance(node, ast.Constant) and isinstance(node.value, str)}
        assert not literals & names, (path.name, literals & names)


def test_the_service_imports_nothing_of_the_diagnosis():
    import subprocess
    import sys
    code = ("import sys, service.node, service.serve, service.health; "
            "print(sorted(m for m in sys.modules if m.startswith('solver.diagnosis')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
