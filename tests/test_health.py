"""The live health detector offline (`service.health`): its false-alarm rate on noise
alone, its detection delay for a step, pairing, locating, and the capture ring.

Fast and without real time: synthetic residual streams are fed sample by sample (or, for
the run-length statistics, many CUSUM chains at once).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.recording import read_recording
from service.capture import CaptureRing
from service.health import (
    ARL0_TARGET,
    DOF,
    H_DRIFT,
    K_REF,
    Estimated,
    HealthMonitor,
    Paired,
    bracket,
    cusum_arl,
    first_alarm,
    interpolate,
    residuals,
)
from solver.measurement import NoiseLevels, Registration

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

N = 10  # markers
SIGMA = 1e-4  # m per coordinate


def still(F: float = 0.0, bend: float = 0.0, dL: np.ndarray | None = None) -> Paired:
    """An estimate (only what the detector's context reads matters)."""
    th = np.full(N, bend / N)
    return Paired(np.zeros(3), np.zeros((N, 3)), th, np.zeros(4), np.zeros(4),
                  np.zeros(4) if dL is None else dL, np.array([0.0, F, 0.0]), None)


def noise(rng: np.random.Generator, samples: int, sigma: float = SIGMA) -> np.ndarray:
    return rng.normal(0.0, sigma, (samples, 1 + N, 3))


@pytest.mark.parametrize("h", [5.0, 10.0, 15.0])
def test_markov_chain_run_length_matches_simulation(h: float) -> None:
    """The ARL the threshold is designed with (Brook-Evans) is what the CUSUM does."""
    rng = np.random.default_rng(int(h))
    predicted = cusum_arl(h)
    chains, total = 400, int(20 * predicted)
    firsts = []
    for _ in range(4):  # chunks: bounded memory
        z = rng.chisquare(DOF, size=(total, chains))
        f = first_alarm(z, h)
        assert (f >= 0).all()  # every chain alarmed within 20 ARLs
        firsts.append(f + 1)
    simulated = np.concatenate(firsts).mean()
    print(f"\nh {h}: ARL predicted {predicted:.1f}, simulated {simulated:.1f} samples")
    assert simulated == pytest.approx(predicted, rel=0.1)


def test_threshold_gives_the_target_false_alarm_rate() -> None:
    arl0 = cusum_arl(H_DRIFT)
    per_hour = 11 * 3600 * 1000 / arl0  # tip + 10 markers at 1 kHz, union bound
    print(f"\nH = {H_DRIFT}: ARL0 {arl0:.3g} samples per channel; "
          f"<= {per_hour:.2f} false alarms per hour at 1 kHz over 11 channels")
    assert arl0 >= ARL0_TARGET and per_hour < 1.0
    assert cusum_arl(H_DRIFT - 0.5) < ARL0_TARGET  # and it is no higher than it needs be
    # the design shift (2 σ) and a 0.3 mm tip offset at 0.1 mm noise (3 σ) are quick
    assert cusum_arl(H_DRIFT, shift=2.0) < 40 and cusum_arl(H_DRIFT, shift=3.0) < 12


def test_noise_only_raises_nothing_and_learns_sigma() -> None:
    """100 s at 1 kHz of pure noise, σ learned: no drift; σ within 5 % (+ margin)."""
    rng = np.random.default_rng(7)
    mon = HealthMonitor(N)
    est = still()
    events = []
    for t, r in enumerate(noise(rng, 100_000)):
        ev = mon.update(t * 1e-3, r, est)
        if ev is not None:
            events.append(ev["state"])
    assert events == ["settling", "ok"]
    assert mon.alarms == 0
    assert np.allclose(mon.sigma, 1.05 * SIGMA, rtol=0.06)
    assert mon.residual() == pytest.approx(1.0 / 1.05, rel=0.15)  # at the noise floor


def test_a_glitch_is_not_a_drift() -> None:
    rng = np.random.default_rng(3)
    mon = HealthMonitor(N, NoiseLevels(tip=SIGMA, markers=SIGMA))
    for t, r in enumerate(noise(rng, 3000)):
        if t % 500 == 250:
            r[0] += 0.05  # a 5 cm tracker glitch, one sample
        mon.update(t * 1e-3, r, still())
    assert mon.state == "ok" and mon.alarms == 0


@pytest.mark.parametrize("offset", [0.3e-3, 0.2e-3])
def test_detection_delay_of_a_tip_offset(offset: float) -> None:
    """A step of the tip residual at t = 2 s: drift on the tip, within the delay the
    chain predicts for that shift (a few ms at 1 kHz), saying since when and how large."""
    rng = np.random.default_rng(11)
    mon = HealthMonitor(N, NoiseLevels(tip=SIGMA, markers=SIGMA))
    step = 2000
    direction = np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25)
    raised = None
    for k, r in enumerate(noise(rng, 4000)):
        if k >= step:
            r[0] += offset * direction
        ev = mon.update(k * 1e-3, r, still())
        if ev is not None and ev["state"] == "drift":
            raised = (k, ev)
            break
    assert raised is not None
    k, ev = raised
    delay = k - step + 1
    expected = cusum_arl(H_DRIFT, shift=offset / SIGMA)
    print(f"\n{offset * 1e3:.1f} mm tip offset at {SIGMA * 1e3:.1f} mm noise: drift after "
          f"{delay} samples (chain: {expected:.1f} on average)")
    assert 0 < delay <= 3 * expected + 5
    assert ev["channel"] == "tip"
    assert (step - 1) * 1e-3 - 0.01 <= ev["since"] <= k * 1e-3  # the change point, estimated
    assert ev["residual"] > 1.0
    assert ev["location"]["channel"] == "tip" and ev["location"]["text"]


def test_drift_ends_when_the_residual_is_back_at_the_noise() -> None:
    rng = np.random.default_rng(5)
    mon = HealthMonitor(N, NoiseLevels(tip=SIGMA, markers=SIGMA))
    states = []
    for k, r in enumerate(noise(rng, 8000)):
        if 1000 <= k < 2000:
            r[4] += 0.5e-3  # marker 4 off for a second
        ev = mon.update(k * 1e-3, r, still())
        if ev is not None:
            states.append((ev["state"], ev["channel"]))
    assert states == [("settling", None), ("ok", None), ("drift", "marker 4"), ("ok", None)]


def test_location_names_bend_and_hauling() -> None:
    """A residual that grows with the bend, larger while cable 0 is hauled in (friction)."""
    rng = np.random.default_rng(2)
    mon = HealthMonitor(N, NoiseLevels(tip=SIGMA, markers=SIGMA))
    ev = None
    for k, r in enumerate(noise(rng, 6000)):
        bend = math.radians(80) * 0.5 * (1 - math.cos(2 * math.pi * k / 2000))
        haul = 1.0 if (k % 2000) < 1000 else -1.0  # bending up: cable 0 hauled in
        if k >= 4000:
            r[0, 0] += (haul > 0) * bend * 6e-4
        dL = np.array([-haul, haul, 0.0, 0.0]) * 1e-6
        e = mon.update(k * 1e-3, r, still(bend=bend, dL=dL))
        if e is not None and e["state"] == "drift":
            ev = e
    assert ev is not None, "drift not raised"
    assert mon.state == "drift"
    loc = mon.report()["location"]  # worked out again as the drift went on
    assert loc["bend_correlation"] > 0.3 and "bend" in loc["text"]
    assert loc["cable"] == 0 and "hauled" in loc["text"]


def test_pairing_interpolates_and_registration_maps_to_base() -> None:
    reg = Registration(translation=(1e-3, -2e-3, 5e-4), rotation=(0.0, 0.05, 0.02))

    def estimate(t: float, x: float) -> Estimated:
        return Estimated(t, np.array([x, 0.0, 0.04]), np.full((N, 3), x), np.zeros(N),
                         np.zeros(4), np.full(4, x), np.zeros(3), None)

    hist = [estimate(0.0, 0.0), estimate(0.001, 1e-3), estimate(0.002, 2e-3)]
    times = [e.t for e in hist]
    assert bracket(times, -0.1) is None
    assert bracket(times, 0.0015) == (1, 2)
    assert bracket(times, 0.5) == (2, 2)
    est = interpolate(hist[1], hist[2], 0.0015)
    np.testing.assert_allclose(est.tip, [1.5e-3, 0.0, 0.04])
    np.testing.assert_allclose(est.dL, np.full(4, 1e-3))
    truth_tip = np.array([1.5e-3, 0.0, 0.04])
    truth_markers = np.full((N, 3), 1.5e-3)
    truth_markers[3] = np.nan  # out of view
    r = residuals(reg.to_tracker(truth_tip), reg.to_tracker(truth_markers), est, reg)
    assert np.isnan(r[4]).all()
    np.testing.assert_allclose(np.delete(r, 4, axis=0), 0.0, atol=1e-12)
    held = interpolate(hist[2], hist[2], 0.5, hist[1])  # after every estimate: the last
    np.testing.assert_allclose(held.tip, hist[2].tip)
    np.testing.assert_allclose(held.dL, np.full(4, 1e-3))


def test_capture_ring_writes_a_spec_recording_and_stays_bounded(tmp_path) -> None:
    ring = CaptureRing(N, rows=500)
    rng = np.random.default_rng(0)
    for k in range(1200):
        mk = rng.normal(size=(N, 3))
        mk[2] = np.nan
        ring.add(k * 0.01, np.full(4, k), np.zeros(3), rng.normal(size=3), mk, None)
    ring.add(5.0, np.zeros(4), np.zeros(3), None, None, None)  # t going back: skipped
    assert len(ring) == 500
    path, rows, _, _ = ring.write(tmp_path / "cap.csv", seconds=2.0)
    assert rows == 200
    rec = read_recording(path)
    assert len(rec) == 200 and rec.T is None and rec.markers.shape == (200, N, 3)
    np.testing.assert_allclose(rec.t, np.arange(1000, 1200) * 0.01)
    np.testing.assert_allclose(rec.L[:, 0], np.arange(1000, 1200))
    assert np.isnan(rec.markers[:, 2]).all() and np.isfinite(rec.markers[:, 3]).all()
    with pytest.raises(ValueError, match="nothing to capture"):
        CaptureRing(N).write(tmp_path / "empty.csv", 1.0)


def test_k_ref_is_between_noise_and_the_design_shift() -> None:
    assert DOF < K_REF < DOF + 2.0**2


def test_status_and_health_lines_say_state_channel_and_location() -> None:
    from clients.health import health_line, parse_seconds
    from clients.status import summary_line

    rng = np.random.default_rng(4)
    mon = HealthMonitor(N, NoiseLevels(tip=SIGMA, markers=SIGMA))
    for k, r in enumerate(noise(rng, 500)):
        if k >= 300:
            r[0] += 1e-3
        mon.update(1.8e9 + k * 1e-3, r, still(F=0.1 * (k >= 300)))
    line = health_line(mon.report())
    assert line.startswith("drift on tip since ") and "× noise" in line
    assert "tip: residual" in line.splitlines()[1]
    st = {"config": {"robot": "r"}, "model": "nominal", "input": {"state": "fresh"},
          "counters": {"received": 1, "estimated": 1, "dropped": 0, "rejected": 0},
          "latency": {}, "health": mon.report()}
    assert "health: drift on tip" in summary_line(st)
    assert [parse_seconds(x) for x in ("30s", "2m", "500ms", "4")] == [30.0, 120.0, 0.5, 4.0]


def test_served_accuracy_is_the_noise_for_a_right_model_and_the_worst_window_otherwise():
    """What `hrm diagnose --model-out` states as the model's noise: the tracker noise when
    the model is the robot's (the served estimates leave only noise), and the worst 25-sample
    window × 1.2 of what a wrong model leaves; the registration maps the served estimate
    into the tracker frame first."""
    from clients.sim import trajectory
    from clients.sim_truth import measured_run
    from solver.diagnosis.noise import Noise, served_accuracy
    from solver.effects import NOMINAL, Effects
    from solver.params import RobotParams
    from solver.recording import Recording

    p = RobotParams()
    sweep = trajectory("pan", 50.0, 2.0)
    L, F = sweep.commands(p), sweep.F
    shift = Registration((2e-4, -1e-4, 3e-4), (0.0, 0.0, 1e-3))
    seen, _ = measured_run(p, L, F, {}, noise=5e-5, seed=4, registration=shift)
    rec = Recording(np.arange(len(L)) / 50.0, L, F, seen.tip, None, seen.markers)
    nu = np.array([*shift.translation, *shift.rotation])
    noise = Noise(5e-5, 5e-5, None)
    tip, markers = served_accuracy(rec, p, NOMINAL, nu, noise)
    assert tip == markers == 5e-5  # the windows stay within what the noise does
    wrong = Effects(cable_friction=0.15)
    tip_w, markers_w = served_accuracy(rec, p, wrong, nu, noise)
    assert tip_w > 3 * 5e-5 and markers_w > 2 * 5e-5
    unregistered = served_accuracy(rec, p, NOMINAL, np.zeros(6), noise)[0]
    assert unregistered > 3 * 5e-5


def test_capture_ring_is_bounded_in_bytes_for_a_long_robot() -> None:
    """A 1000-joint robot's ring keeps fewer rows, not more memory: its first row allocates
    at most CAPTURE_BYTES, and a short robot keeps the full 30 s at 1 kHz."""
    from service.capture import CAPTURE_BYTES, CAPTURE_ROWS, capture_rows

    assert capture_rows(10) == CAPTURE_ROWS
    ring = CaptureRing(1000)
    z = np.zeros(4)
    ring.add(0.0, z, np.zeros(3), np.zeros(3), np.zeros((1000, 3)), None)
    assert ring._data is not None and ring._data.nbytes <= CAPTURE_BYTES
    assert ring.rows < CAPTURE_ROWS and len(ring) == 1
