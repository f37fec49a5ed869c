"""The Rerun logger in a process of its own (SCHED_IDLE), fed through a shared-memory ring.

Drawing a 3-D frame costs ~2 ms of Python (each Rerun call 0.07-0.25 ms), 30 times a
second; on a thread of the service that held the GIL next to the estimator and, on 2
cores, took 1 kHz latency from p50 0.37 to 0.70 ms.  Here the estimator thread only copies
a row of floats into a ring in shared memory (a few µs, never blocks, never waits for the
logger); the logger process, scheduled SCHED_IDLE so that it runs only on CPU time nobody
else wants, wakes `rate` times a second, reads the rows written since, and draws them
with `service.viz.RerunDrawer`.  A logger that falls a whole ring behind loses the oldest
rows, never the estimator's time.  It stops when told, or when the service dies.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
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


def _row_width(n: int) -> int:
    # seq, t, latency, residual, solve time, iterations, has load cells | T, T_meas, L | θ, tip, markers
    return 7 + 12 + n + 3 + 3 * n


def _marker_width(n: int) -> int:
    return 4 + 3 + 3 * n  # seq, t, has tip, has markers | tip | markers


def _frame_row(r: np.ndarray, n: int) -> VizRow:
    """The VizRow of one ring row."""
    return VizRow(int(r[0]), float(r[1]), float(r[2]), float(r[3]), float(r[4]), int(r[5]),
                  r[7:11], r[11:15] if r[6] else None, r[15:19], r[19:19 + n], r[19 + n:22 + n],
                  r[22 + n:].reshape(n, 3))


def _log_series(drawer: RerunDrawer, block: np.ndarray) -> None:
    """A block of ring rows as time series (the load cells' only if every row has them)."""
    if len(block):
        drawer.log_series(block[:, 0], block[:, 1], block[:, 7:11],
                          block[:, 11:15] if block[:, 6].all() else None,
                          block[:, 3], block[:, 4], block[:, 2], block[:, 5])


def lower_priority() -> None:
    """Make the calling thread (and the threads it starts) run only on CPU time nobody else
    wants: SCHED_IDLE on Linux (preempted at once by any normal thread that wakes), else
    nice LOGGER_NICE."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        os.nice(LOGGER_NICE)


def _logger_main(params: RobotParams, sink: str, rate: float, app_id: str, estimates: RowRing,
                 measured: RowRing, stop: Any, status: Connection) -> None:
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
    k_rows = k_obs = 0

    pending: list[np.ndarray] = []  # rows not yet sent as series
    last_series = time.monotonic()

    def draw(final: bool = False) -> None:
        nonlocal k_rows, k_obs, last_series
        block, k_rows = estimates.read(k_rows)
        if len(block):
            pending.append(block)
            drawer.log_frame(_frame_row(block[-1], n))
        if pending and (final or time.monotonic() - last_series >= SERIES_PERIOD):
            _log_series(drawer, np.concatenate(pending))
            pending.clear()
            last_series = time.monotonic()
        obs, k_obs = measured.read(k_obs)
        if len(obs):
            r = obs[-1]
            drawer.log_measurement(MarkerObservation(
                float(r[1]), int(r[0]), r[4:7] if r[2] else None,
                r[7:].reshape(n, 3) if r[3] else None))

    while not stop.wait(1.0 / rate):
        draw()
        if parent is not None and not parent.is_alive():
            break
    draw(final=True)
    drawer.close()


class VizProcess:
    """The service's handle on its Rerun logger process: `submit` from the estimator thread,
    `submit_measurement` from a Zenoh thread, `close` at shutdown (draws what is left)."""

    def __init__(self, params: RobotParams, sink: str, rate: float = 30.0, app_id: str = "hrm") -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process with Zenoh threads
        n = params.n_joints
        self._n = n
        width = _row_width(n)
        self._estimates = RowRing(ctx, max(256, min(RING_ROWS, RING_BYTES // (8 * width))), width)
        self._measured = RowRing(ctx, 16, _marker_width(n))
        self._measured_lock = threading.Lock()
        self._stop = ctx.Event()
        recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_logger_main, name="hrm-rerun-logger", daemon=True,
            args=(params, sink, rate, app_id, self._estimates, self._measured, self._stop, send))
        self._proc.start()
        send.close()
        reply = recv.recv() if recv.poll(START_TIMEOUT) else ("error", "TimeoutError",
                                                               "the Rerun logger did not start")
        recv.close()
        if reply[0] != "ok":
            self._proc.join(5.0)
            kind, text = reply[1], reply[2]
            raise (ValueError if kind == "ValueError" else OSError if kind == "OSError"
                   else RuntimeError)(text)

    def submit(self, cmd: CableCommand, est: Any, latency: float) -> None:
        """Copy one estimate into the ring (a few µs; never blocks)."""
        n, row = self._n, self._estimates.slot()
        has_cells = cmd.tensions is not None
        row[:7] = (cmd.seq, cmd.t, latency, est.moment_residual, est.solve_time, est.iterations,
                   has_cells)
        row[7:11] = est.tensions
        row[11:15] = cmd.tensions if has_cells else 0.0
        row[15:19] = cmd.lengths
        row[19:19 + n] = est.joint_angles
        row[19 + n:22 + n] = est.tip
        row[22 + n:] = est.markers.ravel()
        self._estimates.commit()

    def submit_measurement(self, obs: MarkerObservation) -> None:
        """Copy a measured tip/markers for the next frame."""
        with self._measured_lock:
            row = self._measured.slot()
            row[:4] = (obs.seq, obs.t, obs.tip is not None, obs.markers is not None)
            row[4:7] = obs.tip if obs.tip is not None else 0.0
            row[7:] = obs.markers.ravel() if obs.markers is not None else 0.0
            self._measured.commit()

    def close(self, timeout: float = 20.0) -> None:
        """Tell the logger to draw what is left, flush its sink and exit; wait for it."""
        self._stop.set()
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
