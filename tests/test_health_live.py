"""The closed loop against the live service over real Zenoh: a simulated robot whose
physics changes mid-run (cable friction switching on; the force sensor's zero
drifting); drift raised (health and once on errors), captures, a diagnosis, the fitted
model (as `hrm diagnose --model-out` writes it) reloaded without a restart, the
residual back at the noise and no drift again.
"""

from __future__ import annotations

import queue
import time
from pathlib import Path

import numpy as np
import pytest

from clients.diagnose import build_report, fitted_model_text
from clients.health import query
from clients.recording import read_recording
from clients.sim import Pacer, RobotPublisher, trajectory
from clients.sim_truth import measured_run
from service import schema
from service.health import RESIDUAL_THRESHOLD
from service.viz import HEALTH_RESIDUAL, HEALTH_STATE, HEALTH_THRESHOLD
from solver.diagnosis.pipeline import diagnose
from solver.effects import NOMINAL
from solver.measurement import Measurement, NoiseLevels
from solver.model_file import load_measurement, model_toml
from solver.params import RobotParams
from tests.rrd import column, read_entities

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

NOISE = 5e-5  # m, the simulated tracker's, and the model files'
RATE = 50.0  # Hz: commands and measurements


def cycle(p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """A pan then a tilt sweep, 0 -> 90° -> 0, 2 s each."""
    parts = [trajectory(name, RATE, 2.0) for name in ("pan", "tilt")]
    return np.vstack([t.commands(p) for t in parts]), np.vstack([t.F for t in parts])


def publish(pub: RobotPublisher, L: np.ndarray, F: np.ndarray, tip: np.ndarray,
            markers: np.ndarray) -> None:
    pacer = Pacer(RATE)
    for k in range(len(L)):
        pub.force(F[k])
        t = time.time()  # the tracker saw the state of this command: one time for both
        pub.lengths(L[k], t=t)
        pub.markers(tip[k], markers[k], t=t)
        pacer.wait()


class Health:
    """The published health messages, in a queue, each with the time it arrived."""

    def __init__(self, session, keys: schema.Keys) -> None:
        self.q: queue.Queue = queue.Queue()
        self.seq = -1
        self._sub = session.declare_subscriber(
            keys.health, lambda s: self.q.put((time.time(), schema.decode_map(s.payload.to_bytes()))))

    def drain(self) -> list[dict]:
        """The messages since the last drain, each with its arrival time as `arrived`; each
        carries the SPEC §5 `t` (s) and a `seq` that increases."""
        out = []
        while not self.q.empty():
            arrived, msg = self.q.get()
            assert isinstance(msg["t"], float) and abs(msg["t"] - arrived) < 5.0, msg
            assert msg["seq"] > self.seq, (msg["seq"], self.seq)
            self.seq = msg["seq"]
            out.append({**msg, "arrived": arrived})
        return out


def start(service_factory, client_factory, tmp_path: Path, *extra: str):
    """The service on the nominal model (the tracker's noise in its file), a client, a
    publisher, the health queue."""
    p = RobotParams()
    nominal = tmp_path / "nominal.toml"
    nominal.write_text(model_toml(p, NOMINAL, "nominal",
                                  Measurement(noise=NoiseLevels(tip=NOISE, markers=NOISE))))
    svc = service_factory("--model", str(nominal), "--capture-dir", str(tmp_path / "captures"),
                          "--model-dir", str(tmp_path), *extra)
    c = client_factory()
    c.wait_ready()
    return p, svc, c, Health(c.session, c.keys), RobotPublisher(c.session, c.keys.robot)


def drift_after_change(c, health: Health, pub: RobotPublisher, L, F, clean, changed,
                       F_changed: np.ndarray | None = None):
    """One cycle as the model says (health ok), one changed (drift; the force sensor then
    reads `F_changed`): the reports."""
    time.sleep(0.3)
    t_publish = time.time()
    publish(pub, L, F, clean.tip, clean.markers)
    before = query(c.session, c.keys.health, None, 2.0)
    assert before["state"] == "ok", (before["since"] - t_publish, before, c.status()["counters"])
    assert before["residual"] < 1.5
    t_switch = time.time()
    publish(pub, L, F if F_changed is None else F_changed, changed.tip, changed.markers)
    seen = health.drain()
    drift = next((h for h in seen if h["state"] == "drift"), None)
    assert drift is not None, [h["state"] for h in seen]
    # since: the CUSUM's change point, the last sample its sum was 0, which may precede
    # the change by the in-control excursion it was on (a few tenths of a second here)
    assert drift["channel"] is not None and t_switch - 1.0 <= drift["since"] <= time.time()
    assert drift["location"]["text"]
    errors = []
    while not c.errors.empty():
        errors.append(c.errors.get())
    drift_errors = [e for e in errors if "drift" in e["error"]]
    assert len(drift_errors) == 1 and drift_errors[0]["key"] == c.keys.health
    during = query(c.session, c.keys.health, None, 2.0)
    assert during["state"] == "drift" and during["residual"] > 3.0
    return before, drift, during, t_switch


def reload_and_run(c, health: Health, pub: RobotPublisher, fitted: Path, L, F, robot):
    """Reload `fitted` by query, run one more cycle of the robot: the health after it and
    the states it went through."""
    rel = query(c.session, c.keys.reload, {"model": fitted.stem}, 10.0)  # by name, no path
    assert rel["ok"] and rel["reloads"] == 1, rel
    health.drain()
    judged = query(c.session, c.keys.health, None, 2.0)["samples"]
    publish(pub, L, F, robot.tip, robot.markers)
    after = query(c.session, c.keys.health, None, 2.0)
    states = [h["state"] for h in health.drain()]
    assert after["samples"] - judged >= 0.5 * len(L)
    stated = load_measurement(fitted).noise  # the detector judges by the file's noise
    assert after["noise"]["tip"] == stated.tip and after["noise"]["marker 1"] == stated.markers
    return after, states


def diagnosed_model(path: str, p: RobotParams, out: Path):
    """`hrm diagnose CAPTURE --model-out out` (60 fit samples): the diagnosis; the file written."""
    rec = read_recording(path)
    diag = diagnose(p, rec, max_fit_samples=60)
    out.write_text(fitted_model_text(diag, build_report(rec, diag), path))
    return rec, diag


def transitions(states: list[str]) -> list[str]:
    return [s for k, s in enumerate(states) if k == 0 or s != states[k - 1]]


def assert_back_at_the_noise(states: list[str], after: dict, metres: list[float]) -> None:
    """After the reload: a settling window and no drift, health ok, and the residual (m:
    before, during, after the change) back at the tracker's noise."""
    assert "settling" in states and "drift" not in states
    assert after["state"] == "ok"
    assert metres[2] < 1.5 * NOISE < 0.5 * metres[1]


@pytest.mark.slow
def test_friction_switching_on_caught_captured_diagnosed_reloaded(
    service_factory, client_factory, tmp_path: Path
) -> None:
    """Friction (μ = 0.15, the simulated robot's per-hole stick-slip) appears mid-run:
    drift raised, once on errors, located; the service writes a capture by itself (4 s,
    3/4 after the change point) and one on request, each a SPEC §6 recording of the
    changed part; the diagnosis of the requested one finds the friction; its model,
    reloaded by query, brings the residual back to the tracker's noise, with no drift."""
    t_start = time.monotonic()
    p, svc, c, health, pub = start(service_factory, client_factory, tmp_path,
                                   "--capture-seconds", "4")
    L, F = cycle(p)
    clean, theta = measured_run(p, L, F, {}, noise=NOISE, seed=1)
    rubbing, theta = measured_run(p, L, F, {"cable_friction": 0.15}, noise=NOISE, seed=2,
                                  theta0=theta)
    before, drift, during, t_switch = drift_after_change(c, health, pub, L, F, clean, rubbing)
    ch = drift["channel"]
    cap = query(c.session, c.keys.capture, {"seconds": 4.0}, 10.0)
    assert cap["ok"], cap
    captures = c.status()["health"]["captures"]
    auto = [x for x in captures if x["reason"] == "drift"]
    assert len(auto) == 1 and auto[0]["t0"] >= drift["since"] - 0.25 * 4.0 - 0.05, captures
    for path in (cap["path"], auto[0]["path"]):
        rec = read_recording(path)
        # rows paired across conflated commands are left out (a loaded machine conflates)
        assert len(rec) >= 0.5 * 4 * RATE and rec.markers is not None
        assert rec.t[0] >= t_switch - 1.0 and np.isfinite(rec.tip).all()

    fitted = tmp_path / "fitted.toml"
    rec, diag = diagnosed_model(cap["path"], p, fitted)
    mu = diag.effects.cable_friction
    assert abs(mu - 0.15) <= 0.2 * 0.15, (diag.effects, diag.excess)
    still, _ = measured_run(p, L, F, {"cable_friction": 0.15}, noise=NOISE, seed=3, theta0=theta)
    after, states = reload_and_run(c, health, pub, fitted, L, F, still)
    metres = [h["channels"][ch] * h["noise"][ch] for h in (before, during, after)]
    print(f"\nfriction on: drift on {ch} said {drift['arrived'] - t_switch:.2f} s after the switch "
          f"(change point {drift['since'] - t_switch:+.2f} s), {during['residual']:.1f} x noise "
          f"({metres[1] * 1e6:.0f} µm, before "
          f"{metres[0] * 1e6:.0f} µm); {drift['location']['text']}; diagnosed mu = {mu:.4f} "
          f"(held-out excess {diag.excess}, {len(rec)} rows); "
          f"after the reload {metres[2] * 1e6:.0f} µm (file noise {after['noise'][ch] * 1e6:.0f} µm), "
          f"health {transitions(states)}; loop in {time.monotonic() - t_start:.0f} s")
    assert_back_at_the_noise(states, after, metres)
    assert svc.proc.poll() is None
    pub.undeclare()


BIAS = np.array([0.0, 0.05, 0.0])  # N: the force sensor's zero drifts by 5 g-force


@pytest.mark.slow
@pytest.mark.parametrize("qp", ["structured", "osqp"])
def test_force_sensor_offset_caught_captured_diagnosed_reloaded(
    service_factory, client_factory, tmp_path: Path, qp: str
) -> None:
    """The force sensor's zero drifts mid-run (it reads 0.05 N along y while no load
    acts): drift, a capture, its diagnosis, the fitted model reloaded by query without a
    restart, the residual back at the tracker's noise; on either step QP solver."""
    t_start = time.monotonic()
    p, svc, c, health, pub = start(service_factory, client_factory, tmp_path,
                                   "--capture-seconds", "4", "--no-capture-on-drift", "--qp", qp)
    L, F = cycle(p)
    clean, theta = measured_run(p, L, F, {}, noise=NOISE, seed=1)
    same, _ = measured_run(p, L, F, {}, noise=NOISE, seed=2, theta0=theta)  # the robot
    read = F + BIAS  # what the sensor says from the switch on
    before, drift, during, t_switch = drift_after_change(c, health, pub, L, F, clean, same, read)

    cap = query(c.session, c.keys.capture, {"seconds": 4.0}, 10.0)
    assert cap["ok"], cap
    rec = read_recording(cap["path"])
    assert len(rec) >= 0.5 * 4 * RATE and rec.markers is not None
    assert rec.t[0] >= t_switch - 0.1  # the changed part only

    fitted = tmp_path / "fitted.toml"
    rec, diag = diagnosed_model(cap["path"], p, fitted)
    np.testing.assert_allclose(diag.effects.force_bias, BIAS, atol=0.01)
    after, states = reload_and_run(c, health, pub, fitted, L, read, same)
    ch = drift["channel"]
    metres = [h["channels"][ch] * h["noise"][ch] for h in (before, during, after)]
    changes = transitions(states)
    print(f"\nforce sensor offset {BIAS} N: {ch} residual {metres[0] * 1e6:.0f} µm before, "
          f"{metres[1] * 1e6:.0f} µm after the change ({drift['location']['text']}), "
          f"{metres[2] * 1e6:.0f} µm after reloading the fit (file noise "
          f"{after['noise'][ch] * 1e6:.0f} µm; force_bias "
          f"{np.round(diag.effects.force_bias, 4)} N); health after the reload {changes}; "
          f"loop in {time.monotonic() - t_start:.0f} s")
    assert_back_at_the_noise(states, after, metres)
    st = c.status()
    assert st["model_path"] == str(fitted) and st["health"]["state"] == "ok"
    assert st["config"]["qp"] == qp
    assert svc.proc.poll() is None
    pub.undeclare()


def test_rerun_shows_residual_threshold_and_state(
    service_factory, client_factory, tmp_path: Path
) -> None:
    """With --rerun FILE.rrd the health reaches the file: residual and its threshold as
    series at estimate seqs, the state as text where it changes (ok, then drift)."""
    p = RobotParams()
    nominal = tmp_path / "nominal.toml"
    nominal.write_text(model_toml(p, NOMINAL, "nominal",
                                  Measurement(noise=NoiseLevels(tip=NOISE, markers=NOISE))))
    rrd = tmp_path / "live.rrd"
    svc = service_factory("--model", str(nominal), "--rerun", str(rrd), "--no-capture-on-drift")
    c = client_factory()
    L, F = cycle(p)
    clean, theta = measured_run(p, L, F, {}, noise=NOISE, seed=1)
    crept, _ = measured_run(p, L, F, {"pretension": 3.5}, noise=NOISE, seed=2, theta0=theta)
    c.wait_ready()
    pub = RobotPublisher(c.session, c.keys.robot)
    time.sleep(0.3)
    publish(pub, L, F, clean.tip, clean.markers)
    publish(pub, L, F, crept.tip, crept.markers)
    assert query(c.session, c.keys.health, None, 2.0)["state"] == "drift"
    pub.undeclare()
    assert svc.stop() == 0
    ent = read_entities(rrd)
    states = [s[0] for s in column(ent[f"/{HEALTH_STATE}"], "TextLog:text")]
    assert states[-2:] == ["ok", "drift"], states
    residual = [v[0] for v in column(ent[f"/{HEALTH_RESIDUAL}"], "Scalars:scalars")]
    threshold = [v[0] for v in column(ent[f"/{HEALTH_THRESHOLD}"], "Scalars:scalars")]
    assert len(residual) >= 10 and threshold[-1] == pytest.approx(RESIDUAL_THRESHOLD)
    assert residual[-1] > RESIDUAL_THRESHOLD > min(r for r in residual if r == r)
    seqs = column(ent[f"/{HEALTH_RESIDUAL}"], "seq")
    assert seqs == sorted(seqs) and max(seqs) < 2 * len(L)  # estimate seqs
