"""The sparse formulation: states and inputs as variables, the model (16) as banded equality rows.

``z = [e_1..e_N, U Ts, s]`` with the states as deviations from the reference,
``e_i = x_{k+i} - [w_i; 0]``. The dynamics ``x_{i+1} = A_i x_i + B_i u_i + c_i`` become

    e_1 - B_0 u_0 = A_0 x_k + c_0 - [w_1; 0],
    e_{i+1} - A_i e_i - B_i u_i = A_i [w_i; 0] - [w_{i+1}; 0] + c_i = [w_i - w_{i+1}; 0] + c_i

(the last form since ``A_i [w; 0] = [w; 0]`` for the linear-like model), and the state limits
are simple rows. In these coordinates the cost ``qy^2 |e_q|^2 + qu^2 |u|^2`` has no linear term
and no constant: the objective is of the size of J, not of ``|w|^2``, which an interior point
method's relative gap needs (an input target or a terminal cost adds a linear term and a
constant; the terminal weight adds a dense nx x nx block on ``e_N``). The inputs are scaled by Ts
so that their columns are of the size of the states'. Stages may
differ (``time_varying=True``): every block is read per stage.

A general linear system (``layout.general``) keeps the same variables with the reference
``r_i = [w_i; 0]`` (nx,): its dynamics rows are the dense ``A_i``, ``B_i`` blocks with the right-hand
sides ``A_0 x_k + c_0 - r_1`` and ``A_i r_i - r_{i+1} + c_i``, and the cost weighs the first ny entries
of each ``e_i``.
"""

from __future__ import annotations

import numpy as np

from mpcarm.qp._builder import Builder, Pattern
from mpcarm.qp.problem import Layout, StageProblem


class SparseBuilder(Builder):
    """Set up the sparse QP's pattern once; fill it with :meth:`update` (see the module docstring)."""

    formulation = "sparse"
    supports_time_varying = True

    def _buffer_offsets(self) -> dict[str, int]:
        """The model's blocks, then the task rows ``C_i`` (N, m, nj) when the layout has task groups."""
        off = super()._buffer_offsets()
        off["T"] = off["end"]
        off["end"] += self.N * self.m_task * self.nj
        return off

    def _buffer(self, pb: StageProblem) -> np.ndarray:
        if not self.m_task:
            return super()._buffer(pb)
        return np.concatenate((super()._buffer(pb), pb.task_rows.ravel()))

    def task_rows(self, g: object) -> tuple:
        # a dense (count x nj) block on the angles e_i[:nj] of each stage, valued by C_i
        nj, m = self.nj, self.m_task
        i, c, b = np.meshgrid(np.arange(1, self.N + 1), np.arange(g.count), np.arange(nj), indexing="ij")
        src = self._off["T"] + m * nj * (i - 1) + nj * (g.start + c) + b
        return (g.count * (i - 1) + c).ravel(), self._xcol(i, b).ravel(), src.ravel(), 1.0

    def _task_reference(self, pb: StageProblem) -> np.ndarray:
        return pb.w  # e_q = q - w

    def _input_scale(self, layout: Layout) -> float:
        return 1.0 / layout.Ts

    def _n_states(self) -> int:
        return self.nx * self.N

    def _dynamics(self, A: Pattern) -> int:
        N, nj, nx, off, st = self.N, self.nj, self.nx, self._off, self._stage_stride()
        i, a = np.meshgrid(np.arange(1, N + 1), np.arange(nx), indexing="ij")
        A.add((nx * (i - 1) + a).ravel(), self._xcol(i, a).ravel())  # identity
        if self.general:  # -A_{i-1}, -B_{i-1} (in the columns of u Ts): dense blocks of the buffer
            sa, sb = self._stage_stride("A"), self._stage_stride("B")
            i, a, b = np.meshgrid(np.arange(2, N + 1), np.arange(nx), np.arange(nx), indexing="ij")
            A.add((nx * (i - 1) + a).ravel(), self._xcol(i - 1, b).ravel(),
                  (off["A"] + sa * (i - 1) + nx * a + b).ravel(), -1.0)
            i, a, b = np.meshgrid(np.arange(1, N + 1), np.arange(nx), np.arange(nj), indexing="ij")
            A.add((nx * (i - 1) + a).ravel(), self._ucol(i - 1, b).ravel(),
                  (off["B"] + sb * (i - 1) + nj * a + b).ravel(), -self.u_scale)
            return nx * N
        # -A_{i-1} = -[[I, Phi1], [0, E]] (the zero block kept as explicit zeros)
        i, a, b = np.meshgrid(np.arange(2, N + 1), np.arange(nx), np.arange(nx), indexing="ij")
        top, left = a < nj, b < nj
        stage = st * (i - 1)
        src = np.where(top & ~left, off["phi1"] + stage + nj * a + (b - nj),
                       np.where(~top & ~left, off["E"] + stage + nj * (a - nj) + (b - nj), 0))
        coef = np.where(top & left, -(a == b).astype(float), np.where(~top & left, 0.0, -1.0))
        A.add((nx * (i - 1) + a).ravel(), self._xcol(i - 1, b).ravel(), src, coef)
        # -B_{i-1} = -[Phi2; Phi1] (in the columns of u Ts)
        i, a, b = np.meshgrid(np.arange(1, N + 1), np.arange(nx), np.arange(nj), indexing="ij")
        stage = st * (i - 1)
        src = np.where(a < nj, off["phi2"] + stage + nj * a + b, off["phi1"] + stage + nj * (a - nj) + b)
        A.add((nx * (i - 1) + a).ravel(), self._ucol(i - 1, b).ravel(), src, -self.u_scale)
        return nx * N

    def state_rows(self, kind: str) -> tuple:
        nj = self.nj
        offset = nj if kind == "velocity" else 0
        i, a = np.meshgrid(np.arange(1, self.N + 1), np.arange(nj), indexing="ij")
        return (nj * (i - 1) + a).ravel(), self._xcol(i, offset + a).ravel(), 0, 1.0

    def state_offset(self, kind: str) -> tuple:
        if self.general:  # x = e + r: the bounds subtract the reference r_i = [w_i; 0]
            return self._general_state_offset(kind)
        if kind == "velocity":  # e_v = qd: the reference speed is 0
            return 0, 0.0
        return self._boff["w"] + np.arange(self.nj * self.N), -1.0  # e_q = q - w

    def _hessian_pattern(self, P: Pattern) -> int:
        P.add(np.arange(self.s_off), np.arange(self.s_off), np.arange(self.s_off))
        if not self.layout.terminal_cost:
            return self.s_off
        cols = self._terminal_cols()
        r, c = np.triu_indices(len(cols), 1)  # the terminal weight's off-diagonal entries
        P.add(cols[r], cols[c], self.s_off + np.arange(len(r)))
        return self.s_off + len(r)

    def _terminal_cols(self) -> np.ndarray:
        """Columns of what P_N weighs: e_N, and u_{N-1} when ``terminal_size`` is nx + nj (ascending)."""
        nj, nx = self.nj, self.nx
        cols = nx * (self.N - 1) + np.arange(nx)
        if self.layout.terminal_size > nx:
            cols = np.concatenate([cols, self._ucol(self.N - 1, np.arange(nj))])
        return cols

    def _cost(self, pb: StageProblem) -> tuple[float, float]:
        N, nj, nx = self.N, self.nj, self.nx
        diag = np.zeros(self.s_off)
        xdiag = np.zeros((N, nx))
        xdiag[:, : self.layout.ny] = 2.0 * self.qy2
        diag[: nx * N] = xdiag.ravel()
        diag[self.u_off:] = 2.0 * self._qu2N * self.u_scale**2
        self.q[: self.s_off] = 0.0
        constant = 0.0
        u_ref = pb.input_target()
        if u_ref is not None:  # |qu (u - u_ref)|^2 with u = u_scale z
            r = u_ref.ravel()
            self.q[self.u_off:self.s_off] = -2.0 * self._qu2N * self.u_scale * r
            constant += float(np.sum(self._qu2N * r * r))
        pb.check_terminal()
        head = diag
        if pb.P_N is not None:  # xi' P_N xi, xi = sc * z[cols] + off: [e_N - d; u_{N-1} - u_ref]
            P_N = 0.5 * (pb.P_N + pb.P_N.T)
            cols = self._terminal_cols()
            d = pb.terminal_target().copy()
            d[: self.layout.ny] -= pb.w[-1]
            off, sc = -d, np.ones(nx)
            if len(cols) > nx:
                off = np.concatenate([off, -(u_ref[-1] if u_ref is not None else np.zeros(nj))])
                sc = np.concatenate([sc, np.full(nj, self.u_scale)])
            Ps = sc[:, None] * P_N * sc[None, :]
            diag[cols] += 2.0 * np.diag(Ps)
            r_, c_ = np.triu_indices(len(cols), 1)
            head = np.concatenate([diag, 2.0 * Ps[r_, c_]])
            self.q[cols] += 2.0 * sc * (P_N @ off)
            constant += float(off @ P_N @ off)
        self._head = head
        # e_1 - B u_0 = A x_k + c_0 - [w_1; 0];  e_i - A e_{i-1} - B u_{i-1} = [w_{i-1} - w_i; 0] + c_{i-1}
        if self.general:  # r_i = [w_i; 0]: A_0 x_k - r_1, A_i r_i - r_{i+1}
            ref = np.zeros((N, nx))
            ref[:, : self.layout.ny] = pb.w
            self._ref = ref
            rhs = -ref
            rhs[0] += pb.A(0) @ pb.x0
            if N > 1:
                rhs[1:] += np.einsum("nab,nb->na", pb.stages(pb.Ad)[1:], ref[:-1])
        else:
            rhs = np.zeros((N, nx))
            rhs[0] = pb.A(0) @ pb.x0
            rhs[0, :nj] -= pb.w[0]
            rhs[1:, :nj] = pb.w[:-1] - pb.w[1:]
        if pb.c is not None:
            rhs += pb.stages(pb.c)
        self._dynamics_rhs = rhs.ravel()
        return constant, float(np.max(np.abs(diag)))

    def _fill_head(self, scale: float, dense: bool) -> None:
        np.multiply(self._head, 1.0 / scale, out=self._P_buffer[: self._n_head])

    def _state_vectors(self, pb: StageProblem) -> None:
        if self.general:  # the reference the state rows' bounds subtract
            self._bound_vec[: self.nx * self.N] = self._ref.ravel()

    def _fill_bounds(self, pb: StageProblem) -> None:
        super()._fill_bounds(pb)
        n_dyn = self.nx * self.N
        self.l[:n_dyn] = self._dynamics_rhs
        self.u[:n_dyn] = self._dynamics_rhs
