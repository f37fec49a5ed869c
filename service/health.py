"""Live model health: measured tip and markers against the estimate, and a drift detector
with a designed false-alarm rate.  Pure: no Zenoh, no threads; the service feeds it.

Residual.  A measurement at time t_m (tracker frame) is mapped into the base frame with
the model file's registration and paired with the estimate for the inputs of that time:
the two estimates whose `input_t` bracket t_m - τ (τ the model's time delay), linearly
interpolated (`bracket`, `interpolate`).  Per channel c (the tip, each marker i = 1..n) the residual
r_c = measured - estimated (3,) m is normalised by the channel's noise σ_c (m per
coordinate, from the model file's `[measurement.noise]`, else learned during settling
as the robust σ of white noise on a slowly varying signal, `solver.robust.robust_sigma`).

Detector.  With the model right, z_c = |r_c|²/σ_c² is χ² with 3 degrees of freedom (mean
3).  A one-sided CUSUM per channel,

    S_c ← max(0, S_c + min(z_c, Z_CLIP) - K),   drift when S_c > H,

accumulates evidence of a mean shift.  K = 3 + δ²/2 with the design shift δ = 2 σ per
sample (`DESIGN_SHIFT`): a bias of δ σ makes z noncentral χ²₃(δ²), mean 3 + δ², so
larger shifts make S grow by ~δ²/2 per sample and are caught in a few samples, while
pure noise pulls S back to 0.  Z_CLIP bounds what one tracker glitch can add.  H is
the smallest threshold whose in-control average run length (ARL₀, samples to a false
alarm on noise alone) is at least `ARL0_TARGET`, computed from the χ²₃ law by the
Brook-Evans Markov chain (`cusum_arl`) and checked by simulation in tests/test_health.py.
A learned σ is inflated by `SIGMA_MARGIN` to cover its estimation error.
With 11 channels (tip + 10 markers) the union bound gives a false-alarm rate below
11 / ARL₀ per sample: ARL0_TARGET = 1e8 is < 0.4 false alarms per hour at 1 kHz.

States (SPEC §5 `estimator/health`): "no_measurement" (none yet, or none for
`NO_MEASUREMENT_TIMEOUT` s), "settling" (the first `SETTLE_SAMPLES` paired samples:
noise learned, CUSUMs held at 0), "ok", "drift" (a channel's CUSUM crossed H; it ends
when that channel's recent mean z has been below K for `RECOVER_SAMPLES` samples).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import stats

from solver.kinematics import bend_of
from solver.measurement import NoiseLevels, Registration
from solver.robust import robust_sigma

#: degrees of freedom of one channel's residual (x, y, z)
DOF = 3
#: the shift (σ per coordinate) the CUSUM is tuned to catch fastest
DESIGN_SHIFT = 2.0
#: CUSUM reference: half-way between the in-control mean of z (3) and the design shift's
K_REF = DOF + DESIGN_SHIFT**2 / 2
#: most that one sample may add to a CUSUM (a tracker glitch is one sample)
Z_CLIP = 40.0
#: the reported residual (RMS / σ per coordinate) at which z's mean is K: above it the
#: CUSUM gathers evidence of a drift (drawn as the residual's threshold in Rerun)
RESIDUAL_THRESHOLD = math.sqrt(K_REF / DOF)
#: in-control average run length per channel (samples to a false alarm on noise alone)
ARL0_TARGET = 1e8
#: the CUSUM threshold: `cusum_threshold(ARL0_TARGET)` (48.2, ARL₀ 1.0e8), rounded up;
#: a constant because the computation takes seconds (tests/test_health.py recomputes it)
H_DRIFT = 48.5
#: paired samples that learn the noise (and hold the detector) after a start or a reload
SETTLE_SAMPLES = 1000
#: paired samples that hold the detector after a start or a reload when every σ is known
SETTLE_KNOWN = 20
#: a learned σ is scaled by this: with SETTLE_SAMPLES samples its relative standard error
#: is ~2.6 %, and a σ 5 % low would cut ARL₀ from 1e8 to 1.8e7 (10 %: 3.7e6)
SIGMA_MARGIN = 1.05
#: samples with the recent mean z below K that end a drift (long: a drift that shows only
#: while a cable is hauled in must not come and go with every sweep)
RECOVER_SAMPLES = 5000
#: smoothing of the reported residual (fraction per sample)
EWMA = 0.02
#: no measurement for this long (s): state "no_measurement"
NO_MEASUREMENT_TIMEOUT = 2.0
#: paired samples kept for locating a drift
CONTEXT_SAMPLES = 2000
#: while drifting, the location is worked out again every this many samples
LOCATE_EVERY = 250
#: noise floor of a learned σ (m): a quantised tracker must not make σ zero
SIGMA_FLOOR = 1e-7


# -- the detector's statistics -------------------------------------------------------------
def cusum_arl(h: float, k: float = K_REF, shift: float = 0.0, clip: float = Z_CLIP,
              cells: int = 400) -> float:
    """Average run length of S ← max(0, S + min(z, clip) - k), alarm at S > h, from S = 0,
    for z ~ noncentral χ²₃(shift²) (shift in σ per coordinate; 0: noise only).

    Brook-Evans: S discretised into `cells` cells of [0, h] (cell midpoints), the chain's
    transient matrix P built from the CDF of the clipped increment, ARL = ((I - P)⁻¹ 1)₀.
    """
    w = h / cells
    mid = (np.arange(cells) + 0.5) * w
    law = stats.ncx2(DOF, shift**2) if shift > 0 else stats.chi2(DOF)

    def cdf(z: np.ndarray) -> np.ndarray:  # CDF of min(z, clip)
        return np.where(z >= clip, 1.0, law.cdf(np.clip(z, 0.0, None)))

    # from state i (value mid_i) to cell j: S' = mid_i + x in [j·w, (j+1)·w), to 0: S' <= 0
    edges = np.arange(cells + 1) * w
    lo = edges[None, :-1] - mid[:, None] + k
    hi = edges[None, 1:] - mid[:, None] + k
    P = cdf(hi) - cdf(lo)
    P[:, 0] = cdf(hi[:, 0])  # the cell at 0 also takes every S' <= 0
    # start at S = 0: one step from 0 first
    n = np.linalg.solve(np.eye(cells) - P, np.ones(cells))
    c0 = cdf(edges + k)
    zero_to = np.diff(c0)
    zero_to[0] = c0[1]
    return float(1.0 + zero_to @ n)


@lru_cache(maxsize=8)
def cusum_threshold(arl0: float = ARL0_TARGET, k: float = K_REF, clip: float = Z_CLIP) -> float:
    """The smallest h (to 0.1) with in-control ARL >= `arl0` (bisection on `cusum_arl`)."""
    lo, hi = 1.0, 10.0
    while cusum_arl(hi, k, 0.0, clip) < arl0:
        lo, hi = hi, 2 * hi
    while hi - lo > 0.1:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cusum_arl(mid, k, 0.0, clip) < arl0 else (lo, mid)
    return hi


class Cusum:
    """One-sided CUSUMs of clipped normalised squared residuals, one per channel."""

    def __init__(self, channels: int, h: float, k: float = K_REF, clip: float = Z_CLIP) -> None:
        self.h, self.k, self.clip = h, k, clip
        self.s = np.zeros(channels)

    def update(self, z: np.ndarray) -> np.ndarray:
        """Add one sample's z per channel (nan: channel not measured, unchanged); the
        channels now above h."""
        x = np.minimum(z, self.clip) - self.k
        np.copyto(self.s, np.maximum(0.0, self.s + x), where=~np.isnan(z))
        return self.s > self.h

    def reset(self) -> None:
        self.s[:] = 0.0


def first_alarm(z: np.ndarray, h: float, k: float = K_REF, clip: float = Z_CLIP) -> np.ndarray:
    """Offline: the first sample index at which each of many CUSUMs raises, for z of shape
    (samples, chains); -1 where none does.  Vectorised over chains, for the tests and
    `hrm bench health`."""
    s = np.zeros(z.shape[1])
    first = np.full(z.shape[1], -1)
    for i, row in enumerate(np.minimum(z, clip) - k):
        s = np.maximum(0.0, s + row)
        new = (s > h) & (first < 0)
        first[new] = i
    return first


# -- pairing measurements with estimates ---------------------------------------------------
@dataclass(frozen=True)
class Paired:
    """The estimate at a measurement's time: tip (3,), markers (n,3) m, joint angles (n,)
    rad, tensions (4,) N estimated; commands L (4,) m and their change dL over the
    bracket, tip force F (3,) N, measured tensions T (4,) N or None."""

    tip: np.ndarray
    markers: np.ndarray
    joint_angles: np.ndarray
    tensions: np.ndarray
    L: np.ndarray
    dL: np.ndarray
    F: np.ndarray
    T: np.ndarray | None


@dataclass(frozen=True)
class Estimated:
    """One estimate in the service's history: its `input_t` (s) and what it used."""

    t: float
    tip: np.ndarray
    markers: np.ndarray
    joint_angles: np.ndarray
    tensions: np.ndarray
    L: np.ndarray
    F: np.ndarray
    T: np.ndarray | None


def bracket(times: list[float], t: float) -> tuple[int, int] | None:
    """Indices (a, b) of the estimates around time `t` in increasing `times`: a = b = the
    last when `t` is after every estimate (nothing newer has been commanded), None when
    `t` is before them all."""
    if not times or t < times[0]:
        return None
    j = bisect.bisect_right(times, t)
    return (j - 1, j - 1) if j >= len(times) else (j - 1, j)


def interpolate(a: Estimated, b: Estimated, t: float, before: Estimated | None = None) -> Paired:
    """The estimate at `t` between estimates `a` and `b` (linear; `a` when they are one,
    with `before`, the one preceding it, for the command change)."""
    if a is b:
        prev = before if before is not None else a
        return Paired(a.tip, a.markers, a.joint_angles, a.tensions, a.L, a.L - prev.L, a.F, a.T)
    w = 0.0 if b.t <= a.t else min(max((t - a.t) / (b.t - a.t), 0.0), 1.0)

    def lerp(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return x + w * (y - x)

    T = a.T if b.T is None or a.T is None else lerp(a.T, b.T)
    return Paired(lerp(a.tip, b.tip), lerp(a.markers, b.markers),
                  lerp(a.joint_angles, b.joint_angles), lerp(a.tensions, b.tensions),
                  lerp(a.L, b.L), b.L - a.L, a.F if w < 0.5 else b.F, T)


def channel_names(n_markers: int) -> list[str]:
    """"tip", "marker 1" .. "marker n" (SPEC §6 numbering)."""
    return ["tip"] + [f"marker {i}" for i in range(1, n_markers + 1)]


def residuals(tip: np.ndarray | None, markers: np.ndarray | None, est: Paired,
              registration: Registration) -> np.ndarray:
    """Measured (tracker frame) - estimated (base frame) per channel, in the base frame:
    (1 + n, 3) m, nan rows for channels not measured."""
    n = est.markers.shape[0]
    r = np.full((1 + n, 3), np.nan)
    if tip is not None:
        r[0] = registration.to_base(tip) - est.tip
    if markers is not None:
        r[1:] = registration.to_base(markers) - est.markers
    return r


# -- locating a drift ----------------------------------------------------------------------
def _corr(x: np.ndarray, y: np.ndarray) -> float | None:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 10 or np.std(x[ok]) == 0 or np.std(y[ok]) == 0:
        return None
    return float(np.corrcoef(x[ok], y[ok])[0, 1])


class Context:
    """The last `CONTEXT_SAMPLES` paired samples' conditions and normalised residuals, to
    say what a drift correlates with (fixed memory)."""

    def __init__(self, channels: int, size: int = CONTEXT_SAMPLES) -> None:
        self.size = size
        self.z = np.full((size, channels), np.nan)  # normalised residual |r|/σ per channel
        self.bend = np.full(size, np.nan)
        self.direction = np.full(size, np.nan)
        self.load = np.full(size, np.nan)
        self.haul = np.full((size, 4), np.nan)  # sign of -dL: +1 hauled in, -1 paid out
        self.tension_error = np.full((size, 4), np.nan)
        self.n = 0

    def add(self, z: np.ndarray, est: Paired) -> None:
        i = self.n % self.size
        self.z[i] = np.sqrt(z)
        self.bend[i], self.direction[i] = bend_of(est.joint_angles)
        self.load[i] = math.sqrt(float(est.F @ est.F))
        self.haul[i] = -np.sign(est.dL)
        self.tension_error[i] = np.nan if est.T is None else est.T - est.tensions
        self.n += 1

    def _last(self, a: np.ndarray, m: int) -> np.ndarray:
        """The newest `m` rows of ring `a`, oldest first."""
        return a[(np.arange(self.n - m, self.n)) % self.size]

    def locate(self, channel: int, name: str, last: int | None = None) -> dict[str, Any]:
        """What the residual of `channel` correlates with over the `last` samples (at least
        100, default all kept), as numbers and a sentence."""
        m = min(self.n, self.size, max(100, last or self.size))
        z = self._last(self.z, m)[:, channel]
        bend_all, direction_all = self._last(self.bend, m), self._last(self.direction, m)
        load_all, haul_all = self._last(self.load, m), self._last(self.haul, m)
        te = self._last(self.tension_error, m)
        out: dict[str, Any] = {"channel": name, "joint": None, "cable": None}
        words = []
        bend_corr = _corr(bend_all, z)
        load_corr = _corr(load_all, z)
        out["bend_correlation"], out["load_correlation"] = bend_corr, load_corr
        if bend_corr is not None and abs(bend_corr) >= 0.3:
            words.append(f"{'grows' if bend_corr > 0 else 'shrinks'} with the bend "
                         f"(r = {bend_corr:+.2f})")
        if load_corr is not None and abs(load_corr) >= 0.3:
            words.append(f"{'grows' if load_corr > 0 else 'shrinks'} with the tip load "
                         f"(r = {load_corr:+.2f})")
        bent = bend_all > np.deg2rad(10.0)
        if bent.sum() >= 10 and np.isfinite(z[bent]).any():
            ang = direction_all[bent]
            zb = np.nan_to_num(z[bent])
            direction = float(np.rad2deg(np.arctan2((zb * np.sin(ang)).sum(), (zb * np.cos(ang)).sum())))
            out["direction_deg"] = direction
            words.append(f"largest bending towards {direction:.0f}° (0° pan, 90° tilt)")
        # hauling vs paying out, per cable: the cable whose two directions differ most
        diff = np.full(4, np.nan)
        for j in range(4):
            h = haul_all[:, j]
            hauled, paid = z[h > 0], z[h < 0]
            if np.isfinite(hauled).sum() >= 10 and np.isfinite(paid).sum() >= 10:
                diff[j] = np.nanmean(hauled) - np.nanmean(paid)
        out["hauling_minus_paying_out"] = [None if not np.isfinite(d) else float(d) for d in diff]
        if np.isfinite(diff).any():
            j = int(np.nanargmax(np.abs(diff)))
            if abs(diff[j]) >= 0.5:
                out["cable"] = j
                words.append(f"{'larger' if diff[j] > 0 else 'smaller'} while cable {j} is hauled "
                             f"in than paid out ({diff[j]:+.1f} σ): hysteresis, as friction makes")
        if np.isfinite(te).any():
            mean_te = np.nanmean(np.abs(te), axis=0)
            out["tension_error"] = [float(v) for v in mean_te]
            j = int(np.nanargmax(mean_te))
            out["cable"] = j
            words.append(f"cable {j}'s measured tension is off the estimate by {mean_te[j]:.2f} N "
                         f"on average")
        if name.startswith("marker "):
            out["joint"] = int(name.split()[1])
        text = f"{name}: residual " + ("; ".join(words) if words else "uncorrelated with bend, "
                                       "direction, load and cable motion")
        out["text"] = text
        return out


# -- the monitor ---------------------------------------------------------------------------
class HealthMonitor:
    """Per-channel residual statistics and the drift state machine (SPEC §5 health).

    Feed it paired samples with `update(t, r, est)`; it returns an event dict when the
    state changes (else None).  `report()` is the health message.
    """

    def __init__(self, n_markers: int, noise: NoiseLevels | None = None,
                 h: float = H_DRIFT, settle: int | None = None) -> None:
        self.names = channel_names(n_markers)
        c = len(self.names)
        noise = noise or NoiseLevels()
        self.known = np.array([noise.tip is not None] + [noise.markers is not None] * n_markers)
        self.sigma = np.array([noise.tip or np.nan] + [noise.markers or np.nan] * n_markers)
        self.h = h
        self.cusum = Cusum(c, self.h)
        self.context = Context(c)
        if settle is None:
            settle = SETTLE_KNOWN if self.known.all() else SETTLE_SAMPLES
        self.settle = settle
        self._settling: deque[np.ndarray] = deque(maxlen=settle)
        self.state = "no_measurement"
        self.channel: int | None = None
        self.since: float | None = None
        self.location: dict[str, Any] = {}
        self.mean_z = np.full(c, float(DOF))  # EWMA of z per channel
        self._onset = np.zeros(c, dtype=int)  # per channel: the sample where S last was 0
        self._onset_t = np.zeros(c)  # ... and its time
        self._below = 0
        self._drift_start = 0
        self.samples = 0
        self.alarms = 0
        self.last_t: float | None = None

    def restart(self, t: float) -> dict[str, Any]:
        """A new model: settle again (σ re-learned where not given); the report."""
        self._settling.clear()
        self.cusum.reset()
        self.mean_z[:] = DOF
        self._below = 0
        if self.known.all():
            self.settle = SETTLE_KNOWN
        return self._set("settling", t, None)

    def _set(self, state: str, t: float, channel: int | None) -> dict[str, Any]:
        self.state, self.since, self.channel = state, t, channel
        if state != "drift":
            self.location = {}
        return self.report()

    def update(self, t: float, r: np.ndarray, est: Paired) -> dict[str, Any] | None:
        """One paired sample at `t` (s): residuals `r` (channels, 3) m, nan rows unmeasured."""
        self.samples += 1
        self.last_t = t
        event = None
        if self.state == "no_measurement":
            event = self._set("settling", t, None)
        if self.state == "settling":
            self._settling.append(r.copy())
            if len(self._settling) < self.settle:
                return event
            self._learn()
            self._onset[:], self._onset_t[:] = self.samples, t  # the detector starts here
            event = self._set("ok", t, None)
        z = np.einsum("ij,ij->i", r, r) / self.sigma**2
        self.context.add(z, est)
        seen = ~np.isnan(z)
        self.mean_z[seen] += EWMA * (z[seen] - self.mean_z[seen])
        over = self.cusum.update(z)
        at_zero = self.cusum.s == 0.0
        self._onset[at_zero], self._onset_t[at_zero] = self.samples, t
        if self.state == "ok" and over.any():
            ch = int(np.argmax(np.where(over, self.cusum.s, -np.inf)))
            self.alarms += 1
            # since: the CUSUM's change-point estimate, the last sample its sum was 0
            self._set("drift", float(self._onset_t[ch]), ch)
            self._drift_start = int(self._onset[ch])
            self.location = self.context.locate(ch, self.names[ch], self.samples - self._drift_start)
            event = self.report()
        elif self.state == "drift":
            if (self.samples - self._drift_start) % LOCATE_EVERY == 0:
                self.location = self.context.locate(self.channel, self.names[self.channel],
                                                    self.samples - self._drift_start)
            self._below = self._below + 1 if self.mean_z[self.channel] < K_REF else 0
            if self._below >= RECOVER_SAMPLES:
                self._below = 0
                self.cusum.reset()
                event = self._set("ok", t, None)
        return event

    def _learn(self) -> None:
        """σ per channel not given by the model file: robust σ of the settling residuals."""
        R = np.stack(self._settling)  # (samples, channels, 3)
        for c in np.flatnonzero(~self.known):
            rc = R[:, c, :]
            rc = rc[np.isfinite(rc).all(axis=1)]
            if len(rc) >= 10:
                self.sigma[c] = max(SIGMA_MARGIN * robust_sigma(rc), SIGMA_FLOOR)
        self._settling.clear()

    def check_timeout(self, now: float) -> dict[str, Any] | None:
        """"no_measurement" after `NO_MEASUREMENT_TIMEOUT` s without a sample."""
        if self.last_t is not None and now - self.last_t > NO_MEASUREMENT_TIMEOUT \
                and self.state != "no_measurement":
            return self._set("no_measurement", now, None)
        return None

    def residual(self) -> float | None:
        """The recent residual / noise level (RMS per coordinate, ≈ 1 at the noise floor) of
        the drifting channel, else of the worst channel."""
        if self.state in ("no_measurement", "settling"):
            return None
        m = self.mean_z if self.channel is None else self.mean_z[[self.channel]]
        return float(math.sqrt(np.nanmax(m) / DOF))

    def report(self) -> dict[str, Any]:
        """The SPEC §5 `estimator/health` fields, plus the detector's numbers."""
        return {
            "state": self.state,
            "channel": None if self.channel is None else self.names[self.channel],
            "since": self.since, "residual": self.residual(),
            "location": dict(self.location),
            "channels": {name: (None if self.state in ("no_measurement", "settling")
                                else float(math.sqrt(m / DOF)))
                         for name, m in zip(self.names, self.mean_z, strict=True)},
            "threshold": self.h, "cusum": float(self.cusum.s.max()),
            "noise": {name: (None if not np.isfinite(s) else float(s))
                      for name, s in zip(self.names, self.sigma, strict=True)},
            "samples": self.samples, "alarms": self.alarms,
        }
