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

# Constant linear maps that turn small products into single matrix products (speed: this
# code runs at every MPC step, and numpy's per-call overhead dominates at this size).
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_SKEW = -_EPS.reshape(9, 3).T  # v @ _SKEW -> skew(v) flattened: skew(v)_ij = -eps_ijk v_k
_CROSS = _EPS.transpose(1, 2, 0).reshape(9, 3)  # outer(a, b).ravel() @ _CROSS = a x b


def _motion_cross_map() -> np.ndarray:
    """(6, 36) map: S @ map -> flattened 6x6 matrix ``S x`` = [[w^, 0], [v^, w^]]."""
    out = np.zeros((6, 6, 6))
    for k in range(3):
        sk = _SKEW[k].reshape(3, 3)
        out[k, :3, :3] = sk
        out[k, 3:, 3:] = sk
        out[3 + k, 3:, :3] = sk
    return out.reshape(6, 36)


def _inertia_map() -> np.ndarray:
    """(22, 36) map from [m, h (3), I_c (9), m c c' (9)] to the spatial inertia at the origin.

    ``I = [[I_O, h^], [h^', m 1]]`` with ``h = m c`` the first moment of mass and
    ``I_O = I_c + m (|c|^2 1 - c c')`` the rotational inertia about the origin (Steiner).
    Every entry is linear in these 22 numbers, so composite inertias are sums of them.
    """
    out = np.zeros((22, 6, 6))
    out[0, 3:, 3:] = np.eye(3)
    for k in range(3):
        sk = _SKEW[k].reshape(3, 3)
        out[1 + k, :3, 3:] = sk
        out[1 + k, 3:, :3] = sk.T
    for k in range(9):
        a, b = divmod(k, 3)
        out[4 + k, a, b] = 1.0  # I_c
        out[13 + k, a, b] -= 1.0  # -m c c'
        if a == b:
            out[13 + k, :3, :3] += np.eye(3)  # + m |c|^2 1
    return out.reshape(22, 36)


_XMAP = _motion_cross_map()
_IMAP = _inertia_map()
_AR = np.arange(NJ)
# B[k, i, j] = V[max(i, k), i, k, j] as one flat gather from V (5, 5, 5, 5).
_K, _I, _J = np.meshgrid(_AR, _AR, _AR, indexing="ij")
_GATHER = ((np.maximum(_I, _K) * NJ + _I) * NJ + _K) * NJ + _J
_K_GE_J = (_K >= _J).astype(float)
_TRIU = np.triu(np.ones((NJ, NJ), dtype=bool))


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
        # Which frame column is each joint's axis, and through which frame origin.
        rolls = self.dh.alpha_gain != 0.0
        self._ax_frame = np.where(rolls, _AR + 1, _AR)
        col = np.where(rolls, 0, 2)[:, None]
        # Flat indices into a 4x4 frame of the axis (column col, rows 0-2) and of the origin.
        self._ax_entries = np.concatenate([np.arange(3)[None, :] * 4 + col, np.arange(3)[None, :] * 4 + 3 + 0 * col], 1)
        gain = np.where(rolls, self.dh.alpha_gain, self.dh.theta_gain)[:, None]
        self._ax_gain = np.concatenate([np.repeat(gain, 3, axis=1), np.ones((NJ, 3))], axis=1)
        self._mass_col = self.masses[:, None]
        self._coms_col = self.coms[:, :, None]

    # -- kinematic quantities -----------------------------------------------------------
    def _bodies(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint twists S (5, 6), composite inertias Ic (5, 6, 6), body COMs (5, 3)."""
        frames = self.dh.frames(q)
        wo = frames.reshape(NJ + 1, 16)[self._ax_frame[:, None], self._ax_entries] * self._ax_gain
        w, o = wo[:, :3], wo[:, 3:]  # joint axes and a point on each, (5, 3)
        v = (o[:, :, None] * w[:, None, :]).reshape(NJ, 9) @ _CROSS  # o x w
        S = np.concatenate([w, v], axis=1)
        R = frames[1:, :3, :3]
        c = frames[1:, :3, 3] + (R @ self._coms_col)[:, :, 0]  # centres of mass (5, 3)
        h = self._mass_col * c  # first moments m c
        mcc = (h[:, :, None] * c[:, None, :]).reshape(NJ, 9)
        I_c = (R @ self.inertias @ R.transpose(0, 2, 1)).reshape(NJ, 9)
        # Composite inertias beyond each joint: reverse cumulative sums of the parameters.
        par = np.concatenate([self._mass_col, h, I_c, mcc], axis=1)
        Ic = (np.cumsum(par[::-1], axis=0)[::-1] @ _IMAP).reshape(NJ, 6, 6)
        return S, Ic, c

    @staticmethod
    def _mass_matrix(S: np.ndarray, IcS: np.ndarray) -> np.ndarray:
        F = IcS[_AR, :, _AR]  # Ic_j S_j, (5, 6)
        full = S @ F.T  # full[i, j] = S_i' Ic_j S_j, right for i <= j
        return np.where(_TRIU, full, full.T)

    @staticmethod
    def _mass_matrix_gradient(S: np.ndarray, IcS: np.ndarray) -> np.ndarray:
        """dM[k, i, j] = dM_ij / dq_k, shape (5, 5, 5), from IcS[m, a, i] = (Ic_m S_i)_a."""
        # Motion cross products Z[k, :, j] = S_k x S_j.
        Z = (S @ _XMAP).reshape(NJ, 6, 6) @ S.T  # (k, 6, j)
        # V[m, i, k, j] = S_i' Ic_m Z[k, j]   (Ic symmetric)
        V = IcS.transpose(0, 2, 1).reshape(NJ * NJ, 6) @ Z.transpose(1, 0, 2).reshape(6, NJ * NJ)
        # B[k, i, j] = [k >= j] S_i' Ic_max(i,k) Z[k, j]
        B = V.ravel()[_GATHER] * _K_GE_J
        return -(B + B.transpose(0, 2, 1))

    # -- public -------------------------------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), shape (5, 5) (kg m^2)."""
        S, Ic, _ = self._bodies(q)
        return self._mass_matrix(S, Ic @ S.T)

    def mass_matrix_gradient(self, q: np.ndarray) -> np.ndarray:
        """dM/dq, shape (5, 5, 5) with ``[k, i, j] = dM_ij/dq_k``."""
        S, Ic, _ = self._bodies(q)
        return self._mass_matrix_gradient(S, Ic @ S.T)

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """g(q), shape (5,) (N m)."""
        S, Ic, _ = self._bodies(q)
        return self.gravity * (S * Ic[:, :, 5]).sum(axis=1)

    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, N, g) of eq. (11); M and N (5, 5), g (5,) N m."""
        S, Ic, _ = self._bodies(q)
        IcS = Ic @ S.T
        M = self._mass_matrix(S, IcS)
        dM = self._mass_matrix_gradient(S, IcS)
        Mdot = (qd @ dM.reshape(NJ, NJ * NJ)).reshape(NJ, NJ)
        D = dM @ qd  # D[a, b] = sum_k dM[a, b, k] qd_k
        N = 0.5 * (Mdot + D.T - D)
        # g_i = S_i' Ic_i a_g with a_g = [0, 0, 0, 0, 0, g0]: column 5 of Ic.
        g = self.gravity * (S * Ic[:, :, 5]).sum(axis=1)
        return M, N, g

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy (J), zero at z = 0."""
        _, _, c = self._bodies(q)
        return float(self.gravity * np.dot(self.masses, c[:, 2]))
