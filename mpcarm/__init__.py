"""mpcarm: model predictive control of robot arms (the paper's 5-DOF arm, or any URDF arm) as convex optimisation."""

from mpcarm.arm import Arm, ArmParameters
from mpcarm.exceptions import (
    FormulationWarning,
    InfeasibleError,
    ModelError,
    MpcarmError,
    MpcarmWarning,
    ParameterError,
    PathError,
    PlannerWarning,
    ProblemFileError,
    SimulationError,
    SolverError,
    SolverNotFound,
    UnreachableError,
)

__version__ = "0.1.0"

__all__ = [
    "Arm",
    "ArmParameters",
    "FormulationWarning",
    "InfeasibleError",
    "ModelError",
    "MpcarmError",
    "MpcarmWarning",
    "ParameterError",
    "PathError",
    "PlannerWarning",
    "ProblemFileError",
    "SimulationError",
    "SolverError",
    "SolverNotFound",
    "UnreachableError",
    "__version__",
]
