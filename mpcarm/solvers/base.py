"""The interface every QP backend implements, and the Solution it returns."""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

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

        1e-6 by default. 1e-4 for OSQP, by any route (and ``"cvxpy"``, which picks OSQP for these
        QPs): first order, it needs about 30 000 iterations for 1e-6 on the fast move's QPs and
        falls back at the 10 000-iteration limit on a third of the steps; at 1e-4 it solves every
        step (13 ms median at N = 20) and its planned torques exceed the hard limits by at most
        its tolerance (measured 2e-5 N m; 6.5e-4 at OSQP's own default 1e-3). docs/constrained.md.
        """
        name = (backend or "").lower()
        if "osqp" in name or name == "cvxpy":
            return cls(eps_abs=1e-4, eps_rel=1e-4)
        return cls()

    @classmethod
    def tight(cls, backend: str | None = None) -> SolverSettings:
        """Tolerances for cross-checks between backends, for the backend ``backend``.

        1e-10 by default. 1e-12 for the interior-point solvers (Clarabel, PIQP, by any route):
        the fast move's QPs are flat in U (``qu = 1e-3``), and their relative gap at 1e-10 still
        leaves U off by up to 5e-5. (ProxQP reaches 1e-5 at 1e-10 and takes minutes at 1e-12 through
        qpsolvers; through CVXPY, which hands it the QP with the rows split by side, it needs 1e-12,
        measured when the cvxpy backend posed the condensed form for every solver.)
        1e-8 for OSQP (any route): first order, it cannot reach 1e-10 within the iteration
        limit; below 1e-7 the backends switch it to its high-accuracy settings and polish
        (:func:`mpcarm.solvers._settings.osqp_sigma`). ``"cvxpy"`` (CVXPY's choice of solver)
        counts as OSQP, the solver CVXPY picks for these QPs.
        """
        name = (backend or "").lower()
        if "osqp" in name or name == "cvxpy":  # CVXPY's own choice for these QPs is OSQP
            return cls(eps_abs=1e-8, eps_rel=1e-8, max_iter=200000)
        if any(s in name for s in ("clarabel", "piqp")) or name == "cvxpy:proxqp":
            return cls(eps_abs=1e-12, eps_rel=1e-12, max_iter=200000)
        return cls(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000)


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
    """

    status: Status
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    obj: float | None = None
    iterations: int | None = None
    setup_time: float = 0.0
    solve_time: float = 0.0
    raw: Any = None

    def is_finite(self) -> bool:
        """A primal solution exists and is finite."""
        return self.x is not None and bool(np.all(np.isfinite(self.x)))


OSQP_ON_CONDENSED = ("OSQP (first order) stops at its iteration limit on a quarter to 40 % of the fast move's "
                     "condensed QPs, and their fallbacks broke the speed limit (docs/constrained.md)")
"""Why OSQP, by any route, lists the condensed formulation in ``poor_formulations``."""

HIGHS_ON_SPARSE = ("HiGHS 1.16 stops with 'Solve error' on most sparse QPs (13 of 15 captured ones; 246 of 265 "
                   "fast-move steps fell back and broke the speed limit by 0.43 rad/s, docs/constrained.md)")
"""Why HiGHS, by any route, lists the sparse formulation in ``poor_formulations``."""


class Backend(ABC):
    """A QP solver behind one interface: ``setup``, ``update``, ``warm_start``, ``solve``.

    ``setup`` is called once with the first QP of a controller; later QPs have the same
    sparsity pattern and go through ``update``. Subclasses set the class attributes.
    """

    name: ClassVar[str] = ""
    preferred_formulation: ClassVar[str] = "sparse"
    supports_warm_start: ClassVar[bool] = False
    needs_square_root_form: ClassVar[bool] = False
    reads_problem: ClassVar[bool] = False
    """The backend reads the stage-wise problem (:class:`mpcarm.qp.StageProblem`) instead of a QP."""
    uses_dense_form: ClassVar[bool] = False
    """The backend reads ``QP.P_dense`` and ``QP.A_dense`` (the builder then fills them, condensed form)."""
    poor_formulations: ClassVar[dict[str, str]] = {}
    """Formulations on which the solver is known to fail often -> why (measured). Asking for one
    explicitly makes the controller issue a :class:`mpcarm.FormulationWarning`."""

    def __init__(self, settings: SolverSettings | None = None) -> None:
        self.settings = settings if settings is not None else SolverSettings()
        self.qp: QP | None = None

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
