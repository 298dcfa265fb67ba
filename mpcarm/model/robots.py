"""Real arms from the ``example-robot-data`` package, by name: ``load_robot("panda")``.

``example-robot-data`` (pip, no Python module: install the extra ``pip install 'mpcarm[robots]'``)
ships URDF files and meshes under ``<prefix>/share/example-robot-data/robots/``; this module finds
that folder from the installed distribution's file list (:mod:`importlib.metadata`), wherever it is.

:data:`ROBOTS` names the arms with a :class:`RobotSpec` each: the URDF, the frame a controller
steers by default, the joints locked by default (a gripper's fingers) and the way to read
continuous joints. Each loads as a :class:`~mpcarm.model.PinocchioModel` with position, speed and
torque limits on every remaining joint (``tests/test_robots.py``).

The URDFs name their meshes ``package://example-robot-data/robots/...``; :func:`package_dirs`
gives the folder that resolves them (Pinocchio's ``package_dirs``,
:func:`mpcarm.model.urdf_edit.resolve_package_uris`).
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from mpcarm.exceptions import ModelError

if TYPE_CHECKING:
    from mpcarm.model.pinocchio_model import PinocchioModel

DISTRIBUTION = "example-robot-data"
"""The pip distribution that ships the URDFs."""

INSTALL_HINT = "pip install 'mpcarm[robots]'"
"""How to install it (the extra of mpcarm that depends on it)."""

_ROBOTS_PARTS = ("share", "example-robot-data", "robots")
"""The end of the robots folder's path inside the distribution's install prefix."""


@dataclass(frozen=True)
class RobotSpec:
    """A named arm of ``example-robot-data``.

    Attributes
    ----------
    name : str
        Its name in :data:`ROBOTS`.
    urdf : str
        The URDF, relative to :func:`example_robot_data_dir` (the ``robots`` folder).
    frame : str
        The frame a controller steers by default (the tool flange or the tool centre point).
    locked_joints : mapping of str to float
        Joints locked by default, at these positions (rad or m): a gripper's fingers.
    continuous : {"refuse", "revolute"}
        How :class:`~mpcarm.model.PinocchioModel` reads the URDF's continuous joints.
    description : str
        One line about the arm.
    """

    name: str
    urdf: str
    frame: str
    locked_joints: Mapping[str, float] = field(default_factory=dict)
    continuous: str = "refuse"
    description: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "locked_joints", MappingProxyType(dict(self.locked_joints)))

    @property
    def path(self) -> Path:
        """The URDF file (the package must be installed)."""
        return example_robot_data_dir() / self.urdf


_PANDA_FINGER = 0.02
"""The Panda's finger joints, locked at half their stroke (m each: a 40 mm opening)."""

ROBOTS: Mapping[str, RobotSpec] = MappingProxyType({spec.name: spec for spec in (
    RobotSpec("ur3", "ur_description/urdf/ur3_robot.urdf", "tool0",
              description="Universal Robots UR3, 6 revolute joints (+-2 pi, elbow +-pi), 3 kg payload class"),
    RobotSpec("ur5", "ur_description/urdf/ur5_robot.urdf", "tool0",
              description="Universal Robots UR5, 6 revolute joints (+-2 pi, elbow +-pi), 5 kg payload class"),
    RobotSpec("ur10", "ur_description/urdf/ur10_robot.urdf", "tool0",
              description="Universal Robots UR10, 6 revolute joints (+-2 pi, elbow +-pi), 10 kg payload class"),
    RobotSpec("panda", "panda_description/urdf/panda.urdf", "panda_hand_tcp",
              {"panda_finger_joint1": _PANDA_FINGER, "panda_finger_joint2": _PANDA_FINGER},
              description="Franka Emika Panda, 7 revolute joints; its two finger joints locked 20 mm open each"),
    RobotSpec("xarm7", "xarm_description/urdf/xarm7.urdf", "link_eef",
              description="UFACTORY xArm7, 7 revolute joints"),
    RobotSpec("kinova", "kinova_description/robots/kinova.urdf", "j2s6s200_end_effector", continuous="revolute",
              description="Kinova Jaco2 j2s6s200, 6 revolute joints, 1, 4 and 6 continuous (read without limits)"),
)})
"""The arms :func:`load_robot` knows, by name."""


def _robots_dir_of(dist: importlib.metadata.Distribution) -> Path | None:
    """The ``.../share/example-robot-data/robots`` folder of an installed distribution, or None."""
    n = len(_ROBOTS_PARTS)
    for entry in dist.files or ():
        parts = entry.parts
        for i in range(len(parts) - n):
            if parts[i:i + n] == _ROBOTS_PARTS:
                candidate = Path(str(dist.locate_file(Path(*parts[:i + n]))))
                if candidate.is_dir():
                    return candidate
                break
    for prefix in ("cmeel.prefix", ""):  # no RECORD (some installers): the cmeel layout, then the plain one
        candidate = Path(str(dist.locate_file(Path(prefix, *_ROBOTS_PARTS))))
        if candidate.is_dir():
            return candidate
    return None


def example_robot_data_dir() -> Path:
    """The ``robots`` folder of the installed ``example-robot-data``.

    Returns
    -------
    pathlib.Path
        ``<prefix>/share/example-robot-data/robots``, which holds ``ur_description``,
        ``panda_description``, ...

    Raises
    ------
    ModelError
        The package is not installed (the message says how to install it), or it has no robots folder.
    """
    try:
        dist = importlib.metadata.distribution(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError as exc:
        raise ModelError(DISTRIBUTION, f"the package {DISTRIBUTION!r} is not installed; install the extra: "
                         f"{INSTALL_HINT}", None) from exc
    robots = _robots_dir_of(dist)
    if robots is None:
        raise ModelError(DISTRIBUTION, f"{DISTRIBUTION} {dist.version} is installed but has no "
                         f"{'/'.join(_ROBOTS_PARTS)} folder; reinstall it: {INSTALL_HINT}", dist.version)
    return robots


def package_dirs() -> list[Path]:
    """The folders that resolve the URDFs' ``package://example-robot-data/...`` mesh names.

    Returns
    -------
    list of pathlib.Path
        One folder, ``<prefix>/share`` (it holds ``example-robot-data/robots/...``): Pinocchio's
        ``package_dirs`` argument, or :func:`mpcarm.model.urdf_edit.resolve_package_uris`'s.
    """
    return [example_robot_data_dir().parent.parent]


def robot_spec(name: str) -> RobotSpec:
    """The :class:`RobotSpec` of a name in :data:`ROBOTS`.

    Raises
    ------
    ModelError
        An unknown name; the message lists the known ones on one line.
    """
    spec = ROBOTS.get(name) if isinstance(name, str) else None
    if spec is None:
        raise ModelError("robot", f"unknown robot {name!r}; known robots: {', '.join(ROBOTS)}", name)
    return spec


def robot_urdf(name: str) -> Path:
    """The URDF file of a robot of :data:`ROBOTS`.

    Parameters
    ----------
    name : str
        A key of :data:`ROBOTS`, e.g. ``"ur5"`` or ``"panda"``.

    Returns
    -------
    pathlib.Path
        The file (it exists).

    Raises
    ------
    ModelError
        An unknown name (the known ones listed), or ``example-robot-data`` missing or without that file.
    """
    spec = robot_spec(name)
    path = spec.path
    if not path.is_file():
        raise ModelError("robot", f"{DISTRIBUTION} has no {spec.urdf} (robot {name!r}); reinstall it: "
                         f"{INSTALL_HINT}", str(path))
    return path


def load_robot(name: str, locked_joints: Mapping[str, float] | None = None, **kwargs: Any) -> PinocchioModel:
    """A robot of :data:`ROBOTS` as a :class:`~mpcarm.model.PinocchioModel`.

    Parameters
    ----------
    name : str
        A key of :data:`ROBOTS`.
    locked_joints : mapping of str to float, optional
        Joints to lock and their positions; ``None`` takes the spec's defaults, a mapping replaces
        them (``{}`` locks nothing: a Panda with its two finger joints).
    **kwargs
        Passed on to :class:`~mpcarm.model.PinocchioModel` (``gravity``; ``continuous`` overrides
        the spec's).

    Returns
    -------
    PinocchioModel

    Raises
    ------
    ModelError
        An unknown name (the known ones listed), the package missing, or what
        :class:`~mpcarm.model.PinocchioModel` raises.
    """
    from mpcarm.model.pinocchio_model import PinocchioModel

    spec = robot_spec(name)
    urdf = robot_urdf(name)
    locked = dict(spec.locked_joints) if locked_joints is None else dict(locked_joints)
    kwargs.setdefault("continuous", spec.continuous)
    return PinocchioModel(urdf, locked, **kwargs)
