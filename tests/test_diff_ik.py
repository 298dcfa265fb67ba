"""The differential IK of pose paths (pink, refined by Gauss-Newton) on a UR5, a Panda and test arms.

Truth, independent of the IK: the model's own forward kinematics (Pinocchio's ``frame_placement``)
at the joints found; the joint limits of the URDF; for the redundant Panda, the first-order
condition of the posture task -- the posture error ``q - q_posture`` has no component in the null
space of the frame Jacobian, ``(I - J^+ J)(q - q_posture) = 0`` (the closest configuration to the
posture among those placing the frame) -- which a run without the posture task does not meet.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from mpcarm import ModelError, ParameterError, PathError
from mpcarm.model import PaperArmModel, PinocchioModel, paper_arm_urdf
from mpcarm.model.robots import robot_urdf
from mpcarm.references import DiffIK, PathLimits, Pose, PoseLine, PosePath, make_pose_reference
from mpcarm.references.diff_ik import GRID_STEP, ORIENTATION_STEP

LIMITS = PathLimits(0.2, 1.0, 10.0)
Q_UR5 = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.3])
Q_PANDA = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
HAND = "panda_hand_tcp"



@pytest.fixture(scope="module")
def ur5():
    return PinocchioModel(robot_urdf("ur5"))


@pytest.fixture(scope="module")
def panda():
    return PinocchioModel(robot_urdf("panda"),
                          {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0})


@pytest.fixture(scope="module")
def panda_line(panda):
    p0, _ = panda.frame_placement(Q_PANDA, HAND)
    return PosePath(Q_PANDA, [PoseLine(p0 + [0.1, 0.15, -0.1])], HAND, model=panda)


def _pose_error(model, frame, q, p, R):
    pf, Rf = model.frame_placement(q, frame)
    return float(np.linalg.norm(pf - p)), float(np.linalg.norm(pin.log3(Rf.T @ R)))


def _null_space_posture(model, frame, q, posture):
    J = model.frame_jacobian(q, frame)
    N = np.eye(model.nq) - np.linalg.pinv(J) @ J
    return float(np.linalg.norm(N @ (q - posture)))


def test_track_grid_is_exact_and_dense(ur5):
    p0, R0 = ur5.frame_placement(Q_UR5, "tool0")
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.1, 0.05, -0.05])], "tool0", model=ur5)
    geo = path.geometry[0]
    ik = DiffIK(ur5, "tool0")
    seg = ik.track(geo, Q_UR5)
    assert np.max(np.diff(seg.sigma)) <= GRID_STEP + 1e-15
    assert seg.sigma[0] == 0.0 and seg.sigma[-1] == pytest.approx(geo.length, abs=1e-15)
    p_all = geo.evaluate(seg.sigma)[0]
    for q, p in zip(seg.q, p_all, strict=True):
        ep, er = _pose_error(ur5, "tool0", q, p, R0)
        assert ep < 1e-10 and er < 1e-10
        assert np.all(q >= ur5.q_min) and np.all(q <= ur5.q_max)
    again = DiffIK(ur5, "tool0").track(geo, Q_UR5)
    np.testing.assert_array_equal(again.q, seg.q)


def test_rotation_grid_follows_orientation_step(ur5):
    p0, R0 = ur5.frame_placement(Q_UR5, "tool0")
    R1 = pin.exp3(np.array([0.0, 0.5, 0.0])) @ R0
    path = PosePath(Q_UR5, [PoseLine(p0, rotation=R1)], "tool0", model=ur5)
    geo = path.geometry[0]
    seg = DiffIK(ur5, "tool0").track(geo, Q_UR5)
    assert geo.kind == "rotation"
    assert len(seg.sigma) >= np.ceil(0.5 / ORIENTATION_STEP) + 1
    ep, er = _pose_error(ur5, "tool0", seg.q[-1], p0, R1)
    assert ep < 1e-10 and er < 1e-10


def test_solve_from_a_far_seed_within_limits(panda):
    target = Pose(*panda.frame_placement(Q_PANDA, HAND))
    ik = DiffIK(panda, HAND)
    seed = 0.5 * (panda.q_min + panda.q_max)
    q, ep, er, n = ik.solve(target, seed, iterations=300)
    assert q is not None and n > 1
    assert ep < 1e-10 and er < 1e-10
    assert max(_pose_error(panda, HAND, q, target.position, target.rotation)) < 1e-10
    assert np.all(q >= panda.q_min) and np.all(q <= panda.q_max)


def test_panda_line_held_orientation_repeatable_near_the_posture(panda, panda_line):
    ref = make_pose_reference(panda, panda_line, LIMITS)
    again = make_pose_reference(panda, panda_line, LIMITS)
    np.testing.assert_array_equal(ref.q, again.q)
    np.testing.assert_array_equal(ref.qd, again.qd)
    assert ref.q.shape[1] == 7
    _, R0 = panda.frame_placement(Q_PANDA, HAND)
    for q, y in zip(ref.q, ref.y, strict=True):
        ep, er = _pose_error(panda, HAND, q, y, R0)
        assert ep < 1e-6 and er < 1e-6
    # the posture task: no posture error left in the null space, unlike without it
    free = make_pose_reference(panda, panda_line, LIMITS, posture_cost=0.0)
    with_posture = [_null_space_posture(panda, HAND, q, Q_PANDA) for q in ref.q[::5]]
    without = [_null_space_posture(panda, HAND, q, Q_PANDA) for q in free.q[::5]]
    assert max(with_posture) < 1e-4
    assert max(without) > 100.0 * max(with_posture)
    dist, dist_free = np.linalg.norm(ref.q - Q_PANDA, axis=1), np.linalg.norm(free.q - Q_PANDA, axis=1)
    assert np.all(dist <= dist_free + 1e-6)
    assert np.all(np.abs(ref.qd) <= panda.qd_max)


def test_panda_posture_target_is_used(panda, panda_line):
    posture = Q_PANDA + np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    ref = make_pose_reference(panda, panda_line, LIMITS, posture=posture)
    default = make_pose_reference(panda, panda_line, LIMITS)
    # blended in along the path: at the end the null space is closest to the posture
    assert _null_space_posture(panda, HAND, ref.q[-1], posture) < 1e-4
    assert np.linalg.norm(ref.q[-1] - posture) < np.linalg.norm(default.q[-1] - posture)
    # smoothly: no joint moves faster per sample than in the default run by more than the blend needs
    step, step_default = np.abs(np.diff(ref.q, axis=0)).max(), np.abs(np.diff(default.q, axis=0)).max()
    assert step < 1.5 * step_default
    assert np.all(np.abs(ref.qd) <= panda.qd_max)


def test_other_qp_solver_gives_the_same_reference(ur5):
    p0, _ = ur5.frame_placement(Q_UR5, "tool0")
    path = PosePath(Q_UR5, [PoseLine(p0 + [0.0, 0.1, 0.0])], "tool0", model=ur5)
    a = make_pose_reference(ur5, path, LIMITS)
    b = make_pose_reference(ur5, path, LIMITS, solver="quadprog")
    np.testing.assert_allclose(a.q, b.q, atol=1e-9)
    with pytest.raises(ParameterError, match="unknown QP solver"):
        make_pose_reference(ur5, path, LIMITS, solver="nope")


def test_six_joint_test_arm_line():
    model = PinocchioModel(paper_arm_urdf(extra_wrist_joints=1))
    q0 = np.array([0.1, -0.5, 1.2, 0.3, 0.2, 0.0])
    p0, R0 = model.frame_placement(q0, "T")
    path = PosePath(q0, [PoseLine(p0 + [0.0, 0.05, -0.03])], "T", model=model)
    ref = make_pose_reference(model, path, PathLimits(0.1, 1.0, 10.0))
    for q, y in zip(ref.q, ref.y, strict=True):
        ep, er = _pose_error(model, "T", q, y, R0)
        assert ep < 1e-6 and er < 1e-6


def test_five_joint_arm_cannot_hold_an_arbitrary_pose():
    model = PinocchioModel(paper_arm_urdf())
    q0 = np.array([0.1, -0.5, 1.2, 0.3, 0.2])
    p0, _ = model.frame_placement(q0, "T")
    path = PosePath(q0, [PoseLine(p0 + [0.0, 0.05, 0.0])], "T", model=model)
    with pytest.raises(PathError, match="has 5 joints") as err:
        make_pose_reference(model, path, PathLimits(0.1, 1.0, 10.0))
    assert err.value.segment == 0 and err.value.reason == "outside reach"


def test_unreachable_start_pose(ur5):
    path = PosePath(Pose([1.2, 0.0, 0.3]), [PoseLine([1.1, 0.0, 0.3])], "tool0")
    with pytest.raises(PathError, match="start pose") as err:
        make_pose_reference(ur5, path, LIMITS, q_seed=Q_UR5)
    assert err.value.segment == 0 and err.value.reason == "outside reach"


def test_start_configuration_outside_the_limits(ur5):
    q = Q_UR5.copy()
    q[2] = ur5.q_max[2] + 0.05
    p0, _ = ur5.frame_placement(q, "tool0")
    path = PosePath(q, [PoseLine(p0 + [0.0, 0.05, 0.0])], "tool0", model=ur5)
    with pytest.raises(PathError, match="elbow_joint") as err:
        make_pose_reference(ur5, path, LIMITS)
    assert err.value.joint == 3 and err.value.segment == 0


def test_pose_path_needs_a_pinocchio_model():
    arm = PaperArmModel()
    path = PosePath(Pose([0.4, 0.0, 0.4]), [PoseLine([0.4, 0.1, 0.4])], "T")
    with pytest.raises(ModelError, match="Pinocchio model"):
        make_pose_reference(arm, path, LIMITS)
    with pytest.raises(ModelError, match="no frame"):
        DiffIK(PinocchioModel(paper_arm_urdf()), "nope")


def test_without_pink_the_error_names_the_extra(ur5, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pink", None)  # import pink then raises ImportError
    with pytest.raises(ModelError, match=r"pip install 'mpcarm\[robots\]'") as err:
        DiffIK(ur5, "tool0")
    assert err.value.field == "pink"
