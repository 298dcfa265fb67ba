"""One step's optimal-control problem, stage by stage: pure data, read by builders and solvers.

The controller describes the problem it solves at step k; the formulations
(:mod:`mpcarm.qp.condensed`, :mod:`mpcarm.qp.sparse`) turn the description into a QP, and a
backend may read it directly (the "qr" backend does: :mod:`mpcarm.solvers.qr_`). acados keeps the
same split (``AcadosOcp`` is data, the solver reads it).

The problem, over stages i = 0..N-1 with ``x_0`` the measured state::

    minimise   sum_i  |qy (q_{i+1} - w_i)|^2 + |qu (u_i - u_ref_i)|^2              (eq. 18)
               + (x_N - x_N_ref)' P_N (x_N - x_N_ref)                             (terminal cost)
    subject to x_{i+1} = A_i x_i + B_i u_i + c_i                                   (eq. 16)
               every limit group's rows (mpcarm.qp.limits), hard or soft

with the linear-like model's blocks ``A_i = [[I, Phi1_i], [0, E_i]]``, ``B_i = [[Phi2_i], [Phi1_i]]``
(eq. 13-16) and ``c_i`` an affine term (zero in the paper's model). The input target ``u_ref``
(zero in the paper) and the terminal cost (none in the paper) are the offset-free and the
stability ingredients of :mod:`mpcarm.control.terminal` and :mod:`mpcarm.control.estimation`.
:class:`Layout` is the part that fixes the QP's sparsity pattern (set once per
controller); :class:`StageProblem` adds the numbers of one step.

**Any linear system.** A layout with an explicit state size (``Layout(..., state_size=nx)``) holds
a general linear(ised) problem: :meth:`StageProblem.linear` takes ``A_i`` (nx, nx) and ``B_i``
(nx, nu) of any sizes, ``nu = len(qu)`` inputs, and the tracking cost weighs the first
``ny = len(qy)`` states, ``|qy (x_{i+1}[:ny] - w_i)|^2``. The torque group bounds ``M u + g``
(M the identity and g zero unless given: plain input bounds), the rate group the input moves; the
position and velocity groups bound the states ``x[:nu]`` and ``x[nu:2 nu]`` and need ``nx = 2 nu``.
See docs/stage_problem.md and examples/oscillating_masses.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mpcarm import _validate
from mpcarm.exceptions import ParameterError
from mpcarm.qp import _kernel
from mpcarm.qp.limits import GROUP_ORDER, LimitGroup
from mpcarm.qp.square_root import psd_root


@dataclass(frozen=True, eq=False)
class Layout:
    """The fixed structure of the problem: horizon, weights and limit groups.

    Attributes
    ----------
    horizon : int
        N, 1..1000.
    Ts : float
        Sampling period (s); sets the input scaling of the sparse form.
    qy, qu : numpy.ndarray, shape (nj,)
        Square-root weights of eq. (18): the cost is ``|qy e|^2 + |qu u|^2`` (1/rad, s^2/rad);
        ``qu > 0``. ``qu``'s length is the joint count nj of the whole problem (the inputs per
        stage); ``qy`` must have the same length (or be one number for every joint).
    groups : tuple of LimitGroup
        The enabled limit groups, in :data:`mpcarm.qp.limits.GROUP_ORDER` (sorted on creation),
        each of nj joints.
    terminal_cost : bool
        The problems carry a terminal weight ``P_N`` (it adds a dense block to the sparse
        form's Hessian, so it is part of the structure).
    terminal_size : int or None
        nx: ``P_N`` weighs the terminal state; nx + nj: the terminal state and the last move.
        None (the default): nx.
    state_size : int or None
        None (the default): the arm's problem, ``x = [q, qd]``, nx = 2 nj, its model given as the
        blocks E, Phi1, Phi2 (:meth:`StageProblem.frozen`). An integer nx >= 1: a general linear
        system of nx states and nj = len(qu) inputs, its model given as A, B
        (:meth:`StageProblem.linear`); ``qy`` then weighs the first ``ny = len(qy)`` states,
        ``1 <= ny <= nx`` (one number: every state). The position and velocity groups need
        nx = 2 nj (they bound ``x[:nj]`` and ``x[nj:]``).
    """

    horizon: int
    Ts: float
    qy: np.ndarray
    qu: np.ndarray
    groups: tuple[LimitGroup, ...] = ()
    terminal_cost: bool = False
    terminal_size: int | None = None
    state_size: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizon", _validate.horizon("horizon", self.horizon))
        object.__setattr__(self, "Ts", _validate.sampling_period("Ts", self.Ts))
        try:
            nj = np.shape(self.qu)[0] if np.ndim(self.qu) == 1 and np.shape(self.qu)[0] >= 1 else None
        except ValueError:  # ragged
            nj = None
        if nj is None:
            raise ParameterError("weights.qu", f"must be one number per joint (its length is the joint count), got "
                                 f"{self.qu!r}", self.qu)
        if self.state_size is not None:
            st = self.state_size
            if isinstance(st, (bool, np.bool_)) or not isinstance(st, (int, np.integer)) or not 1 <= st <= 10000:
                raise ParameterError("state_size", f"must be None (the arm: 2 nj states) or the state count of a "
                                     f"linear system, an integer 1..10000, got {st!r}", st)
            object.__setattr__(self, "state_size", int(st))
            ny = np.shape(self.qy)[0] if np.ndim(self.qy) == 1 else int(st)
            if not 1 <= ny <= st:
                raise ParameterError("weights.qy", f"must weigh 1..{st} states (the first len(qy) states; one "
                                     f"number: every state), got {ny}", self.qy)
        else:
            ny = nj
        object.__setattr__(self, "qy", _validate.joint_vector("weights.qy", self.qy, ny, positive=True,
                                                              allow_zero=True))
        object.__setattr__(self, "qu", _validate.joint_vector("weights.qu", self.qu, nj, positive=True))
        groups = tuple(self.groups)
        for g in groups:
            if not isinstance(g, LimitGroup):
                raise ParameterError("groups", f"must be LimitGroup objects, got {type(g).__name__}", g)
            if g.per_joint and g.nj != nj:
                raise ParameterError(f"groups.{g.name}", f"has {g.nj} joints (lower, upper), the layout {nj} "
                                     "(the length of weights.qu)", g)
        kinds = [type(g) for g in groups]
        if len(set(kinds)) != len(kinds):
            raise ParameterError("groups", "each limit group may appear once", [g.name for g in groups])
        order = {cls: i for i, cls in enumerate(GROUP_ORDER)}
        unknown = [g.name for g in groups if type(g) not in order]
        if unknown:
            raise ParameterError("groups", f"unknown limit group {unknown[0]!r}", unknown)
        object.__setattr__(self, "groups", tuple(sorted(groups, key=lambda g: order[type(g)])))
        nx = 2 * nj if self.state_size is None else self.state_size
        for g in self.groups:
            if not g.per_joint and self.state_size is not None:
                raise ParameterError(f"groups.{g.name}", "task-space rows bound the arm's joint angles; a general "
                                     "linear system's layout (state_size given) takes none", g)
            if g.name in ("position", "velocity") and nx != 2 * nj:
                raise ParameterError(f"groups.{g.name}", f"bounds the states x[:nu] (position) or x[nu:2 nu] "
                                     f"(velocity) of an x = [q, qd] system, nx = 2 nu; this layout has nx = {nx}, "
                                     f"nu = {nj} (bound the inputs with the torque group, M the identity)", g)
        if not isinstance(self.terminal_cost, (bool, np.bool_)):
            raise ParameterError("terminal_cost", f"must be true or false, got {self.terminal_cost!r}",
                                 self.terminal_cost)
        object.__setattr__(self, "terminal_cost", bool(self.terminal_cost))
        size = nx if self.terminal_size is None else self.terminal_size
        if isinstance(size, (bool, np.bool_)) or not isinstance(size, (int, np.integer)) or size not in (nx, nx + nj):
            raise ParameterError("terminal_size", f"must be {nx} (nx, the terminal state) or {nx + nj} (nx + nj, "
                                 f"the state and the last move) for {nj} inputs, got {self.terminal_size!r}",
                                 self.terminal_size)
        object.__setattr__(self, "terminal_size", int(size))
        covered = sorted((g.start, g.start + g.count) for g in self.task_groups)
        for (_, a1), (b0, _) in zip([(0, 0)] + covered, covered, strict=False):
            if b0 != a1:
                raise ParameterError("groups.task", "the task groups' constraints (start, start + count) must "
                                     f"follow each other from 0 without gaps or overlaps, got {covered}", covered)

    @property
    def task_groups(self) -> tuple[LimitGroup, ...]:
        """The task-space groups (:class:`~mpcarm.qp.limits.TaskLimit`), in QP order."""
        return tuple(g for g in self.groups if not g.per_joint)

    @property
    def task_count(self) -> int:
        """m: the task-space constraints per stage, over every task group (0 without them)."""
        return sum(g.count for g in self.task_groups)

    @property
    def nj(self) -> int:
        """Joints: the inputs per stage (the length of ``qu``)."""
        return len(self.qu)

    @property
    def nu(self) -> int:
        """Inputs per stage (the length of ``qu``): nj, the name a general linear system uses."""
        return len(self.qu)

    @property
    def nx(self) -> int:
        """States per stage: ``2 nj`` for the arm (``x = [q, qd]``), else ``state_size``."""
        return 2 * len(self.qu) if self.state_size is None else self.state_size

    @property
    def ny(self) -> int:
        """Tracked states: the first ``len(qy)`` of x (the arm: nj, its joint angles)."""
        return len(self.qy)

    @property
    def general(self) -> bool:
        """A general linear system (``state_size`` given; the model is A, B): not the arm's blocks."""
        return self.state_size is not None

    @property
    def soft_groups(self) -> tuple[LimitGroup, ...]:
        """The soft groups, in QP order (each has one slack per joint)."""
        return tuple(g for g in self.groups if g.soft)


@dataclass
class StageProblem:
    """One step's optimal-control problem: the layout plus the numbers of the step.

    Stage arrays have a leading axis of length N, or of length 1 for a time-invariant problem (the
    paper's model, frozen over the horizon: one model for every stage; :meth:`frozen` makes one
    from the nj x nj blocks without copies). The sizes are the layout's: nj joints (``layout.nj``),
    nx = 2 nj states. A general linear system (a layout with ``state_size``) gives ``Ad``, ``Bd``
    instead of E, Phi1, Phi2 (:meth:`linear`); nx is then ``layout.nx``, nj the input count nu, and
    ``w`` has ``layout.ny`` columns.

    Attributes
    ----------
    layout : Layout
    x0 : numpy.ndarray, shape (nx,)
        The measured (or estimated) state ``[q, qd]`` (rad, rad/s).
    w : numpy.ndarray, shape (N, nj) (general: (N, ny))
        Joint-angle references for steps k+1..k+N (rad); general: references of the first ny states.
    E, phi1, phi2 : numpy.ndarray or None, shape (N or 1, nj, nj)
        Blocks of ``A_i``, ``B_i`` (eq. 16); None for a general linear system.
    M : numpy.ndarray, shape (N or 1, nj, nj)
        Mass matrix of each stage's torque rows ``tau = M u + g`` (kg m^2).
    g : numpy.ndarray, shape (N or 1, nj)
        Gravity torque of each stage (N m).
    c : numpy.ndarray or None, shape (N or 1, nx)
        Affine term of the dynamics (rad, rad/s per step); None for zero.
    u_prev : numpy.ndarray or None, shape (nj,)
        The previous move (rad/s^2), for the rate rows; None at the first step of a run.
    time_invariant : bool
        Every stage has the same E, phi1, phi2, M, g (stage arrays of length 1).
    u_ref : numpy.ndarray or None, shape (N or 1, nj)
        Input target of the cost ``|qu (u_i - u_ref_i)|^2`` (rad/s^2); None for zero (the paper).
    P_N : numpy.ndarray or None, shape (nx, nx) or (nx + nj, nx + nj)
        Terminal weight, symmetric positive semidefinite, on ``x_N - x_N_ref`` or (nx + nj, nx + nj) on
        ``[x_N - x_N_ref; u_{N-1} - u_ref_{N-1}]``; given exactly when ``layout.terminal_cost``
        (its size is fixed by ``layout.terminal_size``).
    x_N_ref : numpy.ndarray or None, shape (nx,)
        Target of the terminal state; None for ``[w_{N-1}; 0]`` (the last reference, at rest).
    P_N_root : numpy.ndarray or None, shape of P_N
        A square root ``R`` with ``R' R = P_N`` (the controller's, computed once per terminal
        weight); None: computed from ``P_N`` when needed (:meth:`terminal_root`).
    Ad, Bd : numpy.ndarray or None, shapes (N or 1, nx, nx), (N or 1, nx, nj)
        A general linear system's ``A_i``, ``B_i`` (:meth:`linear`); None for the arm's blocks.
    task_rows : numpy.ndarray or None, shape (N, m, nj)
        The task groups' rows (:class:`~mpcarm.qp.limits.TaskLimit`): ``task_rows[i] q_{k+i+1} >=
        task_lower[i]``, m = ``layout.task_count``; given exactly when the layout has task groups.
    task_lower : numpy.ndarray or None, shape (N, m)
        Their bounds.
    """

    layout: Layout
    x0: np.ndarray
    w: np.ndarray
    E: np.ndarray | None = None
    phi1: np.ndarray | None = None
    phi2: np.ndarray | None = None
    M: np.ndarray | None = None
    g: np.ndarray | None = None
    c: np.ndarray | None = None
    u_prev: np.ndarray | None = None
    time_invariant: bool = True
    u_ref: np.ndarray | None = None
    P_N: np.ndarray | None = None
    x_N_ref: np.ndarray | None = None
    P_N_root: np.ndarray | None = None
    Ad: np.ndarray | None = None
    Bd: np.ndarray | None = None
    task_rows: np.ndarray | None = None
    task_lower: np.ndarray | None = None
    _markov: tuple[np.ndarray, ...] | None = field(default=None, repr=False)
    _free: tuple[np.ndarray, np.ndarray | None] | None = field(default=None, repr=False)
    _prediction: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @classmethod
    def frozen(cls, layout: Layout, x0: np.ndarray, w: np.ndarray, E: np.ndarray, phi1: np.ndarray,
               phi2: np.ndarray, M: np.ndarray, g: np.ndarray, c: np.ndarray | None = None,
               u_prev: np.ndarray | None = None, u_ref: np.ndarray | None = None, P_N: np.ndarray | None = None,
               x_N_ref: np.ndarray | None = None, P_N_root: np.ndarray | None = None) -> StageProblem:
        """The paper's problem: one model (nj x nj blocks, M, g of x_k) for every stage, no copies."""
        if layout.state_size is not None:
            raise ParameterError("layout.state_size", "the arm's blocks E, phi1, phi2 need a layout without a state "
                                 "size (a general linear system: StageProblem.linear)", layout.state_size)
        nj = len(layout.qu)
        return cls(layout=layout, x0=x0, w=w, E=E[None], phi1=phi1[None], phi2=phi2[None], M=M[None], g=g[None],
                   c=None if c is None else np.reshape(c, (-1, 2 * nj)), u_prev=u_prev, time_invariant=True,
                   u_ref=None if u_ref is None else np.reshape(u_ref, (-1, nj)), P_N=P_N, x_N_ref=x_N_ref,
                   P_N_root=P_N_root)

    @classmethod
    def linear(cls, layout: Layout, x0: np.ndarray, A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None,
               c: np.ndarray | None = None, M: np.ndarray | None = None, g: np.ndarray | None = None,
               u_prev: np.ndarray | None = None, u_ref: np.ndarray | None = None, P_N: np.ndarray | None = None,
               x_N_ref: np.ndarray | None = None, P_N_root: np.ndarray | None = None) -> StageProblem:
        """A general linear(ised) system's problem, ``x_{i+1} = A_i x_i + B_i u_i + c_i``.

        Parameters
        ----------
        layout : Layout
            With ``state_size`` nx (``layout.general``); ``nu = len(qu)`` inputs, ``ny = len(qy)``
            tracked states.
        x0 : array_like, shape (nx,)
            The initial state.
        A : array_like, shape (nx, nx) or (N or 1, nx, nx)
            State matrices (one for every stage, or one per stage).
        B : array_like, shape (nx, nu) or (N or 1, nx, nu)
            Input matrices.
        w : array_like or None, shape (N, ny) or (ny,)
            References of the first ny states for steps 1..N (one row: every step); None: zero
            (regulation to the origin).
        c : array_like or None, shape (nx,) or (N or 1, nx)
            Affine term of the dynamics; None for zero.
        M, g : array_like or None, shapes (nu, nu) or (N or 1, nu, nu), (nu,) or (N or 1, nu)
            The torque group's rows ``M u + g``; None: the identity and zero (the group then
            bounds the inputs themselves).
        u_prev, u_ref, P_N, x_N_ref, P_N_root
            As the attributes (``u_prev`` (nu,), ``u_ref`` (nu,) or (N or 1, nu), ``P_N`` (nx, nx) or
            (nx + nu, nx + nu), ``x_N_ref`` (nx,): None for ``[w_N; 0]``).

        Raises
        ------
        ParameterError
            Naming the field of a wrong shape or a non-finite entry, or ``layout`` without a state size.
        """
        if not isinstance(layout, Layout):
            raise ParameterError("layout", f"must be a Layout, got {type(layout).__name__}", layout)
        if not layout.general:
            raise ParameterError("layout.state_size", "a general linear system needs a layout with its state "
                                 "size, Layout(..., state_size=nx) (None is the arm's problem: StageProblem.frozen)",
                                 None)
        N, nx, nu, ny = layout.horizon, layout.nx, layout.nj, layout.ny
        A = _stage_input("A", A, (nx, nx), N)
        B = _stage_input("B", B, (nx, nu), N)
        M = np.eye(nu)[None] if M is None else _stage_input("M", M, (nu, nu), N)
        g = np.zeros((1, nu)) if g is None else _stage_input("g", g, (nu,), N)
        c = None if c is None else _stage_input("c", c, (nx,), N)
        u_ref = None if u_ref is None else _stage_input("u_ref", u_ref, (nu,), N)
        x0 = _fixed_input("x0", x0, (nx,))
        if w is None:
            w = np.zeros((N, ny))
        else:
            w = np.asarray(w, dtype=float)
            w = np.repeat(w[None], N, axis=0) if w.shape == (ny,) else w
            w = _fixed_input("w", w, (N, ny))
        u_prev = None if u_prev is None else _fixed_input("u_prev", u_prev, (nu,))
        x_N_ref = None if x_N_ref is None else _fixed_input("x_N_ref", x_N_ref, (nx,))
        ti = len(A) == len(B) == len(M) == len(g) == 1
        return cls(layout=layout, x0=x0, w=w, M=M, g=g, c=c, u_prev=u_prev, time_invariant=ti, u_ref=u_ref,
                   P_N=P_N, x_N_ref=x_N_ref, P_N_root=P_N_root, Ad=A, Bd=B)

    def first_stage_frozen(self) -> StageProblem:
        """The problem with stage 0's model (E, phi1, phi2 or A, B; M, g, c) for every stage; the cost unchanged."""
        if self.layout.general:
            return StageProblem(layout=self.layout, x0=self.x0, w=self.w, M=self.M[:1], g=self.g[:1],
                                c=None if self.c is None else self.c[:1], u_prev=self.u_prev, time_invariant=True,
                                u_ref=self.u_ref, P_N=self.P_N, x_N_ref=self.x_N_ref, P_N_root=self.P_N_root,
                                Ad=self.Ad[:1], Bd=self.Bd[:1], task_rows=self.task_rows, task_lower=self.task_lower)
        return StageProblem(layout=self.layout, x0=self.x0, w=self.w, E=self.E[:1], phi1=self.phi1[:1],
                            phi2=self.phi2[:1], M=self.M[:1], g=self.g[:1],
                            c=None if self.c is None else self.c[:1], u_prev=self.u_prev, time_invariant=True,
                            u_ref=self.u_ref, P_N=self.P_N, x_N_ref=self.x_N_ref, P_N_root=self.P_N_root,
                            task_rows=self.task_rows, task_lower=self.task_lower)

    def check_task(self) -> None:
        """ParameterError unless the task rows are given (shapes, finite) exactly when the layout has task groups."""
        m = self.layout.task_count
        if not m:
            if self.task_rows is not None or self.task_lower is not None:
                raise ParameterError("task_rows", "the layout has no task groups", self.task_rows)
            return
        for name, shape in (("task_rows", (self.N, m, self.nj)), ("task_lower", (self.N, m))):
            v = getattr(self, name)
            if v is None:
                raise ParameterError(name, f"the layout has {m} task constraints; the problem must give {name} "
                                     f"{shape}", None)
            if np.shape(v) != shape:
                raise ParameterError(name, f"must have shape {shape}, got {np.shape(v)}", v)
            if not np.all(np.isfinite(v)):
                raise ParameterError(name, "must be finite", v)

    def check_terminal(self) -> None:
        """ParameterError unless ``P_N`` is given exactly when the layout has a terminal cost."""
        if self.layout.terminal_cost and self.P_N is None:
            n = self.layout.terminal_size
            raise ParameterError("P_N", f"the layout has a terminal cost; the problem must give P_N ({n}, {n})", None)
        if not self.layout.terminal_cost and self.P_N is not None:
            raise ParameterError("P_N", "the layout has no terminal cost (Layout(terminal_cost=True) for one)",
                                 self.P_N)
        n = self.layout.terminal_size
        if self.P_N is not None and np.shape(self.P_N) != (n, n):
            raise ParameterError("P_N", f"must have shape ({n}, {n}) (layout.terminal_size), got "
                                 f"{np.shape(self.P_N)}", self.P_N)

    def terminal_root(self) -> np.ndarray:
        """``R`` with ``R' R = P_N``: the given ``P_N_root``, else :func:`~mpcarm.qp.square_root.psd_root`."""
        return self.P_N_root if self.P_N_root is not None else psd_root(self.P_N)

    def terminal_error(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """What ``P_N`` weighs: ``x_N - x_N_ref`` (and ``u_{N-1} - u_ref_{N-1}``), from states X (N, nx)."""
        e = X[-1] - self.terminal_target()
        if self.layout.terminal_size == self.nx:
            return e
        ur = self.input_target()
        return np.concatenate([e, U[-1] - (0.0 if ur is None else ur[-1])])

    @property
    def N(self) -> int:
        """The horizon."""
        return self.layout.horizon

    @property
    def nj(self) -> int:
        """Joints: the inputs per stage (``layout.nj``)."""
        return len(self.layout.qu)

    @property
    def nu(self) -> int:
        """Inputs per stage (``layout.nu``, = nj)."""
        return len(self.layout.qu)

    @property
    def nx(self) -> int:
        """States per stage (``layout.nx``)."""
        return self.layout.nx

    def terminal_target(self) -> np.ndarray:
        """``x_N_ref``, shape (nx,): the given one, or the last reference at rest (``[w_N; 0]``)."""
        if self.x_N_ref is not None:
            return np.asarray(self.x_N_ref, dtype=float)
        ny = self.layout.ny
        out = np.zeros(self.nx)
        out[:ny] = self.w[-1]
        return out

    def input_target(self) -> np.ndarray | None:
        """``u_ref`` with its leading axis of length N, shape (N, nj), or None for zero."""
        return None if self.u_ref is None else self.stages(np.reshape(self.u_ref, (-1, self.nj)))

    def cost(self, U: np.ndarray) -> float:
        """The criterion at inputs U (N nj,) without the limits' slack penalties, from :meth:`simulate`."""
        nj = self.nj
        U = np.asarray(U, dtype=float).reshape(self.N, nj)
        X = self.simulate(U)
        lay = self.layout
        du = U if self.u_ref is None else U - self.input_target()
        J = float(np.sum((lay.qy * (X[:, :lay.ny] - self.w)) ** 2) + np.sum((lay.qu * du) ** 2))
        if self.P_N is not None:
            e = self.terminal_error(X, U)
            J += float(e @ self.P_N @ e)
        return J

    def stage(self, arr: np.ndarray, i: int) -> np.ndarray:
        """Stage i's entry of a stage array (length N, or 1 for every stage)."""
        return arr[0] if len(arr) == 1 else arr[i]

    def A(self, i: int) -> np.ndarray:
        """``A_i = [[I, Phi1_i], [0, E_i]]`` (a general system's ``Ad``), shape (nx, nx)."""
        if self.Ad is not None:
            return self.stage(self.Ad, i)
        nj = self.nj
        out = np.zeros((2 * nj, 2 * nj))
        out[:nj, :nj] = np.eye(nj)
        out[:nj, nj:] = self.stage(self.phi1, i)
        out[nj:, nj:] = self.stage(self.E, i)
        return out

    def B(self, i: int) -> np.ndarray:
        """``B_i = [[Phi2_i], [Phi1_i]]`` (a general system's ``Bd``), shape (nx, nj)."""
        if self.Bd is not None:
            return self.stage(self.Bd, i)
        return np.concatenate([self.stage(self.phi2, i), self.stage(self.phi1, i)])

    def affine(self, i: int) -> np.ndarray:
        """``c_i``, shape (nx,)."""
        return np.zeros(self.nx) if self.c is None else np.asarray(self.stage(self.c, i), dtype=float)

    def stages(self, arr: np.ndarray) -> np.ndarray:
        """A stage array with its leading axis of length N (a copy repeated N times if it has length 1)."""
        if len(arr) == self.N:
            return arr
        out = np.empty((self.N,) + arr.shape[1:])
        out[:] = arr  # (cheaper than np.broadcast_to's dispatch for these small arrays)
        return out

    def markov(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The prediction blocks ``W, Hq, Ek, Hv`` of eq. (24) (:func:`mpcarm.qp._kernel.markov`).

        Computed once per problem; a time-invariant problem only.
        """
        if self._markov is None:
            if self.layout.general:
                raise ParameterError("layout.state_size", "a general linear system has no eq. (24) blocks (they "
                                     "are the arm's); its predictions are StageProblem.prediction()", self.nx)
            self._require_time_invariant("the condensed predictions of eq. (24)")
            self._markov = _kernel.markov(self.E[0], self.phi1[0], self.phi2[0], self.N)
        return self._markov

    def free_response(self, speeds: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Predicted joint angles and speeds with U = 0, each (N nj,): ``F x_0`` plus the affine term.

        ``speeds=False`` skips the speeds (None); both are computed once per problem.
        """
        if self._free is None or (speeds and self._free[1] is None):
            W, _, Ek, _ = self.markov()
            Fx = _kernel.free_response(self.x0, W)
            Fv = (Ek @ self.x0[len(self.layout.qu):]).ravel() if speeds else None
            if self.c is not None and len(self.c) == 1:  # one c for every stage: an O(N) recursion, in place
                _kernel.add_constant_affine_response(self.phi1[0], self.E[0], self.c[0], Fx, Fv)
            elif self.c is not None:
                aq, av = _kernel.affine_response(W, Ek, np.ascontiguousarray(self.stages(self.c), dtype=float))
                Fx = Fx + aq
                Fv = Fv + av if speeds else None
            self._free = (Fx, Fv)
        return self._free

    def prediction(self) -> tuple[np.ndarray, np.ndarray]:
        """The stacked predictions ``X = G U + f`` of any linear problem, computed once (numpy).

        ``X = [x_1; ..; x_N]`` (N nx,), ``U`` (N nj,): ``G`` (N nx, N nj) block lower triangular,
        block (i, j) ``A_i .. A_{j+1} B_j``, and ``f`` (N nx,) the free response from ``x_0`` with the
        affine terms. Stages may differ. The condensed formulation of a general system reads them;
        the arm's own path uses the eq. (24) blocks (:meth:`markov`) instead.
        """
        if self._prediction is None:
            N, nx, nu = self.N, self.nx, self.nj
            G = np.zeros((N * nx, N * nu))
            f = np.empty(N * nx)
            x = np.asarray(self.x0, dtype=float)
            for i in range(N):  # row block i: x_{i+1} = A_i x_i + B_i u_i + c_i
                A = self.A(i)
                rows = slice(nx * i, nx * (i + 1))
                if i:
                    G[rows, : nu * i] = A @ G[nx * (i - 1): nx * i, : nu * i]
                G[rows, nu * i: nu * (i + 1)] = self.B(i)
                x = A @ x + self.affine(i)
                f[rows] = x
            self._prediction = (G, f)
        return self._prediction

    def simulate(self, U: np.ndarray) -> np.ndarray:
        """The states ``x_1..x_N`` the stage dynamics give for inputs U (N nj,), shape (N, nx)."""
        U = np.asarray(U, dtype=float).reshape(self.N, self.nj)
        X = np.empty((self.N, self.nx))
        x = np.asarray(self.x0, dtype=float)
        for i in range(self.N):
            x = self.A(i) @ x + self.B(i) @ U[i] + self.affine(i)
            X[i] = x
        return X

    def _require_time_invariant(self, what: str) -> None:
        if not self.time_invariant:
            raise ParameterError("time_invariant", f"{what} need one model for every stage; this problem's "
                                 "stages differ (use the sparse formulation)", False)


def _stage_input(name: str, value: object, shape: tuple[int, ...], N: int) -> np.ndarray:
    """A stage array (1 or N, *shape) from one stage's ``shape`` or the stacked stages (ParameterError)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(name, f"must be a numeric array of shape {shape} or (N or 1, {shape}), got "
                             f"{value!r}", value) from None
    if arr.shape == shape:
        arr = arr[None]
    if arr.shape[1:] != shape or len(arr) not in (1, N):
        raise ParameterError(name, f"must have shape {shape} or (1 or N, {', '.join(map(str, shape))}) with N = "
                             f"{N}, got {arr.shape}", arr.shape)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, "must be finite", value)
    return np.ascontiguousarray(arr)


def _fixed_input(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a finite float array of exactly ``shape`` (ParameterError naming ``name``)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(name, f"must be a numeric array of shape {shape}, got {value!r}", value) from None
    if arr.shape != shape:
        raise ParameterError(name, f"must have shape {shape}, got {arr.shape}", arr.shape)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, "must be finite", value)
    return arr
