"""The solver profiles (mpcarm.solvers.profiles) against the backends and the real solvers.

Every backend name :func:`available` lists resolves to one profile; the backends use its
formulations and settings; its keyword maps name keywords the real solvers have (asked of the
solver's own settings object, or of the solver call, which rejects unknown keywords), and the
iteration limit they map reaches the solver. The QPs are small with a solution known in closed
form, so the truth is independent of every backend.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.sparse as sp

from mpcarm.exceptions import NoSolverProfile, ParameterError, SolverNotFound
from mpcarm.qp.qp import QP
from mpcarm.solvers import SolverSettings, Status, available, get_backend, profiles

BUILT_IN = [n for n in available() if n in ("qr", "lqr", "osqp", "clarabel", "daqp")
            or n.startswith(("qpsolvers", "cvxpy"))]
SOLVERS = [n for n in BUILT_IN if n not in ("qr", "lqr")]  # "qr" and "lqr" solve the unconstrained problem only


def _route_and_solver(name: str) -> tuple[str, str | None]:
    """What the name says, read from its form here (None: CVXPY's choice)."""
    if ":" in name:
        family, sub = name.split(":")
        return family, sub.lower()
    return ("cvxpy", None) if name == "cvxpy" else ("native", name)


def _cvxpy_choice() -> str:
    from mpcarm.solvers import cvxpy_

    picked = cvxpy_._default_qp_solver()  # CVXPY's own rule for a QP of the backend's form
    assert picked is not None
    return picked.lower()


# -- a QP with a closed-form solution ----------------------------------------------------------
# min x1^2 + x2^2/2 - 2 x1 - 3 x2  s.t.  x1 + x2 = 1,  x1 <= 0.8,  -1 <= x2 <= 0.9.
# Without the bound on x2 the optimum is (0, 1); with it, x2 = 0.9 is active: x = (0.1, 0.9),
# with y = (1.8, 0, 0.3) in OSQP's convention (P x + q + A'y = 0, y > 0 at an upper bound).
X_STAR = np.array([0.1, 0.9])
Y_STAR = np.array([1.8, 0.0, 0.3])


def _tiny(formulation: str) -> QP:
    P = sp.csc_matrix(np.diag([2.0, 1.0]))
    A = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    return QP(P=P, q=np.array([-2.0, -3.0]), A=A, l=np.array([1.0, -np.inf, -1.0]), u=np.array([1.0, 0.8, 0.9]),
              formulation=formulation, u_slice=slice(0, 2), s_slice=slice(2, 2))


def test_the_closed_form_solution_is_one():
    qp = _tiny("condensed")
    res = qp.residuals(X_STAR, Y_STAR)
    assert max(res["primal"], res["dual"], res["complementarity"]) < 1e-14


# -- resolution --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILT_IN)
def test_every_backend_name_resolves_to_one_profile(name):
    prof, route = profiles.resolve(name)
    family, solver = _route_and_solver(name)
    assert route == family
    assert prof.name == (solver if solver is not None else _cvxpy_choice())
    assert [p for p in profiles.PROFILES.values() if p.name == prof.name] == [prof]
    assert profiles.PROFILES[prof.name] is prof
    assert route in prof.routes


def test_names_resolve_by_form_not_by_substring():
    osqp = profiles.PROFILES["osqp"]
    for name in ("osqp", "qpsolvers:osqp", "cvxpy:OSQP", "cvxpy:osqp", "cvxpy", "OSQP"):
        assert profiles.profile(name) is osqp, name
    assert profiles.resolve("cvxpy")[1] == profiles.resolve("cvxpy:OSQP")[1] == "cvxpy"
    # names that only contain a solver's name are no profile (substring matching took them for OSQP)
    for name in ("myosqp", "osqp2", "qpsolvers:osqp_gpu", "cvxpy:CLARABEL_GPU"):
        with pytest.raises(NoSolverProfile):
            profiles.profile(name)
        assert profiles.find(name) is None


@pytest.mark.parametrize("name, what", [
    ("nosuchsolver", "no solver 'nosuchsolver'"),
    ("qpsolvers:", "missing after the colon"),
    ("acados:osqp", "'acados' is not a route"),
    ("highs", "no native route"),  # HiGHS is reached through qpsolvers and CVXPY only
    ("cvxpy:QUADPROG", "no cvxpy route"),
])
def test_an_unknown_name_raises_a_clear_error(name, what):
    with pytest.raises(NoSolverProfile, match=re.escape(what)) as info:
        profiles.profile(name)
    err = info.value
    assert isinstance(err, SolverNotFound) and isinstance(err, LookupError)
    assert err.solver == name and repr(name) in str(err)
    assert "osqp" in err.available and "mpcarm/solvers/profiles.py" in str(err)


def test_a_profile_with_an_unknown_route_is_refused():
    with pytest.raises(ParameterError, match="unknown routes"):
        profiles.SolverProfile(name="mysolver", routes={"julia": profiles.Route()})


def test_settings_of_a_name_without_profile_are_the_generic_ones():
    # plug-ins have no profile; their settings are the generic ones, whatever their name contains
    for name in (None, "", "mytest", "myosqp"):
        assert SolverSettings.default(name) == SolverSettings()
        assert SolverSettings.tight(name) == SolverSettings.tight()
    assert SolverSettings.default("myosqp") != SolverSettings.default("osqp")


# -- the backends use their profile ------------------------------------------------------------
@pytest.mark.parametrize("name", BUILT_IN)
def test_backends_take_formulations_and_settings_from_their_profile(name):
    prof, route = profiles.resolve(name)
    be = get_backend(name)
    assert be.settings == SolverSettings.default(name)
    t = prof.default
    assert (be.settings.eps_abs, be.settings.eps_rel, be.settings.max_iter) == (t.eps_abs, t.eps_rel, t.max_iter)
    t = prof.tight_on(route)
    tight = SolverSettings.tight(name)
    assert (tight.eps_abs, tight.eps_rel, tight.max_iter) == (t.eps_abs, t.eps_rel, t.max_iter)
    assert be.preferred_formulation == prof.preferred_on(route)
    assert be.poor_formulations == prof.poor_on(route)
    assert be.preferred_formulation not in be.poor_formulations  # "auto" never picks a known failure


def test_poor_formulations_are_the_solvers_on_every_route():
    by_solver: dict[str, list[str]] = {}
    for name in BUILT_IN:
        by_solver.setdefault(profiles.profile(name).name, []).append(name)
    several = {s: names for s, names in by_solver.items() if len(names) > 1}
    assert {"osqp", "highs"} <= set(several)  # the solvers with a known failure, reached by several routes
    for solver, names in several.items():
        prof = profiles.PROFILES[solver]
        for name in names:
            poor = get_backend(name).poor_formulations
            assert {f: poor[f] for f in prof.poor_formulations} == dict(prof.poor_formulations), name
            # anything else is a failure of that route only, declared there
            own = prof.route(profiles.resolve(name)[1]).poor_formulations
            assert set(poor) - set(prof.poor_formulations) <= set(own), name


def test_reasons_state_facts_and_point_to_the_results():
    for prof in profiles.PROFILES.values():
        for route in (None, *prof.routes):
            reasons = prof.poor_formulations if route is None else prof.route(route).poor_formulations
            for formulation, reason in reasons.items():
                assert formulation in ("condensed", "sparse")
                assert "docs/results/" in reason, (prof.name, reason)
                # no measured figure: counts ("13 of 15"), percentages, times, horizons
                assert not re.search(r"\d+\s*(of|%|ms\b|s\b)|N\s*=\s*\d", reason), (prof.name, reason)


def test_default_settings_solve_and_tight_settings_are_tighter():
    for name in SOLVERS:
        prof, route = profiles.resolve(name)
        assert prof.tight_on(route).eps_abs < prof.default.eps_abs
        assert prof.tight_on(route).max_iter >= prof.default.max_iter
        for settings, tol in ((SolverSettings.default(name), 1e-3), (SolverSettings.tight(name), 1e-6)):
            be = get_backend(name, settings)
            qp = _tiny(be.preferred_formulation)
            be.setup(qp)
            sol = be.solve()
            assert sol.status.ok, (name, sol.status)
            assert np.max(np.abs(sol.x - X_STAR)) <= tol, (name, sol.x)


# -- the keyword maps against the real solvers ---------------------------------------------------
def _osqp_accepts(key: str, value) -> bool:
    import osqp

    qp = _tiny("sparse")
    try:
        osqp.OSQP().setup(qp.P, qp.q, qp.A, np.maximum(qp.l, -1e30), qp.u, **{"verbose": False, key: value})
    except ValueError:  # "Unrecognized settings [...]"
        return False
    return True


def _daqp_accepts(key: str, value) -> bool:
    import daqp

    H = np.diag([2.0, 1.0])
    try:
        daqp.solve(H, np.array([-2.0, -3.0]), np.array([[1.0, 1.0]]), np.array([1.0]), np.array([-1.0]),
                   np.zeros(1, dtype=np.intc), **{key: value})
    except TypeError:  # "solve() got an unexpected keyword argument"
        return False
    return True


def _scs_accepts(key: str, value) -> bool:
    import scs

    data = {"P": sp.csc_matrix(np.eye(1)), "A": sp.csc_matrix(np.ones((1, 1))), "b": np.ones(1), "c": np.zeros(1)}
    try:
        scs.SCS(data, {"l": 1}, verbose=False, **{key: value})
    except TypeError:  # "'...' is an invalid keyword argument for this function"
        return False
    return True


def _highs_accepts(key: str, value) -> bool:
    import highspy

    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    return h.setOptionValue(key, value) == highspy.HighsStatus.kOk


def _attribute_of(factory):
    def accepts(key: str, value) -> bool:
        return hasattr(factory(), key)
    return accepts


def _oracles() -> dict:
    def clarabel_settings():
        import clarabel
        return clarabel.DefaultSettings()

    def piqp_settings():
        import piqp
        return piqp.SparseSolver().settings

    def proxqp_settings():
        import proxsuite
        return proxsuite.proxqp.dense.QP(2, 1, 2).settings

    return {"osqp": _osqp_accepts, "daqp": _daqp_accepts, "scs": _scs_accepts, "highs": _highs_accepts,
            "clarabel": _attribute_of(clarabel_settings), "piqp": _attribute_of(piqp_settings),
            "proxqp": _attribute_of(proxqp_settings)}


# every mapped keyword takes a value: tolerances below 1e-7 (OSQP's high-accuracy keywords), a time limit
ALL_KEYWORDS = SolverSettings(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, time_limit=5.0)


@pytest.mark.parametrize("name", SOLVERS)
def test_keyword_maps_name_keywords_of_the_real_solver(name):
    prof, route = profiles.resolve(name)
    r = prof.route(route)
    kwargs = prof.keywords_on(route, ALL_KEYWORDS)
    assert set(kwargs) == set(r.keywords) | set(r.fixed)  # nothing left out by ALL_KEYWORDS
    if not kwargs:
        return  # quadprog: no keyword to check
    accepts = _oracles().get(prof.name)
    if accepts is None:
        pytest.skip(f"no check of {prof.name}'s own keywords in this test")
    refused = [k for k, v in kwargs.items() if not accepts(k, v)]
    assert not refused, (name, refused)
    if route == "cvxpy":  # CVXPY drops what its interface does not list, where it lists
        from cvxpy.reductions.solvers import defines

        solver = {**defines.SOLVER_MAP_QP, **defines.SOLVER_MAP_CONIC}[prof.name.upper()]
        allowed = getattr(solver, "ALLOWED_SOLVER_OPTS", None)
        if allowed is not None:
            assert set(kwargs) <= set(allowed), (name, set(kwargs) - set(allowed))
    # and the route passes them all to the solver, which then solves the QP
    be = get_backend(name, ALL_KEYWORDS)
    be.setup(_tiny(be.preferred_formulation))
    sol = be.solve()
    assert sol.status.ok, (name, sol.status, sol.raw)
    assert np.max(np.abs(sol.x - X_STAR)) <= 1e-6, (name, sol.x)


def test_daqp_native_keywords_are_accepted_by_daqp_and_reach_the_backend():
    # daqp.solve raises TypeError on an unknown keyword: each native keyword solves a small QP whose
    # optimum is known (x = [0.5, 1]: the bound on x0 active), and the daqp backend uses this map.
    daqp = pytest.importorskip("daqp")
    H, f, A = np.eye(2), np.array([-1.0, -1.0]), np.eye(2)
    upper, lower = np.array([0.5, 2.0]), np.array([-5.0, -20.0])
    for settings in (SolverSettings(), ALL_KEYWORDS, SolverSettings(options={"cycle_tol": 5})):
        kw = profiles.profile("daqp").keywords_on("native", settings)
        x, _, flag, _ = daqp.solve(H, f, A, upper, lower, **kw)
        assert flag == 1 and np.allclose(x, [0.5, 1.0], atol=1e-9), (kw, x, flag)
        assert get_backend("daqp", settings)._daqp_kwargs() == kw


def _needs_iterations() -> QP:
    """A QP no solver here finishes in one iteration (six variables, several active bounds)."""
    rng = np.random.default_rng(0)
    n = 6
    M = rng.standard_normal((n, n))
    P = M @ M.T + np.eye(n)
    A = np.vstack([np.ones((1, n)), np.eye(n)])
    bound = np.full(n, 0.3)
    return QP(P=sp.csc_matrix(np.triu(P)), q=5 * rng.standard_normal(n), A=sp.csc_matrix(A),
              l=np.concatenate([[1.0], -bound]), u=np.concatenate([[1.0], bound]), formulation="condensed",
              u_slice=slice(0, n), s_slice=slice(n, n))


@pytest.mark.parametrize("name", SOLVERS)
def test_the_mapped_iteration_limit_reaches_the_solver(name):
    prof, route = profiles.resolve(name)
    one, many = SolverSettings(max_iter=1), SolverSettings(max_iter=100000)
    iteration_keys = [k for k in prof.keywords_on(route, one)
                      if prof.keywords_on(route, one)[k] != prof.keywords_on(route, many).get(k)]
    qp = _needs_iterations()
    if not iteration_keys:  # quadprog: exact, no limit
        assert prof.name == "quadprog"
        return
    be = get_backend(name, many)
    be.setup(qp)
    assert be.solve().status is Status.SOLVED, name
    be = get_backend(name, one)
    be.setup(qp)
    assert be.solve().status is not Status.SOLVED, (name, iteration_keys)
