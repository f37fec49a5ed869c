"""The live health monitor's thread: measurements paired with estimates, fed to the
detector (`service.health`), the health published, captures written.

Off the estimator's hot path, and never in its way for the GIL: the estimator thread
appends a reference to each estimate to a bounded deque (`estimated`).  Measurements
arrive in a Zenoh ring (no Python on arrival); between ticks, when no command is waiting,
the estimator thread itself takes one at a time (`Service._monitor_step`: decoded,
validated, `measured`) and pairs it (`pair(1)`), so that a command never waits for the
monitor to give up the GIL, and waits at most one measurement's work (~0.1 ms) when it
arrives mid-step.  This thread wakes every `PERIOD` s: it drains what the estimator left
(while it is blocked waiting for commands, or under a flood that never lets it wait, via
`drain`), pairs the measurements whose estimates exist (an estimate of inputs at least as
new), or for which none will come (the estimator found no input waiting after the
measurement arrived, or it waited `PAIR_WAIT` s), and sends the health through the
callbacks it was given (the state changes the pairing found, the periodic report,
timeouts, captures).  Every measurement is judged (the CUSUM's false-alarm rate assumes
every sample); every buffer is fixed in size.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from solver.measurement import Measurement
from solver.sqp import Estimate

from .capture import CaptureRing
from .capture_store import CaptureStore, capture_stem
from .health import Estimated, HealthMonitor, bracket, interpolate, residuals
from .schema import MarkerObservation

#: estimates kept for pairing (0.5 s at 1 kHz)
HISTORY = 512
#: measurements waiting to be paired
INBOX = 4096
#: the thread's period (s)
PERIOD = 0.01
#: a measurement newer than every estimate waits at most this long (s) for the estimate
#: of its inputs, then pairs with the newest one
PAIR_WAIT = 0.5
#: the health is published at least this often (Hz), and at once on a change of state
HEALTH_RATE = 5.0
#: share of an automatic capture's window before the drift began
PRE_DRIFT = 0.25
#: new estimates after which the typical interval between them (for `max_gap`) is measured again
GAP_EVERY = 64


class _Times:
    """The `input_t` column of a history snapshot, as a sequence (for `bracket`'s bisection)
    without building a list of it."""

    __slots__ = ("_snap",)

    def __init__(self, snap: tuple) -> None:
        self._snap = snap

    def __len__(self) -> int:
        return len(self._snap)

    def __getitem__(self, i: int) -> float:
        return self._snap[i][0]


class LiveHealth:
    """Pairs measurements with estimates in a thread of its own; see the module doc.

    `publish(report)` sends the health message, `error(text)` one message on `errors`,
    `show(seq, t, report)` (optional) draws it at the newest judged estimate's seq and
    measurement time t; `drain()` (optional), called by the thread every period, feeds
    `measured` with what arrived and nobody took yet.
    """

    def __init__(self, n_joints: int, measurement: Measurement, time_delay: float,
                 publish: Callable[[dict[str, Any]], None], error: Callable[[str], None],
                 captures: CaptureStore, capture_seconds: float, capture_on_drift: bool,
                 show: Callable[[int, float, dict[str, Any]], None] | None = None,
                 drain: Callable[[], object] | None = None) -> None:
        self.n = n_joints
        self._publish, self._error, self._show, self._drain = publish, error, show, drain
        self._events: deque[dict[str, Any]] = deque(maxlen=1024)  # judged, not yet sent
        self._count = 0  # estimates appended
        self._gap: tuple[int, float] = (-GAP_EVERY, np.inf)  # (at _count, max_gap)
        self._shown: tuple[int, float] | None = None  # (estimate seq, t) last judged
        self.store, self.capture_seconds = captures, capture_seconds
        self._capture_lock = threading.Lock()  # one capture written (and pruned) at a time
        self.capture_on_drift = capture_on_drift
        self._history: deque[tuple] = deque(maxlen=HISTORY)
        #: monotonic time the estimator last found no command waiting (set by its thread)
        self.idle_at = 0.0
        self._inbox: deque[tuple[float, MarkerObservation]] = deque(maxlen=INBOX)
        self.inbox_dropped = 0
        self.unconverged = 0  # measurements paired with a not converged estimate: not judged
        self.gaps = 0  # measurements between estimates too far apart: not judged
        self.ring = CaptureRing(n_joints)
        self._lock = threading.Lock()  # guards the detector and the model's measurement
        self._set_model(measurement, time_delay)
        self.detector = HealthMonitor(n_joints, measurement.noise)
        self.captures: list[dict[str, Any]] = []
        self._auto_capture_at: float | None = None  # the measurement time to capture at
        self._last_publish = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="health", daemon=True)

    def _set_model(self, measurement: Measurement, time_delay: float) -> None:
        self.registration = measurement.registration
        self.time_delay = time_delay

    def start(self) -> LiveHealth:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    # -- fed by other threads (cheap) ---------------------------------------------------------
    def estimated(self, input_t: float, est: Estimate, L: np.ndarray, F: np.ndarray,
                  frame: str, T: np.ndarray | None, seq: int) -> None:
        """The estimator thread's one call per tick: a reference appended, nothing computed
        (`seq`: the estimate's seq on estimate/shape)."""
        self._history.append((input_t, est, L, F, frame, T, seq))
        self._count += 1

    @property
    def waiting(self) -> bool:
        """True while measurements wait to be paired."""
        return bool(self._inbox)

    def measured(self, obs: MarkerObservation) -> None:
        """A validated measurement."""
        if len(self._inbox) == INBOX:
            self.inbox_dropped += 1
        self._inbox.append((time.monotonic(), obs))

    def new_model(self, measurement: Measurement, time_delay: float) -> None:
        """A reloaded model: its registration and noise, and the detector settles again."""
        with self._lock:
            self._set_model(measurement, time_delay)
            noise = measurement.noise
            d = self.detector
            for c, known in enumerate([noise.tip] + [noise.markers] * self.n):
                if known is not None:
                    d.sigma[c], d.known[c] = known, True
            event = d.restart(d.last_t or time.time())
        self._send(event)

    # -- the thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(PERIOD):
            if self._drain is not None:
                self._drain()
            self.process()

    def process(self) -> None:
        """Pair and judge every measurement that can be paired now; publish; capture."""
        self.pair()
        now = time.monotonic()
        with self._lock:
            timeout = self.detector.check_timeout(time.time())
        events = [self._events.popleft() for _ in range(len(self._events))]
        if timeout is not None:
            events.append(timeout)
        for event in events:
            self._send(event)
            if event["state"] == "drift":
                self._on_drift(event)
        if not events and now - self._last_publish >= 1.0 / HEALTH_RATE:
            with self._lock:  # built only when it is due (every 1/HEALTH_RATE s)
                report = self.detector.report()
            self._send(report)
        if self._auto_capture_at is not None and self.detector.last_t is not None \
                and self.detector.last_t >= self._auto_capture_at:
            self._auto_capture_at = None
            self.capture(self.capture_seconds, reason="drift")

    def pair(self, budget: int | None = None, wait: bool = True) -> int:
        """Pair and judge up to `budget` (None: all) of the measurements that can be paired
        now, oldest first; the state changes found are queued for the thread to send.  With
        `wait` False (the estimator thread) it gives up at once if the thread holds the
        detector.  Returns how many measurements it took off the inbox."""
        if not self._inbox or not self._lock.acquire(blocking=wait):
            return 0
        try:
            return self._pair(budget)
        finally:
            self._lock.release()

    def _max_gap(self, snap: tuple) -> float:
        """1.5 × the median interval between the estimates (measured again every GAP_EVERY
        estimates): estimates further apart bracket conflated commands, too coarse to judge."""
        at, gap = self._gap
        if self._count - at >= GAP_EVERY or len(snap) <= GAP_EVERY:
            times = np.fromiter((h[0] for h in snap), float, len(snap))
            gap = 1.5 * float(np.median(np.diff(times))) if len(times) > 2 else np.inf
            self._gap = (self._count, gap)
        return gap

    def _pair(self, budget: int | None) -> int:
        # idle first, then the history: an estimate appended before the estimator went idle
        # is then in the snapshot (the other order could pair with a stale estimate)
        idle_at = self.idle_at
        snap = tuple(self._history)  # one C-level copy: the estimator may append meanwhile
        times = _Times(snap)
        max_gap = self._max_gap(snap)
        now = time.monotonic()
        taken = 0
        while self._inbox and (budget is None or taken < budget):
            arrived, obs = self._inbox[0]
            t = obs.t - self.time_delay
            if (not snap or t > times[-1]) and idle_at <= arrived and now - arrived < PAIR_WAIT:
                break  # the estimate of its inputs may still come
            self._inbox.popleft()
            taken += 1
            idx = bracket(times, t)  # type: ignore[arg-type]  # any sequence bisects
            if idx is None:
                continue  # before every estimate kept: too old to judge
            a, b = idx
            if times[b] - times[a] > max_gap:
                self.gaps += 1  # between estimates of conflated commands: interpolation
                continue  # error, not the model's, and no command to capture
            est = interpolate(self._entry(snap[a]), self._entry(snap[b]), t,
                              self._entry(snap[a - 1]) if a == b and a > 0 else None)
            self.ring.add(obs.t, est.L, est.F, obs.tip, obs.markers, est.T)
            if snap[a][1].status != "ok" or snap[b][1].status != "ok":
                self.unconverged += 1  # the solver's lag behind a step, not the model's
                continue
            r = residuals(obs.tip, obs.markers, est, self.registration)
            event = self.detector.update(obs.t, r, est)
            self._shown = (snap[b][6], obs.t)
            if event is not None:
                self._events.append(event)
        return taken

    @staticmethod
    def _entry(h: tuple) -> Estimated:
        input_t, est, L, F, frame, T, _ = h
        F_base = est.tip_rotation @ F if frame == "tip" else F
        return Estimated(input_t, est.tip, est.markers, est.joint_angles, est.tensions, L,
                         F_base, T)

    def _send(self, report: dict[str, Any]) -> None:
        self._last_publish = time.monotonic()
        self._publish(report)
        if self._show is not None and self._shown is not None:
            self._show(*self._shown, report)

    def _on_drift(self, event: dict[str, Any]) -> None:
        loc = event["location"]
        self._error(f"model drift on {event['channel']} since t = {event['since']:.3f}: "
                    f"residual {event['residual']:.1f} × noise; {loc.get('text', '')}")
        if self.capture_on_drift:
            self._auto_capture_at = event["since"] + (1.0 - PRE_DRIFT) * self.capture_seconds

    # -- capture ------------------------------------------------------------------------------
    def capture(self, seconds: float, name: str | None = None,
                reason: str = "request") -> dict[str, Any]:
        """Write the last `seconds` of paired measurements as a SPEC §6 CSV in the capture
        directory (file `capture-NAME.csv`, or a time stamp and the reason, never one that
        exists); what was written (path, rows, t0, t1, reason, the old captures deleted to
        stay within the bounds).  ValueError when there is nothing to write or the name is
        not a plain file name."""
        if not seconds > 0:
            raise ValueError(f"capture seconds must be positive, got {seconds!r}")
        if name is not None:
            capture_stem(name)  # refused before any file is made
        with self._capture_lock:
            made: list[Path] = []

            def new_file() -> Path:
                made.append(self.store.new_file(name, reason))
                return made[-1]

            try:
                out, rows, t0, t1 = self.ring.write(new_file, seconds)
            except BaseException:
                for path in made:  # a file begun and not finished
                    path.unlink(missing_ok=True)
                raise
            removed = self.store.prune(out)
        info = {"path": str(out.resolve()), "rows": rows, "t0": t0, "t1": t1,
                "seconds": seconds, "reason": reason, "deleted": [p.name for p in removed]}
        self.captures.append(info)
        del self.captures[:-20]
        return info

    def status(self) -> dict[str, Any]:
        """The health report plus the monitor's own counters."""
        with self._lock:
            rep = self.detector.report()
        rep["captures"] = list(self.captures)
        rep["capture_store"] = self.store.describe()
        rep["inbox_dropped"] = self.inbox_dropped
        rep["unconverged"] = self.unconverged
        rep["gaps"] = self.gaps
        return rep
