"""A URDF arm as a problem file describes it: the file, the controlled frame, the joints locked.

:class:`RobotDescription` is the ``[arm]`` table of a URDF arm (``docs/problem_files.md``): it
builds the controller's and the plant's :class:`~mpcarm.model.PinocchioModel` (the plant's with
the payload the controller does not know and a mass mismatch, :meth:`PinocchioModel.modified`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mpcarm.model.pinocchio_model import PinocchioModel


@dataclass(frozen=True)
class RobotDescription:
    """A serial arm read from a URDF, with the frame it is controlled at.

    Attributes
    ----------
    urdf : pathlib.Path
        The URDF file.
    frame : str
        The controlled frame (the tool point): its position and orientation are what a pose path
        commands and what the summary's pose error measures.
    locked_joints : mapping of str to float
        Joints held at fixed positions (rad or m), out of the model's ``q`` (a Panda's fingers).
    robot : str or None
        The name in :data:`mpcarm.model.robots.ROBOTS` when the arm came from example-robot-data.
    continuous : {"refuse", "revolute"}
        How a ``continuous`` joint is read (:class:`~mpcarm.model.PinocchioModel`).
    """

    urdf: Path
    frame: str
    locked_joints: Mapping[str, float] = field(default_factory=dict)
    robot: str | None = None
    continuous: str = "revolute"

    @cached_property
    def base_model(self) -> PinocchioModel:
        """The arm as the URDF gives it (built once; not to be stepped from two threads)."""
        from mpcarm.model.pinocchio_model import PinocchioModel

        return PinocchioModel(self.urdf, dict(self.locked_joints), continuous=self.continuous)

    def model(self, payload: float = 0.0, mass_scale: float = 1.0) -> PinocchioModel:
        """A new model of the arm, with a point payload (kg) at :attr:`frame` and masses times ``mass_scale``."""
        return self.base_model.modified(payload=payload, frame=self.frame, mass_scale=mass_scale)

    @property
    def name(self) -> str:
        """The robot's name: the example-robot-data name, else the URDF's."""
        return self.robot or self.base_model.name
