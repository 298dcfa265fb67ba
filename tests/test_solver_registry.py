"""The backend registry: built-ins, the qpsolvers/CVXPY families, errors, plug-ins, register()."""

from __future__ import annotations

import importlib.metadata
import time

import numpy as np
import pytest
import scipy.sparse as sp

import mpcarm
import mpcarm.solvers as solvers
from mpcarm.exceptions import MpcarmError, SolverNotFound
from mpcarm.qp import QP
from mpcarm.solvers import Backend, Solution, SolverSettings, Status, available, get_backend

REQUIRED = ("qr", "osqp", "clarabel", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp",
            "qpsolvers:quadprog", "qpsolvers:highs", "cvxpy")


class MyBackend(Backend):
    """A third-party backend: equality-constrained QPs by the KKT system, in NumPy.

    Rows with ``l == u`` are equalities; rows with both sides infinite are ignored; a finite
    inequality side makes it give up with ``Status.ERROR`` (it has no active-set logic).
    """

    name = "mytest"
    preferred_formulation = "condensed"

    def setup(self, qp: QP) -> None:
        self.qp = qp

    def solve(self) -> Solution:
        qp = self.qp
        t0 = time.perf_counter()
        eq = np.isfinite(qp.l) & (qp.l == qp.u)
        if np.any((np.isfinite(qp.l) | np.isfinite(qp.u)) & ~eq):
            return Solution(status=Status.ERROR)
        A = qp.A.toarray()[eq]
        P = qp.P_full().toarray()
        m = A.shape[0]
        K = np.block([[P, A.T], [A, np.zeros((m, m))]])
        sol = np.linalg.solve(K, np.concatenate([-qp.q, qp.u[eq]]))
        x = sol[: qp.n]
        y = np.zeros(qp.m)
        y[eq] = sol[qp.n:]
        return Solution(status=Status.SOLVED, x=x, y=y, obj=float(0.5 * x @ P @ x + qp.q @ x), iterations=1,
                        solve_time=time.perf_counter() - t0, raw=sol)


def _equality_qp() -> QP:
    """min (x1^2 + 2 x2^2 + 3 x3^2)/2 - x1  s.t.  x1 + x2 + x3 = 1, x2 - x3 = 0.2, one free row."""
    P = sp.csc_matrix(np.diag([1.0, 2.0, 3.0]))
    A = sp.csc_matrix(np.array([[1.0, 1.0, 1.0], [0.0, 1.0, -1.0], [1.0, 0.0, 0.0]]))
    return QP(P=sp.triu(P, format="csc"), q=np.array([-1.0, 0.0, 0.0]), A=A, l=np.array([1.0, 0.2, -np.inf]),
              u=np.array([1.0, 0.2, np.inf]), formulation="condensed", u_slice=slice(0, 3), s_slice=slice(3, 3))


def _entry_point(name: str = "mytest", value: str = "tests.test_solver_registry:MyBackend"):
    return importlib.metadata.EntryPoint(name=name, value=value, group=solvers.ENTRY_POINT_GROUP)


@pytest.fixture
def plugged(monkeypatch):
    """Make ``mytest`` discoverable through the entry-point group, as an installed package would."""
    real = importlib.metadata.entry_points

    def entry_points(**params):
        if params.get("group") == solvers.ENTRY_POINT_GROUP:
            return importlib.metadata.EntryPoints([_entry_point()])
        return real(**params)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    return entry_points


def test_available_lists_the_builtins_and_the_families():
    names = available()
    missing = [n for n in REQUIRED if n not in names]
    assert not missing, f"not available: {missing}; available: {names}"
    assert len(names) == len(set(names))
    assert names[:3] == ["qr", "osqp", "clarabel"]


@pytest.mark.parametrize("name", REQUIRED)
def test_every_required_backend_instantiates_with_its_name(name):
    be = get_backend(name, SolverSettings.tight())
    assert isinstance(be, Backend)
    assert be.name == name
    assert be.settings == SolverSettings.tight()
    assert be.preferred_formulation in ("condensed", "sparse")


def test_unknown_backend_raises_solver_not_found():
    with pytest.raises(SolverNotFound) as info:
        get_backend("nope")
    err = info.value
    assert isinstance(err, LookupError) and isinstance(err, MpcarmError)
    assert err.solver == "nope"
    assert err.available == available()
    for name in ("qr", "osqp", "clarabel", "qpsolvers:daqp", "cvxpy"):
        assert name in str(err)
    assert solvers.ENTRY_POINT_GROUP in str(err)  # the way to add a third-party backend


def test_unknown_family_member_names_the_pip_hint():
    with pytest.raises(LookupError) as info:
        get_backend("qpsolvers:notasolver")
    err = info.value
    assert isinstance(err, SolverNotFound)
    assert "qpsolvers:notasolver" in str(err) and "qpsolvers:daqp" in str(err)
    assert "pip install 'mpcarm[solvers]'" in str(err)
    with pytest.raises(SolverNotFound, match="CVXPY lists no installed QP solver 'NOTASOLVER'"):
        get_backend("cvxpy:NOTASOLVER")  # cvxpy is installed: "pip install cvxpy" would not help


def test_a_missing_known_sub_solver_names_its_extra(monkeypatch):
    # qpsolvers:piqp "not installed": pretend qpsolvers does not find it
    import mpcarm.solvers.qpsolvers_ as qps

    monkeypatch.setattr(qps, "installed", lambda: ["daqp"])
    with pytest.raises(SolverNotFound, match=r"pip install 'mpcarm\[piqp\]'"):
        get_backend("qpsolvers:piqp")


def test_solver_not_found_is_exported_at_the_top_level():
    assert mpcarm.SolverNotFound is SolverNotFound


def test_entry_point_plugin_is_listed_and_solves(plugged):
    assert "mytest" in available()
    be = get_backend("mytest", SolverSettings.tight())
    assert type(be).__name__ == "MyBackend" and be.settings == SolverSettings.tight()
    qp = _equality_qp()
    be.setup(qp)
    sol = be.solve()
    assert sol.status == Status.SOLVED
    res = qp.residuals(sol.x, sol.y)
    assert res["primal"] < 1e-12 and res["dual"] < 1e-12
    ref = get_backend("clarabel", SolverSettings.tight())
    ref.setup(qp)
    ref_sol = ref.solve()
    np.testing.assert_allclose(sol.x, ref_sol.x, atol=1e-8)
    np.testing.assert_allclose(sol.y, ref_sol.y, atol=1e-7)  # the same (OSQP) sign convention


def test_entry_point_plugin_leaves_builtins_alone(plugged):
    names = available()
    assert names.index("mytest") > names.index("cvxpy")  # plug-ins come last
    assert get_backend("osqp").name == "osqp"


def test_broken_plugin_does_not_break_the_registry(monkeypatch):
    def entry_points(**params):
        return importlib.metadata.EntryPoints([_entry_point("broken", "no_such_package.backend:Nothing"),
                                               _entry_point()])

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    names = available()
    assert "broken" not in names and "mytest" in names
    with pytest.raises(SolverNotFound):
        get_backend("broken")


def test_register_adds_a_backend(monkeypatch):
    monkeypatch.setattr(solvers, "_registry", {})
    solvers.register("numpy-kkt", MyBackend)
    assert "numpy-kkt" in available()
    be = get_backend("numpy-kkt", SolverSettings(eps_abs=1e-9))
    assert isinstance(be, MyBackend) and be.settings.eps_abs == 1e-9
    be.setup(_equality_qp())
    assert be.solve().status == Status.SOLVED


def test_register_overrides_a_builtin_name(monkeypatch):
    monkeypatch.setattr(solvers, "_registry", {})
    solvers.register("osqp", lambda settings: MyBackend(settings))
    assert isinstance(get_backend("osqp"), MyBackend)
    assert available().count("osqp") == 1


def test_family_modules_list_their_installed_solvers():
    import qpsolvers

    from mpcarm.solvers import cvxpy_, qpsolvers_

    assert set(qpsolvers_.installed()) <= set(qpsolvers.available_solvers)
    assert {"daqp", "proxqp", "piqp", "quadprog", "highs"} <= set(qpsolvers_.installed())
    assert [f"qpsolvers:{n}" for n in qpsolvers_.installed()] == [n for n in available() if n.startswith("qpsolvers:")]
    assert [f"cvxpy:{n}" for n in cvxpy_.installed()] == [n for n in available() if n.startswith("cvxpy:")]
    assert cvxpy_.make(None, None).name == "cvxpy"
    with pytest.raises(ValueError):
        qpsolvers_.make(None, None)


def test_default_settings_per_backend():
    # get_backend(name) without settings: OSQP (any route) at 1e-4, the others at 1e-6;
    # settings that are given pass through unchanged.
    for name in ("osqp", "qpsolvers:osqp", "cvxpy:OSQP", "cvxpy"):
        be = get_backend(name)
        assert be.settings == SolverSettings.default(name) and be.settings.eps_abs == be.settings.eps_rel == 1e-4
    for name in ("clarabel", "daqp", "qpsolvers:proxqp", "cvxpy:CLARABEL"):
        assert get_backend(name).settings == SolverSettings() == SolverSettings.default(name)
    given = SolverSettings(eps_abs=1e-7, eps_rel=1e-7)
    assert get_backend("osqp", given).settings is given


def test_tight_settings_per_backend():
    assert SolverSettings.tight().eps_abs == 1e-10
    assert SolverSettings.tight("qpsolvers:daqp").eps_abs == 1e-10
    assert SolverSettings.tight("cvxpy:PROXQP").eps_abs == 1e-12  # through CVXPY only
    assert SolverSettings.tight("qpsolvers:proxqp").eps_abs == 1e-10
    for name in ("clarabel", "qpsolvers:piqp", "cvxpy:CLARABEL"):  # interior point: 1e-12
        assert SolverSettings.tight(name).eps_abs == SolverSettings.tight(name).eps_rel == 1e-12
    for name in ("osqp", "qpsolvers:osqp", "cvxpy:OSQP", "cvxpy"):  # first order: 1e-8
        assert SolverSettings.tight(name).eps_abs == 1e-8
