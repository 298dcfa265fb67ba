"""The criterion (17)-(22) and its square-root minimisation, eq. (25)-(28).

The cost ``J = ||Q_YW (F x + G U - W)||^2 + ||Q_U U||^2`` is the squared norm of the
residual of the stacked linear system (27),

    [Q_YW G; Q_U] U = [Q_YW (W - F x); 0],        i.e.  A U = b.

With the orthogonal-triangular factorisation ``A = Q R`` and ``c = Q' b``, ``R_1 U = c_1``
is solved by back-substitution and the rest of ``c``, ``c_z``, is the square root of the
minimum: ``J_min = c_z' c_z`` (eq. 28). :func:`solve_square_root` does it with a dense
Householder QR (LAPACK ``geqrf``/``ormqr``); :func:`solve_mpc_square_root`, used by the
controller, does the same with LAPACK's triangular-pentagonal QR (``tpqrt``/``tpmqrt``),
which skips the structural zeros of eq. (27).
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
        Upper-triangular factor (only its upper triangle is meaningful; see :attr:`R`).
    """

    U: np.ndarray
    c_z: np.ndarray
    R1: np.ndarray

    @property
    def R(self) -> np.ndarray:
        """The upper-triangular factor with the lower triangle zeroed."""
        return np.triu(self.R1)

    @property
    def cost(self) -> float:
        """``J_min = c_z' c_z``."""
        return float(self.c_z @ self.c_z)


def stacked_system(
    F: np.ndarray, G: np.ndarray, x: np.ndarray, W: np.ndarray, qyw: np.ndarray, qu: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (27) for diagonal weights, as printed: ``A = [Q_YW G; Q_U]``, ``b = [Q_YW (W - F x); 0]``.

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
    """Minimise ``||A U - b||`` by a dense Householder QR and back-substitution (eq. 28).

    The general form, for any stacked matrix; :func:`solve_mpc_square_root` exploits the
    structure of eq. (27). ``A`` (m, n) must have full column rank.
    """
    n = A.shape[1]
    qr, tau, _, info = lapack.dgeqrf(A)
    if info != 0:
        raise np.linalg.LinAlgError(f"dgeqrf failed with info={info}")
    c, _, info = lapack.dormqr("L", "T", qr, tau, b[:, None], lwork=max(1, b.shape[0]))
    if info != 0:
        raise np.linalg.LinAlgError(f"dormqr failed with info={info}")
    c = c[:, 0]
    R1 = np.triu(qr[:n, :n])
    U = scipy.linalg.solve_triangular(R1, c[:n], lower=False, check_finite=False)
    return SquareRootSolution(U=U, c_z=c[n:], R1=R1)


def solve_mpc_square_root(
    F: np.ndarray, G: np.ndarray, x: np.ndarray, W: np.ndarray, qyw: np.ndarray, qu: np.ndarray,
    nu: int, block: int = 8,
) -> SquareRootSolution:
    """Eq. (27)-(28) by a QR that exploits the structure of the stacked matrix.

    ``Q_U`` is diagonal and ``G`` block lower-triangular. Reversing the order of the
    unknowns and of the output rows (a permutation, which changes neither the minimum
    nor ``J``) makes ``G`` block upper-triangular, and the stacked matrix
    ``[Q_U; Q_YW G]`` becomes "triangular over pentagonal": exactly the form LAPACK's
    ``dtpqrt`` factorises, skipping the zeros of both blocks (about 3x fewer flops than a
    dense QR at N = 20). ``dtpmqrt`` applies ``Q'`` to the right-hand side, the
    back-substitution gives U, and ``c_z`` is returned as in eq. (28). The R factor and
    c_z refer to the permuted (reversed) ordering.

    Parameters
    ----------
    F, G, x, W, qyw, qu
        As in :func:`stacked_system`; ``G`` must be square block lower-triangular
        (ny = nu), as eq. (24) is for the arm.
    nu : int
        Block size (inputs per step).
    block : int
        Blocking factor of ``dtpqrt``.
    """
    m, n = G.shape
    if m != n:
        return solve_square_root(*stacked_system(F, G, x, W, qyw, qu))
    B = np.empty((m, n), order="F")
    np.multiply(G[::-1, ::-1], qyw[::-1, None], out=B)
    return solve_reversed(B, qu[::-1], (qyw * (W - F @ x))[::-1], nu, block)


def solve_reversed(
    B: np.ndarray, qu_rev: np.ndarray, rhs_rev: np.ndarray, nu: int, block: int = 8,
    top_rhs: np.ndarray | None = None, dense_rows: int = 0, top: np.ndarray | None = None,
) -> SquareRootSolution:
    """The core of :func:`solve_mpc_square_root` on already reversed data.

    Parameters
    ----------
    B : numpy.ndarray, shape (m, n), Fortran order
        ``Q_YW G`` with rows and columns reversed; overwritten. Its first ``dense_rows`` rows
        may be extra dense rows (a terminal cost's ``R T``, columns reversed).
    qu_rev : numpy.ndarray, shape (n,)
        Diagonal of ``Q_U``, reversed.
    rhs_rev : numpy.ndarray, shape (m,)
        ``Q_YW (W - F x)``, reversed (after the dense rows' right-hand side).
    nu : int
        Inputs per step (the pentagonal part starts ``nu - 1`` rows down).
    top_rhs : numpy.ndarray, optional, shape (n,)
        Right-hand side of the ``Q_U`` rows, reversed: ``Q_U U_ref`` for an input target (zero
        when None, the paper's criterion).
    dense_rows : int
        Rows at the top of B that are dense (before the reversed G).
    top : numpy.ndarray, optional, shape (n, n), Fortran order
        ``diag(qu_rev)`` made by the caller (overwritten); made here when None.
    """
    m, n = B.shape
    if top is None:
        top = np.zeros((n, n), order="F")
        top.reshape(-1, order="F")[:: n + 1] = qu_rev
    n_trap = m - dense_rows - (nu - 1)  # rows of the upper-trapezoidal part of the reversed G
    R, V, T, info = lapack.dtpqrt(n_trap, min(block, n), top, B, overwrite_a=1, overwrite_b=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dtpqrt failed with info={info}")
    rhs_top = np.zeros((n, 1), order="F")
    if top_rhs is not None:
        rhs_top[:, 0] = top_rhs
    rhs_bot = np.asfortranarray(rhs_rev[:, None])
    c1, cz, info = lapack.dtpmqrt(n_trap, V, T, rhs_top, rhs_bot, side="L", trans="T", overwrite_a=1, overwrite_b=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"dtpmqrt failed with info={info}")
    U, info = lapack.dtrtrs(R, c1[:, 0], lower=0)  # back-substitution R1 U = c1
    if info != 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (dtrtrs info={info})")
    return SquareRootSolution(U=U[::-1].copy(), c_z=cz[:, 0], R1=R)


def psd_root(P: np.ndarray) -> np.ndarray:
    """R (n, n) with ``R' R = P`` for a symmetric positive semidefinite P (Cholesky, else eigenvalues).

    A terminal cost ``e' P e`` becomes the rows ``|R e|^2`` of the stacked system (27).
    """
    c, info = lapack.dpotrf(np.asarray(P, dtype=float), lower=0, clean=1)
    if info == 0:
        return c
    lam, V = np.linalg.eigh(0.5 * (P + P.T))
    return np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T
