"""Edits of URDF documents, pure XML (:mod:`xml.etree`), for any URDF.

Each function takes the URDF text and returns a new URDF text; none needs Pinocchio or MuJoCo,
so the same edited document can be read by both (:class:`mpcarm.model.PinocchioModel` and
:class:`mpcarm.simulation.MujocoPlant`):

* :func:`lock_joints`: a joint becomes ``fixed`` at a given position, its motion folded into its
  ``<origin>`` (the same kinematics and dynamics as Pinocchio's ``buildReducedModel``);
* :func:`add_payload`: a point mass rigidly attached to a link, as a new fixed child link;
* :func:`strip_geometry`: no ``<visual>`` and ``<collision>`` (a simulator then needs no meshes);
* :func:`resolve_package_uris`: ``package://NAME/...`` mesh names made absolute file names;
* :func:`movable_joints`: the revolute, continuous and prismatic joints in Pinocchio's order;
* :func:`read_urdf`: the text of a URDF file (or of the text itself).

Conventions of URDF used here: a joint's placement in its parent link is ``<origin xyz rpy>``
with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; a revolute or continuous joint turns its child about
``<axis xyz>`` (default ``1 0 0``, normalised here as Pinocchio and MuJoCo do) *after* the origin,
a prismatic joint translates its child along it. Numbers are written with ``repr`` (17 significant
digits), so they read back exactly. The output has no XML comments (:mod:`xml.etree` drops them).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from mpcarm import _validate
from mpcarm.exceptions import ModelError, ParameterError

MOVABLE = ("revolute", "continuous", "prismatic")
"""URDF joint types with one coordinate (the joints of a serial arm)."""

_DROPPED_WHEN_FIXED = ("axis", "limit", "dynamics", "mimic", "calibration", "safety_controller")
"""Children of a joint that mean nothing once it is fixed (removed by :func:`lock_joints`)."""


# -- parsing ----------------------------------------------------------------------------------
def parse_urdf(xml: str) -> ET.Element:
    """The ``<robot>`` element of a URDF text, or a ModelError saying what is wrong.

    Parameters
    ----------
    xml : str
        The URDF document (text, not a file name).

    Returns
    -------
    xml.etree.ElementTree.Element
        Its root, ``<robot>``.

    Raises
    ------
    ModelError
        ``xml`` is not a string, not well-formed XML, or its root is not ``<robot>`` (``field == "urdf"``).
    """
    if not isinstance(xml, str):
        raise ModelError("urdf", f"must be the URDF text (a str), got {type(xml).__name__}", xml)
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise ModelError("urdf", f"the URDF text is not well-formed XML ({exc})", xml[:200]) from exc
    if root.tag != "robot":
        raise ModelError("urdf", f"the URDF text's root element is <{root.tag}>, not <robot>", root.tag)
    return root


def read_urdf(urdf: str | os.PathLike[str]) -> tuple[str, str]:
    """The text of a URDF given as a file or as its text, and how to name it in a message.

    Parameters
    ----------
    urdf : str or path-like
        A URDF file, or the URDF document itself (a string starting with ``<``).

    Returns
    -------
    text : str
        The document.
    where : str
        ``"the URDF text"`` or the file's path.

    Raises
    ------
    ModelError
        Not a str or path, a file that does not exist or cannot be read (``field == "urdf"``).
    """
    if isinstance(urdf, str) and urdf.lstrip().startswith("<"):
        return urdf, "the URDF text"
    if not isinstance(urdf, (str, os.PathLike)):
        raise ModelError("urdf", f"must be a URDF file or its text, got {type(urdf).__name__}", urdf)
    path = Path(urdf)
    try:
        return path.read_text(), str(path)
    except FileNotFoundError as exc:
        raise ModelError("urdf", f"no such URDF file: {path}", str(path)) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError("urdf", f"cannot read URDF file {path}: {exc}", str(path)) from exc


def _text(root: ET.Element) -> str:
    return ET.tostring(root, encoding="unicode")


def _num(x: float) -> str:
    return repr(float(x))


def _vec(v: Iterable[float]) -> str:
    return " ".join(_num(x) for x in v)


def _floats(text: str | None, n: int, default: Sequence[float], where: str) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    try:
        v = np.array([float(s) for s in text.split()], dtype=float)
    except ValueError as exc:
        raise ModelError("urdf", f"{where}: {text!r} is not {n} numbers", text) from exc
    if v.shape != (n,) or not np.isfinite(v).all():
        raise ModelError("urdf", f"{where}: {text!r} is not {n} finite numbers", text)
    return v


def _joints(root: ET.Element) -> dict[str, ET.Element]:
    return {j.get("name", ""): j for j in root.findall("joint")}


def _links(root: ET.Element) -> dict[str, ET.Element]:
    return {link.get("name", ""): link for link in root.findall("link")}


def _names(names: Iterable[str]) -> str:
    return ", ".join(names) or "(none)"


# -- rotations --------------------------------------------------------------------------------
def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF's ``R = Rz(yaw) Ry(pitch) Rx(roll)`` of ``rpy = (roll, pitch, yaw)`` (rad), shape (3, 3)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_rpy(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) with ``rpy_matrix(rpy) == R``, shape (3,); exact to round-off at any pitch.

    Pitch and yaw from the first column; roll from what ``Rz(yaw) Ry(pitch)`` leaves of ``R`` (so
    near pitch = +-pi/2, where yaw is ill-determined, roll takes up the rest and ``R`` is still
    reproduced to round-off).
    """
    R = np.asarray(R, dtype=float)
    cp = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cp)
    yaw = math.atan2(R[1, 0], R[0, 0])
    rest = rpy_matrix((0.0, pitch, yaw)).T @ R  # = Rx(roll)
    roll = math.atan2(rest[2, 1], rest[1, 1])
    return np.array([roll, pitch, yaw])


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit vector ``axis`` (Rodrigues)."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _origin(joint: ET.Element, where: str) -> tuple[np.ndarray, np.ndarray]:
    origin = joint.find("origin")
    if origin is None:
        return np.zeros(3), np.eye(3)
    xyz = _floats(origin.get("xyz"), 3, (0.0, 0.0, 0.0), f"{where} origin xyz")
    rpy = _floats(origin.get("rpy"), 3, (0.0, 0.0, 0.0), f"{where} origin rpy")
    return xyz, rpy_matrix(rpy)


def _set_origin(joint: ET.Element, xyz: np.ndarray, R: np.ndarray) -> None:
    origin = joint.find("origin")
    if origin is None:
        origin = ET.Element("origin")
        joint.insert(0, origin)
    origin.attrib.clear()
    origin.set("xyz", _vec(xyz))
    origin.set("rpy", _vec(matrix_rpy(R)))


def joint_axis(joint: ET.Element) -> np.ndarray:
    """The unit axis of a URDF ``<joint>`` element (``1 0 0`` when it has none), shape (3,).

    Raises
    ------
    ModelError
        The axis is malformed or of zero length.
    """
    name = joint.get("name", "")
    axis = joint.find("axis")
    a = _floats(None if axis is None else axis.get("xyz"), 3, (1.0, 0.0, 0.0), f"joint {name!r} axis")
    norm = float(np.linalg.norm(a))
    if not norm > 0.0:
        raise ModelError(f"joint {name!r}", f"joint {name!r} has a zero axis", name)
    return a / norm


# -- the edits --------------------------------------------------------------------------------
def lock_joints(xml: str, values: Mapping[str, float]) -> str:
    """Lock joints at given positions: each becomes ``fixed``, its motion folded into its origin.

    A revolute or continuous joint at angle ``q`` places its child at ``origin * Rot(axis, q)``, a
    prismatic one at ``origin * Trans(q axis)``; that product becomes the fixed joint's
    ``<origin>``, and the joint's ``axis``, ``limit``, ``dynamics``, ``mimic``, ``calibration`` and
    ``safety_controller`` are dropped. The result has the kinematics and dynamics of
    :class:`mpcarm.model.PinocchioModel` with ``locked_joints=values`` (Pinocchio's
    ``buildReducedModel``), to round-off; the joint keeps its name (a frame of that name remains).

    Parameters
    ----------
    xml : str
        The URDF text.
    values : mapping of str to float
        Joint name to position (rad or m). An empty mapping returns the text re-serialised.

    Returns
    -------
    str
        The edited URDF text.

    Raises
    ------
    ModelError
        A joint the URDF does not have (the message lists the movable ones), a joint that is not
        revolute, continuous or prismatic (``field == "joint '<name>'"``), or a malformed URDF.
    ParameterError
        A position that is not a finite number.
    """
    root = parse_urdf(xml)
    if not isinstance(values, Mapping):
        raise ParameterError("locked_joints", f"must map joint names to positions, got {type(values).__name__}",
                             values)
    joints = _joints(root)
    robot = root.get("name", "the robot")
    for name, value in values.items():
        joint = joints.get(name)
        if joint is None:
            movable = [n for n, j in joints.items() if j.get("type") in MOVABLE]
            raise ModelError("locked_joints", f"{robot} has no joint {name!r} to lock; its movable joints are: "
                             f"{_names(movable)}", name)
        kind = joint.get("type")
        if kind not in MOVABLE:
            raise ModelError(f"joint {name!r}", f"{robot}: joint {name!r} is {kind!r}; only revolute, continuous "
                             "and prismatic joints can be locked at one value", name)
        q = _validate.number(f"locked_joints[{name!r}]", value)
        xyz, R = _origin(joint, f"joint {name!r}")
        axis = joint_axis(joint)
        if kind == "prismatic":
            xyz = xyz + R @ (q * axis)
        else:
            R = R @ _axis_rotation(axis, q)
        _set_origin(joint, xyz, R)
        joint.set("type", "fixed")
        for tag in _DROPPED_WHEN_FIXED:
            for child in joint.findall(tag):
                joint.remove(child)
    return _text(root)


def add_payload(xml: str, link: str, mass: float, xyz: Sequence[float] = (0.0, 0.0, 0.0), *,
                name: str | None = None) -> str:
    """Attach a point mass rigidly to a link, as a new link on a new fixed joint.

    The new link ``name`` (default ``"<link>_payload"``, numbered if taken) has its frame at
    ``xyz`` in the frame of ``link`` (same orientation) and an ``<inertial>`` of mass ``mass`` at
    its origin with zero rotational inertia; its joint is ``"<name>_joint"``.

    Parameters
    ----------
    xml : str
        The URDF text.
    link : str
        The link that carries the mass, or a joint (its child link, whose frame is the joint's).
    mass : float
        Mass (kg), >= 0.
    xyz : sequence of 3 floats
        Position of the mass in the frame of ``link`` (m).
    name : str, optional
        Name of the new link; it must not be a link or joint of the URDF yet.

    Returns
    -------
    str
        The edited URDF text.

    Raises
    ------
    ModelError
        ``link`` is neither a link nor a joint of the URDF (the message lists the links), or
        ``name`` is taken.
    ParameterError
        A negative or non-finite mass, or ``xyz`` not three finite numbers.
    """
    root = parse_urdf(xml)
    m = _validate.number("payload", mass, lower=0.0)
    p = _validate.joint_vector("payload xyz", xyz, 3, scalar_ok=False)
    links, joints = _links(root), _joints(root)
    robot = root.get("name", "the robot")
    if link in links:
        parent = link
    elif link in joints:
        child = joints[link].find("child")
        parent = "" if child is None else child.get("link", "")
    else:
        raise ModelError("payload_frame", f"{robot} has no link or joint {link!r} to carry the payload; its links "
                         f"are: {_names(links)}", link)
    if name is None:
        name, k = f"{parent}_payload", 2
        while name in links or name in joints or f"{name}_joint" in joints:
            name, k = f"{parent}_payload_{k}", k + 1
    elif not isinstance(name, str) or not name or name in links or name in joints or f"{name}_joint" in joints:
        raise ModelError("name", f"{robot}: the payload link's name {name!r} is empty or already taken", name)
    new = ET.SubElement(root, "link", name=name)
    inertial = ET.SubElement(new, "inertial")
    ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=_num(m))
    ET.SubElement(inertial, "inertia", ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")
    joint = ET.SubElement(root, "joint", name=f"{name}_joint", type="fixed")
    ET.SubElement(joint, "origin", xyz=_vec(p), rpy="0 0 0")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=name)
    return _text(root)


def strip_geometry(xml: str) -> str:
    """Remove every ``<visual>`` and ``<collision>`` of every link (the inertials stay).

    Parameters
    ----------
    xml : str
        The URDF text.

    Returns
    -------
    str
        The URDF text without geometry: a simulator loads it without mesh files.
    """
    root = parse_urdf(xml)
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for child in link.findall(tag):
                link.remove(child)
    return _text(root)


def resolve_package_uris(xml: str, package_dirs: Iterable[str | os.PathLike[str]]) -> str:
    """Replace ``package://NAME/rest`` file names (meshes) by absolute paths ``DIR/NAME/rest``.

    The first of ``package_dirs`` where ``DIR/NAME/rest`` exists wins (ROS's and Pinocchio's
    ``package_dirs`` convention); a name found in none is left as it is.

    Parameters
    ----------
    xml : str
        The URDF text.
    package_dirs : iterable of path-like
        Directories that hold packages (e.g. :func:`mpcarm.model.robots.package_dirs`).

    Returns
    -------
    str
        The URDF text with the file names it could resolve made absolute.
    """
    root = parse_urdf(xml)
    dirs = [Path(d) for d in package_dirs]
    for element in root.iter():
        uri = element.get("filename")
        if uri is None or not uri.startswith("package://"):
            continue
        rel = uri[len("package://"):]
        for d in dirs:
            candidate = d / rel
            if candidate.is_file():
                element.set("filename", str(candidate.resolve()))
                break
    return _text(root)


def movable_joints(xml: str) -> tuple[str, ...]:
    """The URDF's revolute, continuous and prismatic joints, in Pinocchio's order of ``q``.

    Pinocchio (through urdfdom) numbers the joints depth-first from the root link, the children of
    a link in the order of their joints' names; this reproduces that order.

    Parameters
    ----------
    xml : str
        The URDF text.

    Returns
    -------
    tuple of str
        The joint names.

    Raises
    ------
    ModelError
        The URDF is malformed, or its links do not form one tree (no root or several roots).
    """
    root = parse_urdf(xml)
    children: dict[str, list[tuple[str, str, str]]] = {}
    has_parent: set[str] = set()
    for joint in root.findall("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            raise ModelError("urdf", f"joint {joint.get('name')!r} has no parent or no child link", joint.get("name"))
        p, c = parent.get("link", ""), child.get("link", "")
        children.setdefault(p, []).append((joint.get("name", ""), joint.get("type", ""), c))
        has_parent.add(c)
    roots = [link.get("name", "") for link in root.findall("link") if link.get("name") not in has_parent]
    if len(roots) != 1:
        raise ModelError("urdf", f"the URDF's links must form one tree; links without a parent: {_names(roots)}",
                         roots)
    order: list[str] = []
    stack = list(reversed(sorted(children.get(roots[0], []))))
    while stack:  # pre-order, depth-first; siblings by joint name (urdfdom keeps its joints in a sorted map)
        name, kind, child = stack.pop()
        if kind in MOVABLE:
            order.append(name)
        stack.extend(reversed(sorted(children.get(child, []))))
    return tuple(order)
