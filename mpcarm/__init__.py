"""mpcarm: model predictive control of a 5-DOF robot arm posed as convex optimisation."""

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
