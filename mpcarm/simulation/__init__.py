"""Closed-loop simulation of Section V: the nonlinear plant under MPC.

:class:`Plant` integrates the model's own dynamics by RK4; :class:`MujocoPlant`
(:mod:`mpcarm.simulation.mujoco_plant`, imported on first use) simulates the same URDF with MuJoCo.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mpcarm.simulation.plant import Plant
from mpcarm.simulation.simulate import SimulationResult, simulate

if TYPE_CHECKING:
    from mpcarm.simulation.mujoco_plant import MujocoPlant

__all__ = ["MujocoPlant", "Plant", "SimulationResult", "simulate"]


def __getattr__(name: str) -> Any:
    if name == "MujocoPlant":
        from mpcarm.simulation.mujoco_plant import MujocoPlant

        return MujocoPlant
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
