"""Bad files and bad arguments of `hrm serve`, `hrm diagnose`, `hrm health` and `hrm replay`,
run as a user runs them (a child process): a non-zero exit, a message that names the file
(or the option) and what is wrong, and never a Python traceback (issue 17, item 10).
"""

from __future__ import annotations

import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from clients.diagnose import starting_robot
from service.recording import REQUIRED, marker_columns
from solver.effects import Effects
from solver.model_file import model_toml
from solver.params import RobotParams
from tests.conftest import ROOT

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()


def write_csv(path: Path, t: np.ndarray, tip: np.ndarray | None = None,
              markers: np.ndarray | None = None) -> Path:
    """A SPEC §6 file as any program could write it (the project's writer refuses bad t)."""
    n = len(t)
    tip = np.tile([0.0, 0.0, P.straight_tip_z], (n, 1)) if tip is None else tip
    cols, data = list(REQUIRED), [t[:, None], np.full((n, 4), P.cable_length), np.zeros((n, 3)), tip]
    if markers is not None:
        cols += marker_columns(markers.shape[1])
        data.append(markers.reshape(n, -1))
    np.savetxt(path, np.hstack(data), delimiter=",", header=",".join(cols), comments="")
    return path


def files(d: Path) -> dict[str, Path]:
    """The bad (and one good) files the cases name."""
    t = np.arange(200) * 0.01
    out = {
        "dir": d,
        "missing.toml": d / "missing.toml",
        "syntax.toml": d / "syntax.toml",
        "effects.toml": d / "effects.toml",
        "huge.toml": d / "huge.toml",
        "angles.toml": d / "angles.toml",
        "joints.toml": d / "joints.toml",
        "binary.toml": d / "binary.toml",
        "bad.json5": d / "bad.json5",
        "one.csv": write_csv(d / "one.csv", t[:1]),
        "equal.csv": write_csv(d / "equal.csv", np.zeros(200)),
        "backwards.csv": write_csv(d / "backwards.csv", t[::-1].copy()),
        "nan.csv": write_csv(d / "nan.csv", t, np.full((200, 3), np.nan)),
        "markers6.csv": write_csv(d / "markers6.csv", t, markers=np.zeros((200, 6, 3))),
        "good.csv": write_csv(d / "good.csv", t),
        "columns.csv": d / "columns.csv",
        "text.csv": d / "text.csv",
    }
    out["syntax.toml"].write_text("n_joints = 10\nrolling_radius = \n")
    out["effects.toml"].write_text("n_joints = 10\neffects = 5\n")
    out["huge.toml"].write_text("n_joints = 10\nrolling_radius = 1e300\nhole_radius = 1e299\n")
    out["angles.toml"].write_text("cable_angles = [0, 0, 0, 0]\n")
    out["joints.toml"].write_text("n_joints = 100000\n")
    out["binary.toml"].write_bytes(b"\xff\xfe\x00rolling")
    out["bad.json5"].write_text("{ mode: \n")
    out["columns.csv"].write_text("t,L_0\n0,0.35\n")
    out["text.csv"].write_text(",".join(REQUIRED) + "\n" + ",".join(["0"] * 10 + ["x"]) + "\n")
    return out


#: (arguments, file or option the message must name, words it must contain)
CASES = [
    (["serve", "--model", "{dir}"], "{dir}", "is a directory"),
    (["serve", "--model", "{missing.toml}"], "{missing.toml}", "no such file"),
    (["serve", "--model", "{syntax.toml}"], "{syntax.toml}", "not valid TOML: Invalid value (at line 2"),
    (["serve", "--model", "{effects.toml}"], "{effects.toml}", "`effects` must be a table"),
    (["serve", "--model", "{huge.toml}"], "{huge.toml} line 2", "rolling_radius must be positive, between"),
    (["serve", "--model", "{angles.toml}"], "{angles.toml} line 1", "gap of 360 deg"),
    (["serve", "--model", "{joints.toml}"], "{joints.toml} line 1", "MAX_JOINTS"),
    (["serve", "--model", "{binary.toml}"], "{binary.toml}", "not a text (UTF-8) file"),
    (["serve", "--model-dir", "{missing.toml}"], "--model-dir", "not a directory"),
    (["serve", "--capture-keep", "0"], "--capture-keep", "integer >= 1"),
    (["serve", "--iterations", "0"], "--iterations", ">= 1"),
    (["serve", "--zenoh-config", "{bad.json5}"], "{bad.json5}", "not a valid Zenoh JSON5"),
    (["serve", "--listen", "nonsense"], "--listen nonsense", "Endpoints must be of the form"),
    (["diagnose", "{dir}"], "{dir}", "is a directory"),
    (["diagnose", "{missing.toml}"], "{missing.toml}", "no such file"),
    (["diagnose", "{one.csv}"], "{one.csv}", "only 1 samples with a measured tip or marker"),
    (["diagnose", "{equal.csv}"], "{equal.csv}", "every row has the same t: 199 of 200"),
    (["diagnose", "{backwards.csv}"], "{backwards.csv}", "t does not increase: 199 of 200"),
    (["diagnose", "{nan.csv}"], "{nan.csv}", "no measured value at all (200 usable of 200"),
    (["diagnose", "{markers6.csv}"], "{markers6.csv}", "m1..m6 but the robot has n_joints = 10"),
    (["diagnose", "{columns.csv}"], "{columns.csv}", "missing required column(s) L_1"),
    (["diagnose", "{text.csv}"], "{text.csv}", "column tip_z: 'x' is not a number"),
    (["diagnose", "{good.csv}", "--robot", "{huge.toml}"], "{huge.toml} line 2", "rolling_radius"),
    (["diagnose", "{good.csv}", "--report", "{dir}/no/r.json"], "--report", "/no does not exist"),
    (["diagnose", "{good.csv}", "--model-out", "{dir}"], "--model-out {dir}", "is a directory"),
    (["health", "--zenoh-config", "{missing.toml}"], "{missing.toml}", "no such file"),
    (["health", "--connect", "nonsense"], "--connect nonsense", "Endpoints must be of the form"),
    (["health", "--capture", "5x"], "--capture", "not a duration"),
    (["replay", "{dir}"], "{dir}", "is a directory"),
    (["replay", "{equal.csv}"], "{equal.csv}", "every row has the same t"),
    (["replay", "{good.csv}", "--speed", "-1"], "--speed", "must be >= 0"),
]


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    return {"{" + k + "}": str(v) for k, v in files(tmp_path_factory.mktemp("bad")).items()}


def fill(text: str, paths: dict[str, str]) -> str:
    for key, path in paths.items():
        text = text.replace(key, path)
    return text


def in_process(args: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    """`hrm ARGS` through the console script's `main`: exit code and everything printed.
    An exception escaping `main` (what a user would see as a traceback) fails the test."""
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        code = main(args)
    except SystemExit as exc:  # argparse: a usage error (2) or --help (0)
        code = exc.code if isinstance(exc.code, int) else 1
    finally:  # `hrm serve` installs its own before it fails
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    out = capsys.readouterr()
    return code, out.err + out.out


@pytest.mark.parametrize(("args", "name", "words"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_file_or_argument_is_named(args, name, words, bad_files, capsys) -> None:
    code, out = in_process([fill(a, bad_files) for a in args], capsys)
    assert code != 0, out
    assert fill(name, bad_files) in out and words in out, out
    assert "Traceback" not in out


def test_diagnose_model_is_not_taken_for_model_out(bad_files, capsys) -> None:
    """`hrm diagnose REC --model robot.toml` (serve's option name) is refused, and the robot
    file is left as it was: as an abbreviation of --model-out it was overwritten with the
    fitted model after a full diagnosis."""
    robot = Path(bad_files["{dir}"]) / "robot.toml"
    robot.write_text("n_joints = 10\n")
    code, out = in_process(["diagnose", bad_files["{good.csv}"], "--model", str(robot)], capsys)
    assert code == 2 and "unrecognized arguments: --model" in out, out
    assert robot.read_text() == "n_joints = 10\n"


@pytest.mark.parametrize("command", ["serve", "diagnose", "health", "replay"])
def test_help_explains_and_exits_zero(command: str, capsys) -> None:
    code, out = in_process([command, "--help"], capsys)
    assert code == 0 and "usage: hrm " + command in out


def test_as_a_user_runs_them(bad_files) -> None:
    """The same through the `hrm` entry point in a child process, one case per command:
    exit 2, the message on stderr, no traceback."""
    picked = [c for c in CASES if c[0][0] == "serve" and "huge" in c[0][-1]] + \
        [next(c for c in CASES if c[0][0] == cmd) for cmd in ("diagnose", "health", "replay")]

    def run(case: tuple[list[str], str, str]) -> tuple[subprocess.CompletedProcess, str, str]:
        args, name, words = case
        res = subprocess.run([sys.executable, "-m", "clients.cli", *[fill(a, bad_files) for a in args]],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
        return res, fill(name, bad_files), words

    with ThreadPoolExecutor(2) as pool:
        for res, name, words in pool.map(run, picked):
            assert res.returncode == 2, res.stderr
            assert name in res.stderr and words in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_diagnose_starts_from_the_robot_of_a_fitted_model_file(bad_files, capsys) -> None:
    """`--robot fitted.toml` (an earlier diagnosis' --model-out) is taken: its robot part is
    the starting point, and its effects are said to be set aside (they were refused as
    unknown robot parameters)."""
    fitted = Path(bad_files["{dir}"]) / "fitted.toml"
    fitted.write_text(model_toml(RobotParams().replace(pretension=6.0), Effects(cable_friction=0.1),
                                 "fitted"))
    p = starting_robot(str(fitted))
    assert p.pretension == 6.0
    err = capsys.readouterr().err
    assert "is a model file" in err and "cable_friction" in err and "set aside" in err
