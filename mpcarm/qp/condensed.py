"""The condensed formulation: the predictions of eq. (24) substituted, U (and the slacks) only.

``z = [U, s]``. With ``Y = F x + G U`` (eq. 23-24; :meth:`StageProblem.markov` gives the blocks),
the criterion (18) is ``U' (G' Q_YW' Q_YW G + Q_U' Q_U) U + 2 U' G' Q_YW' Q_YW (F x - W) + const``:

    P = 2 (G' Q_YW' Q_YW G + Q_U' Q_U),     q = 2 G' Q_YW' Q_YW (F x - W),

and the state limits become dense lower block-triangular rows ``G_v U``, ``G U`` with the free
response ``F x`` moved into the bounds. The objective is divided by the largest diagonal entry of
P (``QP.scale``). For the "qr" backend the builder also returns the square-root form of the same
cost, eq. (27): ``QP.ls = (A_ls, b_ls)`` with ``J = |A_ls U - b_ls|^2``.

An input target adds ``-2 Q_U' Q_U U_ref`` to q; a terminal cost ``(x_N - x_N_ref)' P_N (.)``, with
``x_N = T U + f`` (T the last block rows of G and G_v), adds ``2 T' P_N T`` to P and ``2 T' P_N f``
to q.

A general linear system (``layout.general``) has no eq. (24) blocks: its predictions
``X = G U + f`` of every state come from :meth:`StageProblem.prediction` (dense, numpy; stages may
differ), the cost weighs the rows of the first ny states, and the position/velocity rows are rows
of G. The arm's path is unchanged.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import blas

from mpcarm.qp import _kernel
from mpcarm.qp._builder import Builder, Pattern
from mpcarm.qp.problem import StageProblem


class CondensedBuilder(Builder):
    """Set up the condensed QP's pattern once; fill it with :meth:`update` (see the module docstring)."""

    formulation = "condensed"

    def _buffer_offsets(self) -> dict[str, int]:
        """``[1, M, phi1, phi2, E, Hq, Hv]``: the Markov blocks of the state rows follow the model's."""
        off = super()._buffer_offsets()
        if self.general:  # [1, M, A, B, G]: the rows of the state limits are rows of G (N nx, N nj)
            off["G"] = off["end"]
            off["end"] = off["G"] + self.N * self.nx * self.N * self.nj
            return off
        b = self.nj * self.nj
        off["Hq"] = off["end"]
        off["Hv"] = off["Hq"] + self.N * b
        off["T"] = off["Hv"] + self.N * b  # the task rows times the Markov blocks, C_i Hq_k (N, N, m, nj)
        off["end"] = off["T"] + self.N * self.N * self.m_task * self.nj
        return off

    def _buffer(self, pb: StageProblem) -> np.ndarray:
        if self.general:
            return np.concatenate((super()._buffer(pb), pb.prediction()[0].ravel()))
        _, Hq, _, Hv = pb.markov()
        if self.m_task:
            CH = np.einsum("imb,kbd->ikmd", pb.task_rows, Hq)
            return np.concatenate((super()._buffer(pb), Hq.ravel(), Hv.ravel(), CH.ravel()))
        return np.concatenate((super()._buffer(pb), Hq.ravel(), Hv.ravel()))

    def task_rows(self, g: object) -> tuple:
        # dense lower block-triangular rows over U: row (i, c) on u_j is (C_i Hq_{i-j})[c, :]
        N, nj, m = self.N, self.nj, self.m_task
        idx = [(i, j, c, b) for i in range(N) for j in range(i + 1) for c in range(g.count) for b in range(nj)]
        i, j, c, b = (np.array(t) for t in zip(*idx, strict=True))
        src = self._off["T"] + ((N * i + (i - j)) * m + g.start + c) * nj + b
        return g.count * i + c, self._ucol(j, b), src, 1.0

    def _task_reference(self, pb: StageProblem) -> np.ndarray:
        return self._free[0].reshape(self.N, self.nj)  # the free response: the rest is G U

    def state_rows(self, kind: str) -> tuple:
        # dense lower block-triangular rows over U, the Markov blocks H_{i-j}[a, b]
        N, nj = self.N, self.nj
        idx = [(i, j, a, b) for i in range(N) for j in range(i + 1) for a in range(nj) for b in range(nj)]
        i, j, a, b = (np.array(t) for t in zip(*idx, strict=True))
        if self.general:  # x_{i+1}[shift + a] = G[nx i + shift + a, :] U
            shift = nj if kind == "velocity" else 0
            src = self._off["G"] + (self.nx * i + shift + a) * (N * nj) + nj * j + b
            return nj * i + a, self._ucol(j, b), src, 1.0
        src = self._off["Hv" if kind == "velocity" else "Hq"] + nj * nj * (i - j) + nj * a + b
        return nj * i + a, self._ucol(j, b), src, 1.0

    def state_offset(self, kind: str) -> tuple:
        # the free response leaves the rest to G U
        if self.general:
            return self._general_state_offset(kind)
        return self._boff[kind] + np.arange(self.nj * self.N), -1.0

    def _hessian_pattern(self, P: Pattern) -> int:
        nU = self.nj * self.N
        r, c = np.triu_indices(nU)
        P.add(self.u_off + r, self.u_off + c, nU * r + c)
        return nU * nU

    def _cost(self, pb: StageProblem) -> tuple[float, float]:
        if self.general:
            return self._general_cost(pb)
        _, Hq, _, Hv = pb.markov()
        Fx, Fv = pb.free_response()
        self._free = (Fx, Fv)
        w = pb.w.ravel()
        qyw2 = self._qyw2
        self._H, h_max = _kernel.condensed_hessian(Hq, self.qy2, self._qu2N)
        qU = self.q[self.u_off:self.s_off]
        qU[:] = 2.0 * _kernel.toeplitz_tmatvec(Hq, qyw2 * (Fx - w))
        constant = float(np.sum(qyw2 * (Fx - w) ** 2))
        u_ref = pb.input_target()
        if u_ref is not None:  # |qu (u - u_ref)|^2
            r = u_ref.ravel()
            qU -= 2.0 * self._qu2N * r
            constant += float(np.sum(self._qu2N * r * r))
        pb.check_terminal()
        if pb.P_N is not None:  # (T U + f)' P_N (T U + f) = |L U + R f|^2, x_N = T U + free response
            L, Rf = terminal_root_rows(pb, Hq, Hv, Fx, Fv)
            H = self._H
            out = blas.dsyrk(2.0, L, beta=1.0, c=H.T, trans=1, lower=1, overwrite_c=1)  # (H' is F-ordered)
            if not np.shares_memory(out, H):  # (not in place: keep its upper triangle)
                H[:] = out.T
            qU += 2.0 * (Rf @ L)
            constant += float(Rf @ Rf)
            h_max = float(np.max(np.diag(H)))
        return constant, h_max

    def _general_cost(self, pb: StageProblem) -> tuple[float, float]:
        """:meth:`_cost` of a general linear system, from the dense predictions ``X = G U + f``."""
        Gy, fy = tracked_prediction(pb)
        self._free = pb.prediction()[1]
        e = fy - pb.w.ravel()
        qyw2 = self._qyw2
        H = 2.0 * ((Gy.T * qyw2) @ Gy)
        H[np.diag_indices_from(H)] += 2.0 * self._qu2N
        qU = self.q[self.u_off:self.s_off]
        qU[:] = 2.0 * (Gy.T @ (qyw2 * e))
        constant = float(np.sum(qyw2 * e * e))
        u_ref = pb.input_target()
        if u_ref is not None:
            r = u_ref.ravel()
            qU -= 2.0 * self._qu2N * r
            constant += float(np.sum(self._qu2N * r * r))
        pb.check_terminal()
        if pb.P_N is not None:  # |L U + R f|^2
            L, Rf = linear_terminal_root_rows(pb)
            H += 2.0 * (L.T @ L)
            qU += 2.0 * (Rf @ L)
            constant += float(Rf @ Rf)
        self._H = H
        return constant, float(np.max(np.diag(H)))

    def _fill_head(self, scale: float, dense: bool) -> None:  # (from the upper triangle of H)
        nU = self.s_off - self.u_off
        head_2d = self._P_buffer[: self._n_head].reshape(nU, nU)
        block = self._dense[0][self.u_off:self.s_off, self.u_off:self.s_off] if dense else head_2d
        _kernel.scaled_copies(self._H, 1.0 / scale, head_2d, block, dense)

    def _state_vectors(self, pb: StageProblem) -> None:
        if self.general:  # the free response of every state
            self._bound_vec[: self.nx * self.N] = self._free
            return
        nr = self.nj * self.N
        self._bound_vec[:nr] = self._free[0]
        self._bound_vec[nr:2 * nr] = self._free[1]

    def _finish(self, pb: StageProblem) -> tuple | None:
        if not self.want_ls:
            return None
        if self.general:
            return linear_square_root_form(pb)
        _, Hq, _, Hv = pb.markov()
        G = _kernel.toeplitz(Hq)
        qyw = np.sqrt(self._qyw2)
        qu = np.sqrt(self._qu2N)
        u_ref = pb.input_target()
        rows = [qyw[:, None] * G, np.diag(qu)]
        rhs = [qyw * (pb.w.ravel() - self._free[0]),
               np.zeros(self.nj * self.N) if u_ref is None else qu * u_ref.ravel()]
        if pb.P_N is not None:
            L, Rf = terminal_root_rows(pb, Hq, Hv, *self._free)
            rows.append(L)
            rhs.append(-Rf)
        return np.vstack(rows), np.concatenate(rhs)


def terminal_root_rows(pb: StageProblem, Hq: np.ndarray, Hv: np.ndarray, Fx: np.ndarray,
                       Fv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(L, R f)`` with ``R' R = P_N`` and ``L = R T``: the terminal cost is ``|L U + R f|^2``.

    R is :meth:`StageProblem.terminal_root`; T and f as in :func:`terminal_map`.
    """
    R = pb.terminal_root()
    T, f = terminal_map(pb, Hq, Hv, Fx, Fv)
    return R @ T, R @ f


def terminal_offset(pb: StageProblem, Fx: np.ndarray, Fv: np.ndarray) -> np.ndarray:
    """The offset f of :func:`terminal_map`: the free response's terminal state minus its target.

    Shape (``layout.terminal_size``,): (nx,), or (nx + nj,) with the last move's offset.
    """
    N, nj = pb.N, pb.nj
    f = np.empty(pb.layout.terminal_size)
    f[:nj] = Fx[nj * (N - 1):]
    f[nj:2 * nj] = Fv[nj * (N - 1):]
    f[:2 * nj] -= pb.terminal_target()
    if len(f) > 2 * nj:
        ur = pb.input_target()
        f[2 * nj:] = 0.0 if ur is None else -ur[-1]
    return f


def terminal_map(pb: StageProblem, Hq: np.ndarray, Hv: np.ndarray, Fx: np.ndarray,
                 Fv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x_N - x_N_ref = T U + f`` (T (nx, nj N) the last block rows of G and G_v, f (nx,)).

    With ``layout.terminal_size`` nx + nj the last move follows: T (nx + nj, nj N), f (nx + nj,).
    """
    return _kernel.terminal_matrix(Hq, Hv, pb.layout.terminal_size), terminal_offset(pb, Fx, Fv)


def tracked_prediction(pb: StageProblem) -> tuple[np.ndarray, np.ndarray]:
    """The rows of the tracked states of :meth:`StageProblem.prediction`: ``Y = G_y U + f_y``.

    ``G_y`` (N ny, N nj), ``f_y`` (N ny,): the first ``ny = layout.ny`` states of every stage.
    """
    G, f = pb.prediction()
    N, nx, ny = pb.N, pb.nx, pb.layout.ny
    if ny == nx:
        return G, f
    return (np.ascontiguousarray(G.reshape(N, nx, -1)[:, :ny].reshape(N * ny, -1)),
            np.ascontiguousarray(f.reshape(N, nx)[:, :ny].ravel()))


def linear_terminal_map(pb: StageProblem) -> tuple[np.ndarray, np.ndarray]:
    """:func:`terminal_map` of a general linear system: ``x_N - x_N_ref = T U + f`` from its predictions.

    T (nt, N nj), f (nt,), ``nt = layout.terminal_size`` (nx, or nx + nj with the last move).
    """
    G, fx = pb.prediction()
    nx, nu = pb.nx, pb.nj
    T, f = G[-nx:], fx[-nx:] - pb.terminal_target()
    if pb.layout.terminal_size > nx:
        last = np.zeros((nu, G.shape[1]))
        last[:, -nu:] = np.eye(nu)
        ur = pb.input_target()
        T = np.vstack([T, last])
        f = np.concatenate([f, np.zeros(nu) if ur is None else -ur[-1]])
    return T, f


def linear_terminal_root_rows(pb: StageProblem) -> tuple[np.ndarray, np.ndarray]:
    """``(L, R f)`` of :func:`terminal_root_rows` for a general linear system (:func:`linear_terminal_map`)."""
    R = pb.terminal_root()
    T, f = linear_terminal_map(pb)
    return R @ T, R @ f


def linear_square_root_form(pb: StageProblem) -> tuple[np.ndarray, np.ndarray]:
    """``(A_ls, b_ls)`` with the criterion ``|A_ls U - b_ls|^2``, for a general linear system (eq. 27's form).

    Rows ``Q_YW G_y`` (tracked states), ``Q_U`` (inputs) and, with a terminal cost, ``R T``.
    """
    N = pb.N
    Gy, fy = tracked_prediction(pb)
    qyw = np.tile(pb.layout.qy, N)
    qu = np.tile(pb.layout.qu, N)
    u_ref = pb.input_target()
    rows = [qyw[:, None] * Gy, np.diag(qu)]
    rhs = [qyw * (pb.w.ravel() - fy), np.zeros(pb.nj * N) if u_ref is None else qu * u_ref.ravel()]
    pb.check_terminal()
    if pb.P_N is not None:
        L, Rf = linear_terminal_root_rows(pb)
        rows.append(L)
        rhs.append(-Rf)
    return np.vstack(rows), np.concatenate(rhs)
