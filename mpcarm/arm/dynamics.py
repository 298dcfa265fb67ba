"""Lagrange dynamics of the arm: eq. (10)-(12), ``M(q) qdd + N(q, qd) qd + g(q) = tau``.

The terms are computed from the DH chain of Table I and the link parameters with spatial
(6-D) algebra in the base frame, so any parameter set works:

* every joint ``j`` has a twist ``S_j = [w_j, o_j x w_j]`` (unit axis ``w_j`` through ``o_j``);
* every body has a spatial inertia ``I_b`` about the base origin, and the composite
  inertia ``Ic_k = sum_{b >= k} I_b`` is the inertia carried beyond joint ``k``;
* ``M_ij = S_i' Ic_max(i,j) S_j`` (composite rigid body algorithm);
* ``g_i = S_i' Ic_i a_g`` with ``a_g = [0, 0, 0, 0, 0, g0]`` (gravity along ``-z0``);
* ``dM_ij/dq_k`` in closed form from ``dS_j/dq_k = S_k x S_j`` (k < j) and
  ``dI_b/dq_k = S_k x* I_b - I_b S_k x`` (k <= b);
* ``N`` in the Christoffel form, ``N_ij = sum_k Gamma_ijk qd_k`` with
  ``Gamma_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2``, so ``N qd`` is the Coriolis and
  centrifugal torque and ``dM/dt - 2 N`` is skew-symmetric.

The derivation is in ``docs/dynamics.md``; Pinocchio checks it in the tests. The loops run
compiled (numba, :mod:`mpcarm.arm._kernel`): this is evaluated at every controller step.
"""

from __future__ import annotations

import numpy as np

from mpcarm.arm import _kernel
from mpcarm.arm.kinematics import DHTable, point_offset
from mpcarm.arm.parameters import ArmParameters

GRAVITY = 9.80665
"""Standard gravity (m/s^2), acting along -z0."""

def body_inertias(p: ArmParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Masses (5,), local centres of mass (5, 3) and central inertias (5, 3, 3).

    The payload, a point mass at P, is merged into link 5 by the parallel-axis theorem.
    """
    masses = p.masses.copy()
    coms = p.coms.copy()
    inertias = p.inertias.copy()
    if p.payload > 0.0:
        m5, mp = masses[-1], p.payload
        c5, cp = coms[-1], point_offset(p, "P", 0.0)
        m = m5 + mp
        c = (m5 * c5 + mp * cp) / m
        shift = np.zeros((3, 3))
        for mass, r in ((m5, c5 - c), (mp, cp - c)):
            shift += mass * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
        masses[-1], coms[-1], inertias[-1] = m, c, inertias[-1] + shift
    return masses, coms, inertias


class RigidBodyModel:
    """Evaluation of M, N, g for one parameter set (the compiled kernel of ``_kernel.py``).

    Parameters
    ----------
    params : ArmParameters
        The arm; the payload is included in link 5.
    """

    def __init__(self, params: ArmParameters) -> None:
        self.dh = DHTable.from_parameters(params)
        self.masses, self.coms, self.inertias = body_inertias(params)
        self.gravity = GRAVITY
        dh = self.dh
        self._chain = (dh.theta_gain, dh.d, dh.a, dh.alpha_off, dh.alpha_gain, float(dh.h0),
                       self.masses, self.coms, np.ascontiguousarray(self.inertias))

    def _spatial(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _kernel.twists_and_inertias(*self._chain, np.ascontiguousarray(q, dtype=float))

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), shape (5, 5) (kg m^2)."""
        return _kernel.mass_terms(*self._spatial(q), self.gravity)[0]

    def mass_matrix_gradient(self, q: np.ndarray) -> np.ndarray:
        """dM/dq, shape (5, 5, 5) with ``[k, i, j] = dM_ij/dq_k``."""
        return _kernel.mass_terms(*self._spatial(q), self.gravity)[1]

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """g(q), shape (5,) (N m)."""
        return _kernel.mass_terms(*self._spatial(q), self.gravity)[2]

    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, N, g) of eq. (11); M and N (5, 5), g (5,) N m."""
        return _kernel.terms(*self._chain, self.gravity, q, qd)

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy (J), zero at z = 0."""
        frames = self.dh.frames(np.asarray(q, dtype=float))
        c = frames[1:, :3, 3] + np.einsum("bij,bj->bi", frames[1:, :3, :3], self.coms)
        return float(self.gravity * np.dot(self.masses, c[:, 2]))


compiled_terms = _kernel.terms
"""The compiled (M, N, g) of eq. (11): ``compiled_terms(*Arm.dynamics_data, q, qd)``, for other
compiled kernels (the plant's RK4 in :mod:`mpcarm.simulation._kernel`); no input checks."""
