"""Terminal ingredients (issue #13): the DARE, the terminal weight, the input target, and what they
do to the closed loop under rate limits the reference cannot follow.

Truth: scipy's DARE (a generalised Schur method) for the doubling algorithm; a long horizon
without terminal cost for the cost-to-go (the infinite-horizon LQ problem); the stage-wise
problem's own :meth:`StageProblem.cost` (a simulation of the model) for every formulation.
"""

from __future__ import annotations

import dataclasses as dc
import warnings
from pathlib import Path

import closed_loops
import numpy as np
import pytest
import scipy.linalg as sl

from mpcarm import Arm, ParameterError, ProblemFileError
from mpcarm.control import MPC, Weights
from mpcarm.control import _kernel as ck
from mpcarm.control.settings import LimitSettings
from mpcarm.control.terminal import (
    RATE_MARGIN,
    TerminalWeight,
    dare,
    rate_limit_tight,
    rate_terminal_weight,
    reference_rate_demand,
    terminal_weight,
)
from mpcarm.problem import load_problem
from mpcarm.qp import Layout, StageProblem, make_builder
from mpcarm.simulation import simulate
from mpcarm.solvers import available
from mpcarm.solvers.qr_ import QRBackend

ROOT = Path(__file__).resolve().parents[1]
ARM = Arm.default()


def _model(x: np.ndarray, Ts: float = 0.01) -> tuple[np.ndarray, ...]:
    M, N, g = ARM.terms(x[:5], x[5:])
    E, p1, p2 = ck.zoh_blocks(-np.linalg.solve(M, N), Ts)
    A = np.block([[np.eye(5), p1], [np.zeros((5, 5)), E]])
    return E, p1, p2, A, np.vstack([p2, p1]), M, g


@pytest.mark.parametrize("qu", [1e-3, 1e-2, 0.3])
def test_dare_equals_scipy(qu: float) -> None:
    rng = np.random.default_rng(int(qu * 1e4))
    for _ in range(4):
        x = rng.uniform(-1, 1, 10)
        E, p1, p2, A, B, _, _ = _model(x)
        Q = np.diag(np.r_[rng.uniform(0.5, 2, 5), np.zeros(5)])
        R = np.diag(np.full(5, qu**2))
        P = dare(A, B, Q, R)
        assert np.allclose(P, sl.solve_discrete_are(A, B, Q, R), rtol=1e-8, atol=1e-10 * np.abs(P).max())
        # the Riccati equation itself, and a stable closed loop
        BP = B.T @ P
        Kf = np.linalg.solve(R + BP @ B, BP @ A)
        res = A.T @ P @ A - A.T @ P @ B @ Kf + Q - P
        assert np.abs(res).max() <= 1e-8 * np.abs(P).max()
        assert np.max(np.abs(np.linalg.eigvals(A - B @ Kf))) < 1.0


def test_rate_terminal_weight_equals_scipy_on_the_augmented_model() -> None:
    E, p1, p2, A, B, _, _ = _model(np.r_[0.1, -0.5, 1.2, 0.3, 0.0, 0.2, -0.1, 0.0, 0.3, 0.1])
    qy, qu, r = np.ones(5), np.full(5, 1e-3), np.full(5, 5.0)
    Aa = np.block([[A, B], [np.zeros((5, 10)), np.eye(5)]])
    Ba = np.vstack([B, np.eye(5)])
    Qa = np.diag(np.r_[qy**2, np.zeros(5), qu**2])
    P = sl.solve_discrete_are(Aa, Ba, Qa, np.diag(r**2))
    assert np.allclose(rate_terminal_weight(E, p1, p2, qy, qu, r), P - Qa, rtol=1e-7, atol=1e-9 * np.abs(P).max())
    Pn = terminal_weight(E, p1, p2, qy, qu)
    assert np.min(np.linalg.eigvalsh(Pn)) > -1e-9 * np.abs(Pn).max()  # P - C'QC is PSD


def test_terminal_weight_is_solved_again_only_when_the_model_moves() -> None:
    from mpcarm.control._kernel import relative_change
    from mpcarm.control.terminal import TerminalWeight

    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(5, 5)), rng.normal(size=(5, 5))
    assert relative_change(a, b) == pytest.approx(np.abs(a - b).max() / np.abs(b).max(), rel=1e-15)
    a[2, 3] = np.nan
    assert relative_change(a, b) == np.inf
    E, p1, p2, _, _, _, _ = _model(np.r_[0.1, -0.5, 1.2, 0.3, 0.0, 0.2, -0.1, 0.0, 0.3, 0.1])
    tw = TerminalWeight(np.ones(5), np.full(5, 1e-3), tol=1e-3)
    P0 = tw(E, p1, p2)
    assert tw(E * (1 + 5e-4), p1, p2) is P0 and tw.solves == 1  # within tol: the cached weight
    P1 = tw(E * (1 + 5e-3), p1, p2)
    assert tw.solves == 2 and np.allclose(P1, terminal_weight(E * (1 + 5e-3), p1, p2, np.ones(5), np.full(5, 1e-3)))


def test_dare_without_a_stabilising_solution_raises() -> None:
    A = np.diag([1.5, 0.5])
    B = np.array([[0.0], [1.0]])  # the unstable mode is not controllable
    with pytest.raises(np.linalg.LinAlgError):
        dare(A, B, np.eye(2), np.eye(1))


def test_terminal_cost_is_the_infinite_horizon_cost_to_go() -> None:
    """Short horizon + DARE terminal cost == very long horizon without one (unconstrained, frozen)."""
    x = np.r_[0.1, -0.5, 1.2, 0.3, 0.0, 0.4, -0.2, 0.1, 0.3, -0.5]
    target = x[:5] + np.array([0.02, -0.01, 0.03, 0.0, 0.01])
    wts = Weights(qy=1.0, qu=0.01)
    short = MPC(ARM, horizon=5, Ts=0.01, weights=wts, solver="qr", terminal="dare")
    long_ = MPC(ARM, horizon=600, Ts=0.01, weights=wts, solver="qr", terminal="none")
    r5 = short.step(x, np.tile(target, (5, 1)))
    r600 = long_.step(x, np.tile(target, (600, 1)))
    assert np.allclose(r5.U, r600.U[:5], rtol=1e-6, atol=1e-8 * np.abs(r600.U).max())
    assert r5.cost == pytest.approx(r600.cost, rel=1e-6)


def _random_terminal_problem(rng: np.random.Generator, N: int, size: int) -> tuple:
    """(layout, problem, P_N) of a random state, weights and targets; P_N the DARE weight of ``size``."""
    lay = Layout(N, 0.01, rng.uniform(0.5, 2, 5), np.full(5, 0.03), (), terminal_cost=True, terminal_size=size)
    E, p1, p2, _, _, M, g = _model(rng.uniform(-1, 1, 10))
    P = (terminal_weight(E, p1, p2, lay.qy, lay.qu) if size == 10
         else rate_terminal_weight(E, p1, p2, lay.qy, lay.qu, np.full(5, 2.0)))
    pb = StageProblem.frozen(lay, rng.normal(size=10), rng.normal(size=(N, 5)), E, p1, p2, M, g,
                             u_ref=rng.normal(size=5), P_N=P, x_N_ref=rng.normal(size=10))
    return lay, pb, P


@pytest.mark.parametrize("size", [10, 15])
def test_terminal_map_and_root_rows_against_a_simulation(size: int) -> None:
    # T U + f is what P_N weighs, checked against the model simulated for random U
    # (StageProblem.simulate, terminal_error); (L, R f) = R (T, f) with R'R = P_N; a given root
    # (the controller's, cached per weight) gives the QP that psd_root(P_N) gives.
    from mpcarm.qp.condensed import terminal_map, terminal_root_rows
    from mpcarm.qp.square_root import psd_root

    rng = np.random.default_rng(3 + size)
    N = 6
    lay, pb, P = _random_terminal_problem(rng, N, size)
    _, Hq, _, Hv = pb.markov()
    Fx, Fv = pb.free_response()
    T, f = terminal_map(pb, Hq, Hv, Fx, Fv)
    for _ in range(3):
        U = rng.normal(size=5 * N)
        np.testing.assert_allclose(T @ U + f, pb.terminal_error(pb.simulate(U), U.reshape(N, 5)),
                                   rtol=1e-10, atol=1e-12)
    R = psd_root(P)
    np.testing.assert_allclose(R.T @ R, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())
    L, Rf = terminal_root_rows(pb, Hq, Hv, Fx, Fv)
    np.testing.assert_allclose(L, R @ T, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(Rf, R @ f, rtol=1e-13, atol=1e-15)
    given = dc.replace(pb, P_N_root=R, _markov=None, _free=None)
    for form in ("condensed", "sparse"):
        a, b = make_builder(form, lay).update(pb), make_builder(form, lay).update(given)
        np.testing.assert_array_equal(a.P.data, b.P.data)
        np.testing.assert_array_equal(a.q, b.q)


@pytest.mark.parametrize("size", [10, 15])
def test_formulations_agree_with_terminal_cost_and_input_target(size: int) -> None:
    rng = np.random.default_rng(size)
    N = 7
    lay, pb, P = _random_terminal_problem(rng, N, size)
    qr = QRBackend()
    qr.setup(pb)
    sol = qr.solve()
    assert sol.obj == pytest.approx(pb.cost(sol.x), rel=1e-10)
    for form in ("condensed", "sparse"):
        qp = make_builder(form, lay).update(pb)
        Pd = qp.P.toarray()
        Pd = Pd + np.triu(Pd, 1).T
        if form == "sparse":  # the dynamics rows are equalities: solve the KKT system
            Aeq = qp.A.toarray()
            m = Aeq.shape[0]
            z = np.linalg.solve(np.block([[Pd, Aeq.T], [Aeq, np.zeros((m, m))]]), np.r_[-qp.q, qp.l])[: qp.n]
        else:
            z = np.linalg.solve(Pd, -qp.q)
        U = qp.inputs(z)
        assert np.allclose(U, sol.x, rtol=1e-8, atol=1e-9 * np.abs(sol.x).max()), form
        assert qp.objective(z) == pytest.approx(pb.cost(U), rel=1e-9), form
        assert pb.cost(U) == pytest.approx(sol.obj, rel=1e-9), form


def test_terminal_weight_must_match_the_layout() -> None:
    lay = Layout(3, 0.01, np.ones(5), np.full(5, 0.01), (), terminal_cost=True)
    E, p1, p2, _, _, M, g = _model(np.zeros(10))
    pb = StageProblem.frozen(lay, np.zeros(10), np.zeros((3, 5)), E, p1, p2, M, g)
    with pytest.raises(ParameterError, match="P_N"):
        make_builder("condensed", lay).update(pb)
    pb = StageProblem.frozen(lay, np.zeros(10), np.zeros((3, 5)), E, p1, p2, M, g, P_N=np.eye(15))
    with pytest.raises(ParameterError, match=r"\(10, 10\)"):
        make_builder("sparse", lay).update(pb)
    with pytest.raises(ParameterError, match="terminal_size"):
        Layout(3, 0.01, np.ones(5), np.full(5, 0.01), (), terminal_size=12)
    with pytest.raises(ParameterError, match="terminal"):
        MPC(ARM, solver="qr", terminal="lqr")


def test_problem_file_key(tmp_path: Path) -> None:
    text = (ROOT / "problems" / "paper_demo.toml").read_text().replace("arms/default.toml", "default")
    f = tmp_path / "p.toml"
    f.write_text(text.replace('solver = "qr"', 'solver = "qr"\nterminal = "dare"'))
    assert load_problem(f).terminal == "dare"
    f.write_text(text.replace('solver = "qr"', 'solver = "qr"\nterminal = "yes"'))
    with pytest.raises(ProblemFileError, match="mpc.terminal"):
        load_problem(f)


# -- which terminal weight: the rate-aware one only where the rate limit is tight -------------------
def _jerk_window(jerk: np.ndarray, N: int = 10, Ts: float = 0.01) -> np.ndarray:
    """A window whose acceleration changes by ``jerk * Ts`` per step (rad/s^2 per step), per joint."""
    t = (np.arange(N) * Ts)[:, None]
    return np.r_[0.1, -0.5, 1.2, 0.3, 0.0] + jerk * t**3 / 6


def test_reference_rate_demand_is_the_change_per_step_of_the_acceleration() -> None:
    jerk = np.array([2.0, -1.0, 0.5, 0.0, 8.0])
    np.testing.assert_allclose(reference_rate_demand(_jerk_window(jerk), 0.01), np.abs(jerk) * 0.01, rtol=1e-6,
                               atol=1e-9)
    assert reference_rate_demand(_jerk_window(jerk, N=3), 0.01) is None  # no third difference


def test_the_rule_is_tight_below_the_margin_times_the_demand() -> None:
    Ts, jerk = 0.01, np.array([2.0, -1.0, 0.5, 0.0, 8.0])
    w = _jerk_window(jerk)
    demand = np.abs(jerk) * Ts
    assert not rate_limit_tight(w, None, Ts)  # no rate limit
    assert not rate_limit_tight(w, 1.5 * RATE_MARGIN * np.maximum(demand, 1e-3), Ts)  # loose on every joint
    loose_but_one = 1.5 * RATE_MARGIN * np.maximum(demand, 1e-3)
    loose_but_one[4] = 0.5 * RATE_MARGIN * demand[4]  # one joint is enough
    assert rate_limit_tight(w, loose_but_one, Ts)
    assert rate_limit_tight(w[:3], 1e3, Ts)  # too short to tell: the rate-aware weight
    assert rate_limit_tight(w, 1e3, Ts, margin=np.inf) and not rate_limit_tight(w, 1e-9, Ts, margin=0.0)


def test_terminal_weight_switches_to_the_rate_aware_one_in_the_same_layout() -> None:
    from mpcarm.qp.square_root import psd_root

    E, p1, p2, _, _, _, _ = _model(np.r_[0.1, -0.5, 1.2, 0.3, 0.0, 0.2, -0.1, 0.0, 0.3, 0.1])
    qy, qu, r = np.ones(5), np.full(5, 1e-3), np.full(5, 0.5)
    tw = TerminalWeight(qy, qu, r, tol=1e-3, rate_aware=False)
    P = tw(E, p1, p2)
    assert P.shape == (15, 15) and not tw.rate_aware
    np.testing.assert_array_equal(P[:10, :10], terminal_weight(E, p1, p2, qy, qu))
    assert not np.any(P[10:]) and not np.any(P[:, 10:])  # zeros on u_{N-1}
    np.testing.assert_allclose(tw.root.T @ tw.root, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())
    tw.rate_aware = True
    Pr = tw(E, p1, p2)  # solved again although the model did not move
    assert tw.solves == 2 and np.allclose(Pr, rate_terminal_weight(E, p1, p2, qy, qu, r))
    np.testing.assert_allclose(tw.root, psd_root(Pr))
    with pytest.raises(ParameterError, match="rate_aware"):
        TerminalWeight(qy, qu, None).rate_aware = True


@pytest.mark.parametrize("tight", [False, True])
def test_the_controller_takes_the_rate_aware_weight_only_where_the_limit_is_tight(tight: bool) -> None:
    """Loose: du_max far above the window's demand (the plain weight, zeros on u_{N-1}); tight: below it."""
    jerk = np.array([2.0, -1.0, 0.5, 1.0, 3.0])
    demand = np.abs(jerk) * 0.01
    du_max = (0.5 if tight else 2 * RATE_MARGIN) * demand
    ctrl = MPC(ARM, horizon=10, Ts=0.01, solver="daqp", limits=LimitSettings(du_max=du_max), terminal="dare")
    rest = np.tile(_jerk_window(jerk)[0], (10, 1))
    x = np.r_[rest[0], np.zeros(5)]
    ctrl.step(x, rest)  # a reference at rest asks for nothing: the plain weight
    assert ctrl.terminal_weight == "plain" and ctrl.layout.terminal_size == 15
    ctrl.step(x, _jerk_window(jerk))
    P_N = ctrl.last_problem.P_N
    E, p1, p2 = ctrl.last_problem.E[0], ctrl.last_problem.phi1[0], ctrl.last_problem.phi2[0]
    qy, qu = ctrl.weights.qy, ctrl.weights.qu
    if tight:
        assert ctrl.terminal_weight == "rate-aware"
        assert np.allclose(P_N, rate_terminal_weight(E, p1, p2, qy, qu, ctrl._r_du), rtol=1e-6,
                           atol=1e-9 * np.abs(P_N).max())
        ctrl.step(x, rest)  # once tight, for the rest of the run
        assert ctrl.terminal_weight == "rate-aware"
        ctrl.reset()
        assert ctrl.terminal_weight == "plain"
    else:
        assert ctrl.terminal_weight == "plain" and not np.any(P_N[10:])
        assert np.allclose(P_N[:10, :10], terminal_weight(E, p1, p2, qy, qu), rtol=1e-6,
                           atol=1e-9 * np.abs(P_N).max())


@pytest.mark.parametrize("tight", [False, True])
def test_a_previewed_reference_sets_the_weight_from_the_first_step(tight: bool) -> None:
    jerk = np.array([2.0, -1.0, 0.5, 1.0, 3.0])
    du_max = (0.5 if tight else 2 * RATE_MARGIN) * np.abs(jerk) * 0.01
    ctrl = MPC(ARM, horizon=10, Ts=0.01, solver="daqp", limits=LimitSettings(du_max=du_max), terminal="dare")
    q = _jerk_window(jerk, N=40)
    ctrl.preview_reference(q)
    x = np.r_[q[0], np.zeros(5)]
    ctrl.step(x, np.tile(q[0], (10, 1)))  # the first window at rest
    assert ctrl.terminal_weight == ("rate-aware" if tight else "plain")
    with pytest.raises(ParameterError, match="q"):
        ctrl.preview_reference(q[:, :3])
    none = MPC(ARM, horizon=10, Ts=0.01, solver="daqp", limits=LimitSettings(du_max=du_max), terminal="none")
    none.preview_reference(q)
    assert none.terminal_weight == "none"


@pytest.mark.slow
def test_osqp_on_the_fast_move_is_back_at_its_iterations_without_the_terminal_cost() -> None:
    """The fast move under the path law as the benchmarks run it: its du_max is far above what the
    reference asks, so the terminal cost is the plain DARE weight, and OSQP needs about the iterations
    it needs without a terminal cost (the rate-aware weight made it stop at its limit on many steps:
    docs/results/rate_terminal.md)."""
    from solvers_bench.grid import bench_problem

    def problem(terminal: str):  # noqa: ANN202
        return lambda: dc.replace(bench_problem("limits_fast_move"), terminal=terminal)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        on = closed_loops.run("limits_fast_move/path law", problem("auto"), "osqp", formulation="sparse")
        off = closed_loops.run("limits_fast_move/path law/terminal none", problem("none"), "osqp",
                               formulation="sparse")
    assert on.summary()["terminal"] == "plain" and off.summary()["terminal"] == "none"
    assert on.fallbacks == 0 and off.fallbacks == 0
    assert np.mean(on.iterations) <= 1.25 * np.mean(off.iterations)
    assert np.median(on.iterations) <= 1.25 * np.median(off.iterations)
    assert np.sum(on.status == "solved_inaccurate") <= np.sum(off.status == "solved_inaccurate")


def _rate_limited(du: float, terminal: str, hold_end: float = 0.5):  # noqa: ANN202
    p0 = load_problem(ROOT / "problems" / "paper_demo.toml")
    lim = dc.replace(p0.limits, du_max=np.full(5, du), soft={**p0.limits.soft, "du": False})
    return dc.replace(p0, limits=lim, reference=dc.replace(p0.reference, time_law="path"), terminal=terminal,
                      hold_end=hold_end)


def test_qr_baseline_is_not_made_worse_by_the_terminal_cost() -> None:
    p = load_problem(ROOT / "problems" / "paper_demo.toml")
    plain = simulate(p).summary()
    with_cost = simulate(dc.replace(p, terminal="dare")).summary()
    assert with_cost["cartesian_max_mm"] <= plain["cartesian_max_mm"] * 1.05 + 1e-3
    assert with_cost["cartesian_rms_mm"] <= plain["cartesian_rms_mm"] * 1.05 + 1e-3


def test_a_rate_limit_the_reference_cannot_follow_diverges_without_and_stays_bounded_with() -> None:
    """du_max 0.02 rad/s^2 per step, a few times below what the demo's reference needs, N = 20."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = simulate(_rate_limited(0.02, "none"), solver="daqp").summary()
        on = simulate(_rate_limited(0.02, "dare"), solver="daqp").summary()
    assert on["terminal"] == "rate-aware"  # the rule: the limit is tight against the reference
    assert off["cartesian_max_mm"] > 100.0 and off["qd_limit_excess"] > 0.1  # the paper's criterion swings
    assert on["cartesian_max_mm"] < 20.0 and on["qd_limit_excess"] <= 0.0 and on["q_limit_excess"] <= 0.0
    assert on["end_error_mm"] < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("du", [0.05, 0.02, 0.01, 0.005])
@pytest.mark.parametrize("N", [5, 10, 20, 40])
def test_rate_limit_grid_is_stable_with_the_terminal_cost(du: float, N: int) -> None:
    """The grid of docs/mpc.md: bounded, every limit kept, soft excesses nil, settled after the motion."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = simulate(_rate_limited(du, "dare", hold_end=2.5), solver="daqp", horizon=N)
    s = r.summary()
    assert s["terminal"] == "rate-aware"  # (every du of the grid is below what the reference asks)
    assert s["diverged"] is None and s["fallbacks"] == 0
    assert s["cartesian_max_mm"] < 60.0
    assert s["tau_limit_excess"] <= 0.01 and s["qd_limit_excess"] <= 1e-3 and s["q_limit_excess"] <= 0.0
    u = np.empty_like(r.tau_planned)  # the applied moves, from tau = M u + g at the measured state
    for k in range(len(u)):
        M, _, g = ARM.terms(r.q[k], r.qd[k])
        u[k] = np.linalg.solve(M, r.tau_planned[k] - g)
    assert np.abs(np.diff(u, axis=0)).max() <= du + 1e-6  # the hard rate limit, to the acceptance tolerance
    e = r.cartesian_error() * 1e3  # settling after the motion: small against the swing, and still falling
    assert e[-1] < 0.25 * e.max() and e[-1] <= e[-101] + 1e-3
    if du >= 0.01 and N >= 10:  # the measured boundary of docs/mpc.md: these settle within 2 s
        assert e[-50:].max() < 1.0


# -- offset-free tracking (issue #13, point 2): the estimator in the loop -------------------------
@pytest.mark.parametrize("solver", ["qr", "daqp"])
@pytest.mark.parametrize("mass_scale", [1.0, 1.1])
def test_input_disturbance_estimator_removes_the_payload_offset(solver: str, mass_scale: float) -> None:
    """paper_demo_payload as shipped (0.25 kg unknown), with and without 10 % mass mismatch."""
    from mpcarm.control.estimation import EstimatorSettings

    p0 = load_problem(ROOT / "problems" / "paper_demo_payload.toml")
    p0 = dc.replace(p0, simulation=dc.replace(p0.simulation, mass_scale=mass_scale))
    runs = {}
    for name, est in (("raw", None), ("kalman", EstimatorSettings(disturbance="input"))):
        if mass_scale == 1.0 and est == p0.estimator:  # the problem as shipped: the run of the test below
            r = closed_loops.run("paper_demo_payload", lambda: p0, solver)
        else:
            r = simulate(dc.replace(p0, estimator=est), solver=solver)
        e, t = r.cartesian_error() * 1e3, r.t
        end_motion = r.reference.t[-1] - p0.hold_end
        runs[name] = (e[(t >= p0.hold_start) & (t <= end_motion)].max(), e[t >= end_motion + 0.3].max())
    assert runs["raw"][1] > 1.0  # the paper's controller keeps an offset
    assert runs["kalman"][1] <= 0.05  # offset-free: 0.3 s after the motion
    assert runs["kalman"][0] <= (1.0 if mass_scale == 1.0 else 1.5)  # during the motion


def _payload_targets(p, solver: str) -> tuple[float, float]:  # noqa: ANN001
    r = closed_loops.run("paper_demo_payload", lambda: p, solver)  # p: the problem as shipped
    e, t = r.cartesian_error() * 1e3, r.t
    end_motion = r.reference.t[-1] - p.hold_end
    return e[(t >= p.hold_start) & (t <= end_motion)].max(), e[t >= end_motion + 0.3].max()


@pytest.mark.slow
@pytest.mark.parametrize("backend", [b for b in available() if b not in ("qr", "lqr") and not b.startswith("cvxpy")
                                     and b not in ("qpsolvers:osqp", "qpsolvers:clarabel", "qpsolvers:daqp")])
def test_payload_targets_every_constrained_backend(backend: str) -> None:
    """paper_demo_payload as shipped, the defaults (estimator, terminal cost): <= 1 mm during the
    motion, <= 0.05 mm 0.3 s after it. (The CVXPY routes and qpsolvers' routes to the solvers with a
    native backend solve the same QPs with the same solvers, and take long here; they met the
    targets when this test was written, CHANGELOG.md. The 10 % mass mismatch: qr and daqp, in the
    fast test above.)"""
    p = load_problem(ROOT / "problems" / "paper_demo_payload.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        during, after = _payload_targets(p, backend)
    assert during <= 1.0 and after <= 0.05, (during, after)
