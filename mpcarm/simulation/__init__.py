"""Closed-loop simulation of Section V: the nonlinear plant under MPC."""

from mpcarm.simulation.plant import Plant
from mpcarm.simulation.simulate import SimulationResult, simulate

__all__ = ["Plant", "SimulationResult", "simulate"]
