"""A structure-exploiting interior point backend: Mehrotra's method with a Riccati recursion over the stages.

The sparse QP of a step (:mod:`mpcarm.qp.sparse`, ``z = [e_1..e_N, U Ts, s]``) is an optimal-control
QP: every row but the slacks' couples at most two consecutive moves and one stage's state. This
backend solves it as one (after HPIPM, Frison and Diehl 2020):

* **stages.** Stage k = 0..N has the state ``x_k = [e_k; v_{k-1}]`` (the deviation of the
  predicted state and the previous scaled move ``v = u Ts``: nx + nj entries, ``nx = 2 nj`` for the
  arm, any nx for a general linear system's QP, ``Layout(state_size=nx)``) and
  the input ``v_k`` (nj entries); stage 0 has no state (``e_0`` and ``v_{-1}`` are not variables:
  the measured state and ``u_prev`` are in the QP's right-hand sides), stage N no input. The
  dynamics rows of the QP give ``e_{k+1} = A_k e_k + B_k v_k + c_k``, and ``x_{k+1}[nx:] = v_k``
  carries the move. Each limit row then lies in one stage: torque rows on ``v_k``, speed and angle
  rows on ``e_k``, rate rows ``v_k - v_{k-1}`` on ``(x_k, v_k)``, the terminal weight (nx or
  nx + nj square) on ``x_N``.
* **sizes come from the QP**: the joint count nj is read from the sparse QP's own pattern
  (:meth:`_StageMap.sizes`: the first dynamics row of stage 1 is the first to hold a state column
  other than its own, which is row nx; nj is then the moves per stage), so any arm, nj >= 1, and
  any linear system's QP, nx != 2 nj, are solved by the same kernels (specialised per size).
* **the stage data are read from the QP itself**, not from the :class:`~mpcarm.qp.StageProblem`:
  :meth:`RiccatiBackend.setup` maps every stored entry of P, q, A, l, u to its stage block once
  (from the sparsity pattern and the column layout ``u_slice``, ``s_slice``), and an update is one
  compiled gather (:func:`mpcarm.solvers._riccati.load`). The backend thus solves exactly the QP
  the controller's acceptance check (:func:`mpcarm.control.safeguard.check`) verifies, and also a
  QP written by :meth:`QP.save` (the captured QPs of the tests). A pattern that is not stage-wise
  (the condensed form) is refused at set-up.
* **the method.** A primal-dual interior point method, Mehrotra predictor-corrector
  (:func:`mpcarm.solvers._riccati.ipm`), infeasible start, one step length for primal and dual.
  Its Newton system is the KKT system of an equality-constrained stage QP with Hessian
  ``H + C' Sigma C``, solved by the backward Riccati recursion (O(N) per iteration; the input
  blocks ``R + B'PB`` are positive definite since ``qu > 0``). An interior point method was
  chosen over an active-set one because its iteration count hardly grows with N or with the
  number of active limits (an active set method on these QPs changes many rows per step at a
  fast move), and each iteration has the same, fixed cost: a predictable step time.
* **slacks.** The soft groups' slacks (nj per soft group, each shared by all stages) are few and
  global: they are eliminated by a Schur complement, not carried as states. Their columns go
  through the same backward recursion as a parameter of the cost to go (what ``ns`` back-solves
  of the factorisation would give, at a fraction of the cost), then an ``ns x ns`` Cholesky.
* **rows of equal bounds** are equalities with a free multiplier (a proximal term), not two
  barrier sides whose slacks would both have to vanish.
* **polish.** The fast move's QPs are flat in U (``qu = 1e-3``): an interior point solution is
  visibly off the exact one unless its complementarity is tiny. After the interior point method,
  the QP is solved with the rows its Tapia indicators call active held at their bounds
  (regularised KKT system by iterative refinement, with the same Riccati machinery), followed if
  needed by a few primal active-set steps (:func:`mpcarm.solvers._riccati.polish`). The result
  is used only if it satisfies the KKT conditions of the whole QP; it is then exact to round-off
  (``Solution.raw["polished"]``), else the interior point solution is returned.
* **infeasible limits** are detected on the iterates: when the multipliers diverge (``|y| > 1e4``
  on this scaled QP) and, normalised, satisfy Farkas' conditions (``A'y ~ 0`` and the support
  function of the bounds negative, OSQP's test) while the rows are still violated, the QP is
  reported :attr:`Status.PRIMAL_INFEASIBLE`. No homogeneous embedding is used.
* **warm start: active set first, interior point cold** (:meth:`RiccatiBackend.warm_start`).
  Interior point iterates must stay well inside the bounds; a shifted plan sits on the active
  bounds and makes a poor start for them (tried: starting the interior point method from the
  shifted plan with its row slacks took as many iterations on the fast move's closed loop). The
  warm start is therefore an active-set one, as the daqp backend's: the rows the previous step's
  multipliers call active (``|y| > eps_abs``) **shifted by one stage**, as the plan is (each row
  takes the multiplier of the same kind of row one stage later, :attr:`_StageMap.shift`; the
  terminal stage's rows, a kind the next stage lacks and the slacks' own rows keep their own),
  are held at their bounds, their multipliers starting at the previous ones, and the polish
  (below) is solved on them from the shifted plan, its primal active-set steps correcting the set
  (:data:`ROUNDS` sets at most). When its answer satisfies the KKT conditions of the whole QP it
  is the optimum, exact to round-off, and the interior point method is not run (``iterations``
  0, ``raw["warm"]``; ``raw["warm_sets"]``, ``raw["warm_refinements"]``: the sets solved, one
  factorisation each, and the refinement back-solves); else the solve is the cold one: from
  ``z = 0`` with the row slacks of ``z = 0`` (at least :data:`T0`) and multipliers that centre
  them (:data:`MU0`). (The previous guess, the same rows unshifted, needed two or more sets on
  most of the fast move's steps under the current terminal weight and failed on more of them;
  the shift finds most steps' set at once: ``python -m solvers_bench.breakdown --backend riccati
  --formulation sparse`` counts the checks by their sets. Starting the interior point method from
  the warm start's point made feasible, with its row slacks and centred multipliers, was tried
  for deadline stops: on the fast move it took more iterations to converge than the cold start,
  and its first iterates were worse, so that a stopped solve's iterate lost to the shifted plan
  on most steps, which then ran open loop. Adding the rows one at a time after a set the greedy
  steps made inconsistent, and a second guess of the strongly active rows alone, were tried on
  the checks that fail: neither found those steps' sets within :data:`ROUNDS`.)
* **the kernels' cost** (the warm check is one factorisation and about two back-solves on most
  steps): the stage blocks ``G_k = [[A, 0, B], [0, 0, I]]`` of the sparse QP (read from its
  pattern, :attr:`_StageMap.aug`) are multiplied by blocks in the
  residuals and the Newton solve, the stage Hessians that the pattern makes diagonal as
  diagonals (:attr:`_StageMap.hd`), the Riccati stage products run along rows, and the slacks'
  Schur recursion carries only the slacks that a held row couples with the stages (none or a
  few in an active-set check, every soft one in the interior point method).

* **deadlines** (:attr:`RiccatiBackend.supports_deadline`): with a wall-time deadline
  (:meth:`~mpcarm.solvers.base.Backend.set_deadline`, the controller's ``time_budget``) or the
  iteration cap ``options["deadline_iterations"]``, a solve stopped early returns the best iterate,
  made feasible for the QP (inputs kept, states by the dynamics rows, least slacks:
  :mod:`mpcarm.solvers._feasible`), that satisfies the hard rows: ``solved_inaccurate`` with
  :attr:`Solution.deadline` (:class:`RiccatiBackend`). :meth:`RiccatiBackend.feasible_point` makes
  any plan a point of the QP by the same rule, so that the controller can compare its fallback's
  plan with the iterate on equal terms.

The multipliers are returned in the package's convention for every row of the QP (dynamics rows
included), so that :meth:`QP.residuals` and the safeguard apply unchanged; ``obj`` is
``z'Pz/2 + q'z``. Every workspace is allocated at set-up; an iteration allocates nothing. The
update's gather and the rows' sides, the cold start, the warm guess and the solution's assembly
(``x``, ``y`` and the objective in one call) are compiled calls in place; what a solve allocates is
its returned solution (``x``, ``y``; a deadline's bookkeeping aside).
"""

from __future__ import annotations

import time

import numpy as np

from mpcarm.exceptions import ParameterError
from mpcarm.qp.qp import QP
from mpcarm.solvers import _feasible
from mpcarm.solvers import _riccati as _k
from mpcarm.solvers.base import Backend, FeasiblePoint, Solution, SolverSettings, Status
from mpcarm.solvers.profiles import PROFILES

_PROFILE = PROFILES["riccati"]
_STATUS = {_k.SOLVED: Status.SOLVED, _k.INACCURATE: Status.SOLVED_INACCURATE,
           _k.INFEASIBLE: Status.PRIMAL_INFEASIBLE, _k.MAX_ITER: Status.MAX_ITER,
           _k.NUMERICAL: Status.NUMERICAL_ERROR}
POLISH_LEVELS = ()
"""Interior point tolerances at which a polish is tried before the requested one (if looser than it)."""
RHO = 1e6
"""Penalty of the active rows in the polish's regularised KKT system (the scaled QP's Hessian is of order 1)."""
RHO_EQ = 1e6
"""The proximal weight ``1/delta`` of the rows of equal bounds in the interior point method."""
REFINE = 10
"""Iterative refinement steps of the polish at most."""
T0, MU0 = 0.03, 0.01
"""The interior point method's start: the row slacks of ``z = 0`` (at least T0) and multipliers that centre
them (``t lam = MU0``; none on free sides). Tuned on the fast move's QPs at several horizons: fewer iterations
than uncentred multipliers or larger slack floors (which took up to several times as many)."""
ROUNDS = 10
WARM_GREEDY = True
"""The warm start's active-set steps add every violated row at once and, the first time, drop every
wrong-signed one (:func:`mpcarm.solvers._riccati.polish`, ``greedy``): fewer sets, so fewer
factorisations, on the steps where many rows change from one step to the next (the horizon sweep of
``solvers_bench run`` measures the step)."""
GUESSES = (0.0, 1.0)
"""The polish's first active sets, in turn while the last one was inconsistent (its KKT residual not
reached): 0 the Tapia indicators, r > 0 the rows with ``lam > r t``."""
"""Active sets the polish solves at most (the interior point guess, then primal active-set steps)."""
FEASIBILITY_TOL = 1e-6
"""A deadline stop's iterate satisfies the hard rows to ``FEASIBILITY_TOL (1 + max |finite bound|)`` (the QP's
scaled units; the acceptance check's primal test, :data:`mpcarm.control.safeguard.KKT_TOLERANCE`, is looser)."""
_POLISH_WORK = ("Ht", "Hws", "Hsst", "Ps", "Ls", "Ks", "PG", "Mk", "col", "p", "kk", "t", "gt", "Gam", "KS", "Fw",
                "S", "LS", "rd", "rds", "re", "cz", "sig", "rho_r", "gw", "gss", "dw", "ds", "dpi", "dcz", "ind_l",
                "ind_u", "sl")


class _StageMap:
    """Where each column, P entry and A entry of a sparse QP lies in the stage problem (built once).

    Besides the maps of the entries: ``shift`` (per inequality row, the row whose previous multiplier
    guesses it in the warm check: :meth:`_shift_rows`) and ``hd`` (per stage, 1 where its Hessian
    block is diagonal by the pattern: :meth:`_diagonal_stages`) and ``aug`` (the dynamics rows read
    no previous move: every ``G_k = [[A, 0, B], [0, 0, I]]``, multiplied by blocks).
    """

    def __init__(self, qp: QP, per_size: bool = True) -> None:
        if qp.formulation != "sparse":
            raise ParameterError("formulation", "the riccati backend solves the sparse formulation (its stage "
                                 f"structure); got the {qp.formulation} one", qp.formulation)
        self.u_off, self.s_off, n = qp.u_slice.start, qp.s_slice.start, qp.n
        if qp.s_slice.stop != n or not 0 < self.u_off < self.s_off <= n:
            raise ParameterError("qp", "not the sparse formulation's column layout [e_1..e_N, U Ts, s]", qp.u_slice)
        self.nx, self.nj, self.N = self.sizes(qp)
        self.nxa = self.nx + self.nj
        # the kernels' size argument: its length, nj, is a compile-time constant (a general linear system's
        # nx != 2 nu: the two sizes as two tuples, :func:`mpcarm.solvers._riccati._sizes`)
        self.dims = _k.dims_for(self.nj, self.nx, per_size)
        self.ns = n - self.s_off
        self.n, self.m = n, qp.m
        self._map_hessian(qp)
        self.hd = self._diagonal_stages()
        self._map_rows(qp)

    def sizes(self, qp: QP) -> tuple[int, int, int]:
        """``(nx, nj, N)`` of the sparse QP ``z = [e_1..e_N, V, s]``, from its pattern.

        ``nx = 2 nj`` for the arm; a general linear system's QP (``Layout(state_size=nx)``) has any
        nx >= 1 and nj >= 1 (the moves per stage: ``len(V) / N``).

        The dynamics rows are ``nx`` per stage, in the order of the states; those of stage 0 hold
        their own state ``e_1`` and moves only, the first row of stage 1 (row nx) holds ``e_1[0]``
        (the identity of ``A_1``). So nx is the first dynamics row holding a state column other
        than its own (none: N = 1, nx = the number of state columns). ParameterError when the
        counts do not fit ``u_off = N nx``, ``len(V) = N nj``.
        """
        A, u_off = qp.A, self.u_off
        cols = np.repeat(np.arange(qp.n), np.diff(A.indptr))
        rows = A.indices
        other = (cols < u_off) & (rows < u_off) & (rows != cols)
        nx = int(rows[other].min()) if np.any(other) else u_off
        N = u_off // nx if nx else 0
        nj = (self.s_off - u_off) // N if N else 0
        if nj < 1 or u_off != N * nx or self.s_off - u_off != N * nj:
            raise ParameterError("qp", f"not the sparse formulation's column layout [e_1..e_N, U Ts, s]: {u_off} "
                                 f"state and {self.s_off - u_off} move columns do not fit N stages of nx "
                                 f"states and nj moves (nx read as {nx})", qp.u_slice)
        return nx, nj, N

    def homes(self, c: int) -> list[tuple[int, int]]:
        """The (stage, variable) pairs that hold column c (a move is an input and the next stage's state)."""
        nx = self.nx
        if c < self.u_off:
            return [(c // nx + 1, c % nx)]
        k, b = divmod(c - self.u_off, self.nj)
        return [(k, self.nxa + b)] + ([(k + 1, nx + b)] if k + 1 <= self.N else [])

    def common(self, cols: np.ndarray, what: str) -> tuple[int, list[int]]:
        """The first stage that holds every non-slack column of ``cols``, and their variables there.

        A slack j is the variable ``-1 - j``; the stage is -1 when ``cols`` are slacks only.
        """
        stages = None
        for c in cols:
            if c < self.s_off:
                h = {st for st, _ in self.homes(int(c))}
                stages = h if stages is None else stages & h
        if stages is None:
            return -1, [-1 - (int(c) - self.s_off) for c in cols]
        if not stages:
            raise ParameterError("qp", f"{what} joins variables of stages that are not one stage apart: the "
                                 "riccati backend needs the sparse formulation's stage structure", sorted(cols))
        k = min(stages)
        return k, [-1 - (int(c) - self.s_off) if c >= self.s_off else dict(self.homes(int(c)))[k] for c in cols]

    def _map_hessian(self, qp: QP) -> None:
        P = qp.P
        cols = np.repeat(np.arange(self.n), np.diff(P.indptr))
        self.p_stage = np.empty(P.nnz, dtype=np.int64)
        self.p_i = np.empty(P.nnz, dtype=np.int64)
        self.p_j = np.empty(P.nnz, dtype=np.int64)
        for p, (r, c) in enumerate(zip(P.indices, cols, strict=True)):
            k, (vi, vj) = self.common(np.array([r, c]), "the Hessian")
            if (vi < 0) != (vj < 0):
                raise ParameterError("qp", "the Hessian couples a slack with a stage variable", (int(r), int(c)))
            self.p_stage[p] = k
            self.p_i[p], self.p_j[p] = (-1 - vi, -1 - vj) if k < 0 else (vi, vj)
        self.q_stage = np.empty(self.n, dtype=np.int64)
        self.q_var = np.empty(self.n, dtype=np.int64)
        for c in range(self.n):
            if c >= self.s_off:
                self.q_stage[c], self.q_var[c] = -1, c - self.s_off
            else:
                self.q_stage[c], self.q_var[c] = self.homes(c)[0]

    def _diagonal_stages(self) -> np.ndarray:
        """``hd[k]`` = 1 where stage k's Hessian block is diagonal by the pattern (no stored entry off it), else 0."""
        hd = np.ones(self.N + 1, dtype=np.int64)
        off = (self.p_stage >= 0) & (self.p_i != self.p_j)
        hd[self.p_stage[off]] = 0
        return hd

    def _map_rows(self, qp: QP) -> None:
        A, N = qp.A, self.N
        cols = np.repeat(np.arange(self.n), np.diff(A.indptr))
        pos = np.arange(A.nnz)
        order = np.lexsort((cols, A.indices))
        rows, cols, pos = A.indices[order], cols[order], pos[order]
        starts = np.searchsorted(rows, np.arange(self.m + 1))
        nd = self.nx * N
        self.d_alpha = np.empty(nd, dtype=np.int64)
        d_ptr, d_var, d_src, d_col = [0], [], [], []
        for d in range(nd):
            k = d // self.nx
            sl = slice(starts[d], starts[d + 1])
            found = False
            for c, ps in zip(cols[sl], pos[sl], strict=True):
                if c == d:  # e_{k+1}[a] of row d
                    self.d_alpha[d], found = ps, True
                    continue
                home = dict(self.homes(int(c))) if c < self.s_off else {}
                if k not in home:
                    raise ParameterError("qp", f"dynamics row {d} is not x_(k+1) = A_k x_k + B_k u_k + c_k", d)
                d_var.append(home[k])
                d_src.append(ps)
                d_col.append(c)
            if not found:
                raise ParameterError("qp", f"dynamics row {d} lacks its state e_(k+1)", d)
            d_ptr.append(len(d_var))
        self.d_ptr = np.array(d_ptr, dtype=np.int64)
        self.d_var = np.array(d_var, dtype=np.int64)
        self.d_src = np.array(d_src, dtype=np.int64)
        self.d_col = np.array(d_col, dtype=np.int64)  # the QP columns of d_src (a deadline stop's states)
        self.r_qp = np.arange(nd, self.m, dtype=np.int64)
        self.r_stage = np.empty(len(self.r_qp), dtype=np.int64)
        r_ptr, e_var, e_src = [0], [], []
        for i, r in enumerate(self.r_qp):
            sl = slice(starts[r], starts[r + 1])
            k, var = self.common(cols[sl], f"row {r}")
            if k < 0:
                k = 0  # slacks only: the stage is not read
            self.r_stage[i] = k
            e_var += var
            e_src += list(pos[sl])
            r_ptr.append(len(e_var))
        self.r_ptr = np.array(r_ptr, dtype=np.int64)
        self.e_var = np.array(e_var, dtype=np.int64)
        self.e_src = np.array(e_src, dtype=np.int64)
        self.shift = self._shift_rows()
        # the dynamics rows read no previous move (x_k[nx:]): every G_k = [[A, 0, B], [0, 0, I]] (the gather
        # writes the identity and the mapped entries only), multiplied by blocks
        self.aug = bool(not np.any((self.d_var >= self.nx) & (self.d_var < self.nxa)))

    def _shift_rows(self) -> np.ndarray:
        """Per inequality row, the row whose previous multiplier guesses it: the same kind of row one stage later.

        Rows of one kind are the rows of a stage with the same variable pattern (``e_var``), told
        apart by their order in the stage; stage 0 has no state, so its rows are matched with
        those of stage 1 on their non-state variables. A row with no such row one stage later
        (the terminal stage's, a kind that stage N lacks) and a row on the slacks alone keeps its
        own multiplier.
        """
        nxa, nr = self.nxa, len(self.r_stage)
        shift = np.arange(nr, dtype=np.int64)
        rows: dict[tuple, int] = {}  # (form, pattern, stage, order) -> row
        seen: dict[tuple, int] = {}
        keys: list[tuple | None] = [None] * nr

        def add(form: str, pattern: tuple, k: int, r: int) -> tuple:
            c = seen.get((form, pattern, k), 0)
            seen[(form, pattern, k)] = c + 1
            rows[(form, pattern, k, c)] = r
            return pattern, c

        for r in range(nr):
            var = tuple(int(v) for v in self.e_var[self.r_ptr[r]: self.r_ptr[r + 1]])
            k = int(self.r_stage[r])
            if all(v < 0 for v in var):
                continue  # the slacks alone
            full = add("full", var, k, r)
            if k <= 1:  # stage 0 (no state) against stage 1, on the non-state variables
                reduced = add("reduced", tuple(v for v in var if v < 0 or v >= nxa), k, r)
            keys[r] = reduced if k == 0 else full
        for r in range(nr):
            if keys[r] is not None:
                k = int(self.r_stage[r])
                target = rows.get(("reduced" if k == 0 else "full", *keys[r][:1], k + 1, keys[r][1]))
                if target is not None:
                    shift[r] = target
        return shift


_MAPS: dict[tuple, _StageMap] = {}
MAPS_KEPT = 8
"""Stage maps kept (:func:`_stage_map`): the last patterns set up in this process."""


def _stage_map(qp: QP, per_size: bool) -> _StageMap:
    """The :class:`_StageMap` of this QP's pattern: built once per pattern and process, then shared.

    The map is a function of the sparsity pattern and column layout alone, and no kernel writes
    into it, so the backends of every controller of one configuration share it: a controller's
    first step after :meth:`mpcarm.control.MPC.prepare` (whose twin built it) does not build it
    again (tens of milliseconds of Python loops for an arm of 6 joints).
    """
    P, A = qp.P, qp.A
    key = (qp.formulation, qp.n, qp.m, qp.u_slice.start, qp.u_slice.stop, qp.s_slice.start, qp.s_slice.stop,
           bool(per_size), P.indptr.dtype.str, P.indices.dtype.str, A.indptr.dtype.str, A.indices.dtype.str,
           P.indptr.tobytes(), P.indices.tobytes(), A.indptr.tobytes(), A.indices.tobytes())
    mp = _MAPS.get(key)
    if mp is None:
        mp = _StageMap(qp, per_size)
        while len(_MAPS) >= MAPS_KEPT:
            del _MAPS[next(iter(_MAPS))]  # the oldest
        _MAPS[key] = mp
    return mp


def _deadline_iterations(settings: SolverSettings) -> int | None:
    """The option ``deadline_iterations`` (an integer >= 0, or None)."""
    cap = settings.options.get("deadline_iterations")
    if cap is None:
        return None
    if isinstance(cap, (bool, np.bool_)) or not isinstance(cap, (int, np.integer)) or cap < 0:
        raise ParameterError("options.deadline_iterations", f"must be an integer >= 0 (interior point iterations "
                             f"per solve; 0: no work, no iterate) or None, got {cap!r}", cap)
    return int(cap)


class RiccatiBackend(Backend):
    """Interior point on the sparse QP with a Riccati recursion (see the module docstring).

    Settings: ``eps_abs``, ``eps_rel``: the residuals' tolerances (dynamics and limit rows
    ``<= eps_abs + eps_rel max|bounds|``, stationarity ``<= eps_abs + eps_rel max|q|``) and the
    mean complementarity's (``<= eps_abs``); ``max_iter``: iterations (reaching it is a failure,
    ``max_iter``). ``options``: ``deadline_iterations`` (int >= 0, default none), an iteration cap that
    acts as a deadline (below; 0 stops every solve before any work: no warm check, no iteration, no
    iterate, status ``max_iter``, so that every step of a controller uses its fallback's plan: the
    run a deadline's plans are compared with); ``compile_per_size`` (default True): the kernels compiled for the
    problem's sizes, as constants (:func:`mpcarm.solvers._riccati.dims_for`: the fastest solve; a
    size new to the machine compiles for about a minute once, then numba's disk cache has it);
    False: one compiled version that reads the sizes at run time, shared by every size (no compile
    for a new size, a slower solve); other keys are not used.

    **Deadlines.** With a deadline (:meth:`set_deadline`, seconds from the start of :meth:`solve`) or
    ``deadline_iterations``, the interior point method runs in kernel calls of half the iterations
    left (to the cap, or to the deadline at the iteration time measured in this solve; the first
    call with a deadline runs one), the same iterates as one call, so that the last iterations before
    the stop are one call each. After each call the iterate is made feasible for the QP by
    :func:`mpcarm.solvers._feasible.feasible_point` (its inputs kept; the states rebuilt by the
    dynamics rows, the slacks set to their least value for these states) and kept if it satisfies
    the hard rows to :data:`FEASIBILITY_TOL` and has the lowest objective so far: the best iterate
    is the best of those evaluated. The method stops at the iteration cap, or when the time left is
    less than the last iteration took (at least one iteration is run, so a deadline of 0 stops after
    the first; the overrun is at most about one iteration). Stopped, the solve returns the best such point
    (``solved_inaccurate``, no multipliers: those of an unconverged iterate mean nothing) or, if no
    iterate qualified, ``time_limit`` (the wall-time deadline) or ``max_iter`` (the cap), with
    :attr:`Solution.deadline` saying what stopped it. A solve that converges first is unchanged,
    except that its polish is skipped if the deadline has passed (the interior point solution is
    then returned, ``raw["polish_skipped"]``).
    """

    name = "riccati"
    preferred_formulation = _PROFILE.preferred_on("native")
    formulations = ("sparse",)  # the stage structure: the condensed QP has none
    poor_formulations = _PROFILE.poor_on("native")
    supports_warm_start = True
    supports_deadline = True

    def __init__(self, settings: SolverSettings | None = None) -> None:
        super().__init__(settings)
        self._cap = _deadline_iterations(self.settings)
        per_size = self.settings.options.get("compile_per_size", True)
        if not isinstance(per_size, (bool, np.bool_)):
            raise ParameterError("options.compile_per_size", f"must be true or false, got {per_size!r}", per_size)
        self._per_size = bool(per_size)
        self._warm: tuple[np.ndarray, np.ndarray] | None = None

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:
        """Try the active set of (x, y) first at the next solve (the module docstring, "warm start").

        ``x`` (n,): the previous solution shifted by one step (the controller's); ``y`` (m,): the
        previous step's multipliers. All zeros (or None) is a cold start.
        """
        if x is None or y is None or (not np.any(x) and not np.any(y)):
            self._warm = None
            return
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        mp = getattr(self, "_map", None)
        if mp is None or x.shape != (mp.n,) or y.shape != (mp.m,):
            raise ParameterError("x", f"a warm start of this QP needs x ({getattr(mp, 'n', '?')},) and y "
                                 f"({getattr(mp, 'm', '?')},), got {x.shape} and {y.shape}", x.shape)
        self._warm = (x, y)

    def setup(self, qp: QP) -> None:
        t0 = time.perf_counter()
        self._map = mp = _stage_map(qp, self._per_size)
        N, ns, nr, nd = mp.N, mp.ns, len(mp.r_qp), mp.nx * mp.N
        NXA, NU = mp.nxa, mp.nj  # the stage sizes (the kernels read them from these arrays' shapes)
        NV = NXA + NU
        z = np.zeros
        self._data = dict(H=z((N + 1, NV, NV)), g=z((N + 1, NV)), Hss=z((ns, ns)), gs=z(ns), G=z((N, NXA, NV)),
                          b=z((N, NXA)), e_val=z(len(mp.e_var)), lo=z(nr), hi=z(nr))
        self._iterate = dict(w=z((N + 1, NV)), s=z(ns), pi=z((N + 1, NXA)), tl=z(nr), tu=z(nr), laml=z(nr),
                             lamu=z(nr))
        self._work = dict(
            Ht=z((N + 1, NV, NV)), Hws=z((ns, N + 1, NV)), Hsst=z((ns, ns)), Ps=z((N + 1, NXA, NXA)),
            Ls=z((N, NU, NU)), Ks=z((N, NU, NXA)), PG=z((NXA, NV)), Mk=z((NV, NV)), col=z(NU), p=z((N + 1, NXA)),
            kk=z((N, NU)), t=z(NXA), gt=z(NV), Gam=z((N + 1, NXA, ns)), KS=z((N, NU, ns)), Fw=z((NV, ns)),
            S=z((ns, ns)), LS=z((ns, ns)), rd=z((N + 1, NV)), rds=z(ns), re=z((N, NXA)), rl=z(nr), ru=z(nr),
            cz=z(nr), sig=z(nr), rho=z(nr), gw=z((N + 1, NV)), gss=z(ns), dw=z((N + 1, NV)), ds=z(ns),
            dpi=z((N + 1, NXA)), dcz=z(nr), dtl=z(nr), dtu=z(nr), dll=z(nr), dlu=z(nr), atw=z((N + 1, NV)),
            ats=z(ns), yr=z(nr), ind_l=z(nr), ind_u=z(nr), info=z(4),
            sl=np.zeros(ns + 1, dtype=np.int64))
        self._polish_work = {k: self._work['rho' if k == 'rho_r' else k] for k in _POLISH_WORK}
        self._polish = dict(wp=z((N + 1, NV)), sp=z(ns), pip=z((N + 1, NXA)), yp=z(nr),
                            side=np.zeros(nr, dtype=np.int64), bnd=z(nr), wc=z((N + 1, NV)),
                            sc=z(ns), czc=z(nr), stats=np.zeros(4, dtype=np.int64))
        self._has_l = np.zeros(nr, dtype=np.bool_)
        self._has_u = np.zeros(nr, dtype=np.bool_)
        self._eq = np.zeros(nr, dtype=np.bool_)
        self._nd = nd
        self._cand = z(mp.n)  # a deadline stop's candidate point, its A z, the best one so far
        self._cand_Az = z(mp.m)
        self._best = z(mp.n)
        self._setup_once = time.perf_counter() - t0
        self._load(qp)
        self._setup_time += self._setup_once

    def update(self, qp: QP) -> None:
        mp = getattr(self, "_map", None)
        if (mp is None or qp.n != mp.n or qp.m != mp.m or qp.formulation != "sparse" or qp.A.nnz != len(mp.d_src)
                + len(mp.e_src) + len(mp.d_alpha) or qp.P.nnz != len(mp.p_stage)):
            self.setup(qp)
            return
        self._load(qp)

    def _load(self, qp: QP) -> None:
        t0 = time.perf_counter()
        self.qp = qp
        mp, d = self._map, self._data
        nd = self._nd
        self._ok = _k.equal_bounds(qp.l, qp.u, nd) and _k.load(
            mp.dims, qp.P.data, qp.q, qp.A.data, qp.l, qp.u, mp.p_stage, mp.p_i, mp.p_j, mp.q_stage, mp.q_var,
            mp.d_alpha, mp.d_ptr, mp.d_var, mp.d_src, mp.e_src, mp.r_qp,
            d["H"], d["g"], d["Hss"], d["gs"], d["G"], d["b"], d["e_val"], d["lo"], d["hi"])
        _k.sides(d["lo"], d["hi"], self._has_l, self._has_u, self._eq)  # equalities: no barrier
        self._aug = mp.aug  # G_k = [[A, 0, B], [0, 0, I]]: products by blocks
        self._setup_time = time.perf_counter() - t0

    def _ipm(self, eps_abs: float, eps_rel: float, max_iter: int) -> int:
        """One run of the interior point kernel from the current iterate; its status code."""
        d, mp = self._data, self._map
        return _k.ipm(mp.dims, d["H"], d["g"], d["Hss"], d["gs"], d["G"], d["b"], mp.r_stage, mp.r_ptr, mp.e_var,
                      d["e_val"], d["lo"], d["hi"], self._has_l, self._has_u, self._eq, RHO_EQ, eps_abs, eps_rel,
                      max_iter, **self._iterate, **self._work, hd=mp.hd, aug=self._aug)

    def _project(self, z: np.ndarray) -> tuple[float, float]:
        """``z`` (its inputs set) made feasible in place (:func:`~mpcarm.solvers._feasible.feasible_point`)."""
        mp, qp = self._map, self.qp
        A, P = qp.A, qp.P
        violation, obj = _feasible.feasible_point(A.indptr, A.indices, A.data, qp.l, qp.u, P.indptr, P.indices,
                                                  P.data, qp.q, self._nd, mp.s_off, mp.d_alpha, mp.d_ptr, mp.d_col,
                                                  mp.d_src, z, self._cand_Az)
        return float(violation), float(obj)

    def _feasibility_tolerance(self) -> float:
        """:data:`FEASIBILITY_TOL` ``(1 + max |finite bound|)`` of the current QP."""
        qp = self.qp
        bounds = np.concatenate([qp.l[np.isfinite(qp.l)], qp.u[np.isfinite(qp.u)]])
        return FEASIBILITY_TOL * (1.0 + float(np.max(np.abs(bounds), initial=0.0)))

    def feasible_point(self, x: np.ndarray) -> FeasiblePoint:
        """The point of the current QP with the inputs of ``x``, made feasible as the deadline stops' iterates.

        See :meth:`mpcarm.solvers.base.Backend.feasible_point`: the inputs ``x[u_slice]`` kept, the
        states by the dynamics rows, the least slacks; feasible when the hard rows hold to
        :data:`FEASIBILITY_TOL` ``(1 + max |bound|)``, the test of a deadline stop's iterates.
        """
        mp = getattr(self, "_map", None)
        x = np.asarray(x, dtype=float)
        if mp is None or x.shape != (mp.n,):
            raise ParameterError("x", f"a point of the current QP needs shape ({getattr(mp, 'n', '?')},) after "
                                 f"setup, got {x.shape}", x.shape)
        z = np.zeros(mp.n)
        z[mp.u_off: mp.s_off] = x[mp.u_off: mp.s_off]
        violation, obj = self._project(z)
        return FeasiblePoint(x=z, objective=obj, violation=violation,
                             feasible=bool(violation <= self._feasibility_tolerance()))

    def _consider(self, iteration: int) -> None:
        """Make the current iterate feasible (:meth:`_project`); keep it if best."""
        mp = self._map
        z = self._cand
        z[mp.u_off: mp.s_off] = self._iterate["w"][: mp.N, mp.nxa:].ravel()
        violation, obj = self._project(z)
        if violation <= self._feas_tol and obj < self._best_obj:
            self._best[:] = z
            self._best_obj, self._best_iter, self._best_violation = float(obj), iteration, float(violation)

    def _ipm_until(self, eps_abs: float, eps_rel: float, max_iter: int, used: int, t_end: float | None,
                   cap: int | None) -> tuple[int, int, str]:
        """The interior point method in calls of a few iterations, until it ends or the deadline stops it.

        Each call runs half the iterations left (to ``max_iter``, the cap, or the deadline at the
        iteration time measured so far; one for the first call with a wall-time deadline), so that the
        calls shrink to one iteration as the deadline nears; the iterate at the end of each call is
        evaluated (:meth:`_consider`). The iterates are those of one call (the kernel goes on from
        the iterate it is given). Returns the status code, the iterations run and, when the deadline
        stopped it, what did (``"time budget"``, ``"iteration cap"``; else ``""``). ``used``: the
        solve's iterations before.
        """
        n, t_iter, now = 0, None, time.perf_counter()
        while True:
            left = max_iter - n
            if cap is not None:
                left = min(left, cap - used - n)
            if t_end is not None and t_iter is not None:
                left = min(left, int((t_end - now) / t_iter))
            chunk = 1 if t_end is not None and t_iter is None else max(1, (left + 1) // 2)
            ts = time.perf_counter()
            code = self._ipm(eps_abs, eps_rel, min(chunk, max_iter - n))
            k = int(self._work["info"][0])
            n += k
            if code in (_k.SOLVED, _k.INFEASIBLE, _k.NUMERICAL) or n >= max_iter:
                return code, n, ""
            self._consider(used + n)  # an iterate the method goes on from
            now = time.perf_counter()
            t_iter = (now - ts) / max(k, 1)
            if cap is not None and used + n >= cap:
                return code, n, "iteration cap"
            if t_end is not None and now + t_iter > t_end:  # the next iteration would not fit
                return code, n, "time budget"

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        if not self._ok:
            return Solution(status=Status.ERROR, setup_time=self._setup_time,
                            raw={"reason": "dynamics rows are not equalities x_(k+1) = A x + B u + c"})
        d, it, wk, mp = self._data, self._iterate, self._work, self._map
        warm, self._warm = self._warm, None
        if self._cap == 0:  # no work at all: the fallback's run (the class docstring)
            self._best_obj, self._best_iter, self._best_violation = np.inf, -1, np.inf
            return self._stopped("iteration cap", None, 0, 0, {"path": "none (iteration cap 0)"}, t0)
        if warm is not None:
            sol = self._warm_polish(*warm, t0)
            if sol is not None:
                return sol
        _k.cold_start(d["lo"], d["hi"], self._has_l, self._has_u, T0, MU0, it["w"], it["s"], it["pi"], it["tl"],
                      it["tu"], it["laml"], it["lamu"])  # (see the module docstring)
        st = self.settings
        eps = float(st.eps_abs)
        seconds = getattr(self, "deadline", None)
        t_end = None if seconds is None else t0 + seconds
        cap = self._cap
        timed = t_end is not None or cap is not None
        if timed:
            self._feas_tol = self._feasibility_tolerance()
            self._best_obj, self._best_iter, self._best_violation = np.inf, -1, np.inf
        polished, used, outcomes, stopped, polish_skipped = False, 0, [], "", False
        for level in [e for e in POLISH_LEVELS if e > eps] + [eps]:
            rel = level if level > eps else float(st.eps_rel)
            if timed:
                code, n, stopped = self._ipm_until(level, rel, int(st.max_iter) - used, used, t_end, cap)
            else:
                code, n = self._ipm(level, rel, int(st.max_iter) - used), int(wk["info"][0])
            used += n
            if stopped or code not in (_k.SOLVED, _k.INACCURATE):
                break
            if t_end is not None and time.perf_counter() >= t_end:
                polish_skipped = True  # converged, but no time is left for the polish
                break
            for ratio in GUESSES:  # the Tapia indicators' set, then lam > t if that one is inconsistent
                outcome = _k.polish(mp.dims, d["H"], d["g"], d["Hss"], d["gs"], d["G"], d["b"], mp.r_stage, mp.r_ptr,
                                    mp.e_var, d["e_val"], d["lo"], d["hi"], self._has_l, self._has_u, self._eq, eps,
                                    RHO, REFINE, ROUNDS, ratio, **it, **self._polish, **self._polish_work,
                                    hd=mp.hd, aug=self._aug)
                outcomes.append(int(outcome))
                if outcome != _k.POLISH_RESIDUAL:
                    break
            polished = outcome == _k.POLISHED
            if polished:
                code = _k.SOLVED  # exact, whatever the interior point method reached
                break
            if code == _k.INACCURATE:
                break
        info = wk["info"]
        raw = {"primal_residual": float(info[1]), "dual_residual": float(info[2]), "mu": float(info[3]),
               "polished": polished, "polish_outcomes": outcomes, "polish_skipped": polish_skipped,
               "path": "interior point" + (" after a failed warm check" if warm is not None else ""),
               **(self._warm_work if warm is not None else {})}
        if stopped:
            return self._stopped(stopped, seconds, cap, used, raw, t0)
        status = _STATUS[int(code)]
        if not status.ok:
            return Solution(status=status, iterations=used, setup_time=self._setup_time,
                            solve_time=time.perf_counter() - t0, raw=raw)
        if polished:
            pol = self._polish
            return self._solution(pol["wp"], pol["sp"], pol["pip"], pol["yp"], status, used, raw, t0)
        return self._solution(it["w"], it["s"], it["pi"], it["lamu"] - it["laml"], status, used, raw, t0)

    def _solution(self, w: np.ndarray, s: np.ndarray, pi: np.ndarray, yrow: np.ndarray, status: Status, used: int,
                  raw: dict, t0: float) -> Solution:
        """The QP's ``x``, ``y`` (the package's convention) and objective from a stage point and its multipliers."""
        mp, qp = self._map, self.qp
        x, y = np.empty(mp.n), np.empty(mp.m)
        obj = float(_k.assemble(mp.dims, w, s, pi, yrow, qp.A.data, mp.d_alpha, qp.P.indptr, qp.P.indices, qp.P.data,
                                qp.q, x, y))
        return Solution(status=status, x=x, y=y, obj=obj, iterations=used, setup_time=self._setup_time,
                        solve_time=time.perf_counter() - t0, raw=raw)

    def _warm_polish(self, x: np.ndarray, y: np.ndarray, t0: float) -> Solution | None:
        """The polish on the warm start's active set; its exact solution, or None (then a cold solve).

        The rows the previous step's multipliers call active (``|y| > eps_abs``), shifted by one
        stage as the plan is (:attr:`_StageMap.shift`), are held at their bounds, their multipliers
        starting at the previous ones, from the shifted plan as the point of the active-set steps
        (:func:`mpcarm.solvers._riccati.polish`); the answer is used only when it satisfies the KKT
        conditions of the whole QP (then it is this QP's optimum, exact to round-off). The sets it
        solved and their refinement steps are kept for the solution's ``raw``.
        """
        d, it, mp = self._data, self._iterate, self._map
        eps = float(self.settings.eps_abs)  # (an interior point solution's inactive multipliers are not 0)
        _k.warm_guess(mp.dims, x, y, mp.shift, mp.u_off, mp.s_off, self._nd, eps, self._has_l, self._has_u, it["w"],
                      it["s"], it["pi"], it["tl"], it["tu"], it["laml"], it["lamu"])
        outcome = _k.polish(mp.dims, d["H"], d["g"], d["Hss"], d["gs"], d["G"], d["b"], mp.r_stage, mp.r_ptr, mp.e_var,
                            d["e_val"], d["lo"], d["hi"], self._has_l, self._has_u, self._eq, eps, RHO, REFINE,
                            ROUNDS, 1.0, **it, **self._polish, **self._polish_work, hd=mp.hd,
                            greedy=WARM_GREEDY, aug=self._aug)
        stats = self._polish["stats"]
        self._warm_work = {"warm_sets": int(stats[0]), "warm_refinements": int(stats[1])}
        if outcome != _k.POLISHED:
            return None
        pol = self._polish
        raw = {"primal_residual": float("nan"), "dual_residual": float("nan"), "mu": 0.0, "polished": True,
               "polish_outcomes": [int(outcome)], "polish_skipped": False, "warm": True, "path": "active set check",
               **self._warm_work}
        return self._solution(pol["wp"], pol["sp"], pol["pip"], pol["yp"], Status.SOLVED, 0, raw, t0)

    def _stopped(self, what: str, seconds: float | None, cap: int | None, used: int, raw: dict,
                 t0: float) -> Solution:
        """The solution of a solve the deadline stopped: the best feasible iterate, or a failure without one."""
        limit = f"time budget {seconds * 1e3:.3f} ms" if what == "time budget" else f"iteration cap {cap}"
        raw = dict(raw, best_iteration=self._best_iter, best_violation=self._best_violation)
        if self._best_iter < 0:
            status = Status.TIME_LIMIT if what == "time budget" else Status.MAX_ITER
            why = "no iterate" if cap == 0 else "no iterate satisfied the hard limits"
            return Solution(status=status, iterations=used, setup_time=self._setup_time,
                            solve_time=time.perf_counter() - t0, raw=raw,
                            deadline=f"deadline ({limit}): stopped after {used} iterations; {why}")
        return Solution(status=Status.SOLVED_INACCURATE, x=self._best.copy(), obj=self._best_obj, iterations=used,
                        setup_time=self._setup_time, solve_time=time.perf_counter() - t0, raw=raw,
                        deadline=f"deadline ({limit}): stopped after {used} iterations; the best feasible iterate "
                                 f"(iteration {self._best_iter}, states by the dynamics, least slacks)")
