"""`hrm urdf [ROBOT.toml]`: the robot as a URDF (for RViz, Foxglove, robot_state_publisher).

Each rolling joint i (1..n) is its two half-angle revolutes (SPEC §2),

    D_i = U_{i-1} · Rot_i(θ_i/2) · Tz(2r) · Rot_i(θ_i/2),    U_i = D_i · Tz(-d),

as `joint_{i}_a` (segment_{i-1} -> contact_{i}) and `joint_{i}_b` (contact_{i} -> segment_{i},
a `<mimic>` of `joint_{i}_a`), about x for odd i (pan) and y for even i (tilt), each limited
to ±joint_limit/2; a joint state sets both to θ_i/2.

Frames (links), base frame {s} = {0_up}:

- `segment_0`: {0_up} itself (the fixed proximal segment; the URDF's root);
- `contact_{i}`: U_{i-1}·Rot_i(θ_i/2), the frame after the first half motion; its z axis
  points at joint i's contact point, r away;
- `segment_{i}`: {i_down} = D_i, the centre of segment i's lower rolling surface, so its
  lower contact point is at (0, 0, -r), its upper one at (0, 0, h - r) and its centre of
  mass at (0, 0, h/2 - r);
- `marker_{i}`: the body-fixed marker D_i·(0, 0, -r) (what a camera tracks), no geometry;
- `tip`: the end-effector point D_n·(0, 0, L_ee - r) with the tip orientation (that of D_n).

Geometry: every segment is a cylinder of radius `--body-radius` (default 1.25 × hole radius,
2.25 mm for the prototype: its 4.5 mm width) between its two contact points, length h; the
distal segment's cylinder runs from its lower contact point to the tip (it carries the end
effector), length max(h, L_ee). Visual and collision geometry are the same cylinder.
Inertia: a solid cylinder of `segment_mass` and length h about the centre of mass, and
`tip_mass` as a point mass at the tip; a link without mass gets no `<inertial>` (massless,
as the model is when the masses are 0).

Joint `<limit>` needs an effort and a velocity: effort is the largest moment one cable at
its rated tension exerts about the joint (rated tension × hole radius, N·m); velocity is
not part of the model and is written as 0 (URDF's "no limit given"), a placeholder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from xml.etree import ElementTree as ET

from solver.params import RobotParams

#: body radius / hole radius when none is given (4.5 mm width for the 1.8 mm holes of the prototype)
BODY_RADIUS_FACTOR = 1.25


def _num(v: float) -> str:
    """A float that reads back exactly (shortest round-trip repr)."""
    return repr(float(v))


def _xyz(x: float, y: float, z: float) -> str:
    return " ".join(_num(v) for v in (x, y, z))


def _cylinder_inertia(m: float, radius: float, length: float) -> dict[str, str]:
    """Solid cylinder about its centre, axis z: Ixx = Iyy = m(3R² + l²)/12, Izz = mR²/2 (kg·m²)."""
    side = m * (3 * radius**2 + length**2) / 12
    return {"ixx": _num(side), "ixy": "0", "ixz": "0", "iyy": _num(side), "iyz": "0",
            "izz": _num(m * radius**2 / 2)}


def _link(robot: ET.Element, name: str) -> ET.Element:
    return ET.SubElement(robot, "link", name=name)


def _cylinder(link: ET.Element, radius: float, z0: float, z1: float) -> None:
    """Visual and collision cylinder along the link's z axis from z0 to z1 (m)."""
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=_xyz(0, 0, (z0 + z1) / 2), rpy="0 0 0")
        geom = ET.SubElement(el, "geometry")
        ET.SubElement(geom, "cylinder", radius=_num(radius), length=_num(z1 - z0))
        if tag == "visual":
            ET.SubElement(el, "material", name="steel")


def _inertial(link: ET.Element, mass: float, z: float, inertia: dict[str, str]) -> None:
    if mass > 0:
        el = ET.SubElement(link, "inertial")
        ET.SubElement(el, "origin", xyz=_xyz(0, 0, z), rpy="0 0 0")
        ET.SubElement(el, "mass", value=_num(mass))
        ET.SubElement(el, "inertia", **inertia)


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str,
           z: float) -> ET.Element:
    j = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    ET.SubElement(j, "origin", xyz=_xyz(0, 0, z), rpy="0 0 0")
    return j


def robot_urdf(p: RobotParams, name: str = "hrm", body_radius: float | None = None) -> str:
    """URDF text of robot `p` (see the module docstring for the frames), metres, kg, radians."""
    from service.ros_types import URDF_ROOT, ros_joint_names  # the names the ROS topics use (rosbags: lazily)

    radius = BODY_RADIUS_FACTOR * p.hole_radius if body_radius is None else float(body_radius)
    if not radius > 0:
        raise ValueError(f"body radius must be positive, got {radius}")
    n, r, h, d = p.n_joints, p.rolling_radius, p.segment_height, p.d
    robot = ET.Element("robot", name=name)
    mat = ET.SubElement(robot, "material", name="steel")
    ET.SubElement(mat, "color", rgba="0.72 0.74 0.77 1")
    inertia = _cylinder_inertia(p.segment_mass, radius, h)
    base = _link(robot, URDF_ROOT)  # segment_0, in {0_up}: lower contact r - h, upper contact r
    _cylinder(base, radius, r - h, r)
    _inertial(base, p.segment_mass, r - h / 2, inertia)
    effort = _num(p.cable_rated_tension * p.hole_radius)
    half_limit = p.joint_limit / 2
    names = iter(ros_joint_names(n))
    for i in range(1, n + 1):
        axis = "1 0 0" if i % 2 else "0 1 0"
        contact = f"contact_{i}"
        _link(robot, contact)
        first = next(names)
        for joint, parent, child, z in ((first, f"segment_{i - 1}", contact, 0.0 if i == 1 else -d),
                                       (next(names), contact, f"segment_{i}", 2 * r)):
            j = _joint(robot, joint, "revolute", parent, child, z)
            ET.SubElement(j, "axis", xyz=axis)
            ET.SubElement(j, "limit", lower=_num(-half_limit), upper=_num(half_limit),
                          effort=effort, velocity="0")
            if joint != first:
                ET.SubElement(j, "mimic", joint=first, multiplier="1", offset="0")
        seg = _link(robot, f"segment_{i}")  # in {i_down}: lower contact -r, upper h - r
        _cylinder(seg, radius, -r, (max(h, p.tip_offset) if i == n else h) - r)
        _inertial(seg, p.segment_mass, h / 2 - r, inertia)
        _link(robot, f"marker_{i}")
        _joint(robot, f"marker_{i}_joint", "fixed", f"segment_{i}", f"marker_{i}", -r)
    tip = _link(robot, "tip")
    _inertial(tip, p.tip_mass, 0.0, dict.fromkeys(("ixx", "ixy", "ixz", "iyy", "iyz", "izz"), "0"))
    _joint(robot, "tip_joint", "fixed", f"segment_{n}", "tip", p.tip_offset - r)
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `hrm urdf`."""
    p = subparsers.add_parser("urdf", help="write the robot as a URDF (RViz, Foxglove)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("robot", nargs="?", help="robot TOML file (default: SPEC §1 defaults)")
    p.add_argument("-o", "--output", help="write here instead of standard output")
    p.add_argument("--name", default="hrm", help="the URDF robot name (default: %(default)s)")
    p.add_argument("--body-radius", type=float, default=None, metavar="M",
                   help="segment cylinder radius, m (default: 1.25 x hole radius)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Entry point of `hrm urdf`."""
    p = RobotParams.from_toml(args.robot) if args.robot else RobotParams()
    text = robot_urdf(p, args.name, args.body_radius)
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0
