"""The qpsolvers and CVXPY backend families against Clarabel on real QPs of the arm MPC.

Every ``"qpsolvers:<name>"`` and ``"cvxpy[:<SOLVER>]"`` name that :func:`available` lists is
checked on the condensed and the sparse formulation of two QPs, built below from the arm's
dynamics at two fixed states (``_step``, ``_builder``, the fixture ``qps``): one with active
torque limits, one with no active limit. The reference is Clarabel (``SolverSettings.tight()``)
on the *condensed* QP of the same step: U and J do not depend on the formulation, and the
condensed QP is the better conditioned of the two (on the sparse one every accurate solver
still agrees with it to ~1e-7).

Known, formulation-specific limitations are listed in ``LIMITATIONS`` with the reason; each
is an explicit xfail. (quadprog, which needs a definite Hessian, gets the sparse formulation's
singular one augmented by its equality rows: ``test_definite_only_solvers_get_the_augmented_hessian``.)
The main solvers (``MAIN``) are never skipped on their own formulation.
"""

from __future__ import annotations

import numpy as np
import pytest
from qp_support import QPBuilder, StepModel

from mpcarm import Arm
from mpcarm.control import _kernel
from mpcarm.control.constraints import LimitSettings
from mpcarm.qp import QP
from mpcarm.solvers import SolverSettings, Status, available, get_backend

FAMILY = [n for n in available() if n.startswith("qpsolvers:") or n.startswith("cvxpy")]
MAIN = ("qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp", "qpsolvers:quadprog", "qpsolvers:highs", "cvxpy")
FORMULATIONS = ("condensed", "sparse")
CASES = ("active", "inactive")

# (backend, formulation) -> (kind, reason). "xfail": a solver bug or limitation, run and expected
# to fail; "xfail_norun": the same, too slow to run.
LIMITATIONS: dict[tuple[str, str], tuple[str, str]] = {
    ("qpsolvers:highs", "sparse"): (
        "xfail", "HiGHS 1.16's QP solver stops with 'Solve error' on the sparse formulation (equality rows left "
        "violated by ~3e-5); "
        "it solves the condensed one, its preferred formulation"),
    ("cvxpy:HIGHS", "sparse"): (
        "xfail", "HiGHS 1.16's QP solver stops with 'Solve error' on the sparse formulation (as through "
        "qpsolvers); it solves the condensed one, its preferred formulation"),
}


# Settings of the cross-checks: SolverSettings.tight(name) (1e-10; 1e-12 for the interior-point
# and proximal solvers; 1e-8 with polishing for OSQP, first order).
def _settings(name: str) -> SolverSettings:
    return SolverSettings.tight(name)


# -- QPs of the arm MPC: one controller step at a fixed state, built as MPC.step builds it --
NH = 10
TS = 0.01


def _limits(case: str) -> LimitSettings:
    arm = Arm.default()
    if case == "active":  # torque limit of joint 2 at 30 N m: active over the horizon
        lim = LimitSettings(du_max=np.full(5, 50.0), qd_max=np.full(5, 0.2),
                            tau_max=np.array([216, 30, 81.5, 20.7, 15.0]))
    else:  # the arm's own limits and a small move: nothing active
        lim = LimitSettings(du_max=np.full(5, 50.0))
    return lim.resolved(arm.params)


def _step(x: np.ndarray, shift: float) -> StepModel:
    arm = Arm.default()
    w = np.tile(x[:5] + shift, (NH, 1))
    M, N, g = arm.dynamics(x[:5], x[5:])
    K = -np.linalg.solve(M, N)
    E, p1, p2 = _kernel.zoh_blocks(K, TS)
    return StepModel(x, w, M, g, E, p1, p2, u_prev=np.zeros(5))


X0 = np.concatenate([[0.1, -0.5, 1.2, 0.3, 0.0], [0.1] * 5])
X1 = np.concatenate([[0.12, -0.48, 1.19, 0.31, 0.01], [0.12, 0.08, 0.1, 0.11, 0.09]])
SHIFT = {"active": 0.05, "inactive": 0.01}


def _builder(form: str, case: str) -> QPBuilder:
    return QPBuilder(form, NH, np.ones(5), np.full(5, 0.01), _limits(case), Ts=TS)


@pytest.fixture(scope="module")
def qps() -> dict[tuple[str, str, int], QP]:
    """(formulation, case, step) -> QP; steps 0 and 1 come from one builder (same pattern)."""
    out = {}
    for form in FORMULATIONS:
        for case in CASES:
            b = _builder(form, case)
            out[(form, case, 0)] = b.update(_step(X0, SHIFT[case])).copy()
            out[(form, case, 1)] = b.update(_step(X1, SHIFT[case] * 1.2)).copy()
    return out


@pytest.fixture(scope="module")
def references(qps) -> dict[tuple[str, int], tuple[np.ndarray, float]]:
    """(case, step) -> (U, J) of Clarabel (tight) on the condensed QP."""
    out = {}
    for case in CASES:
        for step in (0, 1):
            qp = qps[("condensed", case, step)]
            be = get_backend("clarabel", SolverSettings.tight())
            be.setup(qp)
            sol = be.solve()
            assert sol.status == Status.SOLVED
            out[(case, step)] = (qp.inputs(sol.x), qp.objective(sol.x))
    return out


def _limit_rows_active(qp: QP, y: np.ndarray) -> int:
    """Number of active rows among the limits (excluding the equalities and the slacks' s >= 0)."""
    ns = qp.s_slice.stop - qp.s_slice.start
    limit_rows = (qp.l != qp.u) & (np.arange(qp.m) < qp.m - ns)
    return int(np.sum(limit_rows & (np.abs(y) > 1e-7)))


def test_cases_are_what_they_claim(qps):
    for form in FORMULATIONS:
        for case in CASES:
            qp = qps[(form, case, 0)]
            be = get_backend("clarabel", SolverSettings.tight())
            be.setup(qp)
            sol = be.solve()
            active = _limit_rows_active(qp, sol.y)
            assert (active > 0) == (case == "active"), (form, case, active)


def test_main_solvers_are_listed():
    missing = [n for n in MAIN if n not in FAMILY]
    assert not missing, f"main backends not installed: {missing}"


# -- agreement with Clarabel and KKT --------------------------------------------------------
def _check(qp: QP, sol, U_ref: np.ndarray, J_ref: float, what: tuple) -> None:
    assert sol.status.ok, (*what, sol.status)
    assert sol.x is not None and sol.x.shape == (qp.n,)
    U = qp.inputs(sol.x)
    err = np.max(np.abs(U - U_ref)) / max(np.max(np.abs(U_ref)), 1e-12)
    assert err <= 1e-5, (*what, "U", err)
    J = qp.objective(sol.x)
    assert abs(J - J_ref) <= 1e-5 * abs(J_ref), (*what, "J", J, J_ref)
    assert sol.obj == pytest.approx(0.5 * sol.x @ (qp.P_full() @ sol.x) + qp.q @ sol.x, rel=1e-9, abs=1e-12)
    if sol.y is not None:
        assert sol.y.shape == (qp.m,)
        res = qp.residuals(sol.x, sol.y)
        qmax = np.max(np.abs(qp.q))
        assert res["primal"] <= 1e-6, (*what, res)
        assert res["dual"] <= 1e-5 * qmax, (*what, res)
        assert res["complementarity"] <= 1e-5 * (1 + qmax), (*what, res)
        assert res["dual_sign"] <= 1e-6 * (1 + qmax), (*what, res)
    else:
        Az = qp.A @ sol.x
        assert np.max(np.maximum(qp.l - Az, 0) + np.maximum(Az - qp.u, 0)) <= 1e-6


def _params():
    out = []
    for name in FAMILY:
        for form in FORMULATIONS:
            marks = []
            lim = LIMITATIONS.get((name, form))
            if lim is not None and lim[0] == "xfail":
                marks.append(pytest.mark.xfail(reason=lim[1], strict=False))
            elif lim is not None and lim[0] == "xfail_norun":
                marks.append(pytest.mark.xfail(reason=lim[1], run=False))
            out.append(pytest.param(name, form, marks=marks, id=f"{name}-{form}"))
    return out


@pytest.mark.parametrize(("backend", "form"), _params())
def test_agrees_with_clarabel_and_satisfies_kkt(qps, references, backend, form):
    for case in CASES:
        qp = qps[(form, case, 0)]
        be = get_backend(backend, _settings(backend))
        be.setup(qp)
        sol = be.solve()
        _check(qp, sol, *references[(case, 0)], what=(backend, form, case))


@pytest.mark.parametrize(("backend", "form"), _params())
def test_update_then_solve_equals_fresh_setup(qps, references, backend, form):
    qp0, qp1 = qps[(form, "active", 0)], qps[(form, "active", 1)]
    be = get_backend(backend, _settings(backend))
    be.setup(qp0)
    be.solve()
    be.update(qp1)
    updated = be.solve()
    fresh_be = get_backend(backend, _settings(backend))
    fresh_be.setup(qp1)
    fresh = fresh_be.solve()
    assert updated.status.ok and fresh.status.ok, (updated.status, fresh.status)
    U, Uf = qp1.inputs(updated.x), qp1.inputs(fresh.x)
    assert np.max(np.abs(U - Uf)) <= 1e-6 * np.max(np.abs(Uf)), backend
    assert qp1.objective(updated.x) == pytest.approx(qp1.objective(fresh.x), rel=1e-6)
    J_ref = references[("active", 1)][1]
    assert qp1.objective(updated.x) == pytest.approx(J_ref, rel=1e-5)
    if updated.y is not None:
        res = qp1.residuals(updated.x, updated.y)
        assert res["primal"] <= 1e-6 and res["dual"] <= 1e-5 * np.max(np.abs(qp1.q)), (backend, form, res)


@pytest.mark.parametrize("backend", FAMILY)
def test_warm_start_keeps_the_solution(qps, references, backend):
    """Warm-starting from the solution (or being ignored) gives the same answer."""
    qp = qps[("condensed", "active", 0)]
    be = get_backend(backend, _settings(backend))
    be.setup(qp)
    first = be.solve()
    be.warm_start(first.x, first.y)
    again = be.solve()
    _check(qp, again, *references[("active", 0)], what=(backend, "warm"))


def test_definite_only_solvers_get_the_augmented_hessian(qps):
    """quadprog on the sparse formulation (singular P): solved with P + rho A_eq'A_eq.

    The added term vanishes on the feasible set: the solution satisfies the KKT conditions of
    the QP as given (its own P and q), multipliers included.
    """
    from mpcarm.solvers import qpsolvers_

    assert "quadprog" in qpsolvers_.DEFINITE_ONLY
    for case in CASES:
        qp = qps[("sparse", case, 0)]
        P = qp.P_full().toarray()
        assert np.min(np.linalg.eigvalsh(P)) < 1e-12  # singular: quadprog could not factor it
        be = get_backend("qpsolvers:quadprog", _settings("qpsolvers:quadprog"))
        be.setup(qp)
        sol = be.solve()
        assert sol.status.ok
        res = qp.residuals(sol.x, sol.y)
        scale = 1 + np.max(np.abs(qp.q))
        assert res["primal"] <= 1e-9 and res["dual"] <= 1e-8 * scale and res["complementarity"] <= 1e-8 * scale
        assert sol.obj == pytest.approx(0.5 * sol.x @ P @ sol.x + qp.q @ sol.x, rel=1e-12, abs=1e-12)


# -- preferred formulations, names, statuses ------------------------------------------------
def test_names_and_preferred_formulations(qps):
    from mpcarm.solvers import profiles

    expected = {"qpsolvers:daqp": "condensed", "qpsolvers:quadprog": "condensed", "qpsolvers:proxqp": "condensed",
                "qpsolvers:highs": "condensed", "qpsolvers:piqp": "sparse", "qpsolvers:osqp": "sparse",
                "qpsolvers:clarabel": "sparse", "qpsolvers:scs": "sparse", "cvxpy:OSQP": "sparse",
                "cvxpy:PROXQP": "sparse", "cvxpy:CLARABEL": "sparse", "cvxpy:DAQP": "condensed",
                "cvxpy:HIGHS": "condensed", "cvxpy:PIQP": "sparse", "cvxpy:SCS": "sparse"}
    for name, form in expected.items():
        if name not in FAMILY:
            continue
        be = get_backend(name)
        assert be.name == name
        assert be.preferred_formulation == form, name
    for name in FAMILY:
        if name.startswith("cvxpy:"):
            assert get_backend(name).preferred_formulation == profiles.profile(name).preferred_on("cvxpy"), name
    # "cvxpy": the formulation of the solver CVXPY picks for these QPs
    be = get_backend("cvxpy")
    be.setup(qps[("sparse", "active", 0)])
    sol = be.solve()
    assert sol.status.ok
    picked = be.problem.solver_stats.solver_name
    assert be.preferred_formulation == get_backend(f"cvxpy:{picked}").preferred_formulation, picked


def _infeasible_qp() -> QP:
    import scipy.sparse as sp

    P = sp.csc_matrix(np.eye(2))
    A = sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    return QP(P=P, q=np.array([1.0, -1.0]), A=A, l=np.array([-np.inf, 1.0, 0.5]), u=np.array([-1.0, np.inf, 0.5]),
              formulation="condensed", u_slice=slice(0, 2), s_slice=slice(2, 2))


@pytest.mark.parametrize("backend", FAMILY)
def test_infeasible_qp_is_not_reported_solved(backend):
    be = get_backend(backend)
    be.setup(_infeasible_qp())
    sol = be.solve()
    assert not sol.status.ok, (backend, sol.status)
    assert sol.status in (Status.PRIMAL_INFEASIBLE, Status.ERROR, Status.NUMERICAL_ERROR, Status.MAX_ITER,
                          Status.DUAL_INFEASIBLE), sol.status


# qpsolvers keeps no status of daqp, highs and quadprog (only "found"): ERROR is all they can say.
NO_STATUS = ("qpsolvers:daqp", "qpsolvers:highs", "qpsolvers:quadprog")


@pytest.mark.parametrize("backend", [n for n in FAMILY if n not in NO_STATUS])
def test_infeasibility_is_recognised_where_the_solver_says_so(backend):
    be = get_backend(backend)
    be.setup(_infeasible_qp())
    assert be.solve().status == Status.PRIMAL_INFEASIBLE


# -- the settings tables ----------------------------------------------------------------------
def test_qpsolvers_keyword_table():
    from mpcarm.solvers import qpsolvers_

    tight = SolverSettings.tight()
    kw = qpsolvers_.solver_keywords("daqp", tight)
    assert kw == {"primal_tol": 1e-10, "dual_tol": 1e-10, "iter_limit": 200000}
    kw = qpsolvers_.solver_keywords("scs", SolverSettings(time_limit=0.5))
    assert kw["max_iters"] == 10000 and kw["time_limit_secs"] == 0.5 and kw["eps_abs"] == 1e-6
    assert qpsolvers_.solver_keywords("quadprog", tight) == {}
    assert qpsolvers_.solver_keywords("not-in-table", tight) == {}
    assert qpsolvers_.solver_keywords("osqp", SolverSettings(options={"eps_abs": 1e-3, "polishing": True})) == {
        "eps_abs": 1e-3, "eps_rel": 1e-6, "max_iter": 10000, "polishing": True}
    assert qpsolvers_.solver_keywords("proxqp", tight)["check_duality_gap"] is True
    kw = qpsolvers_.solver_keywords("osqp", SolverSettings.tight("qpsolvers:osqp"))
    assert kw["eps_abs"] == 1e-8 and kw["sigma"] == 1e-9 and kw["delta"] == 1e-10 and kw["polishing"] is True
    assert qpsolvers_.installed() == sorted(qpsolvers_.installed())


def test_cvxpy_keyword_table_and_dpp(qps):
    from mpcarm.solvers import cvxpy_

    tight = SolverSettings.tight()
    # below 1e-7, OSQP's high-accuracy settings come with the tolerances (mpcarm.solvers.profiles.osqp_sigma)
    assert cvxpy_.solver_keywords("OSQP", tight) == {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200000,
                                                     "sigma": 1e-9, "delta": 1e-10, "polish_refine_iter": 30}
    assert cvxpy_.solver_keywords("OSQP", SolverSettings()) == {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 10000}
    assert cvxpy_.solver_keywords(None, tight) == {}
    assert "SCIPY" not in cvxpy_.installed()  # an LP interface: no QP
    qp0, qp1 = qps[("condensed", "active", 0)], qps[("condensed", "active", 1)]
    be = get_backend("cvxpy", tight)
    be.setup(qp0)
    problem = be.problem
    assert problem.is_dpp(quad_form_dpp="qp") and not problem.is_dpp()  # quad_form(z, P): DPP for QP solvers
    be.solve()
    be.update(qp1)
    assert be.problem is problem  # same pattern: parameters assigned, nothing rebuilt


def test_cvxpy_rebuilds_when_the_finite_bounds_change(qps, references):
    """The first rate-limit rows lose their bounds (no previous move): a new problem, same answer."""
    qp0 = qps[("condensed", "active", 0)]
    be = get_backend("cvxpy", SolverSettings.tight())
    be.setup(qp0)
    problem = be.problem
    be.solve()
    qp_free = qp0.copy()
    free = np.flatnonzero(np.isfinite(qp_free.u) & (qp_free.l != qp_free.u))[:3]
    qp_free.l[free], qp_free.u[free] = -np.inf, np.inf
    be.update(qp_free)
    assert be.problem is not problem
    sol = be.solve()
    ref = get_backend("clarabel", SolverSettings.tight())
    ref.setup(qp_free)
    ref_sol = ref.solve()
    _check(qp_free, sol, qp_free.inputs(ref_sol.x), qp_free.objective(ref_sol.x), what=("cvxpy", "rebuilt"))


def test_cvxpy_parameters_have_the_qps_sparsity_pattern(qps):
    """A as sparse parameters (the stored entries, explicit zeros included); a diagonal P as a vector."""
    for form in FORMULATIONS:
        qp = qps[(form, "active", 0)]
        be = get_backend("cvxpy:CLARABEL", SolverSettings.tight())
        be.setup(qp)
        entries = {p.name(): len(p.sparse_idx[0]) for p in be.problem.parameters() if p.sparse_idx is not None}
        A = qp.A.tocsr()
        eq, up, lo, _ = qp.row_split()  # a row bounded on both sides is in up and in lo
        assert sum(entries.values()) == sum(A[rows].nnz for rows in (eq, up, lo))  # its stored entries
        assert qp.A.nnz < qp.A.shape[0] * qp.A.shape[1]
        P_params = [p for p in be.problem.parameters() if p.name().startswith("P")]
        assert len(P_params) == 1
        diagonal = form == "sparse"  # the sparse formulation's P is diagonal
        assert P_params[0].shape == ((qp.n,) if diagonal else (qp.n, qp.n)), form
        assert be.problem.is_dpp(quad_form_dpp="qp")


def test_cvxpy_rebuilds_when_the_pattern_changes(qps, references):
    """A stored entry fewer in A (its smallest, ~1e-16): a new problem (the patterns are fixed), the same answer."""
    import scipy.sparse as sp

    qp0 = qps[("condensed", "active", 0)]
    be = get_backend("cvxpy:CLARABEL", SolverSettings.tight())
    be.setup(qp0)
    problem = be.problem
    qp_less = qp0.copy()
    A = sp.csc_matrix(qp0.A, copy=True)
    smallest = np.argmin(np.abs(A.data))
    assert abs(A.data[smallest]) < 1e-12
    A.data[smallest] = 0.0
    A.eliminate_zeros()
    qp_less.A = A
    be.update(qp_less)
    assert be.problem is not problem
    _check(qp_less, be.solve(), *references[("active", 0)], what=("cvxpy", "new pattern"))


@pytest.mark.parametrize("backend", FAMILY)
def test_update_then_warm_started_solve_equals_fresh_setup(qps, backend):
    """The closed loop's sequence (update, warm start from the previous solution, solve) on new data.

    Catches warm-start paths that fail only when the data changed (CVXPY's ProxQP update:
    ``cvxpy_.NO_WARM_START``).
    """
    form = "condensed"
    qp0, qp1 = qps[(form, "active", 0)], qps[(form, "active", 1)]
    be = get_backend(backend, _settings(backend))
    be.setup(qp0)
    first = be.solve()
    be.update(qp1)
    be.warm_start(first.x, first.y)
    updated = be.solve()
    fresh = get_backend(backend, _settings(backend))
    fresh.setup(qp1)
    ref = fresh.solve()
    assert updated.status.ok and ref.status.ok, (backend, updated.status, updated.raw if not updated.status.ok else "")
    U, Uf = qp1.inputs(updated.x), qp1.inputs(ref.x)
    assert np.max(np.abs(U - Uf)) <= 1e-5 * np.max(np.abs(Uf)), backend


def test_qpsolvers_status_strings():
    import qpsolvers

    from mpcarm.solvers.qpsolvers_ import QpsolversBackend

    be = QpsolversBackend("scs")
    be.setup(_infeasible_qp())
    x = np.zeros(2)

    def status(found: bool, extras: dict, x: np.ndarray | None = None) -> Status:
        res = qpsolvers.Solution(be.problem)
        res.found, res.extras = found, extras
        return be._status(res, x, x is not None)

    assert status(True, {}, x) == Status.SOLVED
    assert status(False, {}) == Status.ERROR
    assert status(False, {"status": "infeasible_inaccurate"}) == Status.PRIMAL_INFEASIBLE
    assert status(False, {"status": "unbounded"}) == Status.DUAL_INFEASIBLE
    assert status(False, {"status": "solved_inaccurate"}, x) == Status.SOLVED_INACCURATE
    assert status(False, {"status": "solved_inaccurate"}) == Status.ERROR  # no usable x
    assert status(False, {"status": "AlmostPrimalInfeasible"}) == Status.PRIMAL_INFEASIBLE
    assert status(False, {"status": "MaxIterations"}, x) == Status.MAX_ITER
    # ProxQP's "closest primal feasible" solution is ours only if it satisfies our constraints
    assert status(False, {"status": "PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE"}, x) == Status.PRIMAL_INFEASIBLE
