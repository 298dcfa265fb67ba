"""The robot model as data: one interface, :class:`RobotModel`, and its implementations.

* :class:`PaperArmModel`: the paper's 5-DOF arm (Table I, eq. 1-12), a thin adapter of
  :class:`mpcarm.Arm`;
* :class:`PinocchioModel`: any serial arm from a URDF, through Pinocchio;
* :func:`paper_arm_urdf` / :func:`write_paper_arm_urdf`: the paper's arm as a URDF (and test arms
  with extra wrist joints);
* :func:`load_robot`, :func:`robot_urdf`, :data:`ROBOTS`: real arms of ``example-robot-data`` by
  name (:mod:`mpcarm.model.robots`);
* :func:`lock_joints`, :func:`add_payload`, :func:`strip_geometry`: edits of URDF text
  (:mod:`mpcarm.model.urdf_edit`).

``PinocchioModel`` and the names of :mod:`~mpcarm.model.robots` and :mod:`~mpcarm.model.urdf_edit`
are imported on first use (Pinocchio takes a quarter of a second to import).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mpcarm.model.base import RobotModel
from mpcarm.model.paper import PaperArmModel
from mpcarm.model.urdf import paper_arm_urdf, write_paper_arm_urdf

if TYPE_CHECKING:
    from mpcarm.model.pinocchio_model import PinocchioModel
    from mpcarm.model.robots import ROBOTS, RobotSpec, load_robot, robot_urdf
    from mpcarm.model.urdf_edit import add_payload, lock_joints, strip_geometry

_LAZY = {
    "PinocchioModel": "mpcarm.model.pinocchio_model",
    "ROBOTS": "mpcarm.model.robots",
    "RobotSpec": "mpcarm.model.robots",
    "load_robot": "mpcarm.model.robots",
    "robot_urdf": "mpcarm.model.robots",
    "add_payload": "mpcarm.model.urdf_edit",
    "lock_joints": "mpcarm.model.urdf_edit",
    "strip_geometry": "mpcarm.model.urdf_edit",
}

__all__ = ["ROBOTS", "PaperArmModel", "PinocchioModel", "RobotModel", "RobotSpec", "add_payload", "load_robot",
           "lock_joints", "paper_arm_urdf", "robot_urdf", "strip_geometry", "write_paper_arm_urdf"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is not None:
        return getattr(importlib.import_module(module), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
