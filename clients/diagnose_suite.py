"""The look-alike suite of `hrm bench diagnose --suite`: every kind of recording the
diagnosis must read right, judged by one harness with a confusion table.

Each case is written once into a cache directory (`--cases DIR`, reused if present):

    DIR/<case>/recording.csv     SPEC §6 recording (hidden effects, tracker faults)
    DIR/<case>/robot.toml        the robot file the diagnosis is given (nominal)
    DIR/<case>/truth.json        what is hidden and what a right answer is

and `hrm diagnose` is then run on each as a subprocess (`--hrm` chooses the command, so
another checkout is judged on exactly the same files: `--hrm "PYTHONPATH=/other/tree hrm"`).
Each JSON report is scored against its truth:

- right: the verdict is one of the case's verdicts, every true effect is a finding, no
  finding is spurious, and an out-of-library term is placed on its joint or cable;
- spurious: findings of effects the recording does not have;
- parameters within 20 %: of the true value's distance from nominal (|fit − true| ≤
  0.2·|true − nominal|, by the norm for vectors), so a nominal value never passes;
- held-out: the final model's held-out mean tip error over the tip noise floor
  (2σ√(2/π)); "explained" in the totals: the report's `unexplained` is false (every
  channel within 2× its noise).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from solver.params import RobotParams

P = RobotParams()
#: the tracker of the messy cases: 1.8 mm and 1.5 deg off (tracker = R·base + t)
REGISTRATION = (1.2e-3, -0.9e-3, 1.0e-3, *(np.deg2rad(1.5) * np.array([0.6, 0.0, 0.8])).tolist())
HORIZONTAL = {"gravity": [0.0, -9.81, 0.0], "tip_mass": 8e-3, "segment_mass": 1e-3}
#: a value of a SPEC §7 parameter on the nominal robot (absent: 0)
NOMINAL = {"pretension": P.pretension, "stiffness_factor": 1.0, "hole_radius": P.hole_radius}
TOLERANCE = 0.2


@dataclass(frozen=True)
class Case:
    """One recording of the suite and what a right diagnosis of it says.

    effects: `hrm generate --effect` options hidden in it; truth: SPEC §7 effect -> its
    true parameters (the findings a right answer has); verdicts: the acceptable verdicts;
    place: {"joint": i} or {"cable": j} where an out-of-library term must be put; tracker:
    registration (6), dropout, outliers; tip_only: no markers or tensions.
    """

    name: str
    effects: dict[str, Any]
    truth: dict[str, dict[str, Any]]
    verdicts: tuple[str, ...]
    engine: str = "hrm"
    place: dict[str, int] = field(default_factory=dict)
    registration: tuple[float, ...] | None = None
    dropout: float = 0.0
    outliers: float = 0.0
    tip_only: bool = False
    dt: float = 0.15
    sweep_time: float = 3.0
    step_time: float = 0.4
    seed: int = 1

    def generate_command(self) -> str:
        """The `hrm generate` line that writes the same recording."""
        parts = ["hrm generate recording.csv"]
        if self.engine != "hrm":
            parts.append(f"--engine {self.engine}")
        for k, v in self.effects.items():
            parts.append(f"--effect {k}={','.join(map(repr, v)) if isinstance(v, list) else v!r}")
        parts.append(f"--dt {self.dt} --sweep-time {self.sweep_time} --step-time {self.step_time} "
                     f"--seed {self.seed}")
        if self.registration:
            parts.append("--registration " + ",".join(f"{x:.6g}" for x in self.registration))
        if self.dropout:
            parts.append(f"--dropout {self.dropout}")
        if self.outliers:
            parts.append(f"--outliers {self.outliers}")
        if self.tip_only:
            parts.append("--tip-only")
        return " ".join(parts)


def _offset_truth(offset: list[float]) -> dict[str, dict[str, Any]]:
    """A cable offset's findings: its zero-mean part, and the common mode in the pretension."""
    o = np.asarray(offset)
    return {"cable_offset": {"cable_offset": (o - o.mean()).tolist()},
            "pretension": {"pretension": P.pretension - P.k * float(o.mean())}}


def _stiff(joint: int, kappa: float) -> list[float]:
    out = [0.0] * P.n_joints
    out[joint - 1] = kappa
    return out


def hrm_cases() -> list[Case]:
    """The cases of this project's own generator (`solver.generate`)."""
    offset = [0.0, 2.5e-4, 0.0, 0.0]
    gravity = {"gravity": HORIZONTAL}
    return [
        Case("none", {}, {}, ("none",)),
        Case("friction_capstan", {"cable_friction": 0.12}, {"cable_friction": {"mu": 0.12}},
             ("cable_friction",)),
        Case("friction_constant", {"friction_force": 0.3},
             {"cable_friction": {"friction_force": 0.3}}, ("cable_friction",)),
        Case("friction_lumped", {"lumped_friction": 0.3},
             {"cable_friction": {"friction_force": 0.3}}, ("cable_friction",)),
        Case("lumped_fast", {"lumped_friction": 1.0}, {"cable_friction": {"friction_force": 1.0}},
             ("cable_friction",), sweep_time=1.0),
        Case("gravity", HORIZONTAL, gravity, ("gravity",)),
        Case("cable_stiffness", {"cable_stiffness": 0.8},
             {"cable_stiffness": {"stiffness_factor": 0.8}}, ("cable_stiffness",)),
        Case("pretension", {"pretension": 6.5}, {"pretension": {"pretension": 6.5}}, ("pretension",)),
        Case("hole_radius", {"hole_radius": 1.76e-3}, {"hole_radius": {"hole_radius": 1.76e-3}},
             ("hole_radius",)),
        Case("joint_stiffness", {"joint_stiffness": 0.02},
             {"joint_stiffness": {"joint_stiffness": 0.02}}, ("joint_stiffness",)),
        Case("stiff_joint", {"stiff_joint": [4, 0.05]},
             {"joint_stiffness": {"joint_stiffness": _stiff(4, 0.05)}}, ("joint_stiffness",)),
        Case("force_bias", {"force_bias": [0.05, 0.0, 0.05]},
             {"force_bias": {"force_bias": [0.05, 0.0, 0.05]}}, ("force_bias",)),
        Case("time_delay", {"time_delay": 0.15}, {"time_delay": {"time_delay": 0.15}}, ("time_delay",)),
        Case("cable_offset", {"cable_offset": offset}, _offset_truth(offset), ("cable_offset",)),
        Case("friction+gravity", {"cable_friction": 0.1, **HORIZONTAL},
             {"cable_friction": {"mu": 0.1}, **gravity}, ("gravity", "cable_friction")),
        Case("coulomb+gravity", {"friction_force": 0.5, **HORIZONTAL},
             {"cable_friction": {"friction_force": 0.5}, **gravity}, ("gravity", "cable_friction")),
        Case("lumped+gravity", {"lumped_friction": 1.0, **HORIZONTAL},
             {"cable_friction": {"friction_force": 1.0}, **gravity}, ("gravity", "cable_friction")),
        Case("friction+gravity+pretension", {"cable_friction": 0.1, **HORIZONTAL, "pretension": 6.0},
             {"cable_friction": {"mu": 0.1}, **gravity, "pretension": {"pretension": 6.0}},
             ("gravity", "cable_friction", "pretension")),
        Case("stiff_joint+cable_offset", {"stiff_joint": [4, 0.05], "cable_offset": offset},
             {"joint_stiffness": {"joint_stiffness": _stiff(4, 0.05)}, **_offset_truth(offset)},
             ("joint_stiffness", "cable_offset")),
        Case("stiffness+force_bias", {"cable_stiffness": 0.8, "force_bias": [0.0, 0.06, 0.0]},
             {"cable_stiffness": {"stiffness_factor": 0.8}, "force_bias": {"force_bias": [0.0, 0.06, 0.0]}},
             ("cable_stiffness", "force_bias")),
        Case("registration", {}, {}, ("none",), registration=REGISTRATION),
        Case("messy_friction+force_bias", {"cable_friction": 0.1, "force_bias": [0.0, 0.05, 0.0]},
             {"cable_friction": {"mu": 0.1}, "force_bias": {"force_bias": [0.0, 0.05, 0.0]}},
             ("cable_friction", "force_bias"), registration=REGISTRATION, dropout=0.02, outliers=0.01),
        Case("messy_pretension", {"pretension": 4.0}, {"pretension": {"pretension": 4.0}},
             ("pretension",), registration=REGISTRATION, dropout=0.02, outliers=0.01),
        Case("friction_tip_only", {"cable_friction": 0.15}, {"cable_friction": {"mu": 0.15}},
             ("cable_friction",), tip_only=True, dt=0.1),
        Case("kinked_joint", {"kinked_joint": [5, 1e-2]},
             {"discovered": {"terms": [{"term": "moment", "joint": 5, "unit": "N·m", "coefficient": 1e-2}]}},
             ("discovered",), place={"joint": 5}),
        Case("stiffening_cable", {"stiffening_cable": [1, 1e-4]},
             {"discovered": {"terms": [{"term": "stiffening", "cable": 1, "unit": "N/m²",
                                        "coefficient": P.k / 1e-4}]}},  # ΔT = (k/u0)·u²
             ("discovered",), place={"cable": 1}),
        Case("load_cell_off", {"load_cell_offset": [1, 1.0]},
             {"discovered": {"terms": [{"term": "load_cell", "cable": 1, "unit": "N", "coefficient": 1.0}]}},
             ("discovered",), place={"cable": 1}),
    ]


def mujoco_cases() -> list[Case]:
    """The cases of the MuJoCo engine (`clients.engine_mujoco`): lumped tendon friction
    (its `frictionloss`) at two sizes and two sweep speeds, gravity on distributed segment
    masses, their combinations, joint springs and a kinked joint (a spring's rest angle
    offset), the robot's own values (pretension, cable stiffness, hole radius, one stiff
    joint), friction beside a joint spring, with a force bias behind a messy tracker, and
    from the tip alone.  Sampled every 0.3 s: MuJoCo settles each sample by its own
    dynamics."""
    gravity = {"gravity": HORIZONTAL}
    mj = {"engine": "mujoco", "dt": 0.3}
    fast = {**mj, "sweep_time": 1.5, "step_time": 0.3}

    def friction(f: float) -> dict[str, dict[str, Any]]:
        return {"cable_friction": {"friction_force": f}}

    return [
        Case("lumped_0.3", {"friction_force": 0.3}, friction(0.3), ("cable_friction",), **mj),
        Case("lumped_0.3_fast", {"friction_force": 0.3}, friction(0.3), ("cable_friction",), **fast),
        Case("lumped_1.0", {"friction_force": 1.0}, friction(1.0), ("cable_friction",), **mj),
        Case("lumped_1.0_fast", {"friction_force": 1.0}, friction(1.0), ("cable_friction",), **fast),
        Case("gravity", HORIZONTAL, gravity, ("gravity",), **mj),
        Case("lumped+gravity", {"friction_force": 0.5, **HORIZONTAL}, {**friction(0.5), **gravity},
             ("gravity", "cable_friction"), **mj),
        Case("lumped+gravity+pretension", {"friction_force": 0.5, **HORIZONTAL, "pretension": 6.0},
             {**friction(0.5), **gravity, "pretension": {"pretension": 6.0}},
             ("gravity", "cable_friction", "pretension"), **mj),
        Case("joint_stiffness", {"joint_stiffness": 0.02}, {"joint_stiffness": {"joint_stiffness": 0.02}},
             ("joint_stiffness",), **mj),
        Case("pretension", {"pretension": 6.5}, {"pretension": {"pretension": 6.5}}, ("pretension",), **mj),
        Case("cable_stiffness", {"cable_stiffness": 0.8}, {"cable_stiffness": {"stiffness_factor": 0.8}},
             ("cable_stiffness",), **mj),
        Case("hole_radius", {"hole_radius": 1.76e-3}, {"hole_radius": {"hole_radius": 1.76e-3}},
             ("hole_radius",), **mj),
        Case("stiff_joint", {"stiff_joint": [4, 0.05]},
             {"joint_stiffness": {"joint_stiffness": _stiff(4, 0.05)}}, ("joint_stiffness",), **mj),
        Case("lumped+joint_stiffness", {"friction_force": 0.3, "joint_stiffness": 0.02},
             {**friction(0.3), "joint_stiffness": {"joint_stiffness": 0.02}},
             ("cable_friction", "joint_stiffness"), **mj),
        Case("messy_lumped+force_bias", {"friction_force": 0.3, "force_bias": [0.0, 0.05, 0.0]},
             {**friction(0.3), "force_bias": {"force_bias": [0.0, 0.05, 0.0]}},
             ("cable_friction", "force_bias"), registration=REGISTRATION, dropout=0.02, outliers=0.01, **mj),
        Case("lumped_tip_only", {"friction_force": 0.5}, friction(0.5), ("cable_friction",),
             tip_only=True, **mj),
        Case("kinked_joint", {"joint_stiffness": 0.02, "kinked_joint": [5, 4e-3]},
             {"joint_stiffness": {"joint_stiffness": 0.02},
              "discovered": {"terms": [{"term": "moment", "joint": 5, "unit": "N·m",
                                        "coefficient": 4e-3}]}},
             ("discovered", "joint_stiffness"), place={"joint": 5}, **mj),
    ]


def all_cases() -> list[Case]:
    """Every case of the suite, both engines."""
    return hrm_cases() + mujoco_cases()


def select(cases: list[Case], only: str | None) -> list[Case]:
    """The cases whose `engine-name` contains one of the comma-separated words of `only`, or
    whose engine is one (all if None)."""
    if not only:
        return cases
    words = [w.strip() for w in only.split(",") if w.strip()]
    chosen = [c for c in cases if any(w in f"{c.engine}-{c.name}" or w == c.engine for w in words)]
    if not chosen:
        raise ValueError(f"--only {only!r} matches no case; cases: {', '.join(c.name for c in cases)}")
    return chosen


# ---------------------------------------------------------------------------------------
# writing the cases
# ---------------------------------------------------------------------------------------
def case_dir(root: Path, case: Case) -> Path:
    """Where a case's files live: DIR/<engine>-<name> (names safe on any file system)."""
    return root / f"{case.engine}-{case.name.replace('+', '_')}"


def write_case(root: Path, case: Case) -> Path:
    """Simulate `case` and write its recording, robot file and truth (reused if present)."""
    from clients.generate import simulate_engine, write_simulated
    from solver.generate import paper_protocol, truth_from_effects
    from solver.measurement import Registration
    from solver.tracking import TrackerFaults, track

    d = case_dir(root, case)
    if (d / "truth.json").exists():
        return d
    d.mkdir(parents=True, exist_ok=True)
    sched = paper_protocol(sweep_time=case.sweep_time, step_time=case.step_time)
    sim = simulate_engine(case.engine, P, truth_from_effects(case.effects), sched, dt=case.dt,
                          seed=case.seed)
    reg = case.registration
    faults = TrackerFaults(Registration(reg[:3], reg[3:]) if reg else Registration(),
                           case.dropout, case.outliers)
    write_simulated(d / "recording.csv", track(sim, faults, case.seed), case.tip_only)
    (d / "robot.toml").write_text(P.to_toml())
    truth = asdict(case) | {"generate": case.generate_command(), "nominal": NOMINAL}
    (d / "truth.json").write_text(json.dumps(truth, indent=2))  # last: marks the case complete
    return d


# ---------------------------------------------------------------------------------------
# scoring a report against its truth
# ---------------------------------------------------------------------------------------
def _close(got: Any, true: Any, nominal: Any) -> bool:
    """|got − true| <= TOLERANCE·|true − nominal| (norms for vectors)."""
    if got is None:
        return False
    g, t = np.asarray(got, dtype=float), np.asarray(true, dtype=float)
    g = np.broadcast_to(g, t.shape) if g.size == 1 else g
    if g.shape != t.shape:
        return False
    n = np.broadcast_to(np.asarray(nominal, dtype=float), t.shape)
    return bool(np.linalg.norm(g - t) <= TOLERANCE * np.linalg.norm(t - n))


def _weights(par: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Tip weight and segment weight (3,) N·kg⁻¹·kg: what gravity's fit can tell apart."""
    g = np.asarray(par.get("gravity", [0.0, 0.0, 0.0]), dtype=float)
    return par.get("tip_mass", 0.0) * g, par.get("segment_mass", 0.0) * g


def _term_matches(term: dict[str, Any], want: dict[str, Any]) -> bool:
    """A discovered term is the wanted one: its joint, cable and unit, and `want["term"]` in
    its name (e.g. "moment" for `joint_5_moment`)."""
    return (all(term.get(k) == want[k] for k in ("joint", "cable", "unit") if k in want)
            and want.get("term", "") in str(term.get("term", "")))


def parameter_checks(effect: str, true: dict[str, Any], found: dict[str, Any] | None) -> list[bool]:
    """One bool per true parameter of `effect`: the finding's value within 20 % (of the
    distance from nominal) of it; all False when the effect was not found."""
    if effect == "gravity":
        want = _weights(true)
        got = _weights(found) if found else (None, None)
        return [_close(got[i], want[i], 0.0) for i in range(2)]
    if effect == "discovered":
        terms = (found or {}).get("terms", [])
        out = []
        for want in true["terms"]:
            if "coefficient" not in want:
                continue
            match = next((t for t in terms if _term_matches(t, want)), None)
            out.append(match is not None and _close(match.get("coefficient"), want["coefficient"], 0.0))
        return out
    return [_close((found or {}).get(k), v, NOMINAL.get(k, 0.0)) for k, v in true.items()]


def placed(report: dict[str, Any], place: dict[str, int]) -> bool:
    """True when the report puts its out-of-library answer at `place` ({"joint"|"cable": i}):
    a discovered term there, or (failing that) `unexplained_location` there."""
    if not place:
        return True
    for f in report["findings"]:
        if f["effect"] == "discovered" and any(
                all(t.get(k) == v for k, v in place.items()) for t in f["parameters"].get("terms", [])):
            return True
    where = report.get("unexplained_location") or {}
    return bool(report.get("unexplained")) and all(where.get(k) == v for k, v in place.items())


@dataclass(frozen=True)
class Score:
    """One case's result (see the module docstring)."""

    case: str
    engine: str
    truth: list[str]
    verdict: str
    findings: list[str]
    spurious: list[str]
    missed: list[str]
    params_ok: int
    params_total: int
    heldout_over_noise: float
    unexplained: bool
    placed: bool
    seconds: float
    verdicts_ok: tuple[str, ...]
    error: str = ""

    @property
    def verdict_right(self) -> bool:
        """The verdict is one the case accepts."""
        return self.verdict in self.verdicts_ok

    @property
    def right(self) -> bool:
        """Verdict, findings and place all right."""
        return not self.error and self.verdict_right and not self.spurious and not self.missed and self.placed


def score(truth: dict[str, Any], report: dict[str, Any], seconds: float) -> Score:
    """Score a SPEC §7 report against a case's truth (`truth.json`)."""
    true = truth["truth"]
    by_effect: dict[str, dict[str, Any]] = {}
    for f in report["findings"]:
        by_effect.setdefault(f["effect"], f["parameters"])
    checks = [ok for effect, par in true.items()
              for ok in parameter_checks(effect, par, by_effect.get(effect))]
    where = report.get("unexplained_location") or {}
    verdict = report["verdict"]
    if verdict == "unexplained":
        verdict += "".join(f"@{k}{where[k]}" for k in ("joint", "cable") if where.get(k) is not None)
    floor = report["noise"]["tip_floor"]
    return Score(
        case=truth["name"], engine=truth["engine"], truth=list(true), verdict=verdict,
        findings=[f["effect"] for f in report["findings"]],
        spurious=[e for e in by_effect if e not in true],
        missed=[e for e in true if e not in by_effect],
        params_ok=sum(checks), params_total=len(checks),
        heldout_over_noise=report["final"]["heldout_mean_tip_error"] / floor,
        unexplained=bool(report.get("unexplained")), placed=placed(report, truth.get("place") or {}),
        seconds=float(report.get("elapsed_s", seconds)), verdicts_ok=tuple(truth["verdicts"]))


def failed(truth: dict[str, Any], error: str, seconds: float) -> Score:
    """The score of a case whose diagnosis did not produce a report."""
    return Score(truth["name"], truth["engine"], list(truth["truth"]), "error", [], [],
                 list(truth["truth"]), 0, sum(len(v) for v in truth["truth"].values()), float("nan"),
                 False, False, seconds, tuple(truth["verdicts"]), error)


# ---------------------------------------------------------------------------------------
# running hrm diagnose on the cases
# ---------------------------------------------------------------------------------------
def diagnose_command(hrm: str | None) -> tuple[list[str], dict[str, str]]:
    """The argv prefix and environment of `hrm` from a shell-like `--hrm` text: leading
    NAME=value words set the environment (`PYTHONPATH=/other/tree hrm`).  Default: this
    Python with this checkout first on its path.  The command runs in the case's directory,
    so that `python -m` (which puts the working directory first) imports what PYTHONPATH
    says, not the checkout the suite was started in."""
    env = dict(os.environ)
    if not hrm:
        here = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [env.get("PYTHONPATH")])])
        return [sys.executable, "-m", "clients.cli"], env
    words = shlex.split(hrm)
    while words and "=" in words[0] and not words[0].startswith(("-", "/", ".")):
        name, _, value = words.pop(0).partition("=")
        env[name] = value
    if not words:
        raise ValueError(f"--hrm {hrm!r} names no command")
    return words, env


def run_case(d: Path, hrm: str | None, label: str, timeout: float, rescore: bool = False) -> Score:
    """Run `hrm diagnose` on the case in directory d and score its report (`rescore`: score
    the report a previous run with this label left, without running)."""
    d = d.resolve()
    truth = json.loads((d / "truth.json").read_text())
    report = d / f"report-{label}.json"
    if rescore:
        if not report.exists():
            return failed(truth, f"no report {report.name} to rescore", 0.0)
        return score(truth, json.loads(report.read_text()), 0.0)
    argv, env = diagnose_command(hrm)
    report.unlink(missing_ok=True)
    cmd = [*argv, "diagnose", str(d / "recording.csv"), "--robot", str(d / "robot.toml"),
           "--report", str(report), "--quiet"]
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout, cwd=d)
    except subprocess.TimeoutExpired:
        return failed(truth, f"timed out after {timeout:.0f} s", time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    (d / f"diagnose-{label}.log").write_text(out.stdout + out.stderr)
    if out.returncode != 0 or not report.exists():
        tail = (out.stderr or out.stdout).strip().splitlines()[-1:] or ["no output"]
        return failed(truth, f"exit {out.returncode}: {tail[0]}", seconds)
    return score(truth, json.loads(report.read_text()), seconds)


def write_cases(cases: list[Case], root: Path, jobs: int = 2, progress: bool = True) -> None:
    """Write the cases that are not in `root` yet, `jobs` simulations side by side."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm
    root.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cases if not (case_dir(root, c) / "truth.json").exists()]
    if not todo:
        return
    with tqdm(total=len(todo), desc="write cases", unit="case", file=sys.stderr,
              disable=not progress) as bar:
        if jobs <= 1:
            for c in todo:
                write_case(root, c)
                bar.update()
            return
        with ProcessPoolExecutor(jobs) as pool:
            for _ in pool.map(write_case, [root] * len(todo), todo):
                bar.update()


def run_suite(cases: Iterable[Case], root: Path, hrm: str | None = None, label: str = "run",
              timeout: float = 900.0, progress: bool = True, jobs: int = 2, parallel: int = 1,
              rescore: bool = False) -> list[Score]:
    """Write the cases that are not in `root` yet, then diagnose and score each, `parallel`
    diagnoses at a time (each uses both cores by itself; more only share a loaded machine
    differently, and make the times of the cases longer)."""
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm
    cases = list(cases)
    if not rescore:
        write_cases(cases, root, jobs, progress)
    dirs = [case_dir(root, c) for c in cases]
    with ThreadPoolExecutor(max(parallel, 1)) as pool, \
            tqdm(total=len(cases), desc="diagnose", unit="case", file=sys.stderr,
                 disable=not progress or rescore) as bar:
        futures = [pool.submit(run_case, d, hrm, label, timeout, rescore) for d in dirs]
        for f in futures:
            f.add_done_callback(lambda _: bar.update())
        return [f.result() for f in futures]


# ---------------------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------------------
COLUMNS = ("case", "engine", "truth", "verdict", "findings", "spurious", "params", "held/noise",
           "time", "right")


def row(s: Score) -> list[str]:
    """One table row of a score."""
    def names(x: list[str]) -> str:
        return ",".join(x) or "-"
    return [s.case, s.engine, names(s.truth), s.verdict + ("" if s.placed else " (misplaced)"),
            names(s.findings), names(s.spurious),
            f"{s.params_ok}/{s.params_total}" if s.params_total else "-",
            f"{s.heldout_over_noise:.1f}x" if np.isfinite(s.heldout_over_noise) else "-",
            f"{s.seconds:.0f} s", "yes" if s.right else ("ERROR " + s.error if s.error else "no")]


def totals(scores: list[Score]) -> dict[str, float]:
    """The suite's totals."""
    return {
        "cases": len(scores), "right": sum(s.right for s in scores),
        "verdicts_right": sum(s.verdict_right and s.placed for s in scores),
        "spurious": sum(len(s.spurious) for s in scores), "missed": sum(len(s.missed) for s in scores),
        "params_ok": sum(s.params_ok for s in scores), "params_total": sum(s.params_total for s in scores),
        "explained": sum(not s.unexplained and not s.error for s in scores),
        "errors": sum(bool(s.error) for s in scores), "seconds": sum(s.seconds for s in scores),
    }


def totals_line(t: dict[str, float]) -> str:
    """The last line of the table."""
    return (f"totals: {t['right']}/{t['cases']} cases right, {t['verdicts_right']}/{t['cases']} "
            f"verdicts right, {t['spurious']} spurious findings, {t['missed']} missed effects, "
            f"{t['params_ok']}/{t['params_total']} parameters within 20 %, {t['explained']}/{t['cases']} "
            f"explained to the noise, {t['errors']} errors, "
            f"{t['seconds'] / 60:.1f} min diagnosing")


def table(scores: list[Score]) -> str:
    """The confusion table: one row per case, the totals last."""
    rows = [list(COLUMNS), *(row(s) for s in scores)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join([*lines, totals_line(totals(scores))])


def changes(before: list[Score], after: list[Score]) -> str:
    """The cases whose `right` differs between two runs of the same cases (by engine-name)."""
    old = {(s.engine, s.case): s for s in before if not s.error.startswith("no report")}
    wrong = [s for s in after if (s.engine, s.case) in old and old[s.engine, s.case].right and not s.right]
    fixed = [s for s in after if (s.engine, s.case) in old and not old[s.engine, s.case].right and s.right]
    def names(x: list[Score]) -> str:
        return ", ".join(f"{s.engine}-{s.case} ({s.verdict})" for s in x) or "none"
    return f"newly wrong: {names(wrong)}\nnewly right: {names(fixed)}"
