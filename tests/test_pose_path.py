"""Pose paths and joint waypoints of any arm, and their joint references (make_pose_reference).

Truth, independent of the planner:

* forward kinematics of the reference's joints by the model's own ``frame_placement`` (Pinocchio)
  equals the commanded pose (position and rotation) at every sample, to 1e-6 m and rad (in fact
  ~1e-12);
* the commanded orientation is scipy's ``Slerp`` between the segment's end rotations at the
  fraction ``sigma / L`` of the segment; a held orientation stays the start rotation;
* an arc's samples lie on the circle through its three points (its centre solved here from the
  perpendicular-bisector equations, not by the path module's formula);
* ``qd`` integrates to ``q`` and ``qdd`` to ``qd`` (trapezoid rule, within its own error bound
  from the sampled third derivative), ``yd`` to ``y``;
* joint speeds stay within the URDF's ``qd_max`` when the path's speed limit would exceed them;
* the torques of the limit-aware law, by the model's inverse dynamics, within their share of ``tau_max``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mpcarm import ParameterError, PathError, PlannerWarning
from mpcarm.model import PinocchioModel
from mpcarm.model.robots import robot_urdf
from mpcarm.references import (
    JointLimits,
    JointPath,
    PathLimits,
    Pose,
    PoseArc,
    PoseLine,
    PosePath,
    make_pose_reference,
)

TOOL = "tool0"
Q_UR5 = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.3])
LIMITS = PathLimits(0.2, 1.0, 10.0)



@pytest.fixture(scope="module")
def ur5():
    return PinocchioModel(robot_urdf("ur5"))


def _fk_errors(model, ref):
    """Largest |FK position - y| (m) and |log(R_fk^T R_ref)| (rad) over the samples."""
    ep = er = 0.0
    for q, y, R in zip(ref.q, ref.y, ref.rotation, strict=True):
        p, Rf = model.frame_placement(q, ref.point)
        ep = max(ep, float(np.linalg.norm(p - y)))
        er = max(er, float(np.linalg.norm(pin.log3(Rf.T @ R))))
    return ep, er


def _trapezoid_check(x, xd, xddd_bound, Ts):
    """``diff(x) / Ts`` against the trapezoid mean of ``xd``, within the rule's error ``Ts^2 / 12 max|x'''|``."""
    lhs = np.diff(x, axis=0) / Ts
    rhs = 0.5 * (xd[1:] + xd[:-1])
    bound = Ts**2 / 12.0 * xddd_bound * 1.5 + 1e-9
    assert np.max(np.abs(lhs - rhs)) <= bound


# -- geometry ----------------------------------------------------------------------------------
def test_pose_parsing_forms_agree():
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    p = np.array([0.1, 0.2, 0.3])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    for form in ((p, R), (p, Rotation.from_matrix(R).as_quat()), T, pin.SE3(R, p), Pose(p, Rotation.from_matrix(R))):
        pose = Pose.parse(form)
        np.testing.assert_allclose(pose.position, p, atol=1e-15)
        np.testing.assert_allclose(pose.rotation, R, atol=1e-12)
    with pytest.raises(ParameterError, match="rotation matrix"):
        Pose(p, R * 1.01)
    with pytest.raises(ParameterError, match="quaternion"):
        Pose(p, np.zeros(4))


def test_slerp_midpoint_and_constant_angular_rate():
    R0 = Rotation.from_euler("zyx", [0.2, 0.1, -0.3])
    R1 = Rotation.from_euler("zyx", [1.4, -0.5, 0.6])
    start = Pose([0.4, 0.0, 0.3], R0)
    path = PosePath(start, [PoseLine([0.4, 0.2, 0.3], rotation=R1.as_quat())], "tool0")
    geo = path.geometry[0]
    truth = Slerp([0.0, 1.0], Rotation.concatenate([R0, R1]))
    for frac in (0.0, 0.25, 0.5, 0.9, 1.0):
        np.testing.assert_allclose(geo.rotation(frac * geo.length), truth(frac).as_matrix(), atol=1e-12)
    angle = (R1 * R0.inv()).magnitude()
    assert geo.angle == pytest.approx(angle, abs=1e-12)
    assert np.linalg.norm(geo.omega) * geo.length == pytest.approx(angle, abs=1e-12)


def test_pure_rotation_has_angle_length():
    R0 = Rotation.identity()
    R1 = Rotation.from_rotvec([0.0, 0.0, 0.8])
    path = PosePath(Pose([0.4, 0.1, 0.3], R0), [PoseLine([0.4, 0.1, 0.3], rotation=R1)], TOOL, rotation_radius=0.05)
    geo = path.geometry[0]
    assert geo.kind == "rotation"
    assert geo.length == pytest.approx(0.05 * 0.8)
    p, p1, _, _ = geo.evaluate(np.linspace(0.0, geo.length, 5))
    np.testing.assert_array_equal(p, np.tile([0.4, 0.1, 0.3], (5, 1)))
    np.testing.assert_array_equal(p1, 0.0)


def test_degenerate_segments_name_the_segment():
    start = Pose([0.4, 0.0, 0.3])
    with pytest.raises(PathError, match="zero length") as err:
        PosePath(start, [PoseLine([0.5, 0.0, 0.3]), PoseLine([0.5, 0.0, 0.3])], TOOL)
    assert err.value.segment == 1
    with pytest.raises(PathError, match="collinear") as err:
        PosePath(start, [PoseArc([0.45, 0.0, 0.3], [0.5, 0.0, 0.3])], TOOL)
    assert err.value.segment == 0
    with pytest.raises(PathError, match="coincide") as err:
        JointPath([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    assert err.value.segment == 1
    with pytest.raises(ParameterError, match="needs the model"):
        PosePath(np.zeros(6), [PoseLine([0.5, 0.0, 0.3])], TOOL)


# -- references on a UR5 --------------------------------------------------------------------------
def test_ur5_line_fk_equals_the_commanded_pose_held_orientation(ur5):
    p0, R0 = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.2, 0.1])], TOOL, model=ur5)
    ref = make_pose_reference(ur5, path, LIMITS, Ts=0.01, hold_start=0.1, hold_end=0.1)
    ep, er = _fk_errors(ur5, ref)
    assert ep < 1e-6 and er < 1e-6
    np.testing.assert_allclose(ref.rotation, np.broadcast_to(R0, ref.rotation.shape), atol=1e-12)
    np.testing.assert_array_equal(ref.q[0], Q_UR5)
    assert ref.y.shape == (len(ref), 3) and ref.q.shape == (len(ref), 6)
    # on the line from p0 to p1, monotonically
    d = ref.y - p0
    u = np.array([0.0, 0.2, 0.1]) / np.linalg.norm([0.0, 0.2, 0.1])
    np.testing.assert_allclose(d - np.outer(d @ u, u), 0.0, atol=1e-12)
    assert np.all(np.diff(d @ u) >= -1e-15)
    assert ref.point == TOOL and ref.elbow == "" and ref.s == 0.0 and ref.path is path
    # the holds: at rest, outside every segment, at the path's ends
    n_hold = round(0.1 / 0.01)
    assert np.all(ref.segment[:n_hold] == -1) and np.all(ref.segment[-n_hold:] == -1)
    assert ref.sigma[-1] == pytest.approx(path.length, abs=1e-15)
    np.testing.assert_allclose(ref.y[-1], path.end, atol=1e-12)
    assert ref.window(len(ref) - 2, 3, "y").shape == (3, 3)


def test_ur5_arc_with_slerp_stays_on_the_circle(ur5):
    p0, R0 = ur5.frame_placement(Q_UR5, TOOL)
    via, to = p0 + [0.05, 0.08, 0.0], p0 + [0.0, 0.16, 0.0]
    R1 = Rotation.from_rotvec([0.0, 0.3, 0.2]) * Rotation.from_matrix(R0)
    path = PosePath(Q_UR5, [PoseArc(via, to, rotation=R1.as_matrix())], TOOL, model=ur5)
    ref = make_pose_reference(ur5, path, LIMITS)
    ep, er = _fk_errors(ur5, ref)
    assert ep < 1e-6 and er < 1e-6
    # the circle through p0, via, to: centre c with |c - a| = |c - b| for each pair, in their plane
    n = np.cross(via - p0, to - p0)
    A = np.array([via - p0, to - p0, n])
    b = np.array([(via @ via - p0 @ p0) / 2.0, (to @ to - p0 @ p0) / 2.0, n @ p0])
    c = np.linalg.solve(A, b)
    r = np.linalg.norm(p0 - c)
    np.testing.assert_allclose(np.linalg.norm(ref.y - c, axis=1), r, atol=1e-12)
    np.testing.assert_allclose((ref.y - c) @ n, 0.0, atol=1e-12)
    # orientation: slerp at sigma / L
    L = path.geometry[0].length
    truth = Slerp([0.0, 1.0], Rotation.concatenate([Rotation.from_matrix(R0), R1]))(np.clip(ref.sigma / L, 0, 1))
    np.testing.assert_allclose(ref.rotation, truth.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(ref.y[-1], to, atol=1e-12)


def test_ur5_start_at_a_pose_by_ik(ur5):
    p0, R0 = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath((p0, R0), [PoseLine(p0 + [0.05, 0.0, 0.0])], TOOL)
    ref = make_pose_reference(ur5, path, LIMITS, q_seed=Q_UR5 + 0.1)
    p, R = ur5.frame_placement(ref.q[0], TOOL)
    assert np.linalg.norm(p - p0) < 1e-9 and np.linalg.norm(pin.log3(R.T @ R0)) < 1e-9
    np.testing.assert_allclose(ref.q[0], Q_UR5, atol=1e-6)  # the seed's branch
    ep, er = _fk_errors(ur5, ref)
    assert ep < 1e-6 and er < 1e-6


def test_ur5_derivatives_integrate_and_speeds_within_qd_max(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.3, 0.1]), PoseArc(p0 + [0.05, 0.35, 0.1], p0 + [0.0, 0.4, 0.1])],
                    TOOL, model=ur5)
    fast = PathLimits(5.0, 20.0, 200.0)  # far above what the joints allow
    Ts = 0.01
    ref = make_pose_reference(ur5, path, fast, Ts=Ts)
    ratio = np.abs(ref.qd) / ur5.qd_max
    assert ratio.max() <= 1.0 + 1e-12
    assert ratio.max() > 0.9  # the joint-speed cap is what bounds it
    assert np.all(ref.segment_v_max < fast.v_max)
    qddd = np.max(np.abs(np.diff(ref.qdd, axis=0)) / Ts)
    _trapezoid_check(ref.q, ref.qd, qddd, Ts)
    qdddd = np.max(np.abs(np.diff(ref.qdd, 2, axis=0))) / Ts**2
    _trapezoid_check(ref.qd, ref.qdd, qdddd, Ts)
    _trapezoid_check(ref.y, ref.yd, np.max(np.abs(ref.yddd)), Ts)
    np.testing.assert_array_equal(ref.qd[[0, -1]], 0.0)
    ep, er = _fk_errors(ur5, ref)
    assert ep < 1e-6 and er < 1e-6


def test_ur5_joint_speed_refused_when_asked(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.3, 0.1])], TOOL, model=ur5)
    with pytest.raises(PathError, match="exceeds qd_max") as err:
        make_pose_reference(ur5, path, PathLimits(5.0, 20.0, 200.0), respect_joint_speed=False)
    assert err.value.reason == "joint speed" and err.value.segment == 0 and err.value.joint is not None
    assert ur5.joint_names[err.value.joint - 1] in str(err.value)


def test_ur5_qdd_max_is_kept(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.3, 0.1])], TOOL, model=ur5)
    fast = PathLimits(2.0, 20.0, 200.0)
    free = make_pose_reference(ur5, path, fast)
    qdd_max = 0.5 * np.abs(free.qdd).max()
    ref = make_pose_reference(ur5, path, fast, qdd_max=qdd_max)
    assert np.abs(ref.qdd).max() <= qdd_max * (1.0 + 1e-12)
    assert ref.planned_duration > free.planned_duration


def test_ur5_unreachable_pose_names_the_segment(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, TOOL)
    start = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.05, 0.0]), PoseLine([0.9, 0.1, 0.3])], TOOL, model=ur5)
    with pytest.raises(PathError, match="out of reach") as err:
        make_pose_reference(ur5, start, LIMITS)
    assert err.value.segment == 1 and err.value.reason == "outside reach"
    assert "\n" not in str(err.value)
    far = PosePath(Q_UR5, [PoseLine([3.0, 0.0, 0.3])], TOOL, model=ur5)
    with pytest.raises(PathError, match="beyond the reach") as err:
        make_pose_reference(ur5, far, LIMITS)
    assert err.value.segment == 0


def test_ur5_path_beyond_a_joint_limit(ur5):
    q1 = Q_UR5.copy()
    q1[5] = 6.0  # wrist 3 near its upper limit 2 pi
    p1, R1 = ur5.frame_placement(q1, TOOL)
    axis = ur5.frame_jacobian(q1, TOOL)[3:, 5]  # wrist 3's axis: turning about it moves wrist 3 alone
    turn = 0.5
    R2 = Rotation.from_rotvec(turn * axis).as_matrix() @ R1
    path = PosePath(q1, [PoseLine(p1, rotation=R2)], TOOL, model=ur5)
    with pytest.raises(PathError, match="wrist_3_joint") as err:
        make_pose_reference(ur5, path, LIMITS)
    assert err.value.segment == 0 and err.value.reason == "joint range" and err.value.joint == 6
    beyond = q1[5] + turn - ur5.q_max[5]
    assert f"by up to {beyond:.3g} rad" in str(err.value)


def test_joint_waypoints(ur5):
    w = np.array([Q_UR5, Q_UR5 + [0.3, -0.2, 0.1, 0.0, 0.2, -0.4], Q_UR5 + [0.1, 0.1, -0.2, 0.3, 0.0, 0.0]])
    Ts = 0.01
    ref = make_pose_reference(ur5, JointPath(w), PathLimits(1.0, 3.0, 30.0), Ts=Ts, hold_end=0.05)
    assert ref.point == "tool0"  # the chain's last frame
    # a rest at every waypoint, on the straight lines between them
    for i, (t0, t1) in enumerate(ref.segment_times):
        k0, k1 = round(t0 / Ts), round(t1 / Ts)
        np.testing.assert_allclose(ref.q[k0], w[i], atol=1e-12)
        np.testing.assert_allclose(ref.q[k1], w[i + 1], atol=1e-12)
        np.testing.assert_allclose(ref.qd[[k0, k1]], 0.0, atol=1e-12)
        u = (w[i + 1] - w[i]) / np.linalg.norm(w[i + 1] - w[i])
        d = ref.q[k0:k1 + 1] - w[i]
        np.testing.assert_allclose(d - np.outer(d @ u, u), 0.0, atol=1e-12)
    for q, y, R in zip(ref.q, ref.y, ref.rotation, strict=True):
        p, Rf = ur5.frame_placement(q, TOOL)
        np.testing.assert_allclose(p, y, atol=1e-12)
        np.testing.assert_allclose(Rf, R, atol=1e-12)
    assert np.all(np.abs(ref.qd) <= ur5.qd_max)
    _trapezoid_check(ref.y, ref.yd, np.max(np.abs(np.diff(ref.ydd, axis=0))) / Ts, Ts)
    _trapezoid_check(ref.yd, ref.ydd, np.max(np.abs(np.diff(ref.yddd, axis=0))) / Ts, Ts)


def test_joint_waypoint_beyond_limit(ur5):
    w = np.array([Q_UR5, Q_UR5.copy()])
    w[1, 2] = ur5.q_max[2] + 0.1
    with pytest.raises(PathError, match="elbow_joint") as err:
        make_pose_reference(ur5, JointPath(w), LIMITS)
    assert err.value.segment == 0 and err.value.joint == 3 and err.value.reason == "joint range"


def test_limit_aware_law_keeps_the_joint_limits(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.3, 0.1])], TOOL, model=ur5)
    fast = PathLimits(2.0, 20.0, 200.0)
    jl = JointLimits(qd_max=ur5.qd_max, tau_max=ur5.tau_max, qdd_max=np.full(6, 5.0), fraction=0.9)
    ref = make_pose_reference(ur5, path, fast, time_law="limits", joint_limits=jl)
    assert ref.segment_law == ("limits",)
    f = 1.0 + 1e-6
    assert np.all(np.abs(ref.qd) <= 0.9 * ur5.qd_max * f)
    assert np.all(np.abs(ref.qdd) <= 0.9 * 5.0 * f)
    tau = np.array([ur5.inverse_dynamics(q, qd, qdd) for q, qd, qdd in zip(ref.q, ref.qd, ref.qdd, strict=True)])
    assert np.all(np.abs(tau) <= 0.9 * ur5.tau_max * f)
    ep, er = _fk_errors(ur5, ref)
    assert ep < 1e-6 and er < 1e-6


def _gravity_peak(ur5, ref_or_path_q: np.ndarray) -> np.ndarray:
    return np.max(np.abs([ur5.gravity(q) for q in ref_or_path_q]), axis=0)


def test_limit_aware_law_plans_within_a_reduced_margin_where_gravity_leaves_less(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, TOOL)
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.3, 0.1])], TOOL, model=ur5)
    slow = PathLimits(0.5, 2.0, 20.0)
    g_peak = _gravity_peak(ur5, make_pose_reference(ur5, path, slow).q)
    j = int(np.argmax(g_peak))
    tau_max = ur5.tau_max.copy()
    tau_max[j] = g_peak[j] / 0.95  # gravity needs 95 % of the limit: more than the 90 % planning share
    jl = JointLimits(qd_max=ur5.qd_max, tau_max=tau_max, qdd_max=np.full(6, 5.0), fraction=0.9)
    with pytest.warns(PlannerWarning, match=f"segment 0, joint {j + 1}: gravity") as rec:
        ref = make_pose_reference(ur5, path, slow, time_law="limits", joint_limits=jl)
    assert len(rec) == 1
    (note,) = ref.planner_notes
    assert note.joint == j + 1 and note.reason == "gravity" and 0.9 * tau_max[j] < note.bound < tau_max[j]
    tau = np.array([ur5.inverse_dynamics(q, qd, qdd) for q, qd, qdd in zip(ref.q, ref.qd, ref.qdd, strict=True)])
    assert np.max(np.abs(tau[:, j])) <= note.bound * (1.0 + 1e-3)  # the samples, by Pinocchio's RNEA
    others = np.arange(6) != j
    assert np.all(np.abs(tau[:, others]) <= 0.9 * tau_max[others] * (1.0 + 1e-3))
    tau_max[j] = g_peak[j] * 0.99  # now the arm cannot hold the pose at all
    jl = JointLimits(qd_max=ur5.qd_max, tau_max=tau_max, qdd_max=np.full(6, 5.0), fraction=0.9)
    with pytest.raises(PathError, match="cannot hold this pose") as err:
        make_pose_reference(ur5, path, slow, time_law="limits", joint_limits=jl)
    assert err.value.reason == "torque" and err.value.joint == j + 1 and err.value.segment == 0
