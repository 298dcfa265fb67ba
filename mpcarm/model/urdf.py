"""The paper's arm as a URDF, generated from its parameters (Table I, link inertias, limits).

Loaded through :class:`mpcarm.model.PinocchioModel` it gives the same kinematics and dynamics as
the hand-written model (:class:`mpcarm.Arm`) to round-off (``tests/test_model.py``).

How Table I becomes URDF (docs/kinematics.md has the DH convention ``T = Rz(theta) Tz(d) Tx(a) Rx(alpha)``):

* URDF link ``link<i>`` has the frame of joint i: DH frame i-1 turned by the joint. For a joint
  entering theta (joints 1-4, ``theta_i = +-q_i``) that is ``DH_{i-1} Rz(+-q_i)``: the joint's origin
  is the previous link's rest transform and its axis ``(0, 0, +-1)``. DH frame i is then
  ``link<i> * Tz(d_i) Tx(a_i) Rx(alpha_i)``, the rest transform of link i: xyz ``(a_i, 0, d_i)``,
  rpy ``(alpha_i, 0, 0)``. Joint 1's origin is ``Tz(h0)`` in ``base_link`` (the local frame x0, y0, z0).
* For the joint entering alpha (joint 5, ``alpha_5 = q5``: ``Rz(0) Tz(d5) Tx(a5) Rx(q5)``) the
  origin is the previous rest transform times ``Tz(d5) Tx(a5) Rx(alpha_off_5)``, the axis
  ``(1, 0, 0)``, and ``link5`` is DH frame 5 itself.
* Link i's centre of mass and central inertia are given in DH frame i (:class:`ArmParameters`):
  the ``<inertial>`` origin is the rest transform of link i followed by the centre of mass, xyz
  ``rest.t + rest.R c_i`` and rpy ``(alpha_i, 0, 0)``, so the inertia tensor is written unrotated,
  as the parameters give it (the inertial frame is DH frame i moved to the centre of mass).
* The operating points are fixed links: ``E`` on ``link3`` at its rest transform (DH frame 3),
  ``F`` on ``link5`` at the identity, ``T`` at ``Tx(l5)``, ``P`` at ``Tx(l5 + l6)``; with a stroke
  ``s``, ``U`` at ``(l5 + l6, 0, s)`` and ``V`` at ``(l5 + l6, 0, -s)`` (eq. 9:
  ``U = P - s R_tool e_y = P + s z5``). U and V move with the stroke, which is not a joint of the
  dynamics, so they are only written for a given ``stroke``.
* The payload, a point mass at P, is the ``<inertial>`` of link ``P`` (zero rotational inertia);
  Pinocchio merges it into link 5, as :func:`mpcarm.arm.dynamics.body_inertias` does.
* Joint limits: ``<limit lower=q_min upper=q_max velocity=qd_max effort=tau_max>``.

Numbers are written with ``repr`` (17 significant digits), so they read back exactly.

Extra wrist joints (``extra_wrist_joints=k``, a test arm for n-joint control, not the paper's):
``k`` revolute joints ``wrist1..wristk`` inserted between joint 4 and the roll joint 5, each at the
end of the previous link, their axes alternating ``y`` (a yaw of the tool) and ``z`` (a pitch),
each followed by a short link (:data:`WRIST_LINK`: a solid cylinder along x). The roll joint 5 and
the gripper link 5 follow the last of them unchanged, so the arm has ``5 + k`` joints, in the
order joint1..joint4, wrist1..wristk, joint5.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mpcarm.arm.kinematics import DHTable, check_point
from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.exceptions import ParameterError
from mpcarm.model.paper import JOINT_NAMES, NAME

WRIST_LINK = {"mass": 0.4, "length": 0.05, "radius": 0.035, "q_lim": math.pi - 0.02, "qd_max": 1.2566,
              "tau_max": 15.0}
"""The link after each extra wrist joint: mass (kg), length along x and radius (m) of a solid
cylinder, and the joint's limits (rad, rad/s, N m), those of the paper's roll joint 5."""

_EXTRA_AXES = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _num(x: float) -> str:
    x = float(x)
    return "0" if x == 0.0 else repr(x)


def _vec(v: object) -> str:
    return " ".join(_num(x) for x in np.asarray(v, dtype=float))


def _origin(parent: ET.Element, xyz: object, rpy: object = (0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=_vec(xyz), rpy=_vec(rpy))


def _inertial(link: ET.Element, mass: float, xyz: object, rpy: object, inertia: np.ndarray) -> None:
    el = ET.SubElement(link, "inertial")
    _origin(el, xyz, rpy)
    ET.SubElement(el, "mass", value=_num(mass))
    I = np.asarray(inertia, dtype=float)  # noqa: E741
    ET.SubElement(el, "inertia", ixx=_num(I[0, 0]), ixy=_num(I[0, 1]), ixz=_num(I[0, 2]),
                  iyy=_num(I[1, 1]), iyz=_num(I[1, 2]), izz=_num(I[2, 2]))


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, xyz: object, rpy: object,
           axis: object = None, limit: tuple[float, float, float, float] | None = None) -> None:
    el = ET.SubElement(robot, "joint", name=name, type=kind)
    _origin(el, xyz, rpy)
    ET.SubElement(el, "parent", link=parent)
    ET.SubElement(el, "child", link=child)
    if axis is not None:
        ET.SubElement(el, "axis", xyz=_vec(axis))
    if limit is not None:
        lo, hi, vel, eff = limit
        ET.SubElement(el, "limit", lower=_num(lo), upper=_num(hi), velocity=_num(vel), effort=_num(eff))


def _cylinder(mass: float, radius: float, length: float) -> np.ndarray:
    """Central inertia (kg m^2) of a solid cylinder along x."""
    perp = mass * (3.0 * radius**2 + length**2) / 12.0
    return np.diag([0.5 * mass * radius**2, perp, perp])


def paper_arm_urdf(params: ArmParameters | None = None, payload: float | None = None, *,
                   stroke: float | None = None, extra_wrist_joints: int = 0) -> str:
    """The paper's arm as a URDF document.

    Parameters
    ----------
    params : ArmParameters or None
        Geometry, inertias and limits; ``None`` for :meth:`ArmParameters.default`.
    payload : float or None
        Point mass at P (kg); ``None`` takes ``params.payload``.
    stroke : float or None
        Gripper stroke ``s`` (m) of the frames U and V; ``None`` writes no U and V.
    extra_wrist_joints : int
        Extra wrist joints (0 for the paper's arm); see the module's docstring.

    Returns
    -------
    str
        The URDF (XML), robot name ``mpcarm_paper_arm`` (``..._<5 + k>dof`` with extra joints);
        links ``base_link``, ``link1..link5`` and the frames ``E, F, T, P`` (and ``U, V``); joints
        ``joint1..joint5`` (and ``wrist1..wristk``).

    Raises
    ------
    ParameterError
        ``params`` not ArmParameters, a negative or non-finite payload or stroke, or
        ``extra_wrist_joints`` not an integer >= 0.
    """
    if params is None:
        params = ArmParameters.default()
    if not isinstance(params, ArmParameters):
        raise ParameterError("params", f"must be ArmParameters, got {type(params).__name__}", params)
    if payload is not None:
        params = params.replace(payload=payload)  # validated there
    if stroke is not None:
        _, stroke = check_point("U", stroke)
    k = extra_wrist_joints
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ParameterError("extra_wrist_joints", f"must be an integer >= 0, got {k!r}", k)
    k = int(k)

    dh = DHTable.from_parameters(params)
    name = NAME if k == 0 else f"{NAME}_{NJ + k}dof"
    robot = ET.Element("robot", name=name)
    robot.append(ET.Comment(
        f" Generated by mpcarm.model.urdf.paper_arm_urdf from the arm's parameters (Table I of the paper"
        f"{'' if k == 0 else f', plus {k} extra wrist joints'}). Lengths m, masses kg, inertias kg m^2, "
        "angles rad. "))
    ET.SubElement(robot, "link", name="base_link")

    # rest transform of the previous link: DH frame i-1 in the frame of link i-1, as xyz and a roll
    # about x (every rest rotation of Table I is about x)
    rest_xyz, rest_roll = np.array([0.0, 0.0, params.h0]), 0.0  # DH frame 0 = Tz(h0) in base_link
    parent = "base_link"
    for i in range(NJ):
        theta_joint = dh.alpha_gain[i] == 0.0
        if theta_joint == (dh.theta_gain[i] == 0.0):  # exactly one of theta, alpha carries q_i
            raise ParameterError("params", f"DH row {i + 1} must have the joint in theta or in alpha")
        if i == NJ - 1:  # the roll joint 5: extra wrist joints go before it
            for j in range(k):
                wname, wlink = f"wrist{j + 1}", f"wrist_link{j + 1}"
                w = WRIST_LINK
                _joint(robot, wname, "revolute", parent, wlink, rest_xyz, (rest_roll, 0.0, 0.0),
                       axis=_EXTRA_AXES[j % 2], limit=(-w["q_lim"], w["q_lim"], w["qd_max"], w["tau_max"]))
                link = ET.SubElement(robot, "link", name=wlink)
                _inertial(link, w["mass"], (w["length"] / 2, 0.0, 0.0), (0.0, 0.0, 0.0),
                          _cylinder(w["mass"], w["radius"], w["length"]))
                parent = wlink
                rest_xyz, rest_roll = np.array([w["length"], 0.0, 0.0]), 0.0
        # this link's own DH constants as xyz (a, 0, d) and a roll about x
        own_xyz = np.array([dh.a[i], 0.0, dh.d[i]])
        own_roll = float(dh.alpha_off[i])
        if theta_joint:
            joint_xyz, joint_roll = rest_xyz, rest_roll
            axis = (0.0, 0.0, float(dh.theta_gain[i]))
            link_rest_xyz, link_rest_roll = own_xyz, own_roll
        else:  # Rz(0) Tz(d) Tx(a) Rx(alpha_off) Rx(g q): the joint after the constant part
            c, s = math.cos(rest_roll), math.sin(rest_roll)
            joint_xyz = rest_xyz + np.array([own_xyz[0], c * own_xyz[1] - s * own_xyz[2],
                                             s * own_xyz[1] + c * own_xyz[2]])
            joint_roll = rest_roll + own_roll
            axis = (float(dh.alpha_gain[i]), 0.0, 0.0)
            link_rest_xyz, link_rest_roll = np.zeros(3), 0.0
        lname = f"link{i + 1}"
        _joint(robot, JOINT_NAMES[i], "revolute", parent, lname, joint_xyz, (joint_roll, 0.0, 0.0), axis=axis,
               limit=(params.q_min[i], params.q_max[i], params.qd_max[i], params.tau_max[i]))
        link = ET.SubElement(robot, "link", name=lname)
        c, s = math.cos(link_rest_roll), math.sin(link_rest_roll)
        R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        _inertial(link, params.masses[i], link_rest_xyz + R @ params.coms[i], (link_rest_roll, 0.0, 0.0),
                  params.inertias[i])
        if i == 2:  # the wrist E: DH frame 3
            _fixed_frame(robot, "E", lname, link_rest_xyz, (link_rest_roll, 0.0, 0.0))
        parent = lname
        rest_xyz, rest_roll = link_rest_xyz, link_rest_roll

    reach = params.l5 + params.l6
    points = {"F": (0.0, 0.0, 0.0), "T": (params.l5, 0.0, 0.0), "P": (reach, 0.0, 0.0)}
    if stroke is not None:
        points |= {"U": (reach, 0.0, stroke), "V": (reach, 0.0, -stroke)}
    for point, xyz in points.items():
        link = _fixed_frame(robot, point, parent, xyz, (0.0, 0.0, 0.0))
        if point == "P" and params.payload > 0.0:
            _inertial(link, params.payload, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), np.zeros((3, 3)))
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def _fixed_frame(robot: ET.Element, name: str, parent: str, xyz: object, rpy: object) -> ET.Element:
    """A link ``name`` fixed to ``parent`` (an operating point); returns the link element."""
    _joint(robot, f"{name}_joint", "fixed", parent, name, xyz, rpy)
    return ET.SubElement(robot, "link", name=name)


def write_paper_arm_urdf(path: str | Path, params: ArmParameters | None = None, payload: float | None = None,
                         **options: object) -> Path:
    """Write :func:`paper_arm_urdf` to ``path`` (atomically: a temporary file, then a rename).

    ``options`` are the keywords of :func:`paper_arm_urdf` (``stroke``, ``extra_wrist_joints``).

    Returns
    -------
    pathlib.Path
        The path written.
    """
    text = paper_arm_urdf(params, payload, **options)  # type: ignore[arg-type]
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path
