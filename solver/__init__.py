"""Physics and numerics of the rolling-joint HRM: no I/O, no Zenoh, no Rerun.

The public API other programs rely on (see README):

    RobotParams, forward_kinematics, cable_lengths, joint_moments,
    kinematic_angles, solve_equilibrium, Estimator
"""

from .cables import cable_jacobian, cable_lengths
from .effects import NOMINAL, Effects
from .kinematics import forward_kinematics, kinematic_angles
from .model import Model, State
from .params import RobotParams
from .sqp import Estimate, Estimator, kinematic_guess, solve_equilibrium
from .statics import cable_tensions, joint_moments, moments_and_stiffness, potential_energy

__all__ = [
    "NOMINAL",
    "Effects",
    "Estimate",
    "Estimator",
    "Model",
    "RobotParams",
    "State",
    "cable_jacobian",
    "cable_lengths",
    "cable_tensions",
    "forward_kinematics",
    "joint_moments",
    "kinematic_angles",
    "kinematic_guess",
    "moments_and_stiffness",
    "potential_energy",
    "solve_equilibrium",
]
