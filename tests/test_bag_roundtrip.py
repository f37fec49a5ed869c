"""The same live traffic recorded by `hrm record` to a CSV and to an MCAP bag: the bag reads
back to the same samples and `hrm diagnose` gives the same report; `hrm replay` of the bag
sends the same inputs again."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from rosbags.highlevel import AnyReader

from clients.bag import BagTopics, read_bag, read_streams
from clients.cli import main
from clients.recording import read_recording
from service import ros_types as ros
from service import schema
from service.config import ZenohOptions
from solver.generate import paper_protocol, simulate, truth_from_effects
from solver.params import RobotParams
from solver.recording import Recording

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def _start_recorder(outs: list[Path], endpoint: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "clients.cli", "record", *map(str, outs), "--robot",
                             "test", "--connect", endpoint], stdout=subprocess.PIPE, text=True)
    assert "recording" in proc.stdout.readline()
    time.sleep(0.8)  # its subscriptions reach the other peers
    return proc


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0
    return proc.stdout.read()


def _diagnose(path: Path, report: Path, *options: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "clients.cli", "diagnose", str(path), "--quiet",
                          "--report", str(report), *options], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(report.read_text()) | {"_stdout": out.stdout}


#: location entries that bin the samples by their time, which differs by construction
TIME_BINNED = {"by_time_s", "time"}


def reads_sample_times(entry: dict) -> bool:
    """Whether a report entry is an effect fitted on the sample times: the time_delay
    candidate, or discovered terms with a drift (∝ t) among them."""
    return entry.get("effect") == "time_delay" or (
        entry.get("effect") == "discovered" and "drift" in json.dumps(entry))


def _compare(a: object, b: object, path: str = "") -> None:
    """Reports equal key by key: the same keys, texts and counts, numbers to 1e-9 relative.
    The time_delay candidate and discovered drift terms read the sample times, and those
    differ by construction (the bag's are the measurements' stamps, the CSV's the commands',
    tens of microseconds apart with the machine's jitter): for them the same keys, effect and
    round (and so the same verdict on them), not the same numbers.  For the same reason a location's
    spans of recording time (`by_time_s`, `time`) hold the same keys, not the same numbers."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        if reads_sample_times(a):
            assert (a["effect"], a.get("round")) == (b["effect"], b.get("round")), path
            return
        for k in a:
            if k in TIME_BINNED:
                assert isinstance(b[k], type(a[k])), f"{path}.{k}"
                continue
            _compare(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _compare(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-9, abs=1e-15), path
    else:
        assert a == b, path


def _publish(session: zenoh.Session, rec: Recording, rate: float) -> None:
    """What `hrm replay` sends per sample (force on change, command with tensions, measured
    tip and markers), but with congestion control BLOCK: no message is dropped."""
    keys = schema.Keys("test")
    block = {"congestion_control": zenoh.CongestionControl.BLOCK}
    last = None
    for k in range(len(rec)):
        if last is None or not np.array_equal(rec.F[k], last):
            session.put(keys.tip_force, schema.encode_tip_force(time.time(), k, rec.F[k]), **block)
            last = rec.F[k]
        session.put(keys.cable_lengths, schema.encode_cable_lengths(time.time(), k, rec.L[k], rec.T[k]),
                    **block)
        session.put(keys.markers, schema.encode_markers(time.time(), k, rec.tip[k], rec.markers[k]), **block)
        time.sleep(1.0 / rate)


def test_mcap_and_csv_of_the_same_traffic_diagnose_alike(endpoint, tmp_path: Path) -> None:
    p = RobotParams()
    sim = Recording.of(simulate(p, truth_from_effects({"cable_stiffness": 0.8}),
                                paper_protocol(sweep_time=1.0, step_time=0.5), dt=0.2, noise=2e-5, seed=3))
    n = len(sim)
    csv, mcap = tmp_path / "live.csv", tmp_path / "live.mcap"
    with ZenohOptions(mode="peer", listen=(endpoint,)).open() as session:
        rec = _start_recorder([csv, mcap], endpoint)  # one recorder, both files: the same traffic
        _publish(session, sim, 200.0)
        said = _stop(rec)
    assert f"wrote {n} rows to {csv}" in said and f"messages to {mcap}" in said
    a = read_recording(csv)
    assert len(a) == n and np.all(a.extra["tip_measured"] == 1)
    # held: the samples of the CSV rows exactly (the newest command and force before each measurement)
    b, _ = read_bag(mcap, BagTopics.of(), "hold")
    for name in ("L", "F", "tip", "T", "markers"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    assert np.all(b.t > a.t) and np.all(np.diff(b.t) > 0)  # at the measurements, after their commands
    # interpolated (the default): each command between its own and the next one's (a
    # measurement follows its command by a fraction of a period); tip and markers unchanged
    c, how = read_bag(mcap, BagTopics.of())
    assert len(c) == n and how.details["interpolated"]["cable_lengths"] > n // 2
    lo, hi = np.minimum(a.L[:-1], a.L[1:]), np.maximum(a.L[:-1], a.L[1:])
    assert np.all((lo <= c.L[:-1]) & (c.L[:-1] <= hi)) and np.abs(c.L - a.L).max() > 0
    np.testing.assert_array_equal(c.tip, a.tip)
    # the diagnosis of the bag (inputs held) is the CSV's, key by key
    ra, rb = _diagnose(csv, tmp_path / "a.json"), _diagnose(mcap, tmp_path / "b.json", "--align", "hold")
    assert ra["verdict"] == rb["verdict"] == "cable_stiffness"
    assert "time alignment (hold): one sample per tip_measured message" in rb.pop("_stdout")
    ra.pop("_stdout")
    alignment = rb.pop("alignment")
    assert alignment["samples"] == n and alignment["align"] == "hold"
    for report in (ra, rb):
        report.pop("elapsed_s")
    _compare(ra, rb)


def test_replaying_a_bag_sends_its_inputs_again(service_factory, client_factory, endpoint,
                                                tmp_path: Path) -> None:
    service_factory()
    client = client_factory()
    client.wait_ready()
    n = 40
    t = np.arange(n) / 50.0
    L = 0.0023 + np.outer(np.sin(t), [1e-4, -1e-4, 2e-4, -2e-4])
    src = Recording(t, L, np.outer(t > 0.4, [0.0, -0.1, 0.0]), np.column_stack([t, -t, t]) * 1e-3,
                    np.full((n, 4), 5.0) + t[:, None], np.full((n, 10, 3), 0.01))
    first = tmp_path / "first.mcap"
    rec = _start_recorder([first], endpoint)
    _publish(client.session, src, 100.0)
    time.sleep(0.5)  # the last estimates
    _stop(rec)
    streams = read_streams(first, BagTopics.of())
    assert len(streams["cable_lengths"]) == n and len(streams["tip_force"]) == 2  # sent on change
    with AnyReader([first]) as reader:  # the estimates are there too, on the ROS output topics
        topics = {c.topic: c.msgcount for c in reader.connections}
    for topic, _ in ros.RosTopics().outputs().values():
        assert topics[topic] >= n // 2, topic
    # the bag replayed by `hrm replay`, recorded again to a CSV: the same inputs (a replayed
    # message lost on a loaded machine is missing, so rows are matched by their seq)
    again = tmp_path / "again.csv"
    rec = _start_recorder([again], endpoint)
    out = subprocess.run([sys.executable, "-m", "clients.cli", "replay", str(first), "--speed", "2",
                          "--robot", "test", "--connect", endpoint],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert f"{n} commands" in out.stdout
    time.sleep(0.5)
    _stop(rec)
    r = read_recording(again)
    k = r.extra["seq"].astype(int)
    measured = r.extra["tip_measured"] == 1
    assert len(r) >= n - 2 and np.all(np.diff(k) > 0) and measured.sum() >= n - 4
    for name in ("L", "F", "T"):
        np.testing.assert_array_equal(getattr(r, name), getattr(src, name)[k], err_msg=name)
    for name in ("tip", "markers"):
        np.testing.assert_array_equal(getattr(r, name)[measured], getattr(src, name)[k][measured])
    assert np.isfinite(r.extra["est_tip_x"]).sum() >= n // 2  # and the service estimated them
    assert main(["replay", str(first), "--rate", "10", "--connect", endpoint]) == 2  # --rate: CSV only


def test_estimates_of_another_robot_lose_no_input(endpoint, tmp_path: Path, capsys) -> None:
    """A bag drawn with the wrong robot (--robot-file of 20 joints, estimates of 10) keeps every
    input and measurement and says which estimates it left out."""
    from clients.record import Recorder
    from solver import Estimator, cable_lengths, kinematic_angles

    p = RobotParams()
    keys = schema.Keys("test")
    with ZenohOptions(mode="peer", listen=(endpoint,)).open() as session:
        rec = Recorder(session, "test")  # a session's own puts reach its own subscribers
        for k in range(3):
            L = cable_lengths(p, kinematic_angles(p, 0.1 * k, 0.0))
            session.put(keys.cable_lengths, schema.encode_cable_lengths(time.time(), k, L))
            session.put(keys.markers, schema.encode_markers(time.time(), k, np.zeros(3)))
            est = Estimator(p).update(L, np.zeros(3))
            session.put(keys.shape, schema.encode_shape(time.time(), k, est, (k, -1), time.time(), "nominal"))
        deadline = time.monotonic() + 5
        while len(rec.commands) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        rec.close()
    assert rec.write(tmp_path / "a.mcap", RobotParams(n_joints=20)) == 6  # 3 commands, 3 tips
    assert "3 estimates do not fit the 20-joint robot" in capsys.readouterr().err
    streams = read_streams(tmp_path / "a.mcap", BagTopics.of())
    assert len(streams["cable_lengths"]) == 3 and len(streams["tip_measured"]) == 3
    assert rec.write(tmp_path / "b.mcap", p) == 6 + 3 * len(ros.RosTopics().outputs())
