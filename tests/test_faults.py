"""Fault injection: a backend that wraps clarabel and fails on chosen solves.

Every kind of fault (exception, NaN or malformed x, primal_infeasible, a solve slower than
the time budget, a "solved" answer that is wrong) must make the step fall back by the
documented policy (the previous plan shifted while one is left, then the clipped
unconstrained solution), the run must go on, and the result must record each fallback.
With ``strict=True`` the first fault raises :class:`mpcarm.SolverError`
(:class:`mpcarm.InfeasibleError` for the infeasible one).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import mpcarm.solvers as solvers
from mpcarm import Arm, InfeasibleError, MpcarmError, SolverError
from mpcarm.control.mpc import FALLBACK_CLIPPED, FALLBACK_SHIFTED, MPC
from mpcarm.problem import load_problem, problem_from_dict
from mpcarm.references import JointReference
from mpcarm.simulation import simulate
from mpcarm.solvers import Backend, Solution, Status

pytest.importorskip("clarabel")

PROBLEMS = __import__("pathlib").Path(__file__).resolve().parent.parent / "problems"
N = 5  # horizon of the tests: a plan covers N steps, so N - 1 shifted fallbacks are possible
KINDS = ("raise", "nan", "malformed", "infeasible", "slow", "wrong")


class FaultyBackend(Backend):
    """Clarabel with faults injected on chosen solve calls (0-based, counted over its life).

    Parameters
    ----------
    faults : dict of int to str
        Solve call index -> fault kind (one of ``KINDS``).
    sleep : float
        Seconds a ``"slow"`` solve sleeps.
    """

    name = "faulty"
    supports_warm_start = True

    def __init__(self, settings=None, faults=None, sleep=0.05) -> None:  # noqa: ANN001
        super().__init__(settings)
        from mpcarm.solvers.clarabel_ import ClarabelBackend

        self.inner = ClarabelBackend(settings)
        self.preferred_formulation = self.inner.preferred_formulation
        self.faults = dict(faults or {})
        self.sleep = sleep
        self.calls = 0
        self.injected: list[tuple[int, str]] = []

    def setup(self, qp):  # noqa: ANN001, ANN201
        self.qp = qp
        self.inner.setup(qp)

    def update(self, qp):  # noqa: ANN001, ANN201
        self.qp = qp
        self.inner.update(qp)

    def warm_start(self, x, y=None):  # noqa: ANN001, ANN201
        self.inner.warm_start(x, y)

    def solve(self) -> Solution:
        call, self.calls = self.calls, self.calls + 1
        kind = self.faults.get(call)
        if kind is not None:
            self.injected.append((call, kind))
        if kind == "raise":
            raise RuntimeError("injected solver crash")
        sol = self.inner.solve()
        if kind == "nan":
            sol.x = np.full_like(sol.x, np.nan)
        elif kind == "malformed":
            sol.x = np.zeros(3)
        elif kind == "infeasible":
            sol = Solution(status=Status.PRIMAL_INFEASIBLE)
        elif kind == "slow":
            time.sleep(self.sleep)
        elif kind == "wrong":  # claims "solved", but the answer is far off
            sol.x = sol.x + 50.0
            sol.status = Status.SOLVED
        return sol


@pytest.fixture
def faulty():
    """Register "faulty" with a fault plan set by the test; yields the list of made backends."""
    made: list[FaultyBackend] = []
    plan: dict = {"faults": {}, "sleep": 0.05}

    def factory(settings):  # noqa: ANN001, ANN202
        be = FaultyBackend(settings, faults=plan["faults"], sleep=plan["sleep"])
        made.append(be)
        return be

    solvers.register("faulty", factory)
    yield plan, made
    solvers._registry.pop("faulty", None)


def _short_problem(time_budget: float | None = None, soft: bool = True) -> object:
    """A 2 cm line at point T, Ts = 10 ms, horizon N: about 80 steps."""
    data = {
        "name": "short",
        "path": {"point": "T", "start": [0.45, -0.15, 0.45, -0.3, 0.0],
                 "segments": [{"type": "line", "to": [0.45, -0.13, 0.45, -0.3, 0.0]}],
                 "limits": {"v_max": 0.08, "a_max": 0.3, "j_max": 3.0}, "hold_start": 0.05, "hold_end": 0.05},
        "mpc": {"Ts": 0.01, "horizon": N, "solver": "faulty", "weights": {"qy": 1.0, "qu": 0.001}},
    }
    if time_budget is not None:
        data["mpc"]["time_budget"] = time_budget
    if not soft:
        data["limits"] = {"soft": {"torque": False, "velocity": False, "position": False}}
    return problem_from_dict(data)


@pytest.fixture(scope="module")
def short_reference() -> JointReference:
    from mpcarm.references import make_reference

    p = _short_problem()
    return make_reference(Arm(p.controller_arm()), p.path, p.path_limits, Ts=p.Ts, hold_start=p.hold_start,
                          hold_end=p.hold_end)


def _expected(faulty_steps: set[int], K: int) -> list[str]:
    """The statuses the fallback policy gives for faults on ``faulty_steps`` of K steps."""
    out, left = [], 0  # left: rows of the last good plan still unused
    for k in range(K):
        if k in faulty_steps:
            if left > 1:
                left -= 1
                out.append(FALLBACK_SHIFTED)
            else:
                left = 0
                out.append(FALLBACK_CLIPPED)
        else:
            left = N
            out.append("solved")
    return out


# simulate() prepares the controller on a twin (MPC.prepare), whose backend is another instance: step k of the
# run is solve call k of the run's backend, the first one made (made[0]; the twin's and hard versions' after it).
CASES = {
    "raise": {3},
    "nan": {0, 1},
    "malformed": {10},
    "infeasible": {5, 6, 7},
    "slow": {20},
    "wrong": {2, 30},
}


@pytest.mark.parametrize("kind", KINDS)
def test_fault_falls_back_and_is_recorded(faulty, short_reference, kind) -> None:
    plan, made = faulty
    steps = CASES[kind]
    plan["faults"] = {k: kind for k in steps}
    budget = 0.02 if kind == "slow" else None
    res = simulate(_short_problem(time_budget=budget), reference=short_reference)
    K = len(res.status)
    want = _expected(steps, K)
    got = [str(s) if not str(s).startswith("solved") else "solved" for s in res.status]
    assert got == want
    assert res.fallbacks == len(steps)
    summ = res.summary()
    assert summ["fallbacks"] == len(steps)
    n_clipped = want.count(FALLBACK_CLIPPED)
    assert summ["statuses"].get(FALLBACK_CLIPPED, 0) == n_clipped
    assert summ["statuses"].get(FALLBACK_SHIFTED, 0) == len(steps) - n_clipped
    assert np.all(np.isfinite(res.tau_applied)) and np.all(np.isfinite(res.q))
    assert summ["cartesian_max_mm"] < 5.0  # single faults do not wreck the tracking
    assert sorted(c for c, _ in made[0].injected) == sorted(plan["faults"])


def test_consecutive_faults_exhaust_the_plan(faulty, short_reference) -> None:
    """N + 2 faults in a row: N - 1 shifted fallbacks, then clipped ones."""
    plan, _ = faulty
    steps = set(range(10, 10 + N + 2))
    plan["faults"] = {k: "raise" for k in steps}
    res = simulate(_short_problem(), reference=short_reference)
    statuses = [str(s) for s in res.status[10:10 + N + 2]]
    assert statuses == [FALLBACK_SHIFTED] * (N - 1) + [FALLBACK_CLIPPED] * 3
    assert str(res.status[10 + N + 2]).startswith("solved")  # the solver is set up again
    assert res.fallbacks == N + 2
    assert np.all(np.isfinite(res.q))


def test_every_step_faulty_still_runs(faulty, short_reference) -> None:
    """A backend that never works: every step is a clipped fallback, the run completes."""
    plan, _ = faulty
    plan["faults"] = {k: "raise" for k in range(10_000)}
    res = simulate(_short_problem(), reference=short_reference)
    assert set(map(str, res.status)) == {FALLBACK_CLIPPED}
    assert res.fallbacks == len(res.status)
    assert np.all(np.abs(res.tau_applied) <= res.limits.tau_max + 1e-12)
    assert np.all(np.isfinite(res.q))


@pytest.mark.parametrize("kind", KINDS)
def test_mpc_step_reason_and_kind(faulty, short_reference, kind) -> None:
    """MPC.step directly: the fault on step 1 is shifted, on step 0 clipped; reason says why."""
    plan, _ = faulty
    plan["faults"] = {0: kind, 2: kind}
    arm = Arm.default()
    ctrl = MPC(arm, horizon=N, Ts=0.01, solver="faulty", time_budget=0.02 if kind == "slow" else None)
    ref = short_reference
    statuses, reasons = [], []
    for k in range(4):
        r = ctrl.step(ref.x0, ref.window(k, N))
        statuses.append(r.status)
        reasons.append(r.fallback_reason)
        assert np.all(np.isfinite(r.tau)) and np.all(np.isfinite(r.U)) and r.U.shape == (N, 5)
    assert statuses == [FALLBACK_CLIPPED, "solved", FALLBACK_SHIFTED, "solved"]
    assert reasons[1] == reasons[3] == ""
    expect = {"raise": "exception: RuntimeError", "nan": "non-finite", "malformed": "malformed",
              "infeasible": "status primal_infeasible", "slow": "time budget", "wrong": "KKT check"}[kind]
    assert expect in reasons[0] and expect in reasons[2]


@pytest.mark.parametrize("kind", KINDS)
def test_strict_raises_on_first_fault(faulty, short_reference, kind) -> None:
    plan, _ = faulty
    plan["faults"] = {3: kind}
    ctrl = MPC(Arm.default(), horizon=N, Ts=0.01, solver="faulty", strict=True,
               time_budget=0.02 if kind == "slow" else None)
    ref = short_reference
    for k in range(3):
        assert not ctrl.step(ref.x0, ref.window(k, N)).fallback
    want = InfeasibleError if kind == "infeasible" else SolverError
    with pytest.raises(want) as info:
        ctrl.step(ref.x0, ref.window(3, N))
    err = info.value
    assert isinstance(err, MpcarmError) and isinstance(err, RuntimeError)
    assert err.solver == "faulty" and err.step == 3
    status = {"raise": "exception", "nan": "non_finite", "malformed": "non_finite", "infeasible": "primal_infeasible",
              "slow": "time_budget", "wrong": "kkt"}[kind]
    assert err.status == status
    if kind == "infeasible":
        assert isinstance(err, ValueError)
        assert "soften" in str(err)


def test_strict_simulate_raises(faulty, short_reference) -> None:
    plan, _ = faulty
    plan["faults"] = {4: "nan"}
    with pytest.raises(SolverError) as info:
        simulate(_short_problem(), reference=short_reference, strict=True)
    assert info.value.step == 4  # call 4 of the run's backend (prepare's twin has its own)


def test_kkt_check_off_lets_a_wrong_answer_through(faulty, short_reference) -> None:
    """The wrong answer is caught only by the KKT check (it is finite and "solved")."""
    plan, _ = faulty
    plan["faults"] = {1: "wrong"}
    ref = short_reference
    on = MPC(Arm.default(), horizon=N, Ts=0.01, solver="faulty")
    on.step(ref.x0, ref.window(0, N))
    assert on.step(ref.x0, ref.window(1, N)).status == FALLBACK_SHIFTED
    plan["faults"] = {1: "wrong"}
    off = MPC(Arm.default(), horizon=N, Ts=0.01, solver="faulty", check_kkt=False)
    off.step(ref.x0, ref.window(0, N))
    assert off.step(ref.x0, ref.window(1, N)).status == "solved"


def test_kkt_check_on_the_dense_mirrors_catches_a_wrong_answer(short_reference) -> None:
    """With a backend that reads QP.A_dense (as daqp does), the check runs on the dense mirrors."""
    from mpcarm.solvers.daqp_ import DAQPBackend

    class WrongDense(DAQPBackend):
        wrong_at = 1

        def solve(self) -> Solution:
            sol = super().solve()
            self.calls = getattr(self, "calls", 0) + 1
            if self.calls - 1 == self.wrong_at:
                sol.x = sol.x + 50.0  # as the "wrong" fault: finite, "solved", far off
            return sol

    ref = short_reference
    ctrl = MPC(Arm.default(), horizon=N, Ts=0.01, solver="daqp")
    ctrl.backend = WrongDense(ctrl.backend.settings)
    ctrl.step(ref.x0, ref.window(0, N))
    assert ctrl.last_qp.A_dense is not None  # the builder fills the mirrors for this backend
    r = ctrl.step(ref.x0, ref.window(1, N))
    assert r.status == FALLBACK_SHIFTED and "KKT check" in r.fallback_reason
    assert ctrl.step(ref.x0, ref.window(2, N)).status == "solved"


def test_real_infeasible_qp_strict(short_reference) -> None:
    """A truly infeasible QP (hard torque limits far below gravity): InfeasibleError."""
    from mpcarm.control.constraints import LimitSettings

    lim = LimitSettings(tau_max=1e-3, soft={"torque": False, "velocity": False, "position": False})
    ref = short_reference
    ctrl = MPC(Arm.default(), horizon=N, Ts=0.01, solver="clarabel", limits=lim, strict=True)
    with pytest.raises(InfeasibleError) as info:
        ctrl.step(ref.x0, ref.window(0, N))
    assert info.value.status == "primal_infeasible" and info.value.step == 0
    loose = MPC(Arm.default(), horizon=N, Ts=0.01, solver="clarabel", limits=lim)
    r = loose.step(ref.x0, ref.window(0, N))
    assert r.status == FALLBACK_CLIPPED and "primal_infeasible" in r.fallback_reason
    assert np.all(np.abs(r.tau) <= 1e-3 + 1e-12)


@pytest.mark.slow
def test_paper_demo_with_faults(faulty) -> None:
    """The whole paper demo (horizon 8) with a fault of each kind every 50 steps."""
    plan, _ = faulty
    problem = load_problem(PROBLEMS / "paper_demo.toml")
    steps = {50 * (i + 1): KINDS[i % len(KINDS)] for i in range(10)}
    plan["faults"] = dict(steps)
    plan["sleep"] = 0.4  # the slow fault far beyond the budget, and the budget far beyond a normal solve
    from dataclasses import replace  # (on a loaded machine a 20 ms budget failed ordinary solves too)

    res = simulate(replace(problem, solver="faulty", horizon=8, time_budget=0.2))
    fell = {int(k) for k in np.flatnonzero(np.char.startswith(res.status, "fallback"))}
    assert fell == set(steps)
    assert all(str(res.status[k]) == FALLBACK_SHIFTED for k in steps)
    assert res.summary()["cartesian_max_mm"] < 5.0
