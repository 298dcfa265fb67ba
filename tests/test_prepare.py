"""``MPC.prepare``: every kernel a run needs compiled before its first step, the controller's state untouched.

* A prepared closed loop compiles nothing: every numba dispatcher of mpcarm has the same set of
  signatures at the end of the run as at its first step (:mod:`tests.compiled_paths`, one fresh
  interpreter per configuration: numba's dispatchers are the process's, and in this one other
  tests have compiled most paths already). Configurations: qr on the paper demo and on its
  payload problem (the estimator's gate opens mid-run), lqr on the latter; riccati on the fast
  move (soft limits in the exact mode, the rate-aware terminal cost), with an iteration cap
  (deadline stops in the loop) and with the LTV prediction; daqp on the fast move, and with a
  time budget no solve keeps (every step falls back); riccati on the UR5 (6 joints) with
  ``compile_per_size = False``: the per-size kernels of a 6-joint arm take about a minute to
  compile on a machine whose cache lacks them, the run-time-size ones are shared by every size.
* A run with ``prepare()`` is the run without it, bit for bit (closed loops of shipped problems;
  a controller prepared in the middle of its run).
* ``prepare`` is idempotent, its arguments are checked, and the summary reports its time
  (``prepare_s``, the CLI's table) apart from the step times.

No test here times anything: the figures are a benchmark's (``python -m solvers_bench.prepare``).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import closed_loops
import compiled_paths
import numpy as np
import pytest

from mpcarm import Arm
from mpcarm.cli import format_summary
from mpcarm.control import MPC, Weights
from mpcarm.control.settings import LimitSettings
from mpcarm.exceptions import ParameterError
from mpcarm.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"

LOOPS = {
    "qr, paper demo": {"problem": "paper_demo", "solver": "qr"},
    "qr, paper demo with its payload": {"problem": "paper_demo_payload", "solver": "qr"},
    "riccati, fast move": {"problem": "limits_fast_move", "solver": "riccati"},
    "riccati, fast move, iteration cap": {"problem": "limits_fast_move", "solver": "riccati",
                                          "options": {"deadline_iterations": 3}, "max_steps": 120},
    "daqp, fast move": {"problem": "limits_fast_move", "solver": "daqp"},
    "daqp, fast move, every solve over its time budget": {"problem": "limits_fast_move", "solver": "daqp",
                                                          "time_budget": 1e-7, "max_steps": 60},
    "riccati, fast move, ltv prediction": {"problem": "limits_fast_move", "solver": "riccati", "prediction": "ltv",
                                           "max_steps": 120},
    "lqr, paper demo with its payload": {"problem": "paper_demo_payload", "solver": "lqr"},
    "riccati, UR5, run-time sizes": {"problem": "ur5_pick_place", "solver": "riccati",
                                     "options": {"compile_per_size": False}},
}


def test_the_dispatcher_walk_finds_every_kernel_of_the_sources():
    """:func:`compiled_paths.dispatchers` sees every ``@njit`` function of mpcarm (so the loop test is not vacuous)."""
    import importlib

    expected = set()
    for path in sorted((ROOT / "mpcarm").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and any(
                    "njit" in ast.unparse(d) or "jit(" in ast.unparse(d) for d in node.decorator_list):
                module = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                expected.add((module, node.name))
    assert len(expected) > 50
    for module in {m for m, _ in expected}:
        importlib.import_module(module)
    found = {(d.py_func.__module__, d.py_func.__name__) for d in compiled_paths.dispatchers().values()}
    assert expected <= found, sorted(expected - found)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(LOOPS))
def test_a_prepared_run_compiles_nothing_in_its_loop(name):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, str(ROOT / "tests" / "compiled_paths.py"), json.dumps(LOOPS[name])],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=1800)
    assert out.returncode == 0, out.stderr[-4000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["steps"] >= 50 and report["compiled"] >= 10  # a real run, whose kernels the walk saw
    assert report["prepare_s"] > 0
    assert report["new"] == {}, f"compiled in the loop: {report['new']}"
    if "cap" in name:  # the cap stopped solves in the loop: the deadline path was taken, not only prepared
        # (each stopped step used the iterate or the fallback's better plan; the other steps: the warm check)
        assert sum(n for status, n in report["statuses"].items() if status != "solved") > 0
    if "budget" in name:  # every step fell back (the clipped qr solution)
        assert set(report["statuses"]) <= {"fallback_shifted", "fallback_clipped"}


def _same_run(a, b):
    for name in ("q", "qd", "tau_planned", "tau_applied", "u", "cost", "iterations", "step_times"):
        if name == "step_times":
            assert a.step_times.shape == b.step_times.shape
            continue
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.soft_limits, b.soft_limits)


def test_a_prepared_run_is_bit_for_bit_the_unprepared_one_qr():
    problem = load_problem(PROBLEMS / "paper_demo.toml")
    prepared = closed_loops.run("paper_demo", lambda: problem, "qr")
    plain = closed_loops.run("paper_demo", lambda: problem, "qr", prepare=False)
    _same_run(prepared, plain)
    assert prepared.prepare_time > 0 and plain.prepare_time == 0.0
    s = prepared.summary()
    assert s["prepare_s"] == prepared.prepare_time and plain.summary()["prepare_s"] == 0.0
    assert "preparation" in format_summary(s)


@pytest.fixture(scope="module")
def fast_move():
    p = load_problem(PROBLEMS / "limits_fast_move.toml")  # every limit on, soft speeds, angles and rates
    ref = p.make_reference()
    n = 61  # 60 steps (the key of tests/test_riccati.py's runs)
    per_sample = ("t", "y", "yd", "ydd", "yddd", "q", "qd", "qdd", "segment", "sigma", "sigmad", "sigmadd",
                  "sigmaddd")
    return p, replace(ref, **{k: getattr(ref, k)[:n] for k in per_sample})


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["riccati", "daqp"])
def test_a_prepared_run_is_bit_for_bit_the_unprepared_one_constrained(fast_move, solver):
    problem, ref = fast_move
    prepared = closed_loops.run("limits_fast_move/60 steps", lambda: problem, solver, reference=ref)
    plain = closed_loops.run("limits_fast_move/60 steps", lambda: problem, solver, reference=ref, prepare=False)
    _same_run(prepared, plain)
    assert set(prepared.status) == {"solved"}  # (a run that solved: the paths compared are the loop's own)


def _controller(**kw):
    limits = LimitSettings(torque=True, velocity=True, position=True, du_max=20.0,
                           soft={"velocity": True, "position": True, "du": True})
    base = dict(horizon=10, Ts=0.01, weights=Weights(qy=1.0, qu=0.001), solver="riccati", limits=limits)
    return MPC(Arm.default(), **(base | kw))


def _states(ctrl, k0, n):
    """States and references of a move away from rest (steps k0..k0+n-1), the same for every controller."""
    rng = np.random.default_rng(k0)
    nj = ctrl.nj
    out = []
    for k in range(k0, k0 + n):
        q = 0.1 * np.sin(0.05 * k + np.arange(nj))
        qd = 0.2 * np.cos(0.05 * k + np.arange(nj)) + 1e-3 * rng.standard_normal(nj)
        w = q + 0.02 * np.arange(1, ctrl.horizon + 1)[:, None]
        out.append((np.concatenate([q, qd]), w))
    return out


@pytest.mark.parametrize("solver", ["riccati", "daqp", "qr"])
def test_prepare_in_the_middle_of_a_run_changes_nothing(solver):
    a, b = _controller(solver=solver), _controller(solver=solver)
    for x, w in _states(a, 0, 4):
        a.step(x, w)
        b.step(x, w)
    assert a.prepare() > 0 and a.prepared and not b.prepared
    for x, w in _states(a, 4, 6):
        ra, rb = a.step(x, w), b.step(x, w)
        for field in ("tau", "u", "U", "Y"):
            np.testing.assert_array_equal(getattr(ra, field), getattr(rb, field), err_msg=field)
        assert (ra.cost, ra.status, ra.iterations, ra.soft_limits) == (rb.cost, rb.status, rb.iterations,
                                                                       rb.soft_limits)
    assert a.k == b.k == 10


def test_prepare_is_idempotent_and_checks_its_arguments():
    ctrl = _controller(solver="daqp", time_budget=0.05)
    x, w = _states(ctrl, 0, 1)[0]
    with pytest.raises(ParameterError, match="both"):
        ctrl.prepare(x)
    with pytest.raises(ParameterError):
        ctrl.prepare(x[:3], w)
    assert ctrl.prepare_time is None and not ctrl.prepared
    t = ctrl.prepare()  # the default point: the middle of the position limits, at rest
    assert t > 0 and ctrl.prepare_time == t
    assert ctrl.prepare(x, w) == 0.0 and ctrl.prepare_time == t  # a second call does nothing
    ctrl.reset()
    assert ctrl.prepared and ctrl.k == 0


def test_the_inputs_reach_the_kernels_as_c_ordered_float64_arrays():
    """A Fortran-ordered or read-only reference is copied (the types prepare compiled), and gives the same step."""
    a, b = _controller(solver="qr"), _controller(solver="qr")
    x, w = _states(a, 0, 1)[0]
    wf = np.asfortranarray(w)
    wr = w.copy()
    wr.flags.writeable = False
    xc, wc = a.check_inputs(x, wf)
    assert wc.flags.c_contiguous and wc.flags.writeable and wc is not wf
    assert a.check_inputs(x, w)[1] is w  # the controller's own arrays: not copied
    assert a.check_inputs(x, wr)[1].flags.writeable
    np.testing.assert_array_equal(a.step(x, wf).tau, b.step(x, w).tau)
