"""Any URDF arm as a :class:`~mpcarm.model.base.RobotModel`, through Pinocchio's rigid-body algorithms.

``crba`` (M, its upper triangle mirrored), ``computeGeneralizedGravity`` (g),
``computeCoriolisMatrix`` (C, with ``C qd`` the Coriolis torque), ``nonLinearEffects``
(``N qd + g``), ``rnea`` and ``aba`` (inverse and forward dynamics), ``framesForwardKinematics`` and
``computeFrameJacobian`` (frames, LOCAL_WORLD_ALIGNED) and ``getFrameClassicalAcceleration`` after a
forward pass at zero acceleration (``Jdot qd``). Joints may be locked at given values
(``buildReducedModel``: a Panda's fingers, a gripper); what remains must be revolute or prismatic
joints with ``nq == nv``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pinocchio as pin

from mpcarm import _validate
from mpcarm.arm.dynamics import GRAVITY
from mpcarm.exceptions import ModelError, ParameterError
from mpcarm.model import urdf_edit
from mpcarm.model.base import RobotModel

_SUPPORTED = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
              "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
"""Pinocchio joint types of a serial arm (one position coordinate, its derivative the velocity)."""

_CONTINUOUS = {"JointModelRUBX", "JointModelRUBY", "JointModelRUBZ", "JointModelRevoluteUnboundedUnaligned"}
"""Pinocchio's continuous (unbounded revolute) joints: nq = 2 (cos, sin), nv = 1."""


def _readonly(a: object) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _parse(xml: str, where: str) -> ET.Element:
    """The URDF's XML tree, or a ModelError saying where the XML is broken (urdfdom does not)."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise ModelError("urdf", f"{where} is not well-formed XML ({exc})", xml[:200]) from exc
    if root.tag != "robot":
        raise ModelError("urdf", f"{where} is not a URDF: its root element is <{root.tag}>, not <robot>", root.tag)
    return root


def _continuous_as_revolute(root: ET.Element) -> dict[str, tuple[bool, bool]]:
    """Turn every ``continuous`` joint of the tree ``revolute``; {name: (has velocity, has effort limit)}.

    urdfdom reads no infinite limits, so the position limits written are placeholders that
    :class:`PinocchioModel` replaces by ``-inf``, ``inf`` (and the missing speed, effort limits by ``inf``).
    """
    changed = {}
    for joint in root.iter("joint"):
        if joint.get("type") == "continuous":
            joint.set("type", "revolute")
            limit = joint.find("limit")
            changed[joint.get("name", "")] = (limit is not None, limit is not None)
            if limit is None:
                limit = ET.SubElement(joint, "limit", velocity="0", effort="0")
            limit.set("lower", "0")
            limit.set("upper", "0")
    return changed


class PinocchioModel(RobotModel):
    """A serial arm read from a URDF, its algorithms Pinocchio's.

    Parameters
    ----------
    urdf : str or pathlib.Path
        A URDF file, or the URDF document itself (a string starting with ``<``).
    locked_joints : mapping of str to float, optional
        Joints to lock, by name, at the given positions (rad or m); they leave the model (its ``q``)
        and their links ride on their parents. A locked continuous joint takes its angle (rad).
    continuous : {"refuse", "revolute"}
        What to do with a ``continuous`` joint that is not locked: refuse it (Pinocchio gives it
        two position coordinates, cos and sin), or read it as a revolute joint without position
        limits (one angle, ``q_min = -inf``, ``q_max = inf``).

        A joint's ``velocity`` or ``effort`` of 0 (or less) in the URDF, which URDF writers use for
        a limit they do not know, is read as no limit (``inf``), as is a missing one.
    gravity : float
        Gravity (m/s^2), along ``-z`` of the URDF's root link; the paper's standard gravity by
        default (a URDF does not say).

    Attributes
    ----------
    model : pinocchio.Model
        The (reduced) Pinocchio model.
    data : pinocchio.Data
        Its work space: one per model, so a PinocchioModel is not to be shared between threads.

    Raises
    ------
    ModelError
        The URDF does not parse (``field == "urdf"``), a joint to lock is missing
        (``"locked_joints"``), or a remaining joint is not revolute or prismatic
        (``"joint '<name>'"``), or ``nq != nv``.
    """

    def __init__(self, urdf: str | Path, locked_joints: Mapping[str, float] | None = None, *,
                 continuous: str = "refuse", gravity: float = GRAVITY) -> None:
        if continuous not in ("refuse", "revolute"):
            raise ParameterError("continuous", f"must be 'refuse' or 'revolute', got {continuous!r}", continuous)
        g0 = _validate.number("gravity", gravity)
        xml, where = urdf_edit.read_urdf(urdf)
        root = _parse(xml, where)
        unbounded = _continuous_as_revolute(root) if continuous == "revolute" else {}
        if unbounded:
            xml = ET.tostring(root, encoding="unicode")
        try:
            full = pin.buildModelFromXML(xml)
        except (ValueError, RuntimeError) as exc:
            raise ModelError("urdf", f"{where} is not a valid URDF model ({exc}; urdfdom's message is on "
                             "stderr)", xml[:200]) from exc
        for name, (has_velocity, has_effort) in unbounded.items():
            i = full.joints[full.getJointId(name)].idx_q
            full.lowerPositionLimit[i], full.upperPositionLimit[i] = -math.inf, math.inf
            if not has_velocity:
                full.velocityLimit[i] = math.inf
            if not has_effort:
                full.effortLimit[i] = math.inf
        for name in ("velocityLimit", "effortLimit"):  # 0: a limit the URDF does not state
            values = np.array(getattr(full, name), dtype=float)
            values[values <= 0] = math.inf
            setattr(full, name, values)
        model = self._lock(full, dict(locked_joints or {}), where)
        self._check_joints(model, where)
        model.gravity.linear = np.array([0.0, 0.0, -g0])
        self._setup(model)

    def _setup(self, model: pin.Model) -> None:
        """Attributes and work space of a checked Pinocchio model."""
        self.model = model
        self.data = model.createData()
        self.name = model.name
        self.joint_names = tuple(model.names[1:])
        self.frame_names = tuple(dict.fromkeys(f.name for f in model.frames))
        self.q_min = _readonly(model.lowerPositionLimit)
        self.q_max = _readonly(model.upperPositionLimit)
        self.qd_max = _readonly(model.velocityLimit)
        self.tau_max = _readonly(model.effortLimit)
        self.gravity_vector = _readonly(model.gravity.linear)
        self._frame_ids = {name: model.getFrameId(name) for name in self.frame_names}
        self._zero = np.zeros(model.nv)
        lower = np.tril_indices(model.nv, -1)
        self._lower = np.ravel_multi_index(lower, (model.nv, model.nv))
        self._upper = np.ravel_multi_index(lower[::-1], (model.nv, model.nv))
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    # -- construction ---------------------------------------------------------------------
    def modified(self, payload: float = 0.0, frame: str | None = None, mass_scale: float = 1.0) -> PinocchioModel:
        """A copy of this arm with its link masses scaled and a point payload added.

        Parameters
        ----------
        payload : float
            A point mass (kg) rigidly fixed at the origin of ``frame``, >= 0, merged into the
            inertia of the joint that carries the frame (no rotational inertia of its own).
        frame : str, optional
            Where the payload sits; required when ``payload > 0``.
        mass_scale : float
            Every link's mass and rotational inertia times this, > 0 (the centres of mass stay):
            a model mismatch. Applied before the payload is added.

        Returns
        -------
        PinocchioModel
            A new model (this one is unchanged), with the same joints, frames and limits.

        Raises
        ------
        ParameterError
            ``payload < 0``, ``mass_scale <= 0``, or either not finite; a payload without a frame.
        ModelError
            ``frame`` is not a frame of the model.
        """
        m = _validate.number("payload", payload, lower=0.0)
        s = _validate.number("mass_scale", mass_scale, lower=0.0, strict=True)
        model = pin.Model(self.model)
        if s != 1.0:
            for i in range(1, model.njoints):
                body = model.inertias[i]
                model.inertias[i] = pin.Inertia(body.mass * s, body.lever.copy(), body.inertia * s)
        if m > 0.0:
            if frame is None:
                raise ParameterError("frame", "a payload needs the frame it sits at", frame)
            f = model.frames[self._frame_ids[self._frame(frame)]]
            point = pin.Inertia(m, np.zeros(3), np.zeros((3, 3)))
            model.inertias[f.parentJoint] = model.inertias[f.parentJoint] + f.placement.act(point)
        out = object.__new__(type(self))
        out._setup(model)
        out.name = self.name
        return out

    @staticmethod
    def _lock(model: pin.Model, locked: dict[str, float], where: str) -> pin.Model:
        if not locked:
            return model
        q_ref = pin.neutral(model)
        ids = []
        for name, value in locked.items():
            if not model.existJointName(name):
                known = ", ".join(model.names[1:])
                raise ModelError("locked_joints", f"{model.name} ({where}) has no joint {name!r} to lock; its joints "
                                 f"are: {known}", name)
            value = _validate.number(f"locked_joints[{name!r}]", value)
            jid = model.getJointId(name)
            joint = model.joints[jid]
            if joint.nq == 1:
                q_ref[joint.idx_q] = value
            elif joint.shortname() in _CONTINUOUS:
                q_ref[joint.idx_q:joint.idx_q + 2] = (math.cos(value), math.sin(value))
            else:
                raise ModelError(f"joint {name!r}", f"cannot lock a {joint.shortname()} (nq = {joint.nq}) at "
                                 "one value", name)
            ids.append(jid)
        return pin.buildReducedModel(model, sorted(ids), q_ref)

    @staticmethod
    def _check_joints(model: pin.Model, where: str) -> None:
        for jid in range(1, model.njoints):
            kind = model.joints[jid].shortname()
            if kind in _SUPPORTED:
                continue
            name = model.names[jid]
            if kind in _CONTINUOUS:
                hint = ("a continuous joint has two position coordinates in Pinocchio (cos, sin); lock it, or "
                        "pass continuous='revolute' to read it as a revolute joint without limits")
            else:
                hint = "only revolute and prismatic joints are supported (a fully actuated serial arm)"
            raise ModelError(f"joint {name!r}", f"{model.name} ({where}): joint {name!r} is a {kind}; {hint}", name)
        if model.nq != model.nv:
            raise ModelError("urdf", f"{model.name} ({where}) has nq = {model.nq} != nv = {model.nv}", model.nq)

    # -- dynamics -------------------------------------------------------------------------
    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(M, C, g)`` by ``crba`` (mirrored), ``computeCoriolisMatrix`` and ``computeGeneralizedGravity``.

        No input checks (the controller's hot path): ``q``, ``qd`` float arrays of shape (nq,).
        Shapes (nq, nq), (nq, nq), (nq,); new arrays.
        """
        model, data = self.model, self.data
        M = pin.crba(model, data, q).copy()
        flat = M.reshape(-1)
        flat[self._lower] = flat[self._upper]
        C = pin.computeCoriolisMatrix(model, data, q, qd).copy()
        g = pin.computeGeneralizedGravity(model, data, q).copy()
        return M, C, g

    def mass_matrix(self, q: object) -> np.ndarray:
        """M(q) by ``crba``, its upper triangle mirrored; shape (nq, nq)."""
        M = pin.crba(self.model, self.data, self._vector(q, "q")).copy()
        flat = M.reshape(-1)
        flat[self._lower] = flat[self._upper]  # the strict lower triangle from the upper one
        return M

    def gravity(self, q: object) -> np.ndarray:
        """g(q) by ``computeGeneralizedGravity``, shape (nq,) (N m or N)."""
        return pin.computeGeneralizedGravity(self.model, self.data, self._vector(q, "q")).copy()

    def nonlinear_effects(self, q: object, qd: object) -> np.ndarray:
        """``N qd + g`` by ``nonLinearEffects``, shape (nq,) (N m or N)."""
        return pin.nonLinearEffects(self.model, self.data, self._vector(q, "q"), self._vector(qd, "qd")).copy()

    def forward_dynamics(self, q: object, qd: object, tau: object) -> np.ndarray:
        """Joint accelerations by ``aba``, shape (nq,)."""
        return pin.aba(self.model, self.data, self._vector(q, "q"), self._vector(qd, "qd"),
                       self._vector(tau, "tau")).copy()

    def inverse_dynamics(self, q: object, qd: object, qdd: object) -> np.ndarray:
        """Joint torques by ``rnea``, shape (nq,)."""
        return pin.rnea(self.model, self.data, self._vector(q, "q"), self._vector(qd, "qd"),
                        self._vector(qdd, "qdd")).copy()

    def potential_energy(self, q: object) -> float:
        """Gravitational potential energy (J) by ``computePotentialEnergy``, zero at z = 0."""
        return float(pin.computePotentialEnergy(self.model, self.data, self._vector(q, "q")))

    # -- frames ---------------------------------------------------------------------------
    def frame_placement(self, q: object, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and rotation (3, 3) of a frame by ``framesForwardKinematics``."""
        fid = self._frame_ids[self._frame(frame)]
        pin.framesForwardKinematics(self.model, self.data, self._vector(q, "q"))
        oMf = self.data.oMf[fid]
        return oMf.translation.copy(), oMf.rotation.copy()

    def frame_jacobian(self, q: object, frame: str) -> np.ndarray:
        """``computeFrameJacobian``, LOCAL_WORLD_ALIGNED, shape (6, nq), linear rows first."""
        fid = self._frame_ids[self._frame(frame)]
        return pin.computeFrameJacobian(self.model, self.data, self._vector(q, "q"), fid, self._lwa).copy()

    def frame_jdot_qd(self, q: object, qd: object, frame: str) -> np.ndarray:
        """``getFrameClassicalAcceleration`` at ``qdd = 0``, LOCAL_WORLD_ALIGNED, shape (6,)."""
        fid = self._frame_ids[self._frame(frame)]
        pin.forwardKinematics(self.model, self.data, self._vector(q, "q"), self._vector(qd, "qd"), self._zero)
        a = pin.getFrameClassicalAcceleration(self.model, self.data, fid, self._lwa)
        return np.concatenate([a.linear, a.angular])
