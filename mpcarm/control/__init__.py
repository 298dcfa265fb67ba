"""Control model and MPC of Sections III.B and IV (eq. 13-28)."""

from mpcarm.control.mpc import MPC, StepResult, Weights

__all__ = ["MPC", "StepResult", "Weights"]
