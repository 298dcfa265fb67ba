"""Compiled piece of a deadline stop of the ``riccati`` backend: an iterate made feasible for the sparse QP.

An interior point iterate satisfies neither the dynamics equalities nor the limit rows exactly.
:func:`feasible_point` keeps its inputs and rebuilds the rest of ``z`` from the QP's own rows
(``A``, ``l``, ``u`` in CSC, the entries the acceptance check reads), so that the point is judged
on the QP itself, not on the backend's stage data:

1. the states, from the dynamics rows by forward substitution (``x_{i+1} = A_i x_i + B_i u_i + c_i``
   in the sparse formulation's rows ``alpha e_{i+1} + sum coef var = rhs``);
2. the soft groups' slacks, each at the least value that satisfies every row it relaxes (and
   its own row ``s >= 0``): the cheapest slack for these states, since its penalty grows with it;
3. the violation of the remaining rows (the hard ones: what the deadline stop checks) and the
   objective ``z'Pz/2 + q'z``.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def feasible_point(A_indptr: np.ndarray, A_indices: np.ndarray, A_data: np.ndarray, l: np.ndarray,  # noqa: E741
                   u: np.ndarray, P_indptr: np.ndarray, P_indices: np.ndarray, P_data: np.ndarray, q: np.ndarray,
                   nd: int, s_off: int, d_diag: np.ndarray, d_ptr: np.ndarray, d_col: np.ndarray,
                   d_src: np.ndarray, z: np.ndarray, Az: np.ndarray) -> tuple[float, float]:
    """Make ``z`` feasible for the dynamics rows and the soft rows, keeping its inputs.

    Parameters
    ----------
    A_indptr, A_indices, A_data : numpy.ndarray
        The QP's A (m, n) in CSC.
    l, u : numpy.ndarray, shape (m,)
        Its bounds (``-inf``/``inf`` for a free side).
    P_indptr, P_indices, P_data : numpy.ndarray
        The upper triangle of its Hessian (n, n) in CSC.
    q : numpy.ndarray, shape (n,)
    nd : int
        The dynamics rows are rows ``0..nd-1`` (``l == u``), row ``d`` the one of state column ``d``.
    s_off : int
        The slacks are columns ``s_off..n-1``; no row holds two of them.
    d_diag : numpy.ndarray of int, shape (nd,)
        Position in ``A_data`` of the entry (d, d).
    d_ptr, d_col, d_src : numpy.ndarray of int
        Row d's other entries: columns ``d_col[d_ptr[d]:d_ptr[d+1]]`` (states of earlier rows, inputs),
        their positions ``d_src`` in ``A_data``.
    z : numpy.ndarray, shape (n,)
        In: the inputs (the states and slacks are not read). Out: the point.
    Az : numpy.ndarray, shape (m,)
        Out: ``A z``.

    Returns
    -------
    violation : float
        ``max(l - A z, A z - u, 0)`` over all rows (inf-norm, the QP's scaled units): the hard rows'
        violation, since the dynamics and soft rows now hold to round-off.
    objective : float
        ``z'Pz/2 + q'z`` (without the QP's constant).
    """
    n = len(z)
    m = len(l)
    for d in range(nd):  # the states by the dynamics, in row order (each row reads earlier states only)
        v = l[d]
        for e in range(d_ptr[d], d_ptr[d + 1]):
            v -= A_data[d_src[e]] * z[d_col[e]]
        z[d] = v / A_data[d_diag[d]]
    for c in range(s_off, n):
        z[c] = 0.0
    Az[:] = 0.0
    for c in range(s_off):
        zc = z[c]
        if zc != 0.0:
            for p in range(A_indptr[c], A_indptr[c + 1]):
                Az[A_indices[p]] += A_data[p] * zc
    for c in range(s_off, n):  # the least slack that satisfies every row it relaxes
        lo = -np.inf
        for p in range(A_indptr[c], A_indptr[c + 1]):
            r, a = A_indices[p], A_data[p]
            if a > 0.0:  # l <= Az + a s <= u: s >= (l - Az) / a
                if np.isfinite(l[r]):
                    lo = max(lo, (l[r] - Az[r]) / a)
            elif a < 0.0:  # s >= (u - Az) / a (a < 0)
                if np.isfinite(u[r]):
                    lo = max(lo, (u[r] - Az[r]) / a)
        s = lo if np.isfinite(lo) else 0.0
        z[c] = s
        for p in range(A_indptr[c], A_indptr[c + 1]):
            Az[A_indices[p]] += A_data[p] * s
    violation = 0.0
    for r in range(m):
        violation = max(violation, l[r] - Az[r], Az[r] - u[r])
    obj = 0.0
    for c in range(n):
        zc = z[c]
        for p in range(P_indptr[c], P_indptr[c + 1]):
            i = P_indices[p]
            if i == c:
                obj += 0.5 * P_data[p] * zc * zc
            else:
                obj += P_data[p] * z[i] * zc
        obj += q[c] * zc
    return violation, obj
