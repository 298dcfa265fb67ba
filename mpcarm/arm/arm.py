"""The arm: kinematics (eq. 1-3), inverse kinematics (eq. 4-9) and dynamics (eq. 10-12)."""

from __future__ import annotations

import numpy as np

from mpcarm import _validate
from mpcarm.arm._kernel import inverse_dynamics_many
from mpcarm.arm.dynamics import RigidBodyModel
from mpcarm.arm.inverse_kinematics import inverse_kinematics
from mpcarm.arm.kinematics import (
    DHTable,
    as_joint_array,
    check_point,
    point_offset,
    tool_angles,
)
from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.exceptions import ParameterError


def _vector(x: object, name: str) -> np.ndarray:
    arr = as_joint_array(x, name)
    if arr.shape != (NJ,):
        raise ParameterError(name, f"must have shape (5,), got {arr.shape}", x)
    return arr


def _finite_result(out: np.ndarray, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """Return ``out`` when finite, else raise ParameterError naming the largest input."""
    if np.all(np.isfinite(out)):
        return out
    name = max(inputs, key=lambda k: float(np.max(np.abs(inputs[k]))))
    raise ParameterError(name, "the dynamics overflow for these values (far outside the arm's range); "
                         "check the units (rad, rad/s, N m)", inputs[name])


JDOT_STEP = 1e-5
"""Central-difference step (rad) of :meth:`Arm.jacobian_dot_qd`."""


class Arm:
    """The 5-DOF articulated arm of the paper.

    Parameters
    ----------
    params : ArmParameters
        Geometry, inertia, limits and payload.

    Examples
    --------
    >>> arm = Arm.default()
    >>> q = arm.ik([0.5, 0.1, 0.4, -0.3, 0.0], point="T")
    >>> y = arm.operation_coordinates(q, point="T")
    """

    def __init__(self, params: ArmParameters) -> None:
        if not isinstance(params, ArmParameters):
            raise ParameterError("params", f"must be ArmParameters, got {type(params).__name__}", params)
        self.params = params
        self.dh = DHTable.from_parameters(params)
        self._rb = RigidBodyModel(params)

    @classmethod
    def default(cls) -> Arm:
        """The documented default arm, :meth:`ArmParameters.default`."""
        return cls(ArmParameters.default())

    def with_payload(self, mass: float) -> Arm:
        """A new arm carrying a point mass ``mass`` (kg) at P."""
        return Arm(self.params.replace(payload=mass))

    def __repr__(self) -> str:
        p = self.params
        return (
            f"Arm(h0={p.h0}, l1..l6=({p.l1}, {p.l2}, {p.l3}, {p.l4}, {p.l5}, {p.l6}) m, "
            f"mass={p.total_mass:.3f} kg incl. payload {p.payload} kg)"
        )

    # -- direct kinematics (eq. 1-3) ----------------------------------------------------
    def frames(self, q: object) -> np.ndarray:
        """DH frames 0..5 in the base frame, shape (..., 6, 4, 4) (eq. 2)."""
        return self.dh.frames(as_joint_array(q))

    def fk(self, q: object, point: str = "F", s: float = 0.0) -> np.ndarray:
        """Homogeneous transform of an operating point in the base frame x0, y0, z0.

        Parameters
        ----------
        q : array_like, shape (..., 5)
            Joint angles (rad).
        point : {"E", "F", "T", "P", "U", "V"}
            E returns frame 3 (the wrist); the others have the orientation of DH frame 5
            and the origin at the point.
        s : float
            Gripper stroke (m), for U and V.

        Returns
        -------
        numpy.ndarray, shape (..., 4, 4)
        """
        point, s = check_point(point, s)
        frames = self.frames(q)
        if point == "E":
            return frames[..., 3, :, :].copy()
        T = frames[..., NJ, :, :].copy()
        T[..., :3, 3] += T[..., :3, :3] @ point_offset(self.params, point, s)
        return T

    def operation_coordinates(self, q: object, point: str = "T", s: float = 0.0) -> np.ndarray:
        """Operation coordinates ``y = [x, y, z, b_y, c_x]`` of eq. (1).

        Returns
        -------
        numpy.ndarray, shape (..., 5)
            Position (m) of the point and the tool angles (rad), with
            ``R_tool = Rz(q1) Ry(-b_y) Rx(c_x)``.
        """
        point, s = check_point(point, s)
        frames = self.frames(q)
        if point == "E":
            pos = frames[..., 3, :3, 3]
        else:
            pos = frames[..., NJ, :3, 3] + frames[..., NJ, :3, :3] @ point_offset(self.params, point, s)
        b, c = tool_angles(frames)
        return np.concatenate([pos, b[..., None], c[..., None]], axis=-1)

    def jacobian(self, q: object, point: str = "T", s: float = 0.0) -> np.ndarray:
        """Jacobian ``dy/dq`` of the operation coordinates, shape (..., 5, 5).

        Rows are x, y, z (m/rad), b_y and c_x (rad/rad); columns are joints 1..5.
        """
        point, s = check_point(point, s)
        frames = self.frames(q)
        axes, origins = self.dh.joint_axes(frames)
        if point == "E":
            pos = frames[..., 3, :3, 3]
            axes = axes * (np.arange(NJ) < 3)[:, None]  # joints 4, 5 do not move E
        else:
            pos = frames[..., NJ, :3, 3] + frames[..., NJ, :3, :3] @ point_offset(self.params, point, s)
        lin = np.cross(axes, pos[..., None, :] - origins)  # (..., 5 joints, 3)
        J = np.zeros(lin.shape[:-2] + (5, NJ))
        J[..., :3, :] = np.swapaxes(lin, -1, -2)
        # b_y is the sum of the in-plane DH angles of links 2-4, c_x the roll of link 5.
        J[..., 3, 1:4] = self.dh.theta_gain[1:4]
        J[..., 4, :] = self.dh.alpha_gain
        return J

    def jacobian_dot_qd(self, q: object, qd: object, point: str = "T", s: float = 0.0) -> np.ndarray:
        """``Jdot(q, qd) qd`` of the operation coordinates, shape (..., 5): ``ydd = J qdd + Jdot qd``.

        A central difference of :meth:`jacobian` along ``qd`` (step :data:`JDOT_STEP` rad),
        exact to O(step^2). Units as :meth:`jacobian` times rad^2/s^2: m/s^2 for x, y, z and
        rad/s^2 for b_y, c_x. ``q``, ``qd`` (..., 5) in rad and rad/s.
        """
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        nq = np.linalg.norm(qd, axis=-1, keepdims=True)
        u = qd / np.where(nq > 0.0, nq, 1.0)
        Jp = self.jacobian(q + JDOT_STEP * u, point=point, s=s)
        Jm = self.jacobian(q - JDOT_STEP * u, point=point, s=s)
        Jdot = nq[..., None] * (Jp - Jm) / (2.0 * JDOT_STEP)
        return (Jdot @ qd[..., None])[..., 0]

    # -- inverse kinematics (eq. 4-9) ---------------------------------------------------
    def ik(self, y: object, point: str = "T", s: float = 0.0, elbow: str = "up") -> np.ndarray:
        """Joint angles (rad), shape (..., 5), for targets ``y`` (..., 5); eq. (4)-(9).

        Raises :class:`mpcarm.UnreachableError` for a target outside the reach or one
        whose solution leaves the joint ranges. See
        :func:`mpcarm.arm.inverse_kinematics.inverse_kinematics`.
        """
        return inverse_kinematics(self.params, y, point=point, s=s, elbow=elbow)

    # -- dynamics (eq. 10-12) -----------------------------------------------------------
    def dynamics(self, q: object, qd: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, N, g) of eq. (11) at one state.

        Parameters
        ----------
        q, qd : array_like, shape (5,)
            Joint angles (rad) and speeds (rad/s).

        Returns
        -------
        M : numpy.ndarray, shape (5, 5)
            Mass matrix (kg m^2), symmetric positive definite.
        N : numpy.ndarray, shape (5, 5)
            Christoffel-form Coriolis matrix (kg m^2/s): ``N @ qd`` is the Coriolis and
            centrifugal torque (N m) and ``dM/dt - 2 N`` is skew-symmetric.
        g : numpy.ndarray, shape (5,)
            Gravity torque (N m).

        Raises
        ------
        ParameterError
            ``q`` or ``qd`` not 5 finite numbers, or values so large that the terms overflow
            (``field`` names the largest input).
        """
        q, qd = _vector(q, "q"), _vector(qd, "qd")
        M, N, g = self._rb.terms(q, qd)
        if not _validate.all_finite(M, N, g):
            _finite_result(np.concatenate([M.ravel(), N.ravel(), g]), {"q": q, "qd": qd})
        return M, N, g

    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, N, g) of eq. (11) at one state, without input checks: the controller's hot path.

        ``q`` and ``qd`` must be float arrays of shape (5,) (:meth:`dynamics` checks them).
        """
        return self._rb.terms(q, qd)

    @property
    def dynamics_data(self) -> tuple:
        """The arm as the flat arrays of the compiled dynamics, then gravity (m/s^2).

        ``(theta_gain, d, a, alpha_off, alpha_gain, h0, masses, coms, inertias, gravity)``, the leading
        arguments of :data:`mpcarm.arm.dynamics.compiled_terms` and of the plant's compiled RK4.
        """
        return (*self._rb._chain, self._rb.gravity)

    def mass_matrix(self, q: object) -> np.ndarray:
        """M(q), shape (5, 5) (kg m^2)."""
        return self._rb.mass_matrix(_vector(q, "q"))

    def mass_matrix_gradient(self, q: object) -> np.ndarray:
        """dM/dq, shape (5, 5, 5), ``[k, i, j] = dM_ij/dq_k`` (kg m^2/rad)."""
        return self._rb.mass_matrix_gradient(_vector(q, "q"))

    def forward_dynamics(self, q: object, qd: object, tau: object) -> np.ndarray:
        """Joint accelerations (rad/s^2), eq. (12): ``qdd = M^-1 (tau - N qd - g)``."""
        q = _vector(q, "q")
        qd = _vector(qd, "qd")
        tau = _vector(tau, "tau")
        inputs = {"q": q, "qd": qd, "tau": tau}
        M, N, g = self._rb.terms(q, qd)
        with np.errstate(all="ignore"):
            rhs = tau - N @ qd - g
        _finite_result(np.concatenate([M.ravel(), rhs]), inputs)
        return _finite_result(np.linalg.solve(M, rhs), inputs)

    def inverse_dynamics(self, q: object, qd: object, qdd: object) -> np.ndarray:
        """Joint torques (N m), eq. (11): ``tau = M qdd + N qd + g``."""
        q = _vector(q, "q")
        qd = _vector(qd, "qd")
        qdd = _vector(qdd, "qdd")
        M, N, g = self._rb.terms(q, qd)
        with np.errstate(all="ignore"):
            tau = M @ qdd + N @ qd + g
        return _finite_result(tau, {"q": q, "qd": qd, "qdd": qdd})

    def inverse_dynamics_many(self, q: object, qd: object, qdd: object) -> np.ndarray:
        """:meth:`inverse_dynamics` at many states in one compiled call (N m), shape (n, 5).

        ``q``, ``qd``, ``qdd`` have shape (n, 5) (rad, rad/s, rad/s^2); the reference planner's
        torque checks along a path.
        """
        arrays = {}
        for name, value in (("q", q), ("qd", qd), ("qdd", qdd)):
            arr = np.ascontiguousarray(as_joint_array(value, name))
            if arr.ndim != 2:
                raise ParameterError(name, f"must have shape (n, 5), got {arr.shape}", value)
            arrays[name] = arr
        if not arrays["q"].shape == arrays["qd"].shape == arrays["qdd"].shape:
            raise ParameterError("qd", f"q, qd and qdd must have one shape, got {arrays['q'].shape}, "
                                 f"{arrays['qd'].shape}, {arrays['qdd'].shape}", qd)
        with np.errstate(all="ignore"):
            tau = inverse_dynamics_many(*self.dynamics_data, arrays["q"], arrays["qd"], arrays["qdd"])
        return _finite_result(tau, arrays)

    def energy(self, q: object, qd: object) -> float:
        """Kinetic plus potential energy (J), potential zero at z = 0."""
        q = _vector(q, "q")
        qd = _vector(qd, "qd")
        M = self._rb.mass_matrix(q)
        return float(0.5 * qd @ M @ qd + self._rb.potential_energy(q))
