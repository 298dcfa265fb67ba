"""The "lqr" backend (issue #15): the paper's unconstrained solution by a Riccati recursion, against the QR.

Independent truths: the "qr" backend (the structured QR of eq. 27 on the condensed Markov blocks) on
the same stage problem; ``StageProblem.cost`` (the criterion summed along ``StageProblem.simulate``,
plain 10x10 products) and its finite differences; for stages that differ (which "qr" refuses) a dense
least squares (``numpy.linalg.lstsq``) of the criterion's residuals, built from ``simulate``; and the
closed loop of ``MPC(solver="qr")``.

Round-off: ``|U - U_qr| <= RTOL |U_qr|`` (2-norms) and the costs to ``RTOL`` relative.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from qp_support import model_blocks

from mpcarm import Arm
from mpcarm.control import MPC
from mpcarm.exceptions import ParameterError
from mpcarm.problem import load_problem
from mpcarm.qp import Layout, StageProblem, make_builder
from mpcarm.simulation import simulate
from mpcarm.solvers import Status, available, get_backend

ARM = Arm.default()
TS = 0.01
PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
RTOL = 1e-9
"""Agreement with the QR solution (and with the dense least squares): relative, U in 2-norm and the cost."""


def _blocks(x: np.ndarray) -> tuple[np.ndarray, ...]:
    return model_blocks(ARM, x, TS)


def _state(rng: np.random.Generator) -> np.ndarray:
    return np.concatenate([rng.uniform(-1, 1, 5), rng.uniform(-0.5, 0.5, 5)])


def _terminal_weight(rng: np.random.Generator, layout: Layout, size: int) -> np.ndarray:
    """A random PSD weight of a DARE's scale: the angles', a smaller speeds' and moves' (rank-deficient at times)."""
    scale = np.r_[layout.qy * 3, np.full(5, 0.1), layout.qu * 3][:size]
    L = np.diag(scale) @ rng.normal(size=(size, int(rng.integers(size // 2, size + 1))))
    return L @ L.T


def _random_problem(rng: np.random.Generator, N: int, terminal: int, u_ref: str, c: str,
                    varying: bool = False) -> StageProblem:
    """A step's problem at a random state with random weights and references; ``u_ref``, ``c``: none, one, per stage.

    ``varying``: one model per stage, at states along a random motion (``time_invariant`` False).
    """
    x0 = _state(rng)
    if varying:
        dx = np.r_[rng.uniform(-0.05, 0.05, 5), np.zeros(5)]
        E, p1, p2, M, g = (np.array(t) for t in zip(*(_blocks(x0 + i * dx) for i in range(N)), strict=True))
    else:
        E, p1, p2, M, g = (a[None] for a in _blocks(x0))
    layout = Layout(N, TS, rng.uniform(0.5, 2, 5), 10.0 ** rng.uniform(-3, -1, 5), terminal_cost=terminal > 0,
                    terminal_size=terminal or 10)
    w = x0[:5] + np.linspace(0, 1, N)[:, None] * rng.uniform(-0.5, 0.5, 5)
    lengths = {"none": 0, "one": 1, "stages": N}
    ur = None if u_ref == "none" else rng.normal(size=(lengths[u_ref], 5))
    cc = None if c == "none" else 1e-3 * rng.normal(size=(lengths[c], 10))
    P_N = _terminal_weight(rng, layout, terminal) if terminal else None
    x_N_ref = None if not terminal or rng.random() < 0.5 else np.r_[w[-1], rng.uniform(-0.5, 0.5, 5)]
    return StageProblem(layout, x0, w, E, p1, p2, M, g, c=cc, u_prev=rng.normal(size=5), time_invariant=not varying,
                        u_ref=ur, P_N=P_N, x_N_ref=x_N_ref)


def _solve(name: str, pb: StageProblem):  # noqa: ANN202
    be = get_backend(name)
    be.setup(pb)
    return be.solve()


def _assert_equal(sol, U_ref: np.ndarray, J_ref: float, pb: StageProblem) -> None:  # noqa: ANN001
    assert sol.status is Status.SOLVED
    assert np.linalg.norm(sol.x - U_ref) <= RTOL * np.linalg.norm(U_ref)
    assert sol.obj == pytest.approx(J_ref, rel=RTOL)
    assert sol.obj == pytest.approx(pb.cost(sol.x), rel=RTOL)


def _residual_map(pb: StageProblem) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` with the criterion ``|A U - b|^2``: the weighted residuals, affine in U, from ``simulate``.

    The linear part is simulated from zero data (no cancellation), one unit input at a time.
    """
    N = pb.N
    lay = pb.layout
    R = None if pb.P_N is None else pb.terminal_root()

    def residuals(p: StageProblem, U: np.ndarray) -> np.ndarray:
        X = p.simulate(U)
        Um = U.reshape(N, 5)
        du = Um if p.u_ref is None else Um - p.input_target()
        r = [(lay.qy * (X[:, :5] - p.w)).ravel(), (lay.qu * du).ravel()]
        if R is not None:
            r.append(R @ p.terminal_error(X, Um))
        return np.concatenate(r)

    zero = replace(pb, x0=np.zeros(10), w=np.zeros_like(pb.w), c=None, u_ref=None, x_N_ref=np.zeros(10))
    A = np.column_stack([residuals(zero, e) for e in np.eye(5 * N)])
    return A, -residuals(pb, np.zeros(5 * N))


_HYP = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- against the QR solution ---------------------------------------------------------------------
@_HYP
@given(seed=st.integers(0, 2**31), N=st.integers(1, 80), terminal=st.sampled_from([0, 10, 15]),
       u_ref=st.sampled_from(["none", "one", "stages"]), c=st.sampled_from(["none", "one", "stages"]))
def test_it_equals_the_qr_solution(seed, N, terminal, u_ref, c):
    pb = _random_problem(np.random.default_rng(seed), N, terminal, u_ref, c)
    ref = _solve("qr", pb)
    sol = _solve("lqr", pb)
    _assert_equal(sol, ref.x, ref.obj, pb)
    # the returned feedback law gives the inputs along the trajectory: u_i = K_i x_i + k_i
    X = np.vstack([pb.x0, pb.simulate(sol.x)[:-1]])
    U = np.einsum("nij,nj->ni", sol.raw["K"], X) + sol.raw["k"]
    np.testing.assert_allclose(U.ravel(), sol.x, rtol=0, atol=1e-12 * np.max(np.abs(sol.x)))


@pytest.mark.parametrize("N", [1, 2, 20, 80])
def test_it_is_first_order_optimal_by_finite_differences(N):
    # the criterion is quadratic in U: along any direction d its central differences are exact up to
    # round-off, and the minimiser's line search along d moves it by a negligible amount
    rng = np.random.default_rng(N)
    for terminal in (0, 10, 15):
        pb = _random_problem(rng, N, terminal, "stages", "one")
        U = _solve("lqr", pb).x
        h = 1e-2 * max(np.linalg.norm(U), 1.0)
        for d in [*np.eye(5 * N)[rng.choice(5 * N, min(5, 5 * N), replace=False)], rng.normal(size=5 * N)]:
            d = d / np.linalg.norm(d)
            Jp, J0, Jm = pb.cost(U + h * d), pb.cost(U), pb.cost(U - h * d)
            slope, curvature = (Jp - Jm) / (2 * h), (Jp - 2 * J0 + Jm) / h**2
            assert curvature > 0
            assert abs(slope) / curvature <= 1e-8 * max(np.linalg.norm(U), 1.0), (terminal, slope, curvature)


# -- stages that differ ------------------------------------------------------------------------------
@pytest.mark.parametrize(("N", "terminal"), [(1, 15), (7, 0), (25, 10), (60, 15)])
def test_stages_that_differ_equal_the_dense_least_squares(N, terminal):
    # "qr" needs one model for every stage; the truth here is lstsq on the criterion's residuals
    pb = _random_problem(np.random.default_rng(100 + N), N, terminal, "stages", "stages", varying=True)
    with pytest.raises(ParameterError, match="stages differ"):
        _solve("qr", pb)
    A, b = _residual_map(pb)
    U_ref = np.linalg.lstsq(A, b, rcond=None)[0]
    _assert_equal(_solve("lqr", pb), U_ref, float(np.sum((A @ U_ref - b) ** 2)), pb)


def test_equal_stages_given_one_per_stage_give_the_frozen_solution():
    rng = np.random.default_rng(5)
    for N, terminal in ((3, 10), (40, 15)):
        pb = _random_problem(rng, N, terminal, "one", "one")
        full = replace(pb, time_invariant=False, **{k: np.repeat(getattr(pb, k), N, axis=0) for k in
                                                    ("E", "phi1", "phi2", "M", "g")})
        ref = _solve("qr", pb)
        _assert_equal(_solve("lqr", full), ref.x, ref.obj, pb)


# -- the controller ------------------------------------------------------------------------------------
@pytest.mark.parametrize("terminal", ["auto", "dare"])
def test_the_closed_loop_equals_the_qr_run(terminal):
    # paper_demo.toml as shipped: the defaults' estimator (input disturbance, the moves in v = u + d)
    problem = replace(load_problem(PROBLEMS / "paper_demo.toml"), terminal=terminal)
    assert problem.estimator is not None
    ref = problem.make_reference()
    r_qr = simulate(problem, solver="qr", reference=ref)
    r = simulate(problem, solver="lqr", reference=ref)
    assert set(r.status) == {"solved"} and r.fallbacks == 0
    assert r.summary()["formulation"] == "riccati-recursion"
    scale = np.max(np.abs(r_qr.tau_planned))
    np.testing.assert_allclose(r.tau_planned, r_qr.tau_planned, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(r.cost, r_qr.cost, rtol=1e-8, atol=1e-12 * np.max(r_qr.cost))


def test_the_controller_takes_it_like_qr():
    ctrl = MPC(ARM, horizon=10, solver="lqr")
    assert not ctrl.constrained and ctrl.terminal == "none" and ctrl.backend.name == "lqr"
    x = np.r_[0.45, -0.15, 0.45, -0.3, 0.0, np.zeros(5)]
    w = np.tile(x[:5] + 0.01, (10, 1))
    res = ctrl.step(x, w)
    ref = MPC(ARM, horizon=10, solver="qr").step(x, w)
    assert res.c_z is None and ref.c_z is not None
    np.testing.assert_allclose(res.U, ref.U, rtol=0, atol=RTOL * np.max(np.abs(ref.U)))
    assert res.cost == pytest.approx(ref.cost, rel=RTOL)
    np.testing.assert_allclose(res.Y, ref.Y, rtol=0, atol=1e-12)
    with pytest.raises(ParameterError, match="ltv"):  # the controller's stages differ only for QP backends
        MPC(ARM, horizon=10, solver="lqr", prediction="ltv")


def test_the_backend_is_registered():
    assert "lqr" in available()
    be = get_backend("lqr")
    assert be.reads_problem and not be.enforces_limits


# -- bad input -------------------------------------------------------------------------------------
def _bad_problems() -> list[tuple[str, StageProblem]]:
    rng = np.random.default_rng(9)
    pb = _random_problem(rng, 6, 0, "none", "none")
    pt = _random_problem(rng, 6, 10, "none", "none")
    return [("P_N", replace(pb, P_N=np.eye(10))),  # a terminal weight the layout does not have
            ("P_N", replace(pt, P_N=None)),  # the layout's terminal weight missing
            ("P_N", replace(pt, P_N=np.eye(15)))]  # of another size than the layout's


@pytest.mark.parametrize("case", range(3))
def test_it_refuses_what_qr_refuses_with_the_same_error(case):
    name, pb = _bad_problems()[case]
    with pytest.raises(ParameterError) as qr_err:
        _solve("qr", pb)
    with pytest.raises(ParameterError) as err:
        _solve("lqr", pb)
    assert err.value.field == qr_err.value.field == name
    assert str(err.value) == str(qr_err.value)


def test_it_refuses_a_qp_and_malformed_stage_arrays():
    pb = _random_problem(np.random.default_rng(4), 5, 0, "none", "none")
    with pytest.raises(ParameterError, match="stage-wise problem"):
        get_backend("lqr").setup(make_builder("sparse", pb.layout).update(pb))
    varying = _random_problem(np.random.default_rng(4), 5, 0, "none", "none", varying=True)
    for bad in (replace(varying, E=varying.E[:3]), replace(varying, phi2=varying.phi2[:1]),
                replace(pb, w=pb.w[:4]), replace(pb, c=np.zeros((2, 10))), replace(pb, x0=pb.x0[:5])):
        with pytest.raises(ParameterError):  # (the compiled kernel does not check its indices)
            _solve("lqr", bad)


def test_a_non_finite_state_gives_no_finite_solution_as_qr():
    pb = _random_problem(np.random.default_rng(8), 5, 10, "none", "none")
    pb = replace(pb, x0=np.r_[np.nan, pb.x0[1:]])
    assert not _solve("qr", pb).is_finite()
    sol = _solve("lqr", pb)
    assert not sol.is_finite() and not sol.status.ok
