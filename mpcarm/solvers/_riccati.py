"""Compiled kernels of the "riccati" backend: a Mehrotra interior point method on the stage-wise QP.

The backend (:mod:`mpcarm.solvers.riccati_`) maps the sparse QP onto an optimal-control QP with
stages k = 0..N, each with the variables ``w_k = [x_k; u_k]`` (``x_k``: ``nxa = nx + nj`` entries,
the state deviation ``e_k`` (nx) and the previous move ``v_{k-1}`` (nj); ``u_k``: nj entries, the
move ``v_k``; stage N has no move, stage 0 no state: ``x_0 = 0`` is fixed), the dynamics
``x_{k+1} = G_k w_k + b_k`` (``G_k`` nxa x nv, ``nv = nxa + nj``), a dense stage Hessian ``H_k``
(nv x nv) and gradient ``g_k``, a few global
variables ``s`` (the soft groups' slacks) and inequality rows ``lo <= c'[w_k; s] <= hi``, each
row on one stage and the slacks. Everything here works on those arrays; the map from and to the
QP is the backend's.

Sizes: every kernel takes ``dims``, a tuple of nj entries (the backend's ``(0,) * nj``), first. A
tuple's length is part of its numba type, so ``NU = len(dims)`` (and ``NX = 2 NU``, ``NXA = 3 NU``,
``NV = 4 NU``) is a compile-time constant: numba compiles, and caches on disk, one specialisation per
joint count, whose fixed-size inner loops LLVM unrolls as it did when the sizes were module
constants. A general linear system (nx states, nu inputs, nx != 2 nu) passes ``dims`` as two tuples,
``((0,) * nu, (0,) * nx)``: :func:`_sizes` reads ``(NU, NX, NXA, NV)`` from either form's type.
(Sizes read from the arrays' shapes, run-time values, made the paper arm's cold solve about a third
slower.) Nothing in this module fixes the arm's size.

One iteration (:func:`ipm`) factors the Newton system of the barrier problem by a Riccati
recursion over the stages, O(N) in time and memory, and eliminates the slacks by a Schur
complement: their ``ns`` columns are carried through the same backward recursion (what ``ns``
back-solves of the factorisation would give, at about a quarter of their cost), then an
``ns x ns`` Cholesky.
Every array is allocated by the caller once (the backend's set-up); the iteration allocates
nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import overload

SOLVED, INACCURATE, INFEASIBLE, MAX_ITER, NUMERICAL = 0, 1, 2, 3, 4
"""Status codes of :func:`ipm`."""
INFEASIBLE_Y = 1e4
"""The multipliers' size (inf-norm) above which the iterates are tested for a certificate of infeasibility."""
INFEASIBLE_EPS = 1e-6
"""Relative tolerance of that test (:func:`_infeasible`)."""
POLISHED, POLISH_SINGULAR, POLISH_RESIDUAL, POLISH_VIOLATED, POLISH_SIGN = 0, 1, 2, 3, 4
"""Outcomes of :func:`polish`: accepted; a singular KKT system; residuals not reached; a row
left out violated; an active row's multiplier of the wrong sign."""


def _sizes(dims: tuple | np.ndarray) -> tuple[int, int, int, int]:
    """``(NU, NX, NXA, NV)`` of a kernel's ``dims`` (:func:`dims_for`).

    The forms: ``(0,) * nu`` (the arm, nx = 2 nu), ``((0,) * nu, (0,) * nx)``, or the run-time form
    ``np.array([nu, nx])``. ``NXA = NX + NU`` (a stage's state: the deviation and the previous move),
    ``NV = NXA + NU``. In
    compiled code the sizes of the tuple forms are constants of the specialisation
    (:func:`_sizes_typed`); those of the array form are values read at run time, one compiled
    version for every size (:func:`dims_for`).
    """
    if isinstance(dims, np.ndarray):
        nu, nx = int(dims[0]), int(dims[1])
        return nu, nx, nx + nu, nx + 2 * nu
    if len(dims) == 2 and isinstance(dims[0], tuple):
        nu, nx = len(dims[0]), len(dims[1])
    else:
        nu, nx = len(dims), 2 * len(dims)
    return nu, nx, nx + nu, nx + 2 * nu


@overload(_sizes, inline="always")
def _sizes_typed(dims):  # noqa: ANN001, ANN202 - numba typing (the signature must match impl)
    """:func:`_sizes` in compiled code: the sizes from the type of ``dims``, as constants (the array form: read)."""
    if isinstance(dims, types.Array):
        def impl_runtime(dims):  # noqa: ANN001, ANN202
            nu, nx = dims[0], dims[1]
            return nu, nx, nx + nu, nx + 2 * nu

        return impl_runtime
    elems = dims.types
    if len(elems) == 2 and all(isinstance(t, types.BaseTuple) for t in elems):
        nu, nx = len(elems[0].types), len(elems[1].types)
    else:
        nu, nx = len(elems), 2 * len(elems)
    sizes = (nu, nx, nx + nu, nx + 2 * nu)

    def impl(dims):  # noqa: ANN001, ANN202
        return sizes

    return impl


def dims_for(nu: int, nx: int, per_size: bool = True) -> tuple | np.ndarray:
    """The kernels' ``dims`` for ``nu`` inputs and ``nx`` states (:func:`_sizes`).

    ``per_size`` (default): the tuple form, whose length is part of the compiled type: one
    specialisation per size, constant-size loops (compiled once per size and machine, about a
    minute of CPU for the interior point kernels, then loaded from numba's disk cache). False: the
    array form, sizes read at run time by one compiled version for every size (slower per solve,
    no compile for a new size once it is compiled).
    """
    if not per_size:
        return np.array([nu, nx], dtype=np.int64)
    return (0,) * nu if nx == 2 * nu else ((0,) * nu, (0,) * nx)


# -- loading the stage data from the QP's arrays ------------------------------------------------------
@njit(cache=True)
def load(dims: tuple, P_data: np.ndarray, q: np.ndarray, A_data: np.ndarray, l: np.ndarray, u: np.ndarray,  # noqa: E741
         p_stage: np.ndarray, p_i: np.ndarray, p_j: np.ndarray, q_stage: np.ndarray, q_var: np.ndarray,
         d_alpha: np.ndarray, d_ptr: np.ndarray, d_var: np.ndarray, d_src: np.ndarray,
         e_src: np.ndarray, r_qp: np.ndarray,
         H: np.ndarray, g: np.ndarray, Hss: np.ndarray, gs: np.ndarray, G: np.ndarray, b: np.ndarray,
         e_val: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Fill the stage arrays from the QP's value arrays through the set-up's maps.

    ``p_*``: per stored entry of P, its stage (-1: the slacks' block) and the two variables it
    joins; ``q_*``: per column, its stage (-1: slack) and variable; ``d_*``: per dynamics row
    (``alpha e_{k+1}[a] + sum coef var = rhs``), the entry of ``alpha`` and the other entries in
    stage k's variables; ``e_src``: per entry of an inequality row, its entry of ``A.data``;
    ``r_qp``: the QP row of each inequality row. Returns False if a dynamics row has ``alpha = 0``.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    # H and G are zero but where the pattern maps an entry (the set-up allocates them zero, only this kernel writes
    # them, and a QP of another pattern is set up afresh): those entries alone are cleared before they are summed
    for p in range(len(P_data)):
        k, i, j = p_stage[p], p_i[p], p_j[p]
        if k < 0:
            Hss[i, j] = 0.0
            Hss[j, i] = 0.0
        else:
            H[k, i, j] = 0.0
            H[k, j, i] = 0.0
    g[:] = 0.0
    b[:] = 0.0
    for d in range(len(d_alpha)):
        k, a = d // NX, d % NX
        for e in range(d_ptr[d], d_ptr[d + 1]):
            G[k, a, d_var[e]] = 0.0
    for p in range(len(P_data)):
        k, i, j, v = p_stage[p], p_i[p], p_j[p], P_data[p]
        if k < 0:
            Hss[i, j] += v
            if i != j:
                Hss[j, i] += v
        else:
            H[k, i, j] += v
            if i != j:
                H[k, j, i] += v
    for c in range(len(q)):
        if q_stage[c] < 0:
            gs[q_var[c]] = q[c]
        else:
            g[q_stage[c], q_var[c]] += q[c]
    N = G.shape[0]
    for k in range(N):
        for a in range(NU):
            G[k, NX + a, NXA + a] = 1.0  # the previous move of stage k+1 is the move of stage k
    for d in range(len(d_alpha)):
        k, a = d // NX, d % NX
        alpha = A_data[d_alpha[d]]
        if alpha == 0.0:
            return False
        if alpha == 1.0:  # the sparse formulation's (e_{k+1} - A e_k - B u_k = c): no division per entry
            for e in range(d_ptr[d], d_ptr[d + 1]):
                G[k, a, d_var[e]] -= A_data[d_src[e]]
            b[k, a] = l[d]
            continue
        for e in range(d_ptr[d], d_ptr[d + 1]):
            G[k, a, d_var[e]] -= A_data[d_src[e]] / alpha
        b[k, a] = l[d] / alpha
    for e in range(len(e_src)):
        e_val[e] = A_data[e_src[e]]
    for r in range(len(r_qp)):
        lo[r] = l[r_qp[r]]
        hi[r] = u[r_qp[r]]
    return True


# -- small dense linear algebra (no allocation) ------------------------------------------------------------
@njit(cache=True)
def _cholesky(A: np.ndarray, n: int, L: np.ndarray) -> bool:
    """Lower Cholesky factor of ``A[:n, :n]`` into ``L``; False if not positive definite."""
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        ljj = np.sqrt(d)
        L[j, j] = ljj
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / ljj
    return True


@njit(cache=True)
def _cho_solve(L: np.ndarray, n: int, x: np.ndarray) -> None:
    """``x <- (L L')^-1 x`` in place."""
    for i in range(n):
        v = x[i]
        for k in range(i):
            v -= L[i, k] * x[k]
        x[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = x[i]
        for k in range(i + 1, n):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]


# -- the Riccati recursion -----------------------------------------------------------------------------------
@njit(cache=True)
def _augmented(dims: tuple, Gk: np.ndarray) -> bool:
    """``G_k = [[A, 0, B], [0, 0, I]]``: the dynamics do not read the previous move (the sparse QP's)."""
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    for m in range(NX):
        for j in range(NX, NXA):
            if Gk[m, j] != 0.0:
                return False
    for m in range(NX, NXA):
        for j in range(NV):
            if Gk[m, j] != (1.0 if j == m + NU else 0.0):
                return False
    return True


@njit(cache=True)
def augmented_all(dims: tuple, G: np.ndarray) -> bool:
    """Every stage's ``G_k`` is ``[[A, 0, B], [0, 0, I]]`` (:func:`_augmented`): the structured products apply."""
    for k in range(G.shape[0]):
        if not _augmented(dims, G[k]):
            return False
    return True


@njit(cache=True)
def _stage_matrix_augmented(dims: tuple, Hk: np.ndarray, Gk: np.ndarray, P: np.ndarray, PG: np.ndarray, Mk: np.ndarray,
                            inputs_only: bool) -> None:
    """``Mk = H_k + G_k' P G_k`` for ``G_k = [[A, 0, B], [0, 0, I]]`` by its nx x nx and nx x nj blocks.

    With ``P = [[P11, P12], [P21, P22]]`` (nx + nj) and ``U = B'P11 + P21``: the state block is
    ``A'P11 A`` (top left), the cross block ``[U A, 0]``, the input block ``U B + B'P12 + P22``.
    ``PG`` holds ``P11 A`` (its first nx x nx) and ``U`` (rows nx..nxa-1). Only the input block for
    stage 0 (``inputs_only``).
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    for a in range(NU):  # U = B'P11 + P21 (nj x nx); the inner loops run along rows (contiguous, vectorised)
        for j in range(NX):
            PG[NX + a, j] = P[NX + a, j]
        for m in range(NX):
            bma = Gk[m, NXA + a]
            for j in range(NX):
                PG[NX + a, j] += bma * P[m, j]
    for a in range(NU):  # the input block
        for b in range(a + 1):
            v = Hk[NXA + a, NXA + b] + P[NX + a, NX + b]
            for m in range(NX):
                v += PG[NX + a, m] * Gk[m, NXA + b] + Gk[m, NXA + a] * P[m, NX + b]
            Mk[NXA + a, NXA + b] = v
            Mk[NXA + b, NXA + a] = v
    if inputs_only:
        return
    for i in range(NX):  # P11 A
        for j in range(NX):
            PG[i, j] = 0.0
        for m in range(NX):
            pim = P[i, m]
            for j in range(NX):
                PG[i, j] += pim * Gk[m, j]
    for i in range(NXA):  # the state block: A'P11 A in its top left (both triangles; the lower one is read)
        for j in range(NXA):
            Mk[i, j] = Hk[i, j]
    for m in range(NX):
        for i in range(NX):
            ami = Gk[m, i]
            for j in range(NX):
                Mk[i, j] += ami * PG[m, j]
    for a in range(NU):  # the cross block [U A, 0]
        for j in range(NXA):
            Mk[NXA + a, j] = Hk[NXA + a, j]
        for m in range(NX):
            uam = PG[NX + a, m]
            for j in range(NX):
                Mk[NXA + a, j] += uam * Gk[m, j]
        for j in range(NXA):
            Mk[j, NXA + a] = Mk[NXA + a, j]


@njit(cache=True)
def factor(dims: tuple, Ht: np.ndarray, G: np.ndarray, Ps: np.ndarray, Ls: np.ndarray, Ks: np.ndarray,
           PG: np.ndarray, Mk: np.ndarray, col: np.ndarray) -> bool:
    """Backward Riccati recursion of the equality-constrained stage QP with Hessians ``Ht``.

    ``Ps[k]`` (nxa x nxa) is the cost-to-go Hessian of stage k (k = 1..N), ``Ls[k]`` the Cholesky
    factor of ``R_k + B_k' P_{k+1} B_k`` and ``Ks[k]`` the feedback (nj x nxa). ``PG``, ``Mk``, ``col``
    are workspaces. False if a stage's input Hessian is not positive definite.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    for i in range(NXA):
        for j in range(NXA):
            Ps[N, i, j] = Ht[N, i, j]
    for k in range(N - 1, -1, -1):
        P = Ps[k + 1]
        Gk = G[k]
        j0 = NXA if k == 0 else 0  # stage 0 has no state: only its input block is needed
        if _augmented(dims, Gk):
            _stage_matrix_augmented(dims, Ht[k], Gk, P, PG, Mk, k == 0)
        else:
            PG[:] = 0.0
            for m in range(NXA):  # PG = P G_k, skipping G's zeros
                for j in range(NV):
                    gv = Gk[m, j]
                    if gv != 0.0:
                        for i in range(NXA):
                            PG[i, j] += P[i, m] * gv
            for i in range(j0, NV):
                for j in range(j0, i + 1):
                    v = Ht[k, i, j]
                    for m in range(NXA):
                        gv = Gk[m, i]
                        if gv != 0.0:
                            v += gv * PG[m, j]
                    Mk[i, j] = v
                    Mk[j, i] = v
        R = Mk[NXA:, NXA:]
        L = Ls[k]
        if not _cholesky(R, NU, L):
            return False
        if k == 0:
            break
        K = Ks[k]
        for i in range(NU):  # K = -(L L')^-1 S by rows (all columns at once): forward substitution
            for j in range(NXA):
                K[i, j] = -Mk[NXA + i, j]
            for m in range(i):
                c = L[i, m]
                for j in range(NXA):
                    K[i, j] -= c * K[m, j]
            for j in range(NXA):
                K[i, j] /= L[i, i]
        for i in range(NU - 1, -1, -1):  # back substitution
            for m in range(i + 1, NU):
                c = L[m, i]
                for j in range(NXA):
                    K[i, j] -= c * K[m, j]
            for j in range(NXA):
                K[i, j] /= L[i, i]
        Pk = Ps[k]
        for i in range(NXA):  # P_k = Q + S'K, along rows; its lower triangle is kept
            for j in range(NXA):
                Pk[i, j] = Mk[i, j]
            for a in range(NU):
                c = Mk[NXA + a, i]
                for j in range(NXA):
                    Pk[i, j] += c * K[a, j]
        for i in range(NXA):  # symmetric from the lower triangle
            for j in range(i + 1, NXA):
                Pk[i, j] = Pk[j, i]
    Ks[0, :, :] = 0.0
    return True


# -- rows ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _rows_dot(w: np.ndarray, s: np.ndarray, r_stage: np.ndarray, r_ptr: np.ndarray, e_var: np.ndarray,
              e_val: np.ndarray, out: np.ndarray) -> None:
    """``out_r = c_r' [w_{stage r}; s]`` for every inequality row."""
    for r in range(len(r_stage)):
        k = r_stage[r]
        v = 0.0
        for e in range(r_ptr[r], r_ptr[r + 1]):
            j = e_var[e]
            v += e_val[e] * (s[-1 - j] if j < 0 else w[k, j])
        out[r] = v


@njit(cache=True)
def _rows_transpose_add(y: np.ndarray, r_stage: np.ndarray, r_ptr: np.ndarray, e_var: np.ndarray,
                        e_val: np.ndarray, gw: np.ndarray, gs: np.ndarray) -> None:
    """``[gw; gs] += C' y``."""
    for r in range(len(r_stage)):
        k = r_stage[r]
        yr = y[r]
        if yr == 0.0:
            continue
        for e in range(r_ptr[r], r_ptr[r + 1]):
            j = e_var[e]
            if j < 0:
                gs[-1 - j] += e_val[e] * yr
            else:
                gw[k, j] += e_val[e] * yr


@njit(cache=True)
def _stage_gradient(dims: tuple, H: np.ndarray, g: np.ndarray, G: np.ndarray, w: np.ndarray, pi: np.ndarray,
                    out: np.ndarray, aug: bool, hd: np.ndarray) -> None:
    """``out = H w + g + G' pi_{k+1} - [pi_k; 0]`` per stage (stage 0's state part zero; ``aug``: by blocks).

    ``hd[k]``: stage k's Hessian block is diagonal (its pattern; :attr:`_StageMap.hd`), multiplied as one.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    for k in range(N + 1):
        nv = NXA if k == N else NV
        diagonal = hd[k] != 0
        for i in range(NV):
            v = 0.0
            if i < nv:
                v = g[k, i]
                if diagonal:
                    v += H[k, i, i] * w[k, i]
                else:
                    for j in range(nv):
                        v += H[k, i, j] * w[k, j]
                if i < NXA:
                    v -= pi[k, i]
            out[k, i] = v
        if k < N and aug:  # G_k' pi_{k+1} by blocks: [A' pi_x; 0; B' pi_x + pi_v]
            for m in range(NX):
                pm = pi[k + 1, m]
                for j in range(NX):
                    out[k, j] += G[k, m, j] * pm
                for a in range(NU):
                    out[k, NXA + a] += G[k, m, NXA + a] * pm
            for a in range(NU):
                out[k, NXA + a] += pi[k + 1, NX + a]
        elif k < N:
            for m in range(NXA):
                pm = pi[k + 1, m]
                for j in range(NV):
                    out[k, j] += G[k, m, j] * pm
    for i in range(NXA):
        out[0, i] = 0.0


@njit(cache=True)
def _step_to_boundary(v: np.ndarray, dv: np.ndarray, has: np.ndarray, alpha: float) -> float:
    for r in range(len(v)):
        if has[r] and dv[r] < 0.0:
            a = -v[r] / dv[r]
            if a < alpha:
                alpha = a
    return alpha


# -- the interior point method --------------------------------------------------------------------------------
@njit(cache=True)
def _residuals(dims: tuple, H: np.ndarray, g: np.ndarray, Hss: np.ndarray, gs: np.ndarray, G: np.ndarray, b: np.ndarray,
               r_stage: np.ndarray, r_ptr: np.ndarray, e_var: np.ndarray, e_val: np.ndarray, w: np.ndarray,
               s: np.ndarray, pi: np.ndarray, y: np.ndarray, cz: np.ndarray, rd: np.ndarray, rds: np.ndarray,
               re: np.ndarray, aug: bool, hd: np.ndarray) -> float:
    """The KKT residuals of the point ``(w, s, pi)`` with row multipliers ``y``, in place; ``max |re|``.

    The rows' values ``cz``, the stationarity residuals ``rd, rds`` and the dynamics residuals ``re``.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    ns = len(s)
    _rows_dot(w, s, r_stage, r_ptr, e_var, e_val, cz)
    _stage_gradient(dims, H, g, G, w, pi, rd, aug, hd)
    for j in range(ns):
        v = gs[j]
        for i in range(ns):
            v += Hss[j, i] * s[i]
        rds[j] = v
    _rows_transpose_add(y, r_stage, r_ptr, e_var, e_val, rd, rds)
    res = 0.0
    for k in range(N):
        if aug:  # G_k w_k by blocks: [A w_x + B w_u; w_u]
            for i in range(NX):
                v = b[k, i] - w[k + 1, i]
                for j in range(NX):
                    v += G[k, i, j] * w[k, j]
                for a in range(NU):
                    v += G[k, i, NXA + a] * w[k, NXA + a]
                re[k, i] = v
                res = max(res, abs(v))
            for a in range(NU):
                v = b[k, NX + a] - w[k + 1, NX + a] + w[k, NXA + a]
                re[k, NX + a] = v
                res = max(res, abs(v))
        else:
            for i in range(NXA):
                v = b[k, i] - w[k + 1, i]
                for j in range(NV):
                    v += G[k, i, j] * w[k, j]
                re[k, i] = v
                res = max(res, abs(v))
    return res


@njit(cache=True)
def ipm(dims: tuple, H: np.ndarray, g: np.ndarray, Hss: np.ndarray, gs: np.ndarray, G: np.ndarray, b: np.ndarray,
        r_stage: np.ndarray, r_ptr: np.ndarray, e_var: np.ndarray, e_val: np.ndarray,
        lo: np.ndarray, hi: np.ndarray, has_l: np.ndarray, has_u: np.ndarray, eqr: np.ndarray, rho_eq: float,
        eps_abs: float, eps_rel: float, max_iter: int,
        w: np.ndarray, s: np.ndarray, pi: np.ndarray, tl: np.ndarray, tu: np.ndarray,
        laml: np.ndarray, lamu: np.ndarray,
        Ht: np.ndarray, Hws: np.ndarray, Hsst: np.ndarray, Ps: np.ndarray, Ls: np.ndarray, Ks: np.ndarray,
        PG: np.ndarray, Mk: np.ndarray, col: np.ndarray, p: np.ndarray, kk: np.ndarray, t: np.ndarray,
        gt: np.ndarray, Gam: np.ndarray, KS: np.ndarray, Fw: np.ndarray, S: np.ndarray, LS: np.ndarray,
        rd: np.ndarray, rds: np.ndarray, re: np.ndarray, rl: np.ndarray, ru: np.ndarray, cz: np.ndarray,
        sig: np.ndarray, rho: np.ndarray, gw: np.ndarray, gss: np.ndarray, dw: np.ndarray, ds: np.ndarray,
        dpi: np.ndarray, dcz: np.ndarray, dtl: np.ndarray, dtu: np.ndarray, dll: np.ndarray, dlu: np.ndarray,
        atw: np.ndarray, ats: np.ndarray, yr: np.ndarray, ind_l: np.ndarray, ind_u: np.ndarray,
        info: np.ndarray, sl: np.ndarray, hd: np.ndarray, aug: bool = False) -> int:
    """Mehrotra predictor-corrector interior point method on the stage QP (see the module docstring).

    Rows ``lo <= c'z <= hi`` with slacks ``tl = c'z - lo``, ``tu = hi - c'z`` on their finite sides
    (``has_l``, ``has_u``) and multipliers ``laml``, ``lamu >= 0`` (the QP's ``y = lamu - laml``).
    Rows of equal bounds (``eqr``; neither side flagged) are equalities with a free multiplier
    (kept in ``lamu``), by a proximal term: ``c'dz - dy / rho_eq = -(c'z - hi)`` (no barrier,
    whose two slacks would both have to vanish).
    Starts from ``w, s, pi, tl, tu, laml, lamu`` as given (infeasible start). Stops when the
    dynamics, rows and stationarity residuals are within ``eps_abs + eps_rel * scale`` and the
    mean complementarity within ``eps_abs``; or when the multipliers certify that the rows are
    infeasible (the Farkas test of :func:`_infeasible`); or after ``max_iter`` iterations.
    ``info`` receives (iterations, primal residual, dual residual, mu); ``ind_l``, ``ind_u`` the
    Tapia indicators of the last step (``dt/t - dlam/lam``, negative for a side that is becoming
    active, whatever the rows' scaling). The remaining arguments are workspaces. Returns a status
    code (:data:`SOLVED` ...).
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    ns = len(s)
    nr = len(lo)
    n_sides = 0
    for r in range(nr):
        n_sides += has_l[r] + has_u[r]
    gscale = 0.0
    for k in range(N + 1):
        for i in range(NV):
            gscale = max(gscale, abs(g[k, i]))
    for j in range(ns):
        gscale = max(gscale, abs(gs[j]))
    bscale = 0.0
    for k in range(N):
        for i in range(NXA):
            bscale = max(bscale, abs(b[k, i]))
    for r in range(nr):
        if has_l[r]:
            bscale = max(bscale, abs(lo[r]))
        if has_u[r]:
            bscale = max(bscale, abs(hi[r]))
    tol_p = eps_abs + eps_rel * bscale
    tol_d = eps_abs + eps_rel * gscale
    status = MAX_ITER
    it = 0
    res_p = res_d = mu = np.inf
    while True:
        # -- residuals -----------------------------------------------------------------------
        for r in range(nr):
            yr[r] = lamu[r] - laml[r]
        res_p = _residuals(dims, H, g, Hss, gs, G, b, r_stage, r_ptr, e_var, e_val, w, s, pi, yr, cz, rd, rds, re,
                            aug, hd)
        gap = 0.0
        for r in range(nr):
            rl[r] = cz[r] - lo[r] - tl[r] if has_l[r] else 0.0
            ru[r] = hi[r] - cz[r] - tu[r] if has_u[r] else (cz[r] - hi[r] if eqr[r] else 0.0)
            res_p = max(res_p, abs(rl[r]), abs(ru[r]))
            if has_l[r]:
                gap += tl[r] * laml[r]
            if has_u[r]:
                gap += tu[r] * lamu[r]
        mu = gap / n_sides if n_sides else 0.0
        res_d = 0.0
        for k in range(N + 1):
            for i in range(NV):
                res_d = max(res_d, abs(rd[k, i]))
        for j in range(ns):
            res_d = max(res_d, abs(rds[j]))
        if not (np.isfinite(res_p) and np.isfinite(res_d) and np.isfinite(mu)):
            status = NUMERICAL
            break
        if res_p <= tol_p and res_d <= tol_d and mu <= eps_abs:
            status = SOLVED
            break
        if it > 0 and res_p > tol_p and _infeasible(dims, G, b, pi, r_stage, r_ptr, e_var, e_val, lo, hi, has_l, has_u,
                                                    eqr, laml, lamu, yr, atw, ats):
            status = INFEASIBLE
            break
        if it >= max_iter:
            status = MAX_ITER
            if res_p <= 1e3 * tol_p and res_d <= 1e3 * tol_d and mu <= 1e3 * eps_abs:
                status = INACCURATE  # within a thousand times the tolerances
            break
        it += 1
        # -- the Newton matrix: H + C' Sigma C, by stages, the slacks' coupling apart ---------------
        for r in range(nr):
            v = 0.0
            if has_l[r]:
                v += laml[r] / tl[r]
            if has_u[r]:
                v += lamu[r] / tu[r]
            if eqr[r]:
                v = rho_eq
            sig[r] = v
        if not _newton_matrix(dims, H, Hss, r_stage, r_ptr, e_var, e_val, sig, G, Ht, Hws, Hsst, Ps, Ls, Ks, PG, Mk,
                              col, p, kk, t, gt, Gam, KS, Fw, S, LS, sl, aug):
            status = NUMERICAL
            break
        # -- predictor (affine) and corrector -----------------------------------------------------
        alpha = 0.0
        sigma_mu = 0.0
        for phase in range(2):
            for r in range(nr):
                v = 0.0
                if has_u[r]:
                    rc = tu[r] * lamu[r] - sigma_mu
                    if phase == 1:
                        rc += dtu[r] * dlu[r]
                    v += (-rc - lamu[r] * ru[r]) / tu[r]
                if has_l[r]:
                    rc = tl[r] * laml[r] - sigma_mu
                    if phase == 1:
                        rc += dtl[r] * dll[r]
                    v -= (-rc - laml[r] * rl[r]) / tl[r]
                if eqr[r]:
                    v = rho_eq * ru[r]
                rho[r] = v
            gw[:] = rd
            gss[:] = rds
            _rows_transpose_add(rho, r_stage, r_ptr, e_var, e_val, gw, gss)
            _newton_solve(dims, gw, gss, re, G, Ps, Ls, Ks, Gam, KS, LS, dw, ds, dpi, p, kk, t, gt, sl, aug)
            _rows_dot(dw, ds, r_stage, r_ptr, e_var, e_val, dcz)
            for r in range(nr):
                if has_l[r]:
                    rc = tl[r] * laml[r] - sigma_mu + (dtl[r] * dll[r] if phase == 1 else 0.0)
                    dtl[r] = rl[r] + dcz[r]
                    dll[r] = (-rc - laml[r] * dtl[r]) / tl[r]
                else:
                    dtl[r] = 0.0
                    dll[r] = 0.0
                if has_u[r]:
                    rc = tu[r] * lamu[r] - sigma_mu + (dtu[r] * dlu[r] if phase == 1 else 0.0)
                    dtu[r] = ru[r] - dcz[r]
                    dlu[r] = (-rc - lamu[r] * dtu[r]) / tu[r]
                else:
                    dtu[r] = 0.0
                    dlu[r] = rho_eq * (dcz[r] + ru[r]) if eqr[r] else 0.0
            alpha = _step_to_boundary(tl, dtl, has_l, 1.0)
            alpha = _step_to_boundary(tu, dtu, has_u, alpha)
            alpha = _step_to_boundary(laml, dll, has_l, alpha)
            alpha = _step_to_boundary(lamu, dlu, has_u, alpha)
            if phase == 0:
                if n_sides == 0:
                    break
                gap_aff = 0.0
                for r in range(nr):
                    if has_l[r]:
                        gap_aff += (tl[r] + alpha * dtl[r]) * (laml[r] + alpha * dll[r])
                    if has_u[r]:
                        gap_aff += (tu[r] + alpha * dtu[r]) * (lamu[r] + alpha * dlu[r])
                mu_aff = gap_aff / n_sides
                ratio = mu_aff / mu if mu > 0.0 else 0.0
                sigma_mu = ratio * ratio * ratio * mu
                if mu < res_d:  # keep centred while stationarity lags (else mu collapses first)
                    sigma_mu = max(sigma_mu, 0.3 * mu)
        alpha = min(1.0, 0.995 * alpha) if n_sides else 1.0
        # -- the step ------------------------------------------------------------------------
        for k in range(N + 1):
            for m in range(NV):
                w[k, m] += alpha * dw[k, m]
            for m in range(NXA):
                pi[k, m] += alpha * dpi[k, m]
        for j in range(ns):
            s[j] += alpha * ds[j]
        for r in range(nr):
            if has_l[r]:
                ind_l[r] = dtl[r] / tl[r] - dll[r] / laml[r]  # < 0: t falls faster than lam (Tapia)
                tl[r] += alpha * dtl[r]
                laml[r] += alpha * dll[r]
            if has_u[r]:
                ind_u[r] = dtu[r] / tu[r] - dlu[r] / lamu[r]
                tu[r] += alpha * dtu[r]
                lamu[r] += alpha * dlu[r]
            elif eqr[r]:
                lamu[r] += alpha * dlu[r]
    if status == NUMERICAL and res_p > tol_p and _infeasible(dims, G, b, pi, r_stage, r_ptr, e_var, e_val, lo, hi,
                                                             has_l, has_u, eqr, laml, lamu, yr, atw, ats):
        status = INFEASIBLE  # the factorisation failed on diverging multipliers that certify it
    info[0] = it
    info[1] = res_p
    info[2] = res_d
    info[3] = mu
    return status


@njit(cache=True)
def _infeasible(dims: tuple, G: np.ndarray, b: np.ndarray, pi: np.ndarray, r_stage: np.ndarray, r_ptr: np.ndarray,
                e_var: np.ndarray, e_val: np.ndarray, lo: np.ndarray, hi: np.ndarray, has_l: np.ndarray,
                has_u: np.ndarray, eqr: np.ndarray, laml: np.ndarray, lamu: np.ndarray, yr: np.ndarray, atw: np.ndarray,
                ats: np.ndarray) -> bool:
    """The current multipliers are a Farkas certificate of infeasible rows (to :data:`INFEASIBLE_EPS`).

    With ``y`` the multipliers of all the constraints (``-pi`` of the dynamics ``x_{k+1} - G_k w_k
    = b_k``, ``lamu - laml`` of the rows), the rows are infeasible when ``A' y = 0`` and
    ``sum b' y_dyn + hi' lamu - lo' laml < 0`` (OSQP's test, on the iterate). Both are checked
    relative to ``|y|``, which diverges on an infeasible problem; ``|y|`` must also exceed
    :data:`INFEASIBLE_Y` (the multipliers of this scaled QP are small on its feasible problems),
    so that a feasible problem with large, nearly cancelling multipliers is not taken for an
    infeasible one.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    ny = 0.0
    support = 0.0
    for k in range(1, N + 1):
        for i in range(NXA):
            ny = max(ny, abs(pi[k, i]))
            support -= b[k - 1, i] * pi[k, i]
    for r in range(len(yr)):
        yr[r] = lamu[r] - laml[r]
        ny = max(ny, abs(yr[r]))
        if has_u[r] or eqr[r]:
            support += hi[r] * lamu[r]
        if has_l[r]:
            support -= lo[r] * laml[r]
    if not ny > INFEASIBLE_Y:
        return False
    eps = INFEASIBLE_EPS * ny
    if not support < -eps:
        return False
    atw[:] = 0.0
    ats[:] = 0.0
    for k in range(N + 1):
        nv = NXA if k == N else NV
        for i in range(nv):
            v = 0.0
            if k < N:
                for m in range(NXA):
                    v += G[k, m, i] * pi[k + 1, m]
            if i < NXA and k > 0:
                v -= pi[k, i]
            atw[k, i] = v
    _rows_transpose_add(yr, r_stage, r_ptr, e_var, e_val, atw, ats)
    for k in range(N + 1):
        for i in range(NV):
            if k == 0 and i < NXA:
                continue
            if abs(atw[k, i]) > eps:
                return False
    for j in range(len(ats)):
        if abs(ats[j]) > eps:
            return False
    return True


# -- polishing on the active set ------------------------------------------------------------------------------
@njit(cache=True)
def _newton_matrix(dims: tuple, H: np.ndarray, Hss: np.ndarray, r_stage: np.ndarray, r_ptr: np.ndarray,
                   e_var: np.ndarray, e_val: np.ndarray, sig: np.ndarray, G: np.ndarray, Ht: np.ndarray,
                   Hws: np.ndarray, Hsst: np.ndarray, Ps: np.ndarray, Ls: np.ndarray, Ks: np.ndarray, PG: np.ndarray,
                   Mk: np.ndarray, col: np.ndarray, p: np.ndarray, kk: np.ndarray, t: np.ndarray, gt: np.ndarray,
                   Gam: np.ndarray, KS: np.ndarray, Fw: np.ndarray, S: np.ndarray, LS: np.ndarray,
                   sl: np.ndarray, aug: bool) -> bool:
    """Factor ``H + C' diag(sig) C``: the stages by Riccati, the slacks by their Schur complement.

    The slacks' columns ``F`` (``Hws``: how the rows couple the slacks with each stage) are carried
    through the same backward recursion as a parameter of the cost to go,
    ``V_k(x, s) = x'P_k x/2 + x'Gam_k s + ...``: ``KS_k = -(R + B'PB)^-1 (F_u + B'Gam_{k+1})`` (the
    moves' response to the slacks) and ``Gam_k = F_x + A'Gam_{k+1} + K_k'(F_u + B'Gam_{k+1})``. Their
    sum ``S = Hss - F'K^-1 F`` (the Schur complement of the stage system, what ``ns`` back-solves
    would give) is factored by Cholesky into ``LS``. ``Fw`` is a workspace. Only the slacks that a
    row of ``sig != 0`` couples with a stage variable go through the recursion (their columns
    ``sl[1: 1 + sl[0]]``; :func:`_newton_solve` reads the list): ``Fw``, ``Gam`` and ``KS`` hold
    their columns compactly (column c: slack ``sl[1 + c]``), the others' are zero and neither
    computed nor read (an active-set polish with no soft row held couples none, and its
    factorisation is the stages' alone). ``aug``: every ``G_k = [[A, 0, B], [0, 0, I]]``
    (the backend's ``_StageMap.aug``, from the pattern; :func:`augmented_all` checks the values), multiplied by
    blocks.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    ns = Hss.shape[0]
    Ht[:] = H
    Hsst[:] = Hss  # (Hws is zero on entry: its columns are cleared after use, below)
    for j in range(ns + 1):
        sl[j] = 0
    for r in range(len(r_stage)):
        k, sr = r_stage[r], sig[r]
        if sr == 0.0:
            continue
        for e1 in range(r_ptr[r], r_ptr[r + 1]):
            j1, c1 = e_var[e1], sr * e_val[e1]
            for e2 in range(r_ptr[r], r_ptr[r + 1]):
                j2, c = e_var[e2], c1 * e_val[e2]
                if j1 >= 0 and j2 >= 0:
                    Ht[k, j1, j2] += c
                elif j1 < 0 and j2 < 0:
                    Hsst[-1 - j1, -1 - j2] += c
                elif j1 >= 0:
                    Hws[-1 - j2, k, j1] += c
                    sl[-j2] = 1  # slack -1 - j2 is coupled (its flag at 1 + its index)
    nc = 0
    for j in range(ns):  # the coupled slacks' list, in place of the flags
        if sl[1 + j]:
            sl[1 + nc] = j
            nc += 1
    sl[0] = nc
    if not factor(dims, Ht, G, Ps, Ls, Ks, PG, Mk, col):
        for c in range(nc):
            Hws[sl[1 + c]] = 0.0
        return False
    if ns == 0:
        return True
    S[:] = Hsst
    # the coupled slacks' columns of Fw, Gam and KS are compact: column c is the slack sl[1 + c]
    for i in range(NXA):
        for c in range(nc):
            Gam[N, i, c] = Hws[sl[1 + c], N, i]
    for k in range(N - 1, -1, -1):
        if nc == 0:
            break
        Gk = G[k]
        Gn = Gam[k + 1]
        for v in range(NV):  # Fw = F_k + G_k' Gam_{k+1}
            for c in range(nc):
                Fw[v, c] = Hws[sl[1 + c], k, v]
        if aug:  # by blocks: [A' Gam_x; 0; B' Gam_x + Gam_v]
            for m in range(NX):
                for v in range(NX):
                    gmv = Gk[m, v]
                    for c in range(nc):
                        Fw[v, c] += gmv * Gn[m, c]
                for a in range(NU):
                    gmv = Gk[m, NXA + a]
                    for c in range(nc):
                        Fw[NXA + a, c] += gmv * Gn[m, c]
            for a in range(NU):
                for c in range(nc):
                    Fw[NXA + a, c] += Gn[NX + a, c]
        else:
            for m in range(NXA):
                for v in range(NV):
                    gmv = Gk[m, v]
                    if gmv != 0.0:
                        for c in range(nc):
                            Fw[v, c] += gmv * Gn[m, c]
        for c in range(nc):
            for a in range(NU):
                col[a] = Fw[NXA + a, c]
            _cho_solve(Ls[k], NU, col)
            for a in range(NU):
                KS[k, a, c] = -col[a]
        for ci in range(nc):
            i = sl[1 + ci]
            for c in range(nc):
                v = 0.0
                for a in range(NU):
                    v += Fw[NXA + a, ci] * KS[k, a, c]
                S[i, sl[1 + c]] += v
        if k > 0:
            K = Ks[k]
            for i in range(NXA):
                for c in range(nc):
                    v = Fw[i, c]
                    for a in range(NU):
                        v += K[a, i] * Fw[NXA + a, c]
                    Gam[k, i, c] = v
    for c in range(nc):  # Hws back to zero for the next call (only the coupled slacks' columns were written)
        Hws[sl[1 + c]] = 0.0
    for i in range(ns):  # symmetric up to round-off
        for j in range(i):
            v = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = v
            S[j, i] = v
    return _cholesky(S, ns, LS)


@njit(cache=True)
def _newton_solve(dims: tuple, gw: np.ndarray, gss: np.ndarray, re: np.ndarray, G: np.ndarray, Ps: np.ndarray,
                  Ls: np.ndarray, Ks: np.ndarray, Gam: np.ndarray, KS: np.ndarray, LS: np.ndarray, dw: np.ndarray,
                  ds: np.ndarray, dpi: np.ndarray, p: np.ndarray, kk: np.ndarray, t: np.ndarray,
                  gt: np.ndarray, sl: np.ndarray, aug: bool) -> None:
    """The step of the system :func:`_newton_matrix` factored, for the residuals ``gw``, ``gss``, ``re``.

    ``gw``, ``gss``: the stage and slack gradients; ``re``: the dynamics residuals. The backward
    pass also gathers the slacks' gradient of the cost to go (``Gam' b`` and ``KS' r``), the
    slacks' step is solved with ``LS``, and the forward pass adds their response (``KS``, ``Gam``).
    Returns the step ``dw``, ``ds`` and the dynamics multipliers' ``dpi``. ``sl``: the coupled slacks
    of the factorisation (:func:`_newton_matrix`; their columns of ``Gam``, ``KS`` compact), the others' zero.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    ns = len(ds)
    nc = sl[0] if ns else 0
    for j in range(ns):
        ds[j] = 0.0
    for i in range(NXA):
        p[N, i] = gw[N, i]
    for k in range(N - 1, -1, -1):
        Gk = G[k]
        P = Ps[k + 1]
        for i in range(NXA):
            v = p[k + 1, i]
            for j in range(NXA):
                v += P[i, j] * re[k, j]
            t[i] = v
        for j in range(NV):
            gt[j] = gw[k, j]
        if aug:  # G_k' t by blocks: [A' t_x; 0; B' t_x + t_v]
            for m in range(NX):
                tm = t[m]
                for j in range(NX):
                    gt[j] += Gk[m, j] * tm
                for a in range(NU):
                    gt[NXA + a] += Gk[m, NXA + a] * tm
            for a in range(NU):
                gt[NXA + a] += t[NX + a]
        else:
            for m in range(NXA):
                tm = t[m]
                for j in range(NV):
                    gm = Gk[m, j]
                    if gm != 0.0:
                        gt[j] += gm * tm
        for a in range(NU):
            kk[k, a] = gt[NXA + a]
        if k > 0:
            K = Ks[k]
            for i in range(NXA):
                v = gt[i]
                for a in range(NU):
                    v += K[a, i] * kk[k, a]
                p[k, i] = v
        for c in range(nc):  # the slacks' gradient of the cost to go (the coupled ones, compact; 0 for the others)
            v = 0.0
            for i in range(NXA):
                v += Gam[k + 1, i, c] * re[k, i]
            for a in range(NU):
                v += KS[k, a, c] * kk[k, a]
            ds[sl[1 + c]] += v
        _cho_solve(Ls[k], NU, kk[k])
        for a in range(NU):
            kk[k, a] = -kk[k, a]
    if ns:
        for j in range(ns):
            ds[j] = -(gss[j] + ds[j])
        _cho_solve(LS, ns, ds)
    for i in range(NXA):
        dw[0, i] = 0.0
    for k in range(N):
        K = Ks[k]
        Gk = G[k]
        for a in range(NU):
            v = kk[k, a]
            if k > 0:
                for j in range(NXA):
                    v += K[a, j] * dw[k, j]
            for c in range(nc):
                v += KS[k, a, c] * ds[sl[1 + c]]
            dw[k, NXA + a] = v
        if aug:  # G_k dw_k by blocks: [A dw_x + B dw_u; dw_u]
            for i in range(NX):
                v = re[k, i]
                for j in range(NX):
                    v += Gk[i, j] * dw[k, j]
                for a in range(NU):
                    v += Gk[i, NXA + a] * dw[k, NXA + a]
                dw[k + 1, i] = v
            for a in range(NU):
                dw[k + 1, NX + a] = re[k, NX + a] + dw[k, NXA + a]
        else:
            for i in range(NXA):
                v = re[k, i]
                for j in range(NV):
                    gij = Gk[i, j]
                    if gij != 0.0:
                        v += gij * dw[k, j]
                dw[k + 1, i] = v
        P = Ps[k + 1]
        for i in range(NXA):
            v = p[k + 1, i]
            for j in range(NXA):
                v += P[i, j] * dw[k + 1, j]
            for c in range(nc):
                v += Gam[k + 1, i, c] * ds[sl[1 + c]]
            dpi[k + 1, i] = v
    for a in range(NU):
        dw[N, NXA + a] = 0.0
    for i in range(NXA):
        dpi[0, i] = 0.0


@njit(cache=True)
def polish(dims: tuple, H: np.ndarray, g: np.ndarray, Hss: np.ndarray, gs: np.ndarray, G: np.ndarray, b: np.ndarray,
           r_stage: np.ndarray, r_ptr: np.ndarray, e_var: np.ndarray, e_val: np.ndarray,
           lo: np.ndarray, hi: np.ndarray, has_l: np.ndarray, has_u: np.ndarray, eqr: np.ndarray, tol: float,
           rho: float, refine: int, rounds: int, ratio: float, w: np.ndarray, s: np.ndarray, pi: np.ndarray,
           tl: np.ndarray, tu: np.ndarray, laml: np.ndarray, lamu: np.ndarray, wp: np.ndarray, sp: np.ndarray,
           pip: np.ndarray, yp: np.ndarray, side: np.ndarray, bnd: np.ndarray, wc: np.ndarray, sc: np.ndarray,
           czc: np.ndarray, ind_l: np.ndarray, ind_u: np.ndarray, Ht: np.ndarray, Hws: np.ndarray,
           Hsst: np.ndarray, Ps: np.ndarray, Ls: np.ndarray, Ks: np.ndarray,
           PG: np.ndarray, Mk: np.ndarray, col: np.ndarray, p: np.ndarray, kk: np.ndarray, t: np.ndarray,
           gt: np.ndarray, Gam: np.ndarray, KS: np.ndarray, Fw: np.ndarray, S: np.ndarray, LS: np.ndarray,
           rd: np.ndarray, rds: np.ndarray, re: np.ndarray, cz: np.ndarray, sig: np.ndarray, rho_r: np.ndarray,
           gw: np.ndarray, gss: np.ndarray, dw: np.ndarray, ds: np.ndarray, dpi: np.ndarray, dcz: np.ndarray,
           sl: np.ndarray, stats: np.ndarray, hd: np.ndarray, greedy: bool = False, aug: bool = False) -> int:
    """The exact solution on the interior point solution's active set, if it is the optimum.

    Rows of equal bounds (``eqr``) are always held (``side = 2``, a multiplier of either sign).
    Another row side is taken as active where the last step's Tapia indicator says so (``ind < 0``:
    its slack falls faster than its multiplier; unlike ``lam > t``, this does not depend on the
    rows' scaling, and the multipliers of the scaled QP are small), for ``ratio <= 0``; else where
    ``lam > ratio t`` (the second guess of the backend when the first set is inconsistent). The
    equality-constrained QP of those rows is solved by iterative refinement of its regularised
    KKT system (``rho``: the rows' penalty, ``refine`` steps at most), each step one back-solve
    of the factorisation of ``H + rho C_A' C_A``. The result (``wp, sp, pip``, row multipliers
    ``yp``) is accepted when its KKT residuals are within ``tol``, every other row holds to
    ``tol`` and every active multiplier has its sign: it is then the QP's optimum, exact up to
    round-off, whatever the interior point tolerance was. Otherwise a few steps of a primal
    active-set method follow (``rounds`` solves in all), from the interior point solution (nearly
    feasible): the step towards the set's solution stops at the first row left out that it would
    violate, which joins the set; at a feasible solution, the row of the most wrong-signed
    multiplier leaves it. Every set is thus consistent (``wc, sc, czc``: the current point).
    ``greedy`` (the warm start's guess, not an interior point solution): every row the set's
    solution violates joins the set at once; at the first feasible solution every wrong-signed row
    leaves it at once, at later ones the most wrong-signed one (fewer sets, so fewer
    factorisations, when many rows change from one step to the next; not monotone, but an answer
    is accepted only on the same KKT test). Returns :data:`POLISHED` or why not.
    """
    NV = _sizes(dims)[3]  # the stage size (module docstring)
    nr = len(lo)
    for r in range(nr):
        side[r] = 0
        sig[r] = 0.0
        yp[r] = 0.0
        au = has_u[r] and (ind_u[r] < 0.0 if ratio <= 0.0 else lamu[r] > ratio * tu[r])
        al = has_l[r] and (ind_l[r] < 0.0 if ratio <= 0.0 else laml[r] > ratio * tl[r])
        if au and (not al or lamu[r] >= laml[r]):
            side[r], bnd[r], sig[r] = 1, hi[r], rho
            yp[r] = lamu[r] - laml[r]
        elif al:
            side[r], bnd[r], sig[r] = -1, lo[r], rho
            yp[r] = lamu[r] - laml[r]
        elif eqr[r]:  # an equality: always held, its multiplier of either sign
            side[r], bnd[r], sig[r] = 2, hi[r], rho
            yp[r] = lamu[r]
    wc[:] = w  # the current point of the active-set steps, nearly feasible
    sc[:] = s
    _rows_dot(wc, sc, r_stage, r_ptr, e_var, e_val, czc)
    wp[:] = w
    sp[:] = s
    pip[:] = pi
    outcome = POLISH_VIOLATED
    dropped_once = False
    stats[:] = 0
    for _ in range(rounds):
        stats[0] += 1
        outcome = _polish_on(dims, H, g, Hss, gs, G, b, r_stage, r_ptr, e_var, e_val, tol, rho, refine, wp, sp,
                             pip, yp, side, bnd, Ht, Hws, Hsst, Ps, Ls, Ks, PG, Mk, col, p, kk, t, gt, Gam, KS, Fw,
                             S, LS, rd, rds, re, cz, sig, rho_r, gw, gss, dw, ds, dpi, dcz, sl, stats, aug,
                             hd)
        if outcome != POLISHED:
            return outcome
        if not stats[2]:  # (the refinement's last residual was not at this point: the rows' values again)
            _rows_dot(wp, sp, r_stage, r_ptr, e_var, e_val, cz)
        if greedy:
            changed = False
            for r in range(nr):  # every violated row joins
                if side[r] != 0:
                    continue
                if has_u[r] and cz[r] > hi[r] + tol:
                    side[r], bnd[r], sig[r], yp[r] = 1, hi[r], rho, 0.0
                    changed = True
                elif has_l[r] and cz[r] < lo[r] - tol:
                    side[r], bnd[r], sig[r], yp[r] = -1, lo[r], rho, 0.0
                    changed = True
            if changed:
                outcome = POLISH_VIOLATED
                continue
            worst, drop = -tol, -1  # feasible: the wrong-signed rows leave (all of them the first time)
            for r in range(nr):
                if (side[r] == 1 or side[r] == -1) and side[r] * yp[r] < -tol:
                    if not dropped_once:
                        side[r], sig[r], yp[r] = 0, 0.0, 0.0
                        changed = True
                    elif side[r] * yp[r] < worst:
                        worst, drop = side[r] * yp[r], r
            if drop >= 0:
                side[drop], sig[drop], yp[drop] = 0, 0.0, 0.0
                changed = True
            if not changed:
                return POLISHED
            dropped_once = True
            outcome = POLISH_SIGN
            continue
        alpha, block, bside = 1.0, -1, 0  # the ratio test on the rows left out, from the current point
        for r in range(nr):
            if side[r] != 0:
                continue
            d = cz[r] - czc[r]
            if has_u[r] and cz[r] > hi[r] + tol:
                a = (hi[r] - czc[r]) / d if d > 0.0 else 0.0
                a = min(max(a, 0.0), 1.0)
                if a < alpha or block < 0:
                    alpha, block, bside = a, r, 1
            if has_l[r] and cz[r] < lo[r] - tol:
                a = (lo[r] - czc[r]) / d if d < 0.0 else 0.0
                a = min(max(a, 0.0), 1.0)
                if a < alpha or block < 0:
                    alpha, block, bside = a, r, -1
        if block >= 0:  # step to the first row met; it joins the set
            for k in range(wc.shape[0]):
                for m in range(NV):
                    wc[k, m] += alpha * (wp[k, m] - wc[k, m])
            for j in range(len(sc)):
                sc[j] += alpha * (sp[j] - sc[j])
            for r in range(nr):
                czc[r] += alpha * (cz[r] - czc[r])
            side[block], sig[block] = bside, rho
            bnd[block] = hi[block] if bside > 0 else lo[block]
            wp[:] = wc
            sp[:] = sc
            outcome = POLISH_VIOLATED
            continue
        worst, drop = -tol, -1  # feasible: the row of the most wrong-signed multiplier leaves
        for r in range(nr):
            if (side[r] == 1 or side[r] == -1) and side[r] * yp[r] < worst:
                worst, drop = side[r] * yp[r], r
        if drop < 0:
            return POLISHED
        side[drop], sig[drop], yp[drop] = 0, 0.0, 0.0
        wc[:] = wp
        sc[:] = sp
        czc[:] = cz
        outcome = POLISH_SIGN
    return outcome


@njit(cache=True)
def _polish_on(dims: tuple, H: np.ndarray, g: np.ndarray, Hss: np.ndarray, gs: np.ndarray, G: np.ndarray, b: np.ndarray,
               r_stage: np.ndarray, r_ptr: np.ndarray, e_var: np.ndarray, e_val: np.ndarray, tol: float, rho: float,
               refine: int, wp: np.ndarray, sp: np.ndarray, pip: np.ndarray, yp: np.ndarray, side: np.ndarray,
               bnd: np.ndarray, Ht: np.ndarray, Hws: np.ndarray, Hsst: np.ndarray, Ps: np.ndarray, Ls: np.ndarray,
               Ks: np.ndarray, PG: np.ndarray, Mk: np.ndarray, col: np.ndarray, p: np.ndarray, kk: np.ndarray,
               t: np.ndarray, gt: np.ndarray, Gam: np.ndarray, KS: np.ndarray, Fw: np.ndarray, S: np.ndarray,
               LS: np.ndarray, rd: np.ndarray, rds: np.ndarray, re: np.ndarray, cz: np.ndarray, sig: np.ndarray,
               rho_r: np.ndarray, gw: np.ndarray, gss: np.ndarray, dw: np.ndarray, ds: np.ndarray, dpi: np.ndarray,
               dcz: np.ndarray, sl: np.ndarray, stats: np.ndarray, aug: bool, hd: np.ndarray) -> int:
    """Solve the QP with the rows ``side != 0`` held at ``bnd`` by refinement from ``wp, sp, pip, yp``."""
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = G.shape[0]
    ns = len(sp)
    nr = len(side)
    if not _newton_matrix(dims, H, Hss, r_stage, r_ptr, e_var, e_val, sig, G, Ht, Hws, Hsst, Ps, Ls, Ks, PG, Mk, col,
                          p, kk, t, gt, Gam, KS, Fw, S, LS, sl, aug):
        return POLISH_SINGULAR
    res = np.inf
    stats[2] = 0  # 1 when the loop ends on the residuals of the final point (cz: its rows' values)
    for _ in range(refine + 1):
        res = _residuals(dims, H, g, Hss, gs, G, b, r_stage, r_ptr, e_var, e_val, wp, sp, pip, yp, cz, rd, rds, re,
                         aug, hd)
        for k in range(N + 1):
            for i in range(NV):
                res = max(res, abs(rd[k, i]))
        for j in range(ns):
            res = max(res, abs(rds[j]))
        for r in range(nr):
            rho_r[r] = 0.0
            if side[r] != 0:
                v = cz[r] - bnd[r]
                res = max(res, abs(v))
                rho_r[r] = rho * v
        if not np.isfinite(res):
            return POLISH_RESIDUAL
        if res <= 1e-3 * tol:
            stats[2] = 1
            break
        stats[1] += 1
        gw[:] = rd
        gss[:] = rds
        _rows_transpose_add(rho_r, r_stage, r_ptr, e_var, e_val, gw, gss)
        _newton_solve(dims, gw, gss, re, G, Ps, Ls, Ks, Gam, KS, LS, dw, ds, dpi, p, kk, t, gt, sl, aug)
        _rows_dot(dw, ds, r_stage, r_ptr, e_var, e_val, dcz)
        for k in range(N + 1):
            for m in range(NV):
                wp[k, m] += dw[k, m]
            for m in range(NXA):
                pip[k, m] += dpi[k, m]
        for j in range(ns):
            sp[j] += ds[j]
        for r in range(nr):
            if side[r] != 0:
                yp[r] += rho * dcz[r] + rho_r[r]
    if not res <= tol:
        return POLISH_RESIDUAL
    return POLISHED


@njit(cache=True)
def warm_guess(dims: tuple, x: np.ndarray, y: np.ndarray, shift: np.ndarray, u_off: int, s_off: int, nd: int,
               eps: float, has_l: np.ndarray, has_u: np.ndarray, w: np.ndarray, s: np.ndarray, pi: np.ndarray,
               tl: np.ndarray, tu: np.ndarray, laml: np.ndarray, lamu: np.ndarray) -> None:
    """The warm start's point and active set for :func:`polish` (``ratio > 0``), in place.

    The stage point of the sparse QP's ``x = [e_1..e_N, V, s]`` (``w[k] = [e_k; v_{k-1}; v_k]``,
    ``s``; ``pi = 0``), and each limit row's side from the previous multipliers ``y[nd:]`` of the
    row ``shift[r]`` (the same kind of row one stage later: the previous step's plan shifted by one
    stage, as ``x`` is): upper when ``y > eps``, lower when ``y < -eps`` (``lam = |y|``, ``t = 0``
    on that side: the polish starts its multiplier there), else none.
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = w.shape[0] - 1
    w[:] = 0.0
    for k in range(N):
        for i in range(NX):
            w[k + 1, i] = x[k * NX + i]
        for j in range(NU):
            v = x[u_off + k * NU + j]
            w[k, NXA + j] = v
            w[k + 1, NX + j] = v
    for j in range(len(s)):
        s[j] = x[s_off + j]
    pi[:] = 0.0
    for r in range(len(tl)):
        prev = y[nd + shift[r]]
        up = has_u[r] and prev > eps
        lo = has_l[r] and prev < -eps
        lamu[r] = prev if up else 0.0  # the previous multiplier: the polish's first estimate of the row's
        laml[r] = -prev if lo else 0.0  # (its refinement then starts close: one back-solve fewer than from 1)
        tu[r] = 0.0 if up else 1.0
        tl[r] = 0.0 if lo else 1.0


@njit(cache=True)
def cold_start(lo: np.ndarray, hi: np.ndarray, has_l: np.ndarray, has_u: np.ndarray, t0: float, mu0: float,
               w: np.ndarray, s: np.ndarray, pi: np.ndarray, tl: np.ndarray, tu: np.ndarray, laml: np.ndarray,
               lamu: np.ndarray) -> None:
    """The interior point method's cold start, in place.

    ``z = 0``, the row slacks of ``z = 0`` (at least ``t0``) and multipliers that centre them
    (``t lam = mu0`` on every finite side, 0 on the others).
    """
    w[:] = 0.0
    s[:] = 0.0
    pi[:] = 0.0
    for r in range(len(lo)):
        tl[r] = max(-lo[r] if has_l[r] else -0.0, t0)
        tu[r] = max(hi[r] if has_u[r] else 0.0, t0)
        laml[r] = (mu0 if has_l[r] else 0.0) / tl[r]
        lamu[r] = (mu0 if has_u[r] else 0.0) / tu[r]


@njit(cache=True)
def assemble(dims: tuple, w: np.ndarray, s: np.ndarray, pi: np.ndarray, yrow: np.ndarray, A_data: np.ndarray,
             d_alpha: np.ndarray, P_indptr: np.ndarray, P_indices: np.ndarray, P_data: np.ndarray, q: np.ndarray,
             x: np.ndarray, y: np.ndarray) -> float:
    """The sparse QP's ``x``, ``y`` (the package's convention) from a stage point, in place; returns ``z'Pz/2 + q'z``.

    ``x = [e_1..e_N, V, s]`` from ``w`` and ``s``; ``y``: the dynamics rows' multipliers from ``pi``
    (row ``d`` of stage k holds ``alpha e_{k+1}[a]``: ``y_d = -pi_{k+1}[a] / alpha``), then the
    limit rows' ``yrow``. The objective from P's stored upper triangle (``P_indptr``, ...: CSC).
    """
    NU, NX, NXA, NV = _sizes(dims)  # the stage sizes: constants of this specialisation (module docstring)
    N = w.shape[0] - 1
    u_off, s_off = N * NX, N * NX + N * NU
    for k in range(N):
        for i in range(NX):
            x[k * NX + i] = w[k + 1, i]
            y[k * NX + i] = -pi[k + 1, i] / A_data[d_alpha[k * NX + i]]
        for a in range(NU):
            x[u_off + k * NU + a] = w[k, NXA + a]
    for j in range(len(s)):
        x[s_off + j] = s[j]
    nd = N * NX
    for r in range(len(yrow)):
        y[nd + r] = yrow[r]
    obj = 0.0
    for c in range(len(x)):
        xc = x[c]
        v = 0.0
        for p in range(P_indptr[c], P_indptr[c + 1]):
            i = P_indices[p]
            v += P_data[p] * x[i] * (0.5 if i == c else 1.0)
        obj += v * xc + q[c] * xc
    return obj


@njit(cache=True)
def equal_bounds(lo: np.ndarray, hi: np.ndarray, n: int) -> bool:
    """Whether the first ``n`` rows have equal bounds (the dynamics rows are equalities)."""
    for r in range(n):
        if not lo[r] == hi[r]:
            return False
    return True


@njit(cache=True)
def sides(lo: np.ndarray, hi: np.ndarray, has_l: np.ndarray, has_u: np.ndarray, eq: np.ndarray) -> None:
    """Each limit row's barrier sides, in place: a finite lower, a finite upper bound, or an equality.

    A row of equal (finite) bounds is an equality (``eq``) with neither side.
    """
    for r in range(len(lo)):
        e = math.isfinite(lo[r]) and lo[r] == hi[r]
        eq[r] = e
        has_l[r] = math.isfinite(lo[r]) and not e
        has_u[r] = math.isfinite(hi[r]) and not e
