"""Findings that are real, and ties only where the data cannot tell two explanations apart
(#16 items 1 and 2): the 3σ and removal tests on the final model, `rejected` with the
reason, alternatives with the measurement that would separate them, and none where the
data do."""

from __future__ import annotations

import numpy as np
import pytest
from test_diagnose import P, assert_modelled_to_noise, diagnose, params_of, within

from clients.diagnose import build_report
from solver.diagnosis.findings import SIGNIFICANCE, confirm_findings, significance
from solver.diagnosis.fit import Fit, fit
from solver.diagnosis.heldout import heldout_blocks, strata
from solver.diagnosis.noise import Noise, estimate_noise
from solver.diagnosis.pipeline import diagnose as run_diagnose
from solver.diagnosis.pipeline import fit_subsample
from solver.diagnosis.problem import FitProblem
from solver.diagnosis.replay import replay, slide_directions
from solver.diagnosis.select import Selection, tied
from solver.generate import Schedule, paper_protocol, simulate, truth_from_effects
from solver.recording import Recording

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def _fit(values: list[float], cov: np.ndarray, names: tuple[str, ...]) -> Fit:
    v = np.asarray(values)
    return Fit(names, v, np.sqrt(np.diag(cov)), np.zeros(6), np.zeros(6), 1.0, 100, 1.0, 50,
               0.0, 1, None, None, (), np.asarray(cov))


def test_significance_counts_standard_deviations_from_nominal():
    """The issue's `cable_stiffness` 0.9994 ± 0.0014 is 0.4 σ from nominal; a vector is
    judged by its χ² at the same tail probability as 3σ for one number."""
    f = _fit([0.9994], np.array([[0.0014**2]]), ("cable_stiffness",))
    assert significance(f, ("cable_stiffness",), np.ones(1)) == pytest.approx(0.6 / 1.4, rel=1e-9)
    # two of three uncorrelated parameters each 2σ off: χ² = 8 on 3 dof, P = 4.6 %: 2.0 σ
    f = _fit([2e-4, -2e-4, 0.0], np.diag([1e-8, 1e-8, 1e-8]), ("force_bias",))
    z = significance(f, ("force_bias",), np.zeros(3))
    assert z == pytest.approx(1.995, abs=0.01) and z < SIGNIFICANCE
    # the same offsets along a direction the data pin down (strongly correlated errors)
    cov = 1e-8 * np.array([[1.0, 0.99, 0.0], [0.99, 1.0, 0.0], [0.0, 0.0, 1.0]])
    f = _fit([2e-4, -2e-4, 0.0], cov, ("force_bias",))
    assert significance(f, ("force_bias",), np.zeros(3)) > SIGNIFICANCE
    # far beyond where the tail probability underflows: still a finite count of σ
    f = _fit([1.0, 1.0, 0.0], np.diag([1e-6, 1e-6, 1e-6]), ("force_bias",))
    assert 1000 < significance(f, ("force_bias",), np.zeros(3)) < 1500


def _problem(effects: dict, schedule: Schedule, tip_only: bool = False) -> tuple[FitProblem, Fit]:
    """The fitting problem of a generated recording, as the pipeline builds it, and its
    nominal fit."""
    sim = simulate(P, truth_from_effects(effects), schedule, dt=0.15, seed=1)
    data = Recording.of(sim)
    if tip_only:
        data = Recording(data.t, data.L, data.F, data.tip)
    every = np.arange(len(data))
    nominal = replay(P, (), np.zeros(0), data, every, slide_directions(data.L), False,
                     not tip_only).channels
    noise = estimate_noise(data, nominal, not tip_only, not tip_only)
    held = heldout_blocks(strata(nominal.theta, data.F))
    idx = fit_subsample(len(data), 100)
    problem = FitProblem(P, data, idx, ~held[idx], slide_directions(data.L, P, nominal.theta,
                                                                      nominal.tensions), noise)
    return problem, fit(problem, (), theta_start=nominal.theta[idx])


@pytest.mark.slow
def test_an_effect_the_final_model_does_not_need_is_dropped_with_its_reason():
    """A final model holding a pretension change (real) and a hole radius (not on the
    robot): the re-test keeps the pretension and moves the hole radius to `rejected`,
    saying which test it failed."""
    problem, baseline = _problem({"pretension": 6.5}, paper_protocol(sweep_time=3.0, step_time=0.4))
    one = fit(problem, ("pretension",), theta_start=baseline.channels.theta)
    both = fit(problem, ("pretension", "hole_radius"), theta_start=one.channels.theta)
    sel = confirm_findings(problem, Selection(baseline, [one, both], [[one], [both]], [[], []]))
    assert [s.names for s in sel.steps] == [("pretension",)]
    assert within(sel.final.values[0], 6.5)
    dropped = [r for r in sel.rejected if r.effect == "hole_radius"]
    assert len(dropped) == 1 and "final model" in dropped[0].reason
    assert sel.confirmed["pretension"].sigma >= SIGNIFICANCE
    assert sel.confirmed["pretension"].heldout_cost > 0.05


@pytest.mark.slow
@pytest.mark.parametrize(("effects", "kept"), [
    ({"force_bias": [0.0, 0.05, 0.0]}, "force_bias"),
    ({"gravity": [0.0, -9.81, 0.0], "tip_mass": 5e-3, "segment_mass": 2e-3}, "gravity")],
    ids=["a-force-bias", "a-weight-along-the-body"])
def test_a_gravity_without_segment_masses_is_a_force_bias(effects, kept):
    """A final model holding gravity: where the segments carry no mass its tip weight is a
    constant tip force, and the re-test reports the force bias (within 20 %) with gravity as
    its alternative, saying how to separate them (weigh the tip); where they do, the
    markers see the weight along the body and gravity stays."""
    problem, baseline = _problem(effects, paper_protocol(sweep_time=3.0, step_time=0.4))
    g = fit(problem, ("gravity",), theta_start=baseline.channels.theta)
    sel = confirm_findings(problem, Selection(baseline, [g], [[g]], [[]]))
    assert sel.final.names == (kept,)
    if kept == "force_bias":
        assert np.allclose(sel.final.values, [0.0, 0.05, 0.0], atol=0.2 * 0.05)
        assert [a.name for a in sel.alternatives[0]] == ["gravity"]
        assert "weigh the tip" in sel.alternatives[0][0].separated_by
    else:
        assert not sel.alternatives[0] and not [r for r in sel.rejected if r.effect == "gravity"]


@pytest.mark.slow
def test_friction_alone_has_no_other_finding():
    """Capstan friction μ 0.12, every channel: one finding, friction, μ within 20 %; every
    other effect rejected with a reason; the held-out error at the noise."""
    rep = diagnose({"cable_friction": 0.12})
    assert rep["verdict"] == "cable_friction"
    assert [f["effect"] for f in rep["findings"]] == ["cable_friction"]
    assert within(params_of(rep, "cable_friction")["mu"], 0.12)
    assert "standard deviations from nominal" in rep["findings"][0]["evidence"]
    assert all(r["reason"] for r in rep["rejected"])
    assert_modelled_to_noise(rep)


@pytest.mark.slow
def test_gravity_with_friction_is_gravity_when_markers_see_the_body():
    """A robot on its side carries a tip mass and the segments' masses, with friction; the
    markers see the distributed weight, so gravity is the finding, not a force bias, and
    no alternative is claimed for it."""
    rep = diagnose({"gravity": [0.0, -9.81, 0.0], "tip_mass": 5e-3, "segment_mass": 2e-3,
                    "cable_friction": 0.1})
    names = [f["effect"] for f in rep["findings"]]
    assert "gravity" in names and "force_bias" not in names and "cable_friction" in names
    g = params_of(rep, "gravity")
    assert np.dot(g["gravity"], [0, -1, 0]) / 9.81 > 0.95
    assert within(g["tip_mass"], 5e-3) and within(g["segment_mass"], 2e-3)
    gravity = next(f for f in rep["findings"] if f["effect"] == "gravity")
    assert not [a for a in gravity["alternatives"] if a["effect"] == "force_bias"]
    assert_modelled_to_noise(rep)


#: small bends in one plane, tip loads at two of them: tip positions only cannot tell a
#: weight spread along the body from one at the tip
SMALL_BENDS = paper_protocol(planes_deg=(0.0,), load_planes_deg=(0.0,), max_bend_deg=20.0,
                             load_angles_deg=(0.0, 20.0), sweep_time=3.0, step_time=0.4)


@pytest.mark.slow
def test_gravity_and_a_force_bias_tie_where_the_data_cannot_tell_them_apart():
    """A tip mass under gravity is a constant tip force, as a force-sensor bias is; from tip
    positions alone over small bends the two fit alike: one is the finding, the other its
    alternative, with the measurement that would separate them."""
    sim = simulate(P, truth_from_effects({"gravity": [0.0, -9.81, 0.0], "tip_mass": 8e-3,
                                          "segment_mass": 0.0}), SMALL_BENDS, dt=0.1, seed=1)
    full = Recording.of(sim)
    data = Recording(full.t, full.L, full.F, full.tip)
    rep = build_report(data, run_diagnose(P, data, max_fit_samples=120))
    assert rep["verdict"] in ("gravity", "force_bias")
    rival = ({"gravity", "force_bias"} - {rep["verdict"]}).pop()
    alts = rep["findings"][0]["alternatives"]
    tie = [a for a in alts if a["effect"] == rival]
    assert len(tie) == 1 and {"effect", "evidence", "separated_by"} <= set(tie[0])
    assert "markers" in tie[0]["separated_by"]
    assert_modelled_to_noise(rep)


def test_a_tie_needs_both_fits_at_the_noise():
    """BICs within the margin are not a tie while one channel keeps signal."""
    train = np.r_[np.ones(6, dtype=bool), np.zeros(4, dtype=bool)]
    empty = Recording(np.arange(10.0), np.zeros((10, 4)), np.zeros((10, 3)), np.zeros((10, 3)))
    problem = FitProblem(P, empty, np.arange(10), train, np.zeros((10, 4)), Noise(1e-4, None, None))

    def with_rms(level: float, bic_sse: float) -> Fit:
        r = np.full((10, 3), level)
        return Fit(("force_bias",), np.zeros(3), np.zeros(3), np.zeros(6), np.zeros(6), bic_sse, 18,
                   float(np.sum(r[~train] ** 2)), 12, 0.0, 1, None, r)

    assert tied(with_rms(1.0, 18.0), with_rms(1.1, 18.5), problem)
    assert not tied(with_rms(1.0, 18.0), with_rms(3.0, 18.5), problem)  # one keeps signal
    assert not tied(with_rms(1.0, 18.0), with_rms(1.0, 60.0), problem)  # the BIC decides
