"""The Rerun logger in a process of its own (SCHED_IDLE), fed through a shared-memory ring.

Drawing a 3-D frame costs ~2 ms of Python (each Rerun call 0.07-0.25 ms), 30 times a
second; on a thread of the service that held the GIL next to the estimator and, on 2
cores, took 1 kHz latency from p50 0.37 to 0.70 ms.  Here the estimator thread only copies
a row of floats into a ring in shared memory (a few µs, never blocks, never waits for the
logger); the logger process, scheduled SCHED_IDLE so that it runs only on CPU time nobody
else wants, wakes `rate` times a second, reads the rows written since, and draws them
with `service.viz.RerunDrawer`.  A logger that falls a whole ring behind loses the oldest
rows, never the estimator's time.  It stops when told, or when the service dies.

Two smaller rings carry the tracker's measurements (`submit_measurement`, from a Zenoh
thread; each measured tip is paired here with its estimate, `TipPairing`, for the tip-error
plot) and the model health (`submit_health`).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from functools import lru_cache
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from solver.params import RobotParams

from .schema import CableCommand, MarkerObservation
from .viz import RerunDrawer, VizRow

#: rows of the estimate ring (8 s at 1 kHz), fewer for long robots (at most ~4 MiB)
RING_ROWS, RING_BYTES = 8192, 4 << 20
#: time-series rows go out in batches this often (s): each series costs one call per batch
SERIES_PERIOD = 0.2
#: the logger's nice value where SCHED_IDLE is not available
LOGGER_NICE = 10
#: how long the service waits for the logger to open its sink (s); a cold start imports rerun
START_TIMEOUT = 60.0
#: rows of the measurement and health rings (a quarter second at 1 kHz: 8 draws at 30 Hz)
SIDE_RING_ROWS = 256
#: how long a measured tip waits for the estimate of its command (s of message time)
PAIRING_WAIT = 0.5
#: the model health states (SPEC §5 `estimator/health`), by their index in the health ring
HEALTH_STATES = ("settling", "ok", "drift", "no_measurement")


class RowRing:
    """Single-producer, single-consumer ring of float64 rows in shared memory.

    The writer fills the slot of row `count`, then publishes it by raising `count`; the
    reader takes the rows since its last read and drops any the writer has lapped meanwhile.
    """

    def __init__(self, ctx: Any, rows: int, width: int) -> None:
        self.rows, self.width = rows, width
        self._data = ctx.RawArray("d", rows * width)
        self._count = ctx.RawValue("q", 0)
        self._attach()

    def _attach(self) -> None:
        self._view = np.frombuffer(self._data, dtype=np.float64).reshape(self.rows, self.width)

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "_view"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._attach()

    def slot(self) -> np.ndarray:
        """The row to fill next (a view); `commit()` publishes it."""
        return self._view[self._count.value % self.rows]

    def commit(self) -> None:
        """Publish the row filled through `slot()`."""
        self._count.value += 1

    def read(self, since: int) -> tuple[np.ndarray, int]:
        """Rows written from `since` on (a copy, oldest first) and the count to read from next."""
        end = self._count.value
        start = max(since, end - self.rows)
        idx = np.arange(start, end) % self.rows
        out = self._view[idx].copy()
        # rows the writer overwrote (or is overwriting) while they were copied are dropped
        lapped = self._count.value + 1 - self.rows
        return (out[max(0, lapped - start):], end)


class Columns:
    """Named columns of a ring row, from (name, size) pairs: the one layout that the writer
    (`VizProcess`) and the reader (`_logger_main`) share.  `at[name]` is an index for a
    scalar, a slice otherwise."""

    def __init__(self, fields: tuple[tuple[str, int], ...]) -> None:
        self.at: dict[str, int | slice] = {}
        k = 0
        for name, size in fields:
            self.at[name] = k if size == 1 else slice(k, k + size)
            k += size
        self.width = k


@lru_cache(maxsize=8)
def estimate_columns(n: int) -> Columns:
    """An estimate: seq, t (s), latency (s), residual (N·m), solve time (s), iterations,
    whether load cells came, tensions and load-cell tensions (N), command L (m), θ (rad),
    tip and markers (m)."""
    return Columns((("seq", 1), ("t", 1), ("latency", 1), ("moment_residual", 1),
                    ("solve_time", 1), ("iterations", 1), ("has_cells", 1), ("tensions", 4),
                    ("measured_tensions", 4), ("lengths", 4), ("joint_angles", n), ("tip", 3),
                    ("markers", 3 * n)))


@lru_cache(maxsize=8)
def marker_columns(n: int) -> Columns:
    """A measurement: seq, t (s), whether tip / markers came, tip and markers (m)."""
    return Columns((("seq", 1), ("t", 1), ("has_tip", 1), ("has_markers", 1), ("tip", 3),
                    ("markers", 3 * n)))


#: a health report: its estimate's seq and t (s), normalised residual, threshold, state index
HEALTH_COLUMNS = Columns((("seq", 1), ("t", 1), ("residual", 1), ("threshold", 1), ("state", 1)))


class TipPairing:
    """Pairs each measured tip with the estimate of the command sent just before it: the
    newest estimate whose message time t is not later than the measurement's (a tracker
    sample goes out after its command, as `hrm replay` sends them).  A measurement waits
    until an estimate later than itself has come, or `PAIRING_WAIT` s, so that the estimate
    of its own command, read in the same or the next draw, is not missed."""

    def __init__(self, keep: int = 1024) -> None:
        self.keep = keep
        self._est = np.empty((0, 5))  # t, seq, tip x, y, z of recent estimates, by t
        self._obs = np.empty((0, 4))  # t, tip x, y, z of measurements not yet paired

    def add_estimates(self, t: np.ndarray, seq: np.ndarray, tip: np.ndarray) -> None:
        """Estimates at command times t (m,) s with seq (m,) and estimated tips (m, 3) m."""
        est = np.vstack([self._est, np.column_stack([t, seq, tip])])[-self.keep:]
        self._est = est[np.argsort(est[:, 0], kind="stable")]

    def add_measurements(self, t: np.ndarray, tip: np.ndarray) -> None:
        """Measured tips (m, 3) m at times t (m,) s; rows with a missing (NaN) tip are skipped."""
        rows = np.column_stack([t, tip])
        self._obs = np.vstack([self._obs, rows[np.isfinite(rows).all(axis=1)]])[-self.keep:]

    def pairs(self, now: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(seq, t, |measured - estimated tip| m) of the measurements ready at wall-clock
        time `now` (s; None: all of them, at the end), at their estimates' seq and t."""
        obs, est = self._obs, self._est
        newest = est[-1, 0] if len(est) else -np.inf
        ready = np.ones(len(obs), bool) if now is None else (obs[:, 0] < newest) | (
            obs[:, 0] < now - PAIRING_WAIT)
        self._obs = obs[~ready]
        obs = obs[ready]
        k = np.searchsorted(est[:, 0], obs[:, 0], side="right") - 1
        obs, k = obs[k >= 0], k[k >= 0]
        return est[k, 1], est[k, 0], np.linalg.norm(obs[:, 1:] - est[k, 2:], axis=1)


def _frame_row(r: np.ndarray, n: int) -> VizRow:
    """The VizRow of one ring row."""
    c = estimate_columns(n).at
    return VizRow(int(r[c["seq"]]), float(r[c["t"]]), float(r[c["latency"]]),
                  float(r[c["moment_residual"]]), float(r[c["solve_time"]]),
                  int(r[c["iterations"]]), r[c["tensions"]],
                  r[c["measured_tensions"]] if r[c["has_cells"]] else None, r[c["lengths"]],
                  r[c["joint_angles"]], r[c["tip"]], r[c["markers"]].reshape(n, 3))


def _log_series(drawer: RerunDrawer, block: np.ndarray, n: int) -> None:
    """A block of ring rows as time series (the load cells' only if every row has them)."""
    if len(block):
        c = estimate_columns(n).at
        drawer.log_series(
            block[:, c["seq"]], block[:, c["t"]], block[:, c["tensions"]],
            block[:, c["measured_tensions"]] if block[:, c["has_cells"]].all() else None,
            block[:, c["moment_residual"]], block[:, c["solve_time"]], block[:, c["latency"]],
            block[:, c["iterations"]])


def _measurement(r: np.ndarray, n: int) -> MarkerObservation:
    """The MarkerObservation of one measurement row."""
    c = marker_columns(n).at
    return MarkerObservation(float(r[c["t"]]), int(r[c["seq"]]),
                             r[c["tip"]] if r[c["has_tip"]] else None,
                             r[c["markers"]].reshape(n, 3) if r[c["has_markers"]] else None)


def lower_priority() -> None:
    """Make the calling thread (and the threads it starts) run only on CPU time nobody else
    wants: SCHED_IDLE on Linux (preempted at once by any normal thread that wakes), else
    nice LOGGER_NICE."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        os.nice(LOGGER_NICE)


def _logger_main(params: RobotParams, sink: str, rate: float, app_id: str, estimates: RowRing,
                 measured: RowRing, health: RowRing, stop: Any, status: Connection) -> None:
    """The logger process: open the sink (say "ok" or why not), then draw until `stop`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the service's to handle
    lower_priority()  # before rerun starts its threads, which inherit it
    try:
        drawer = RerunDrawer(params, sink, app_id)
    except Exception as exc:  # the service re-raises it: a bad sink, a taken port
        status.send(("error", type(exc).__name__, str(exc)))
        return
    status.send(("ok",))
    n, parent = params.n_joints, multiprocessing.parent_process()
    k_rows = k_obs = k_health = 0
    ec, mc, hc = estimate_columns(n).at, marker_columns(n).at, HEALTH_COLUMNS.at

    pending: list[np.ndarray] = []  # rows not yet sent as series
    last_series = time.monotonic()
    tips = TipPairing()

    def draw(final: bool = False) -> None:
        nonlocal k_rows, k_obs, k_health, last_series
        block, k_rows = estimates.read(k_rows)
        if len(block):
            pending.append(block)
            drawer.log_frame(_frame_row(block[-1], n))
            tips.add_estimates(block[:, ec["t"]], block[:, ec["seq"]], block[:, ec["tip"]])
        if pending and (final or time.monotonic() - last_series >= SERIES_PERIOD):
            _log_series(drawer, np.concatenate(pending), n)
            pending.clear()
            last_series = time.monotonic()
        obs, k_obs = measured.read(k_obs)
        if len(obs):
            drawer.log_measurement(_measurement(obs[-1], n))
            with_tip = obs[obs[:, mc["has_tip"]] > 0]
            tips.add_measurements(with_tip[:, mc["t"]], with_tip[:, mc["tip"]])
        drawer.log_tip_errors(*tips.pairs(None if final else time.time()))
        rows, k_health = health.read(k_health)
        drawer.log_health(rows[:, hc["seq"]], rows[:, hc["t"]], rows[:, hc["residual"]],
                          rows[:, hc["threshold"]], [HEALTH_STATES[int(i)] for i in rows[:, hc["state"]]])

    while not stop.wait(1.0 / rate):
        draw()
        if parent is not None and not parent.is_alive():
            break
    draw(final=True)
    drawer.close()


class VizProcess:
    """The service's handle on its Rerun logger process: `submit` from the estimator thread,
    `submit_measurement` from a Zenoh thread, `submit_health` from the health monitor,
    `close` at shutdown (draws what is left)."""

    def __init__(self, params: RobotParams, sink: str, rate: float = 30.0, app_id: str = "hrm") -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process with Zenoh threads
        n = params.n_joints
        self._n = n
        width = estimate_columns(n).width
        self._estimates = RowRing(ctx, max(256, min(RING_ROWS, RING_BYTES // (8 * width))), width)
        self._measured = RowRing(ctx, SIDE_RING_ROWS, marker_columns(n).width)
        self._measured_lock = threading.Lock()
        self._health = RowRing(ctx, SIDE_RING_ROWS, HEALTH_COLUMNS.width)
        self._health_lock = threading.Lock()
        self._stop = ctx.Event()
        recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_logger_main, name="hrm-rerun-logger", daemon=True,
            args=(params, sink, rate, app_id, self._estimates, self._measured, self._health,
                  self._stop, send))
        self._proc.start()
        send.close()
        try:
            reply = recv.recv() if recv.poll(START_TIMEOUT) else (
                "error", "TimeoutError", f"the Rerun logger did not start in {START_TIMEOUT:g} s")
        except EOFError:  # it died before it could say why (its traceback is on stderr)
            self._proc.join(5.0)
            reply = ("error", "RuntimeError",
                     f"the Rerun logger process exited at start (exit code {self._proc.exitcode})")
        recv.close()
        if reply[0] != "ok":
            self._proc.join(5.0)
            kind, text = reply[1], reply[2]
            raise (ValueError if kind == "ValueError" else OSError if kind == "OSError"
                   else RuntimeError)(text)

    def submit(self, cmd: CableCommand, est: Any, latency: float) -> None:
        """Copy one estimate into the ring (a few µs; never blocks)."""
        c, row = estimate_columns(self._n).at, self._estimates.slot()
        has_cells = cmd.tensions is not None
        for name, value in (("seq", cmd.seq), ("t", cmd.t), ("latency", latency),
                            ("moment_residual", est.moment_residual),
                            ("solve_time", est.solve_time), ("iterations", est.iterations),
                            ("has_cells", has_cells), ("tensions", est.tensions),
                            ("measured_tensions", cmd.tensions if has_cells else 0.0),
                            ("lengths", cmd.lengths), ("joint_angles", est.joint_angles),
                            ("tip", est.tip), ("markers", est.markers.ravel())):
            row[c[name]] = value
        self._estimates.commit()

    def submit_measurement(self, obs: MarkerObservation) -> None:
        """Copy a measured tip/markers for the next frame."""
        c = marker_columns(self._n).at
        with self._measured_lock:
            row = self._measured.slot()
            for name, value in (("seq", obs.seq), ("t", obs.t), ("has_tip", obs.tip is not None),
                                ("has_markers", obs.markers is not None),
                                ("tip", 0.0 if obs.tip is None else obs.tip),
                                ("markers", 0.0 if obs.markers is None else obs.markers.ravel())):
                row[c[name]] = value
            self._measured.commit()

    def submit_health(self, seq: int, t: float, residual: float, threshold: float, state: str) -> None:
        """Copy a model-health report (SPEC §5 `estimator/health`) at an estimate's seq and
        t (s): residual / noise level, its alarm threshold, and the state, one of
        `HEALTH_STATES`; drawn on `service.viz.HEALTH_*`."""
        if state not in HEALTH_STATES:
            raise ValueError(f"unknown health state {state!r}: one of {', '.join(HEALTH_STATES)}")
        with self._health_lock:
            row = self._health.slot()
            row[:] = (seq, t, residual, threshold, HEALTH_STATES.index(state))
            self._health.commit()

    def close(self, timeout: float = 20.0) -> None:
        """Tell the logger to draw what is left, flush its sink and exit; wait for it."""
        self._stop.set()
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
