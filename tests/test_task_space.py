"""Task-space constraints (issue 27): geometry, linearisation, QP rows, backends, closed loops.

Truths, independent of the code under test: the signed distances of points whose distance is
known by construction (a point placed along a face normal, off a corner); finite differences of
the exact clearance and of the frame positions; the stage dynamics' own simulation of a plan
(:meth:`StageProblem.simulate`); the KKT residuals of the QP; the exact clearance along the
plant's joint trajectory of a closed loop.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from closed_loops import run
from problem_texts import TINY

from mpcarm import ModelError, ParameterError, ProblemFileError
from mpcarm.cli import main
from mpcarm.control import MPC, _kernel
from mpcarm.control.settings import LimitSettings
from mpcarm.control.task_space import (
    Box,
    Plane,
    Sphere,
    binding,
    check_start_and_goal,
    clearances,
    constraint_names,
    linearised_rows,
    min_clearance,
)
from mpcarm.model import PaperArmModel, PinocchioModel
from mpcarm.model.robots import robot_urdf
from mpcarm.model.urdf_edit import rpy_matrix
from mpcarm.problem import load_problem
from mpcarm.qp import Layout, SoftTaskLimit, StageProblem, TaskLimit, make_builder
from mpcarm.simulation import simulate
from mpcarm.solvers import SolverSettings, get_backend

RNG_SEED = 27
PROBLEMS = Path(__file__).resolve().parents[1] / "problems"


def _rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    return Q if np.linalg.det(Q) > 0 else -Q


# -- geometry ---------------------------------------------------------------------------------
def test_plane_clearance_is_the_signed_distance_along_its_unit_normal():
    pl = Plane("P", (0.0, 0.0, 2.0), 0.1)  # the normal normalised; offset along the unit normal
    assert np.allclose(pl.normal, [0, 0, 1])
    assert pl.clearance(np.array([0.3, -0.2, 0.25])) == pytest.approx(0.15)
    assert pl.clearance(np.array([0.0, 0.0, 0.05])) == pytest.approx(-0.05)
    through = Plane("P", (1.0, 1.0, 0.0), through=(0.2, 0.0, 0.0))
    assert through.offset == pytest.approx(0.2 / np.sqrt(2))
    assert through.clearance(np.array([0.2, 0.0, 5.0])) == pytest.approx(0.0, abs=1e-15)


def test_sphere_clearance_and_direction():
    s = Sphere("P", (0.1, 0.2, 0.3), 0.05)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(10):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        r = rng.uniform(0.0, 0.2)
        n, d = s.linearise(s.centre + r * u)
        assert d == pytest.approx(r - 0.05)
        assert np.allclose(n, u)


def test_box_signed_distance_by_construction():
    rng = np.random.default_rng(RNG_SEED)
    h = np.array([0.1, 0.05, 0.2])
    for R in (None, _rotation(rng)):
        box = Box("P", (0.3, -0.1, 0.2), h, rotation=R)
        axes = np.eye(3) if R is None else R
        c = box.centre
        for k in range(3):
            for sgn in (1.0, -1.0):
                face = c + sgn * h[k] * axes[:, k]
                # outside along the face normal, 3 cm out (within the face: a tangential offset that stays inside it)
                tangential = 0.3 * h[(k + 1) % 3] * axes[:, (k + 1) % 3]
                n, d = box.linearise(face + 0.03 * sgn * axes[:, k] + tangential)
                assert d == pytest.approx(0.03)
                assert np.allclose(n, sgn * axes[:, k])
        # inside, nearest face the one of the smallest half extent (y): minus the distance to it
        n, d = box.linearise(c + 0.02 * axes[:, 1])
        assert d == pytest.approx(-(h[1] - 0.02))
        assert np.allclose(n, axes[:, 1])
        assert box.clearance(c) == pytest.approx(-h.min())
        # off a corner: the distance to the corner, the direction from it
        corner = c + axes @ h
        off = np.array([0.01, 0.02, 0.02])
        n, d = box.linearise(corner + axes @ off)
        assert d == pytest.approx(np.linalg.norm(off))
        assert np.allclose(n, axes @ off / np.linalg.norm(off))


@pytest.mark.parametrize("where", ["outside", "inside"])
def test_linearise_gives_the_gradient_of_the_clearance(where):
    # central differences of the exact clearance at random points (away from the non-smooth sets)
    rng = np.random.default_rng(RNG_SEED)
    box = Box("P", (0.0, 0.0, 0.0), (0.1, 0.2, 0.3), rotation=_rotation(rng))
    cons = [Plane("P", rng.normal(size=3), 0.1), Sphere("P", (0.1, 0.0, 0.0), 0.2), box]
    h = 1e-6
    checked = 0
    while checked < 30:
        p = rng.uniform(-0.6, 0.6, 3)
        for c in cons:
            d = c.clearance(p)
            if (where == "inside") != (d < -0.01) or abs(d) < 0.01:
                continue
            n, _ = c.linearise(p)
            fd = np.array([(c.clearance(p + h * e) - c.clearance(p - h * e)) / (2 * h) for e in np.eye(3)])
            if isinstance(c, Box) and where == "inside":  # the nearest face must be unique for a gradient
                q = np.abs(c.rotation.T @ (p - c.centre)) - c.half_extents
                if np.sort(q)[-1] - np.sort(q)[-2] < 1e-3:
                    continue
            assert np.allclose(n, fd, atol=1e-6), (c, p)
            assert np.linalg.norm(n) == pytest.approx(1.0)
            checked += 1


@pytest.mark.parametrize(("make", "field"), [
    (lambda: Plane("P", (0, 0, 0)), "plane.normal"),
    (lambda: Plane("P", (0, 0, 1), np.nan), "plane.offset"),
    (lambda: Plane("P", (0, 1), 0.0), "plane.normal"),
    (lambda: Sphere("P", (0, 0, 0), -0.1), "sphere.radius"),
    (lambda: Sphere("P", (0, 0, np.inf), 0.1), "sphere.centre"),
    (lambda: Box("P", (0, 0, 0), (0.1, 0.0, 0.1)), "box.half_extents"),
    (lambda: Box("P", (0, 0, 0), (0.1, 0.1, 0.1), rotation=2 * np.eye(3)), "box.rotation"),
    (lambda: Box("P", (0, 0, 0), (0.1, 0.1, 0.1), rotation=-np.eye(3)), "box.rotation"),
    (lambda: Plane("P", (0, 0, 1), margin=-0.01), "plane.margin"),
    (lambda: Plane("P", (0, 0, 1), soft="yes"), "plane.soft"),
    (lambda: Plane("", (0, 0, 1)), "plane.point"),
])
def test_bad_geometry_names_the_field(make, field):
    with pytest.raises(ParameterError) as e:
        make()
    assert e.value.field == field


def test_names_unique_and_frames_checked():
    a, b = Plane("P", (0, 0, 1)), Sphere("T", (0, 0, 0), 0.1)
    assert constraint_names([a, b, Plane("E", (1, 0, 0), name="wall")]) == ("plane 1", "sphere 2", "wall")
    with pytest.raises(ParameterError, match="named 'wall'"):
        constraint_names([Plane("P", (0, 0, 1), name="wall"), Plane("E", (1, 0, 0), name="wall")])
    with pytest.raises(ParameterError) as e:
        LimitSettings(task=(a, "not a constraint"))
    assert e.value.field == "task_constraints"
    with pytest.raises(ModelError, match="no frame 'tool0'"):
        MPC(PaperArmModel(), solver="daqp", limits=LimitSettings(task=(Plane("tool0", (0, 0, 1)),)))


# -- the models' frame Jacobians and the linearisation along random motions ----------------------------
@pytest.fixture(scope="module")
def ur5():
    return PinocchioModel(robot_urdf("ur5"))


def _models(ur5):
    return {"paper": (PaperArmModel(), ("E", "T", "P")), "ur5": (ur5, ("wrist_1_link", "tool0"))}


@pytest.mark.parametrize("arm", ["paper", "ur5"])
def test_frame_jacobian_linear_rows_are_world_aligned_position_derivatives(arm, ur5):
    model, frames = _models(ur5)[arm]
    rng = np.random.default_rng(RNG_SEED)
    h = 1e-6
    for _ in range(3):
        q = rng.uniform(-1.0, 1.0, model.nq)
        for f in frames:
            J = model.frame_jacobian(q, f)
            fd = np.column_stack([(model.frame_placement(q + h * e, f)[0] - model.frame_placement(q - h * e, f)[0])
                                  / (2 * h) for e in np.eye(model.nq)])
            assert np.allclose(J[:3], fd, atol=1e-7)


def _constraints_near(model, frame, q0, rng):
    """A plane, a sphere and a box (outside and inside) at moderate distances of the frame's point at q0."""
    p0 = model.frame_placement(q0, frame)[0]
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    R = _rotation(rng)
    h = np.array([0.05, 0.08, 0.12])
    return [
        Plane(frame, u, float(u @ p0) - 0.07, margin=0.01),
        Sphere(frame, p0 - 0.15 * u, 0.05),
        Box(frame, p0 - R @ (h + np.array([0.03, 0.02, -0.2 * h[2]])), h, rotation=R, margin=0.02),  # off an edge
        Box(frame, p0 - R @ np.array([0.01, -0.02, 0.1]), (0.09, 0.1, 0.12), rotation=R),  # inside, 2 cm below its top
    ]


@pytest.mark.parametrize("arm", ["paper", "ur5"])
def test_linearised_clearance_matches_the_exact_one_to_second_order(arm, ur5):
    # along q(t) = q0 + t dq: d(q(t)) - [d(q0) + t C dq] = O(t^2), C = n' J_p (the QP's row coefficients)
    model, frames = _models(ur5)[arm]
    rng = np.random.default_rng(RNG_SEED)
    ts = np.array([4e-2, 1e-2, 2.5e-3, 6.25e-4])
    for trial in range(4):
        q0 = rng.uniform(-0.8, 0.8, model.nq)
        frame = frames[trial % len(frames)]
        cons = _constraints_near(model, frame, q0, rng)
        C, lower, d0 = linearised_rows(model, cons, q0[None])
        assert np.allclose(d0[0], clearances(model, cons, q0)[0])
        # the row C q >= lower is "linearised clearance >= margin"
        margins = np.array([c.margin for c in cons])
        assert np.allclose(C[0] @ q0 - lower[0] + margins, d0[0])
        for _ in range(3):
            dq = rng.normal(size=model.nq)
            dq /= np.linalg.norm(dq)
            slope = C[0] @ dq
            exact = clearances(model, cons, q0 + ts[:, None] * dq)  # (len(ts), m)
            lin = d0[0] + ts[:, None] * slope
            ratio = np.abs(exact - lin) / ts[:, None] ** 2
            # bounded as t -> 0 (a second-order error): the ratios settle to |d''| / 2, no growth
            assert np.all(ratio[-1] <= 1.5 * ratio[-2] + 1e-6), (arm, ratio)
            assert np.all(ratio <= 50.0), (arm, ratio)  # curvature of the arm and the geometry, m/rad^2
            # the first-order term against central differences of the exact clearance
            h = 1e-6
            fd = (clearances(model, cons, q0 + h * dq)[0] - clearances(model, cons, q0 - h * dq)[0]) / (2 * h)
            assert np.allclose(slope, fd, atol=1e-7)


# -- QP rows -------------------------------------------------------------------------------------
Q0 = np.array([0.0, 0.3, 0.5, 0.2, 0.0])
DQ = np.array([0.0, 0.3, 0.3, 0.0, 0.0])


def _paper_task():
    m = PaperArmModel()
    p0 = m.frame_placement(Q0, "P")[0]
    return m, (Plane("P", (0, 0, 1), p0[2] - 0.01, name="table"),
               Sphere("E", (0.3, 0.3, 0.3), 0.05, soft=True, name="ball"),
               Box("T", (0.3, -0.3, 0.2), (0.05, 0.05, 0.05), margin=0.01, name="crate"))


def _captured(solver="daqp", formulation="condensed", steps=3, **kw):
    """QPs (copies) of a few steps of a run towards a reference that the table plane stops."""
    m, cons = _paper_task()
    ctrl = MPC(m, horizon=12, Ts=0.01, solver=solver, formulation=formulation, strict=True,
               limits=LimitSettings(task=cons, **kw))
    x = np.concatenate([Q0, np.zeros(5)])
    w = np.tile(Q0 + DQ, (12, 1))
    out = []
    for _ in range(steps):
        r = ctrl.step(x, w)
        out.append((ctrl.last_problem, ctrl.last_qp.copy(), r))
        x = np.concatenate([r.Y[0], (r.Y[0] - x[:5]) / 0.01])  # follow the plan (no plant needed here)
    return m, cons, ctrl, out


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_task_rows_read_C_q_against_the_stage_dynamics(formulation):
    # for random plans, each task row's value minus its lower bound is C_i q_{k+i} - b_i with q_{k+i}
    # from the problem's own simulation of the plan
    _, cons, ctrl, caps = _captured(formulation=formulation, steps=2)
    b = ctrl.builder
    groups = {g.name: (g, row, nr) for g, row, nr, _ in b.row_blocks if isinstance(g, TaskLimit)}
    assert set(groups) == {"task", "task_soft"} and isinstance(groups["task_soft"][0], SoftTaskLimit)
    rng = np.random.default_rng(RNG_SEED)
    for pb, qp, _ in caps:
        U = rng.normal(size=(12, 5))
        X = pb.simulate(U.ravel())
        z = np.zeros(qp.n)
        z[qp.u_slice] = U.ravel() / qp.u_scale
        if formulation == "sparse":
            E = X.copy()
            E[:, :5] -= pb.w
            z[:b.u_off] = E.ravel()
        Az = qp.A @ z
        for g, row, nr in groups.values():
            lo_row = row + nr if g.soft else row  # the soft copy that keeps the lower side
            Cq = np.einsum("imb,ib->im", pb.task_rows[:, g.start:g.start + g.count], X[:, :5])
            got = (Az[lo_row:lo_row + nr] - qp.l[lo_row:lo_row + nr]).reshape(12, g.count)  # (+ s, zero here)
            want = Cq - pb.task_lower[:, g.start:g.start + g.count]
            assert np.allclose(got, want, atol=1e-9)


BACKENDS = [(b, f) for b in ("daqp", "osqp", "clarabel", "qpsolvers:daqp", "qpsolvers:piqp", "cvxpy")
            for f in ("condensed", "sparse")] + [("riccati", "sparse")]


@pytest.fixture(scope="module")
def captured_both():
    return {f: _captured(formulation=f, steps=3)[3] for f in ("condensed", "sparse")}


@pytest.mark.parametrize(("backend", "formulation"), BACKENDS)
def test_backends_agree_on_task_qps_and_satisfy_kkt(captured_both, backend, formulation):
    for _, qp, _ in captured_both[formulation]:
        ref = get_backend("qpsolvers:daqp", SolverSettings.tight())
        ref.setup(qp)
        z_ref = ref.solve().x
        be = get_backend(backend, SolverSettings.tight(backend))
        be.setup(qp)
        sol = be.solve()
        assert sol.status.ok, (backend, sol.status)
        U, U_ref = qp.inputs(sol.x), qp.inputs(z_ref)
        tol = 1e-4 if backend == "osqp" else 1e-6
        assert np.linalg.norm(U - U_ref) / max(np.linalg.norm(U_ref), 1.0) <= tol
        res = qp.residuals(sol.x, sol.y)
        scale = 1 + np.max(np.abs(qp.q))
        assert res["primal"] <= 1e-6 * (1 + np.max(np.abs(qp.A @ sol.x)))
        assert res["dual"] <= 1e-4 * scale and res["complementarity"] <= 1e-4 * scale, (backend, res)


def test_the_plan_keeps_the_hard_constraints_and_the_table_binds(captured_both):
    m, cons = _paper_task()
    for formulation, caps in captured_both.items():
        for pb, _, r in caps:
            # linearised rows of the plan >= their bounds (hard: to the solver's tolerance)
            lin = np.einsum("imb,ib->im", pb.task_rows, r.Y) - pb.task_lower
            assert lin[:, :2].min() >= -1e-7, formulation  # the hard ones: table and crate
            # the exact clearance of the planned angles: the margin kept up to the linearisation's error
            d = clearances(m, cons, r.Y)
            assert d[:, 0].min() >= cons[0].margin - 1e-3
        # the table binds: the plan of the last step rests on it
        assert clearances(m, cons, caps[-1][2].Y)[:, 0].min() <= 1e-3
    # and without it the same reference goes below it
    ctrl = MPC(m, horizon=12, Ts=0.01, solver="daqp", strict=True)
    r = ctrl.step(np.concatenate([Q0, np.zeros(5)]), np.tile(Q0 + DQ, (12, 1)))
    assert clearances(m, cons[:1], r.Y).min() < -1e-3


def test_soft_task_constraint_exact_mode_gives_the_hard_plan():
    m, cons = _paper_task()
    soft = (replace(cons[0], soft=True),) + cons[1:]
    _, _, _, hard_caps = _captured(steps=2)
    ctrl = MPC(m, horizon=12, Ts=0.01, solver="daqp", strict=True, limits=LimitSettings(task=soft))
    x = np.concatenate([Q0, np.zeros(5)])
    w = np.tile(Q0 + DQ, (12, 1))
    held = []
    for _, _, r_hard in hard_caps:
        r = ctrl.step(x, w)
        held.append(r.soft_limits)
        assert np.allclose(r.U, r_hard.U, atol=1e-6)
        x = np.concatenate([r.Y[0], (r.Y[0] - x[:5]) / 0.01])
    assert "held" in held  # the table's slack came out positive and the hard version held it
    b = ctrl.builder
    assert [g.name for g in b.soft_groups] == ["velocity", "position", "task_soft"]
    assert b.ns == 5 + 5 + 2  # one slack per joint of the joint groups, one per soft constraint (table, ball)


def test_min_clearance_over_a_trajectory():
    m, cons = _paper_task()
    Q = Q0 + np.linspace(0, 1, 7)[:, None] * DQ
    got = min_clearance(m, cons, Q)
    assert list(got) == ["table", "ball", "crate"]
    C = clearances(m, cons, Q)
    assert got["table"] == C[:, 0].min() and got["crate"] == C[:, 2].min()
    assert min_clearance(m.arm, cons, Q) == got  # the paper's Arm (Problem.controller_model()) as its model
    Cr, _, _ = linearised_rows(m, cons, Q)
    for j, c in enumerate(cons):  # against the model's own frame API, one configuration at a time
        p = m.frame_placement(Q[3], c.point)[0]
        assert C[3, j] == pytest.approx(c.clearance(p), abs=1e-14)
        assert np.allclose(Cr[3, j], c.linearise(p)[0] @ m.frame_jacobian(Q[3], c.point)[:3], atol=1e-14)


# -- closed loops -------------------------------------------------------------------------------------
TABLE = Plane("T", (0, 0, 1), 0.42, name="table")  # 1 cm above the arc's lowest point (z = 0.41)
QR_FREE = ["riccati", "daqp", "osqp", "clarabel"]


def _demo(task):
    def make():
        p = load_problem(PROBLEMS / "paper_demo.toml")
        return replace(p, limits=replace(p.limits, task=task))
    return make


@pytest.mark.slow
@pytest.mark.parametrize("solver", QR_FREE)
def test_closed_loop_keeps_the_tool_above_the_table(solver):
    model = PaperArmModel(load_problem(PROBLEMS / "paper_demo.toml").controller_arm())
    free = run("paper_demo", _demo(()), solver)
    held = run("paper_demo/table", _demo((TABLE,)), solver)
    assert min_clearance(model, (TABLE,), free.q)["table"] < -5e-3  # the unconstrained run dips below
    assert min_clearance(model, (TABLE,), held.q)["table"] >= -1e-3
    assert np.abs(held.q[-1] - held.q_ref[-1]).max() < 1e-3  # reaches the goal
    assert not any(s.startswith("fallback") for s in held.status)


# -- problem files ------------------------------------------------------------------------------------
CONSTRAINED_TINY = TINY + """
[[constraints.plane]]
name = "table"
normal = [0.0, 0.0, 1.0]
offset = 0.3
[[constraints.plane]]
point = "E"
normal = [1.0, 0.0, 0.0]
through = [0.1, 0.0, 0.0]
soft = true
margin = 0.01
[[constraints.sphere]]
name = "ball"
centre = [0.2, 0.3, 0.4]
radius = 0.05
[[constraints.box]]
name = "crate"
point = "P"
centre = [0.3, -0.3, 0.1]
half_extents = [0.05, 0.06, 0.07]
rpy = [0.1, 0.2, 0.3]
margin = 0.02
"""


def test_problem_file_constraints_are_read(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(CONSTRAINED_TINY)
    problem = load_problem(p)
    task = problem.limits.task
    assert [type(c) for c in task] == [Plane, Plane, Sphere, Box]
    assert [c.name for c in task] == ["table", "plane 2", "ball", "crate"]
    assert [c.point for c in task] == [problem.point, "E", problem.point, "P"]
    assert problem.constraint_keys == ("constraints.plane[0]", "constraints.plane[1]", "constraints.sphere[0]",
                                       "constraints.box[0]")
    assert task[1].soft and task[1].margin == 0.01 and task[1].offset == pytest.approx(0.1)
    assert np.allclose(task[3].rotation, rpy_matrix([0.1, 0.2, 0.3])) and task[3].margin == 0.02
    assert problem.limits.resolved(problem.limit_model()).task == task  # the limits carry them to the controller


@pytest.mark.parametrize(("table", "key", "words"), [
    ('[[constraints.plane]]\npoint = "tool0"\nnormal = [0, 0, 1]\noffset = 0.0', "constraints.plane[0].point",
     "no frame 'tool0'"),
    ("[[constraints.plane]]\noffset = 0.0", "constraints.plane[0].normal", "missing key"),
    ("[[constraints.plane]]\nnormal = [0, 0, 0]\noffset = 0.0", "constraints.plane[0].normal", "not be zero"),
    ("[[constraints.plane]]\nnormal = [0, 0, 1]\noffset = 0.0\nthrough = [0, 0, 0]", "constraints.plane[0].offset",
     "one of them"),
    ("[[constraints.sphere]]\ncentre = [0, 0, 0]\nradius = -1.0", "constraints.sphere[0].radius", ">= 0"),
    ("[[constraints.box]]\ncentre = [0, 0, 0]\nhalf_extents = [0.1, 0.0, 0.1]", "constraints.box[0].half_extents",
     "> 0"),
    ("[[constraints.box]]\ncentre = [0, 0, 0]\nhalf_extents = [0.1, 0.1, 0.1]\nsize = 3",
     "constraints.box[0].size", "unknown key"),
    ("[[constraints.sphere]]\nname = \"a\"\ncentre = [0, 0, 0]\nradius = 0.1\n"
     "[[constraints.box]]\nname = \"a\"\ncentre = [0, 0, 0]\nhalf_extents = [0.1, 0.1, 0.1]",
     "constraints.box[0].name", "unique"),
    ("[[constraints.cylinder]]\ncentre = [0, 0, 0]", "constraints.cylinder", "unknown key"),
])
def test_problem_file_constraint_errors_name_the_key(tmp_path, table, key, words):
    p = tmp_path / "c.toml"
    p.write_text(TINY + "\n" + table + "\n")
    with pytest.raises(ProblemFileError) as e:
        load_problem(p)
    assert e.value.key == key and words in str(e.value), str(e.value)


@pytest.mark.parametrize(("table", "end", "key"), [
    # a box around the start point T = (0.45, -0.15, 0.45)
    ('[[constraints.box]]\nname = "crate"\ncentre = [0.45, -0.15, 0.44]\nhalf_extents = [0.05, 0.05, 0.05]',
     "start", "constraints.box[0]"),
    # a wall between the start (y = -0.15) and the goal (y = -0.145): y <= -0.1475
    ('[[constraints.sphere]]\ncentre = [0, 0, 0]\nradius = 0.01\n'
     '[[constraints.plane]]\nname = "wall"\nnormal = [0, -1, 0]\noffset = 0.1475', "goal", "constraints.plane[0]"),
])
def test_start_or_goal_violating_a_hard_constraint_is_refused(tmp_path, capsys, table, end, key):
    p = tmp_path / "c.toml"
    p.write_text(TINY + "\n" + table + "\n")
    problem = load_problem(p)
    hard = problem.limits.task[problem.constraint_keys.index(key)]
    name = hard.name
    with pytest.raises(ParameterError) as e:
        simulate(problem, solver="daqp")
    assert e.value.field == name and f"the {end} puts point T" in str(e.value)
    assert (e.value.problem_file, e.value.problem_key) == (str(p), key)
    assert main(["run", str(p), "--out", str(tmp_path / "out")]) == 2  # the CLI: one line, exit 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {p}: {key}: {name}: the {end}"), lines
    # soft, the same start and goal are the slack's to handle: not refused
    q = problem.make_reference().q
    with pytest.raises(ParameterError):
        check_start_and_goal(_model_of(problem), (hard,), q[0], q[-1])
    check_start_and_goal(_model_of(problem), (replace(hard, soft=True),), q[0], q[-1])


# -- the shipped problems ---------------------------------------------------------------------------
SHIPPED = ["paper_box", "ur5_shelf"]


def _shipped(name, task=None):
    def make():
        p = load_problem(PROBLEMS / f"{name}.toml")
        return p if task is None else replace(p, limits=replace(p.limits, task=task))
    return make


def _model_of(problem):
    return PaperArmModel(problem.controller_arm()) if problem.robot is None else problem.controller_model()


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_problems_pose_hard_keep_out_boxes(name):
    p = load_problem(PROBLEMS / f"{name}.toml")
    assert [type(c) for c in p.limits.task] == [Box] and not p.limits.task[0].soft


@pytest.mark.slow
@pytest.mark.parametrize("solver", QR_FREE)
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_problem_keeps_clear_and_reaches_its_goal(name, solver):
    held = run(name, _shipped(name), solver)
    free = run(f"{name}/no-constraints", _shipped(name, ()), solver)
    model, task = _model_of(held.problem), held.problem.limits.task
    assert min(min_clearance(model, task, held.q).values()) >= -1e-3
    assert min(min_clearance(model, task, free.q).values()) < -5e-3  # without the box: through it
    bound = binding(model, task, held.q)[:, 0]  # it binds for a stretch of the run, and not at the start or end
    assert 0 < bound.sum() < len(bound) and not bound[0] and not bound[-1]


@pytest.mark.parametrize("options", [{"prediction": "ltv"}, {"formulation": "sparse", "soft_mode": "penalty"}])
def test_the_rows_hold_with_ltv_predictions_and_the_penalty_mode(options):
    m, cons = _paper_task()
    lim = {k: v for k, v in options.items() if k == "soft_mode"}
    ctrl = MPC(m, horizon=12, Ts=0.01, solver="riccati", strict=True, limits=LimitSettings(task=cons, **lim),
               **{k: v for k, v in options.items() if k != "soft_mode"})
    x = np.concatenate([Q0, np.zeros(5)])
    w = np.tile(Q0 + DQ, (12, 1))
    for k in range(3):
        r = ctrl.step(x, w)
        pb = ctrl.last_problem
        if k == 0:  # no plan yet: linearised at the step's own angles, every stage
            assert np.allclose(ctrl.last_task_clearance, clearances(m, cons, np.tile(Q0, (12, 1))))
        lin = np.einsum("imb,ib->im", pb.task_rows, r.Y) - pb.task_lower
        assert lin[:, :2].min() >= -1e-7  # the hard rows (table, crate) of the plan
        x = np.concatenate([r.Y[0], (r.Y[0] - x[:5]) / 0.01])
    assert pb.time_invariant == (options.get("prediction") != "ltv")


def test_condensed_and_sparse_plan_the_same_steps(captured_both):
    for (_, _, rc), (_, _, rs) in zip(captured_both["condensed"], captured_both["sparse"], strict=True):
        assert np.allclose(rc.U, rs.U, atol=1e-6 * max(1.0, np.abs(rc.U).max()))


def test_layout_and_problem_refuse_bad_task_groups():
    qy, qu = np.ones(5), np.full(5, 0.01)
    with pytest.raises(ParameterError) as e:  # the groups' constraints must follow each other from 0
        Layout(5, 0.01, qy, qu, (TaskLimit.of(2, 0), SoftTaskLimit.of(1, 3, soft=True)))
    assert e.value.field == "groups.task"
    with pytest.raises(ParameterError) as e:  # a general linear system has no joint angles to bound
        Layout(5, 0.01, np.ones(2), np.ones(1), (TaskLimit.of(1),), state_size=2)
    assert e.value.field == "groups.task"
    with pytest.raises(ParameterError) as e:
        TaskLimit.of(0)
    assert e.value.field == "task.count"
    lay = Layout(5, 0.01, qy, qu, (TaskLimit.of(2, 0),))
    assert lay.task_count == 2 and lay.task_groups[0].count == 2
    m = PaperArmModel()
    x = np.concatenate([Q0, np.zeros(5)])
    M, N_, g = m.terms(Q0, np.zeros(5))
    E, p1, p2 = _kernel.zoh_blocks(-np.linalg.solve(M, N_), 0.01)
    pb = StageProblem.frozen(lay, x, np.tile(Q0, (5, 1)), E, p1, p2, M, g)
    builder = make_builder("sparse", lay)
    with pytest.raises(ParameterError) as e:
        builder.update(pb)  # the layout's task groups need the step's rows
    assert e.value.field == "task_rows"
    pb.task_rows, pb.task_lower = np.zeros((5, 2, 5)), np.zeros((5, 3))
    with pytest.raises(ParameterError) as e:
        builder.update(pb)
    assert e.value.field == "task_lower" and "(5, 2)" in str(e.value)


# -- the reports: the summary, Fig. 6, the 3-D view --------------------------------------------------
@pytest.mark.slow
def test_the_summary_gives_each_constraints_least_clearance_and_how_long_it_bound():
    held = run("paper_box", _shipped("paper_box"), "riccati")
    box = held.problem.limits.task[0]
    model = _model_of(held.problem)
    p = np.array([model.frame_placement(q, box.point)[0] for q in held.q])  # independent of task_space:
    excess = np.abs(p - box.centre) - box.half_extents  # the axis-aligned box's signed distance
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
    d = np.where(np.all(excess <= 0.0, axis=1), np.max(excess, axis=1), outside)
    s = held.summary()
    assert s["task_clearance_min_mm"] == pytest.approx({"box": float(np.min(d)) * 1e3}, abs=1e-9)
    near = d <= box.margin + 1e-3
    assert s["task_bound_s"]["box"] == pytest.approx(float(np.sum(np.diff(held.t)[near[1:]])))
    assert 0.0 < s["task_bound_s"]["box"] < s["duration_s"]
    from mpcarm.cli import summary_rows

    (row,) = [v for k, v in summary_rows(s) if k == "task clearance (least)"]
    assert row.startswith(f"box {s['task_clearance_min_mm']['box']:.3g} mm (bound ")
    free = run("paper_box/no-constraints", _shipped("paper_box", ()), "riccati").summary()
    assert free["task_clearance_min_mm"] is None and free["task_bound_s"] is None


@pytest.mark.slow
def test_fig6_marks_where_a_constraint_bound_and_the_view_draws_it():
    from mpcarm.report.figure6 import figure6
    from mpcarm.report.view import RunData, build_view

    held = run("paper_box", _shipped("paper_box"), "riccati")
    fig = figure6(held)
    texts = [t.get_text() for leg in fig.legends + [a.get_legend() for a in fig.axes if a.get_legend()]
             for t in leg.get_texts()]
    assert "task constraint bound (box)" in texts
    bound = held.task_binding().any(axis=1)
    spans = [p for a in fig.axes for p in a.patches]  # the figure's only patches: one band per stretch
    assert len(spans) == int(np.sum(np.diff(np.concatenate([[0], bound.astype(int)])) == 1))
    scene = build_view(RunData.of(held))
    paths = [c.get("path", "") for c in scene._recorder.commands if isinstance(c, dict)]
    assert any(p.endswith("obstacles/box") for p in paths)
    free = run("paper_box/no-constraints", _shipped("paper_box", ()), "riccati")
    paths = [c.get("path", "") for c in build_view(RunData.of(free))._recorder.commands if isinstance(c, dict)]
    assert not any("obstacles" in p for p in paths)
