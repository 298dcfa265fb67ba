"""The shipped task-space problems on every other constrained route (tests/test_task_space.py has the rest).

Apart from tests/test_task_space.py so that ``make test``'s workers (a file each) share the long
closed loops: these are about half of that file's time. ``paper_box`` and ``ur5_shelf`` with their
hard keep-out boxes, on each route of :func:`closed_loops.closed_loop_backends` that the other file
does not run: every clearance >= -1 mm and the goal reached.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from closed_loops import closed_loop_backends, run

from mpcarm.control.task_space import min_clearance
from mpcarm.model import PaperArmModel
from mpcarm.problem import load_problem

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
SHIPPED = ["paper_box", "ur5_shelf"]
QR_FREE = ["riccati", "daqp", "osqp", "clarabel"]  # run by tests/test_task_space.py, with and without the box


def _shipped(name):
    return lambda: load_problem(PROBLEMS / f"{name}.toml")


def _model_of(problem):
    return PaperArmModel(problem.controller_arm()) if problem.robot is None else problem.controller_model()


OTHER_BACKENDS = [b for b in closed_loop_backends() if b not in QR_FREE]


@pytest.mark.slow
@pytest.mark.parametrize("solver", OTHER_BACKENDS)
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_problem_keeps_clear_on_every_constrained_backend(name, solver):
    # the other routes of closed_loop_backends(): the constrained run only (the unconstrained one is the
    # same QP without the task rows, in tests/test_task_space.py)
    held = run(name, _shipped(name), solver)
    model, task = _model_of(held.problem), held.problem.limits.task
    assert min(min_clearance(model, task, held.q).values()) >= -1e-3
    end = np.linalg.norm(model.frame_placement(held.q[-1], held.problem.point)[0]
                         - model.frame_placement(held.q_ref[-1], held.problem.point)[0])
    assert end < 1e-4  # the goal reached (m)
