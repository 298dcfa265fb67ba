"""Compiled pieces of the ``daqp`` backend's active-set check (:mod:`mpcarm.solvers.daqp_`).

The check solves the KKT system of the least-distance problem with the rows W held at their
bounds and tests the KKT conditions of the whole QP. Its matrix products and the Cholesky
factorisation are numpy's (BLAS/LAPACK) inside one compiled call: the dozens of small numpy
calls it replaces cost more than the arithmetic at these sizes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

OPTIMAL, DEPENDENT, VIOLATED, NOT_AT_BOUNDS, WRONG_SIGN = 0, 1, 2, 3, 4
"""Outcomes of :func:`active_set_check`."""
DEPENDENT_TOL = 1e-10
"""A Cholesky pivot of ``M_W M_W'`` below this fraction of its diagonal entry: the rows are dependent."""


@njit(cache=True)
def initial_set(working: np.ndarray, sign: np.ndarray, lo: np.ndarray, up: np.ndarray,
                big: float) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``working`` that can be active (a bound below ``big`` on their side), sorted, with signs."""
    m = len(lo)
    keep = np.zeros(len(working), dtype=np.bool_)
    for i in range(len(working)):
        r = working[i]
        if r < 0 or r >= m or sign[i] == 0.0:
            continue
        bound = up[r] if sign[i] > 0 else lo[r]
        keep[i] = abs(bound) < big
    W = working[keep]
    s = sign[keep]
    order = np.argsort(W)
    return W[order], s[order]


@njit(cache=True)
def prepare_bounds(qp_l: np.ndarray, qp_u: np.ndarray, big: float, lo: np.ndarray, up: np.ndarray,
                   constraining: np.ndarray, equality: np.ndarray) -> None:
    """Bounds clipped to ``+-big`` (DAQP's infinity), the rows with a finite side, the equality rows."""
    for i in range(len(qp_l)):
        lo[i] = min(max(qp_l[i], -big), big)
        up[i] = min(max(qp_u[i], -big), big)
        constraining[i] = lo[i] > -big or up[i] < big
        equality[i] = qp_l[i] == qp_u[i]


@njit(cache=True)
def _upper_solve(R: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``R^-1 y`` for upper triangular R (back substitution by columns: R is in Fortran order)."""
    n = len(y)
    x = y.copy()
    for j in range(n - 1, -1, -1):
        x[j] /= R[j, j]
        xj = x[j]
        for i in range(j):
            x[i] -= R[i, j] * xj
    return x


@njit(cache=True)
def active_set_check(Mt: np.ndarray, W: np.ndarray, sign: np.ndarray, v: np.ndarray, A: np.ndarray,
                     R: np.ndarray, lo: np.ndarray, up: np.ndarray, equality: np.ndarray,
                     tol: float) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Test whether the rows W (at the side ``sign``) are the active set of the QP's optimum.

    The QP is the LDP ``min |y|^2/2 + v'y  s.t.  lo <= M_all y <= up`` with ``M_all = A R^-1``;
    ``M = A_W R^-1`` (rows of W, shape (k, n)), given as its transpose ``Mt`` (n, k): dtrsm's
    Fortran-ordered M is then a C-ordered array for every k (an M of 0 or 1 rows is C-ordered
    too), one compiled type whatever the working set's size. With the rows of W at their bounds ``b``,
    ``(M M') lam = -(b + M v)``, ``y = -v - M' lam``, ``x = R^-1 y``. If some multiplier has the
    wrong sign (beyond ``tol``) those rows are dropped and the rest solved once more.

    Returns ``(outcome, x, lam, keep, violated, obj)``: the outcome (:data:`OPTIMAL` when every
    row of ``lo <= A x <= up`` holds within ``tol``, the kept rows are at their bounds within
    ``tol`` and their multipliers have their signs: the KKT conditions of the whole QP), the
    primal point x (n,), the multipliers of all m rows (OSQP's sign convention), the kept rows
    of W (mask), the rows x violates and the LDP objective ``|y|^2/2 + v'y``.
    """
    M = Mt.T
    k, m = len(W), len(lo)
    keep = np.ones(k, dtype=np.bool_)
    lam_all = np.zeros(m)
    empty = np.zeros(0, dtype=np.int64)
    for attempt in range(2):
        idx = np.flatnonzero(keep)
        kk = len(idx)
        y = -v.copy()
        lam = np.zeros(kk)
        b = np.zeros(kk)
        if kk:
            Mk = np.asfortranarray(M) if kk == k else np.asfortranarray(M[idx])  # M from dtrsm: F order, no copy
            for i in range(kk):
                r = W[idx[i]]
                b[i] = up[r] if sign[idx[i]] > 0 else lo[r]
            rhs = -(b + np.dot(Mk, v))
            S = np.dot(Mk, Mk.T)
            try:
                L = np.linalg.cholesky(S)
            except Exception:  # noqa: BLE001 - the rows are linearly dependent
                return DEPENDENT, v, lam_all, keep, empty, 0.0
            for i in range(kk):  # nearly dependent rows: a pivot lost to round-off
                if not L[i, i] * L[i, i] > DEPENDENT_TOL * S[i, i]:
                    return DEPENDENT, v, lam_all, keep, empty, 0.0
            # L L' lam = rhs
            for i in range(kk):
                s = rhs[i]
                for j in range(i):
                    s -= L[i, j] * lam[j]
                lam[i] = s / L[i, i]
            for i in range(kk - 1, -1, -1):
                s = lam[i]
                for j in range(i + 1, kk):
                    s -= L[j, i] * lam[j]
                lam[i] = s / L[i, i]
            wrong = False
            for i in range(kk):
                if sign[idx[i]] * lam[i] < -tol and not equality[W[idx[i]]]:
                    keep[idx[i]] = False
                    wrong = True
            if wrong:
                if attempt == 0:
                    continue
                return WRONG_SIGN, v, lam_all, keep, empty, 0.0
            y -= np.dot(Mk.T, lam)
        x = _upper_solve(R, y)
        Ax = np.dot(A, x)
        n_viol = 0
        viol = np.zeros(m, dtype=np.bool_)
        for i in range(m):
            if not (lo[i] - Ax[i] <= tol and Ax[i] - up[i] <= tol):  # also catches nan
                viol[i] = True
                n_viol += 1
        if n_viol:
            return VIOLATED, x, lam_all, keep, np.flatnonzero(viol), 0.0
        for i in range(kk):
            if abs(Ax[W[idx[i]]] - b[i]) > tol:
                return NOT_AT_BOUNDS, x, lam_all, keep, empty, 0.0
        for i in range(kk):
            lam_all[W[idx[i]]] = lam[i]
        obj = 0.5 * np.dot(y, y) + np.dot(v, y)
        return OPTIMAL, x, lam_all, keep, empty, obj
    return WRONG_SIGN, v, lam_all, keep, empty, 0.0
