"""The criterion (17)-(22) and its square-root minimisation, eq. (25)-(28).

The cost ``J = ||Q_YW (F x + G U - W)||^2 + ||Q_U U||^2`` is the squared norm of the
residual of the stacked linear system (27),

    [Q_YW G; Q_U] U = [Q_YW (W - F x); 0],        i.e.  A U = b.

With the orthogonal-triangular factorisation ``A = Q R`` (Householder, LAPACK ``geqrf``)
and ``c = Q' b`` (``ormqr``), ``R_1 U = c_1`` is solved by back-substitution and the rest
of ``c``, ``c_z``, is the square root of the minimum: ``J_min = c_z' c_z`` (eq. 28).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.linalg import lapack


@dataclass(frozen=True)
class SquareRootSolution:
    """Result of eq. (28).

    Attributes
    ----------
    U : numpy.ndarray, shape (N nu,)
        Minimising control sequence (rad/s^2 for the arm).
    c_z : numpy.ndarray, shape (m - N nu,)
        ``J_min = c_z' c_z``.
    R1 : numpy.ndarray, shape (N nu, N nu)
        Upper-triangular factor.
    """

    U: np.ndarray
    c_z: np.ndarray
    R1: np.ndarray

    @property
    def cost(self) -> float:
        """``J_min = c_z' c_z``."""
        return float(self.c_z @ self.c_z)


def stacked_system(
    F: np.ndarray, G: np.ndarray, x: np.ndarray, W: np.ndarray, qyw: np.ndarray, qu: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (27) for diagonal weights.

    Parameters
    ----------
    F, G : numpy.ndarray
        Prediction matrices (N ny, nx) and (N ny, N nu).
    x : numpy.ndarray, shape (nx,)
        State.
    W : numpy.ndarray, shape (N ny,)
        Stacked reference, eq. (21).
    qyw, qu : numpy.ndarray, shapes (N ny,), (N nu,)
        Diagonals of Q_YW and Q_U (eq. 22).
    """
    n = G.shape[1]
    A = np.empty((G.shape[0] + n, n), order="F")
    A[: G.shape[0]] = qyw[:, None] * G
    A[G.shape[0] :] = np.diag(qu)
    b = np.concatenate([qyw * (W - F @ x), np.zeros(n)])
    return A, b


def solve_square_root(A: np.ndarray, b: np.ndarray) -> SquareRootSolution:
    """Minimise ``||A U - b||`` by QR and back-substitution (eq. 28).

    ``A`` (m, n) must have full column rank (it does when Q_U is positive definite).
    ``A`` is overwritten when it is Fortran-ordered float64.
    """
    n = A.shape[1]
    qr, tau, _, info = lapack.dgeqrf(A, overwrite_a=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"dgeqrf failed with info={info}")
    c, _, info = lapack.dormqr("L", "T", qr, tau, b[:, None], lwork=max(1, b.shape[0]), overwrite_c=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"dormqr failed with info={info}")
    c = c[:, 0]
    R1 = np.triu(qr[:n, :n])
    U = scipy.linalg.solve_triangular(R1, c[:n], lower=False, check_finite=False)
    return SquareRootSolution(U=U, c_z=c[n:], R1=R1)
