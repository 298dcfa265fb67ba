"""A second, independent plant: the arm simulated by MuJoCo, with the interface of :class:`~mpcarm.simulation.Plant`.

:class:`MujocoPlant` reads the same URDF as the controller's :class:`~mpcarm.model.PinocchioModel`
(or an MJCF file of the same arm) and steps it with MuJoCo's own integrator, so a closed loop can
be checked against rigid-body code that shares nothing with Pinocchio.

How the URDF becomes a MuJoCo model
-----------------------------------
1. The joints to lock are made fixed (:func:`mpcarm.model.urdf_edit.lock_joints`, the same
   kinematics and dynamics as Pinocchio's ``buildReducedModel``), the payload is added as a point
   mass on a fixed child link (:func:`~mpcarm.model.urdf_edit.add_payload`), and the geometry is
   removed (:func:`~mpcarm.model.urdf_edit.strip_geometry`: no meshes needed; with
   ``contacts=True`` the collision geometry stays, its ``package://`` names resolved through
   ``package_dirs``). A continuous joint loses the position limits its ``<limit>`` may carry (an
   unbounded hinge, as :class:`~mpcarm.model.PinocchioModel` reads it).
2. A ``<mujoco><compiler .../></mujoco>`` element makes MuJoCo's URDF import keep the URDF's
   inertias as they are: ``fusestatic="false"`` (every link stays a body, so every link can carry a
   payload), ``inertiafromgeom="false"`` (a link without ``<inertial>`` has no mass, as in
   Pinocchio, rather than one computed from its geometry), ``balanceinertia="false"`` (an inertia
   is never altered; MuJoCo refuses one that breaks the triangle inequality, a ModelError here),
   ``discardvisual="true"``. MuJoCo's import adds no armature and reads ``<dynamics damping friction>``
   as joint damping and dry friction (``frictionloss``), ``<limit lower upper>`` as joint ranges
   (hard stops: constraints that act only beyond the range, so M and g are untouched) and
   ``<limit effort>`` as the joint's actuator force range. ``tests/test_mujoco_plant.py`` checks
   that M(q) and g(q) equal Pinocchio's to round-off.
3. Torques are applied by one ``motor`` actuator per joint (gear 1) whose ``ctrlrange`` is
   ``+-effort`` of the URDF: **MuJoCo saturates the torque** (the control is clamped), the joint's
   actuator force range clamps it again at the same value. A URDF effort of 0 or none means no
   limit (MuJoCo's reading). An MJCF's own actuators are removed (its position servos would not
   take torques); its limits are still the URDF's.
4. Options: the sampling period ``Ts`` is ``substeps`` MuJoCo steps of ``Ts / substeps`` with the
   chosen integrator (RK4 by default), gravity ``[0, 0, -gravity]``, contacts off unless
   ``contacts=True``, and MuJoCo's auto-reset off (a diverged state is reported, not silently
   replaced by the initial one).

Each period the torque is held (zero-order hold) and the period is integrated twice from the same
state: with ``substeps`` steps (the result) and with ``2 substeps`` steps of half the size. For an
integrator of order p (4 for RK4, 1 for the Euler and implicit ones) the error of the result is
about ``|x_n - x_2n| 2^p / (2^p - 1)`` (Richardson), which :meth:`MujocoPlant.step` returns (the
inf-norm over the state). It is honest where the motion is smooth; at a joint's hard stop or with
dry friction (constraints) it is the measured difference, a rough indicator.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpcarm import _validate
from mpcarm.arm.dynamics import GRAVITY
from mpcarm.exceptions import ModelError, ParameterError, SimulationError
from mpcarm.model import urdf_edit

INTEGRATORS = {"RK4": 4, "Euler": 1, "implicit": 1, "implicitfast": 1}
"""MuJoCo integrators a MujocoPlant can use, and their order (the error estimate's Richardson factor)."""

COMPILER = {"fusestatic": "false", "inertiafromgeom": "false", "balanceinertia": "false", "discardvisual": "true"}
"""The ``<compiler>`` attributes given to MuJoCo's URDF import (see the module's docstring)."""


def _import_mujoco() -> Any:
    try:
        import mujoco
    except ImportError as exc:
        raise ModelError("mujoco", "MuJoCo is not installed; install the extra: pip install 'mpcarm[mujoco]'",
                         None) from exc
    return mujoco


def _for_mujoco(xml: str, contacts: bool, package_dirs: Sequence[str | os.PathLike[str]]) -> str:
    """The URDF text as MuJoCo is to read it: geometry, continuous joints' ranges, compiler options."""
    if contacts:
        xml = urdf_edit.resolve_package_uris(xml, package_dirs)
    else:
        xml = urdf_edit.strip_geometry(xml)
    root = urdf_edit.parse_urdf(xml)
    for link in root.iter("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for joint in root.findall("joint"):
        limit = joint.find("limit")
        if joint.get("type") == "continuous" and limit is not None:
            limit.attrib.pop("lower", None)
            limit.attrib.pop("upper", None)
    section = root.find("mujoco")
    if section is None:
        section = ET.SubElement(root, "mujoco")
    compiler = section.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(section, "compiler")
    for key, value in COMPILER.items():
        compiler.set(key, value)
    return ET.tostring(root, encoding="unicode")


def _effort_limits(xml: str, joints: Sequence[str]) -> np.ndarray:
    """``<limit effort>`` of each joint (N m or N); ``inf`` where it is 0, absent or not a number."""
    found = {j.get("name", ""): j for j in urdf_edit.parse_urdf(xml).findall("joint")}
    out = np.full(len(joints), math.inf)
    for i, name in enumerate(joints):
        limit = found[name].find("limit")
        try:
            effort = abs(float(limit.get("effort", "0"))) if limit is not None else 0.0
        except ValueError:
            effort = 0.0
        if math.isfinite(effort) and effort > 0.0:
            out[i] = effort
    return out


class MujocoPlant:
    """The arm simulated by MuJoCo, under a zero-order-hold torque, saturated at the URDF's effort limits.

    Parameters
    ----------
    urdf : str or path-like
        The arm's URDF file, or its text: the joints, their order and the torque limits; the
        model itself too unless ``mjcf`` is given.
    Ts : float
        Sampling period (s), the time the torque is held.
    substeps : int
        MuJoCo steps per period (its time step is ``Ts / substeps``); the error estimate runs
        twice as many as well.
    locked_joints : mapping of str to float, optional
        Joints to lock at these positions (rad or m), as :class:`~mpcarm.model.PinocchioModel`'s
        ``locked_joints`` (URDF only; an MJCF must not have them).
    payload : float
        A point mass (kg) rigidly attached to ``payload_frame``, which the controller's model may not know of.
    payload_frame : str, optional
        The link (or joint) that carries it; required when ``payload > 0``.
    payload_xyz : sequence of 3 floats
        Where the mass sits in that link's frame (m).
    mjcf : str or path-like, optional
        An MJCF file to simulate instead of the URDF; its hinge and slide joints must be the
        URDF's (unlocked) joints, by name.
    contacts : bool
        Let MuJoCo compute contacts between the links' collision geometry (off by default: the
        geometry is not even loaded).
    joint_names : sequence of str, optional
        The order of the joints in the state ``x = [q, qd]`` and in ``tau`` (pass
        ``model.joint_names`` of the controller's model); default the URDF's movable joints in
        Pinocchio's order (:func:`~mpcarm.model.urdf_edit.movable_joints`).
    integrator : {"RK4", "Euler", "implicit", "implicitfast"}
        MuJoCo's integrator.
    gravity : float
        Gravity (m/s^2) along ``-z`` of the root, that of :class:`~mpcarm.model.PinocchioModel` by default.
    package_dirs : sequence of path-like
        With ``contacts=True``: the folders that resolve ``package://`` mesh names
        (:func:`mpcarm.model.robots.package_dirs` for the robots of ``example-robot-data``).

    Attributes
    ----------
    name : str
        The MuJoCo model's name (the URDF's robot name).
    nj : int
        Joints; the state ``x = [q, qd]`` has ``2 nj`` entries.
    Ts : float
        Sampling period (s).
    substeps : int
        MuJoCo steps per period.
    joint_names : tuple of str
        The joints in the order of ``q`` and ``tau``.
    tau_max : numpy.ndarray, shape (nj,)
        The torque limits that saturate ``tau`` (N m or N; ``inf`` for none).
    damping, frictionloss : numpy.ndarray, shape (nj,)
        MuJoCo's joint damping (N m s/rad) and dry friction (N m), from the URDF's ``<dynamics>``
        (or the MJCF).
    tau_applied : numpy.ndarray, shape (nj,)
        The torque MuJoCo applied in the last :meth:`step` (after saturation).
    model, data : mujoco.MjModel, mujoco.MjData
        The MuJoCo model and its work space (one per plant: not to be shared between threads).
    xml : str
        The URDF text MuJoCo read (empty when ``mjcf`` was given).

    Raises
    ------
    ModelError
        The URDF or MJCF cannot be read or compiled, a joint to lock or the payload's link is
        missing, ``joint_names`` is not a permutation of the URDF's joints, or the MuJoCo model's
        hinge and slide joints are not the URDF's (the message names the missing and the extra
        ones), or it has a free or ball joint.
    ParameterError
        A bad ``Ts``, ``substeps``, ``payload``, ``integrator`` or ``gravity``.
    """

    def __init__(self, urdf: str | os.PathLike[str], Ts: float, substeps: int = 10, *,
                 locked_joints: Mapping[str, float] | None = None, payload: float = 0.0,
                 payload_frame: str | None = None, payload_xyz: Sequence[float] = (0.0, 0.0, 0.0),
                 mjcf: str | os.PathLike[str] | None = None, contacts: bool = False,
                 joint_names: Sequence[str] | None = None, integrator: str = "RK4", gravity: float = GRAVITY,
                 package_dirs: Sequence[str | os.PathLike[str]] = ()) -> None:
        mujoco = _import_mujoco()
        self._mj = mujoco
        self.Ts = _validate.sampling_period("Ts", Ts)
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise ParameterError("substeps", f"must be an integer >= 1, got {substeps!r}", substeps)
        self.substeps = int(substeps)
        if integrator not in INTEGRATORS:
            raise ParameterError("integrator", f"must be one of {', '.join(INTEGRATORS)}, got {integrator!r}",
                                 integrator)
        self.integrator = integrator
        self._order = INTEGRATORS[integrator]
        g0 = _validate.number("gravity", gravity)
        mass = _validate.number("payload", payload, lower=0.0)
        if mass > 0.0 and payload_frame is None:
            raise ParameterError("payload_frame", f"a payload of {mass:g} kg needs the link that carries it", None)

        xml, where = urdf_edit.read_urdf(urdf)
        locked = dict(locked_joints or {})
        if locked:
            xml = urdf_edit.lock_joints(xml, locked)
        urdf_joints = urdf_edit.movable_joints(xml)
        self.joint_names = self._joint_order(urdf_joints, joint_names, where)
        self.nj = len(self.joint_names)
        if self.nj == 0:
            raise ModelError("urdf", f"{where} has no movable joint left", None)
        self.tau_max = _effort_limits(xml, self.joint_names)
        self.tau_max.setflags(write=False)

        if mjcf is None:
            if mass > 0.0:
                xml = urdf_edit.add_payload(xml, str(payload_frame), mass, payload_xyz)
            self.xml = _for_mujoco(xml, bool(contacts), package_dirs)
            source = where
            spec = self._spec(lambda: mujoco.MjSpec.from_string(self.xml), "urdf", source)
        else:
            self.xml = ""
            source = str(mjcf)
            if not Path(source).is_file():
                raise ModelError("mjcf", f"no such MJCF file: {source}", source)
            spec = self._spec(lambda: mujoco.MjSpec.from_file(source), "mjcf", source)
            if mass > 0.0:
                self._mjcf_payload(spec, str(payload_frame), mass, payload_xyz, source)
        kinds = {j.get("name", ""): ("slide" if j.get("type") == "prismatic" else "hinge")
                 for j in urdf_edit.parse_urdf(xml).findall("joint") if j.get("name") in urdf_joints}
        self._check_joints(spec, kinds, where, source)
        for actuator in list(spec.actuators):
            spec.delete(actuator)
        for name, limit in zip(self.joint_names, self.tau_max, strict=True):
            act = spec.add_actuator(name=f"mpcarm_motor_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_motor()
            if math.isfinite(limit):
                act.ctrllimited = 1
                act.ctrlrange = [-limit, limit]
        try:
            model = spec.compile()
        except (ValueError, RuntimeError) as exc:
            hint = ""
            if contacts and mjcf is None and "package:" in str(exc):
                hint = ("; a package:// mesh was not found: give the folders that hold the packages as package_dirs "
                        "(mpcarm.model.robots.package_dirs() for example-robot-data)")
            raise ModelError("mjcf" if mjcf is not None else "urdf", f"MuJoCo cannot compile {source}: {exc}{hint}",
                             source) from exc
        model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
        model.opt.timestep = self.Ts / self.substeps
        model.opt.gravity[:] = (0.0, 0.0, -g0)
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        if not contacts:
            model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self.name = str(spec.modelname)
        self.model = model
        self.data = mujoco.MjData(model)
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in self.joint_names]
        self._qadr = np.array([model.jnt_qposadr[i] for i in ids], dtype=np.intp)
        self._vadr = np.array([model.jnt_dofadr[i] for i in ids], dtype=np.intp)
        self._grid = np.ix_(self._vadr, self._vadr)
        self.damping = model.dof_damping[self._vadr].copy()
        self.frictionloss = model.dof_frictionloss[self._vadr].copy()
        self.tau_applied = np.zeros(self.nj)
        self._Mfull = np.zeros((model.nv, model.nv))
        self._bad = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
                                      mujoco.mjtWarning.mjWARN_BADQPOS)]

    # -- construction ---------------------------------------------------------------------
    @staticmethod
    def _joint_order(urdf_joints: tuple[str, ...], joint_names: Sequence[str] | None, where: str) -> tuple[str, ...]:
        if joint_names is None:
            return urdf_joints
        if isinstance(joint_names, str) or not all(isinstance(n, str) for n in joint_names):
            raise ParameterError("joint_names", f"must be a sequence of joint names, got {joint_names!r}",
                                 joint_names)
        names = tuple(joint_names)
        if sorted(names) != sorted(urdf_joints):
            missing = [n for n in urdf_joints if n not in names]
            extra = [n for n in names if n not in urdf_joints]
            raise ModelError("joint_names", f"must order the movable joints of {where} ({', '.join(urdf_joints)}); "
                             f"missing: {', '.join(missing) or 'none'}; not movable joints of the URDF (or repeated):"
                             f" {', '.join(extra) or 'none'}", names)
        return names

    @staticmethod
    def _spec(make: Any, field: str, source: str) -> Any:
        try:
            return make()
        except (ValueError, RuntimeError) as exc:
            raise ModelError(field, f"MuJoCo cannot read {source}: {exc}", source) from exc

    def _mjcf_payload(self, spec: Any, frame: str, mass: float, xyz: Sequence[float], source: str) -> None:
        body = spec.body(frame)
        if body is None:
            known = ", ".join(b.name for b in spec.bodies if b.name)
            raise ModelError("payload_frame", f"{source} has no body {frame!r} to carry the payload; its bodies are: "
                             f"{known}", frame)
        p = _validate.joint_vector("payload xyz", xyz, 3, scalar_ok=False)
        child = body.add_body(name=f"{frame}_payload", pos=list(p), quat=[1.0, 0.0, 0.0, 0.0])
        child.mass, child.inertia = mass, [0.0, 0.0, 0.0]
        child.ipos, child.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]  # undefined (NaN) unless set
        child.explicitinertial = True

    def _check_joints(self, spec: Any, urdf_joints: Mapping[str, str], where: str, source: str) -> None:
        """The spec's hinge and slide joints are the URDF's movable joints ({name: "hinge" or "slide"}).

        A ModelError names the difference: joints missing, extra, or of another kind.
        """
        mj = self._mj
        kinds = {mj.mjtJoint.mjJNT_HINGE: "hinge", mj.mjtJoint.mjJNT_SLIDE: "slide",
                 mj.mjtJoint.mjJNT_BALL: "ball", mj.mjtJoint.mjJNT_FREE: "free"}
        found = [(j.name, kinds.get(j.type, str(j.type))) for j in spec.joints]
        other = [f"{n or '(unnamed)'} ({k})" for n, k in found if k not in ("hinge", "slide")]
        if other:
            raise ModelError("mjcf", f"the MuJoCo model of {source} has joints that are neither hinge nor slide: "
                             f"{', '.join(other)}; a fixed-base arm has only those", other)
        names = [n for n, _ in found]
        missing = [n for n in urdf_joints if n not in names]
        extra = [n for n in names if n not in urdf_joints]
        if missing or extra or len(names) != len(set(names)):
            raise ModelError("mjcf", f"the joints of the MuJoCo model ({source}) do not match the URDF's ({where}): "
                             f"the URDF's {', '.join(missing) or 'none'} missing from it; its "
                             f"{', '.join(extra) or 'none'} not movable joints of the URDF", {"missing": missing,
                                                                                               "extra": extra})
        wrong = [f"{n} ({k} in MuJoCo, {urdf_joints[n]} in the URDF)" for n, k in found if urdf_joints[n] != k]
        if wrong:
            raise ModelError("mjcf", f"the joints of the MuJoCo model ({source}) do not match the URDF's ({where}): "
                             f"of another kind: {', '.join(wrong)}", wrong)

    # -- stepping -------------------------------------------------------------------------
    def _vector(self, v: object, n: int, name: str) -> np.ndarray:
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError(name, f"must be {n} numbers", v) from exc
        if arr.shape != (n,):
            raise ParameterError(name, f"must have shape ({n},), got {arr.shape}", v)
        if not np.isfinite(arr).all():
            raise ParameterError(name, "must be finite (no NaN or inf)", v)
        return arr

    def _load(self, q: np.ndarray, qd: np.ndarray) -> None:
        m, d = self.model, self.data
        self._mj.mj_resetData(m, d)
        d.qpos[self._qadr] = q
        d.qvel[self._vadr] = qd

    def _run(self, x: np.ndarray, tau: np.ndarray, n: int) -> np.ndarray:
        """``n`` MuJoCo steps of ``Ts / n`` from ``x`` under ``tau``; the new state in joint order."""
        m, d, nj = self.model, self.data, self.nj
        self._load(x[:nj], x[nj:])
        d.ctrl[:] = tau
        m.opt.timestep = self.Ts / n
        self._mj.mj_step(m, d, n)
        out = np.concatenate([d.qpos[self._qadr], d.qvel[self._vadr]])
        if any(d.warning[w].number for w in self._bad) or not np.isfinite(out).all():
            raise SimulationError(f"MuJoCo's integration diverged within one period (Ts = {self.Ts:g} s, "
                                  f"{n} steps) from x = {x.tolist()} under tau = {tau.tolist()}")
        self.tau_applied = d.actuator_force.copy()
        return out

    def step(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, float]:
        """Advance one period under the torque held constant (and saturated at :attr:`tau_max`).

        Parameters
        ----------
        x : array_like, shape (2 nj,)
            The state ``[q, qd]`` (rad or m, rad/s or m/s), joints in :attr:`joint_names` order.
        tau : array_like, shape (nj,)
            The torque (N m or N); MuJoCo clamps it to ``+-tau_max``.

        Returns
        -------
        x_next : numpy.ndarray, shape (2 nj,)
            The state after ``Ts`` (``substeps`` MuJoCo steps).
        error : float
            The estimate of its integration error: ``max |x_n - x_2n| 2^p / (2^p - 1)`` for an
            integrator of order p (the module's docstring); finite.

        Raises
        ------
        ParameterError
            ``x`` or ``tau`` of the wrong shape, or not finite.
        SimulationError
            MuJoCo's integration diverged (a non-finite or unstable acceleration); a
            ``FloatingPointError``, which :func:`~mpcarm.simulation.simulate` reports as a divergence.
            MuJoCo itself prints its warning and appends it to ``MUJOCO_LOG.TXT`` in the working
            directory (its global log settings, left as they are).
        """
        x = self._vector(x, 2 * self.nj, "x")
        tau = self._vector(tau, self.nj, "tau")
        coarse = self._run(x, tau, self.substeps)
        applied = self.tau_applied
        fine = self._run(x, tau, 2 * self.substeps)
        self.model.opt.timestep = self.Ts / self.substeps
        self.tau_applied = applied
        factor = 2.0 ** self._order / (2.0 ** self._order - 1.0)
        return coarse, float(np.max(np.abs(coarse - fine)) * factor)

    # -- the model's terms, for cross-checks ----------------------------------------------
    def mass_matrix(self, q: object) -> np.ndarray:
        """MuJoCo's joint-space inertia matrix at ``q`` (``mj_forward``, ``mj_fullM``), joint order, shape (nj, nj)."""
        q = self._vector(q, self.nj, "q")
        self._load(q, np.zeros(self.nj))
        self._mj.mj_forward(self.model, self.data)
        try:
            self._mj.mj_fullM(self.model, self.data, self._Mfull)  # MuJoCo >= 3.4: (m, d, dst)
        except TypeError:
            self._mj.mj_fullM(self.model, self._Mfull, self.data.qM)  # older: (m, dst, M)
        return self._Mfull[self._grid].copy()

    def gravity(self, q: object) -> np.ndarray:
        """MuJoCo's gravity torque at ``q``: ``qfrc_bias`` at zero speed (N m or N), shape (nj,)."""
        return self.nonlinear_effects(q, np.zeros(self.nj))

    def nonlinear_effects(self, q: object, qd: object) -> np.ndarray:
        """MuJoCo's ``qfrc_bias`` at ``(q, qd)``: Coriolis, centrifugal and gravity torque, shape (nj,).

        Damping and friction are not in it (MuJoCo's passive and constraint forces).
        """
        q = self._vector(q, self.nj, "q")
        qd = self._vector(qd, self.nj, "qd")
        self._load(q, qd)
        self._mj.mj_forward(self.model, self.data)
        return self.data.qfrc_bias[self._vadr].copy()

    def __repr__(self) -> str:
        return (f"MujocoPlant({self.name!r}, nj={self.nj}, Ts={self.Ts:g}, substeps={self.substeps}, "
                f"integrator={self.integrator!r})")
