"""Tests of the direct kinematics (eq. 1-3, Table I) and the Jacobian of the arm."""

import numpy as np
import pytest

from mpcarm import Arm, ArmParameters, ParameterError

NJ = 5
POINTS = ("E", "F", "T", "P", "U", "V")
S_GRIP = 0.03  # gripper stroke used for U and V (m)


# -- independent building blocks -----------------------------------------------------------
def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(R=None, p=None):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def dh(theta, d, a, alpha):
    """Standard DH transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    return (
        homogeneous(rot_z(theta))
        @ homogeneous(p=[0.0, 0.0, d])
        @ homogeneous(p=[a, 0.0, 0.0])
        @ homogeneous(rot_x(alpha))
    )


def table_one_frames(p, q):
    """Frames 0..5 from Table I applied literally, one 4x4 product at a time."""
    rows = [
        (q[0], p.l1, 0.0, np.pi / 2),
        (-q[1], 0.0, p.l2, 0.0),
        (-q[2], 0.0, p.l3, 0.0),
        (q[3], 0.0, p.l4, 0.0),
        (0.0, 0.0, 0.0, q[4]),
    ]
    frames = [homogeneous(p=[0.0, 0.0, p.h0])]
    for row in rows:
        frames.append(frames[-1] @ dh(*row))
    return np.array(frames)


def wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def angle_diff(a, b):
    return np.abs(wrap(np.asarray(a) - np.asarray(b)))


def tool_rotation(q):
    """``R_tool = Rz(q1) Ry(-b_y) Rx(c_x)`` with ``b_y = q4 - q2 - q3``, ``c_x = q5``."""
    return rot_z(q[0]) @ rot_y(-(q[3] - q[1] - q[2])) @ rot_x(q[4])


def planar_points(p, q, s):
    """Operating points from the planar geometry of the arm (no DH at all).

    The arm plane contains z0 and the radial direction u = (cos q1, sin q1, 0); in it
    link 2 rises at -q2, link 3 at -q2 - q3 and the tool at b_y = q4 - q2 - q3.
    """
    u = np.array([np.cos(q[0]), np.sin(q[0]), 0.0])
    ez = np.array([0.0, 0.0, 1.0])

    def direction(elevation):
        return np.cos(elevation) * u + np.sin(elevation) * ez

    shoulder = np.array([0.0, 0.0, p.h0 + p.l1])
    elbow = shoulder + p.l2 * direction(-q[1])
    wrist = elbow + p.l3 * direction(-q[1] - q[2])
    tool = direction(q[3] - q[1] - q[2])
    flange = wrist + p.l4 * tool
    grip = p.l5 + p.l6
    across = tool_rotation(q) @ np.array([0.0, 1.0, 0.0])
    return {
        "E": wrist,
        "F": flange,
        "T": flange + p.l5 * tool,
        "P": flange + grip * tool,
        "U": flange + grip * tool - s * across,
        "V": flange + grip * tool + s * across,
    }


def random_q(rng, p, n=None):
    size = (NJ,) if n is None else (n, NJ)
    return rng.uniform(p.q_min, p.q_max, size=size)


@pytest.fixture(scope="module")
def arm():
    return Arm.default()


@pytest.fixture()
def rng():
    return np.random.default_rng(20240613)


def _random_arm(rng):
    """The default arm with random lengths (m)."""
    names = ("l1", "l2", "l3", "l4", "l5", "l6")
    lengths = dict(zip(names, rng.uniform(0.05, 0.5, len(names)), strict=True))
    return Arm(ArmParameters.default().replace(h0=rng.uniform(0.0, 0.3), **lengths))


# -- homogeneous transforms ----------------------------------------------------------------
def _assert_transform(T):
    R = T[..., :3, :3]
    np.testing.assert_allclose(T[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], T.shape[:-2] + (4,)),
                               atol=0)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("point", POINTS)
def test_fk_returns_homogeneous_transforms(arm, rng, point):
    q = random_q(rng, arm.params, 50)
    T = arm.fk(q, point, s=S_GRIP)
    assert T.shape == (50, 4, 4)
    _assert_transform(T)
    assert arm.fk(q[0], point, s=S_GRIP).shape == (4, 4)


def test_frames_match_table_one(arm, rng):
    for _ in range(20):
        q = rng.uniform(-4.0, 4.0, NJ)  # beyond the ranges: fk does not care
        frames = arm.frames(q)
        assert frames.shape == (6, 4, 4)
        np.testing.assert_allclose(frames, table_one_frames(arm.params, q), atol=1e-14)


def test_frames_match_table_one_random_geometry(rng):
    for _ in range(5):
        arm = _random_arm(rng)
        q = random_q(rng, arm.params)
        np.testing.assert_allclose(arm.frames(q), table_one_frames(arm.params, q), atol=1e-14)


def test_shoulder_height(arm, rng):
    p = arm.params
    q = rng.uniform(-np.pi, np.pi, (100, NJ))
    shoulder = arm.frames(q)[:, 1, :3, 3]
    np.testing.assert_allclose(shoulder, np.tile([0.0, 0.0, p.h0 + p.l1], (100, 1)), atol=1e-15)
    np.testing.assert_allclose(arm.frames(q)[:, 0], np.broadcast_to(
        homogeneous(p=[0.0, 0.0, p.h0]), (100, 4, 4)), atol=0)


def test_zero_configuration_is_stretched_along_x(arm):
    p = arm.params
    q = np.zeros(NJ)
    z = p.h0 + p.l1
    reach_e = p.l2 + p.l3
    reach_f = reach_e + p.l4
    np.testing.assert_allclose(arm.fk(q, "E")[:3, 3], [reach_e, 0.0, z], atol=1e-15)
    np.testing.assert_allclose(arm.fk(q, "F")[:3, 3], [reach_f, 0.0, z], atol=1e-15)
    np.testing.assert_allclose(arm.fk(q, "T")[:3, 3], [reach_f + p.l5, 0.0, z], atol=1e-15)
    np.testing.assert_allclose(arm.fk(q, "P")[:3, 3], [reach_f + p.l5 + p.l6, 0.0, z],
                               atol=1e-15)
    # R05 = Rx(90 deg) at q = 0, so the tool frame R05 Rx(-90 deg) is the identity.
    np.testing.assert_allclose(arm.fk(q, "F")[:3, :3], rot_x(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(arm.operation_coordinates(q, "P"),
                               [reach_f + p.l5 + p.l6, 0.0, z, 0.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("point", POINTS)
def test_points_match_planar_geometry(arm, rng, point):
    for _ in range(30):
        q = random_q(rng, arm.params)
        expected = planar_points(arm.params, q, S_GRIP)[point]
        np.testing.assert_allclose(arm.fk(q, point, s=S_GRIP)[:3, 3], expected, atol=1e-14)
        y = arm.operation_coordinates(q, point, s=S_GRIP)
        np.testing.assert_allclose(y[:3], expected, atol=1e-14)


def test_points_match_planar_geometry_random_geometry(rng):
    for _ in range(5):
        arm = _random_arm(rng)
        q = random_q(rng, arm.params)
        s = rng.uniform(0.0, 0.1)
        expected = planar_points(arm.params, q, s)
        for point in POINTS:
            np.testing.assert_allclose(arm.fk(q, point, s=s)[:3, 3], expected[point], atol=1e-14)


def test_e_is_origin_of_frame_3(arm, rng):
    q = random_q(rng, arm.params, 20)
    np.testing.assert_array_equal(arm.fk(q, "E"), arm.frames(q)[:, 3])


def test_tool_points_lie_on_tool_axis(arm, rng):
    p = arm.params
    q = random_q(rng, p, 20)
    F = arm.fk(q, "F")
    axis = F[:, :3, 0]  # tool axis x5
    for point, dist in (("T", p.l5), ("P", p.l5 + p.l6)):
        T = arm.fk(q, point)
        np.testing.assert_allclose(T[:, :3, 3], F[:, :3, 3] + dist * axis, atol=1e-15)
        np.testing.assert_allclose(T[:, :3, :3], F[:, :3, :3], atol=0)
    # F is l4 beyond E along the same axis.
    E = arm.fk(q, "E")[:, :3, 3]
    np.testing.assert_allclose(F[:, :3, 3], E + p.l4 * axis, atol=1e-15)
    np.testing.assert_array_equal(F, arm.frames(q)[:, 5])


@pytest.mark.parametrize("s", [0.0, 0.01, 0.03, 0.06])
def test_u_v_are_across_the_gripper(arm, rng, s):
    q = random_q(rng, arm.params, 20)
    P = arm.fk(q, "P")[:, :3, 3]
    U = arm.fk(q, "U", s=s)[:, :3, 3]
    V = arm.fk(q, "V", s=s)[:, :3, 3]
    axis = arm.fk(q, "F")[:, :3, 0]
    np.testing.assert_allclose(np.linalg.norm(U - P, axis=1), s, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(V - P, axis=1), s, atol=1e-15)
    np.testing.assert_allclose(U + V, 2 * P, atol=1e-15)
    np.testing.assert_allclose(np.einsum("ij,ij->i", U - P, axis), 0.0, atol=1e-15)
    # U = P - s R_tool e_y (eq. 9), with R_tool built independently.
    across = np.array([tool_rotation(qi)[:, 1] for qi in q])
    np.testing.assert_allclose(U, P - s * across, atol=1e-15)
    np.testing.assert_allclose(V, P + s * across, atol=1e-15)


def test_operation_coordinates_angles(arm, rng):
    q = rng.uniform(-np.pi, np.pi, (200, NJ))
    y = arm.operation_coordinates(q, "T")
    assert np.all(angle_diff(y[:, 3], q[:, 3] - q[:, 1] - q[:, 2]) < 1e-12)
    assert np.all(angle_diff(y[:, 4], q[:, 4]) < 1e-12)
    assert np.all(np.abs(y[:, 3:]) <= np.pi)  # wrapped
    for point in POINTS:  # the angles do not depend on the point
        np.testing.assert_allclose(arm.operation_coordinates(q, point, s=S_GRIP)[:, 3:], y[:, 3:],
                                   atol=0)


def test_tool_orientation(arm, rng):
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, NJ)
        R05 = arm.fk(q, "F")[:3, :3]
        R_tool = R05 @ rot_x(-np.pi / 2)
        np.testing.assert_allclose(R_tool, tool_rotation(q), atol=1e-14)
        b, c = arm.operation_coordinates(q, "P")[3:]
        np.testing.assert_allclose(R_tool, rot_z(q[0]) @ rot_y(-b) @ rot_x(c), atol=1e-14)
        for point in ("T", "P", "U", "V"):
            np.testing.assert_array_equal(arm.fk(q, point, s=S_GRIP)[:3, :3], R05)


# -- batches -------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(7,), (3, 4)])
@pytest.mark.parametrize("point", POINTS)
def test_batch_shapes(arm, rng, shape, point):
    q = rng.uniform(-np.pi, np.pi, shape + (NJ,))
    T = arm.fk(q, point, s=S_GRIP)
    y = arm.operation_coordinates(q, point, s=S_GRIP)
    J = arm.jacobian(q, point, s=S_GRIP)
    assert T.shape == shape + (4, 4)
    assert y.shape == shape + (5,)
    assert J.shape == shape + (5, NJ)
    for idx in np.ndindex(*shape):
        np.testing.assert_allclose(T[idx], arm.fk(q[idx], point, s=S_GRIP), atol=1e-15)
        np.testing.assert_allclose(y[idx], arm.operation_coordinates(q[idx], point, s=S_GRIP),
                                   atol=1e-15)
        np.testing.assert_allclose(J[idx], arm.jacobian(q[idx], point, s=S_GRIP), atol=1e-15)


def test_fk_accepts_lists(arm):
    q = [0.1, -0.2, 0.3, 0.4, -0.5]
    np.testing.assert_array_equal(arm.fk(q, "T"), arm.fk(np.array(q), "T"))


# -- Jacobian ------------------------------------------------------------------------------
def _numeric_jacobian(arm, q, point, s, h=1e-6):
    J = np.empty((5, NJ))
    for k in range(NJ):
        dq = np.zeros(NJ)
        dq[k] = h
        y_plus = arm.operation_coordinates(q + dq, point, s=s)
        y_minus = arm.operation_coordinates(q - dq, point, s=s)
        diff = y_plus - y_minus
        diff[3:] = wrap(diff[3:])
        J[:, k] = diff / (2 * h)
    return J


@pytest.mark.parametrize("point", POINTS)
def test_jacobian_matches_finite_differences(arm, rng, point):
    for _ in range(20):
        q = random_q(rng, arm.params)
        J = arm.jacobian(q, point, s=S_GRIP)
        np.testing.assert_allclose(J, _numeric_jacobian(arm, q, point, S_GRIP), atol=1e-7, rtol=0)


def test_jacobian_matches_finite_differences_random_geometry(rng):
    for _ in range(5):
        arm = _random_arm(rng)
        q = random_q(rng, arm.params)
        for point in POINTS:
            np.testing.assert_allclose(arm.jacobian(q, point, s=S_GRIP),
                                       _numeric_jacobian(arm, q, point, S_GRIP), atol=1e-7, rtol=0)


def test_jacobian_of_e_ignores_wrist_joints(arm, rng):
    q = random_q(rng, arm.params, 10)
    J = arm.jacobian(q, "E")
    np.testing.assert_array_equal(J[:, :3, 3:], 0.0)


# -- bad inputs ----------------------------------------------------------------------------
BAD_Q = [
    np.zeros(4),
    np.zeros(6),
    np.zeros((5, 4)),
    0.0,
    [0.0, 0.0, np.nan, 0.0, 0.0],
    [0.0, np.inf, 0.0, 0.0, 0.0],
    ["a", "b", "c", "d", "e"],
]


@pytest.mark.parametrize("method", ["fk", "operation_coordinates", "jacobian", "frames"])
@pytest.mark.parametrize("q", BAD_Q)
def test_bad_q_raises(arm, method, q):
    with pytest.raises(ParameterError) as info:
        if method == "frames":
            arm.frames(q)
        else:
            getattr(arm, method)(q, "T")
    assert info.value.field == "q"


@pytest.mark.parametrize("method", ["fk", "operation_coordinates", "jacobian"])
@pytest.mark.parametrize("point", ["Q", "", "EF", 3, None])
def test_unknown_point_raises(arm, method, point):
    with pytest.raises(ParameterError) as info:
        getattr(arm, method)(np.zeros(NJ), point)
    assert info.value.field == "point"


@pytest.mark.parametrize("method", ["fk", "operation_coordinates", "jacobian"])
@pytest.mark.parametrize("s", [-0.01, np.nan, np.inf, "wide"])
def test_bad_stroke_raises(arm, method, s):
    with pytest.raises(ParameterError) as info:
        getattr(arm, method)(np.zeros(NJ), "U", s=s)
    assert info.value.field == "s"


def test_arm_requires_parameters():
    with pytest.raises(ParameterError):
        Arm({"l1": 0.2})


@pytest.mark.parametrize("point", ["E", "F", "T", "P"])
def test_jacobian_dot_qd_is_the_time_derivative_of_J_qd(point):
    # d/dt (J(q(t)) qd) at qdd = 0 along q(t) = q + t qd, by a central difference in time of the
    # Jacobian itself (an independent step from the method's own), and the second derivative of y.
    arm = Arm.default()
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = arm.params.q_min + (arm.params.q_max - arm.params.q_min) * rng.uniform(0.2, 0.8, 5)
        qd = rng.normal(0.0, 0.5, 5)
        h = 1e-4
        Jp = arm.jacobian(q + h * qd, point=point)
        Jm = arm.jacobian(q - h * qd, point=point)
        fd = (Jp - Jm) @ qd / (2 * h)
        ydd = (arm.operation_coordinates(q + h * qd, point=point) - 2 * arm.operation_coordinates(q, point=point)
               + arm.operation_coordinates(q - h * qd, point=point)) / h**2
        got = arm.jacobian_dot_qd(q, qd, point=point)
        np.testing.assert_allclose(got, fd, atol=1e-6 * max(1.0, np.abs(fd).max()))
        np.testing.assert_allclose(got, ydd, atol=1e-4 * max(1.0, np.abs(ydd).max()))
    assert np.array_equal(arm.jacobian_dot_qd(q, np.zeros(5), point=point), np.zeros(5))
