"""Soft limits made exact (mpcarm.control.soft): the hard version where a slack comes out positive.

Truth is independent of the mechanism: the KKT conditions of the soft QP, the hard QP solved by
DAQP, and closed loops run with the same limits hard.
"""

from __future__ import annotations

import dataclasses as dc
import warnings
from pathlib import Path

import numpy as np
import pytest

from mpcarm import Arm
from mpcarm.control import MPC
from mpcarm.control import soft as soft_mod
from mpcarm.control.constraints import LimitSettings, limit_groups
from mpcarm.control.estimation import EstimatorSettings
from mpcarm.exceptions import ParameterError
from mpcarm.problem import load_problem
from mpcarm.qp import Layout, make_builder
from mpcarm.simulation import simulate
from mpcarm.simulation.plant import Plant
from mpcarm.solvers import SolverSettings, available, get_backend

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
# every constrained route that the agreement tests cross-check on captured QPs, and riccati; each on its
# preferred formulation, the native exact ones on both
ROUTES = [b for b in ("osqp", "clarabel", "daqp", "riccati", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp",
                      "qpsolvers:quadprog", "qpsolvers:highs", "cvxpy:DAQP", "cvxpy:OSQP") if b in available()]
PAIRS = [(b, get_backend(b).preferred_formulation) for b in ROUTES]
PAIRS += [(b, f) for b in ("daqp", "clarabel") if b in ROUTES for f in ("condensed", "sparse")
          if (b, f) not in PAIRS]
# Routes that fail on this step's hard version (measured by the test below; the controller's acceptance
# check rejects their answer, so the step keeps its soft plan, reported "bent" with the reason)
HARD_FAILURES = {
    ("cvxpy:OSQP", "sparse"): "CVXPY's OSQP returns z = 0 as 'solved' on the hard sparse QP (no slacks, q = 0)",
    ("qpsolvers:highs", "condensed"): ("HiGHS' QP solver stalls on the hard condensed QP of this step (objective "
                                       "unchanged from iteration 70 000 on) and stops at the 200 000-iteration limit"),
}
# The step's QP is flat in U (qu = 1e-3 against binding rate limits): KKT points to 1e-10 differ in U by
# ~1e-4 between exact solvers (their objectives by ~1e-10): U is compared at U_TOL, J at J_TOL
U_TOL, J_TOL = 1e-3, 1e-8


def _demo_rate_limited(payload: float = 0.2, frac: float = 1 / 6, mode: str = "penalty"):  # noqa: ANN202
    """paper_demo with a soft rate limit of ``frac`` of what the reference's acceleration ramps ask, per joint."""
    p = load_problem(PROBLEMS / "paper_demo.toml")
    ref = p.make_reference(Arm(p.controller_arm()))
    need = np.abs(np.diff(np.diff(ref.qd, axis=0), axis=0)).max(axis=0) / p.Ts
    lim = dc.replace(p.limits, du_max=np.maximum(need * frac, 1e-3), soft={**p.limits.soft, "du": True},
                     soft_mode=mode)
    return dc.replace(p, limits=lim, simulation=dc.replace(p.simulation, payload=payload)), ref


#: The estimator of the bent step: the steady-state filter started at d = 0 (``initial_d = 0``) with a slow
#: random walk, so that at the second step the payload's disturbance is not yet compensated
#: (the default start estimates it from the first samples, and then the hard version is infeasible).
SLOW_ESTIMATOR = EstimatorSettings(initial_d=0.0, process_d=1e-3)


@pytest.fixture(scope="module")
def bent_step():
    """A step whose soft solve bends the rate limit although the hard version is feasible.

    The demo, N = 10, a rate limit a sixth of what the reference asks, 0.2 kg unknown: at its second
    step the hard version's multipliers of joint 4's rate rows sum to several times the base ``l1``.
    """
    p, ref = _demo_rate_limited()
    p = dc.replace(p, estimator=SLOW_ESTIMATOR)
    arm = Arm(p.controller_arm())
    ctrl = MPC(arm, horizon=10, Ts=p.Ts, weights=p.weights, solver="daqp", limits=p.limits, estimator=p.estimator,
               settings=SolverSettings.tight("daqp"))
    ctrl.preview_reference(ref.q)  # (as a simulation does: the rate-aware terminal weight from the first step)
    plant = Plant(Arm(p.plant_arm()), p.Ts, p.simulation.substeps)
    x = ref.x0.copy()
    states = []
    for k in range(2):
        states.append((x.copy(), ref.window(k, 10)))
        r = ctrl.step(x, ref.window(k, 10))
        x, _ = plant.step(x, np.clip(r.tau, -ctrl.limits.tau_max, ctrl.limits.tau_max))
    assert r.soft_limits == soft_mod.BENT  # the penalty alone bends it
    return p, ctrl.layout, ctrl.last_problem, states


def _err(U: np.ndarray, U_ref: np.ndarray) -> float:
    """Relative difference of two plans, floor 1 rad/s^2 (as the agreement tests)."""
    return float(np.linalg.norm(U - U_ref) / max(np.linalg.norm(U_ref), 1.0))


def _hard_truth(layout: Layout, pb, form: str) -> tuple[np.ndarray, float]:  # noqa: ANN001
    """The hard version's plan and J by DAQP through qpsolvers (dual active set, exact once its set is found)."""
    hard = make_builder(form, layout, hard=True)
    qp = hard.update(pb)
    be = get_backend("qpsolvers:daqp", SolverSettings.tight())
    be.setup(qp)
    sol = be.solve()
    assert sol.status.ok
    return qp.inputs(sol.x), qp.objective(sol.x)


def test_the_hard_builder_is_the_layout_with_every_group_hard(bent_step) -> None:
    p, layout, pb, _ = bent_step
    hard_layout = Layout(layout.horizon, layout.Ts, layout.qy, layout.qu,
                         limit_groups(dc.replace(p.limits.resolved(p.arm), soft={g: False for g in p.limits.soft})),
                         layout.terminal_cost, layout.terminal_size)
    for form in ("condensed", "sparse"):
        a = make_builder(form, layout, hard=True).update(pb).copy()
        b = make_builder(form, hard_layout).update(dc.replace(pb, layout=hard_layout))
        assert a.n == b.n and a.m == b.m and a.s_slice.stop == a.s_slice.start
        for name in ("q", "l", "u"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a.A != b.A).nnz == 0 and (a.P != b.P).nnz == 0


def test_the_penalty_alone_is_not_exact_at_this_step(bent_step) -> None:
    # the shared slack's l1 against the sum of its rows' multipliers in the hard version
    _, layout, pb, _ = bent_step
    qp = make_builder("sparse", layout).update(pb)
    hv = soft_mod.HardVersion(make_builder("sparse", layout), "daqp", SolverSettings.tight("daqp"))
    hqp, hsol, rej = hv.solve(pb, None, None, True)
    assert rej is None
    need = hv.needed_l1(hsol.y, hqp.scale)
    assert np.max(need - hv.base_l1) > 0  # some joint's multipliers sum past l1
    be = get_backend("qpsolvers:daqp", SolverSettings.tight())
    be.setup(qp)
    s = soft_mod.slacks(qp, be.solve().x)
    assert np.any(s > hv.tolerance)


@pytest.mark.parametrize("backend, form", PAIRS, ids=[f"{b}-{f}" for b, f in PAIRS])
def test_the_exact_soft_solution_is_the_hard_one(bent_step, backend: str, form: str) -> None:
    _, layout, pb, _ = bent_step
    settings = SolverSettings.tight(backend)
    soft_b = make_builder(form, layout)
    be = get_backend(backend, settings)
    soft_b.want_dense = be.uses_dense_form
    qp = soft_b.update(pb)
    hv = soft_mod.HardVersion(soft_b, backend, settings, want_dense=be.uses_dense_form)
    hqp, hsol, rej = hv.solve(pb, None, None, True)
    if (backend, form) in HARD_FAILURES:
        assert rej is not None  # still failing: the note above stays true
        pytest.skip(HARD_FAILURES[(backend, form)])
    assert rej is None, rej
    U_hard, J_hard = _hard_truth(layout, pb, form)
    assert _err(hqp.inputs(hsol.x), U_hard) <= U_TOL
    assert hqp.objective(hsol.x) == pytest.approx(J_hard, rel=J_TOL)
    if hsol.y is None:
        pytest.skip(f"{backend} returns no multipliers: the weights cannot be raised")
    hv.raise_weights(hsol.y, qp)
    assert np.all(soft_b.slack_l1 >= hv.base_l1)
    # the lifted hard solution satisfies the KKT conditions of the soft QP with the raised weights
    z, y = hv.lift(qp, hsol.x, hsol.y)
    res = qp.residuals(z, y)
    scale = 1 + np.max(np.abs(qp.q))  # (the tolerances of the agreement tests, tests/test_constrained.py)
    assert np.all(z[qp.s_slice] == 0.0)
    assert res["primal"] <= 1e-6 * (1 + np.max(np.abs(qp.A @ z)))
    assert res["dual"] <= 1e-4 * scale and res["complementarity"] <= 1e-4 * scale
    assert res["dual_sign"] <= 1e-6 * scale
    assert np.all(y[-hv.soft.ns:] <= 0.0)  # the slacks' own rows: at their lower bound, with its sign
    # and the backend itself, on the soft QP with the raised weights: zero slacks, the hard plan
    be.setup(qp)
    sol = be.solve()
    assert sol.status.ok
    assert np.all(soft_mod.slacks(qp, sol.x) <= hv.tolerance)
    assert _err(qp.inputs(sol.x), U_hard) <= U_TOL
    assert qp.objective(sol.x) == pytest.approx(J_hard, rel=J_TOL)


@pytest.mark.parametrize("solver", ["daqp", "riccati", "clarabel"])
def test_the_controller_holds_what_the_hard_controller_plans(bent_step, solver: str) -> None:
    p, _, _, states = bent_step
    arm = Arm(p.controller_arm())
    ref_q = p.make_reference(arm).q  # (the fixture's preview)
    out = {}
    for mode, limits in (("exact", dc.replace(p.limits, soft_mode="exact")),
                         ("hard", dc.replace(p.limits, soft={g: False for g in p.limits.soft}))):
        ctrl = MPC(arm, horizon=10, Ts=p.Ts, weights=p.weights, solver=solver, limits=limits, estimator=p.estimator,
                   settings=SolverSettings.tight(solver))
        ctrl.preview_reference(ref_q)
        out[mode] = [ctrl.step(x, w) for x, w in states]
        if mode == "exact":
            qp, z, y, tol = ctrl.last_qp, ctrl._z, ctrl._y, soft_mod.slack_tolerance(ctrl.builder)
    assert out["exact"][1].soft_limits == soft_mod.HELD and out["exact"][1].status == "solved"
    # (Clarabel: its first plans differ in U within U_TOL, which moves the second step's problem: J to 1e-4)
    j_tol = 1e-4 if solver == "clarabel" else J_TOL
    for a, b in zip(out["exact"], out["hard"], strict=True):
        assert _err(a.U.ravel(), b.U.ravel()) <= U_TOL
        assert a.cost == pytest.approx(b.cost, rel=j_tol, abs=1e-8)  # (at rest J = 0: an interior point gap)
    # the step's soft QP (its weights raised) has that plan, zero slacks, as a KKT point
    assert np.all(np.abs(soft_mod.slacks(qp, z)) <= tol)
    res = qp.residuals(z, y)
    assert res["dual"] <= 1e-6 * (1 + np.max(np.abs(qp.q))) and res["dual_sign"] <= 1e-9 * (1 + np.max(np.abs(qp.q)))


def test_an_infeasible_hard_version_leaves_the_soft_plan_and_says_so() -> None:
    # joint 1 turns faster than its limit and its weak drive cannot brake in time: the hard version
    # is infeasible (tests/test_constrained.py), the soft plan bends the speed limit
    arm = Arm.default()
    lim = LimitSettings(tau_max=np.array([0.2, 216, 81.5, 20.7, 15]))
    x = np.concatenate([[0.2, -0.5, 1.2, 0.3, 0.1], [0.8, 0, 0, 0, 0]])
    w = np.tile(x[:5], (10, 1))
    res = {}
    for mode in ("exact", "penalty"):
        ctrl = MPC(arm, horizon=10, Ts=0.01, solver="daqp", limits=dc.replace(lim, soft_mode=mode), estimator=None)
        res[mode] = ctrl.step(x, w)
        assert res[mode].soft_limits == soft_mod.BENT
    assert "hard version" in res["exact"].soft_detail and "infeasible" in res["exact"].soft_detail
    assert res["penalty"].soft_detail == ""
    np.testing.assert_allclose(res["exact"].U, res["penalty"].U, rtol=0, atol=1e-9)


def test_soft_mode_is_checked_and_read_from_problem_files(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="soft_mode"):
        LimitSettings(soft_mode="strict")
    text = (PROBLEMS / "limits_fast_move.toml").read_text().replace("arms/default.toml", "default")
    f = tmp_path / "p.toml"
    f.write_text(text.replace("[limits]\n", "[limits]\nsoft_mode = \"penalty\"\n"))
    assert load_problem(f).limits.soft_mode == "penalty"
    assert load_problem(PROBLEMS / "limits_fast_move.toml").limits.soft_mode == "exact"


# -- closed loop: the soft groups hold wherever the hard version is feasible --------------------------
TOL = {"velocity": 1e-3, "position": 1e-3, "du": 1e-6}
"""What counts as bent: rad/s, rad, rad/s^2 per step past the limit the QP enforces (SimulationResult.limit_excess)."""

# (problem, N, rate limit: a fraction of the ramps or rad/s^2 per step, unknown payload kg, solver), path time law.
# Under a rate limit that binds, an unknown payload makes the hard version infeasible at the start of a run
# (the arm sags faster than the rate limit lets the moves compensate): the members with a payload are those
# whose speed limit binds (the fast move at long horizons), the rate-limit members carry none.
HOLDS = {
    "demo-N5-rate1/12": ("paper_demo", 5, 1 / 12, 0.0, "daqp"),
    "demo-N10-rate1/10": ("paper_demo", 10, 1 / 10, 0.0, "daqp"),
    "demo-N20-rate1/6": ("paper_demo", 20, 1 / 6, 0.0, "daqp"),
    "fast-N80-payload": pytest.param(("limits_fast_move", 80, 20.0, 0.2, "riccati"), marks=pytest.mark.slow),
    "fast-N160-payload": pytest.param(("limits_fast_move", 160, 20.0, 0.2, "riccati"), marks=pytest.mark.slow),
}
INFEASIBLE = ("paper_demo", 10, 1 / 6, 0.2, "daqp")  # a rate limit a sixth of the ramps, 0.2 kg unknown
_RUNS: dict[tuple, dict] = {}


def _member_runs(member: tuple) -> dict:
    """The member's closed loop with the groups hard, soft exact and soft with the penalty alone (run once)."""
    if member in _RUNS:
        return _RUNS[member]
    name, N, du, payload, solver = member
    p = load_problem(PROBLEMS / f"{name}.toml")
    p = dc.replace(p, reference=dc.replace(p.reference, time_law="path"),
                   simulation=dc.replace(p.simulation, payload=payload))
    ref = p.make_reference(Arm(p.controller_arm()))
    need = np.abs(np.diff(np.diff(ref.qd, axis=0), axis=0)).max(axis=0) / p.Ts
    du_max = np.maximum(need * du, 1e-3) if du < 1 else np.full(5, du)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for mode in ("hard", "exact", "penalty"):
            lim = dc.replace(p.limits, du_max=du_max, soft_mode="penalty" if mode == "penalty" else "exact",
                             soft={g: (v or g == "du") and mode != "hard" for g, v in p.limits.soft.items()})
            out[mode] = simulate(dc.replace(p, limits=lim), solver=solver, horizon=N, reference=ref)
    _RUNS[member] = out
    return out


@pytest.fixture(scope="module")
def member_runs():
    """The closed loops of the members, each run once for the module's tests."""
    yield _member_runs
    _RUNS.clear()


def _excess(r) -> dict[str, float]:  # noqa: ANN001
    return {g: float(np.max(v)) for g, v in r.limit_excess().items()}


@pytest.mark.parametrize("member", list(HOLDS.values()), ids=list(HOLDS))
def test_soft_limits_hold_wherever_the_hard_version_is_feasible(member_runs, member) -> None:  # noqa: ANN001
    runs = member_runs(member)
    hard, exact = runs["hard"], runs["exact"]
    assert hard.fallbacks == 0 and hard.diverged is None  # the hard version was feasible at every step
    assert exact.fallbacks == 0 and not np.any(exact.soft_limits == soft_mod.BENT)
    e_hard, e_exact = _excess(hard), _excess(exact)
    for g, tol in TOL.items():  # past the QP's limit by no more than the hard run's own (model) error
        assert e_exact[g] <= max(e_hard[g], 0.0) + tol, (g, e_exact[g], e_hard[g])
    s = exact.summary()
    assert s["soft_mode"] == "exact" and s["soft_steps"]["bent"] == 0
    assert s["du_limit_excess"] <= TOL["du"]  # the rate limit, against du_max itself


@pytest.mark.parametrize("member", list(HOLDS.values()), ids=list(HOLDS))
def test_the_penalty_alone_bends_them_there(member_runs, member) -> None:  # noqa: ANN001
    # (the members are cases where the fixed penalty is not exact: the test above has something to hold)
    runs = member_runs(member)
    e_hard, e_pen = _excess(runs["hard"]), _excess(runs["penalty"])
    assert any(e_pen[g] > max(e_hard[g], 0.0) + tol for g, tol in TOL.items())
    assert np.any(runs["penalty"].soft_limits == soft_mod.BENT) and runs["exact"].summary()["soft_steps"]["held"] > 0


def test_where_the_hard_version_is_infeasible_the_summary_says_what_bent(member_runs) -> None:  # noqa: ANN001
    import json

    runs = member_runs(INFEASIBLE)
    assert runs["hard"].fallbacks > 0  # the limits cannot all be kept
    r = runs["exact"]
    s = json.loads(json.dumps(r.summary()))  # summary.json stays serialisable
    assert r.fallbacks == 0 and s["soft_steps"]["bent"] > 0
    bends = s["soft_limit_bends"]
    assert bends and {b["group"] for b in bends} <= {"velocity", "position", "du"}
    exc = r.limit_excess()
    for b in bends:  # each entry is what the trajectories show
        col = exc[b["group"]][:, b["joint"] - 1]
        assert b["max_excess"] == pytest.approx(float(col.max()))
        assert b["duration_s"] == pytest.approx(np.sum(col > TOL[b["group"]]) * r.problem.Ts)
        assert b["unit"] in ("rad/s", "rad", "rad/s^2 per step")
    assert s["du_limit_excess"] == pytest.approx(float(exc["du"].max()))
