"""`hrm paper`: the seed paper's two static results, computed by this project's solver.

1. "Bent less" (paper fig. 5): for kinematic pan commands of 0-90°, the equilibrium
   bend of the pan joints against the kinematic model's equal angles.
2. Tip deflection under loads (paper fig. 6): 0-100 g hung at the tip of the straight
   robot, perpendicular to it in the pan (+y) and tilt (+x) planes.
"""

from __future__ import annotations

import argparse

import numpy as np

from solver import RobotParams, forward_kinematics, kinematic_angles, solve_equilibrium

from .trajectories import G, command_at


def bent_less_table(p: RobotParams, degrees: list[float]) -> list[tuple[float, float, float, float]]:
    """Rows (command °, kinematic joint °, equilibrium joint °, tip distance m) for pan commands."""
    rows = []
    for deg in degrees:
        L = command_at(p, np.deg2rad(deg), 0.0)
        e = solve_equilibrium(p, L)
        kin_tip = forward_kinematics(p, kinematic_angles(p, np.deg2rad(deg), 0.0)).tip
        rows.append((deg, deg / (p.n_joints / 2), float(np.rad2deg(e.joint_angles[0])),
                     float(np.linalg.norm(e.tip - kin_tip))))
    return rows


def load_table(p: RobotParams, grams: list[float]) -> list[tuple[float, float, float]]:
    """Rows (load g, deflection m with the load along +y, along +x) on the straight robot."""
    L = command_at(p, 0.0, 0.0)
    straight = np.array([0.0, 0.0, p.straight_tip_z])
    rows = []
    for g in grams:
        d = [np.linalg.norm(solve_equilibrium(p, L, g * 1e-3 * G * np.array(v)).tip - straight)
             for v in ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0])]
        rows.append((g, float(d[0]), float(d[1])))
    return rows


def paper_report(p: RobotParams) -> str:
    """Both tables as text."""
    lines = ["Bent less: kinematic pan command vs equilibrium (no tip load)",
             f"{'command (deg)':>14}{'kinematic joint (deg)':>23}{'equilibrium joint (deg)':>25}"
             f"{'tip gap (mm)':>14}"]
    for deg, kin, eq, gap in bent_less_table(p, [0, 15, 30, 45, 60, 75, 90]):
        lines.append(f"{deg:>14.0f}{kin:>23.2f}{eq:>25.2f}{gap * 1e3:>14.2f}")
    lines += ["", "Tip deflection of the straight robot under a tip load",
              f"{'load (g)':>9}{'pan plane, F along +y (mm)':>29}{'tilt plane, F along +x (mm)':>30}"]
    for g, dy, dx in load_table(p, [0, 20, 40, 60, 80, 100]):
        lines.append(f"{g:>9.0f}{dy * 1e3:>29.2f}{dx * 1e3:>30.2f}")
    return "\n".join(lines)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the `paper` sub-command."""
    ap = subparsers.add_parser("paper", help="print the seed paper's bent-less and load tables",
                               description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", help="robot TOML file (SPEC §1); default: the paper's prototype")
    ap.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the tables for the robot of `args.robot`."""
    p = RobotParams.from_toml(args.robot) if args.robot else RobotParams()
    print(paper_report(p))
    return 0
