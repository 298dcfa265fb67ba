"""The "riccati" backend (issue #15): its optimum against DAQP's, its KKT residuals, infeasibility, edge cases.

Independent truths: DAQP (dual active set, exact once its active set is found) on the condensed QP
of the same stage problem (or on the same sparse QP where the stages differ), the safeguard's KKT
residuals on the sparse QP the backend solved, and a closed loop run with daqp.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import closed_loops
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from qp_support import model_blocks

from mpcarm import Arm
from mpcarm.control import safeguard
from mpcarm.exceptions import ParameterError
from mpcarm.problem import load_problem
from mpcarm.qp import QP, Layout, StageProblem, make_builder
from mpcarm.qp.limits import PositionLimit, RateLimit, TorqueLimit, VelocityLimit
from mpcarm.simulation import simulate
from mpcarm.solvers import SolverSettings, Status, available, get_backend

ARM = Arm.default()
TS = 0.01
PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
TOL = 1e-6
"""Agreement with DAQP: ``|U - U_daqp| <= TOL max(|U_daqp|, 1)`` (2-norms) and the objective to TOL relative."""


def _blocks(x: np.ndarray) -> tuple[np.ndarray, ...]:
    return model_blocks(ARM, x, TS)


def _groups(rng: np.random.Generator, x0: np.ndarray, g: np.ndarray, width: float,
            soft: np.ndarray) -> tuple:
    """The four limit groups around the state ``x0``, ``width`` times a typical range (small: active)."""
    return (TorqueLimit(-np.abs(g) - 20 * width, np.abs(g) + 20 * width, soft=bool(soft[0])),
            VelocityLimit(np.full(5, -0.3 * width), np.full(5, 0.3 * width), soft=bool(soft[1])),
            PositionLimit(x0[:5] - 0.2 * width, x0[:5] + 0.2 * width, soft=bool(soft[2])),
            RateLimit(np.full(5, -20 * width), np.full(5, 20 * width), soft=bool(soft[3])))


def _random_problem(rng: np.random.Generator, N: int, terminal: int, u_prev: bool, width: float,
                    soft: np.ndarray) -> StageProblem:
    """A step's problem at a random state, with random weights, limits and terminal weight."""
    x0 = np.concatenate([rng.uniform(-1, 1, 5), rng.uniform(-0.5, 0.5, 5)])
    E, p1, p2, M, g = _blocks(x0)
    layout = Layout(N, TS, rng.uniform(0.5, 2, 5), rng.uniform(1e-3, 1e-2, 5), _groups(rng, x0, g, width, soft),
                    terminal_cost=terminal > 0, terminal_size=terminal or 10)
    w = x0[:5] + np.linspace(0, 1, N)[:, None] * rng.uniform(-0.5, 0.5, 5)
    P_N = None
    if terminal:  # PSD, of the size of a DARE weight: the angles' weight, a smaller speeds' and moves'
        L = np.diag(np.r_[layout.qy * 3, np.full(5, 0.1), layout.qu * 3][:terminal]) @ rng.normal(size=(terminal,) * 2)
        P_N = L @ L.T
    return StageProblem.frozen(layout, x0, w, E, p1, p2, M, g, u_prev=5 * rng.normal(size=5) if u_prev else None,
                               P_N=P_N)


def _daqp(qp: QP):  # noqa: ANN202
    be = get_backend("daqp", SolverSettings.tight("daqp"))
    be.setup(qp)
    return be.solve()


def _infeasible(qp: QP, ref) -> bool:  # noqa: ANN001
    """DAQP's answer is infeasible; where DAQP fails (it does on some nearly singular QPs), Clarabel's."""
    if ref.status.ok:
        return False
    if ref.status is Status.PRIMAL_INFEASIBLE:
        return True
    be = get_backend("clarabel", SolverSettings.tight("clarabel"))
    be.setup(qp)
    return be.solve().status is Status.PRIMAL_INFEASIBLE


def _riccati(qp: QP, settings: SolverSettings | None = None):  # noqa: ANN202
    be = get_backend("riccati", settings or SolverSettings.tight("riccati"))
    be.setup(qp)
    return be.solve()


def _condensed(pb: StageProblem) -> QP:
    b = make_builder("condensed", pb.layout)
    b.want_dense = True
    return b.update(pb)


def _check_against(qp: QP, sol, ref_qp: QP, ref) -> None:  # noqa: ANN001
    """Agreement of a riccati solution of ``qp`` with DAQP's of ``ref_qp`` (the same problem), and its KKT."""
    assert sol.status is Status.SOLVED, sol.raw
    U, U_ref = qp.inputs(sol.x), ref_qp.inputs(ref.x)
    assert np.linalg.norm(U - U_ref) <= TOL * max(np.linalg.norm(U_ref), 1.0)
    J, J_ref = qp.objective(sol.x), ref_qp.objective(ref.x)
    assert J == pytest.approx(J_ref, rel=TOL, abs=1e-9)
    assert sol.obj == pytest.approx(0.5 * sol.x @ qp.hess_dot(sol.x) + qp.q @ sol.x, rel=1e-12, abs=1e-15)
    primal, u_scale, dual, q_scale, with_dual = safeguard.kkt_residuals(qp, sol)
    assert with_dual
    assert primal <= 1e-8 * u_scale and dual <= 1e-8 * q_scale
    res = qp.residuals(sol.x, sol.y)
    assert res["complementarity"] <= 1e-8 * q_scale and res["dual_sign"] == 0.0


def test_the_backend_is_registered_with_a_profile():
    assert "riccati" in available()
    be = get_backend("riccati")
    assert be.preferred_formulation == "sparse"
    assert be.settings.eps_abs == SolverSettings.default("riccati").eps_abs


def test_it_agrees_with_daqp_on_random_stage_problems():
    # horizons 1..40, hard and soft groups, active and inactive limits, terminal cost none/10/15,
    # u_prev None or given; the infeasible draws must be infeasible for both
    rng = np.random.default_rng(15)
    solved = infeasible = 0
    for trial in range(30):
        N = int(rng.integers(1, 41))
        soft = rng.random(4) < 0.5
        pb = _random_problem(rng, N, (0, 10, 15)[trial % 3], trial % 2 == 0, (0.3, 3.0)[trial % 4 >= 2], soft)
        qs, qc = make_builder("sparse", pb.layout).update(pb), _condensed(pb)
        ref, sol = _daqp(qc), _riccati(qs)
        if _infeasible(qs, ref):
            assert sol.status is Status.PRIMAL_INFEASIBLE, (trial, sol.status, sol.raw)
            infeasible += 1
            continue
        _check_against(qs, sol, qc, ref)
        solved += 1
    assert solved >= 20 and infeasible >= 1


def test_it_agrees_with_daqp_when_the_stages_differ():
    # the LTV prediction's problems: one model per stage (the sparse QP only; DAQP on the same QP)
    rng = np.random.default_rng(3)
    for N, terminal in ((1, 0), (7, 15), (25, 10)):
        x0 = np.concatenate([rng.uniform(-1, 1, 5), rng.uniform(-0.3, 0.3, 5)])
        xs = [x0 + np.r_[0.05 * i * np.ones(5), np.zeros(5)] for i in range(N)]
        E, p1, p2, M, g = (np.array(t) for t in zip(*(_blocks(x) for x in xs), strict=True))
        groups = _groups(rng, x0, g[0], 0.4, np.array([False, True, False, True]))
        layout = Layout(N, TS, np.ones(5), np.full(5, 2e-3), groups, terminal_cost=terminal > 0,
                        terminal_size=terminal or 10)
        P_N = np.diag(np.r_[np.full(5, 3.0), np.full(5, 0.1), np.full(5, 1e-3)][:terminal]) if terminal else None
        w = x0[:5] + np.linspace(0, 0.4, N)[:, None]
        c = 1e-3 * rng.normal(size=(N, 10))
        pb = StageProblem(layout, x0, w, E, p1, p2, M, g, c=c, u_prev=np.zeros(5), time_invariant=False,
                          u_ref=0.1 * rng.normal(size=(N, 5)), P_N=P_N)
        qs = make_builder("sparse", layout, time_varying=True).update(pb)
        _check_against(qs, _riccati(qs), qs, _daqp(qs))


def test_a_hard_torque_limit_below_gravity_is_primal_infeasible():
    # the arm at rest, joint 2's drive too weak to hold it, its speed held near 0: no input is feasible
    x0 = np.r_[0.2, -0.5, 1.2, 0.3, 0.1, np.zeros(5)]
    E, p1, p2, M, g = _blocks(x0)
    tau = np.abs(g) + 50.0
    tau[1] = 0.5 * abs(g[1])
    groups = (TorqueLimit(-tau, tau), VelocityLimit(np.full(5, -0.01), np.full(5, 0.01)))
    for N in (10, 30):
        layout = Layout(N, TS, np.ones(5), np.full(5, 1e-3), groups)
        pb = StageProblem.frozen(layout, x0, np.tile(x0[:5], (N, 1)), E, p1, p2, M, g)
        assert _daqp(_condensed(pb)).status is Status.PRIMAL_INFEASIBLE
        qs = make_builder("sparse", layout).update(pb)
        for s in (SolverSettings.tight("riccati"), None):
            assert _riccati(qs, s).status is Status.PRIMAL_INFEASIBLE
        soft = Layout(N, TS, np.ones(5), np.full(5, 1e-3), (TorqueLimit(-tau, tau),
                                                             VelocityLimit(np.full(5, -0.01), np.full(5, 0.01),
                                                                           soft=True)))
        pb = replace(pb, layout=soft)
        qs = make_builder("sparse", soft).update(pb)
        _check_against(qs, _riccati(qs), qs, _daqp(qs))  # softened: solved


def test_the_condensed_formulation_is_refused():
    pb = _random_problem(np.random.default_rng(0), 5, 0, True, 1.0, np.zeros(4, bool))
    with pytest.raises(ParameterError, match="sparse"):
        get_backend("riccati").setup(_condensed(pb))


def test_a_controller_asking_riccati_for_the_condensed_formulation_is_refused_not_left_to_fall_back():
    from mpcarm.control import MPC, Weights
    from solvers_bench.grid import excluded

    with pytest.raises(ParameterError, match="sparse formulation only") as err:
        MPC(Arm.default(), horizon=5, Ts=0.01, weights=Weights(), solver="riccati", formulation="condensed")
    assert err.value.field == "formulation"
    assert MPC(Arm.default(), horizon=5, Ts=0.01, weights=Weights(), solver="riccati").formulation == "sparse"
    assert excluded("riccati", "condensed") and not excluded("riccati", "sparse")


def test_an_update_solves_the_new_qp_as_a_fresh_backend_does():
    rng = np.random.default_rng(8)
    pb1 = _random_problem(rng, 12, 15, False, 0.5, np.array([0, 1, 0, 1], bool))
    layout = pb1.layout
    pb2 = replace(pb1, x0=pb1.x0 + np.r_[np.zeros(5), 0.05 * rng.normal(size=5)], u_prev=rng.normal(size=5),
                  w=pb1.w + 0.01)
    b = make_builder("sparse", layout)
    be = get_backend("riccati", SolverSettings.tight("riccati"))
    be.setup(b.update(pb1).copy())
    first = be.solve()
    qp2 = b.update(pb2)
    be.update(qp2)
    again = be.solve()
    fresh = _riccati(qp2)
    assert first.status.ok and again.status.ok
    np.testing.assert_allclose(again.x, fresh.x, rtol=0, atol=1e-12)


# -- edge cases ------------------------------------------------------------------------------------
_EDGE = settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_EDGE
@given(seed=st.integers(0, 2**31), N=st.integers(1, 6), terminal=st.sampled_from([0, 10, 15]),
       u_prev=st.booleans(), soft=st.lists(st.booleans(), min_size=4, max_size=4))
def test_horizons_of_one_to_six_and_free_bounds(seed, N, terminal, u_prev, soft):
    rng = np.random.default_rng(seed)
    pb = _random_problem(rng, N, terminal, u_prev, 1.0, np.array(soft))
    free = tuple(type(gr)(np.full(5, -np.inf), np.full(5, np.inf), soft=gr.soft) for gr in pb.layout.groups)
    for layout in (pb.layout, replace(pb.layout, groups=free)):  # then every bound infinite
        p = replace(pb, layout=layout)
        qs, qc = make_builder("sparse", layout).update(p), _condensed(p)
        ref = _daqp(qc)
        if _infeasible(qs, ref):
            assert _riccati(qs).status is Status.PRIMAL_INFEASIBLE
            continue
        _check_against(qs, _riccati(qs), qc, ref)


@_EDGE
@given(seed=st.integers(0, 2**31), N=st.integers(1, 12), soft=st.booleans())
def test_equal_bounds_and_every_bound_active(seed, N, soft):
    # lower = upper on the rate rows (every move fixed to u_prev: rows of equal bounds, all active),
    # torque and speed limits around that motion wide enough to be feasible
    rng = np.random.default_rng(seed)
    x0 = np.r_[rng.uniform(-1, 1, 5), np.zeros(5)]
    E, p1, p2, M, g = _blocks(x0)
    u_prev = rng.uniform(-1, 1, 5)
    groups = (TorqueLimit(-np.abs(g) - 100, np.abs(g) + 100, soft=soft),
              VelocityLimit(np.full(5, -2.0), np.full(5, 2.0), soft=soft),
              RateLimit(np.zeros(5), np.zeros(5), soft=soft))
    layout = Layout(N, TS, np.ones(5), np.full(5, 1e-3), groups)
    pb = StageProblem.frozen(layout, x0, x0[:5] + np.linspace(0, 0.5, N)[:, None], E, p1, p2, M, g, u_prev=u_prev)
    qs, qc = make_builder("sparse", layout).update(pb), _condensed(pb)
    sol = _riccati(qs)
    _check_against(qs, sol, qc, _daqp(qc))
    if not soft:
        np.testing.assert_allclose(qs.inputs(sol.x).reshape(N, 5), np.tile(u_prev, (N, 1)), atol=1e-8)


# -- captured QPs and the closed loop ------------------------------------------------------------
@pytest.fixture(scope="module")
def fast_move():
    p = load_problem(PROBLEMS / "limits_fast_move.toml")  # every limit on, soft speeds, angles and rates
    ref = p.make_reference()
    n = 61  # 60 steps
    per_sample = ("t", "y", "yd", "ydd", "yddd", "q", "qd", "qdd", "segment", "sigma", "sigmad", "sigmadd",
                  "sigmaddd")  # (solvers_bench.grid.truncate)
    short = replace(ref, **{k: getattr(ref, k)[:n] for k in per_sample})
    return p, short


def test_it_agrees_with_daqp_on_captured_qps_of_every_shipped_problem(fast_move):
    problem, ref = fast_move
    demo = load_problem(PROBLEMS / "paper_demo.toml")
    qps = simulate(problem, solver="daqp", formulation="sparse", reference=ref, capture_every=12).qps
    qps += simulate(replace(demo, terminal="none", estimator=None), solver="daqp", formulation="sparse", horizon=10,
                    capture_every=150).qps
    payload = load_problem(PROBLEMS / "paper_demo_payload.toml")  # as shipped: the defaults' terminal cost, estimator
    qps += simulate(payload, solver="daqp", formulation="sparse", horizon=10, capture_every=200).qps
    assert 8 <= len(qps) <= 16
    for _, qp in qps:
        _check_against(qp, _riccati(qp), qp, _daqp(qp))


def test_the_closed_loop_gives_daqps_torques_and_keeps_the_limits(fast_move):
    problem, ref = fast_move
    r_daqp = closed_loops.run("limits_fast_move/60 steps", lambda: problem, "daqp", reference=ref)
    r = closed_loops.run("limits_fast_move/60 steps", lambda: problem, "riccati", reference=ref)
    assert r.fallbacks == 0 and set(r.status) == {"solved"}
    assert r.formulation == "sparse"
    np.testing.assert_allclose(r.tau_planned, r_daqp.tau_planned, rtol=0,
                               atol=1e-6 * np.max(np.abs(r_daqp.tau_planned)))
    lim = r.limits
    assert np.all(np.abs(r.tau_planned) <= lim.tau_max * (1 + 1e-6))  # the hard group
    assert np.all(np.abs(r.qd) <= lim.qd_max)  # the soft speed limits hold on this run


# -- the warm start (an active-set check of the previous step's rows) ------------------------------
@pytest.fixture(scope="module")
def consecutive(fast_move):
    """Every QP of the fast move's first 60 steps (the sparse form, daqp's closed loop)."""
    problem, ref = fast_move
    return [qp for _, qp in simulate(problem, solver="daqp", formulation="sparse", reference=ref,
                                     capture_every=1).qps]


def test_a_warm_start_from_the_last_step_gives_the_optimum_without_iterations(consecutive):
    be = get_backend("riccati", SolverSettings.tight("riccati"))
    be.setup(consecutive[0])
    last = be.solve()
    warm = 0
    for qp in consecutive[1:]:
        be.update(qp)
        be.warm_start(last.x, last.y)
        sol = be.solve()
        _check_against(qp, sol, qp, _daqp(qp))  # exact, and the KKT conditions of the whole QP
        if sol.raw.get("warm"):
            warm += 1
            assert sol.iterations == 0 and sol.raw["polished"]
        else:
            assert sol.iterations > 0  # the cold interior point solve
        last = sol
    assert warm >= 0.8 * (len(consecutive) - 1)  # the previous rows are this step's on most steps


def test_the_warm_guess_is_the_same_kind_of_row_one_stage_later(consecutive):
    """The warm check's active set is the previous one shifted by a stage (``_StageMap.shift``), as the plan is."""
    be = get_backend("riccati", SolverSettings.tight("riccati"))
    be.setup(consecutive[0])
    mp = be._map
    nxa, N = mp.nxa, mp.N

    def pattern(r: int, drop_state: bool = False) -> tuple:
        var = mp.e_var[mp.r_ptr[r]: mp.r_ptr[r + 1]]
        return tuple(int(v) for v in var if not drop_state or v < 0 or v >= nxa)

    moved = 0
    for r, target in enumerate(mp.shift):
        k = mp.r_stage[r]
        slacks_only = all(v < 0 for v in pattern(r))
        if target == r:  # kept: the slacks' own rows, the last stage's, or a kind the next stage lacks
            assert slacks_only or k == N or not any(mp.r_stage[q] == k + 1 and pattern(q, k == 0) == pattern(r, k == 0)
                                                    for q in range(len(mp.shift)))
            continue
        moved += 1
        assert not slacks_only and mp.r_stage[target] == k + 1
        assert pattern(target, k == 0) == pattern(r, k == 0)  # stage 0 has no state: its rows' other variables
    assert len(set(mp.shift[mp.shift != np.arange(len(mp.shift))].tolist())) == moved  # one row each
    assert moved > 0.8 * len(mp.shift)


def test_the_stage_structure_read_from_the_pattern_matches_the_loaded_stages(consecutive):
    """``_StageMap.aug`` (every G_k = [[A, 0, B], [0, 0, I]]) and ``hd`` (diagonal stage Hessians) as the values say."""
    from mpcarm.solvers import _riccati

    be = get_backend("riccati", SolverSettings.tight("riccati"))
    for qp in consecutive[::20]:
        be.update(qp)
        mp, H = be._map, be._data["H"]
        assert mp.aug and _riccati.augmented_all(mp.dims, be._data["G"])
        for k in range(mp.N + 1):
            off = H[k] - np.diag(np.diag(H[k]))
            assert not mp.hd[k] or not np.any(off)
        assert mp.hd.sum() >= mp.N - 1  # only the first and the terminal stages couple their variables here


def test_a_warm_check_reports_its_factorisations(consecutive):
    be = get_backend("riccati", SolverSettings.tight("riccati"))
    be.setup(consecutive[0])
    last = be.solve()
    assert "warm_sets" not in last.raw  # no warm start: no check
    be.update(consecutive[1])
    be.warm_start(last.x, last.y)
    sol = be.solve()
    assert sol.raw["warm_sets"] >= 1 and sol.raw["warm_refinements"] >= 0


def test_a_wrong_warm_start_falls_back_to_the_cold_solve(consecutive):
    rng = np.random.default_rng(3)
    for qp in consecutive[5::20]:
        be = get_backend("riccati", SolverSettings.tight("riccati"))
        be.setup(qp)
        be.warm_start(rng.normal(size=qp.n), 10 * rng.choice([-1.0, 1.0], size=qp.m))  # every row "active"
        sol = be.solve()
        _check_against(qp, sol, qp, _daqp(qp))
        assert not sol.raw.get("warm") and sol.iterations > 0 and sol.raw["warm_sets"] >= 1  # checked, then cold


def test_warm_start_inputs(consecutive):
    qp = consecutive[10]
    be = get_backend("riccati", SolverSettings.tight("riccati"))
    be.setup(qp)
    with pytest.raises(ParameterError, match="warm start"):
        be.warm_start(np.zeros(qp.n + 1), np.ones(qp.m))
    be.warm_start(np.zeros(qp.n), np.zeros(qp.m))  # zeros: a true cold start
    cold = be.solve()
    assert not cold.raw.get("warm") and cold.iterations > 0
    be.warm_start(cold.x, cold.y)  # its own optimum: found again by the check alone
    again = be.solve()
    assert again.raw.get("warm") and again.iterations == 0
    np.testing.assert_allclose(again.x, cold.x, rtol=0, atol=1e-8 * max(1.0, np.max(np.abs(cold.x))))


def test_the_warm_closed_loop_equals_the_cold_one(fast_move):
    problem, ref = fast_move
    warm = closed_loops.run("limits_fast_move/60 steps", lambda: problem, "riccati", reference=ref)  # default: warm
    cold = simulate(problem, solver="riccati", reference=ref, warm_start=False)
    assert warm.fallbacks == cold.fallbacks == 0
    np.testing.assert_allclose(warm.tau_planned, cold.tau_planned, rtol=0,
                               atol=1e-6 * np.max(np.abs(cold.tau_planned)))
    assert np.mean(np.asarray(warm.iterations) == 0) >= 0.8 and np.all(np.asarray(cold.iterations) > 0)
