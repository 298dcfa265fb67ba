"""The arm of the paper, Sections II-III: parameters, kinematics, inverse kinematics, dynamics."""

from mpcarm.arm.arm import Arm
from mpcarm.arm.parameters import ArmParameters

__all__ = ["Arm", "ArmParameters"]
