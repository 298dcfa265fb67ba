"""The stage-wise problem (mpcarm.qp.problem) and what the builders make of its parts.

Independent truths: the stage dynamics stepped one stage at a time (``StageProblem.simulate``,
plain 10x10 products) against the condensed predictions (compiled Markov recursion) and against the
sparse form's equality rows; the two formulations' optima against each other (DAQP, exact).
"""

from __future__ import annotations

import numpy as np
import pytest

from mpcarm import Arm, ParameterError
from mpcarm.control import _kernel
from mpcarm.control.constraints import limit_groups
from mpcarm.control.settings import LimitSettings
from mpcarm.qp import Layout, StageProblem, make_builder
from mpcarm.qp import _kernel as qk
from mpcarm.solvers import SolverSettings, get_backend

ARM = Arm.default()
TS = 0.01
RNG = np.random.default_rng(7)
X0 = np.array([0.2, -0.5, 1.2, 0.3, 0.1, 0.1, -0.1, 0.1, 0.0, 0.2])


def _layout(N: int) -> Layout:
    lim = LimitSettings(du_max=np.full(5, 30.0)).resolved(ARM.params)
    return Layout(N, TS, np.ones(5), np.full(5, 1e-3), limit_groups(lim))


def _blocks(x: np.ndarray) -> tuple[np.ndarray, ...]:
    M, Nm, g = ARM.dynamics(x[:5], x[5:])
    E, p1, p2 = _kernel.zoh_blocks(-np.linalg.solve(M, Nm), TS)
    return E, p1, p2, M, g


def _frozen(N: int, c: np.ndarray | None = None, u_prev: np.ndarray | None = None,
            layout: Layout | None = None) -> StageProblem:
    w = X0[:5] + np.linspace(0.0, 0.05, N)[:, None]
    return StageProblem.frozen(layout or _layout(N), X0, w, *_blocks(X0), c=c, u_prev=u_prev)


def _varying(N: int, c: np.ndarray | None = None) -> StageProblem:
    """Every stage's model at a different state along a short joint motion."""
    xs = [X0 + np.concatenate([0.05 * i * np.ones(5), np.zeros(5)]) for i in range(N)]
    E, p1, p2, M, g = (np.array(t) for t in zip(*(_blocks(x) for x in xs), strict=True))
    w = X0[:5] + np.linspace(0.0, 0.05, N)[:, None]
    return StageProblem(_layout(N), X0, w, E, p1, p2, M, g, c=c, u_prev=np.zeros(5), time_invariant=False)


@pytest.mark.parametrize("with_c", [False, True])
def test_condensed_predictions_are_the_stage_dynamics(with_c):
    N = 8
    c = RNG.normal(scale=1e-3, size=(N, 10)) if with_c else None
    pb = _frozen(N, c=c)
    U = RNG.uniform(-2, 2, 5 * N)
    X = pb.simulate(U)
    _, Hq, _, Hv = pb.markov()
    Fx, Fv = pb.free_response()
    np.testing.assert_allclose(Fx + qk.toeplitz(Hq) @ U, X[:, :5].ravel(), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(Fv + qk.toeplitz(Hv) @ U, X[:, 5:].ravel(), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("time_varying", [False, True])
def test_the_sparse_dynamics_rows_hold_on_the_simulated_trajectory(time_varying):
    N = 6
    c = RNG.normal(scale=1e-3, size=(N, 10))
    pb = _varying(N, c=c) if time_varying else _frozen(N, c=c, u_prev=np.zeros(5))
    b = make_builder("sparse", pb.layout, time_varying=time_varying)
    qp = b.update(pb)
    U = RNG.uniform(-2, 2, 5 * N)
    X = pb.simulate(U)
    e = X.copy()
    e[:, :5] -= pb.w  # the sparse form's states are deviations from the reference
    z = np.zeros(qp.n)
    z[: 10 * N] = e.ravel()
    z[qp.u_slice] = U / qp.u_scale
    rows = slice(0, 10 * N)
    np.testing.assert_allclose((qp.A @ z)[rows], qp.l[rows], rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(qp.l[rows], qp.u[rows])


def test_a_time_varying_builder_on_equal_stages_gives_the_frozen_qp():
    N = 5
    pb = _frozen(N, u_prev=np.full(5, 0.1))
    full = StageProblem(pb.layout, pb.x0, pb.w, *(np.repeat(a, N, axis=0) for a in (pb.E, pb.phi1, pb.phi2, pb.M,
                                                                                        pb.g)),
                        u_prev=pb.u_prev, time_invariant=False)
    a = make_builder("sparse", pb.layout).update(pb).copy()
    b = make_builder("sparse", pb.layout, time_varying=True).update(full)
    for name in ("q", "l", "u"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.A.toarray(), b.A.toarray())
    np.testing.assert_array_equal(a.P.toarray(), b.P.toarray())


def test_both_formulations_reach_one_optimum_with_an_affine_term():
    # A constant drift (a disturbance seen as c) moves the optimum; both forms must follow it alike.
    N = 10
    c = np.tile(np.concatenate([np.zeros(5), np.full(5, 0.02)]), (N, 1))
    pb = _frozen(N, c=c, u_prev=np.zeros(5))
    first, J = {}, {}
    for form in ("condensed", "sparse"):
        qp = make_builder(form, pb.layout).update(pb)
        be = get_backend("qpsolvers:daqp", SolverSettings.tight())
        be.setup(qp)
        sol = be.solve()
        assert sol.status.ok
        first[form], J[form] = qp.inputs(sol.x)[:5], qp.objective(sol.x)
    np.testing.assert_allclose(first["sparse"], first["condensed"], rtol=1e-6, atol=1e-7)
    assert J["sparse"] == pytest.approx(J["condensed"], rel=1e-7, abs=1e-12)
    without = make_builder("condensed", pb.layout).update(_frozen(N, u_prev=np.zeros(5), layout=pb.layout))
    assert not np.allclose(without.q, make_builder("condensed", pb.layout).update(pb).q)  # c does enter


def test_stages_that_differ_need_the_sparse_form():
    pb = _varying(4)
    with pytest.raises(ParameterError, match="sparse"):
        make_builder("condensed", pb.layout, time_varying=True)
    with pytest.raises(ParameterError, match="time_varying"):
        make_builder("sparse", pb.layout).update(pb)
    with pytest.raises(ParameterError, match="stages differ"):
        pb.markov()


def test_a_problem_of_another_layout_is_refused():
    b = make_builder("condensed", _layout(4))
    with pytest.raises(ParameterError, match="layout"):
        b.update(_frozen(4))  # same numbers, a different Layout object: its pattern is not the builder's


def test_the_controller_refuses_a_constrained_backend_that_reads_the_problem(monkeypatch):
    # A backend that keeps the limits but reads the StageProblem would get no QP for the acceptance
    # check: the controller says so instead of dropping the limits as it may for "qr".
    import mpcarm.solvers as solvers
    from mpcarm.control import MPC
    from mpcarm.solvers.qr_ import QRBackend

    class ReadsAndLimits(QRBackend):
        enforces_limits = True

    monkeypatch.setitem(solvers._registry, "reads-and-limits-test", ReadsAndLimits)  # this test only
    with pytest.raises(ParameterError, match="stage-wise problem"):
        MPC(ARM, horizon=3, solver="reads-and-limits-test")
    assert not MPC(ARM, horizon=3, solver="qr").constrained


def test_one_affine_term_for_every_stage_equals_the_general_response():
    # the O(N) recursion for a constant c against the N-stage form and a simulation of the model
    N = 9
    c1 = np.random.default_rng(5).normal(size=(1, 10)) * 0.01
    one = _frozen(N, c=c1)
    full = _frozen(N, c=np.tile(c1, (N, 1)), layout=one.layout)
    Fx1, Fv1 = one.free_response()
    Fx, Fv = full.free_response()
    np.testing.assert_allclose(Fx1, Fx, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(Fv1, Fv, rtol=1e-13, atol=1e-15)
    X = one.simulate(np.zeros((N, 5)))
    np.testing.assert_allclose(Fx1, X[:, :5].ravel(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Fv1, X[:, 5:].ravel(), rtol=1e-12, atol=1e-14)
