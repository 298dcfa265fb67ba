"""What the two formulations share: the fixed pattern, the limit rows, the slacks, the bounds.

A builder is set up once per controller from a :class:`~mpcarm.qp.problem.Layout` (that fixes
the pattern) and fills the numbers of each step's :class:`~mpcarm.qp.problem.StageProblem` with
:meth:`Builder.update`, in place: every entry of P and A, and every bound, is a recipe
``value = coef * buffer[src]`` (``const + coef * vec[src]`` for a bound) over the step's small
arrays laid end to end, so that an update is a few compiled gathers.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import numpy as np
import scipy.sparse as sp

from mpcarm.exceptions import ParameterError
from mpcarm.qp import _kernel
from mpcarm.qp.problem import Layout, StageProblem
from mpcarm.qp.qp import QP

INF = np.inf


class Pattern:
    """COO entries collected group by group, then frozen into a CSC pattern.

    Each entry also names where its value comes from: ``value = coef * buffer[src]``, the
    buffer being the step's small arrays laid end to end, so that an update fills all values
    with one gather.
    """

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.src: list[np.ndarray] = []
        self.coef: list[np.ndarray] = []

    def add(self, rows: np.ndarray, cols: np.ndarray, src: np.ndarray | int = 0,
            coef: np.ndarray | float = 1.0) -> None:
        """Entries at (rows, cols) with values ``coef * buffer[src]`` (broadcast)."""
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


class Builder:
    """A formulation's pattern, set up once; :meth:`update` fills it for a step.

    Subclasses (:class:`~mpcarm.qp.condensed.CondensedBuilder`,
    :class:`~mpcarm.qp.sparse.SparseBuilder`) define the variables, how the limit groups'
    expressions read in them, the dynamics rows (if any) and the cost.

    Parameters
    ----------
    layout : Layout
        Horizon, weights and limit groups.
    time_varying : bool
        Accept problems whose stages differ (the sparse form only; both forms for a general linear
        system, whose condensed predictions are :meth:`StageProblem.prediction`).
    hard : bool
        Build every limit group of the layout as hard (no slacks): the *hard version* of the layout's
        problem, which the controller solves when a soft group's slack comes out positive
        (:mod:`mpcarm.control.soft`).

    Attributes
    ----------
    n, m : int
        Variables and constraint rows.
    nj, nx : int
        Joints (inputs per stage) and states per stage, the layout's.
    general : bool
        A general linear system (``layout.general``): the value buffer holds A, B instead of the
        arm's blocks.
    x_off, u_off, s_off : int
        Where the states (sparse form), the inputs and the slacks start in z.
    want_ls : bool
        Fill ``QP.ls``, the square-root form of the cost (condensed form; set by backends).
    want_dense : bool
        Fill ``QP.P_dense``, ``QP.A_dense`` (condensed form; set by backends).
    """

    formulation: ClassVar[str] = ""
    supports_time_varying: ClassVar[bool] = False

    def __init__(self, layout: Layout, time_varying: bool = False, hard: bool = False) -> None:
        if not isinstance(layout, Layout):
            raise ParameterError("layout", f"must be a Layout, got {type(layout).__name__}", layout)
        if time_varying and not (self.supports_time_varying or layout.general):
            raise ParameterError("time_varying", f"the {self.formulation} formulation needs one model for every "
                                 "stage; the sparse formulation takes stages that differ", time_varying)
        self.layout = layout
        self.time_varying = bool(time_varying)
        self.N = N = layout.horizon
        self.nj = nj = layout.nj
        self.nx = layout.nx
        self.general = layout.general
        self.qy2 = layout.qy**2
        self.qu2 = layout.qu**2
        self.hard = bool(hard)
        self.groups = tuple(replace(g, soft=False) for g in layout.groups) if self.hard else layout.groups
        self.soft_groups = tuple(g for g in self.groups if g.soft)
        self.m_task = layout.task_count
        self.u_scale = self._input_scale(layout)
        nX = self._n_states()
        self.x_off, self.u_off = 0, nX
        self.s_off = nX + nj * N
        counts = [g.count for g in self.soft_groups]
        self._slack_counts = np.asarray(counts, dtype=np.int64)
        self.ns = int(sum(counts))
        self.n = self.s_off + self.ns
        first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._slack_col = {g.name: self.s_off + first[i] + np.arange(g.count) for i, g in enumerate(self.soft_groups)}
        """Per soft group: its slacks' columns (one per joint, or per task constraint)."""
        self.want_ls = False
        self.want_dense = False
        self._qyw2 = np.tile(self.qy2, N)
        self._qu2N = np.tile(self.qu2, N)
        self._off = self._buffer_offsets()
        self._one = np.ones(1)
        self._build_patterns()

    # -- the slacks' linear weights --------------------------------------------------------
    @property
    def slack_l1(self) -> np.ndarray:
        """The linear penalty of each slack (``ns``,; J per unit of violation), a copy.

        The groups' ``l1`` unless :meth:`set_slack_l1` raised them.
        """
        return self._slack_l1.copy()

    def set_slack_l1(self, l1: np.ndarray, qp: QP | None = None) -> None:
        """New linear penalties of the slacks (``ns``,), for the next :meth:`update`; only q changes.

        With ``qp`` (the QP this builder's last update returned) its q is changed in place too, so
        that it is the QP of the new penalties.
        """
        l1 = np.asarray(l1, dtype=float)
        if l1.shape != (self.ns,) or not np.all(np.isfinite(l1)) or np.any(l1 <= 0):
            raise ParameterError("l1", f"must be {self.ns} finite penalties > 0", l1)
        self._slack_l1[:] = l1
        if qp is not None and self.ns:
            qp.q[self.s_off:] = l1 / qp.scale

    # -- what a formulation defines --------------------------------------------------------
    def _input_scale(self, layout: Layout) -> float:
        return 1.0

    def _n_states(self) -> int:
        return 0

    def _dynamics(self, A: Pattern) -> int:
        """Add the dynamics rows (if the formulation keeps them); return their count."""
        return 0

    def state_rows(self, kind: str) -> tuple:
        """Pattern of the rows ``x_{k+i}[a]`` (``kind`` ``"position"`` or ``"velocity"``), i = 1..N."""
        raise NotImplementedError

    def state_offset(self, kind: str) -> tuple:
        """Per-row ``(src, coef)`` into the bound vector: what the bounds of those rows subtract."""
        raise NotImplementedError

    def _general_state_offset(self, kind: str) -> tuple:
        """:meth:`state_offset` of a general linear system, from the bound vector's ``states`` (N nx).

        Entries ``x[:nj]`` (position) or ``x[nj:2 nj]`` (velocity) of each stage's block.
        """
        i, a = np.meshgrid(np.arange(self.N), np.arange(self.nj), indexing="ij")
        shift = self.nj if kind == "velocity" else 0
        return (self._boff["states"] + self.nx * i + shift + a).ravel(), -1.0

    def _hessian_pattern(self, P: Pattern) -> int:
        """Add the Hessian's head (states and inputs); return the size of its value buffer."""
        raise NotImplementedError

    def _cost(self, pb: StageProblem) -> tuple[float, float]:
        """Fill ``self.q[:s_off]`` (unscaled) and the Hessian's head; return (constant, scale)."""
        raise NotImplementedError

    def _fill_head(self, scale: float, dense: bool) -> None:
        raise NotImplementedError

    def _finish(self, pb: StageProblem) -> tuple | None:
        """Formulation-specific extras after the fill (the condensed square-root form)."""
        return None

    # -- columns and value sources the limit groups use -------------------------------------
    def _ucol(self, j: int | np.ndarray, b: int | np.ndarray) -> np.ndarray:
        return self.u_off + self.nj * np.asarray(j) + np.asarray(b)

    def _xcol(self, i: int | np.ndarray, a: int | np.ndarray) -> np.ndarray:
        """Column of entry a of x_{k+i}, i = 1..N."""
        return self.x_off + self.nx * (np.asarray(i) - 1) + np.asarray(a)

    def _stage_stride(self, block: str = "M") -> int:
        """Entries per stage of a block of the value buffer (0 for one block shared by every stage)."""
        if not self.time_varying:
            return 0
        if self.general:
            return {"A": self.nx * self.nx, "B": self.nx * self.nj}.get(block, self.nj * self.nj)
        return self.nj * self.nj

    def input_rows(self, block: str) -> tuple:
        """Rows ``block_j u_j`` (row nj j + a), the nj x nj ``block`` of the value buffer (e.g. ``"M"``)."""
        N, ar = self.N, np.arange(self.nj)
        j, a, b = np.meshgrid(np.arange(N), ar, ar, indexing="ij")
        src = self._off[block] + self._stage_stride(block) * j + self.nj * a + b
        return (self.nj * j + a).ravel(), self._ucol(j, b).ravel(), src.ravel(), self.u_scale

    def difference_rows(self) -> tuple:
        """Rows ``u_j - u_{j-1}`` (``u_0`` alone; the previous move enters the bounds)."""
        N, ar = self.N, np.arange(self.nj)
        j, a = np.meshgrid(np.arange(N), ar, indexing="ij")
        r0, c0 = (self.nj * j + a).ravel(), self._ucol(j, a).ravel()
        j1, a1 = np.meshgrid(np.arange(1, N), ar, indexing="ij")
        r1, c1 = (self.nj * j1 + a1).ravel(), self._ucol(j1 - 1, a1).ravel()
        coef = np.concatenate([np.ones(len(r0)), -np.ones(len(r1))]) * self.u_scale
        return np.concatenate([r0, r1]), np.concatenate([c0, c1]), 0, coef

    def task_rows(self, g: object) -> tuple:
        """Pattern of a task group's rows ``C_i q_{k+i}`` (row ``count i + c``), the formulation's."""
        raise NotImplementedError

    def task_offset(self, g: object) -> tuple:
        """Per-row ``(src, coef)`` of a task group's bounds: the bound vector's ``task`` entries of its constraints."""
        i, c = np.meshgrid(np.arange(self.N), np.arange(g.count), indexing="ij")
        return (self._boff["task"] + self.m_task * i + g.start + c).ravel(), 1.0

    def _task_reference(self, pb: StageProblem) -> np.ndarray:
        """The angles (N, nj) the task rows' variables are measured from (their bounds subtract C times them)."""
        raise NotImplementedError

    def bound_src(self, name: str) -> np.ndarray:
        """Per-row indices into the bound vector of a per-joint quantity (``"g"``, ``"u_prev"``)."""
        a = np.tile(np.arange(self.nj), self.N)
        if name == "g" and self.time_varying:
            return self._boff["g"] + np.arange(self.nj * self.N)
        return self._boff[name] + a

    # -- the pattern --------------------------------------------------------------------
    def _buffer_offsets(self) -> dict[str, int]:
        """Layout of the value buffer: ``[1, M, phi1, phi2, E]`` and what the formulation adds.

        A general linear system's: ``[1, M, A, B]`` and the formulation's.
        """
        ns = self.N if self.time_varying else 1
        b = self.nj * self.nj * ns
        if self.general:
            bA = self.nx * self.nx * ns
            return {"one": 0, "M": 1, "A": 1 + b, "B": 1 + b + bA, "end": 1 + b + bA + self.nx * self.nj * ns}
        return {"one": 0, "M": 1, "phi1": 1 + b, "phi2": 1 + 2 * b, "E": 1 + 3 * b, "end": 1 + 4 * b}

    def _buffer(self, pb: StageProblem) -> np.ndarray:
        if self.general:
            if self.time_varying:
                return np.concatenate((self._one, pb.stages(pb.M).ravel(), pb.stages(pb.Ad).ravel(),
                                       pb.stages(pb.Bd).ravel()))
            return np.concatenate((self._one, pb.M[0].ravel(), pb.Ad[0].ravel(), pb.Bd[0].ravel()))
        if self.time_varying:
            return np.concatenate((self._one, pb.stages(pb.M).ravel(), pb.stages(pb.phi1).ravel(),
                                   pb.stages(pb.phi2).ravel(), pb.stages(pb.E).ravel()))
        return np.concatenate((self._one, pb.M[0].ravel(), pb.phi1[0].ravel(), pb.phi2[0].ravel(), pb.E[0].ravel()))

    def _build_patterns(self) -> None:
        N, n = self.N, self.n
        A = Pattern()
        self._row_blocks: list[tuple[object, int, int, bool]] = []  # group (or name), first row, n rows, soft
        row = self._dynamics(A)
        if row:
            self._row_blocks.append(("dynamics", 0, row, False))
        for g in self.groups:
            lr, cols, src, coef = g.rows(self)
            nr = g.count * N
            copies = 2 if g.soft else 1
            for c in range(copies):
                A.add(row + c * nr + lr, cols, src, coef)
            if g.soft:  # copy 0: a z - s <= u; copy 1: a z + s >= l
                base = np.arange(nr)
                slack = self._slack_col[g.name][base % g.count]
                A.add(row + base, slack, 0, -1.0)
                A.add(row + nr + base, slack, 0, 1.0)
            self._row_blocks.append((g, row, nr, g.soft))
            row += copies * nr
        if self.ns:  # s >= 0
            A.add(row + np.arange(self.ns), self.s_off + np.arange(self.ns))
            self._row_blocks.append(("slack", row, self.ns, False))
            row += self.ns
        self.m = row
        self._A, self._A_src, self._A_coef = A.freeze((row, n))
        # P: the head (formulation), then one diagonal entry per slack, valued by its group's l2
        Pp = Pattern()
        n_head = self._hessian_pattern(Pp)
        if self.ns:
            Pp.add(self.s_off + np.arange(self.ns), self.s_off + np.arange(self.ns),
                   n_head + np.repeat(np.arange(len(self.soft_groups)), self._slack_counts))
        self._n_head = n_head
        self._P, self._P_src, self._P_coef = Pp.freeze((n, n))
        self._P_buffer = np.empty(n_head + len(self.soft_groups))
        self._slack_l1 = np.repeat([g.l1 for g in self.soft_groups], self._slack_counts).astype(float)
        self._slack_l2 = np.array([g.l2 for g in self.soft_groups], dtype=float)
        self.row_blocks = tuple(self._row_blocks)
        """``(group or "dynamics" or "slack", first row, rows, soft)`` of the QP's row blocks, in order (a soft
        group's block has twice its rows: ``a z - s <= hi``, then ``a z + s >= lo``)."""
        self.l = np.empty(self.m)
        self.u = np.empty(self.m)
        self.q = np.zeros(n)
        self._dense: tuple[np.ndarray, ...] | None = None
        self._build_bound_recipes()

    def _bound_layout(self) -> dict[str, int]:
        """The bound vector: ``[Fx (nj N), Fv (nj N), g (nj or nj N), u_prev (nj), w (nj N), task (m N)]``.

        A general linear system's: ``[states (nx N), g, u_prev, w (ny N)]``, ``states`` what the
        formulation's state rows subtract (:meth:`state_offset`).
        """
        nr = self.nj * self.N
        ng = nr if self.time_varying else self.nj
        if self.general:
            nxs = self.nx * self.N
            return {"states": 0, "g": nxs, "u_prev": nxs + ng, "w": nxs + ng + self.nj,
                    "end": nxs + ng + self.nj + self.layout.ny * self.N}
        end = 3 * nr + ng + self.nj
        return {"position": 0, "velocity": nr, "g": 2 * nr, "u_prev": 2 * nr + ng, "w": 2 * nr + ng + self.nj,
                "task": end, "end": end + self.m_task * self.N}

    def _build_bound_recipes(self) -> None:
        """Each bound as ``const + coef * vec[src]`` with the step's bound vector.

        An infinite side is ``const = +-inf, coef = 0``; the dynamics rows of the sparse form are
        written by :meth:`update` itself.
        """
        N, nr = self.N, self.nj * self.N
        self._boff = self._bound_layout()
        recipe = {side: (np.zeros(self.m), np.zeros(self.m, dtype=np.int64), np.zeros(self.m))
                  for side in ("l", "u")}
        first_free = []
        for g, row, nr_g, soft in self._row_blocks:
            if g == "dynamics":
                continue
            if g == "slack":
                recipe["l"][0][row:row + nr_g], recipe["u"][0][row:row + nr_g] = 0.0, INF
                continue
            nr = nr_g
            a = np.tile(np.arange(g.count), N)
            lo, hi = g.lower[a], g.upper[a]
            src, coef = g.offset(self)
            for side, r0, const in (("l", row + nr if soft else row, lo), ("u", row, hi)):
                c, sr, cf = recipe[side]
                c[r0:r0 + nr], sr[r0:r0 + nr], cf[r0:r0 + nr] = const, src, np.where(np.isfinite(const), coef, 0.0)
            if soft:  # copy 0: a z - s <= hi (no lower side); copy 1: a z + s >= lo (no upper side)
                recipe["l"][0][row:row + nr], recipe["l"][2][row:row + nr] = -INF, 0.0
                recipe["u"][0][row + nr:row + 2 * nr], recipe["u"][2][row + nr:row + 2 * nr] = INF, 0.0
            if g.free_without_previous_move:
                first_free += [row + c * nr + np.arange(self.nj) for c in range(2 if soft else 1)]
        self._bound_recipe = recipe
        self._first_free = np.concatenate(first_free) if first_free else np.zeros(0, dtype=np.int64)
        self._bound_vec = np.zeros(self._boff["end"])

    # -- values --------------------------------------------------------------------------
    def update(self, pb: StageProblem) -> QP:
        """Fill the QP of one step (arrays are reused: copy the QP to keep it)."""
        if not isinstance(pb, StageProblem):
            raise ParameterError("problem", f"must be a StageProblem, got {type(pb).__name__}", pb)
        if pb.layout is not self.layout:
            raise ParameterError("problem", "its layout differs from the one this builder was set up with", pb)
        if not pb.time_invariant and not self.time_varying:
            raise ParameterError("problem", "its stages differ; set the builder up with time_varying=True "
                                 "(sparse formulation)", pb)
        pb.check_task()
        constant, scale = self._cost(pb)
        scale = scale if scale > 0 and np.isfinite(scale) else 1.0
        self.q[: self.s_off] /= scale
        if self.ns:
            self.q[self.s_off:] = self._slack_l1 / scale
        dense = self.want_dense and self.formulation == "condensed"
        if dense and self._dense is None:  # the mirrors and the A entries in row-major order
            A = self._A
            flat = A.indices.astype(np.int64) * self.n + np.repeat(np.arange(self.n), np.diff(A.indptr))
            order = np.argsort(flat)
            self._dense = (np.zeros((self.n, self.n)), np.zeros((self.m, self.n)), self._A_src[order],
                           self._A_coef[order], flat[order].astype(np.int32))
        P_dense, A_dense = (self._dense[0], self._dense[1]) if dense else (None, None)
        self._fill_head(scale, dense)
        self._P_buffer[self._n_head:] = self._slack_l2 / scale
        self._fill_bounds(pb)
        _kernel.gather_scaled(self._P_buffer, self._P_src, self._P_coef, self._P.data)
        buffer = self._buffer(pb)
        _kernel.gather_scaled(buffer, self._A_src, self._A_coef, self._A.data)
        if dense:
            _, _, d_src, d_coef, d_flat = self._dense
            _kernel.gather_scaled_to(buffer, d_src, d_coef, d_flat, A_dense.reshape(-1))
            if self.ns:
                P_dense[self.s_off:, self.s_off:][np.diag_indices(self.ns)] = np.repeat(
                    self._P_buffer[self._n_head:], self._slack_counts)
        ls = self._finish(pb)
        return QP(P=self._P, q=self.q, A=self._A, l=self.l, u=self.u, formulation=self.formulation,
                  constant=constant, scale=scale, u_scale=self.u_scale, u_slice=slice(self.u_off, self.s_off),
                  s_slice=slice(self.s_off, self.n), ls=ls, P_dense=P_dense, A_dense=A_dense)

    def _state_vectors(self, pb: StageProblem) -> None:
        """Write the formulation's state offsets into the bound vector (the condensed free response)."""

    def _fill_bounds(self, pb: StageProblem) -> None:
        """L and u of the step: one gather of the recipes (:meth:`_build_bound_recipes`)."""
        vec, off = self._bound_vec, self._boff
        self._state_vectors(pb)
        if self.time_varying:
            vec[off["g"]:off["u_prev"]] = pb.stages(pb.g).ravel()
        else:
            vec[off["g"]:off["u_prev"]] = pb.g[0]
        vec[off["u_prev"]:off["w"]] = 0.0 if pb.u_prev is None else pb.u_prev
        vec[off["w"]:off["w"] + pb.w.size] = pb.w.ravel()
        if self.m_task:  # b_i - C_i q_ref_i: the rows read C_i (q - q_ref)
            ref = self._task_reference(pb)
            vec[off["task"]:off["end"]] = (pb.task_lower - np.einsum("imb,ib->im", pb.task_rows, ref)).ravel()
        for side, out in (("l", self.l), ("u", self.u)):
            const, src, coef = self._bound_recipe[side]
            _kernel.affine_gather(const, src, coef, vec, out)
        rows = self._first_free
        if pb.u_prev is None and len(rows):  # the first move of a run has no rate limit
            self.l[rows], self.u[rows] = -INF, INF
