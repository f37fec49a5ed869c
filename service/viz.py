"""What the live Rerun view shows, and the sinks it goes to.

`RerunDrawer` turns estimates (`VizRow`) into Rerun entities: every row's scalars as
columns (full-rate time series at little cost) and the newest row in 3-D.  It runs in a
logger process of its own (`service.viz_process`), never on the estimator's GIL.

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

import socket
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

import numpy as np

from solver.kinematics import Frames, forward_kinematics, is_pan, tip_quaternion
from solver.params import RobotParams
from solver.sqp import kinematic_guess

from .schema import MarkerObservation

DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_GRPC_PORT = 9876                 # rerun's defaults for `serve`
DEFAULT_WEB_PORT = 9090
TRAIL_POINTS = 300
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


def cable_paths(p: RobotParams, fk: Frames) -> np.ndarray:
    """Points of the four cable paths (4, 2n, 3) m at frames `fk`: per joint, exit from
    segment i-1 and entry into segment i.

    SPEC §3: the cable leaves segment i-1 at U_{i-1}·(hx, hy, +c) and enters segment i at
    D_i·(hx, hy, -c), with D_i = U_i·Tz(d).
    """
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


def backbone_points(fk: Frames) -> np.ndarray:
    """Backbone points base - contact points - tip (n+2, 3) m."""
    return np.vstack([fk.o_up[:1], fk.contacts, fk.tip[None]])


def rotation_quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of rotation matrices R (m, 3, 3), w >= 0 (vectorised
    `solver.kinematics.tip_quaternion`, for rotations of at most ~180°: w from the trace)."""
    w = 0.5 * np.sqrt(np.maximum(1.0 + R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2], 0.0))
    s = np.where(w > 1e-6, 0.25 / np.maximum(w, 1e-12), 0.0)
    q = np.stack([(R[:, 2, 1] - R[:, 1, 2]) * s, (R[:, 0, 2] - R[:, 2, 0]) * s,
                  (R[:, 1, 0] - R[:, 0, 1]) * s, w], axis=1)
    small = w <= 1e-6  # half-turns: fall back to the exact scalar form
    if small.any():
        q[small] = [tip_quaternion(r) for r in R[small]]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@dataclass(frozen=True)
class VizRow:
    """What one estimate shows: its command's seq and t (s), end-to-end latency (s), moment
    residual (N·m), solve time (s), iterations, tensions (4,) N and the load cells' (4,) N
    or None, the command L (4,) m, joint angles (n,) rad, tip (3,) m and markers (n, 3) m."""

    seq: int
    t: float
    latency: float
    moment_residual: float
    solve_time: float
    iterations: int
    tensions: np.ndarray
    measured_tensions: np.ndarray | None
    lengths: np.ndarray
    joint_angles: np.ndarray
    tip: np.ndarray
    markers: np.ndarray


class RerunDrawer:
    """Draws estimates into a Rerun recording (see the module docstring for the entities):
    `log_series` for many at once, `log_frame` for one in 3-D.
    Not thread-safe and not real-time: `service.viz_process` runs it in its own process."""

    def __init__(self, params: RobotParams, sink: str, app_id: str = "hrm") -> None:
        import rerun as rr

        self._rr = rr
        self.params = params
        self.rec = open_recording(app_id, sink)
        self._trail = np.zeros((TRAIL_POINTS, 3))  # ring of the last tips, m
        self._trail_count = 0
        self._ghost: tuple[bytes, np.ndarray] | None = None  # (command, kinematic backbone)
        self._log_styles()

    def close(self) -> None:
        """Flush the sink and disconnect."""
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()

    def log_series(self, seq: np.ndarray, t: np.ndarray, tensions: np.ndarray,
                   measured_tensions: np.ndarray | None, moment_residual: np.ndarray,
                   solve_time: np.ndarray, latency: np.ndarray, iterations: np.ndarray) -> None:
        """m estimates' scalars as columns, one call per series: seq (m,), t (m,) s, tensions
        and load-cell tensions (m, 4) N, residual (m,) N·m, solve time and latency (m,) s."""
        rr, rec = self._rr, self.rec
        idx = [rr.TimeColumn("seq", sequence=seq.astype(np.int64)), rr.TimeColumn("time", timestamp=t)]
        cols = {f"series/tension/{j}": tensions[:, j] for j in range(4)}
        if measured_tensions is not None:
            cols.update({f"series/measured_tension/{j}": measured_tensions[:, j] for j in range(4)})
        cols["series/moment_residual"] = moment_residual
        cols["series/solve_time"] = solve_time
        cols["series/latency"] = latency
        cols["series/iterations"] = iterations.astype(float)
        for path, values in cols.items():
            rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))

    def _set_time(self, seq: int, t: float) -> None:
        self.rec.set_time("seq", sequence=seq)
        self.rec.set_time("time", timestamp=t)

    def _log_styles(self) -> None:
        """Sizes and fixed colours, once and static: a frame then sends only what moves
        (a third of the cost of each Rerun call)."""
        rr, rec, p = self._rr, self.rec, self.params
        m = p.n_joints + 1
        rec.log("robot/segments", rr.Cylinders3D.from_fields(
            lengths=np.full(m, p.segment_height), radii=np.full(m, 1.25 * p.hole_radius),
            colors=[180, 180, 190]), static=True)
        rec.log("robot/backbone", rr.LineStrips3D.from_fields(radii=2e-4), static=True)
        rec.log("robot/cables", rr.LineStrips3D.from_fields(radii=1.5e-4), static=True)
        rec.log("robot/markers", rr.Points3D.from_fields(radii=4e-4, colors=[255, 200, 0]), static=True)
        rec.log("robot/tip", rr.Points3D.from_fields(radii=6e-4, colors=[255, 255, 255]), static=True)
        rec.log("robot/tip_trail", rr.LineStrips3D.from_fields(radii=1e-4, colors=[200, 200, 200]),
                static=True)
        rec.log("robot/kinematic", rr.LineStrips3D.from_fields(
            radii=2e-4, colors=[[150, 150, 150, 90]]), static=True)
        for path in ("robot/measured/markers", "robot/measured/tip"):
            rec.log(path, rr.Points3D.from_fields(radii=5e-4, colors=[0, 255, 120]), static=True)

    def log_frame(self, row: VizRow) -> None:
        """One estimate in 3-D: segments, backbone, cables, markers, tip and trail, ghost."""
        rr, rec, p = self._rr, self.rec, self.params
        self._set_time(row.seq, row.t)
        fk = forward_kinematics(p, row.joint_angles)
        points = backbone_points(fk)
        rated = p.cable_rated_tension
        T = row.tensions
        centres = fk.o_up + fk.R_up[:, :, 2] * (p.d + p.segment_height / 2 - p.rolling_radius)
        rec.log("robot/segments", rr.Cylinders3D.from_fields(
            centers=centres, quaternions=rotation_quaternions(fk.R_up)))
        rec.log("robot/backbone", rr.LineStrips3D.from_fields(
            strips=[points], colors=tension_colours([np.max(T)], rated)))
        rec.log("robot/cables", rr.LineStrips3D.from_fields(
            strips=list(cable_paths(p, fk)), colors=tension_colours(T, rated),
            labels=[f"T{j} {Tj:.1f} N" for j, Tj in enumerate(T)]))
        rec.log("robot/markers", rr.Points3D.from_fields(positions=row.markers))
        rec.log("robot/tip", rr.Points3D.from_fields(positions=row.tip[None]))
        self._trail[self._trail_count % TRAIL_POINTS] = row.tip
        self._trail_count += 1
        k = self._trail_count % TRAIL_POINTS
        trail = (self._trail[:self._trail_count] if self._trail_count <= TRAIL_POINTS
                 else np.concatenate([self._trail[k:], self._trail[:k]]))
        rec.log("robot/tip_trail", rr.LineStrips3D.from_fields(strips=[trail]))
        key = row.lengths.tobytes()
        if self._ghost is None or self._ghost[0] != key:  # a held command keeps its ghost
            ghost = backbone_points(forward_kinematics(p, kinematic_guess(p, row.lengths)))
            self._ghost = (key, ghost)
        rec.log("robot/kinematic", rr.LineStrips3D.from_fields(strips=[self._ghost[1]]))

    def log_measurement(self, obs: MarkerObservation) -> None:
        """Measured tip and/or markers (`sensor/markers`) at their own seq and t."""
        rr = self._rr
        self._set_time(obs.seq, obs.t)
        if obs.markers is not None:
            self.rec.log("robot/measured/markers", rr.Points3D.from_fields(positions=obs.markers))
        if obs.tip is not None:
            self.rec.log("robot/measured/tip", rr.Points3D.from_fields(positions=obs.tip[None]))
