"""The shipped robot problems end to end (issue #24): URDF arms from problem files.

- every shipped robot problem (``[arm] robot`` or ``urdf``) runs with qr, lqr, daqp, riccati, clarabel
  and osqp and meets the paper-grade targets where no limit binds (RMS <= 0.5 mm, max <= 2 mm), with
  every hard limit kept;
- on the MuJoCo plant with a payload the controller does not know, the disturbance estimator makes
  the tracking offset-free (and without it, it is not);
- one command-line run writes the summary, whose pose error has its orientation part;
- each error of a robot problem file is one ``error:`` line naming the file, and writes nothing.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from closed_loops import run

from mpcarm.cli import main
from mpcarm.control.task_space import constraint_names, min_clearance
from mpcarm.problem import load_problem, problem_from_dict
from solvers_bench.robots import robot_problems

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
ROBOT_PROBLEMS = robot_problems(ROOT)
SOLVERS = ("qr", "lqr", "daqp", "riccati", "clarabel", "osqp")
RMS_MM, MAX_MM = 0.5, 2.0
"""The paper-grade tracking targets (issue #24) where no limit binds."""
HARD_TOL = {"q_limit_excess": 1e-6, "qd_limit_excess": 1e-6, "tau_limit_excess": 1e-6}
"""How far past a hard limit a kept limit may be (rad, rad/s, N m): the solvers' tolerances."""
KNOWN_FALLBACKS = {("ur5_shelf", "osqp"): (0.03, "OSQP reaches its 10 000-iteration cap on a few steps where the "
                                           "shelf starts to bind (how many varies from run to run: its adaptive "
                                           "rho is timed); the shifted plan keeps the tool clear "
                                           "(tests/test_task_space.py)")}
"""The share of its steps a shipped run may fall back on, with the reason (none unless listed here)."""
TASK_TOL = 1e-3
"""How far into a hard task-space constraint the closed loop may go (m): the linearisation's error (issue 27)."""


def _problem(name: str):
    return load_problem(PROBLEMS / f"{name}.toml")


def test_the_robot_problems_are_shipped() -> None:
    assert {"ur5_pick_place", "panda_line_arc", "panda_mujoco_payload"} <= set(ROBOT_PROBLEMS)


@pytest.mark.slow
@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("name", ROBOT_PROBLEMS)
def test_shipped_robot_problem_tracks_and_keeps_its_limits(name: str, solver: str) -> None:
    r = run(name, lambda: _problem(name), solver)
    s = r.summary()
    assert s["robot"] == r.problem.robot.name and s["joints"] == r.problem.robot.base_model.nv == r.q.shape[1]
    assert not s["diverged"] and s["fallbacks"] <= KNOWN_FALLBACKS.get((name, solver), (0, ""))[0] * len(r.status)
    for key, tol in HARD_TOL.items():  # every group is hard in these files: kept wherever it binds
        assert s[key] <= tol, (key, s[key])
    binds = any(s[key] > -1e-3 for key in HARD_TOL)  # a limit reached: tracking may yield to it
    task = r.problem.limits.task if solver not in ("qr", "lqr") else ()  # (the unconstrained solvers ignore them)
    if task:  # the task-space constraints (hard in these files): kept; binding, they too take tracking
        model = r.problem.controller_model()
        clear = min_clearance(model, task, r.q)
        assert min(clear.values()) >= -TASK_TOL, clear
        binds = binds or any(clear[n] <= c.margin + TASK_TOL for n, c in zip(constraint_names(task), task, strict=True))
    if not binds:  # the shipped paths stay inside the limits: the tracking targets apply
        assert s["cartesian_rms_mm"] <= RMS_MM and s["cartesian_max_mm"] <= MAX_MM, s
        assert s["orientation_max_mrad"] <= 5.0, s["orientation_max_mrad"]
    assert s["end_error_mm"] <= 0.05, s["end_error_mm"]  # settled on the last pose (offset-free)


@pytest.mark.slow
def test_mujoco_payload_is_offset_free_with_the_estimator_and_not_without() -> None:
    name = "panda_mujoco_payload"
    on = run(name, lambda: _problem(name), "riccati")
    data = tomllib.loads((PROBLEMS / f"{name}.toml").read_text())
    data.setdefault("estimator", {})["disturbance"] = "off"
    off = run(name + "/disturbance=off", lambda: problem_from_dict(data, base_dir=PROBLEMS), "riccati")
    s_on, s_off = on.summary(), off.summary()
    assert s_on["plant"] == s_off["plant"] == "mujoco"
    assert s_on["payload_kg"] == 1.0 and s_on["controller_payload_kg"] == 0.0
    # Without the estimator the unknown kilogram leaves a steady offset at the end of the hold...
    assert s_off["end_error_mm"] > 20 * max(s_on["end_error_mm"], 1e-3)
    # ... with it the arm ends on the pose, and tracks better all along.
    assert s_on["end_error_mm"] <= 0.05
    assert s_on["cartesian_max_mm"] < s_off["cartesian_max_mm"]
    assert s_on["cartesian_rms_mm"] < s_off["cartesian_rms_mm"]


def test_cli_runs_a_urdf_robot(tmp_path: Path, capsys) -> None:
    out = tmp_path / "ur5"
    assert main(["run", str(PROBLEMS / "ur5_pick_place.toml"), "--solver", "qr", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robot"] == "ur5" and summary["joints"] == 6 and summary["plant"] == "rk4"
    assert np.isfinite(summary["orientation_rms_mrad"]) and np.isfinite(summary["orientation_max_mrad"])
    assert "orientation" in stdout and "ur5" in stdout
    assert (out / "fig6.png").stat().st_size > 0
    with np.load(out / "result.npz") as npz:
        assert npz["q"].shape[1] == 6


# -- errors of robot problem files: one line naming the file, nothing written ----------------
UR5 = (PROBLEMS / "ur5_pick_place.toml").read_text()


def _cli_error(capsys, path: Path) -> str:
    out = path.parent / "out"
    assert main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ") and "Traceback" not in err, err
    assert not out.exists()
    return lines[0]


def _urdf_problem(tmp_path: Path, urdf_text: str, frame: str = "tool0", extra: str = "") -> Path:
    (tmp_path / "arm.urdf").write_text(urdf_text)
    text = UR5.replace('robot = "ur5"                         # example-robot-data\'s ur5_robot.urdf',
                       'urdf = "arm.urdf"').replace('frame = "tool0"', f'frame = "{frame}"{extra}')
    assert 'urdf = "arm.urdf"' in text
    p = tmp_path / "p.toml"
    p.write_text(text)
    return p


def _ur5_urdf() -> str:
    from mpcarm.model.robots import robot_urdf

    return robot_urdf("ur5").read_text()


def test_a_urdf_that_does_not_parse(tmp_path: Path, capsys) -> None:
    line = _cli_error(capsys, _urdf_problem(tmp_path, "<robot name='x'><link name='a'>"))
    assert "arm.urdf" in line and "arm.urdf" in line.split(": ", 2)[2]


def test_a_missing_frame(tmp_path: Path, capsys) -> None:
    line = _cli_error(capsys, _urdf_problem(tmp_path, _ur5_urdf(), frame="nowhere"))
    assert "arm.frame" in line and "'nowhere'" in line


def test_a_missing_locked_joint(tmp_path: Path, capsys) -> None:
    p = _urdf_problem(tmp_path, _ur5_urdf(), extra="\nlocked_joints = { finger_joint = 0.0 }")
    line = _cli_error(capsys, p)
    assert "locked_joints" in line and "finger_joint" in line


def test_a_joint_without_the_limit_a_group_needs(tmp_path: Path, capsys) -> None:
    text = _ur5_urdf()
    i = text.index('effort="', text.index('name="elbow_joint"'))
    j = text.index('"', i + len('effort="'))
    p = _urdf_problem(tmp_path, text[:i] + 'effort="0' + text[j:])  # no torque limit on the elbow
    line = _cli_error(capsys, p)
    assert "limits.torque" in line and "'elbow_joint'" in line and "tau_max" in line


def test_a_robot_name_example_robot_data_does_not_have(tmp_path: Path, capsys) -> None:
    p = tmp_path / "p.toml"
    p.write_text(UR5.replace('robot = "ur5"', 'robot = "r2d2"'))
    line = _cli_error(capsys, p)
    assert "arm.robot" in line and "'r2d2'" in line and "ur5" in line


def test_a_mujoco_model_whose_joints_are_not_the_urdfs(tmp_path: Path, capsys) -> None:
    mjcf = tmp_path / "two.xml"  # a two-joint arm: not the UR5's six joints
    mjcf.write_text("""<mujoco><worldbody><body name="a"><joint name="j1" type="hinge"/>
      <geom type="capsule" size="0.05" fromto="0 0 0 0 0 0.3" mass="1"/>
      <body name="b" pos="0 0 0.3"><joint name="j2" type="hinge"/>
      <geom type="capsule" size="0.05" fromto="0 0 0 0 0 0.3" mass="1"/></body></body></worldbody></mujoco>""")
    p = tmp_path / "p.toml"
    p.write_text(UR5.replace("[simulation]\n", '[simulation]\nplant = "mujoco"\nmjcf = "two.xml"\n')
                 .replace("payload = 0.0\n", ""))
    line = _cli_error(capsys, p)
    assert "simulation.mjcf" in line and "joint" in line
