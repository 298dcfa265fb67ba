"""Deadlines (issues #15, #25): a riccati solve stopped early returns its best iterate that satisfies the hard
limits, and the step uses it only where it is no worse, by the step's QP objective, than the fallback's plan.

Independent truths: the QP's own rows (A, l, u: the equalities, the hard rows, the least slacks), DAQP's
optimum of the same QP (a feasible point's objective is not below it), the uninterrupted riccati solve,
the fallback's plan made a point of the QP here by scipy (its states by the equality rows, its least
slacks), and closed loops: the fast move under the path law (the reference asks more than the limits
allow; the converged constrained run and the run that falls back at every step without deadlines) and
the paper's path at 1 kHz (problems/paper_1khz.toml, issue #25: the uncapped run and the run in which
every step falls back, ``deadline_iterations = 0``). Deterministic: iteration caps, or a wall-time budget
no iteration fits in.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import closed_loops
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from mpcarm import Arm
from mpcarm.cli import format_summary
from mpcarm.control import safeguard
from mpcarm.control.mpc import MPC
from mpcarm.exceptions import ParameterError
from mpcarm.problem import load_problem
from mpcarm.qp import QP, make_builder
from mpcarm.simulation import simulate
from mpcarm.simulation.plant import make_plant
from mpcarm.solvers import Solution, SolverSettings, Status, get_backend
from mpcarm.solvers.qr_ import QRBackend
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


def _capped(cap: int | None) -> SolverSettings:
    """riccati's default settings with the iteration cap ``cap`` (None: none)."""
    return replace(SolverSettings.default("riccati"), options={} if cap is None else {"deadline_iterations": cap})


def _riccati(qp: QP, cap: int | None = None, deadline: float | None = None):  # noqa: ANN202
    be = get_backend("riccati", _capped(cap))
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


def test_a_cap_of_zero_does_no_work(captured):
    qp = captured[2]
    be = get_backend("riccati", _capped(0))
    be.setup(qp)
    be.warm_start(_daqp(qp).x, _daqp(qp).y)  # not even the warm check (it would succeed from the optimum)
    sol = be.solve()
    assert sol.status is Status.MAX_ITER and sol.x is None and sol.iterations == 0
    assert sol.deadline == "deadline (iteration cap 0): stopped after 0 iterations; no iterate"


def test_a_plan_is_made_a_point_of_the_qp_as_the_iterates_are(captured):
    for qp in captured:
        ref = _daqp(qp)
        be = get_backend("riccati")
        be.setup(qp)
        point = be.feasible_point(ref.x)  # the optimum's moves: its states and slacks again
        assert point.feasible and point.violation <= FEASIBILITY_TOL * _bound_scale(qp)
        np.testing.assert_array_equal(point.x[qp.u_slice], ref.x[qp.u_slice])
        np.testing.assert_allclose(point.x, ref.x, rtol=0, atol=1e-7 * (1 + np.max(np.abs(ref.x))))
        assert point.objective == pytest.approx(0.5 * point.x @ qp.hess_dot(point.x) + qp.q @ point.x, rel=1e-12)
        _check_feasible_point(qp, Solution(status=Status.SOLVED, x=point.x, obj=point.objective))
        z = point.x.copy()
        z[qp.u_slice] += 10.0  # far larger moves (u Ts): torques past the hard limits
        far = be.feasible_point(z)
        assert not far.feasible and far.violation > FEASIBILITY_TOL * _bound_scale(qp)
    with pytest.raises(NotImplementedError, match="no deadlines"):
        get_backend("daqp").feasible_point(ref.x)


@pytest.mark.parametrize("bad", [-1, 2.5, True, "3"])
def test_a_bad_iteration_cap_is_refused(bad):
    with pytest.raises(ParameterError, match="deadline_iterations"):
        get_backend("riccati", SolverSettings(options={"deadline_iterations": bad}))


@pytest.mark.parametrize("bad", [-1e-3, float("nan"), float("inf"), "1", True])
def test_a_bad_deadline_is_refused(bad):
    with pytest.raises(ParameterError, match="deadline"):
        get_backend("riccati").set_deadline(bad)


# -- the closed loop -------------------------------------------------------------------------------------
def _plan_point(qp: QP, V: np.ndarray) -> tuple[float, float]:
    """``(objective J, largest row violation)`` of the moves V (N nj,) as a point of the sparse QP, by scipy.

    The states solve the QP's equality rows (its first ``u_slice.start`` rows, the dynamics) with the
    moves fixed; each slack is the least that satisfies every row it enters (its penalty grows with it).
    """
    A = qp.A.tocsc()
    ne = qp.u_slice.start
    assert np.all(qp.l[:ne] == qp.u[:ne]) and A[:ne, qp.s_slice].nnz == 0
    z = np.zeros(qp.n)
    z[qp.u_slice] = V / qp.u_scale
    z[:ne] = spla.spsolve(A[:ne, :ne], qp.l[:ne] - A[:ne, ne:] @ z[ne:])
    Az = A @ z
    for c in range(qp.s_slice.start, qp.s_slice.stop):
        col = A[:, c]
        need = [(qp.l[r] - Az[r]) / a if a > 0 else (qp.u[r] - Az[r]) / a for r, a in zip(col.indices, col.data,
                                                                                           strict=True)]
        z[c] = max([v for v in need if np.isfinite(v)], default=0.0)
        Az[col.indices] += col.data * z[c]
    return qp.objective(z), float(np.max(np.maximum(qp.l - Az, Az - qp.u), initial=0.0))


def _drive(problem, ref, cap: int | None, warm_start: bool = True, steps: int | None = None) -> list[dict]:  # noqa: ANN001
    """The closed loop of ``simulate`` step by step, with the fallback's plan of every step made here.

    Per step: the StepResult; the plan the fallback would apply, found from the step results alone
    (the previous plan shifted while one is left, else the clipped unconstrained plan of the step's
    problem), in the problem's variables (``V = U + d``); and the objectives and row violations, in
    the step's QP (:func:`_plan_point`), of that plan and of the plan used.
    """
    ctrl = MPC(problem.controller_model(), horizon=problem.horizon, Ts=problem.Ts, weights=problem.weights,
               solver="riccati", limits=problem.limits, settings=_capped(cap), warm_start=warm_start,
               terminal=problem.terminal, estimator=problem.estimator, prediction=problem.prediction)
    plant, lim = make_plant(problem), problem.limits.resolved(problem.limit_model())
    N, x, prev, left, out = problem.horizon, ref.x0.copy(), None, None, []
    for k in range(len(ref) - 1 if steps is None else steps):
        res = ctrl.step(x, ref.window(k, N))
        qp, pb = ctrl.last_qp, ctrl.last_problem  # (the controller fills them in place at the next step)
        d = np.zeros(ctrl.nj) if ctrl.input_shift is None else ctrl.input_shift.copy()
        if left is not None and left > 1:  # the previous plan shifted
            kind, V = "fallback_shifted", (np.concatenate([prev.U[1:], prev.U[-1:]]) + d).ravel()
        else:
            kind = "fallback_clipped"
            qr = QRBackend()
            qr.update(pb)
            V = safeguard.clip_first_move(qr.solve().x.reshape(N, -1), pb.M[0], pb.g[0], lim.tau_max).ravel()
        J, violation = _plan_point(qp, V)
        J_used, used_violation = _plan_point(qp, (res.U + d).ravel())
        tol = FEASIBILITY_TOL * _bound_scale(qp)
        out.append({"res": res, "kind": kind, "V": V, "d": d, "J": J, "feasible": violation <= tol,
                    "J_used": J_used, "used_feasible": used_violation <= tol})
        left = N if not res.fallback else (left - 1 if res.status == "fallback_shifted" else None)
        prev = res
        x, _ = plant.step(x, np.clip(res.tau, -lim.tau_max, lim.tau_max))
    return out


def _check_steps(steps: list[dict]) -> dict[str, int]:
    """Every step's plan against its fallback's, in the step's QP; returns how many steps used what."""
    used = {"solved": 0, "iterate": 0, "fallback": 0}
    for st in steps:
        res, J = st["res"], st["J"]
        if res.fallback:  # the fallback's plan itself, where it was better or there was no iterate
            assert res.status == st["kind"] and "the fallback's plan used" in res.deadline_reason
            np.testing.assert_allclose((res.U + st["d"]).ravel(), st["V"], rtol=1e-12, atol=1e-12)
            if res.fallback_reason.startswith("deadline:"):  # chosen over a feasible iterate
                assert st["feasible"]
            used["fallback"] += 1
            continue
        assert st["used_feasible"] and st["J_used"] == pytest.approx(res.cost, rel=1e-7, abs=1e-12)
        if st["feasible"]:
            assert st["J_used"] <= J + 1e-9 * (1.0 + abs(J)), (res.status, st["J_used"], J)
        if res.deadline_reason:
            assert res.status == "solved_inaccurate" and "the iterate used" in res.deadline_reason
            used["iterate"] += 1
        else:
            assert res.status == "solved"
            used["solved"] += 1
    return used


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


def test_with_deadlines_each_step_uses_the_iterate_or_a_better_fallback_and_keeps_the_limits(runs):
    converged, fallback, stopped, capped = runs
    K = len(converged.status)
    for r, iterations in ((stopped, 1), (capped, 6)):
        s = r.summary()
        assert len(r.status) == K and r.diverged is None and np.all(r.iterations <= iterations)
        assert s["deadline_stops"] == K - np.sum(r.status == "solved") >= 0.9 * K  # the others: the warm check
        assert s["inaccurate"] + r.fallbacks == s["deadline_stops"]  # the iterate, or the fallback's better plan
        assert s["inaccurate"] > 0
        lim = r.limits
        assert np.all(np.abs(r.tau_planned) <= lim.tau_max * (1 + 1e-6))  # the hard limit, before saturation
        assert s["qd_limit_excess"] <= 0.01 < fallback.summary()["qd_limit_excess"]  # the soft speeds (fallback:
        # the clipped unconstrained plan follows the reference past them)
        assert "deadline stops" in format_summary(s)
    # six iterations track about as the converged plans do (one is far worse, yet keeps the limits)
    assert capped.summary()["cartesian_rms_mm"] <= 1.15 * converged.summary()["cartesian_rms_mm"]
    assert capped.summary()["path_deviation_max_mm"] <= 1.15 * converged.summary()["path_deviation_max_mm"]


@pytest.mark.slow
@pytest.mark.parametrize("cap", [1, 3])
def test_every_stopped_step_of_the_fast_move_uses_a_plan_no_worse_than_its_fallback(fast_move, cap):
    used = _check_steps(_drive(fast_move, fast_move.make_reference(), cap))
    assert used["iterate"] > 0 and used["fallback"] > 0  # both won somewhere


def test_the_step_reports_the_deadline(fast_move):
    arm = Arm(fast_move.controller_arm())
    ref = fast_move.make_reference(arm)
    for strict in (False, True):
        ctrl = MPC(arm, horizon=20, Ts=fast_move.Ts, solver="riccati", limits=fast_move.limits, time_budget=TINY,
                   strict=strict)
        res = ctrl.step(ref.x0, ref.window(0, 20))
        assert ctrl.backend.deadline == TINY and res.iterations == 1
        assert res.deadline_reason.startswith("deadline (time budget 0.001 ms): stopped after 1 iterations; the "
                                              "best feasible iterate")
        if strict:  # the iterate, not compared
            assert res.status == "solved_inaccurate" and not res.fallback and res.fallback_reason == ""
            assert res.deadline_reason.endswith("; the iterate used (strict: not compared with the fallback)")
        else:  # the first step has no previous plan: the clipped unconstrained plan, better here
            assert res.status == "fallback_clipped" and res.fallback
            assert res.fallback_reason.startswith("deadline: the clipped unconstrained plan is better (objective ")
            assert "; the fallback's plan used (the clipped unconstrained plan: objective " in res.deadline_reason


def test_other_backends_keep_rejecting_a_slow_solve(fast_move):
    ref = truncate(fast_move.make_reference(Arm(fast_move.controller_arm())), 10)
    r = simulate(replace(fast_move, time_budget=TINY), solver="daqp", reference=ref)
    assert r.fallbacks == len(r.status) and r.summary()["deadline_stops"] == 0


# -- the paper's path at 1 kHz (issue #25) -----------------------------------------------------------------
@pytest.fixture(scope="module")
def khz():
    """problems/paper_1khz.toml shortened (a 0.05 s hold, then the path), without its wall-time budget."""
    return replace(load_problem(PROBLEMS / "paper_1khz.toml"), time_budget=None, hold_start=0.05)


@pytest.fixture(scope="module")
def khz_ref(khz):
    return truncate(khz.make_reference(), 300)  # 0.3 s: the hold and a quarter of a second of the path


def _khz_run(khz, ref, cap: int | None, warm_start: bool = True, strict: bool = False):  # noqa: ANN001, ANN202
    return closed_loops.run(f"paper_1khz/hold0.05/{len(ref)}", lambda: khz, "riccati", reference=ref,
                            settings=_capped(cap), warm_start=warm_start, strict=strict)


def test_the_1khz_problem_is_the_papers_at_1_ms():
    p, demo = load_problem(PROBLEMS / "paper_1khz.toml"), load_problem(PROBLEMS / "paper_demo.toml")
    for same in ("arm", "path", "path_limits", "weights", "hold_start", "hold_end", "simulation", "estimator",
                 "reference", "terminal", "prediction"):
        assert repr(getattr(p, same)) == repr(getattr(demo, same)), same  # (numpy fields: their text)
    assert (p.Ts, p.horizon, p.solver) == (0.001, 50, "riccati")
    assert p.limits.torque and p.limits.velocity and p.limits.position
    assert 0 < p.time_budget < p.Ts  # room for the model and the build
    r = simulate(p, reference=truncate(p.make_reference(), 20))  # as shipped, its wall-time budget included
    assert len(r.status) == 20 and r.diverged is None


@pytest.mark.slow
def test_at_1khz_an_iteration_cap_never_tracks_worse_than_falling_back(khz, khz_ref):
    free = _khz_run(khz, khz_ref, None)
    every = _khz_run(khz, khz_ref, 0)  # no solve: every step falls back
    assert every.fallbacks == len(every.status) == len(free.status)
    generous = _khz_run(khz, khz_ref, 1000)
    np.testing.assert_array_equal(generous.tau_planned, free.tau_planned)
    assert generous.summary()["deadline_stops"] == 0
    worst = every.summary()
    for cap, warm in ((None, True), (1000, True), (3, True), (1, True), (3, False), (1, False)):
        r = _khz_run(khz, khz_ref, cap, warm)
        s = r.summary()
        assert r.diverged is None and np.all(np.abs(r.tau_planned) <= r.limits.tau_max * (1 + 1e-6))
        for key in ("cartesian_rms_mm", "cartesian_max_mm"):
            assert s[key] <= worst[key] * (1 + 1e-9), (cap, warm, key, s[key], worst[key])
        if warm and cap is not None:  # stopped: the solves that needed more iterations (one stop does not make
            # the next solves cold: they start from the plan used)
            assert s["deadline_stops"] == np.sum(free.iterations > cap)
    # the issue: every solve cold and stopped, its iterates used as they are (strict: not compared) track worse
    iterates = _khz_run(khz, khz_ref, 3, warm_start=False, strict=True).summary()
    assert iterates["statuses"] == {"solved_inaccurate": len(free.status)}
    assert iterates["cartesian_rms_mm"] > worst["cartesian_rms_mm"]


@pytest.mark.slow
def test_at_1khz_every_stopped_step_uses_a_plan_no_worse_than_its_fallback(khz, khz_ref):
    warm = _check_steps(_drive(khz, khz_ref, 1))
    assert warm["solved"] > 0 and warm["fallback"] + warm["iterate"] > 0
    cold = _check_steps(_drive(khz, khz_ref, 3, warm_start=False, steps=60))  # every solve cold, so stopped
    assert cold["solved"] == 0 and cold["fallback"] + cold["iterate"] == 60
