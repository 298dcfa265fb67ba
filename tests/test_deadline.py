"""Deadlines (issue #15): a riccati solve stopped early returns its best iterate that satisfies the hard limits.

Independent truths: the QP's own rows (A, l, u: the equalities, the hard rows, the least slacks), DAQP's
optimum of the same QP (a feasible point's objective is not below it), the uninterrupted riccati solve,
and closed loops of the fast move under the path law (the reference asks more than the limits allow):
the converged constrained run and the run that falls back at every step (today's behaviour for a
budget no solve meets). Deterministic: iteration caps, or a wall-time budget no iteration fits in.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mpcarm import Arm
from mpcarm.cli import format_summary
from mpcarm.control import safeguard
from mpcarm.control.mpc import MPC
from mpcarm.exceptions import ParameterError
from mpcarm.problem import load_problem
from mpcarm.qp import QP, make_builder
from mpcarm.simulation import simulate
from mpcarm.solvers import SolverSettings, Status, get_backend
from mpcarm.solvers.riccati_ import FEASIBILITY_TOL, RiccatiBackend
from solvers_bench.grid import truncate

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
TINY = 1e-6
"""A time budget (s) no interior point iteration fits in: the deadline stops every solve after its first."""


@pytest.fixture(scope="module")
def fast_move():
    p = load_problem(PROBLEMS / "limits_fast_move.toml")  # hard torques; soft speeds, angles and rates
    return replace(p, reference=replace(p.reference, time_law="path"))


@pytest.fixture(scope="module")
def captured(fast_move):
    """Sparse QPs of the fast move's closed loop (daqp), limits active on most."""
    qps = [qp for _, qp in simulate(fast_move, solver="daqp", formulation="sparse", capture_every=40).qps]
    assert len(qps) >= 6
    return qps


def _daqp(qp: QP):  # noqa: ANN202
    be = get_backend("daqp", SolverSettings.tight("daqp"))
    be.setup(qp)
    sol = be.solve()
    assert sol.status.ok
    return sol


def _riccati(qp: QP, cap: int | None = None, deadline: float | None = None):  # noqa: ANN202
    options = {} if cap is None else {"deadline_iterations": cap}
    be = get_backend("riccati", replace(SolverSettings.default("riccati"), options=options))
    be.set_deadline(deadline)
    be.setup(qp)
    return be.solve()


def _bound_scale(qp: QP) -> float:
    return 1.0 + float(np.max(np.abs(np.concatenate([qp.l[np.isfinite(qp.l)], qp.u[np.isfinite(qp.u)]]))))


def _check_feasible_point(qp: QP, sol) -> None:  # noqa: ANN001
    """``sol.x`` satisfies the QP's equality rows and every other row, with the least slacks."""
    x = sol.x
    Az = qp.A @ x
    eq = qp.l == qp.u
    assert eq.sum() == 10 * (qp.u_slice.start // 10)  # the dynamics rows, one per state
    assert np.max(np.abs(Az[eq] - qp.l[eq])) <= 1e-10 * (1.0 + np.max(np.abs(qp.l[eq])))
    violation = np.maximum(qp.l - Az, 0.0) + np.maximum(Az - qp.u, 0.0)
    assert np.max(violation) <= FEASIBILITY_TOL * _bound_scale(qp)  # the hard rows (the soft ones hold exactly)
    assert qp.residuals(x, np.zeros(qp.m))["primal"] <= FEASIBILITY_TOL * _bound_scale(qp)
    A = qp.A.tocsc()
    for c in range(qp.s_slice.start, qp.s_slice.stop):  # each slack: no smaller one satisfies its rows
        s = x[c]
        assert s >= 0.0
        if s > 0.0:
            rows, coef = A.indices[A.indptr[c]:A.indptr[c + 1]], A.data[A.indptr[c]:A.indptr[c + 1]]
            ds = 1e-6 * (1.0 + s)
            moved = Az[rows] - coef * ds
            assert np.any((moved < qp.l[rows] - 1e-9 * ds) | (moved > qp.u[rows] + 1e-9 * ds)), c
    assert sol.obj == pytest.approx(0.5 * x @ qp.hess_dot(x) + qp.q @ x, rel=1e-12, abs=1e-15)


# -- one solve -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("cap", [1, 3, 5])
def test_an_iteration_cap_returns_a_feasible_point_not_better_than_the_optimum(captured, cap):
    for qp in captured:
        ref = _daqp(qp)
        sol = _riccati(qp, cap=cap)
        assert sol.status is Status.SOLVED_INACCURATE and sol.iterations == cap, (sol.status, sol.iterations)
        assert sol.deadline.startswith(f"deadline (iteration cap {cap}): stopped after {cap} iterations; the best")
        assert sol.y is None  # an unconverged iterate's multipliers are not returned
        assert 1 <= sol.raw["best_iteration"] <= cap
        _check_feasible_point(qp, sol)
        assert qp.objective(sol.x) >= qp.objective(ref.x) - 1e-9 * max(1.0, abs(qp.objective(ref.x)))
        assert safeguard.check(qp, sol, 1.0, 1e-3, True, deadline=True) is None  # the controller uses it
        assert safeguard.check(qp, sol, 1.0, 1e-3, True).kind is safeguard.Kind.TIME_BUDGET  # without a deadline


def test_more_iterations_give_a_point_no_worse(captured):
    for qp in captured:
        J = [qp.objective(_riccati(qp, cap=cap).x) for cap in (4, 8)]
        assert J[1] <= J[0] + 1e-12 * max(1.0, abs(J[0]))


def test_a_generous_deadline_gives_the_uninterrupted_answer(captured):
    for qp in captured:
        free, ref = _riccati(qp), _daqp(qp)
        for sol in (_riccati(qp, deadline=60.0), _riccati(qp, cap=1000), _riccati(qp, cap=1000, deadline=60.0)):
            assert sol.status is Status.SOLVED and sol.deadline == ""
            assert sol.iterations == free.iterations
            np.testing.assert_allclose(sol.x, free.x, rtol=0, atol=1e-12)
            U, U_ref = qp.inputs(sol.x), qp.inputs(ref.x)
            assert np.linalg.norm(U - U_ref) <= 1e-6 * max(np.linalg.norm(U_ref), 1.0)
            assert qp.objective(sol.x) == pytest.approx(qp.objective(ref.x), rel=1e-6, abs=1e-9)


def test_a_deadline_of_zero_stops_after_one_iteration(captured):
    qp = captured[2]
    for seconds in (0.0, TINY):
        sol = _riccati(qp, deadline=seconds)
        assert sol.status is Status.SOLVED_INACCURATE and sol.iterations == 1
        assert sol.deadline.startswith("deadline (time budget ")
        _check_feasible_point(qp, sol)


def test_no_feasible_iterate_is_a_failure_that_says_so(fast_move):
    # a hard torque limit below gravity: no point satisfies it (the QP is infeasible)
    limits = replace(fast_move.limits, tau_max=np.array([1.0, 1e-3, 1e-3, 1e-3, 1.0]))
    ctrl = MPC(Arm(fast_move.controller_arm()), horizon=10, Ts=fast_move.Ts, solver="riccati", limits=limits)
    ref = fast_move.make_reference(ctrl.arm)
    qp = make_builder("sparse", ctrl.layout).update(ctrl.problem(ref.x0, ref.window(0, 10)))
    sol = _riccati(qp, cap=2)
    assert sol.status is Status.MAX_ITER and sol.x is None
    assert sol.deadline.endswith("no iterate satisfied the hard limits")
    rejection = safeguard.check(qp, sol, 0.0, None, True, deadline=True)
    assert rejection.kind is safeguard.Kind.STATUS and "no iterate satisfied" in rejection.detail
    sol = _riccati(qp, deadline=0.0)
    assert sol.status is Status.TIME_LIMIT and "time budget" in sol.deadline


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "3"])
def test_a_bad_iteration_cap_is_refused(bad):
    with pytest.raises(ParameterError, match="deadline_iterations"):
        get_backend("riccati", SolverSettings(options={"deadline_iterations": bad}))


@pytest.mark.parametrize("bad", [-1e-3, float("nan"), float("inf"), "1", True])
def test_a_bad_deadline_is_refused(bad):
    with pytest.raises(ParameterError, match="deadline"):
        get_backend("riccati").set_deadline(bad)


# -- the closed loop -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def runs(fast_move):
    """The fast move with riccati: converged; a budget no solve meets without and with deadlines; a cap."""
    converged = simulate(fast_move, solver="riccati")
    mp = pytest.MonkeyPatch()
    with mp.context() as m:  # today's behaviour: the solve runs to its end, then is rejected for its time
        m.setattr(RiccatiBackend, "supports_deadline", False)
        fallback = simulate(replace(fast_move, time_budget=TINY), solver="riccati")
    stopped = simulate(replace(fast_move, time_budget=TINY), solver="riccati")  # one iteration per step
    capped = simulate(fast_move, solver="riccati",
                      settings=replace(SolverSettings.default("riccati"), options={"deadline_iterations": 6}))
    return converged, fallback, stopped, capped


def test_without_deadlines_every_step_falls_back(runs):
    _, fallback, _, _ = runs
    assert fallback.fallbacks == len(fallback.status) and fallback.summary()["deadline_stops"] == 0
    assert fallback.summary()["qd_limit_excess"] > 0.05  # the clipped unconstrained plan ignores the speed limits


def test_with_deadlines_the_steps_use_the_iterate_and_keep_the_limits(runs):
    converged, fallback, stopped, capped = runs
    K = len(converged.status)
    for r, iterations in ((stopped, 1), (capped, 6)):
        s = r.summary()
        assert r.fallbacks == 0 and len(r.status) == K and r.diverged is None
        assert s["deadline_stops"] == s["inaccurate"] == K - np.sum(r.status == "solved")
        assert s["deadline_stops"] >= 0.9 * K and np.all(r.iterations <= iterations)
        lim = r.limits
        assert np.all(np.abs(r.tau_planned) <= lim.tau_max * (1 + 1e-6))  # the hard limit, before saturation
        assert s["qd_limit_excess"] <= 0.01 < fallback.summary()["qd_limit_excess"]  # the soft speeds (fallback:
        # the clipped unconstrained plan follows the reference past them)
        assert "deadline stops" in format_summary(s)
    # six iterations track about as the converged plans do (one is far worse, yet keeps the limits)
    assert capped.summary()["cartesian_rms_mm"] <= 1.15 * converged.summary()["cartesian_rms_mm"]
    assert capped.summary()["path_deviation_max_mm"] <= 1.15 * converged.summary()["path_deviation_max_mm"]


def test_the_step_reports_the_deadline(fast_move):
    arm = Arm(fast_move.controller_arm())
    ctrl = MPC(arm, horizon=20, Ts=fast_move.Ts, solver="riccati", limits=fast_move.limits, time_budget=TINY)
    ref = fast_move.make_reference(arm)
    res = ctrl.step(ref.x0, ref.window(0, 20))
    assert ctrl.backend.deadline == TINY
    assert res.status == "solved_inaccurate" and res.iterations == 1 and not res.fallback
    assert res.deadline_reason.startswith("deadline (time budget 0.001 ms)") and res.fallback_reason == ""


def test_other_backends_keep_rejecting_a_slow_solve(fast_move):
    ref = truncate(fast_move.make_reference(Arm(fast_move.controller_arm())), 10)
    r = simulate(replace(fast_move, time_budget=TINY), solver="daqp", reference=ref)
    assert r.fallbacks == len(r.status) and r.summary()["deadline_stops"] == 0
