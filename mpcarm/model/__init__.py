"""The robot model as data: one interface, :class:`RobotModel`, and its implementations.

* :class:`PaperArmModel`: the paper's 5-DOF arm (Table I, eq. 1-12), a thin adapter of
  :class:`mpcarm.Arm`;
* :class:`PinocchioModel`: any serial arm from a URDF, through Pinocchio;
* :func:`paper_arm_urdf` / :func:`write_paper_arm_urdf`: the paper's arm as a URDF (and test arms
  with extra wrist joints).

``PinocchioModel`` is imported on first use (Pinocchio takes a quarter of a second to import).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mpcarm.model.base import RobotModel
from mpcarm.model.paper import PaperArmModel
from mpcarm.model.urdf import paper_arm_urdf, write_paper_arm_urdf

if TYPE_CHECKING:
    from mpcarm.model.pinocchio_model import PinocchioModel

__all__ = ["PaperArmModel", "PinocchioModel", "RobotModel", "paper_arm_urdf", "write_paper_arm_urdf"]


def __getattr__(name: str) -> Any:
    if name == "PinocchioModel":
        from mpcarm.model.pinocchio_model import PinocchioModel

        return PinocchioModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
