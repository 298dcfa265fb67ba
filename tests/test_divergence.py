"""Runaways: the simulation stops cleanly at a diverged step and says when and why.

The torque-starved move (issue #13): a heavy payload the controller knows, and a shoulder torque
limit below the gravity torque it must hold, so that no controller can keep the arm on the path;
the plant falls and spins up. Against it, the shipped runs (including the unconstrained qr on the
fast move, which breaks the limits on purpose) must not count as diverged.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from mpcarm import Arm
from mpcarm.cli import main
from mpcarm.control.settings import LimitSettings
from mpcarm.problem import load_problem
from mpcarm.simulation import simulate
from mpcarm.simulation.divergence import DivergenceLimits, check

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
LIMITS = LimitSettings().resolved(Arm.default().params)


def _starved_document() -> dict:
    doc = tomllib.loads((PROBLEMS / "paper_demo.toml").read_text())
    doc["arm"]["file"] = str(PROBLEMS / "arms" / "default.toml")
    doc["simulation"] |= {"payload": 2.0, "controller_payload": 2.0}
    doc["reference"] = {"time_law": "path"}  # the limit-aware law would refuse the path (PathError)
    problem = load_problem_from(doc)
    arm = Arm(problem.controller_arm())
    g = arm.dynamics(arm.ik(problem.path.start, point=problem.path.point), np.zeros(5))[2]
    tau = np.abs(g) + 5.0
    tau[1] = 0.5 * abs(g[1])  # the shoulder cannot hold the arm
    doc["limits"]["tau_max"] = tau.tolist()
    return doc


def load_problem_from(doc: dict, tmp: Path | None = None):  # noqa: ANN201
    import tempfile

    path = Path(tempfile.mkdtemp() if tmp is None else tmp) / "starved.toml"
    path.write_text(tomli_w.dumps(doc))
    return load_problem(path)


@pytest.mark.parametrize("solver", ["qr", "daqp"])
def test_a_torque_starved_move_stops_at_the_diverged_step(solver):
    res = simulate(load_problem_from(_starved_document()), solver=solver)
    s = res.summary()
    d = s["diverged"]
    assert d is not None and d["reason"] and d["step"] == s["steps"] - 1  # the diverged step is the last kept
    assert d["t_s"] == pytest.approx(res.t[d["step"]])
    assert s["steps"] < len(res.reference) - 1  # it stopped before the reference's end
    # what is kept is finite and consistent: one state more than steps, every array cut alike
    for arr in (res.q, res.qd, res.tau_planned, res.tau_applied, res.step_times, res.integration_error):
        assert np.all(np.isfinite(arr))
    assert len(res.q) == len(res.t) == len(res.status) + 1 == len(res.cost) + 1
    # the reason is true of the last kept step
    assert check(res.tau_planned[-1], np.concatenate([res.q[-1], res.qd[-1]]), res.integration_error[-1],
                 res.limits) == d["reason"]


@pytest.mark.slow
@pytest.mark.parametrize(("problem", "solver", "law"), [
    ("paper_demo", "qr", None), ("paper_demo_payload", "qr", None), ("limits_fast_move", "qr", "path"),
    ("limits_fast_move", "daqp", "path"), ("limits_fast_move", "qr", "limits"),
])
def test_working_runs_do_not_count_as_diverged(problem, solver, law):
    p = load_problem(PROBLEMS / f"{problem}.toml")
    if law:
        p = replace(p, reference=replace(p.reference, time_law=law))
    res = simulate(p, solver=solver)
    assert res.summary()["diverged"] is None
    assert len(res.status) == len(res.reference) - 1


def test_check_names_each_reason_and_passes_a_normal_state():
    x = np.zeros(10)
    x[:5] = 0.5 * (LIMITS.q_min + LIMITS.q_max)
    tau = 0.5 * LIMITS.tau_max
    assert check(tau, x, 1e-12, LIMITS) == ""
    assert "no longer finite" in check(tau, np.full(10, np.nan), 0.0, LIMITS)
    assert "error estimate" in check(tau, x, 1.0, LIMITS)
    big = tau.copy()
    big[2] = 200 * LIMITS.tau_max[2]
    assert check(big, x, 0.0, LIMITS).startswith("joint 3: planned torque")
    fast = x.copy()
    fast[5 + 1] = -20 * LIMITS.qd_max[1]
    assert check(tau, fast, 0.0, LIMITS).startswith("joint 2: speed")
    far = x.copy()
    far[4] = LIMITS.q_max[4] + (LIMITS.q_max[4] - LIMITS.q_min[4])
    assert check(tau, far, 0.0, LIMITS).startswith("joint 5: angle")
    # just inside every threshold: not diverged
    edge = DivergenceLimits()
    near = x.copy()
    near[5:] = 0.99 * edge.speed_factor * LIMITS.qd_max
    assert check(0.99 * edge.torque_factor * LIMITS.tau_max, near, 0.99 * edge.integration_error, LIMITS) == ""


def test_the_cli_writes_the_files_warns_once_and_exits_3(tmp_path, capsys):
    path = tmp_path / "starved.toml"
    path.write_text(tomli_w.dumps(_starved_document()))
    code = main(["run", str(path), "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert code == 3
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: the run diverged at step ")
    assert "diverged" in out  # the summary table says it too
    assert {p.name for p in (tmp_path / "out").iterdir()} >= {"result.npz", "summary.json", "fig6.png"}
