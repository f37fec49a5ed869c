"""The look-alike suite's harness (`hrm bench diagnose --suite`): cases written once into a
cache, `hrm diagnose` run on each as a subprocess, reports scored against the truth.

The full suite is heavy and is not part of the test run; these run the harness on two cheap
cases, and the scoring on reports whose answer is known.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

from clients import diagnose_suite as suite

LAYER = "system"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

CHEAP = dict(dt=0.3, sweep_time=2.0, step_time=0.3)
CASES = [suite.Case("none", {}, {}, ("none",), **CHEAP),
         suite.Case("pretension", {"pretension": 6.5}, {"pretension": {"pretension": 6.5}},
                    ("pretension",), **CHEAP)]


def test_the_harness_writes_runs_and_totals_two_cases(tmp_path):
    scores = suite.run_suite(CASES, tmp_path, progress=False)
    for case in CASES:
        d = suite.case_dir(tmp_path, case)
        truth = json.loads((d / "truth.json").read_text())
        assert truth["effects"] == case.effects and truth["verdicts"] == list(case.verdicts)
        assert (d / "recording.csv").read_text().startswith("t,L_0")
        assert (d / "report-run.json").exists()
    lines = suite.table(scores).splitlines()
    assert lines[0].split()[:4] == ["case", "engine", "truth", "verdict"]
    rows = {line.split()[0]: line for line in lines[2:4]}
    assert set(rows) == {"none", "pretension"}
    t = suite.totals(scores)
    assert t["cases"] == 2 and t["params_total"] == 1 and t["errors"] == 0
    assert t["right"] == sum(line.rstrip().endswith("yes") for line in lines[2:4])
    m = re.match(r"totals: (\d+)/2 cases right, (\d+)/2 verdicts right, (\d+) spurious findings, "
                 r"(\d+) missed effects, (\d+)/1 parameters within 20 %", lines[-1])
    assert m and int(m.group(1)) == t["right"] and int(m.group(3)) == t["spurious"]
    assert int(m.group(5)) == t["params_ok"]
    # the cache is reused: a second run diagnoses the same files
    stamp = (suite.case_dir(tmp_path, CASES[0]) / "recording.csv").stat().st_mtime_ns
    again = suite.run_suite(CASES[:1], tmp_path, label="again", progress=False)
    assert (suite.case_dir(tmp_path, CASES[0]) / "recording.csv").stat().st_mtime_ns == stamp
    assert again[0].verdict == scores[0].verdict
    # --rescore reads the reports back without running anything
    assert suite.run_suite(CASES, tmp_path, hrm="false", progress=False, rescore=True) == scores


def test_a_checkout_that_cannot_diagnose_is_an_error_row_not_a_crash(tmp_path):
    out = subprocess.run([sys.executable, "-m", "clients.cli", "bench", "diagnose", "--suite",
                          "--only", "none", "--cases", str(tmp_path), "--hrm", "HRM_X=1 false"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 1, out.stderr
    assert re.search(r"^none\s+hrm\s.*ERROR exit 1", out.stdout, re.M), out.stdout
    assert "0/1 cases right" in out.stdout and "1 errors" in out.stdout


def _report(findings: list[dict], verdict: str, unexplained: bool = False, where: dict | None = None) -> dict:
    return {"findings": findings, "verdict": verdict, "unexplained": unexplained,
            "unexplained_location": where or {}, "noise": {"tip_floor": 1e-4},
            "final": {"heldout_mean_tip_error": 1.5e-4}, "elapsed_s": 3.0}


def _truth(case: suite.Case) -> dict:
    return {"name": case.name, "engine": case.engine, "truth": case.truth,
            "verdicts": list(case.verdicts), "place": case.place}


def test_spurious_findings_and_parameters_are_scored_against_the_truth():
    case = next(c for c in suite.hrm_cases() if c.name == "friction+gravity")
    gravity = {"gravity": [0.0, -9.81, 0.0], "tip_mass": 8.4e-3, "segment_mass": 1.5e-3}
    rep = _report([{"effect": "gravity", "parameters": gravity},
                   {"effect": "cable_friction", "parameters": {"mu": 0.09}},
                   {"effect": "force_bias", "parameters": {"force_bias": [0.0, 0.01, 0.0]}}], "gravity")
    s = suite.score(_truth(case), rep, 1.0)
    assert s.verdict_right and s.spurious == ["force_bias"] and not s.missed and not s.right
    # tip weight 5 % off (in), segment weight 50 % off (out), μ 10 % off (in)
    assert (s.params_ok, s.params_total) == (2, 3)
    assert abs(s.heldout_over_noise - 1.5) < 1e-12
    rep["findings"].pop()
    assert suite.score(_truth(case), rep, 1.0).right


def test_a_parameter_is_judged_by_its_distance_from_nominal():
    case = next(c for c in suite.hrm_cases() if c.name == "cable_stiffness")
    near = _report([{"effect": "cable_stiffness", "parameters": {"stiffness_factor": 0.97}}],
                   "cable_stiffness")
    assert suite.score(_truth(case), near, 1.0).params_ok == 0  # within 20 % of 0.8, not of 0.2
    near["findings"][0]["parameters"]["stiffness_factor"] = 0.83
    assert suite.score(_truth(case), near, 1.0).params_ok == 1


def test_an_out_of_library_case_wants_its_term_in_the_right_place():
    case = next(c for c in suite.hrm_cases() if c.name == "kinked_joint")
    located = _report([], "unexplained", True, {"joint": 5})
    s = suite.score(_truth(case), located, 1.0)
    assert s.verdict == "unexplained@joint5" and s.placed and not s.right and s.missed == ["discovered"]
    term = {"term": "joint_5_moment", "coefficient": 0.011, "unit": "N·m", "joint": 5, "cable": None}
    found = _report([{"effect": "discovered", "parameters": {"terms": [term]}}], "discovered")
    s = suite.score(_truth(case), found, 1.0)
    assert s.right and (s.params_ok, s.params_total) == (1, 1)
    term["joint"] = 4
    assert not suite.score(_truth(case), found, 1.0).right
