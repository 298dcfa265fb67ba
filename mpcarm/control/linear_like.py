"""The linear-like state-space model of eq. (13)-(16).

With the auxiliary input ``u`` of eq. (15), ``tau = M u + g``, the dynamics (12) become

    d/dt [q; qd] = [[0, I], [0, -M^-1 N]] [q; qd] + [[0], [I]] u,     q = [I 0] x,

exact at the state where M and N are evaluated. The controller evaluates A at the
measured state x_k and discretises it at Ts with an exact zero-order hold (eq. 16).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.linalg import lapack

from mpcarm.arm.parameters import NJ

NX = 2 * NJ
"""State dimension: x = [q, qd] (rad, rad/s)."""

C_OUT = np.hstack([np.eye(NJ), np.zeros((NJ, NJ))])
"""Output matrix C of eq. (13)-(14): y = q."""

B_CONT = np.vstack([np.zeros((NJ, NJ)), np.eye(NJ)])
"""Input matrix B of eq. (13)."""


@dataclass(frozen=True)
class LinearLikeModel:
    """Continuous model of eq. (13)-(15) at one state.

    Attributes
    ----------
    A : numpy.ndarray, shape (10, 10)
        ``[[0, I], [0, -M^-1 N]]`` (1/s).
    B : numpy.ndarray, shape (10, 5)
        ``[[0], [I]]``.
    C : numpy.ndarray, shape (5, 10)
        ``[I, 0]``.
    M : numpy.ndarray, shape (5, 5)
        Mass matrix at the state (kg m^2), for ``tau = M u + g``.
    g : numpy.ndarray, shape (5,)
        Gravity torque at the state (N m).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    M: np.ndarray
    g: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """The velocity block ``-M^-1 N`` (1/s), shape (5, 5)."""
        return self.A[NJ:, NJ:]

    def torque(self, u: np.ndarray) -> np.ndarray:
        """Eq. (15): ``tau = M u + g`` (N m); ``u`` (..., 5) in rad/s^2."""
        return u @ self.M.T + self.g


def linear_like_model(M: np.ndarray, N: np.ndarray, g: np.ndarray) -> LinearLikeModel:
    """Build the model of eq. (13) from the dynamics terms (M, N, g) of eq. (11)."""
    A = _A_TEMPLATE.copy()
    # M is symmetric positive definite: Cholesky solve (LAPACK posv) of M K = -N.
    _, K, info = lapack.dposv(M, N)
    if info != 0:
        raise np.linalg.LinAlgError(f"mass matrix is not positive definite (dposv info={info})")
    A[NJ:, NJ:] = -K
    return LinearLikeModel(A=A, B=B_CONT, C=C_OUT, M=M, g=g)


_A_TEMPLATE = np.zeros((NX, NX))
_A_TEMPLATE[:NJ, NJ:] = np.eye(NJ)
_VAN_LOAN = np.zeros((3 * NJ, 3 * NJ))
_VAN_LOAN[:NJ, NJ : 2 * NJ] = np.eye(NJ)
_VAN_LOAN[NJ : 2 * NJ, 2 * NJ :] = np.eye(NJ)
_AD_TEMPLATE = np.zeros((NX, NX))
_AD_TEMPLATE[:NJ, :NJ] = np.eye(NJ)


def discretize(model: LinearLikeModel, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation at Ts (eq. 16).

    For the block structure of eq. (13), with ``K = -M^-1 N``,

        A_d = [[I, Phi1], [0, e^{K Ts}]],   B_d = [[Phi2], [Phi1]],

    ``Phi1 = int_0^Ts e^{K s} ds`` and ``Phi2 = int_0^Ts int_0^s e^{K r} dr ds``. All three
    blocks come from one matrix exponential of the 15x15 matrix
    ``[[K, I, 0], [0, 0, I], [0, 0, 0]] Ts`` (Van Loan's method).

    Returns
    -------
    A_d : numpy.ndarray, shape (10, 10)
    B_d : numpy.ndarray, shape (10, 5)
    """
    Z = _VAN_LOAN * Ts
    Z[:NJ, :NJ] = model.K * Ts
    E = scipy.linalg.expm(Z)
    Ad = _AD_TEMPLATE.copy()
    Ad[:NJ, NJ:] = E[:NJ, NJ : 2 * NJ]  # Phi1
    Ad[NJ:, NJ:] = E[:NJ, :NJ]  # e^{K Ts}
    Bd = np.concatenate([E[:NJ, 2 * NJ :], E[:NJ, NJ : 2 * NJ]])  # [Phi2; Phi1]
    return Ad, Bd
