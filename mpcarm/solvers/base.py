"""The interface every QP backend implements, and the Solution it returns."""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from mpcarm import _validate
from mpcarm.qp.qp import QP


class Status(enum.StrEnum):
    """One status vocabulary shared by all backends."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    MAX_ITER = "max_iter"
    TIME_LIMIT = "time_limit"
    NUMERICAL_ERROR = "numerical_error"
    ERROR = "error"

    @property
    def ok(self) -> bool:
        """True for a usable solution (solved, or solved to reduced accuracy)."""
        return self in (Status.SOLVED, Status.SOLVED_INACCURATE)


@dataclass(frozen=True)
class SolverSettings:
    """Generic settings, mapped by each backend to the solver's own names.

    Attributes
    ----------
    eps_abs, eps_rel : float
        Absolute and relative tolerances (residuals, gap).
    max_iter : int
        Iteration limit.
    time_limit : float or None
        Solver time limit (s), where the solver supports one.
    verbose : bool
    options : dict
        Solver-specific options passed through unchanged.
    """

    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 10000
    time_limit: float | None = None
    verbose: bool = False
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def default(cls, backend: str | None = None) -> SolverSettings:
        """The settings a backend gets when none are given (``get_backend(name)``, ``MPC(solver=name)``).

        The tolerances of the backend's solver profile (:mod:`mpcarm.solvers.profiles`: 1e-6,
        1e-4 for OSQP by any route, ``"cvxpy"`` included, which picks OSQP for these QPs); the
        generic ones for a backend without a profile (a plug-in) or ``None``.
        """
        from mpcarm.solvers.profiles import GENERIC_DEFAULT, find

        found = find(backend)
        t = GENERIC_DEFAULT if found is None else found[0].default
        return cls(eps_abs=t.eps_abs, eps_rel=t.eps_rel, max_iter=t.max_iter)

    @classmethod
    def tight(cls, backend: str | None = None) -> SolverSettings:
        """Tolerances for cross-checks between backends, for the backend ``backend``.

        The tight tolerances of the backend's solver profile on its route
        (:mod:`mpcarm.solvers.profiles`: 1e-10; 1e-12 for the interior point solvers, 1e-8 for
        OSQP); the generic ones for a backend without a profile or ``None``.
        """
        from mpcarm.solvers.profiles import GENERIC_TIGHT, find

        found = find(backend)
        t = GENERIC_TIGHT if found is None else found[0].tight_on(found[1])
        return cls(eps_abs=t.eps_abs, eps_rel=t.eps_rel, max_iter=t.max_iter)


@dataclass
class Solution:
    """What a backend returns.

    Attributes
    ----------
    status : Status
    x : numpy.ndarray or None, shape (n,)
        Primal solution.
    y : numpy.ndarray or None, shape (m,)
        Multipliers of ``l <= A x <= u`` in OSQP's convention (``y > 0`` at an active upper
        bound, ``y < 0`` at an active lower bound), where the backend gives them.
    obj : float or None
        ``x'Px/2 + q'x`` (without the QP's constant).
    iterations : int or None
    setup_time, solve_time : float
        Seconds, measured around the solver calls.
    raw : Any
        The solver's own result object.
    deadline : str
        Set when a deadline (:meth:`Backend.set_deadline`, or the backend's own iteration cap) stopped
        the solve: what stopped it and what was returned (the best feasible iterate, status
        ``solved_inaccurate``; or nothing, status ``time_limit`` / ``max_iter``). Empty otherwise.
    """

    status: Status
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    obj: float | None = None
    iterations: int | None = None
    setup_time: float = 0.0
    solve_time: float = 0.0
    raw: Any = None
    deadline: str = ""

    def is_finite(self) -> bool:
        """A primal solution exists and is finite."""
        return self.x is not None and bool(np.all(np.isfinite(self.x)))


class FeasiblePoint(NamedTuple):
    """A plan made a point of the current QP (:meth:`Backend.feasible_point`)."""

    x: np.ndarray
    """The point, shape (n,): the plan's inputs, the states by the dynamics rows, the least slacks."""
    objective: float
    """``x'Px/2 + q'x`` (without the QP's constant), as :attr:`Solution.obj`."""
    violation: float
    """The largest violation of the QP's rows (inf-norm, its scaled units): the hard rows' (the others hold)."""
    feasible: bool
    """``violation`` within the backend's feasibility tolerance (that of its deadline stops' iterates)."""


class Backend(ABC):
    """A QP solver behind one interface: ``setup``, ``update``, ``warm_start``, ``solve``.

    ``setup`` is called once with the first QP of a controller; later QPs have the same
    sparsity pattern and go through ``update``. Subclasses set the class attributes; what
    they know about their solver (preferred and poor formulations, keywords) comes from its
    profile (:mod:`mpcarm.solvers.profiles`).
    """

    name: ClassVar[str] = ""
    preferred_formulation: ClassVar[str] = "sparse"
    formulations: ClassVar[tuple[str, ...]] = ("condensed", "sparse")
    """The QP formulations the backend can solve at all (asking for another is a ParameterError)."""
    supports_warm_start: ClassVar[bool] = False
    needs_square_root_form: ClassVar[bool] = False
    reads_problem: ClassVar[bool] = False
    enforces_limits: ClassVar[bool] = True
    """The backend keeps the limit rows (every QP solver); the "qr" baseline ignores them."""
    """The backend reads the stage-wise problem (:class:`mpcarm.qp.StageProblem`) instead of a QP."""
    supports_deadline: ClassVar[bool] = False
    """The backend honours :meth:`set_deadline`: stopped early, it returns its best iterate that satisfies the
    QP's equalities and hard rows (``solved_inaccurate``, :attr:`Solution.deadline`) instead of failing."""
    uses_dense_form: ClassVar[bool] = False
    """The backend reads ``QP.P_dense`` and ``QP.A_dense`` (the builder then fills them, condensed form)."""
    poor_formulations: ClassVar[dict[str, str]] = {}
    """Formulations on which the solver is known to fail often -> why (``docs/results/``). Asking for
    one explicitly makes the controller issue a :class:`mpcarm.FormulationWarning`."""

    def __init__(self, settings: SolverSettings | None = None) -> None:
        self.settings = settings if settings is not None else SolverSettings()
        self.qp: QP | None = None
        self.deadline: float | None = None

    def set_deadline(self, seconds: float | None) -> None:
        """The wall time (s, >= 0) each later solve may take, measured from the start of :meth:`solve`; None: none.

        Only a backend with :attr:`supports_deadline` reads it (the others ignore it).

        Raises
        ------
        ParameterError
            ``seconds`` is neither None nor a finite number of seconds >= 0.
        """
        if seconds is not None:
            seconds = _validate.seconds("deadline", seconds, lo=0.0)
        self.deadline = seconds

    def feasible_point(self, x: np.ndarray) -> FeasiblePoint:
        """The point of the current QP with the inputs of ``x``, made feasible as a deadline stop's iterate is.

        A backend with :attr:`supports_deadline` judges a candidate plan (the controller's fallback) by the
        measure it judges its own iterates with: the inputs of ``x`` (``x[qp.u_slice]``) kept, the states
        rebuilt by the dynamics rows, the soft groups' slacks at their least values. The others raise
        NotImplementedError.

        Parameters
        ----------
        x : numpy.ndarray, shape (n,)
            A point of the current QP; only its inputs are read.

        Returns
        -------
        FeasiblePoint
        """
        raise NotImplementedError(f"{self.name or type(self).__name__} has no deadlines (supports_deadline False)")

    @abstractmethod
    def setup(self, qp: QP) -> None:
        """Prepare the solver for this QP (its pattern is then fixed)."""

    def update(self, qp: QP) -> None:
        """New numbers, same pattern. The default sets up again."""
        self.setup(qp)

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:  # noqa: B027
        """Start the next solve from (x, y); ignored by backends that cannot."""

    @abstractmethod
    def solve(self) -> Solution:
        """Solve the current QP."""
