"""The service's Rerun stream, read back with rerun's own reader: from an .rrd file, from a
gRPC server the service connects to (`connect=URL`) and from the gRPC server the service
hosts (`serve`), whose web viewer is checked over HTTP.

`spawn` is not tested: it starts the desktop viewer, which needs a display.
"""

from __future__ import annotations

import math
import multiprocessing
import re
import socket
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import free_port
from rrd import column, read_entities, read_layouts, wait_entities

from clients.diagnose_plots import write_rerun
from clients.sim import RobotPublisher
from service.viz import (
    CABLE_COLOURS,
    HEALTH_RESIDUAL,
    HEALTH_STATE,
    HEALTH_THRESHOLD,
    TIP_ERROR,
    RerunDrawer,
    rotation_quaternions,
    serve_ports,
)
from service.viz_process import PAIRING_WAIT, RowRing, TipPairing, VizProcess
from solver.cables import cable_lengths
from solver.diagnosis.pipeline import diagnose as run_diagnose
from solver.generate import paper_protocol, simulate, truth_from_effects
from solver.kinematics import forward_kinematics, kinematic_angles, tip_quaternion
from solver.params import RobotParams
from solver.recording import Recording

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
ENTITIES = ("/robot/segments", "/robot/backbone", "/robot/cables", "/robot/markers",
            "/robot/tip", "/robot/tip_trail", "/robot/kinematic", "/robot/measured/markers",
            "/robot/measured/tip", "/series/tension/0", "/series/tension/3",
            "/series/measured_tension/0", "/series/moment_residual", "/series/solve_time",
            "/series/latency", "/series/iterations")


def drive(c: Any, n: int) -> list[dict]:
    """Publish `n` commands (force, lengths with tensions, markers every 10th), the shapes."""
    pub = RobotPublisher(c.session, "test")
    time.sleep(0.2)
    shapes = []
    for k in range(n):
        pub.force(np.array([0.0, -0.01 * k, 0.0]), only_changes=False)
        pub.lengths(cable_lengths(P, kinematic_angles(P, math.radians(2 * k), 0.0)),
                    T=np.full(4, 5.0))
        shapes.append(c.next_shape())
        if k % 10 == 0:
            pub.markers(np.array(shapes[-1]["tip_position"]), np.array(shapes[-1]["markers"]))
        time.sleep(0.02)
    return shapes


def check_stream(ent: dict[str, list], shapes: list[dict]) -> None:
    """Every entity logged, every estimate in the series, the last estimate drawn in 3-D."""
    for path in ENTITIES:
        assert path in ent, path
    n = len(shapes)
    # the time series keep every estimate, with the values that were published
    t0 = [v[0] for v in column(ent["/series/tension/0"], "Scalars:scalars")]
    seq = column(ent["/series/tension/0"], "seq")
    assert seq == list(range(n))
    np.testing.assert_allclose(t0, [s["tensions"][0] for s in shapes], rtol=1e-12)
    solve = [v[0] for v in column(ent["/series/solve_time"], "Scalars:scalars")]
    assert column(ent["/series/solve_time"], "seq") == list(range(n))
    np.testing.assert_allclose(solve, [s["solve_time"] for s in shapes], rtol=1e-12)
    # the last 3-D frame is the last estimate: its tip and its ten markers
    tips = column(ent["/robot/tip"], "Points3D:positions")
    np.testing.assert_allclose(tips[-1][0], shapes[-1]["tip_position"], atol=1e-6)
    markers = column(ent["/robot/markers"], "Points3D:positions")
    assert len(markers[-1]) == P.n_joints
    backbone = column(ent["/robot/backbone"], "LineStrips3D:strips")
    assert len(backbone[-1]) == 1 and len(backbone[-1][0]) == P.n_joints + 2
    cables = column(ent["/robot/cables"], "LineStrips3D:strips")
    assert len(cables[-1]) == 4 and len(cables[-1][0]) == 2 * P.n_joints
    segments = column(ent["/robot/segments"], "Cylinders3D:centers")
    assert len(segments[-1]) == P.n_joints + 1
    # decimated: fewer 3-D frames than estimates
    assert 1 <= len(tips) <= n


def received_all(shapes: list[dict]) -> Any:
    """For `wait_entities`: every series row and the last 3-D frame have arrived."""
    def done(ent: dict[str, list]) -> bool:
        if not all(path in ent for path in ENTITIES):
            return False
        if len(column(ent["/series/solve_time"], "seq")) < len(shapes):
            return False
        tip = column(ent["/robot/tip"], "Points3D:positions")[-1][0]
        return bool(np.allclose(tip, shapes[-1]["tip_position"], atol=1e-6))
    return done


def printed(svc: Any, pattern: str, timeout: float = 10.0) -> str:
    """The first group of `pattern` in the service's output, once it is printed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = re.search(pattern, svc.output())
        if m:
            return m.group(1)
        time.sleep(0.05)
    raise AssertionError(f"{pattern!r} not printed:\n{svc.output()}")


def http_get(url: str) -> tuple[int, str, bytes]:
    """Status, content type and the first 64 kB of the body."""
    with urllib.request.urlopen(url, timeout=5.0) as r:
        return r.status, r.headers.get("content-type", ""), r.read(1 << 16)


def test_rrd_holds_the_logged_entities_and_values(service_factory, client_factory,
                                                  tmp_path: Path) -> None:
    rrd = tmp_path / "live.rrd"
    svc = service_factory("--rerun", str(rrd))
    c = client_factory()
    c.wait_ready()
    shapes = drive(c, 40)
    assert svc.stop() == 0
    check_stream(read_entities(rrd), shapes)


def children(pid: int) -> list[int]:
    """Live processes whose parent is `pid` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def test_the_logger_process_does_not_outlive_a_killed_service(service_factory, client_factory,
                                                              tmp_path: Path) -> None:
    """`kill -9` of the service leaves no Rerun logger behind: it sees its parent gone and
    exits, having drawn what it had."""
    rrd = tmp_path / "killed.rrd"
    svc = service_factory("--rerun", str(rrd))
    c = client_factory()
    c.wait_ready()
    drive(c, 10)
    helpers = children(svc.proc.pid)  # the logger (and multiprocessing's resource tracker)
    assert 1 <= len(helpers) <= 2
    svc.kill()

    def running(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and any(running(pid) for pid in helpers):
        time.sleep(0.05)
    assert not any(running(pid) for pid in helpers)
    assert "/robot/tip" in read_entities(rrd)


def test_connect_streams_to_a_running_grpc_server(service_factory, client_factory,
                                                  rerun_saver) -> None:
    # a headless `rerun` gRPC server on its own port, saving what it receives
    server = rerun_saver("received")
    svc = service_factory("--rerun", f"connect=rerun+http://127.0.0.1:{server.port}/proxy")
    c = client_factory()
    c.wait_ready()
    shapes = drive(c, 20)
    assert svc.stop() == 0          # flushes and disconnects the gRPC sink
    ent = wait_entities(server.out, received_all(shapes))
    server.stop()
    check_stream(ent, shapes)


def test_serve_hosts_a_grpc_server_and_the_web_viewer(service_factory, client_factory,
                                                      rerun_saver) -> None:
    grpc_port, web_port = free_port(), free_port()
    while web_port == grpc_port:
        web_port = free_port()
    svc = service_factory("--rerun", f"serve={grpc_port},{web_port}")
    c = client_factory()
    c.wait_ready()
    url = printed(svc, r"rerun: web viewer serving (\S+)")
    assert url == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    viewer = printed(svc, r"rerun: open (\S+)")
    assert viewer == f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy"
    # the web viewer: its page, the page's script and its Wasm module
    status, kind, page = http_get(viewer)
    assert status == 200 and kind.startswith("text/html") and b"<title>Rerun Viewer</title>" in page
    assert b'src="re_viewer.js"' in page and b'fetch("./re_viewer_bg.wasm")' in page
    status, kind, js = http_get(f"http://127.0.0.1:{web_port}/re_viewer.js")
    assert status == 200 and kind == "text/javascript" and b"wasm_bindgen" in js
    status, kind, wasm = http_get(f"http://127.0.0.1:{web_port}/re_viewer_bg.wasm")
    assert status == 200 and kind == "application/wasm" and wasm[:4] == b"\0asm"
    # a browser on that page may call the gRPC-web endpoint (CORS preflight), a stranger not
    origin = f"http://127.0.0.1:{web_port}"
    for who, allowed in ((origin, origin), ("http://elsewhere.example", None)):
        req = urllib.request.Request(
            f"http://127.0.0.1:{grpc_port}/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages",
            method="OPTIONS", headers={"Origin": who, "Access-Control-Request-Method": "POST",
                                       "Access-Control-Request-Headers": "content-type,x-grpc-web"})
        with urllib.request.urlopen(req, timeout=5.0) as r:
            assert r.headers.get("access-control-allow-origin") == allowed, who
    # the estimates, pulled from the printed gRPC URL by a viewer that connects late
    shapes = drive(c, 20)
    client = rerun_saver("pulled", url=url)
    ent = wait_entities(client.out, received_all(shapes))
    client.stop()
    assert svc.stop() == 0
    check_stream(ent, shapes)


def test_serve_ports_parse() -> None:
    assert serve_ports("serve") == (9876, 9090)             # rerun's defaults
    assert serve_ports("serve=5000") == (5000, 9090)
    assert serve_ports("serve=5000,5001") == (5000, 5001)
    for bad in ("serve=x", "serve=0", "serve=70000", "serve=1,", "serve=1,2,3", "serve=1:2"):
        with pytest.raises(ValueError, match="bad Rerun sink"):
            serve_ports(bad)


def test_serve_refuses_a_bad_port(service_factory) -> None:
    svc = service_factory("--rerun", "serve=x")
    assert svc.proc is not None and svc.proc.wait(20.0) != 0
    assert "bad Rerun sink 'serve=x'" in svc.output()


def test_serve_refuses_a_taken_grpc_port(service_factory) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        svc = service_factory("--rerun", f"serve={port},{free_port()}")
        assert svc.proc is not None and svc.proc.wait(20.0) != 0
    assert f"Rerun gRPC port {port} is not free" in svc.output()


def test_segment_quaternions_match_the_solver():
    """The vectorised quaternions the 3-D view uses equal `tip_quaternion` of every frame, for
    random rotations and for half-turns (where w = 0 and the trace formula does not hold)."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)
    half_turns = np.array([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])])
    R = np.concatenate([R, half_turns, forward_kinematics(P, rng.uniform(-0.5, 0.5, 10)).R_up])
    got = rotation_quaternions(R)
    want = np.array([tip_quaternion(r) for r in R])
    assert np.allclose(np.abs(np.sum(got * want, axis=1)), 1.0, atol=1e-12)  # same rotation
    assert np.all(got[:, 3] >= 0)


def test_row_ring_hands_over_rows_in_order_and_drops_lapped_ones():
    """The estimator → logger ring: rows come out once, oldest first; a reader a whole ring
    behind gets only the rows the writer cannot be overwriting."""
    ring = RowRing(multiprocessing.get_context("spawn"), rows=4, width=2)

    def write(k: int) -> None:
        ring.slot()[:] = (k, -k)
        ring.commit()

    for k in range(3):
        write(k)
    block, since = ring.read(0)
    assert block[:, 0].tolist() == [0, 1, 2] and since == 3
    assert ring.read(since)[0].shape == (0, 2)
    for k in range(3, 13):
        write(k)
    block, since = ring.read(since)  # 10 rows behind a ring of 4
    assert block[:, 0].tolist() == [10, 11, 12] and block[:, 1].tolist() == [-10, -11, -12]
    assert since == 13


def view_of(layout: dict, name: str) -> dict:
    """The view called `name` in a layout tree (`read_layouts`)."""
    for child in layout.get("children", []):
        if child.get("name") == name:
            return child
        found = view_of(child, name) if "children" in child else None
        if found:
            return found
    return {}


def test_the_rrd_carries_the_layout_and_the_tip_error(service_factory, client_factory,
                                                      tmp_path: Path) -> None:
    """The blueprint: the 3-D view on two thirds beside a column of plots (tensions,
    latency + solve time, moment residual), joined by the load cells' plot and the
    tip-error plot once those data come; each measured tip is paired with the estimate of
    the command sent before it."""
    rrd = tmp_path / "layout.rrd"
    svc = service_factory("--rerun", str(rrd))
    c = client_factory()
    c.wait_ready()
    shapes = drive(c, 40)  # a measured tip (the estimate's own) after commands 0, 10, 20, 30
    assert svc.stop() == 0
    layouts = read_layouts(rrd)
    # sent at start, then once each at the first load-cell tensions, the first measured tip
    # and the service's first health report (its monitor judges the same tips: service.monitor)
    assert len(layouts) == 4
    for layout in layouts:
        assert layout["kind"] == "horizontal" and layout["shares"] == [2.0, 1.0]
        robot, plots = layout["children"]
        assert robot["class"] == "3D" and robot["origin"] == "robot"
        assert plots["kind"] == "vertical"
    first, last = (lay["children"][1]["children"] for lay in (layouts[0], layouts[-1]))
    assert [v["contents"] for v in first] == [
        ["series/tension/**"], ["series/latency", "series/solve_time"], ["series/moment_residual"]]
    assert [v["contents"] for v in last[:5]] == [
        ["series/tension/**"], ["series/measured_tension/**"], ["series/latency", "series/solve_time"],
        ["series/moment_residual"], [TIP_ERROR]]
    assert all(v["class"] == "TimeSeries" for v in last[:5])
    health_plot, health_state = last[5]["children"]
    assert health_plot["contents"] == [HEALTH_RESIDUAL, HEALTH_THRESHOLD]
    assert health_state["class"] == "TextLog" and health_state["origin"] == HEALTH_STATE
    assert view_of(layouts[-1], "tip error, measured - estimated (m)")
    ent = read_entities(rrd)
    err = [v[0] for v in column(ent[f"/{TIP_ERROR}"], "Scalars:scalars")]
    assert column(ent[f"/{TIP_ERROR}"], "seq") == [0, 10, 20, 30]
    assert len(shapes) == 40 and max(err) < 1e-12  # the estimate's own tip: paired exactly


def static_value(batches: list, name: str) -> Any:
    """The value of component `name` in an entity's static chunk."""
    return next(v for v in column(batches, name) if v is not None)


def test_tension_series_are_named_and_coloured_like_their_cables(tmp_path: Path) -> None:
    rrd = tmp_path / "styles.rrd"
    RerunDrawer(P, str(rrd)).close()
    ent = read_entities(rrd)
    cable_colours = static_value(ent["/robot/cables"], "LineStrips3D:colors")
    assert len(cable_colours) == 4 and len(set(cable_colours)) == 4
    for j in range(4):
        style = ent[f"/series/tension/{j}"]
        assert static_value(style, "SeriesLines:names") == [f"cable {j}"]
        assert static_value(style, "SeriesLines:colors") == [cable_colours[j]]
    for j, rgb in enumerate(CABLE_COLOURS):  # packed 0xRRGGBBAA
        assert cable_colours[j] == (int(rgb[0]) << 24 | int(rgb[1]) << 16 | int(rgb[2]) << 8 | 255)


def test_tip_pairing_waits_for_the_estimate_of_its_command() -> None:
    """A measured tip pairs with the newest estimate not later than itself, once an estimate
    later than it (or PAIRING_WAIT) shows the right one cannot still be coming."""
    tips = TipPairing()
    tips.add_estimates(np.array([1.0, 2.0]), np.array([7, 8]), np.array([[0.0, 0, 0], [1.0, 0, 0]]))
    tips.add_measurements(np.array([2.5, 1.5]), np.array([[1.0, 0.003, 0], [0.0, 0, 0.004]]))
    seq, t, err = tips.pairs(now=2.6)  # 2.5 waits: the estimate of t = 2.5 may still come
    assert seq.tolist() == [7] and t.tolist() == [1.0] and err.tolist() == pytest.approx([0.004])
    tips.add_estimates(np.array([2.5, 3.0]), np.array([9, 10]), np.array([[1.0, 0, 0], [2.0, 0, 0]]))
    seq, t, err = tips.pairs(now=3.1)
    assert seq.tolist() == [9] and err.tolist() == pytest.approx([0.003])
    tips.add_measurements(np.array([4.0, 5.0]), np.array([[2.0, 0, 0], [np.nan, 0, 0]]))
    assert len(tips.pairs(now=4.1)[0]) == 0                    # waits
    assert tips.pairs(now=4.0 + PAIRING_WAIT + 0.1)[0].tolist() == [10]  # then pairs; NaN dropped
    assert len(tips.pairs(None)[0]) == 0


def test_health_reports_reach_their_panel(tmp_path: Path) -> None:
    """`VizProcess.submit_health` (for the service's health monitor): residual and
    threshold as series, the state as text where it changes, and a health panel added."""
    rrd = tmp_path / "health.rrd"
    viz = VizProcess(P, str(rrd), rate=50.0)
    with pytest.raises(ValueError, match="unknown health state 'fine'"):
        viz.submit_health(0, 1.0, 0.5, 3.0, "fine")
    states = ["settling"] * 3 + ["ok"] * 4 + ["drift"] * 3
    for k, state in enumerate(states):
        viz.submit_health(k, 100.0 + k, 0.1 * k, 3.0, state)
    viz.close()
    ent = read_entities(rrd)
    assert [v[0] for v in column(ent[f"/{HEALTH_RESIDUAL}"], "Scalars:scalars")] == pytest.approx(
        [0.1 * k for k in range(10)])
    assert column(ent[f"/{HEALTH_THRESHOLD}"], "seq") == list(range(10))
    assert column(ent[f"/{HEALTH_STATE}"], "TextLog:text") == [["settling"], ["ok"], ["drift"]]
    assert column(ent[f"/{HEALTH_STATE}"], "seq") == [0, 3, 7]
    assert read_layouts(rrd)[-1]["children"][1]["shares"] == [3.0, 2.0, 2.0, 3.0]
    health = view_of(read_layouts(rrd)[-1], "model health (residual / noise)")
    assert health["contents"] == [HEALTH_RESIDUAL, HEALTH_THRESHOLD]
    assert view_of(read_layouts(rrd)[-1], "health state")["origin"] == HEALTH_STATE


def test_diagnose_rerun_file_has_its_layout_and_series(tmp_path: Path) -> None:
    """`hrm diagnose --rerun`: shapes in 3-D on two thirds beside tip error before/after,
    the fitted model's residual and the bend, on every sample; the residual (base frame)
    has the length of the fitted tip error (tracker frame): one rigid registration."""
    sim = simulate(P, truth_from_effects({"pretension": 6.5}), paper_protocol(sweep_time=3.0, step_time=0.6),
                   dt=0.3, seed=3)
    data = Recording.of(sim)
    diag = run_diagnose(P, data, max_fit_samples=80)
    rrd = tmp_path / "diagnose.rrd"
    write_rerun(rrd, data, diag)
    (layout,) = read_layouts(rrd)
    assert layout["kind"] == "horizontal" and layout["shares"] == [2.0, 1.0]
    shapes, plots = layout["children"]
    assert shapes["class"] == "3D" and shapes["origin"] == "shape"
    assert [(v["class"], v["origin"]) for v in plots["children"]] == [
        ("TimeSeries", "tip_error"), ("TimeSeries", "residual"), ("TimeSeries", "bend")]
    ent = read_entities(rrd)
    n = len(data)
    series = {k: np.array([v[0] for v in column(ent[f"/{k}"], "Scalars:scalars")])
              for k in ("tip_error/nominal", "tip_error/fitted", "residual/x", "residual/y", "residual/z")}
    assert all(len(v) == n for v in series.values())
    residual = np.linalg.norm([series[f"residual/{a}"] for a in "xyz"], axis=0)
    ok = np.isfinite(residual)
    assert ok.sum() >= n - diag.outliers.sum()
    np.testing.assert_allclose(residual[ok], series["tip_error/fitted"][ok], rtol=1e-9, atol=1e-12)
    assert np.nanmean(series["tip_error/fitted"]) < np.nanmean(series["tip_error/nominal"])
    for name in ("measured", "nominal", "fitted"):
        assert f"/shape/{name}" in ent and f"/shape/{name}/tip_path" in ent
