"""One profile per QP solver: everything mpcarm knows about a solver, in one place.

A :class:`SolverProfile` holds, for one solver (``"osqp"``, ``"clarabel"``, ``"daqp"``, ...):

* the formulation it is given under ``formulation="auto"`` (:attr:`SolverProfile.preferred_formulation`);
* the formulations it is known to fail on often, with the reason (:attr:`SolverProfile.poor_formulations`;
  asking for one explicitly makes the controller issue a :class:`mpcarm.FormulationWarning`);
* its tolerances when no settings are given (:attr:`SolverProfile.default`, read by
  :meth:`SolverSettings.default <mpcarm.solvers.base.SolverSettings.default>`) and those of the
  cross-checks between backends (:attr:`SolverProfile.tight`, read by ``SolverSettings.tight``);
* per **route** (``"native"``: mpcarm's own backend on the solver's Python API; ``"qpsolvers"``;
  ``"cvxpy"``), the map from the generic :class:`SolverSettings` to the solver's own keywords
  (:class:`Route`), after qpbenchmark's ``SolverSettings`` (``set_eps_abs``, ``set_eps_rel``,
  ``set_time_limit``), plus the fixed keywords our QPs need, and what differs on that route.

A backend name resolves to one profile and one route (:func:`resolve`), by its form, never by
substring: ``"osqp"`` (native), ``"qpsolvers:osqp"``, ``"cvxpy:OSQP"``, and ``"cvxpy"`` (CVXPY's
own choice, which is OSQP for these QPs: :data:`CVXPY_DEFAULT`).

The measurements behind the preferences, the known failures and the tolerances are in
``docs/results/`` (and ``docs/constrained.md``); the reasons here state the facts only.

Adding a solver: add a :class:`SolverProfile` to :data:`PROFILES` (``docs/adding_a_backend.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from mpcarm.exceptions import NoSolverProfile, ParameterError

if TYPE_CHECKING:
    from mpcarm.solvers.base import SolverSettings

Value = Callable[["SolverSettings"], Any]
"""A keyword's value as a function of the generic settings (``None``: the keyword is not passed)."""

ROUTES = ("native", "qpsolvers", "cvxpy")
"""The ways mpcarm reaches a solver: its own backend (``"osqp"``), qpsolvers (``"qpsolvers:osqp"``), CVXPY."""

CVXPY_DEFAULT = "osqp"
"""The solver CVXPY picks for the QPs of this package when none is named (``"cvxpy"``)."""


# -- generic settings -> values ---------------------------------------------------------------
def eps_abs(s: SolverSettings) -> float:
    """Absolute tolerance."""
    return s.eps_abs


def eps_rel(s: SolverSettings) -> float:
    """Relative tolerance."""
    return s.eps_rel


def max_iter(s: SolverSettings) -> int:
    """Iteration limit."""
    return int(s.max_iter)


def time_limit(s: SolverSettings) -> float | None:
    """Time limit (s); ``None`` (no limit) is not passed."""
    return s.time_limit


def verbose(s: SolverSettings) -> bool:
    """Solver output."""
    return s.verbose


def highs_regularization(s: SolverSettings) -> float:
    """HiGHS' Hessian regularisation, kept below the requested accuracy.

    HiGHS regularises by ``qp_regularization_value`` (default 1e-7), which moves the solution
    by about as much.
    """
    return min(1e-7, s.eps_abs)


def _osqp_high_accuracy(s: SolverSettings) -> bool:
    return max(s.eps_abs, s.eps_rel) < 1e-7


def osqp_sigma(s: SolverSettings) -> float | None:
    """OSQP's ``sigma`` in its high-accuracy mode (tolerances below 1e-7), else its default.

    With the defaults (``sigma = 1e-6``, ``delta = 1e-6``) polishing solves a regularised KKT
    system and recovers the solution to about 1e-6 only; smaller regularisations and more
    refinement steps let polishing return the exact solution once ADMM has found the active set.
    """
    return 1e-9 if _osqp_high_accuracy(s) else None


def osqp_delta(s: SolverSettings) -> float | None:
    """OSQP's polishing regularisation ``delta`` in its high-accuracy mode (see :func:`osqp_sigma`)."""
    return 1e-10 if _osqp_high_accuracy(s) else None


def osqp_polish_refine_iter(s: SolverSettings) -> int | None:
    """OSQP's ``polish_refine_iter`` in its high-accuracy mode (see :func:`osqp_sigma`)."""
    return 30 if _osqp_high_accuracy(s) else None


def clarabel_ktratio(s: SolverSettings) -> float:
    """Clarabel's ``tol_ktratio``: its default 1e-6, or the relative tolerance if tighter."""
    return min(1e-6, s.eps_rel)


def clarabel_max_iter(s: SolverSettings) -> int:
    """Clarabel's ``max_iter``, capped at 1000 (an interior point method needs tens)."""
    return min(int(s.max_iter), 1000)


# -- profiles ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tolerances:
    """The tolerances and the iteration limit of a :class:`SolverSettings`."""

    eps_abs: float
    eps_rel: float
    max_iter: int


GENERIC_DEFAULT = Tolerances(1e-6, 1e-6, 10000)
"""A backend's settings when none are given, unless its profile says otherwise."""

GENERIC_TIGHT = Tolerances(1e-10, 1e-10, 200000)
"""The cross-checks' settings, unless the profile says otherwise."""


def _frozen(d: Mapping[str, Any] | None = None) -> Mapping[str, Any]:
    return MappingProxyType(dict(d or {}))


@dataclass(frozen=True)
class Route:
    """How one route reaches a solver, and what differs on it from the solver's profile.

    Attributes
    ----------
    keywords : Mapping[str, Value]
        Solver keyword -> its value from the generic settings. A generic setting the solver has
        no keyword for has no entry; a value of ``None`` is not passed.
    fixed : Mapping[str, Any]
        Keywords with a fixed value, needed for our QPs (after ``keywords``, before
        ``SolverSettings.options``).
    preferred_formulation : str or None
        The route's own preference, where it differs from the solver's.
    poor_formulations : Mapping[str, str]
        Failures of this route only (on top of the solver's), formulation -> reason.
    tight : Tolerances or None
        The route's own cross-check tolerances, where they differ from the solver's.
    """

    keywords: Mapping[str, Value] = field(default_factory=_frozen)
    fixed: Mapping[str, Any] = field(default_factory=_frozen)
    preferred_formulation: str | None = None
    poor_formulations: Mapping[str, str] = field(default_factory=_frozen)
    tight: Tolerances | None = None

    def __post_init__(self) -> None:
        for name in ("keywords", "fixed", "poor_formulations"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))


@dataclass(frozen=True)
class SolverProfile:
    """What mpcarm knows about one solver (see the module docstring).

    Attributes
    ----------
    name : str
        The solver's name, lower case (qpsolvers' spelling; CVXPY's is the upper-case one).
    routes : Mapping[str, Route]
        The routes (of :data:`ROUTES`) through which mpcarm reaches the solver.
    preferred_formulation : str
        ``"condensed"`` or ``"sparse"``: what ``formulation="auto"`` gives it.
    poor_formulations : Mapping[str, str]
        Formulation -> why the solver (by every route) is known to fail often on it.
    default, tight : Tolerances
        Its settings when none are given, and those of the cross-checks.
    """

    name: str
    routes: Mapping[str, Route]
    preferred_formulation: str = "sparse"
    poor_formulations: Mapping[str, str] = field(default_factory=_frozen)
    default: Tolerances = GENERIC_DEFAULT
    tight: Tolerances = GENERIC_TIGHT

    def __post_init__(self) -> None:
        object.__setattr__(self, "routes", _frozen(self.routes))
        object.__setattr__(self, "poor_formulations", _frozen(self.poor_formulations))
        unknown = set(self.routes) - set(ROUTES)
        if unknown:
            raise ParameterError(f"{self.name}.routes", f"unknown routes {sorted(unknown)}; routes are {ROUTES}",
                                 sorted(self.routes))

    def route(self, route: str) -> Route:
        """The :class:`Route` ``route``; an empty one (no keyword) if the profile has none."""
        return self.routes.get(route, Route())

    def preferred_on(self, route: str) -> str:
        """The formulation ``formulation="auto"`` gives the solver on ``route``."""
        return self.route(route).preferred_formulation or self.preferred_formulation

    def poor_on(self, route: str) -> dict[str, str]:
        """Formulation -> reason, for the solver on ``route`` (the solver's, then the route's own)."""
        return {**self.poor_formulations, **self.route(route).poor_formulations}

    def tight_on(self, route: str) -> Tolerances:
        """The cross-check tolerances of the solver on ``route``."""
        return self.route(route).tight or self.tight

    def keywords_on(self, route: str, settings: SolverSettings) -> dict[str, Any]:
        """The solver's keywords on ``route`` for ``settings``: the mapped ones, the fixed ones, then ``options``."""
        r = self.route(route)
        kwargs = {key: v for key, value in r.keywords.items() if (v := value(settings)) is not None}
        kwargs.update(r.fixed)
        kwargs.update(settings.options)
        return kwargs


# -- the reasons (facts only; the measurements are in docs/results/) ---------------------------
OSQP_ON_CONDENSED = ("OSQP (first order) stops at its iteration limit on many of the fast move's condensed QPs, "
                     "and their fallbacks break the speed limit; see docs/results/")
HIGHS_ON_SPARSE = ("HiGHS 1.16 stops with 'Solve error' on most of the fast move's sparse QPs (its QP solver "
                   "leaves the model's equality rows violated and its own optimality check rejects the result), "
                   "and their fallbacks break the speed limit; see docs/results/")
PROXQP_CVXPY_ON_CONDENSED = ("ProxQP through CVXPY reports some of the fast move's condensed QPs infeasible (CVXPY "
                             "passes it no infeasibility settings, which the qpsolvers route sets); see docs/results/")

_IP_TIGHT = Tolerances(1e-12, 1e-12, 200000)
# The interior point solvers: the fast move's QPs are flat in U (qu = 1e-3), and a relative gap
# of 1e-10 still leaves U visibly off the other backends' solution.

PROFILES: Mapping[str, SolverProfile] = MappingProxyType({p.name: p for p in (
    SolverProfile(
        # First order (ADMM). Default 1e-4: at the generic 1e-6 it needs more iterations than the
        # limit on many of the fast move's steps, while at 1e-4 it solves them and its planned
        # torques exceed the hard limits by at most about its tolerance. Tight 1e-8: it cannot
        # reach 1e-10 within the iteration limit; below 1e-7 every route switches it to its
        # high-accuracy settings and polishes (osqp_sigma). docs/results/, docs/constrained.md.
        name="osqp",
        preferred_formulation="sparse",
        poor_formulations={"condensed": OSQP_ON_CONDENSED},
        default=Tolerances(1e-4, 1e-4, 10000),
        tight=Tolerances(1e-8, 1e-8, 200000),
        routes={
            "native": Route(
                keywords={"verbose": verbose, "eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": max_iter,
                          "time_limit": time_limit, "sigma": osqp_sigma, "delta": osqp_delta,
                          "polish_refine_iter": osqp_polish_refine_iter},
                # polish the ADMM solution on its active set: the exact solution from a moderately
                # accurate iterate
                fixed={"polishing": True, "warm_starting": True}),
            "qpsolvers": Route(
                keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": max_iter, "time_limit": time_limit,
                          "sigma": osqp_sigma, "delta": osqp_delta, "polish_refine_iter": osqp_polish_refine_iter},
                fixed={"polishing": True}),  # as the native backend (OSQP >= 1.0 name)
            "cvxpy": Route(
                keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": max_iter, "time_limit": time_limit,
                          "sigma": osqp_sigma, "delta": osqp_delta, "polish_refine_iter": osqp_polish_refine_iter}),
        },
    ),
    SolverProfile(
        # Interior point.
        name="clarabel",
        preferred_formulation="sparse",
        tight=_IP_TIGHT,
        routes={
            "native": Route(  # attributes of clarabel.DefaultSettings
                keywords={"verbose": verbose, "tol_gap_abs": eps_abs, "tol_gap_rel": eps_rel, "tol_feas": eps_abs,
                          "tol_ktratio": clarabel_ktratio, "max_iter": clarabel_max_iter, "time_limit": time_limit},
                # presolve off: required for data updates. Equilibration off: it is computed at setup
                # and kept by updates, so an updated solver would not solve what a fresh one does;
                # the QP builder scales the problem itself.
                fixed={"presolve_enable": False, "equilibrate_enable": False}),
            "qpsolvers": Route(keywords={"tol_feas": eps_abs, "tol_gap_abs": eps_abs, "tol_gap_rel": eps_rel,
                                         "max_iter": max_iter, "time_limit": time_limit}),
            "cvxpy": Route(keywords={"tol_feas": eps_abs, "tol_gap_abs": eps_abs, "tol_gap_rel": eps_rel,
                                     "max_iter": max_iter, "time_limit": time_limit}),
        },
    ),
    SolverProfile(
        # Dual active set on the dense (condensed) QP. The native backend (daqp_.py) maps the
        # settings itself, to the same keywords as "native" here.
        name="daqp",
        preferred_formulation="condensed",
        routes={
            "native": Route(keywords={"primal_tol": eps_abs, "dual_tol": eps_abs, "iter_limit": max_iter,
                                      "time_limit": time_limit}),
            "qpsolvers": Route(keywords={"primal_tol": eps_abs, "dual_tol": eps_abs, "iter_limit": max_iter,
                                         "time_limit": time_limit}),
            "cvxpy": Route(keywords={"primal_tol": eps_abs, "dual_tol": eps_abs, "iter_limit": max_iter}),
        },
    ),
    SolverProfile(
        # Proximal interior point (dense or sparse back end). Through qpsolvers it gets the
        # condensed QP (dense back end); through CVXPY, which hands it the rows split by side and no
        # infeasibility settings, the sparse one, and the tight tolerances of the interior point
        # solvers (at 1e-10 its solution is visibly off; through qpsolvers 1e-12 takes far longer).
        name="proxqp",
        preferred_formulation="condensed",
        routes={
            "qpsolvers": Route(
                keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "eps_duality_gap_abs": eps_abs,
                          "eps_duality_gap_rel": eps_rel, "max_iter": max_iter},
                # Without check_duality_gap the eps_duality_gap_* keywords are not used, and the
                # slacks' (large) L1 penalty then turns a tiny violation of s >= 0 into a visible
                # objective error. Its infeasibility test (eps_primal_inf, not reachable through
                # qpsolvers) wrongly declares some of our feasible QPs infeasible;
                # primal_infeasibility_solving makes it solve the closest feasible problem instead,
                # which is the QP itself when it is feasible (checked by the qpsolvers backend).
                fixed={"check_duality_gap": True, "primal_infeasibility_solving": True}),
            "cvxpy": Route(
                keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": max_iter},
                preferred_formulation="sparse",
                poor_formulations={"condensed": PROXQP_CVXPY_ON_CONDENSED},
                tight=_IP_TIGHT),
        },
    ),
    SolverProfile(
        # Interior point (dense or sparse back end).
        name="piqp",
        preferred_formulation="sparse",
        tight=_IP_TIGHT,
        routes={
            "qpsolvers": Route(keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "eps_duality_gap_abs": eps_abs,
                                         "eps_duality_gap_rel": eps_rel, "max_iter": max_iter}),
            "cvxpy": Route(keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "eps_duality_gap_abs": eps_abs,
                                     "eps_duality_gap_rel": eps_rel, "max_iter": max_iter}),
        },
    ),
    SolverProfile(
        # Dual active set (Goldfarb-Idnani), exact up to round-off: no tolerance or limit keyword.
        # It needs a definite Hessian (qpsolvers_.DEFINITE_ONLY).
        name="quadprog",
        preferred_formulation="condensed",
        routes={"qpsolvers": Route()},
    ),
    SolverProfile(
        # Active set, sparse; it solves the condensed form exactly.
        name="highs",
        preferred_formulation="condensed",
        poor_formulations={"sparse": HIGHS_ON_SPARSE},
        routes={
            "qpsolvers": Route(keywords={"primal_feasibility_tolerance": eps_abs,
                                         "dual_feasibility_tolerance": eps_abs,
                                         "qp_regularization_value": highs_regularization,
                                         "qp_iteration_limit": max_iter, "time_limit": time_limit}),
            "cvxpy": Route(keywords={"primal_feasibility_tolerance": eps_abs, "dual_feasibility_tolerance": eps_abs,
                                     "qp_regularization_value": highs_regularization,
                                     "qp_iteration_limit": max_iter, "time_limit": time_limit}),
        },
    ),
    SolverProfile(
        # Conic, first order (ADMM).
        name="scs",
        preferred_formulation="sparse",
        routes={
            "qpsolvers": Route(keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iters": max_iter,
                                         "time_limit_secs": time_limit}),
            "cvxpy": Route(keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iters": max_iter,
                                     "time_limit_secs": time_limit}),
        },
    ),
    SolverProfile(
        name="cvxopt",
        routes={
            "qpsolvers": Route(keywords={"feastol": eps_abs, "maxiters": max_iter}),
            "cvxpy": Route(keywords={"abstol": eps_abs, "feastol": eps_abs, "reltol": eps_rel,
                                     "max_iters": max_iter}),
        },
    ),
    SolverProfile(
        name="ecos",
        routes={
            "qpsolvers": Route(keywords={"feastol": eps_abs, "max_iters": max_iter}),
            "cvxpy": Route(keywords={"abstol": eps_abs, "feastol": eps_abs, "reltol": eps_rel,
                                     "max_iters": max_iter}),
        },
    ),
    SolverProfile(
        name="gurobi",
        routes={"qpsolvers": Route(keywords={"FeasibilityTol": eps_abs, "OptimalityTol": eps_abs,
                                             "TimeLimit": time_limit})},
    ),
    SolverProfile(
        name="hpipm",
        routes={"qpsolvers": Route(keywords={"tol_stat": eps_abs, "tol_eq": eps_abs, "tol_ineq": eps_abs,
                                             "tol_dual_gap": eps_abs, "iter_max": max_iter})},
    ),
    SolverProfile(
        name="qpalm",
        routes={"qpsolvers": Route(keywords={"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": max_iter,
                                             "time_limit": time_limit})},
    ),
    SolverProfile(
        name="qpoases",
        routes={"qpsolvers": Route(keywords={"time_limit": time_limit})},
    ),
    SolverProfile(
        # mpcarm's own interior point method with a Riccati recursion over the stages
        # (solvers/riccati_.py): it reads the sparse QP's stage structure; its set-up refuses the
        # condensed QP (a ParameterError, not a known failure: no poor formulation is listed).
        # Default and tight 1e-10: the fast move's QPs are flat in U (qu = 1e-3), and an interior
        # point solution at 1e-8 whose polish fails is visibly off daqp's first torque
        # (tests/test_riccati.py, the closed loop); the last iterations are cheap.
        name="riccati",
        preferred_formulation="sparse",
        default=Tolerances(1e-10, 1e-10, 200),
        tight=Tolerances(1e-10, 1e-10, 200),
        routes={"native": Route()},
    ),
    SolverProfile(
        # The paper's unconstrained square-root solution ("qr"): no solver, no keyword.
        name="qr",
        preferred_formulation="condensed",
        routes={"native": Route()},
    ),
    SolverProfile(
        # The same unconstrained solution by a Riccati recursion ("lqr", solvers/lqr_.py): no
        # solver, no keyword; it reads the stage-wise problem, no formulation.
        name="lqr",
        preferred_formulation="condensed",
        routes={"native": Route()},
    ),
)})
"""Solver name -> its profile."""


def _split(name: str) -> tuple[str, str]:
    """(solver, route) of a backend name, by its form."""
    key = str(name).lower()
    family, sep, sub = key.partition(":")
    if sep:
        if family not in ("qpsolvers", "cvxpy"):
            raise NoSolverProfile(name, f"{family!r} is not a route", sorted(PROFILES))
        if not sub:
            raise NoSolverProfile(name, "the solver is missing after the colon", sorted(PROFILES))
        return sub, family
    if key == "cvxpy":
        return CVXPY_DEFAULT, "cvxpy"
    return key, "native"


def resolve(name: str) -> tuple[SolverProfile, str]:
    """The profile and the route of the backend ``name``.

    ``"osqp"`` -> (osqp, ``"native"``), ``"qpsolvers:osqp"`` -> (osqp, ``"qpsolvers"``),
    ``"cvxpy:OSQP"`` and ``"cvxpy"`` -> (osqp, ``"cvxpy"``). Case does not matter.

    Raises
    ------
    NoSolverProfile
        The name has no profile, or the profile does not cover that route.
    """
    solver, route = _split(name)
    found = PROFILES.get(solver)
    if found is None:
        raise NoSolverProfile(name, f"no solver {solver!r}", sorted(PROFILES))
    if route not in found.routes:
        raise NoSolverProfile(name, f"{solver!r} has no {route} route (it has {', '.join(found.routes)})",
                              sorted(PROFILES))
    return found, route


def profile(name: str) -> SolverProfile:
    """The profile of the backend ``name`` (see :func:`resolve`; raises :class:`NoSolverProfile`)."""
    return resolve(name)[0]


def find(name: str | None) -> tuple[SolverProfile, str] | None:
    """:func:`resolve`, or None for a name without a profile (a plug-in, a solver new to qpsolvers)."""
    if not name:
        return None
    try:
        return resolve(name)
    except NoSolverProfile:
        return None


def keywords(name: str, settings: SolverSettings) -> dict[str, Any]:
    """The keywords of the backend ``name`` for ``settings`` (only ``options`` for a name without a profile)."""
    found = find(name)
    if found is None:
        return dict(settings.options)
    prof, route = found
    return prof.keywords_on(route, settings)


def preferred_formulation(name: str, fallback: str = "sparse") -> str:
    """The formulation ``formulation="auto"`` gives the backend ``name`` (``fallback`` without a profile)."""
    found = find(name)
    return fallback if found is None else found[0].preferred_on(found[1])


def poor_formulations(name: str) -> dict[str, str]:
    """Formulation -> reason, for the backend ``name`` (empty without a profile)."""
    found = find(name)
    return {} if found is None else found[0].poor_on(found[1])
