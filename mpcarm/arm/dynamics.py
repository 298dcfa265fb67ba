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

The derivation is in ``docs/dynamics.md``; Pinocchio checks it in the tests.
"""

from __future__ import annotations

import numpy as np

from mpcarm.arm.kinematics import DHTable, point_offset
from mpcarm.arm.parameters import NJ, ArmParameters

GRAVITY = 9.80665
"""Standard gravity (m/s^2), acting along -z0."""

_KI = np.repeat(np.arange(NJ), NJ).reshape(NJ, NJ)  # k index of a (k, i) grid
_II = _KI.T.copy()  # i index
_MAX_KI = np.maximum(_KI, _II)
_K_GE_J = (np.arange(NJ)[:, None] >= np.arange(NJ)[None, :]).astype(float)[:, None, :]
_TRIU = np.triu(np.ones((NJ, NJ)))
_STRICT_TRIU = np.triu(np.ones((NJ, NJ)), 1)


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices of vectors (..., 3) -> (..., 3, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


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
    """Spatial-algebra evaluation of M, N, g for one parameter set.

    Parameters
    ----------
    params : ArmParameters
        The arm; the payload is included in link 5.
    """

    def __init__(self, params: ArmParameters) -> None:
        self.dh = DHTable.from_parameters(params)
        self.masses, self.coms, self.inertias = body_inertias(params)
        self.gravity = GRAVITY

    # -- kinematic quantities -----------------------------------------------------------
    def _bodies(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint twists S (5, 6), composite inertias Ic (5, 6, 6), body COMs (5, 3)."""
        frames = self.dh.frames(q)
        axes, origins = self.dh.joint_axes(frames)
        S = np.concatenate([axes, np.cross(origins, axes)], axis=1)
        R = frames[1:, :3, :3]
        c = frames[1:, :3, 3] + np.einsum("bij,bj->bi", R, self.coms)
        inertia_c = R @ self.inertias @ R.transpose(0, 2, 1)
        m = self.masses[:, None, None]
        cx = _skew(c)
        body = np.empty((NJ, 6, 6))
        body[:, :3, :3] = inertia_c - m * (cx @ cx)
        body[:, :3, 3:] = m * cx
        body[:, 3:, :3] = -m * cx
        body[:, 3:, 3:] = m * np.eye(3)
        Ic = np.cumsum(body[::-1], axis=0)[::-1]
        return S, Ic, c

    @staticmethod
    def _mass_matrix(S: np.ndarray, Ic: np.ndarray) -> np.ndarray:
        F = np.einsum("jab,jb->ja", Ic, S)  # Ic_j S_j
        full = S @ F.T  # full[i, j] = S_i' Ic_j S_j, right for i <= j
        return full * _TRIU + (full * _STRICT_TRIU).T

    def _mass_matrix_gradient(self, S: np.ndarray, Ic: np.ndarray) -> np.ndarray:
        """dM[k, i, j] = dM_ij / dq_k, shape (5, 5, 5)."""
        # Motion cross products Z[k, j] = S_k x S_j = [w_k x w_j, w_k x v_j + v_k x w_j].
        w, v = S[:, :3], S[:, 3:]
        wx, vx = _skew(w), _skew(v)
        Zw = wx @ w.T  # (k, 3, j)
        Zv = wx @ v.T + vx @ w.T
        Z = np.concatenate([Zw, Zv], axis=1)  # (k, 6, j)
        # V[m, i, k, j] = S_i' Ic_m Z[k, j]
        SIc = np.einsum("ia,mab->mib", S, Ic)  # (m, i, 6)
        V = np.einsum("mib,kbj->mikj", SIc, Z)
        # B[k, i, j] = [k >= j] S_i' Ic_max(i,k) Z[k, j]
        B = V[_MAX_KI, _II, _KI] * _K_GE_J
        return -(B + B.transpose(0, 2, 1))

    # -- public -------------------------------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), shape (5, 5) (kg m^2)."""
        S, Ic, _ = self._bodies(q)
        return self._mass_matrix(S, Ic)

    def mass_matrix_gradient(self, q: np.ndarray) -> np.ndarray:
        """dM/dq, shape (5, 5, 5) with ``[k, i, j] = dM_ij/dq_k``."""
        S, Ic, _ = self._bodies(q)
        return self._mass_matrix_gradient(S, Ic)

    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, N, g) of eq. (11); M and N (5, 5), g (5,) N m."""
        S, Ic, _ = self._bodies(q)
        M = self._mass_matrix(S, Ic)
        dM = self._mass_matrix_gradient(S, Ic)
        Mdot = np.tensordot(qd, dM, axes=(0, 0))
        D = dM @ qd  # D[a, b] = sum_k dM[a, b, k] qd_k
        N = 0.5 * (Mdot + D.T - D)
        g = self.gravity * np.einsum("ia,ia->i", S, Ic[:, :, 5])
        return M, N, g

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy (J), zero at z = 0."""
        _, _, c = self._bodies(q)
        return float(self.gravity * np.dot(self.masses, c[:, 2]))
