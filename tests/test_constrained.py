"""Constrained MPC (issue 4): formulations, backends, KKT, warm start, closed loop with limits."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from qp_support import QPBuilder, StepModel

from mpcarm import Arm
from mpcarm.control import _kernel
from mpcarm.control.constraints import LimitSettings
from mpcarm.control.mpc import MPC
from mpcarm.exceptions import FormulationWarning, ParameterError
from mpcarm.problem import load_problem
from mpcarm.qp import QP
from mpcarm.qp import _kernel as qp_kernel
from mpcarm.simulation import simulate
from mpcarm.solvers import SolverSettings, available, get_backend
from solvers_bench.grid import truncate

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
CONSTRAINED = [b for b in available() if b not in ("qr", "lqr")]  # the unconstrained ones out
# Backends cross-checked here on QPs captured from closed-loop runs (the families' other members
# are checked on constructed QPs in test_backends_family.py, cvxpy's compile being slow).
CROSS = ["osqp", "clarabel", "daqp", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp", "qpsolvers:quadprog",
         "qpsolvers:highs", "cvxpy:DAQP", "cvxpy:PIQP", "cvxpy:PROXQP", "cvxpy:OSQP"]
# Agreement with DAQP reached at tight tolerances (SolverSettings.tight(backend); measured:
# docs/constrained.md). The target is 1e-5 relative; pairs that do not reach it would be listed
# here with the reason. (Clarabel and PIQP on the sparse form needed 2e-3 and 2e-4 before the
# sparse states became deviations from the reference and their tolerances 1e-12.)
ACCURACY: dict[tuple[str, str], tuple[float, str]] = {}
OSQP_ROUTES = ["osqp", "cvxpy:OSQP", "cvxpy"]  # "cvxpy": CVXPY's own choice for a QP, OSQP
# Failed solves allowed on the 15 captured QPs of a backend's *other* formulation (on its preferred
# one: none), measured in docs/constrained.md, with the reason.
KNOWN_FAILURES: dict[tuple[str, str], tuple[int, str]] = {
    ("osqp", "condensed"): (1, "first order: 200 000 iterations are not enough for 1e-8 on one condensed QP"),
    ("cvxpy:OSQP", "condensed"): (2, "as osqp condensed"),
    ("cvxpy:PROXQP", "condensed"): (1, "ProxQP's infeasibility test, not adjustable through CVXPY"),
}
UNSUPPORTED = {
    ("qpsolvers:highs", "sparse"): (
        "HiGHS 1.16 stops with a solve error on the sparse formulation (equality rows left violated by ~3e-5)"),
}


def _tight(backend: str) -> SolverSettings:
    return SolverSettings.tight(backend)


def _active(qp: QP, z: np.ndarray) -> bool:
    Az = qp.A @ z
    ineq = qp.l != qp.u
    tol = 1e-7 * (1 + np.abs(Az))
    at_bound = (np.abs(Az - qp.u) < tol) | (np.abs(Az - qp.l) < tol)
    not_slack_row = np.arange(qp.m) < qp.m - (qp.s_slice.stop - qp.s_slice.start)
    return bool(np.any(ineq & at_bound & not_slack_row))


@pytest.fixture(scope="module")
def fast_move():
    # The stress case: the path law's reference asks for more than the limits allow, so that the
    # constraints bind (the file's default, the limit-aware law, keeps within them: test_limit_aware.py).
    p = load_problem(PROBLEMS / "limits_fast_move.toml")
    return replace(p, reference=replace(p.reference, time_law="path"))


def _capture(fast_move, terminal: str, paper: bool, every: int = 60, weights: dict | None = None) -> list:  # noqa: ANN001
    """The captured QPs; ``weights`` gets each run's terminal weight (SimulationResult.terminal)."""
    demo = load_problem(PROBLEMS / "paper_demo.toml")
    qps = []
    for problem in (fast_move, demo):
        if paper:  # the measured state, no disturbance estimate
            problem = replace(problem, estimator=None)
        for form in ("condensed", "sparse"):
            r = simulate(replace(problem, terminal=terminal), solver="qpsolvers:daqp", formulation=form, horizon=10,
                         capture_every=every)
            qps += [(problem.name, form, k, qp) for k, qp in r.qps]
            if weights is not None:
                weights[(problem.name, form)] = r.terminal
    return qps


@pytest.fixture(scope="module")
def captured(fast_move):
    """QPs of closed-loop runs: the fast move (limits active) and the paper demo (inactive).

    The paper's controller (``terminal="none"``, no estimator): the QPs these agreement figures
    were measured on; those of the defaults since issue #13 (terminal cost, disturbance
    estimate) have a test of their own below.
    """
    return _capture(fast_move, "none", paper=True)


@pytest.fixture(scope="module")
def captured_terminal(fast_move):
    """The same runs with the defaults: the terminal cost and the estimator.

    The fast move's ``du_max`` is far above what its reference asks: the controller takes the plain
    DARE weight (with zeros on the last move). The same run with the rate-aware weight forced
    (``terminal.RATE_MARGIN = inf``; what the controller takes under a tight rate limit) adds the
    QPs of that weight (docs/mpc.md, "Terminal cost").
    """
    from mpcarm.control import terminal

    weights: dict = {}
    qps = _capture(fast_move, "dare", paper=False, every=120, weights=weights)  # (half the QPs: the suite's time)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(terminal, "RATE_MARGIN", np.inf)
        for form in ("condensed", "sparse"):
            r = simulate(replace(fast_move, terminal="dare"), solver="qpsolvers:daqp", formulation=form, horizon=10,
                         capture_every=120)
            qps += [("limits_fast_move/rate-aware", form, k, qp) for k, qp in r.qps]
            weights[("limits_fast_move/rate-aware", form)] = r.terminal
    for form in ("condensed", "sparse"):  # both weights among the QPs
        assert weights[("limits_fast_move", form)] == "plain"
        assert weights[("limits_fast_move/rate-aware", form)] == "rate-aware"
    return qps


def reference_solution(qp: QP) -> np.ndarray:
    # DAQP (dual active set): exact once its active set is found, the most accurate here
    be = get_backend("qpsolvers:daqp", SolverSettings.tight())
    be.setup(qp)
    sol = be.solve()
    assert sol.status.ok
    return sol.x


def test_captured_qps_cover_active_and_inactive_limits(captured):
    flags = {(name, form): [] for name, form, _, _ in captured}
    for name, form, _, qp in captured:
        flags[(name, form)].append(_active(qp, reference_solution(qp)))
    assert any(flags[("limits_fast_move", "condensed")]) and any(flags[("limits_fast_move", "sparse")])
    assert not all(flags[("paper_demo", "condensed")])


def _agreement_failures(qps: list, backend: str, form: str, tol: float, duals: bool) -> int:
    """Solve the captured QPs of one formulation: assert agreement with DAQP (inputs to ``tol``, the
    objective) and primal feasibility (and, with ``duals``, the KKT conditions of the multipliers);
    return the number of failed solves (the closed loop would fall back)."""
    failures = 0
    for name, f, k, qp in qps:
        if f != form:
            continue
        z_ref = reference_solution(qp)
        be = get_backend(backend, _tight(backend))
        be.setup(qp)
        sol = be.solve()
        if not sol.status.ok:
            failures += 1
            continue
        U, U_ref = qp.inputs(sol.x), qp.inputs(z_ref)
        err = np.linalg.norm(U - U_ref) / max(np.linalg.norm(U_ref), 1.0)  # relative, floor 1 rad/s^2
        assert err <= tol, (backend, name, form, k, err)
        assert qp.objective(sol.x) == pytest.approx(qp.objective(z_ref), rel=10 * tol, abs=1e-8)
        res = qp.residuals(sol.x, sol.y if sol.y is not None else np.zeros(qp.m))
        assert res["primal"] <= 1e-6 * (1 + np.max(np.abs(qp.A @ sol.x)))
        if duals and sol.y is not None:
            scale = 1 + np.max(np.abs(qp.q))
            assert res["dual"] <= 1e-4 * scale, (backend, name, form, k, res)
            assert res["complementarity"] <= 1e-4 * scale, (backend, name, form, k, res)
            assert res["dual_sign"] <= 1e-6 * scale
    return failures


@pytest.mark.parametrize("form", ["condensed", "sparse"])
@pytest.mark.parametrize("backend", CROSS)
def test_backends_agree_and_satisfy_kkt(captured, backend, form):
    if (backend, form) in UNSUPPORTED:
        pytest.skip(UNSUPPORTED[(backend, form)])
    tol = ACCURACY.get((backend, form), (1e-5, ""))[0]
    failures = _agreement_failures(captured, backend, form, tol, duals=True)
    allowed = KNOWN_FAILURES.get((backend, form), (0, ""))[0]
    assert allowed == 0 or form != get_backend(backend).preferred_formulation
    assert failures <= allowed, f"{backend} failed {failures} captured QPs"


# With the terminal cost the condensed QP is harder for the first-order and proximal solvers on
# the fast move (measured by this test; docs/mpc.md, "Terminal cost"): failures allowed and accuracy
# reached per pair, on top of the paper-criterion figures above.
TERMINAL_KNOWN_FAILURES: dict[tuple[str, str], tuple[int, str]] = {
    ("osqp", "condensed"): (3, "first order: 200 000 iterations are not enough for 1e-8 on most fast-move QPs"),
    ("cvxpy:OSQP", "condensed"): (4, "as osqp condensed"),
    # (one of them a QP of the plain weight, two of the rate-aware one)
    ("cvxpy:PROXQP", "condensed"): (3, "ProxQP's infeasibility test, not adjustable through CVXPY"),
}
TERMINAL_ACCURACY: dict[tuple[str, str], tuple[float, str]] = {
    ("qpsolvers:proxqp", "sparse"): (5e-5, "ProxQP stops at 2e-5 of DAQP's inputs on a fast-move QP"),
    ("qpsolvers:highs", "condensed"): (5e-5, "HiGHS stops at 2e-5 of DAQP's inputs on a fast-move QP"),
}


@pytest.mark.parametrize("form", ["condensed", "sparse"])
@pytest.mark.parametrize("backend", CROSS)
def test_backends_agree_on_the_terminal_cost_qps(captured_terminal, backend, form):
    if (backend, form) in UNSUPPORTED:
        pytest.skip(UNSUPPORTED[(backend, form)])
    tol = TERMINAL_ACCURACY.get((backend, form), ACCURACY.get((backend, form), (1e-5, "")))[0]
    failures = _agreement_failures(captured_terminal, backend, form, tol, duals=False)
    allowed = TERMINAL_KNOWN_FAILURES.get((backend, form), (0, ""))[0]
    assert allowed == 0 or form != get_backend(backend).preferred_formulation
    assert failures <= allowed, f"{backend} failed {failures} captured terminal-cost QPs"


def test_reference_solution_satisfies_kkt(captured):
    for _, _, _, qp in captured:
        be = get_backend("qpsolvers:daqp", SolverSettings.tight())
        be.setup(qp)
        sol = be.solve()
        res = qp.residuals(sol.x, sol.y)
        scale = 1 + np.max(np.abs(qp.q))
        assert res["primal"] < 1e-8 and res["dual"] < 1e-7 * scale and res["complementarity"] < 1e-7 * scale


def test_qr_backend_agrees_when_no_limit_is_active():
    # With nothing active the constrained optimum is the unconstrained square-root solution.
    arm = Arm.default()
    N = 10
    lim = LimitSettings().resolved(arm.params)
    x = np.concatenate([[0.2, -0.5, 1.2, 0.3, 0.1], [0.05, -0.05, 0.05, 0.0, 0.1]])
    sm = _step_model(arm, x, x[:5] + np.linspace(0, 0.01, N)[:, None], N)
    b = QPBuilder("condensed", N, np.ones(5), np.full(5, 1e-3), lim)
    b.want_ls = True
    qp = b.update(sm)
    qr = get_backend("qr")
    qr.setup(qp)
    z_qr = qr.solve().x
    z = reference_solution(qp)
    assert not _active(qp, z)
    np.testing.assert_allclose(qp.inputs(z_qr), qp.inputs(z), rtol=1e-7, atol=1e-9)
    assert qp.objective(z_qr) == pytest.approx(qp.objective(z), rel=1e-9, abs=1e-14)


def _step_model(arm, x, w, N, u_prev=None):
    M, Nm, g = arm.dynamics(x[:5], x[5:])
    E, p1, p2 = _kernel.zoh_blocks(-np.linalg.solve(M, Nm), 0.01)
    return StepModel(x=x, w=w, M=M, g=g, E=E, phi1=p1, phi2=p2, u_prev=u_prev)


@pytest.mark.parametrize("tight_limits", [False, True])
def test_condensed_and_sparse_give_the_same_first_move(tight_limits):
    arm = Arm.default()
    N = 15
    lim = LimitSettings(du_max=np.full(5, 30.0))
    if tight_limits:
        lim = replace(lim, qd_max=np.full(5, 0.12), tau_max=np.array([0.5, 216, 81.5, 20.7, 15]))
    lim = lim.resolved(arm.params)
    x = np.concatenate([[0.2, -0.5, 1.2, 0.3, 0.1], [0.1, -0.1, 0.1, 0.0, 0.2]])
    w = x[:5] + np.linspace(0.0, 0.08, N)[:, None] * np.array([1, -1, 1, 1, 1])
    sm = _step_model(arm, x, w, N, u_prev=np.zeros(5))
    first, J = {}, {}
    for form in ("condensed", "sparse"):
        qp = QPBuilder(form, N, np.ones(5), np.full(5, 1e-3), lim, Ts=0.01).update(sm)
        z = reference_solution(qp)
        first[form] = qp.inputs(z)[:5]
        J[form] = qp.objective(z)
    np.testing.assert_allclose(first["sparse"], first["condensed"], rtol=1e-6, atol=1e-7)
    assert J["sparse"] == pytest.approx(J["condensed"], rel=1e-7, abs=1e-12)


@pytest.mark.parametrize("backend", ["osqp", "clarabel", "daqp"])
@pytest.mark.parametrize("form", ["condensed", "sparse"])
def test_update_then_solve_equals_fresh_setup(captured, backend, form):
    # OSQP on the fast move's condensed QPs: a fresh setup stops at the iteration limit on one
    # of them (the agreement table's "1 of 15", docs/constrained.md) while the update path
    # converges; there it is compared on the paper demo's condensed QPs, where both converge.
    # On its preferred, sparse formulation it is compared on the fast move's.
    problem = "paper_demo" if (backend, form) == ("osqp", "condensed") else "limits_fast_move"
    seq = [qp for name, f, _, qp in captured if f == form and name == problem]
    settings = _tight(backend)
    be = get_backend(backend, settings)
    be.setup(seq[0])
    be.solve()
    for qp in seq[1:]:
        be.update(qp)
        # OSQP starts from its last iterate unless told otherwise: start both from zero, so
        # that the update path is compared with a fresh setup on the same footing.
        be.warm_start(np.zeros(qp.n), np.zeros(qp.m))
        updated = be.solve()
        fresh_be = get_backend(backend, settings)
        fresh_be.setup(qp)
        fresh = fresh_be.solve()
        U, Uf = qp.inputs(updated.x), qp.inputs(fresh.x)
        assert np.linalg.norm(U - Uf) <= 1e-6 * np.linalg.norm(Uf) + 1e-9


def test_osqp_warm_start_cuts_iterations():
    demo = load_problem(PROBLEMS / "paper_demo.toml")
    kw = dict(solver="osqp", formulation="sparse", horizon=10)
    warm = simulate(demo, warm_start=True, **kw)
    cold = simulate(demo, warm_start=False, reference=warm.reference, **kw)
    assert warm.fallbacks == cold.fallbacks == 0
    assert warm.iterations.sum() < 0.7 * cold.iterations.sum()


def test_qp_export_round_trip(captured, tmp_path):
    _, _, _, qp = captured[0]
    qp.save(tmp_path / "qp.npz")
    back = QP.load(tmp_path / "qp.npz")
    assert (back.P != qp.P).nnz == 0 and (back.A != qp.A).nnz == 0
    np.testing.assert_array_equal(back.q, qp.q)
    np.testing.assert_array_equal(back.l, qp.l)
    assert back.formulation == qp.formulation and back.scale == qp.scale and back.u_slice == qp.u_slice


def test_qp_load_rejects_a_hessian_with_entries_below_the_diagonal(captured, tmp_path):
    import scipy.sparse as sp

    _, _, _, qp = captured[0]
    full = qp.copy()
    full.P = qp.P_full().tocsc()  # both triangles: every backend would count the off-diagonal twice
    assert sp.tril(full.P, -1).nnz > 0
    full.save(tmp_path / "full.npz")
    with pytest.raises(ParameterError, match="upper triangle"):
        QP.load(tmp_path / "full.npz")


def test_pattern_is_fixed_and_keeps_explicit_zeros():
    arm = Arm.default()
    lim = LimitSettings().resolved(arm.params)
    b = QPBuilder("sparse", 6, np.ones(5), np.full(5, 1e-3), lim, Ts=0.01)
    x0 = np.concatenate([[0.0, -0.5, 1.2, 0.3, 0.0], np.zeros(5)])  # q1 = 0 and qd = 0: many zeros
    qp1 = b.update(_step_model(arm, x0, np.tile(x0[:5], (6, 1)), 6)).copy()
    x1 = np.concatenate([[0.4, -0.2, 1.0, 0.1, 0.5], np.full(5, 0.2)])
    qp2 = b.update(_step_model(arm, x1, np.tile(x1[:5], (6, 1)), 6))
    for a, c in ((qp1.A, qp2.A), (qp1.P, qp2.P)):
        np.testing.assert_array_equal(a.indices, c.indices)
        np.testing.assert_array_equal(a.indptr, c.indptr)
    assert np.sum(qp1.A.data == 0.0) > 0  # explicit zeros kept in the pattern


def test_auto_formulation_follows_the_backend():
    arm = Arm.default()
    assert MPC(arm, solver="osqp").formulation == "sparse"
    assert MPC(arm, solver="clarabel").formulation == "sparse"
    assert MPC(arm, solver="qpsolvers:daqp").formulation == "condensed"
    assert MPC(arm, solver="daqp").formulation == "condensed"
    with pytest.warns(FormulationWarning, match="iteration limit"):  # an override OSQP is known to fail on
        assert MPC(arm, solver="osqp", formulation="condensed").formulation == "condensed"


@pytest.mark.parametrize(("backend", "form"), [("osqp", "condensed"), ("qpsolvers:osqp", "condensed"),
                                               ("qpsolvers:highs", "sparse"), ("cvxpy:HIGHS", "sparse"),
                                               ("cvxpy:OSQP", "condensed"), ("cvxpy:PROXQP", "condensed")])
def test_a_known_poor_formulation_warns_and_auto_does_not(backend, form):
    import warnings

    arm = Arm.default()
    with pytest.warns(FormulationWarning, match=backend):
        MPC(arm, solver=backend, formulation=form)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FormulationWarning)
        ctrl = MPC(arm, solver=backend)  # "auto": the preferred formulation, no warning
    assert ctrl.formulation != form


def test_soft_constraints_are_exact_when_the_hard_problem_is_feasible():
    arm = Arm.default()
    N = 10
    x = np.concatenate([[0.2, -0.5, 1.2, 0.3, 0.1], [0.1, -0.1, 0.1, 0.0, 0.2]])
    w = x[:5] + 0.05
    sm = _step_model(arm, x, np.tile(w, (N, 1)), N)
    base = LimitSettings(qd_max=np.full(5, 0.15)).resolved(arm.params)
    hard = replace(base, soft={"velocity": False, "position": False, "du": False})
    zs = {}
    for name, lim in (("soft", base), ("hard", hard)):
        qp = QPBuilder("condensed", N, np.ones(5), np.full(5, 1e-3), lim).update(sm)
        z = reference_solution(qp)
        zs[name] = (qp, z)
    qp_s, z_s = zs["soft"]
    qp_h, z_h = zs["hard"]
    assert np.max(z_s[qp_s.s_slice]) < 1e-8  # the slacks stay at zero
    np.testing.assert_allclose(qp_s.inputs(z_s), qp_h.inputs(z_h), rtol=1e-6, atol=1e-8)


def _beyond_speed_limit(N: int = 10) -> tuple[LimitSettings, StepModel]:
    """Joint 1 already turns faster than its limit and its weak drive cannot brake in time."""
    arm = Arm.default()
    lim = LimitSettings(tau_max=np.array([0.2, 216, 81.5, 20.7, 15])).resolved(arm.params)
    x = np.concatenate([[0.2, -0.5, 1.2, 0.3, 0.1], [0.8, 0, 0, 0, 0]])
    return lim, _step_model(arm, x, np.tile(x[:5], (N, 1)), N)


def test_soft_constraints_keep_the_qp_feasible_outside_a_limit():
    # With a hard speed limit the QP is infeasible, with the (default) soft one it is not.
    N = 10
    lim, sm = _beyond_speed_limit(N)
    for soft in (True, False):
        limits = replace(lim, soft={"velocity": soft})
        qp = QPBuilder("sparse", N, np.ones(5), np.full(5, 1e-3), limits, Ts=0.01).update(sm)
        be = get_backend("clarabel")
        be.setup(qp)
        sol = be.solve()
        if soft:
            assert sol.status.ok
            assert sol.x[qp.s_slice][0] > 0.01  # joint 1's speed slack absorbs the violation
        else:
            assert sol.status.value == "primal_infeasible"


@pytest.mark.slow
@pytest.mark.parametrize("backend", [b for b in CROSS if b not in OSQP_ROUTES])  # OSQP: below
def test_fast_move_keeps_every_limit(fast_move, backend):
    # N = 10 keeps the suite short; the benchmark (docs/constrained.md) runs N = 20.
    r = simulate(fast_move, solver=backend, horizon=10)
    s = r.summary()
    lim = r.limits
    assert s["tau_limit_excess"] <= 1e-6  # planned torques (hard)
    assert np.all(np.abs(r.tau_applied) <= lim.tau_max + 1e-6)
    assert s["qd_limit_excess"] <= 1e-3 * np.min(lim.qd_max)  # soft: at most 1e-3 of the limit
    assert s["q_limit_excess"] <= 0
    assert s["fallbacks"] <= 0.02 * s["steps"], s["statuses"]


OSQP_STEPS = 80
"""The OSQP routes run the fast move's first 0.8 s (``truncate(reference, OSQP_STEPS)``).

OSQP (first order) needs 5 000 to 10 000 iterations on nearly every step of the fast move's motion
(measured: a median of 9 175 per step at its default 1e-4, N = 10; as many without the terminal
cost), so its closed loop costs the same per step all along. The first 0.8 s hold what these tests
are about: the start hold, the acceleration on which joint 1's torque limit binds (steps 17-33), and
the cruise, on which the reference asks joints 1, 3 and 4 for more than their speed limits (up to
1.42 times joint 1's) and the controller keeps them at 0.99 of those limits. (Joint 2 reaches its
speed limit only later, at steps 176-214.)
"""


@pytest.fixture(scope="module")
def fast_move_start(fast_move):  # noqa: ANN001, ANN201
    """The fast move's reference for its first ``OSQP_STEPS`` steps, checked to break the speed limits."""
    ref = truncate(fast_move.make_reference(Arm(fast_move.controller_arm())), OSQP_STEPS)
    qd_max = fast_move.limits.resolved(Arm(fast_move.controller_arm()).params).qd_max
    assert np.sum(np.max(np.abs(ref.qd), axis=0) > qd_max) >= 3  # (joints 1, 3, 4)
    return ref


@pytest.fixture(scope="module", params=OSQP_ROUTES)
def fast_move_osqp(request, fast_move, fast_move_start):
    # OSQP is first order: on these QPs it needs many iterations (docs/constrained.md), so it
    # runs at N = 10 and the first 0.8 s (OSQP_STEPS) here to keep the suite short. Its default
    # tolerance is 1e-4 on every route (SolverSettings.default); every route gets the sparse
    # formulation ("auto").
    return simulate(fast_move, solver=request.param, horizon=10, reference=fast_move_start)


@pytest.mark.slow
def test_fast_move_with_osqp_keeps_the_torque_limits(fast_move_osqp):
    # Planned torques within the hard limits up to OSQP's own primal tolerance (eps_abs +
    # eps_rel |bound|); applied torques within them (the drive saturates).
    r = fast_move_osqp
    assert r.formulation == "sparse" and len(r.t) == OSQP_STEPS + 1
    eps = SolverSettings.default(r.solver).eps_abs
    assert eps == 1e-4
    excess = np.max(np.abs(r.tau_planned) - r.limits.tau_max, axis=0)  # per joint (N m)
    assert np.all(excess <= eps * (1 + r.limits.tau_max))
    assert excess[0] > -1e-3  # joint 1's limit binds
    assert np.all(np.abs(r.tau_applied) <= r.limits.tau_max + 1e-6)


@pytest.mark.slow
def test_fast_move_with_osqp_keeps_the_speed_limits(fast_move_osqp):
    s = fast_move_osqp.summary()
    assert s["qd_limit_excess"] <= 1e-3 * np.min(fast_move_osqp.limits.qd_max)
    assert s["fallbacks"] <= 0.02 * s["steps"], s["statuses"]


@pytest.mark.slow
def test_osqp_at_1e_6_does_not_converge_on_the_fast_move(fast_move, fast_move_start):
    # Why OSQP's default is 1e-4 (SolverSettings.default): at the generic 1e-6 it stops at the
    # 10 000-iteration limit on many of the fast move's steps, which then fall back (measured:
    # 53 % of the first 0.8 s, 59 % of the whole move).
    r = simulate(fast_move, solver="osqp", horizon=10, settings=SolverSettings(eps_abs=1e-6, eps_rel=1e-6),
                 reference=fast_move_start)
    assert r.summary()["fallbacks"] > 0.2 * r.summary()["steps"]


@pytest.mark.slow
def test_qr_baseline_breaks_the_fast_move_limits(fast_move):
    s = simulate(fast_move, solver="qr").summary()
    assert s["tau_limit_excess"] > 1.0  # N m beyond the 1 N m base-drive limit
    assert s["qd_limit_excess"] > 0.05  # rad/s beyond 0.3 rad/s


# -- the native DAQP backend: working set of rows on the LDP form (mpcarm/solvers/daqp_.py) ----


@pytest.fixture(scope="module")
def fast_move_sequence(fast_move):
    """Consecutive condensed QPs of the fast move (limits active), N = 20."""
    r = simulate(fast_move, solver="qpsolvers:daqp", formulation="condensed", capture_every=1)
    return [qp for k, qp in r.qps if 60 <= k < 120]


def test_daqp_working_set_solution_is_the_full_qps_optimum(fast_move_sequence):
    # Against DAQP on the whole QP at once, and against the KKT conditions of the whole QP:
    # the rows left out of the working set must be satisfied and carry zero multipliers.
    be = get_backend("daqp", SolverSettings.tight())
    be.setup(fast_move_sequence[0])
    passes, paths = [], []
    for i, qp in enumerate(fast_move_sequence):
        be.update(qp)
        sol = be.solve()
        assert sol.status.value == "solved"
        z_ref = reference_solution(qp)
        np.testing.assert_allclose(sol.x, z_ref, rtol=0, atol=1e-9 * (1 + np.max(np.abs(z_ref))))
        res = qp.residuals(sol.x, sol.y)
        scale = 1 + np.max(np.abs(qp.q))
        assert res["primal"] <= 1e-9 and res["dual"] <= 1e-8 * scale and res["complementarity"] <= 1e-8 * scale
        assert res["dual_sign"] == 0.0
        W = sol.raw["working_set"]
        if i > 0:  # warm: far fewer rows than the QP has (a cold start adds every violated row)
            assert len(W) < qp.m / 4
        assert np.all(sol.y[np.setdiff1d(np.arange(qp.m), W)] == 0.0)
        assert sol.obj == pytest.approx(0.5 * sol.x @ qp.hess_dot(sol.x) + qp.q @ sol.x, rel=1e-9, abs=1e-12)
        passes.append(sol.raw["passes"])
        paths.append(sol.raw["path"])
        assert (sol.iterations == 0) == (sol.raw["path"] == "active set check")
    # warm-started from the last active set: the check of that set usually settles the step,
    # else DAQP needs one or two passes
    assert paths.count("active set check") > len(paths) / 2 and "daqp" in paths
    assert max(passes) <= 3


def test_daqp_wrong_active_set_guesses_still_reach_the_optimum(fast_move_sequence):
    # A guess missing an active row violates it (DAQP takes over); a guess with an inactive row
    # forced to its bound gets a multiplier of the wrong sign (dropped, or DAQP takes over).
    qp = fast_move_sequence[30]
    z_ref = reference_solution(qp)
    be = get_backend("daqp", SolverSettings.tight())
    be.setup(qp)
    y_ref = be.solve().y
    active = np.flatnonzero(y_ref)
    Az = qp.A @ z_ref
    inactive = np.flatnonzero((y_ref == 0) & np.isfinite(qp.u) & (qp.u - Az > 1e-3))
    assert len(active) > 2 and len(inactive) > 2
    missing = y_ref.copy()
    missing[active[:2]] = 0.0
    forced = y_ref.copy()
    forced[inactive[:2]] = 1.0  # "active at the upper bound"
    for y_guess, expected in ((missing, {"daqp"}), (forced, {"daqp", "active set check"})):
        be.warm_start(None, y_guess)
        sol = be.solve()
        assert sol.status.ok and sol.raw["path"] in expected
        np.testing.assert_allclose(sol.x, z_ref, rtol=0, atol=1e-9 * (1 + np.max(np.abs(z_ref))))
        np.testing.assert_array_equal(np.flatnonzero(sol.y), active)


def test_active_set_check_kernel_certifies_only_a_kkt_point():
    from mpcarm.solvers import _kernel as ldp
    # LDP: min |y|^2/2 + v'y s.t. y_0 + y_1 <= -1 (row 0), y_0 <= 5 (row 1); R = I, A = M.
    v = np.array([0.0, 0.0])
    A = np.array([[1.0, 1.0], [1.0, 0.0]])
    R = np.asfortranarray(np.eye(2))
    lo, up = np.full(2, -1e30), np.array([-1.0, 5.0])
    eq = np.zeros(2, dtype=bool)

    def check(W, sign):
        W = np.asarray(W, dtype=np.int64)
        return ldp.active_set_check(A[W].T, W, np.asarray(sign, float), v, A, R, lo, up, eq, 1e-12)

    out, x, lam, keep, viol, obj = check([0], [1.0])  # the optimum: y = (-1/2, -1/2), lam = 1/2
    assert out == ldp.OPTIMAL
    np.testing.assert_allclose(x, [-0.5, -0.5], atol=1e-15)
    np.testing.assert_allclose(lam, [0.5, 0.0], atol=1e-15)
    assert obj == pytest.approx(0.25)
    out, *_, viol, _ = check([], [])  # y = 0 violates row 0
    assert out == ldp.VIOLATED and list(viol) == [0]
    out, x, lam, keep, *_ = check([0, 1], [1.0, 1.0])  # row 1 forced to y_0 = 5: lam_1 < 0, dropped
    assert out == ldp.OPTIMAL and list(keep) == [True, False]
    np.testing.assert_allclose(x, [-0.5, -0.5], atol=1e-14)
    A2 = np.array([[1.0, 1.0], [1.0, 1.0]])  # the same row twice: dependent
    out = ldp.active_set_check(A2.T, np.array([0, 1]), np.ones(2), v, A2, R, lo, np.array([-1.0, -1.0]), eq,
                               1e-12)[0]
    assert out == ldp.DEPENDENT


def test_condensed_cost_is_eq24_substituted_into_eq18():
    # P and q of the condensed QP against G and F of the general prediction matrices (eq. 24):
    # J = |Q_YW (F x + G U - W)|^2 + |Q_U U|^2 = scale (U'PU/2 + q'U) + constant.
    from mpcarm.control.linear_like import discretize, linear_like_model
    from mpcarm.control.prediction import prediction_matrices

    arm, N = Arm.default(), 7
    x = np.concatenate([[0.2, -0.5, 1.2, 0.3, 0.1], [0.1, -0.1, 0.1, 0.0, 0.2]])
    w = x[:5] + np.linspace(0.0, 0.05, N)[:, None]
    qy, qu = np.array([1.0, 2.0, 1.0, 0.5, 1.0]), np.full(5, 1e-2)
    qp = QPBuilder("condensed", N, qy, qu, LimitSettings().resolved(arm.params)).update(_step_model(arm, x, w, N))
    model = linear_like_model(*arm.dynamics(x[:5], x[5:]))
    F, G = prediction_matrices(*discretize(model, 0.01), model.C, N)
    Qy2, Qu2 = np.diag(np.tile(qy**2, N)), np.diag(np.tile(qu**2, N))
    H = 2 * (G.T @ Qy2 @ G + Qu2)
    g = 2 * G.T @ Qy2 @ (F @ x - w.ravel())
    U = qp.u_slice
    np.testing.assert_allclose(qp.scale * qp.P_full().toarray()[U, U], H, rtol=1e-9, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(qp.scale * qp.q[U], g, rtol=1e-9, atol=1e-12 * np.abs(g).max())
    assert qp.scale == pytest.approx(np.max(np.diag(H)), rel=1e-12)


def test_dense_mirrors_are_the_sparse_matrices():
    # QP.P_dense and QP.A_dense (filled for the daqp backend) hold exactly what P and A hold.
    N = 8
    lim, sm = _beyond_speed_limit(N)
    lim = replace(lim, du_max=np.full(5, 20.0))  # every limit group on, soft and hard rows
    sm = replace(sm, u_prev=np.zeros(5))
    b = QPBuilder("condensed", N, np.ones(5), np.full(5, 1e-3), lim)
    assert {g.name for g in b.groups} == {"torque", "velocity", "position", "du"}
    b.want_dense = True
    for _ in range(2):  # the second update refills the same arrays
        qp = b.update(sm)
        np.testing.assert_array_equal(qp.P_dense, qp.P_full().toarray())
        np.testing.assert_array_equal(qp.A_dense, qp.A.toarray())
        assert qp.copy().A_dense is not qp.A_dense
    b.want_dense = False
    assert b.update(sm).A_dense is None


def test_daqp_cold_start_grows_the_working_set_to_the_same_optimum(fast_move_sequence):
    qp = fast_move_sequence[10]
    be = get_backend("daqp", SolverSettings.tight())
    be.setup(qp)  # empty working set: the check is of the unconstrained optimum, which breaks limits
    sol = be.solve()
    assert sol.status.ok and sol.raw["path"] == "daqp" and sol.raw["passes"] >= 1
    assert len(sol.raw["working_set"]) > np.count_nonzero(sol.y)  # rows it violated that were not active
    np.testing.assert_allclose(qp.inputs(sol.x), qp.inputs(reference_solution(qp)), rtol=1e-8, atol=1e-10)


def test_daqp_warm_start_cuts_iterations(fast_move_sequence):
    def run(warm: bool) -> int:
        be = get_backend("daqp")
        be.setup(fast_move_sequence[0])
        total = 0
        for qp in fast_move_sequence:
            be.update(qp)
            if not warm:
                be.warm_start(np.zeros(qp.n), np.zeros(qp.m))
            total += be.solve().iterations
        return total
    assert run(warm=True) < 0.3 * run(warm=False)


def test_daqp_reports_an_infeasible_qp():
    # The hard-speed-limit QP of test_soft_constraints_keep_the_qp_feasible_outside_a_limit,
    # condensed: the relaxation on the working set is infeasible, hence the QP.
    N = 10
    lim, sm = _beyond_speed_limit(N)
    qp = QPBuilder("condensed", N, np.ones(5), np.full(5, 1e-3), replace(lim, soft={"velocity": False})).update(sm)
    be = get_backend("daqp")
    be.setup(qp)
    assert be.solve().status.value == "primal_infeasible"


def test_kkt_check_matches_dense_numpy(captured):
    # The controller's compiled per-step check against the same residuals from dense matrices.
    for _, _, _, qp in captured[::4]:
        sol = get_backend("qpsolvers:daqp", SolverSettings.tight())
        sol.setup(qp)
        s = sol.solve()
        x = s.x + 1e-3 * np.sin(np.arange(qp.n))  # off the optimum: nonzero residuals
        P, A = qp.P_full().toarray(), qp.A.toarray()
        Ax = A @ x
        primal = np.max(np.maximum(qp.l - Ax, 0) + np.maximum(Ax - qp.u, 0))
        dual = np.max(np.abs(P @ x + qp.q + A.T @ s.y))
        got = qp_kernel.kkt_check(qp.P.indptr, qp.P.indices, qp.P.data, qp.q, qp.A.indptr, qp.A.indices, qp.A.data,
                                qp.l, qp.u, x, s.y, True)
        assert got[0] == pytest.approx(primal, rel=1e-12, abs=1e-15)
        assert got[2] == pytest.approx(dual, rel=1e-12, abs=1e-15)
        assert got[1] == pytest.approx(1 + np.max(np.abs(qp.u[np.isfinite(qp.u)])))
        assert got[3] == pytest.approx(1 + np.max(np.abs(qp.q)))
        np.testing.assert_allclose(qp.hess_dot(x), P @ x, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(qp.AT_dot(s.y), A.T @ s.y, rtol=1e-13, atol=1e-15)
        x[3] = np.nan
        bad = qp_kernel.kkt_check(qp.P.indptr, qp.P.indices, qp.P.data, qp.q, qp.A.indptr, qp.A.indices, qp.A.data,
                                qp.l, qp.u, x, s.y, True)
        assert bad[0] == np.inf and bad[2] == np.inf
