"""The constrained MPC as a QP, in two formulations that reach the same optimum.

Every QP has the OSQP form

    minimise  z' P z / 2 + q' z        subject to   l <= A z <= u,

with P (upper triangle stored) and A in CSC with a **fixed sparsity pattern**, explicit zeros
kept, so that a backend set up once can be updated in place at every step (OSQP's and
Clarabel's update paths). ``J = scale (z' P z / 2 + q' z) + constant`` is the criterion (18)
plus the slack penalties: the objective is divided by ``scale`` (the largest diagonal entry of
the unscaled Hessian's input block) so that solvers see a Hessian of order one whatever the
weights; this changes neither the minimiser nor the constraints.

* **condensed** (dense, U only): ``z = [U, s]``; the predictions of eq. (24) are substituted,
  ``P = 2 (G' Q_YW' Q_YW G + Q_U' Q_U)``, ``q = 2 G' Q_YW' Q_YW (F x - W)``; the state limits
  become dense lower block-triangular rows ``G_v U``, ``G U``.
* **sparse**: ``z = [e_1..e_N, U Ts, s]`` with the states as deviations from the reference,
  ``e_i = x_{k+i} - [w_i; 0]``; the model (16) is kept as banded equality rows
  ``e_{i+1} - A e_i - B u_i = [w_i - w_{i+1}; 0]`` (``e_1 - B u_0 = A x_k - [w_1; 0]``); the state
  limits are simple rows. In these coordinates the cost ``qy^2 |e_q|^2 + qu^2 |u|^2`` has no linear
  term and no constant: the objective is of the size of J, not of ``|w|^2``, which an interior
  point method's relative gap needs (in absolute states, Clarabel's U erred by 7e-4).

The builders are set up once per controller (the pattern) and :meth:`QPBuilder.update` fills
the numbers of a step. :meth:`QP.save` writes the QP of a step to ``.npz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpcarm.arm.parameters import NJ
from mpcarm.control import _kernel
from mpcarm.control.constraints import LimitSettings
from mpcarm.control.linear_like import NX
from mpcarm.exceptions import ParameterError

FORMULATIONS = ("condensed", "sparse")
INF = np.inf


@dataclass
class QP:
    """One QP ``min z'Pz/2 + q'z  s.t.  l <= A z <= u``.

    Attributes
    ----------
    P : scipy.sparse.csc_matrix, shape (n, n)
        Upper triangle of the Hessian (fixed pattern, explicit zeros kept), as OSQP takes it: every
        backend reads each stored entry as one of a symmetric pair, so a QP built by hand must
        not store entries below the diagonal (:meth:`load` rejects them).
    q : numpy.ndarray, shape (n,)
    A : scipy.sparse.csc_matrix, shape (m, n)
    l, u : numpy.ndarray, shape (m,)
        Bounds; ``-inf``/``inf`` for a free side; ``l == u`` for an equality.
    formulation : str
        ``"condensed"`` or ``"sparse"``.
    constant : float
        ``J = scale * (z'Pz/2 + q'z) + constant``.
    scale : float
        Objective scaling (see the module docstring).
    u_slice : slice
        Where the (scaled) inputs lie in z: ``U = u_scale * z[u_slice]``, shape (N nu,).
    u_scale : float
        Input scaling (1 for the condensed form; ``1/Ts`` for the sparse form, whose inputs
        are ``u Ts`` so that their columns are of the size of the states').
    s_slice : slice
        Where the slacks lie in z.
    ls : tuple or None
        For the condensed form, the square-root form ``(A_ls, b_ls)`` of its cost without
        slacks, eq. (27), used by the "qr" backend.
    P_dense, A_dense : numpy.ndarray or None, shapes (n, n) and (m, n)
        For the condensed form, when a backend asks for them (``QPBuilder.want_dense``): the
        symmetric Hessian and A as dense arrays (C order), filled in the same pass as P and A.
        Dense BLAS products on them are 3-4x faster than sparse loops: A is 27 % full.
    """

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    formulation: str
    constant: float = 0.0
    scale: float = 1.0
    u_scale: float = 1.0
    u_slice: slice = field(default_factory=lambda: slice(0, 0))
    s_slice: slice = field(default_factory=lambda: slice(0, 0))
    ls: tuple[np.ndarray, np.ndarray] | None = None
    P_dense: np.ndarray | None = field(default=None, repr=False)
    A_dense: np.ndarray | None = field(default=None, repr=False)
    _P_full: sp.csc_matrix | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        """Number of variables."""
        return self.P.shape[0]

    @property
    def m(self) -> int:
        """Number of constraint rows."""
        return self.A.shape[0]

    def P_full(self) -> sp.csc_matrix:
        """The symmetric Hessian (computed once per QP)."""
        if self._P_full is None:
            self._P_full = (self.P + sp.triu(self.P, 1).T).tocsc()
        return self._P_full

    def hess_dot(self, z: np.ndarray) -> np.ndarray:
        """``P_full z`` from the stored upper triangle, without forming the symmetric matrix."""
        P = self.P
        return _kernel.csc_sym_upper_matvec(P.indptr, P.indices, P.data, np.asarray(z, dtype=float))

    def A_dot(self, z: np.ndarray) -> np.ndarray:
        """``A z``, shape (m,)."""
        return self.A @ np.asarray(z, dtype=float)

    def AT_dot(self, y: np.ndarray) -> np.ndarray:
        """``A' y``, shape (n,)."""
        A = self.A
        return _kernel.csr_matvec(A.indptr, A.indices, A.data, np.asarray(y, dtype=float))  # A's CSC = A' in CSR

    def objective(self, z: np.ndarray) -> float:
        """The criterion J at z: ``scale (z'Pz/2 + q'z) + constant``."""
        return float(self.scale * (0.5 * z @ self.hess_dot(z) + self.q @ z) + self.constant)

    def residuals(self, z: np.ndarray, y: np.ndarray) -> dict[str, float]:
        """KKT residuals (inf-norms) in OSQP's sign convention for y.

        ``primal``: violation of ``l <= A z <= u``; ``dual``: ``||P z + q + A' y||``;
        ``complementarity``: ``max |y_i| * distance of A_i z to the bound y_i pushes on``;
        also ``dual_sign``: multipliers of the wrong sign for a free side.
        """
        Az = self.A_dot(z)
        primal = float(np.max(np.maximum(self.l - Az, 0.0) + np.maximum(Az - self.u, 0.0), initial=0.0))
        dual = float(np.max(np.abs(self.hess_dot(z) + self.q + self.AT_dot(y)), initial=0.0))
        yu, yl = np.maximum(y, 0.0), np.maximum(-y, 0.0)
        gap_u = np.where(np.isfinite(self.u), self.u - Az, 0.0)
        gap_l = np.where(np.isfinite(self.l), Az - self.l, 0.0)
        comp = float(np.max(np.abs(yu * gap_u) + np.abs(yl * gap_l), initial=0.0))
        sign = float(np.max(np.where(np.isfinite(self.u), 0.0, yu) + np.where(np.isfinite(self.l), 0.0, yl),
                            initial=0.0))
        return {"primal": primal, "dual": dual, "complementarity": comp, "dual_sign": sign}

    def row_split(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rows by kind, for solvers of the forms ``A x = b`` / ``G x <= h`` / cones.

        Returns the indices of the equality rows (``l == u``), of the rows with a finite upper
        side and of those with a finite lower side (equalities excluded from both), and a key
        (boolean masks concatenated) that changes exactly when this split does.
        """
        eq = np.isfinite(self.l) & np.isfinite(self.u) & (self.l == self.u)
        up = np.isfinite(self.u) & ~eq
        lo = np.isfinite(self.l) & ~eq
        return np.flatnonzero(eq), np.flatnonzero(up), np.flatnonzero(lo), np.concatenate([eq, up, lo])

    def inputs(self, z: np.ndarray) -> np.ndarray:
        """The input sequence U (N nu,) (rad/s^2) of a solution z."""
        return self.u_scale * z[self.u_slice]

    def copy(self) -> QP:
        """A deep copy (the builder reuses its arrays at the next step)."""
        ls = None if self.ls is None else (self.ls[0].copy(), self.ls[1].copy())
        return QP(P=self.P.copy(), q=self.q.copy(), A=self.A.copy(), l=self.l.copy(), u=self.u.copy(),
                  formulation=self.formulation, constant=self.constant, scale=self.scale, u_scale=self.u_scale,
                  u_slice=self.u_slice, s_slice=self.s_slice, ls=ls,
                  P_dense=None if self.P_dense is None else self.P_dense.copy(),
                  A_dense=None if self.A_dense is None else self.A_dense.copy())

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays (CSC parts of P and A) for ``numpy.savez``; see ``docs/qp_export.md``."""
        return {
            "P_data": self.P.data, "P_indices": self.P.indices, "P_indptr": self.P.indptr,
            "P_shape": np.array(self.P.shape),
            "q": self.q,
            "A_data": self.A.data, "A_indices": self.A.indices, "A_indptr": self.A.indptr,
            "A_shape": np.array(self.A.shape),
            "l": self.l, "u": self.u,
            "formulation": np.array(self.formulation),
            "constant": np.array(self.constant),
            "scale": np.array(self.scale),
            "u_scale": np.array(self.u_scale),
            "u_slice": np.array([self.u_slice.start, self.u_slice.stop]),
            "s_slice": np.array([self.s_slice.start, self.s_slice.stop]),
        }

    def save(self, path: str | Path) -> None:
        """Write the QP to ``.npz`` (atomically)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        with tmp.open("wb") as fh:
            np.savez_compressed(fh, **self.to_dict())
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> QP:
        """Read a QP written by :meth:`save`."""
        with np.load(path) as d:
            P = sp.csc_matrix((d["P_data"], d["P_indices"], d["P_indptr"]), shape=tuple(d["P_shape"]))
            A = sp.csc_matrix((d["A_data"], d["A_indices"], d["A_indptr"]), shape=tuple(d["A_shape"]))
            us, ss = d["u_slice"], d["s_slice"]
            below = P.indices > np.repeat(np.arange(P.shape[1]), np.diff(P.indptr))
            if np.any(below):
                raise ParameterError("P", f"{path}: P must hold the upper triangle of the Hessian only (OSQP's "
                                     f"convention); {int(np.sum(below))} stored entries lie below the diagonal", path)
            return cls(P=P, q=d["q"].copy(), A=A, l=d["l"].copy(), u=d["u"].copy(),
                       formulation=str(d["formulation"]), constant=float(d["constant"]), scale=float(d["scale"]),
                       u_scale=float(d["u_scale"]),
                       u_slice=slice(int(us[0]), int(us[1])), s_slice=slice(int(ss[0]), int(ss[1])))


@dataclass
class StepModel:
    """What a step contributes to the QP: the state, references and the frozen model.

    ``E, phi1, phi2`` are the blocks of eq. (16) (:func:`mpcarm.control._kernel.zoh_blocks`),
    ``W, Hq, Ek, Hv`` the prediction blocks (:func:`mpcarm.control._kernel.markov`).
    """

    x: np.ndarray
    w: np.ndarray
    M: np.ndarray
    g: np.ndarray
    E: np.ndarray
    phi1: np.ndarray
    phi2: np.ndarray
    W: np.ndarray
    Hq: np.ndarray
    Ek: np.ndarray
    Hv: np.ndarray
    u_prev: np.ndarray | None = None


class _Pattern:
    """COO entries collected group by group, then frozen into a CSC pattern.

    Each entry also names where its value comes from: ``value = coef * buffer[src]``, the
    buffer being the step's small arrays laid end to end (:meth:`QPBuilder._buffer`), so that
    an update fills all values with one gather.
    """

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.src: list[np.ndarray] = []
        self.coef: list[np.ndarray] = []

    def add(self, rows: np.ndarray, cols: np.ndarray, src: np.ndarray | int = 0,
            coef: np.ndarray | float = 1.0) -> None:
        rows = np.asarray(rows, dtype=np.int64).ravel()
        self.rows.append(rows)
        self.cols.append(np.asarray(cols, dtype=np.int64).ravel())
        self.src.append(np.broadcast_to(np.asarray(src, dtype=np.int64).ravel(), rows.shape).copy())
        self.coef.append(np.broadcast_to(np.asarray(coef, dtype=float).ravel(), rows.shape).copy())

    def freeze(self, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
        """The CSC matrix (zeros) and the entries' src and coef in CSC order."""
        rows = np.concatenate(self.rows) if self.rows else np.zeros(0, np.int64)
        cols = np.concatenate(self.cols) if self.cols else np.zeros(0, np.int64)
        src = np.concatenate(self.src) if self.src else np.zeros(0, np.int64)
        coef = np.concatenate(self.coef) if self.coef else np.zeros(0)
        order = np.lexsort((rows, cols))
        key = cols[order] * shape[0] + rows[order]
        if np.any(np.diff(key) == 0):
            raise AssertionError("duplicate entry in a QP pattern")
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=shape[1]))])
        mat = sp.csc_matrix((np.zeros(len(rows)), rows[order].astype(np.int32), indptr.astype(np.int32)),
                            shape=shape)
        return mat, src[order].astype(np.int32), coef[order]


class QPBuilder:
    """Set up a formulation's pattern once; fill it at every step with :meth:`update`.

    Parameters
    ----------
    formulation : {"condensed", "sparse"}
    horizon : int
        N.
    qy, qu : numpy.ndarray, shape (5,)
        Diagonals of Q_yW and Q_u.
    limits : LimitSettings
        Resolved limits (values filled).
    Ts : float
        Sampling period (s); sets the input scaling of the sparse form.
    """

    def __init__(self, formulation: str, horizon: int, qy: np.ndarray, qu: np.ndarray, limits: LimitSettings,
                 Ts: float = 0.01) -> None:
        if formulation not in FORMULATIONS:
            raise ParameterError("formulation", f"must be one of {FORMULATIONS}, got {formulation!r}", formulation)
        if not isinstance(limits, LimitSettings):
            raise ParameterError("limits", f"must be LimitSettings, got {type(limits).__name__}", limits)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 1 <= horizon <= 1000:
            raise ParameterError("horizon", f"must be an integer in [1, 1000], got {horizon!r}", horizon)
        if isinstance(Ts, (bool, str)) or not isinstance(Ts, (int, float, np.integer, np.floating)) \
                or not np.isfinite(Ts) or not 1e-5 <= Ts <= 1.0:
            raise ParameterError("Ts", f"must lie in [1e-5, 1] s, got {Ts!r}", Ts)
        for name, w, strict in (("weights.qy", qy, False), ("weights.qu", qu, True)):
            try:
                arr = np.asarray(w, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ParameterError(name, "must be 5 numbers", w) from exc
            if arr.shape != (NJ,) or not np.all(np.isfinite(arr)) or np.any(arr < 0) or (strict and np.any(arr <= 0)):
                raise ParameterError(name, f"must be 5 finite numbers {'> 0' if strict else '>= 0'}, got {w!r}", w)
        if limits.tau_max is None or limits.qd_max is None or limits.q_min is None or limits.q_max is None:
            raise ParameterError("limits", "limit values must be resolved (LimitSettings.resolved(arm))")
        self.formulation = formulation
        self.N = N = int(horizon)
        self.qy2 = np.asarray(qy, float) ** 2
        self.qu2 = np.asarray(qu, float) ** 2
        self.limits = limits
        self.u_scale = 1.0 / Ts if formulation == "sparse" else 1.0
        self.groups = limits.enabled()
        self.soft_groups = tuple(g for g in self.groups if limits.soft[g])
        nU = NJ * N
        nX = NX * N if formulation == "sparse" else 0
        self.x_off, self.u_off = 0, nX
        self.s_off = nX + nU
        self.ns = NJ * len(self.soft_groups)
        self.n = self.s_off + self.ns
        self._slack_col = {g: self.s_off + NJ * i + np.arange(NJ) for i, g in enumerate(self.soft_groups)}
        self.want_ls = False  # set by backends that need the square-root form (the "qr" backend)
        self.want_dense = False  # set by backends that use QP.P_dense and QP.A_dense (condensed form only)
        self._dense: tuple[np.ndarray, ...] | None = None  # P_dense, A_dense; A's src, coef, flat in row-major order
        # Per-step constants, computed once: tiled weights and the state bounds of the QP.
        self._qyw2 = np.tile(self.qy2, N)
        self._qu2N = np.tile(self.qu2, N)
        self._build_patterns()

    # -- columns -------------------------------------------------------------------------
    def _ucol(self, j: int | np.ndarray, b: int | np.ndarray) -> np.ndarray:
        return self.u_off + NJ * np.asarray(j) + np.asarray(b)

    def _xcol(self, i: int | np.ndarray, a: int | np.ndarray) -> np.ndarray:
        """Column of entry a of x_{k+i}, i = 1..N."""
        return self.x_off + NX * (np.asarray(i) - 1) + np.asarray(a)

    # -- patterns ------------------------------------------------------------------------
    # Layout of the value buffer: [1, M, phi1, phi2, E, Hq, Hv] (see _Pattern).
    def _buffer_offsets(self) -> dict[str, int]:
        N, b = self.N, NJ * NJ
        return {"one": 0, "M": 1, "phi1": 1 + b, "phi2": 1 + 2 * b, "E": 1 + 3 * b, "Hq": 1 + 4 * b,
                "Hv": 1 + 4 * b + N * b}

    def _buffer(self, sm: StepModel) -> np.ndarray:
        """The step's arrays end to end, in the layout of :meth:`_buffer_offsets`."""
        return np.concatenate((self._one, sm.M.ravel(), sm.phi1.ravel(), sm.phi2.ravel(), sm.E.ravel(),
                               sm.Hq.ravel(), sm.Hv.ravel()))

    def _group_rows(self, group: str) -> tuple[np.ndarray, ...]:
        """(local row, column, value source, value coefficient) of a group's base rows."""
        N, off = self.N, self._off
        ar = np.arange(NJ)
        if group == "torque":  # M u_j: row 5j + a, cols of u_j
            j, a, b = np.meshgrid(np.arange(N), ar, ar, indexing="ij")
            return (NJ * j + a).ravel(), self._ucol(j, b).ravel(), (off["M"] + NJ * a + b).ravel(), self.u_scale
        if group == "du":  # u_j - u_{j-1}
            j, a = np.meshgrid(np.arange(N), ar, indexing="ij")
            r0, c0 = (NJ * j + a).ravel(), self._ucol(j, a).ravel()
            j1, a1 = np.meshgrid(np.arange(1, N), ar, indexing="ij")
            r1, c1 = (NJ * j1 + a1).ravel(), self._ucol(j1 - 1, a1).ravel()
            rows = np.concatenate([r0, r1])
            coef = np.concatenate([np.ones(len(r0)), -np.ones(len(r1))]) * self.u_scale
            return rows, np.concatenate([c0, c1]), 0, coef
        # state groups: row 5(i-1) + a for x_{k+i}
        offset = NJ if group == "velocity" else 0
        if self.formulation == "sparse":
            i, a = np.meshgrid(np.arange(1, N + 1), ar, indexing="ij")
            return (NJ * (i - 1) + a).ravel(), self._xcol(i, offset + a).ravel(), 0, 1.0
        # condensed: dense lower block-triangular rows over U, the Markov blocks H_{i-j}[a, b]
        idx = [(i, j, a, b) for i in range(N) for j in range(i + 1) for a in range(NJ) for b in range(NJ)]
        i, j, a, b = (np.array(t) for t in zip(*idx, strict=True))
        src = off["Hv" if group == "velocity" else "Hq"] + NJ * NJ * (i - j) + NJ * a + b
        return NJ * i + a, self._ucol(j, b), src, 1.0

    def _build_patterns(self) -> None:
        N, n = self.N, self.n
        self._off = off = self._buffer_offsets()
        self._one = np.ones(1)
        A = _Pattern()
        self._row_blocks: list[tuple[str, int, int, bool]] = []  # group, first row, n rows, soft
        row = 0
        if self.formulation == "sparse":  # dynamics, eq. (16): x_i - A x_{i-1} - B u_{i-1}
            i, a = np.meshgrid(np.arange(1, N + 1), np.arange(NX), indexing="ij")
            A.add((NX * (i - 1) + a).ravel(), self._xcol(i, a).ravel())  # identity
            # -A_d = -[[I, Phi1], [0, E]] (the zero block kept as explicit zeros)
            i, a, b = np.meshgrid(np.arange(2, N + 1), np.arange(NX), np.arange(NX), indexing="ij")
            top, left = a < NJ, b < NJ
            src = np.where(top & ~left, off["phi1"] + NJ * a + (b - NJ),
                           np.where(~top & ~left, off["E"] + NJ * (a - NJ) + (b - NJ), 0))
            coef = np.where(top & left, -(a == b).astype(float), np.where(~top & left, 0.0, -1.0))
            A.add((NX * (i - 1) + a).ravel(), self._xcol(i - 1, b).ravel(), src, coef)
            # -B_d = -[Phi2; Phi1] (in the columns of u Ts)
            i, a, b = np.meshgrid(np.arange(1, N + 1), np.arange(NX), np.arange(NJ), indexing="ij")
            src = np.where(a < NJ, off["phi2"] + NJ * a + b, off["phi1"] + NJ * (a - NJ) + b)
            A.add((NX * (i - 1) + a).ravel(), self._ucol(i - 1, b).ravel(), src, -self.u_scale)
            self._row_blocks.append(("dynamics", 0, NX * N, False))
            row = NX * N
        for g in self.groups:
            lr, cols, src, coef = self._group_rows(g)
            nr = NJ * N
            soft = g in self.soft_groups
            copies = 2 if soft else 1
            for c in range(copies):
                A.add(row + c * nr + lr, cols, src, coef)
            if soft:  # copy 0: a z - s <= u; copy 1: a z + s >= l
                base = np.arange(nr)
                slack = self._slack_col[g][base % NJ]
                A.add(row + base, slack, 0, -1.0)
                A.add(row + nr + base, slack, 0, 1.0)
            self._row_blocks.append((g, row, nr, soft))
            row += copies * nr
        if self.ns:  # s >= 0
            A.add(row + np.arange(self.ns), self.s_off + np.arange(self.ns))
            self._row_blocks.append(("slack", row, self.ns, False))
            row += self.ns
        self.m = row
        self._A, self._A_src, self._A_coef = A.freeze((row, n))
        # P: upper triangle; condensed U block dense, sparse diagonal; slack diagonal
        # Its value buffer: [H.ravel() (condensed) or the diagonal (sparse), soft_l2], all / scale.
        Pp = _Pattern()
        nU = NJ * N
        if self.formulation == "condensed":
            r, c = np.triu_indices(nU)
            Pp.add(self.u_off + r, self.u_off + c, nU * r + c)
            n_head = nU * nU
        else:
            Pp.add(np.arange(self.s_off), np.arange(self.s_off), np.arange(self.s_off))
            n_head = self.s_off
        if self.ns:
            Pp.add(self.s_off + np.arange(self.ns), self.s_off + np.arange(self.ns), n_head)
        self._P, self._P_src, self._P_coef = Pp.freeze((n, n))
        self._P_buffer = np.empty(n_head + 1)
        self.l = np.empty(self.m)
        self.u = np.empty(self.m)
        self.q = np.zeros(n)
        self._build_bound_recipes()

    # Layout of the bound vector: [Fx (5N), Fv (5N), g (5), u_prev (5), w (5N)] (see _bound_vector).
    def _build_bound_recipes(self) -> None:
        """Each bound as ``const + coef * vec[src]`` with the step's vector of :meth:`_bound_vector`.

        An infinite side is ``const = +-inf, coef = 0``; the dynamics rows of the sparse form are
        written by :meth:`update` itself.
        """
        N, nr = self.N, NJ * self.N
        off = {"position": 0, "velocity": nr, "g": 2 * nr, "u_prev": 2 * nr + NJ, "w": 2 * nr + 2 * NJ}
        recipe = {side: (np.zeros(self.m), np.zeros(self.m, dtype=np.int64), np.zeros(self.m))
                  for side in ("l", "u")}
        lim = self.limits
        a = np.tile(np.arange(NJ), N)
        qd_max, q_min, q_max = lim.qp_state_bounds()
        for g, row, nr_g, soft in self._row_blocks:
            if g == "dynamics":
                continue
            if g == "slack":
                recipe["l"][0][row:row + nr_g], recipe["u"][0][row:row + nr_g] = 0.0, INF
                continue
            if g == "torque":  # -tau_max - g <= M u <= tau_max - g
                lo, hi, src, coef = -lim.tau_max[a], lim.tau_max[a], off["g"] + a, -1.0
            elif g == "du":  # -du_max <= u_0 - u_prev, u_j - u_{j-1} <= du_max
                lo, hi = -lim.du_max[a], lim.du_max[a]
                src = np.where(np.arange(nr) < NJ, off["u_prev"] + a, 0)
                coef = np.where(np.arange(nr) < NJ, 1.0, 0.0)
            else:
                b_lo, b_hi = (-qd_max, qd_max) if g == "velocity" else (q_min, q_max)
                lo, hi = b_lo[a], b_hi[a]
                if self.formulation == "sparse" and g == "velocity":  # e_v = qd: the reference speed is 0
                    src, coef = 0, 0.0
                elif self.formulation == "sparse":  # e_q = q - w
                    src, coef = off["w"] + np.arange(nr), -1.0
                else:  # the free response leaves the rest to G U
                    src, coef = off[g] + np.arange(nr), -1.0
            sides = [("l", row + nr if soft else row, lo), ("u", row, hi)]
            for side, r0, const in sides:
                c, sr, cf = recipe[side]
                c[r0:r0 + nr], sr[r0:r0 + nr], cf[r0:r0 + nr] = const, src, coef
            if soft:  # copy 0: a z - s <= hi (no lower side); copy 1: a z + s >= lo (no upper side)
                recipe["l"][0][row:row + nr], recipe["l"][2][row:row + nr] = -INF, 0.0
                recipe["u"][0][row + nr:row + 2 * nr], recipe["u"][2][row + nr:row + 2 * nr] = INF, 0.0
        self._bound_recipe = recipe
        du_rows = [row + c * self.N * NJ + np.arange(NJ) for g, row, _, soft in self._row_blocks if g == "du"
                   for c in range(2 if soft else 1)]
        self._du_first_rows = np.concatenate(du_rows) if du_rows else np.zeros(0, dtype=np.int64)
        self._bound_vec = np.zeros(3 * nr + 2 * NJ)

    # -- values --------------------------------------------------------------------------
    def update(self, sm: StepModel) -> QP:
        """Fill the QP of one step (arrays are reused: copy the QP to keep it)."""
        N = self.N
        lim = self.limits
        x, w = sm.x, sm.w.ravel()
        qyw2 = self._qyw2
        self._free = {}
        if self.formulation == "condensed":
            Fx = _kernel.free_response(x, sm.W)
            Fv = (sm.Ek @ x[NJ:]).ravel()
            self._free = {"position": Fx, "velocity": Fv}
            H, h_max = _kernel.condensed_hessian(sm.Hq, self.qy2, self._qu2N)
            self.q[self.u_off:self.s_off] = 2.0 * _kernel.toeplitz_tmatvec(sm.Hq, qyw2 * (Fx - w))
            constant = float(np.sum(qyw2 * (Fx - w) ** 2))
        else:
            diag = np.zeros(self.s_off)
            xdiag = np.zeros((N, NX))
            xdiag[:, :NJ] = 2.0 * self.qy2
            diag[: NX * N] = xdiag.ravel()
            diag[self.u_off:] = 2.0 * self._qu2N * self.u_scale**2
            head = diag
            # States as deviations from the reference, e_i = x_{k+i} - [w_i; 0]: the cost is then
            # qy^2 |e_q|^2 with no linear term and no constant, which keeps the objective (and an
            # interior point method's relative gap) of the size of J, not of |w|^2.
            self.q[: self.s_off] = 0.0
            constant = 0.0
            Ad = np.zeros((NX, NX))
            Ad[:NJ, :NJ] = np.eye(NJ)
            Ad[:NJ, NJ:] = sm.phi1
            Ad[NJ:, NJ:] = sm.E
            # e_1 - B u_0 = A x_k - [w_1; 0];  e_i - A e_{i-1} - B u_{i-1} = [w_{i-1} - w_i; 0]
            rhs = np.zeros((N, NX))
            rhs[0] = Ad @ x
            rhs[0, :NJ] -= sm.w[0]
            rhs[1:, :NJ] = sm.w[:-1] - sm.w[1:]
            self._dynamics_rhs = rhs.ravel()
        # objective scaling: the largest diagonal entry of the input block of the Hessian
        scale = h_max if self.formulation == "condensed" else float(np.max(np.abs(head)))
        scale = scale if scale > 0 and np.isfinite(scale) else 1.0
        self.q[: self.s_off] /= scale
        if self.ns:
            self.q[self.s_off:] = lim.soft_l1 / scale
        dense = self.formulation == "condensed" and self.want_dense
        if dense and self._dense is None:  # the mirrors and the A entries in row-major order
            A = self._A
            flat = A.indices.astype(np.int64) * self.n + np.repeat(np.arange(self.n), np.diff(A.indptr))
            order = np.argsort(flat)
            self._dense = (np.zeros((self.n, self.n)), np.zeros((self.m, self.n)), self._A_src[order],
                           self._A_coef[order], flat[order].astype(np.int32))
        P_dense, A_dense = (self._dense[0], self._dense[1]) if dense else (None, None)
        if self.formulation == "condensed":
            nU = self.s_off - self.u_off
            head_2d = self._P_buffer[:-1].reshape(nU, nU)
            block = P_dense[self.u_off:self.s_off, self.u_off:self.s_off] if dense else head_2d
            _kernel.scaled_copies(H, 1.0 / scale, head_2d, block, dense)
        else:
            np.multiply(head, 1.0 / scale, out=self._P_buffer[:-1])
        self._P_buffer[-1] = lim.soft_l2 / scale
        self._fill_bounds(sm)
        _kernel.gather_scaled(self._P_buffer, self._P_src, self._P_coef, self._P.data)
        buffer = self._buffer(sm)
        _kernel.gather_scaled(buffer, self._A_src, self._A_coef, self._A.data)
        if dense:
            _, _, d_src, d_coef, d_flat = self._dense
            _kernel.gather_scaled_to(buffer, d_src, d_coef, d_flat, A_dense.reshape(-1))
            if self.ns:
                P_dense[self.s_off:, self.s_off:][np.diag_indices(self.ns)] = self._P_buffer[-1]
        ls = None
        if self.formulation == "condensed" and self.want_ls:
            G = _kernel.toeplitz(sm.Hq)
            qyw = np.sqrt(qyw2)
            A_ls = np.vstack([qyw[:, None] * G, np.diag(np.sqrt(self._qu2N))])
            b_ls = np.concatenate([qyw * (w - self._free["position"]), np.zeros(NJ * N)])
            ls = (A_ls, b_ls)
        return QP(P=self._P, q=self.q, A=self._A, l=self.l, u=self.u, formulation=self.formulation,
                  constant=constant, scale=scale, u_scale=self.u_scale, u_slice=slice(self.u_off, self.s_off),
                  s_slice=slice(self.s_off, self.n), ls=ls, P_dense=P_dense, A_dense=A_dense)

    def _fill_bounds(self, sm: StepModel) -> None:
        """L and u of the step: one gather of the recipes (:meth:`_build_bound_recipes`)."""
        vec, nr = self._bound_vec, NJ * self.N
        if self.formulation == "condensed":
            vec[:nr] = self._free["position"]
            vec[nr:2 * nr] = self._free["velocity"]
        vec[2 * nr:2 * nr + NJ] = sm.g
        vec[2 * nr + NJ:2 * nr + 2 * NJ] = 0.0 if sm.u_prev is None else sm.u_prev
        vec[2 * nr + 2 * NJ:] = sm.w.ravel()
        for side, out in (("l", self.l), ("u", self.u)):
            const, src, coef = self._bound_recipe[side]
            _kernel.affine_gather(const, src, coef, vec, out)
        if sm.u_prev is None and len(self._du_first_rows):  # the first move has no rate limit
            self.l[self._du_first_rows], self.u[self._du_first_rows] = -INF, INF
        if self.formulation == "sparse":
            self.l[: NX * self.N] = self._dynamics_rhs
            self.u[: NX * self.N] = self._dynamics_rhs
