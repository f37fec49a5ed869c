"""The service's Rerun stream, read back from an .rrd file with rerun's own reader."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from rrd import column, read_entities

from clients.sim import RobotPublisher
from solver.cables import cable_lengths
from solver.kinematics import kinematic_angles
from solver.params import RobotParams

P = RobotParams()


def test_rrd_holds_the_logged_entities_and_values(service_factory, client_factory,
                                                  tmp_path: Path) -> None:
    rrd = tmp_path / "live.rrd"
    svc = service_factory("--rerun", str(rrd))
    c = client_factory()
    c.wait_ready()
    pub = RobotPublisher(c.session, "test")
    time.sleep(0.2)
    shapes = []
    for k in range(40):
        pub.force(np.array([0.0, -0.01 * k, 0.0]), only_changes=False)
        pub.lengths(cable_lengths(P, kinematic_angles(P, math.radians(2 * k), 0.0)),
                    T=np.full(4, 5.0))
        shapes.append(c.next_shape())
        if k % 10 == 0:
            pub.markers(np.array(shapes[-1]["tip_position"]), np.array(shapes[-1]["markers"]))
        time.sleep(0.02)
    assert svc.stop() == 0
    ent = read_entities(rrd)
    for path in ("/robot/segments", "/robot/backbone", "/robot/cables", "/robot/markers",
                 "/robot/tip", "/robot/tip_trail", "/robot/kinematic", "/robot/measured/markers",
                 "/robot/measured/tip", "/series/tension/0", "/series/tension/3",
                 "/series/measured_tension/0", "/series/moment_residual",
                 "/series/solve_time", "/series/latency"):
        assert path in ent, path
    # the time series keep every estimate, with the values that were published
    t0 = [v[0] for v in column(ent["/series/tension/0"], "Scalars:scalars")]
    seq = column(ent["/series/tension/0"], "seq")
    assert seq == list(range(40))
    np.testing.assert_allclose(t0, [s["tensions"][0] for s in shapes], rtol=1e-12)
    solve = [v[0] for v in column(ent["/series/solve_time"], "Scalars:scalars")]
    np.testing.assert_allclose(solve, [s["solve_time"] for s in shapes], rtol=1e-12)
    # the last 3-D frame is the last estimate: its tip and its ten markers
    tips = column(ent["/robot/tip"], "Points3D:positions")
    np.testing.assert_allclose(tips[-1][0], shapes[-1]["tip_position"], atol=1e-6)
    markers = column(ent["/robot/markers"], "Points3D:positions")
    assert len(markers[-1]) == P.n_joints
    cables = column(ent["/robot/cables"], "LineStrips3D:strips")
    assert len(cables[-1]) == 4 and len(cables[-1][0]) == 2 * P.n_joints
    segments = column(ent["/robot/segments"], "Cylinders3D:centers")
    assert len(segments[-1]) == P.n_joints + 1
    # decimated: fewer 3-D frames than estimates
    assert 1 <= len(tips) <= 40
