"""What the live Rerun view shows, and the sinks it goes to.

`RerunDrawer` turns estimates (`VizRow`) into Rerun entities: every row's scalars as
columns (full-rate time series at little cost) and the newest row in 3-D.  It runs in a
logger process of its own (`service.viz_process`), never on the estimator's GIL.

Entities (all lengths m, forces N, times s):

- `robot/segments`   Cylinders3D, one per segment at its frame
- `robot/backbone`   LineStrips3D base - contact points - tip
- `robot/cables`     LineStrips3D, the four cable paths, each in its own colour
  (`CABLE_COLOURS`, the colours of its tension series), thicker with more tension
- `robot/markers`, `robot/tip`, `robot/tip_trail`   estimated markers, tip and trail
- `robot/kinematic`  the paper's equal-angle shape for the same command (ghost)
- `robot/measured/markers`, `robot/measured/tip`    from `sensor/markers`, when sent
- `series/tension/{j}`, `series/measured_tension/{j}`, `series/moment_residual`,
  `series/solve_time`, `series/latency`, `series/iterations`, and `series/tip_error`
  (|measured tip - estimated tip| in the tracker's frame, when a tracker sends tips)
- `health/residual`, `health/threshold`, `health/state`: the live model health
  (`HEALTH_*`, logged through `RerunDrawer.log_health`)

Timelines: `time` (the command's message time t) and `seq` (its seq).

The layout (`live_blueprint`): the 3-D view on two thirds of the window, beside a column
of plots: the four tensions (named, in the cables' colours), latency with solve time, the
moment residual, and, once their data arrive, the load cells, the tip error and the model
health.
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
#: slack and rated-tension colours of `tension_colours` (RGB)
LOW_COLOUR = np.array([60, 120, 255])
HIGH_COLOUR = np.array([255, 60, 40])
#: cable j's colour in 3-D and in the tension plot (RGB)
CABLE_COLOURS = np.array([[230, 90, 40], [50, 120, 230], [200, 60, 200], [30, 180, 160]], dtype=np.uint8)
#: cable radius (m) at zero and at rated tension, for the 3-D view
CABLE_RADII = (1.0e-4, 4.0e-4)
#: measured tip and markers (RGB)
MEASURED_COLOUR = (0, 230, 110)
#: |measured tip - estimated tip| (m), one row per measured tip paired with its estimate
TIP_ERROR = "series/tip_error"
#: the live model health, logged by the service's health monitor through
#: `RerunDrawer.log_health`: the normalised residual (recent residual / noise level),
#: its alarm threshold (both Scalars) and the state (TextLog, SPEC §5 `estimator/health`)
HEALTH_RESIDUAL = "health/residual"
HEALTH_THRESHOLD = "health/threshold"
HEALTH_STATE = "health/state"
#: legend name and colour of the other series
SERIES_STYLES = {"series/latency": ("latency", (240, 180, 40)),
                 "series/solve_time": ("solve time", (80, 170, 240)),
                 "series/moment_residual": ("max |M_i|", (220, 220, 220)),
                 "series/iterations": ("SQP iterations", (200, 200, 200)),
                 TIP_ERROR: ("|tip error|", MEASURED_COLOUR),
                 HEALTH_RESIDUAL: ("residual / noise", (240, 180, 40)),
                 HEALTH_THRESHOLD: ("alarm threshold", (230, 60, 60))}
#: time window (s) the live plots show, up to the time cursor
PLOT_WINDOW = 10.0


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


def live_blueprint(cells: bool = False, tracker: bool = False, health: bool = False) -> Any:
    """The live view's layout: the robot in 3-D on two thirds of the window, and a column of
    plots over the last `PLOT_WINDOW` s: the estimated tensions, (when `cells`) the load
    cells' tensions, latency and solve time, moment residual, then (when `tracker`) the
    measured-vs-estimated tip error and (when `health`) the model health.  Side panels start
    collapsed; the time cursor follows the newest data."""
    import rerun.blueprint as rrb

    window = rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-PLOT_WINDOW),
                                  end=rrb.TimeRangeBoundary.cursor_relative())

    def plot(name: str, *paths: str, legend: bool = True) -> Any:
        return rrb.TimeSeriesView(name=name, contents=list(paths), time_ranges=window,
                                  plot_legend=rrb.PlotLegend(corner="LeftTop", visible=legend))

    plots, shares = [plot("cable tensions (N)", "series/tension/**")], [3.0]
    if cells:  # the cables' colours again: the tension plot's legend names them
        plots.append(plot("load cells (N), in the cables' colours", "series/measured_tension/**",
                          legend=False))
        shares.append(2.0)
    plots += [plot("latency and solve time (s)", "series/latency", "series/solve_time"),
              plot("moment residual (N·m)", "series/moment_residual")]
    shares += [2.0, 2.0]
    if tracker:
        plots.append(plot("tip error, measured - estimated (m)", TIP_ERROR))
        shares.append(2.0)
    if health:
        plots.append(rrb.Vertical(plot("model health (residual / noise)", HEALTH_RESIDUAL, HEALTH_THRESHOLD),
                                  rrb.TextLogView(name="health state", origin=HEALTH_STATE),
                                  row_shares=[3, 1]))
        shares.append(3.0)
    robot = rrb.Spatial3DView(
        name="robot: estimate, kinematic model (grey), measured (green)", origin="robot",
        eye_controls=rrb.EyeControls3D(position=(0.042, -0.062, 0.052), look_target=(0.0, 0.002, 0.03),
                                       eye_up=(0.0, 0.0, 1.0)))
    return rrb.Blueprint(rrb.Horizontal(robot, rrb.Vertical(*plots, row_shares=shares), column_shares=[2, 1]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="time", play_state="following"),
                         auto_views=False)


def cable_radii(T: np.ndarray, rated: float) -> np.ndarray:
    """Drawn cable radii (m,) m for tensions T (m,) N: `CABLE_RADII` from slack to rated,
    by the square root of T / rated (so that working tensions, a tenth of the rating,
    already show)."""
    s = np.sqrt(np.clip(np.asarray(T, dtype=float) / rated, 0.0, 1.0))
    return CABLE_RADII[0] + s * (CABLE_RADII[1] - CABLE_RADII[0])


def tension_colours(T: np.ndarray, rated: float) -> np.ndarray:
    """RGB (m, 3) uint8 from blue (slack) to red (rated tension) for tensions T (m,) N
    (the ROS markers' colours, `service.ros_types`)."""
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
    `log_series` for many at once, `log_frame` for one in 3-D, `log_measurement` and
    `log_tip_errors` for a tracker, `log_health` for the model health.  It sends the layout
    (`live_blueprint`) at start and again when a tracker or the health monitor first shows up.
    Not thread-safe and not real-time: `service.viz_process` runs it in its own process."""

    def __init__(self, params: RobotParams, sink: str, app_id: str = "hrm") -> None:
        import rerun as rr

        self._rr = rr
        self.params = params
        self.rec = open_recording(app_id, sink)
        self._trail = np.zeros((TRAIL_POINTS, 3))  # ring of the last tips, m
        self._trail_count = 0
        self._ghost: tuple[bytes, np.ndarray] | None = None  # (command, kinematic backbone)
        self._panels = {"cells": False, "tracker": False, "health": False}
        self._health_state: str | None = None
        self._log_styles()
        self.rec.send_blueprint(live_blueprint())

    def close(self) -> None:
        """Flush the sink and disconnect."""
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()

    def _show(self, panel: str) -> None:
        """Add `panel` ("cells", "tracker" or "health") to the layout the first time its data
        come."""
        if not self._panels[panel]:
            self._panels[panel] = True
            self.rec.send_blueprint(live_blueprint(**self._panels))

    def log_series(self, seq: np.ndarray, t: np.ndarray, tensions: np.ndarray,
                   measured_tensions: np.ndarray | None, moment_residual: np.ndarray,
                   solve_time: np.ndarray, latency: np.ndarray, iterations: np.ndarray) -> None:
        """m estimates' scalars as columns, one call per series: seq (m,), t (m,) s, tensions
        and load-cell tensions (m, 4) N, residual (m,) N·m, solve time and latency (m,) s."""
        cols = {f"series/tension/{j}": tensions[:, j] for j in range(4)}
        if measured_tensions is not None:
            self._show("cells")
            cols.update({f"series/measured_tension/{j}": measured_tensions[:, j] for j in range(4)})
        cols["series/moment_residual"] = moment_residual
        cols["series/solve_time"] = solve_time
        cols["series/latency"] = latency
        cols["series/iterations"] = iterations.astype(float)
        self._send_columns(seq, t, cols)

    def _send_columns(self, seq: np.ndarray, t: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        """Scalar columns at seq (m,) and t (m,) s, one call per entity path."""
        rr = self._rr
        idx = [rr.TimeColumn("seq", sequence=np.asarray(seq).astype(np.int64)),
               rr.TimeColumn("time", timestamp=t)]
        for path, values in cols.items():
            self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))

    def log_tip_errors(self, seq: np.ndarray, t: np.ndarray, error: np.ndarray) -> None:
        """|measured tip - estimated tip| (m,) m, at the seq and t of each paired estimate."""
        if len(error):
            self._send_columns(seq, t, {TIP_ERROR: error})

    def log_health(self, seq: np.ndarray, t: np.ndarray, residual: np.ndarray, threshold: np.ndarray,
                   states: list[str]) -> None:
        """m health reports at the seq (m,) and t (m,) s of their estimates: normalised
        residual and alarm threshold (m,) as columns, the state as a text line where it
        changes."""
        if not len(seq):
            return
        rr, rec = self._rr, self.rec
        self._show("health")
        self._send_columns(seq, t, {HEALTH_RESIDUAL: residual, HEALTH_THRESHOLD: threshold})
        for k, state in enumerate(states):
            if state != self._health_state:
                self._health_state = state
                self._set_time(int(seq[k]), float(t[k]))
                rec.log(HEALTH_STATE, rr.TextLog(state, level="WARN" if state == "drift" else "INFO"))

    def _set_time(self, seq: int, t: float) -> None:
        self.rec.set_time("seq", sequence=seq)
        self.rec.set_time("time", timestamp=t)

    def _log_styles(self) -> None:
        """Sizes, fixed colours and series names, once and static: a frame then sends only
        what moves (a third of the cost of each Rerun call)."""
        rr, rec, p = self._rr, self.rec, self.params
        m = p.n_joints + 1
        rec.log("robot", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("robot/segments", rr.Cylinders3D.from_fields(  # a wireframe: the cables show through
            lengths=np.full(m, p.segment_height), radii=np.full(m, 1.25 * p.hole_radius),
            colors=[170, 170, 180], fill_mode="MajorWireframe", line_radii=3e-5), static=True)
        rec.log("robot/backbone", rr.LineStrips3D.from_fields(radii=2e-4, colors=[235, 235, 235]),
                static=True)
        rec.log("robot/cables", rr.LineStrips3D.from_fields(colors=CABLE_COLOURS), static=True)
        rec.log("robot/markers", rr.Points3D.from_fields(radii=4e-4, colors=[255, 200, 0]), static=True)
        rec.log("robot/tip", rr.Points3D.from_fields(radii=6e-4, colors=[255, 255, 255]), static=True)
        rec.log("robot/tip_trail", rr.LineStrips3D.from_fields(radii=1e-4, colors=[200, 200, 200]),
                static=True)
        rec.log("robot/kinematic", rr.LineStrips3D.from_fields(
            radii=2e-4, colors=[[150, 150, 150, 90]]), static=True)
        for path in ("robot/measured/markers", "robot/measured/tip"):
            rec.log(path, rr.Points3D.from_fields(radii=5e-4, colors=MEASURED_COLOUR), static=True)
        for j, colour in enumerate(CABLE_COLOURS.astype(int)):
            rec.log(f"series/tension/{j}", rr.SeriesLines(colors=colour, names=f"cable {j}"), static=True)
            rec.log(f"series/measured_tension/{j}",
                    rr.SeriesLines(colors=colour, names=f"cable {j} load cell"), static=True)
        for path, (name, colour) in SERIES_STYLES.items():
            rec.log(path, rr.SeriesLines(colors=colour, names=name), static=True)

    def log_frame(self, row: VizRow) -> None:
        """One estimate in 3-D: segments, backbone, cables, markers, tip and trail, ghost."""
        rr, rec, p = self._rr, self.rec, self.params
        self._set_time(row.seq, row.t)
        fk = forward_kinematics(p, row.joint_angles)
        centres = fk.o_up + fk.R_up[:, :, 2] * (p.d + p.segment_height / 2 - p.rolling_radius)
        rec.log("robot/segments", rr.Cylinders3D.from_fields(
            centers=centres, quaternions=rotation_quaternions(fk.R_up)))
        rec.log("robot/backbone", rr.LineStrips3D.from_fields(strips=[backbone_points(fk)]))
        rec.log("robot/cables", rr.LineStrips3D.from_fields(
            strips=list(cable_paths(p, fk)), radii=cable_radii(row.tensions, p.cable_rated_tension)))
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
        if obs.tip is not None:
            self._show("tracker")
        self._set_time(obs.seq, obs.t)
        if obs.markers is not None:
            self.rec.log("robot/measured/markers", rr.Points3D.from_fields(positions=obs.markers))
        if obs.tip is not None:
            self.rec.log("robot/measured/tip", rr.Points3D.from_fields(positions=obs.tip[None]))
