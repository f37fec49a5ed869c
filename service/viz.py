"""Live Rerun visualisation of the estimates, off the estimation path.

The estimator thread only appends a tuple to a bounded deque (O(1), never blocks;
when the logger falls behind the oldest rows are lost, never the estimator's time).
The logger thread wakes `rate` times a second, sends every queued row's scalars as
columns (full-rate time series at little cost) and draws the newest one in 3-D.  It
builds and sends each entity only while the estimator is between ticks (`idle`, cleared
by the service while it estimates): both are Python threads, and a logger holding the
GIL mid-tick would slow every tick it overlaps (each Rerun call holds it for ~0.2 ms).

Entities (all lengths m, forces N, times s):

- `robot/segments`   Cylinders3D, one per segment at its frame
- `robot/backbone`   LineStrips3D base - contact points - tip, coloured by max tension
- `robot/cables`     LineStrips3D, the four cable paths, each coloured by its tension
- `robot/markers`, `robot/tip`, `robot/tip_trail`   estimated markers, tip and trail
- `robot/kinematic`  the paper's equal-angle shape for the same command (ghost)
- `robot/measured/markers`, `robot/measured/tip`    from `sensor/markers`, when sent
- `series/tension/{j}`, `series/measured_tension/{j}`, `series/moment_residual`,
  `series/solve_time`, `series/latency`, `series/iterations`

Timelines: `time` (the command's message time t) and `seq` (its seq).
"""

from __future__ import annotations

import collections
import socket
import threading
from typing import Any
from urllib.parse import quote

import numpy as np

from solver.kinematics import forward_kinematics, is_pan, tip_quaternion
from solver.params import RobotParams
from solver.sqp import kinematic_guess

from .schema import CableCommand, MarkerObservation

DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_GRPC_PORT = 9876                 # rerun's defaults for `serve`
DEFAULT_WEB_PORT = 9090
TRAIL_POINTS = 300
#: longest wait (s) for the estimator to be between ticks before an entity is logged anyway
IDLE_WAIT = 0.05
LOW_COLOUR = np.array([60, 120, 255])
HIGH_COLOUR = np.array([255, 60, 40])


def open_recording(app_id: str, sink: str) -> Any:
    """A rerun RecordingStream writing to `sink`.

    FILE.rrd, spawn, connect[=URL], or serve[=GRPC_PORT[,WEB_PORT]]: a gRPC server (rerun
    binds it on all interfaces, default port 9876) plus the web viewer over HTTP (default
    9090). Ports are ints in 1-65535.
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    if sink.endswith(".rrd"):
        rec.save(sink)
    elif sink == "spawn":
        rec.spawn()
    elif sink == "connect" or sink.startswith("connect="):
        rec.connect_grpc(sink.partition("=")[2] or DEFAULT_VIEWER_URL)
    elif sink == "serve" or sink.startswith("serve="):
        grpc_port, web_port = serve_ports(sink)
        check_port_free(grpc_port)     # rerun only logs an error when the gRPC port is taken
        url = rec.serve_grpc(grpc_port=grpc_port)
        rr.serve_web_viewer(web_port=web_port, connect_to=url, open_browser=False)
        print(f"rerun: web viewer serving {url}", flush=True)
        print(f"rerun: open http://127.0.0.1:{web_port}/?url={quote(url, safe=':/')}", flush=True)
    else:
        raise ValueError(f"unknown Rerun sink {sink!r}: use FILE.rrd, spawn, connect[=URL], "
                         "serve[=GRPC_PORT[,WEB_PORT]] or off")
    return rec


def serve_ports(sink: str) -> tuple[int, int]:
    """(gRPC port, web viewer port) of a `serve[=GRPC_PORT[,WEB_PORT]]` sink."""
    spec = sink.partition("=")[2]
    parts = spec.split(",") if spec else []
    try:
        ports = [int(x) for x in parts]
    except ValueError:
        ports = []
    if len(parts) > 2 or len(ports) != len(parts) or not all(0 < x < 65536 for x in ports):
        raise ValueError(f"bad Rerun sink {sink!r}: use serve, serve=GRPC_PORT or "
                         "serve=GRPC_PORT,WEB_PORT (ports 1-65535)")
    defaults = [DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT]
    grpc_port, web_port = ports + defaults[len(ports):]
    return grpc_port, web_port


def check_port_free(port: int) -> None:
    """Raise OSError when TCP `port` cannot be bound on all interfaces (as rerun binds it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError as e:
            raise OSError(e.errno, f"Rerun gRPC port {port} is not free: {e.strerror}") from e


def tension_colours(T: np.ndarray, rated: float) -> np.ndarray:
    """RGB (m, 3) uint8 from blue (slack) to red (rated tension) for tensions T (m,) N."""
    s = np.clip(np.asarray(T, dtype=float) / rated, 0.0, 1.0)[:, None]
    return ((1 - s) * LOW_COLOUR + s * HIGH_COLOUR).astype(np.uint8)


def cable_paths(p: RobotParams, theta: np.ndarray) -> np.ndarray:
    """Points of the four cable paths (4, 2n, 3) m: per joint, exit from i-1 and entry to i.

    SPEC §3: the cable leaves segment i-1 at U_{i-1}·(hx, hy, +c) and enters segment i at
    D_i·(hx, hy, -c), with D_i = U_i·Tz(d).
    """
    fk = forward_kinematics(p, theta)
    n = p.n_joints
    hx, hy = p.holes[:, 0], p.holes[:, 1]
    pp = np.where(is_pan(n)[:, None], hy[None, :], hx[None, :])      # (n, 4)
    c = np.sqrt(p.rolling_radius**2 - pp**2)
    local_out = np.stack([np.broadcast_to(hx, (n, 4)), np.broadcast_to(hy, (n, 4)), c], -1)
    local_in = local_out * np.array([1.0, 1.0, -1.0]) + np.array([0.0, 0.0, p.d])
    R, o = fk.R_up, fk.o_up
    exits = np.einsum("iab,ijb->jia", R[:-1], local_out) + o[:-1][None]
    entries = np.einsum("iab,ijb->jia", R[1:], local_in) + o[1:][None]
    return np.stack([exits, entries], axis=2).reshape(4, 2 * n, 3)


def backbone(p: RobotParams, theta: np.ndarray) -> tuple[np.ndarray, Any]:
    """Backbone points base - contact points - tip (n+2, 3) m, and the frames."""
    fk = forward_kinematics(p, theta)
    return np.vstack([fk.o_up[:1], fk.contacts, fk.tip[None]]), fk


class VizLogger:
    """Streams estimates to Rerun from its own thread, at most `rate` 3-D frames per second."""

    def __init__(self, params: RobotParams, sink: str, rate: float = 60.0,
                 app_id: str = "hrm", queue: int = 8192) -> None:
        import rerun as rr

        self._rr = rr
        self.params = params
        self.period = 1.0 / rate
        self.rec = open_recording(app_id, sink)
        self._rows: collections.deque = collections.deque(maxlen=queue)
        self._measured: MarkerObservation | None = None
        self._trail: collections.deque = collections.deque(maxlen=TRAIL_POINTS)
        #: set while the estimator is between ticks; the service clears it during a tick
        self.idle = threading.Event()
        self.idle.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rerun-logger", daemon=True)
        self._thread.start()

    # -- called from the estimator / Zenoh threads: O(1), never blocks ----------------------
    def submit(self, cmd: CableCommand, F: np.ndarray, est: Any, latency: float) -> None:
        """Queue one estimate (dropping the oldest queued one if the logger lags)."""
        self._rows.append((cmd, F, est, latency))

    def submit_measurement(self, obs: MarkerObservation) -> None:
        """Keep the newest measured tip/markers for the next frame."""
        self._measured = obs

    def close(self) -> None:
        """Log what is queued, stop the thread and flush the sink."""
        self._stop.set()
        self._thread.join(timeout=10.0)
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()

    # -- logger thread -------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._flush_rows()
        self._flush_rows()

    def _flush_rows(self) -> None:
        rows = []
        while self._rows:
            rows.append(self._rows.popleft())
        if rows:
            self._log_series(rows)
            self._log_frame(*rows[-1])
        obs, self._measured = self._measured, None
        if obs is not None:
            self._log_measurement(obs)

    def _log_series(self, rows: list[tuple]) -> None:
        rr, rec = self._rr, self.rec
        seq = np.array([r[0].seq for r in rows])
        t = np.array([r[0].t for r in rows])
        idx = [rr.TimeColumn("seq", sequence=seq), rr.TimeColumn("time", timestamp=t)]
        T = np.array([r[2].tensions for r in rows])
        cols = {f"series/tension/{j}": T[:, j] for j in range(4)}
        measured = [r for r in rows if r[0].tensions is not None]
        if len(measured) == len(rows):
            Tm = np.array([r[0].tensions for r in rows])
            cols.update({f"series/measured_tension/{j}": Tm[:, j] for j in range(4)})
        cols["series/moment_residual"] = np.array([r[2].moment_residual for r in rows])
        cols["series/solve_time"] = np.array([r[2].solve_time for r in rows])
        cols["series/latency"] = np.array([r[3] for r in rows])
        cols["series/iterations"] = np.array([r[2].iterations for r in rows], dtype=float)
        for path, values in cols.items():
            self.idle.wait(IDLE_WAIT)
            rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))

    def _log(self, path: str, make: Any) -> None:
        """Build (`make()`) and log one entity while the estimator is between ticks, or after
        IDLE_WAIT s of a busy estimator."""
        self.idle.wait(IDLE_WAIT)
        self.rec.log(path, make())

    def _set_time(self, seq: int, t: float) -> None:
        self.rec.set_time("seq", sequence=seq)
        self.rec.set_time("time", timestamp=t)

    def _log_frame(self, cmd: CableCommand, F: np.ndarray, est: Any, latency: float) -> None:
        rr, p = self._rr, self.params
        self._set_time(cmd.seq, cmd.t)
        theta = est.joint_angles
        points, fk = backbone(p, theta)
        rated = p.cable_rated_tension
        centres = fk.o_up + fk.R_up[:, :, 2] * (p.d + p.segment_height / 2 - p.rolling_radius)
        self._log("robot/segments", lambda: rr.Cylinders3D(
            lengths=np.full(p.n_joints + 1, p.segment_height),
            radii=np.full(p.n_joints + 1, 1.25 * p.hole_radius), centers=centres,
            quaternions=np.array([tip_quaternion(R) for R in fk.R_up]), colors=[180, 180, 190]))
        self._log("robot/backbone", lambda: rr.LineStrips3D(
            [points], colors=tension_colours([np.max(est.tensions)], rated), radii=2e-4))
        self._log("robot/cables", lambda: rr.LineStrips3D(
            list(cable_paths(p, theta)), colors=tension_colours(est.tensions, rated),
            radii=1.5e-4, labels=[f"T{j} {T:.1f} N" for j, T in enumerate(est.tensions)]))
        self._log("robot/markers", lambda: rr.Points3D(est.markers, radii=4e-4, colors=[255, 200, 0]))
        self._log("robot/tip", lambda: rr.Points3D(est.tip[None], radii=6e-4, colors=[255, 255, 255]))
        self._trail.append(est.tip)
        self._log("robot/tip_trail", lambda: rr.LineStrips3D(
            [np.array(self._trail)], radii=1e-4, colors=[200, 200, 200]))
        self._log("robot/kinematic", lambda: rr.LineStrips3D(
            [backbone(p, kinematic_guess(p, cmd.lengths))[0]], radii=2e-4,
            colors=[[150, 150, 150, 90]]))

    def _log_measurement(self, obs: MarkerObservation) -> None:
        rr = self._rr
        self._set_time(obs.seq, obs.t)
        if obs.markers is not None:
            self._log("robot/measured/markers",
                      lambda: rr.Points3D(obs.markers, radii=5e-4, colors=[0, 255, 120]))
        if obs.tip is not None:
            self._log("robot/measured/tip",
                      lambda: rr.Points3D(obs.tip[None], radii=7e-4, colors=[0, 255, 120]))
