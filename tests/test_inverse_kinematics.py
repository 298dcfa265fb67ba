"""Tests of the analytic inverse kinematics (eq. 4-9).

The documented branch is the paper's: the operating point in front of the base axis and
the elbow up (``0 < q3 < pi``). Inside it, ``ik`` is the exact inverse of the direct
kinematics; outside it, ``ik`` still returns *a* solution of ``fk(q) = y`` or raises.
"""

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from mpcarm import Arm, MpcarmError, ParameterError, UnreachableError
from mpcarm.arm.inverse_kinematics import inverse_kinematics

NJ = 5
POINTS = ("E", "F", "T", "P", "U", "V")
TOL = 1e-9
RADIAL_MIN = 1e-6  # m: the point is "in front of the base axis" beyond this

ARM = Arm.default()
PARAMS = ARM.params


def wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def assert_coordinates_close(y_got, y_want, tol=TOL):
    y_got, y_want = np.asarray(y_got), np.asarray(y_want)
    np.testing.assert_allclose(y_got[..., :3], y_want[..., :3], atol=tol, rtol=0)
    assert np.all(np.abs(wrap(y_got[..., 3:] - y_want[..., 3:])) < tol), (y_got, y_want)


def assert_joints_close(q_got, q_want, tol=TOL):
    assert np.all(np.abs(wrap(np.asarray(q_got) - np.asarray(q_want))) < tol), (q_got, q_want)


def radial_distance(q, point, s):
    """Signed distance of the point from the base axis, along (cos q1, sin q1)."""
    pos = ARM.fk(q, point, s=s)[:3, 3]
    return float(pos[0] * np.cos(q[0]) + pos[1] * np.sin(q[0]))


# -- strategies ----------------------------------------------------------------------------
def _angle(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, exclude_min=True,
                     exclude_max=True)


branch_q = st.tuples(
    _angle(-np.pi + 0.05, np.pi - 0.05),
    _angle(-2.0, 2.0),
    _angle(0.05, np.pi - 0.1),  # elbow up
    _angle(PARAMS.q_min[3] + 1e-6, PARAMS.q_max[3] - 1e-6),
    _angle(PARAMS.q_min[4] + 1e-6, PARAMS.q_max[4] - 1e-6),
).map(np.array)
points = st.sampled_from(POINTS)
strokes = st.floats(0.0, 0.06, allow_nan=False)

# Hand-picked states: y < 0 and y > 0, E above and below the shoulder, wrist behind the
# base axis while the tool point is in front of it, the tool vertical.
Q_ABOVE_POS_Y = np.array([0.8, -0.9, 1.2, 0.3, 0.4])  # E above the shoulder, y > 0
Q_ABOVE_NEG_Y = np.array([-2.4, -0.9, 1.2, 0.3, -2.0])  # E above, y < 0 and x < 0
Q_BELOW_POS_Y = np.array([2.2, 0.6, 1.0, -0.5, 1.0])  # E below the shoulder, y > 0, x < 0
Q_BELOW_NEG_Y = np.array([-0.7, 0.6, 1.0, -0.5, -0.3])  # E below, y < 0
Q_WRIST_BEHIND = np.array([0.3, -2.0, 0.6, -1.4, 0.2])  # E behind the axis, T in front
EXPLICIT = [Q_ABOVE_POS_Y, Q_ABOVE_NEG_Y, Q_BELOW_POS_Y, Q_BELOW_NEG_Y]


def _shoulder_z():
    return PARAMS.h0 + PARAMS.l1


def test_explicit_states_are_what_they_claim():
    for q, above, y_sign in (
        (Q_ABOVE_POS_Y, True, 1), (Q_ABOVE_NEG_Y, True, -1),
        (Q_BELOW_POS_Y, False, 1), (Q_BELOW_NEG_Y, False, -1),
    ):
        e = ARM.fk(q, "E")[:3, 3]
        assert (e[2] > _shoulder_z()) == above
        for point in POINTS:
            assert np.sign(ARM.fk(q, point, s=0.03)[1, 3]) == y_sign
            assert radial_distance(q, point, 0.03) > 0.05
    assert radial_distance(Q_WRIST_BEHIND, "E", 0.0) < -0.01
    assert radial_distance(Q_WRIST_BEHIND, "T", 0.0) > 0.01


# -- properties ----------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(q=branch_q, point=points, s=strokes)
@example(q=Q_ABOVE_POS_Y, point="T", s=0.0)
@example(q=Q_ABOVE_NEG_Y, point="P", s=0.0)
@example(q=Q_BELOW_POS_Y, point="U", s=0.03)
@example(q=Q_BELOW_NEG_Y, point="V", s=0.06)
@example(q=Q_WRIST_BEHIND, point="T", s=0.0)
def test_fk_of_ik_is_identity(q, point, s):
    y = ARM.operation_coordinates(q, point, s=s)
    in_front = radial_distance(q, point, s) > RADIAL_MIN
    # Without the joint ranges a target made by fk in front of the base axis is always
    # reachable. Behind the axis, y means another pose (b_y and c_x are measured in the arm
    # plane of q1 = atan2(y, x)), which may be out of reach.
    try:
        q_free = inverse_kinematics(PARAMS, y, point=point, s=s, check_limits=False)
    except UnreachableError as err:
        assert not in_front, f"reachable target rejected: {err}"
        assert err.reason in ("outside reach", "too close to the base axis")
    else:
        assert np.all(np.isfinite(q_free))
        assert_coordinates_close(ARM.operation_coordinates(q_free, point, s=s), y)
    # With the ranges, whenever ik succeeds it round-trips and stays in range.
    try:
        q_ik = ARM.ik(y, point=point, s=s)
    except UnreachableError as err:
        assert err.reason in ("joint range", "outside reach", "too close to the base axis")
        return
    assert np.all(np.isfinite(q_ik))
    assert np.all(q_ik >= PARAMS.q_min - 1e-12)
    assert np.all(q_ik <= PARAMS.q_max + 1e-12)
    assert_coordinates_close(ARM.operation_coordinates(q_ik, point, s=s), y)


@settings(max_examples=200, deadline=None)
@given(q=branch_q, point=points, s=strokes)
@example(q=Q_ABOVE_POS_Y, point="F", s=0.0)
@example(q=Q_ABOVE_NEG_Y, point="E", s=0.0)
@example(q=Q_BELOW_POS_Y, point="P", s=0.0)
@example(q=Q_BELOW_NEG_Y, point="T", s=0.0)
@example(q=Q_BELOW_NEG_Y, point="U", s=0.06)
@example(q=Q_ABOVE_NEG_Y, point="V", s=0.03)
@example(q=Q_WRIST_BEHIND, point="P", s=0.0)
def test_ik_of_fk_is_identity_in_the_branch(q, point, s):
    """In the documented branch ik recovers q exactly."""
    y = ARM.operation_coordinates(q, point, s=s)
    in_front = radial_distance(q, point, s) > RADIAL_MIN
    try:
        q_ik = ARM.ik(y, point=point, s=s)
    except UnreachableError:
        assert not in_front, "a target of the documented branch, in range, was rejected"
        return
    if in_front:
        assert_joints_close(q_ik, q)


@pytest.mark.parametrize("q", EXPLICIT + [Q_WRIST_BEHIND], ids=lambda q: str(q.tolist()))
@pytest.mark.parametrize("point", POINTS)
@pytest.mark.parametrize("s", [0.0, 0.03])
def test_round_trip_explicit(q, point, s):
    y = ARM.operation_coordinates(q, point, s=s)
    q_ik = ARM.ik(y, point=point, s=s)
    if radial_distance(q, point, s) > RADIAL_MIN:
        assert_joints_close(q_ik, q)
    assert_coordinates_close(ARM.operation_coordinates(q_ik, point, s=s), y)


@pytest.mark.parametrize("q", EXPLICIT, ids=lambda q: str(q.tolist()))
def test_signs_the_paper_loses(q):
    """The paper's arccos forms lose sign(q1) for y < 0 and sign(delta) below the shoulder."""
    y = ARM.operation_coordinates(q, "T")
    q_ik = ARM.ik(y, "T")
    assert np.sign(q_ik[0]) == np.sign(y[1])
    assert_joints_close(q_ik, q)
    e = ARM.fk(q_ik, "E")[:3, 3]
    np.testing.assert_allclose(e, ARM.fk(q, "E")[:3, 3], atol=TOL)


def test_vertical_tool():
    q = np.array([0.5, -0.5, 0.9, 0.0, 0.2])
    q[3] = np.pi / 2 + q[1] + q[2]  # b_y = 90 deg: tool straight up
    assert PARAMS.q_min[3] < q[3] < PARAMS.q_max[3]
    for point in POINTS:
        y = ARM.operation_coordinates(q, point, s=0.03)
        np.testing.assert_allclose(y[3], np.pi / 2, atol=1e-14)
        assert_joints_close(ARM.ik(y, point, s=0.03), q)


# -- eq. (8), U and V with c_x = 0 ---------------------------------------------------------
def _quadrant_cases():
    """States with c_x = 0 and U (or V) in the quadrant x >= 0, y >= 0, in front."""
    rng = np.random.default_rng(8)
    cases = []
    while len(cases) < 40:
        q = np.array([rng.uniform(0.1, np.pi / 2 - 0.1), rng.uniform(-1.5, 1.0),
                      rng.uniform(0.3, 2.5), rng.uniform(-1.5, 1.5), 0.0])
        point = "UV"[len(cases) % 2]
        s = rng.uniform(0.005, 0.06)
        y = ARM.operation_coordinates(q, point, s=s)
        if y[0] >= 0 and y[1] >= 0 and radial_distance(q, point, s) > 0.01:
            cases.append((q, point, s, y))
    return cases


QUADRANT_CASES = _quadrant_cases()


def _eq8_roots(x, y, s):
    """The two roots of eq. (8): (x s +- sqrt(x^2 s^2 - (x^2 + y^2)(s^2 - y^2))) / (x^2 + y^2)."""
    r2 = x**2 + y**2
    root = np.sqrt(x**2 * s**2 - r2 * (s**2 - y**2))
    return (x * s + root) / r2, (x * s - root) / r2


def test_eq8_root_is_sin_q1():
    """Which root of eq. (8) is ours.

    With c_x = 0 the gripper offset is tangential, U = P - s Rz(q1) e_y, so
    x_U = rho cos q1 + s sin q1 and y_U = rho sin q1 - s cos q1, whence
    sin q1 = (x_U s + |y_U| rho) / (x_U^2 + y_U^2) with rho^2 = x_U^2 + y_U^2 - s^2. The
    square root of eq. (8) equals |y_U| rho, so the "+" root of eq. (8) is exactly sin q1
    for U (and, with s -> -s, for V: V = P + s Rz(q1) e_y). The "-" root belongs to the
    other solution of the quadratic (the point behind the base axis).
    """
    for q, point, s, y in QUADRANT_CASES:
        q1 = ARM.ik(y, point, s=s)[0]
        np.testing.assert_allclose(q1, q[0], atol=TOL)
        signed_s = s if point == "U" else -s
        plus, _ = _eq8_roots(y[0], y[1], signed_s)
        np.testing.assert_allclose(np.arcsin(plus), q1, atol=1e-9)


def test_eq8_arccos_measures_q1_from_the_other_axis():
    """Eq. (8) as printed takes arccos of the "+" root, which is sin q1: it gives pi/2 - q1.

    Neither root of eq. (8) is cos q1 of our solution (checked here for the "-" root too).
    """
    for _q, point, s, y in QUADRANT_CASES:
        q1 = ARM.ik(y, point, s=s)[0]
        signed_s = s if point == "U" else -s
        plus, minus = _eq8_roots(y[0], y[1], signed_s)
        np.testing.assert_allclose(np.arccos(plus), np.pi / 2 - q1, atol=1e-9)
        assert abs(np.arccos(np.clip(minus, -1.0, 1.0)) - q1) > 1e-6


# -- batches -------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(7,), (3, 4)])
@pytest.mark.parametrize("point", POINTS)
def test_batch_ik(shape, point):
    rng = np.random.default_rng(5)
    n = int(np.prod(shape))
    qs = []
    while len(qs) < n:
        q = np.array([rng.uniform(-3.0, 3.0), rng.uniform(-1.5, 1.5), rng.uniform(0.2, 2.8),
                      rng.uniform(-2.0, 2.0), rng.uniform(-3.0, 3.0)])
        if radial_distance(q, point, 0.03) > 0.01:
            qs.append(q)
    q = np.array(qs).reshape(shape + (NJ,))
    y = ARM.operation_coordinates(q, point, s=0.03)
    q_ik = ARM.ik(y, point, s=0.03)
    assert q_ik.shape == shape + (NJ,)
    assert_joints_close(q_ik, q)
    for idx in np.ndindex(*shape):
        np.testing.assert_allclose(q_ik[idx], ARM.ik(y[idx], point, s=0.03), atol=1e-15)


def test_batch_error_reports_index():
    q = np.tile([0.3, -0.5, 1.2, 0.2, 0.1], (2, 3, 1))
    y = ARM.operation_coordinates(q, "T")
    y[1, 2, :3] = [2.0, 0.0, 0.5]
    with pytest.raises(UnreachableError) as info:
        ARM.ik(y, "T")
    assert info.value.reason == "outside reach"
    assert info.value.index == (1, 2)
    np.testing.assert_array_equal(info.value.target, y[1, 2])


# -- unreachable targets -------------------------------------------------------------------
def _check_unreachable(err, y, reason, point):
    assert isinstance(err, ValueError)
    assert isinstance(err, MpcarmError)
    assert err.reason == reason
    assert err.point == point
    np.testing.assert_array_equal(err.target, y)


@pytest.mark.parametrize("point", POINTS)
def test_outside_reach(point):
    y = np.array([2.0, 0.0, 0.3, 0.0, 0.0])  # 2 m away: the arm is ~1 m long
    with pytest.raises(UnreachableError) as info:
        ARM.ik(y, point, s=0.03)
    _check_unreachable(info.value, y, "outside reach", point)
    with pytest.raises(UnreachableError):
        inverse_kinematics(PARAMS, y, point=point, s=0.03, check_limits=False)


def test_too_close_to_the_shoulder():
    y = np.array([0.0, 0.0, PARAMS.h0 + PARAMS.l1, 0.0, 0.0])  # E at the shoulder: e < |l2 - l3|
    with pytest.raises(UnreachableError) as info:
        ARM.ik(y, "E")
    _check_unreachable(info.value, y, "outside reach", "E")


def test_too_close_to_the_base_axis():
    y = np.array([0.0, 0.01, 0.6, 0.0, 0.0])  # U 0.01 m from the axis, gripper offset 0.03 m
    with pytest.raises(UnreachableError) as info:
        ARM.ik(y, "U", s=0.03)
    _check_unreachable(info.value, y, "too close to the base axis", "U")


@pytest.mark.parametrize(
    ("q", "joint"),
    [
        ([0.4, 2.15, 2.9, -1.2, 0.3], 2),  # upper arm down and back, forearm folded up
        ([0.4, -2.2, 1.5, -0.7, 0.3], 2),  # upper arm up and back
        ([0.4, -0.3, 1.0, 2.3, 0.3], 4),
        ([0.4, -0.3, 1.0, -2.25, 0.3], 4),
    ],
)
def test_joint_range(q, joint):
    q = np.array(q)
    value = q[joint - 1]
    assert not PARAMS.q_min[joint - 1] <= value <= PARAMS.q_max[joint - 1]
    assert radial_distance(q, "T", 0.0) > 0.01
    y = ARM.operation_coordinates(q, "T")
    q_free = inverse_kinematics(PARAMS, y, point="T", check_limits=False)
    assert_joints_close(q_free, q)  # the only solution of the branch leaves the range
    with pytest.raises(UnreachableError) as info:
        ARM.ik(y, "T")
    _check_unreachable(info.value, y, "joint range", "T")
    assert info.value.joint == joint
    with pytest.raises(UnreachableError):
        inverse_kinematics(PARAMS, y, point="T", check_limits=True)


@pytest.mark.parametrize(
    "q", [[0.4, 2.12 - 1e-9, 2.9, -1.2, 0.3], [0.4, -2.12 + 1e-9, 1.5, -0.62, 0.3]]
)
def test_just_inside_the_range_is_accepted(q):
    q = np.array(q)
    assert radial_distance(q, "T", 0.0) > 0.01
    y = ARM.operation_coordinates(q, "T")
    assert_joints_close(ARM.ik(y, "T"), q)


@pytest.mark.parametrize(
    ("point", "q"),
    [
        ("U", [-0.27901266311609074, 1.1256755697015635, 0.5948917339437625,
               -0.3875480542114831, -1.7792685559431023]),
        ("V", [0.09641151328727204, -1.737917365689632, 0.5549043474356947,
               0.49395902215000165, 1.6600986860537876]),
        ("U", [2.5037862287454162, -1.77360894179307, 0.3871043286612463,
               0.11435705304008659, -0.24398470268757766]),
    ],
)
def test_target_on_the_base_axis_circle_is_reachable(point, q):
    """Regression: round-off on |(x, y)| == |s cos c_x| used to be 'too close to the axis'."""
    q = np.array(q)
    assert abs(radial_distance(q, point, 0.04)) < 1e-15  # the point's radial coordinate is 0
    y = ARM.operation_coordinates(q, point, s=0.04)
    q_ik = inverse_kinematics(PARAMS, y, point=point, s=0.04, check_limits=False)
    assert np.all(np.isfinite(q_ik))
    assert_coordinates_close(ARM.operation_coordinates(q_ik, point, s=0.04), y)


# -- the other elbow -----------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(q=branch_q, point=points, s=strokes)
def test_elbow_down_round_trip(q, point, s):
    assume(radial_distance(q, point, s) > RADIAL_MIN)
    y = ARM.operation_coordinates(q, point, s=s)
    q_up = inverse_kinematics(PARAMS, y, point=point, s=s, elbow="up", check_limits=False)
    q_down = inverse_kinematics(PARAMS, y, point=point, s=s, elbow="down", check_limits=False)
    assert np.all(np.isfinite(q_down))
    assert_coordinates_close(ARM.operation_coordinates(q_down, point, s=s), y)
    # The triangle is mirrored: same elbow angle, opposite sign; same q1 and q5.
    np.testing.assert_allclose(q_down[2], -q_up[2], atol=TOL)
    assert_joints_close(q_down[[0, 4]], q_up[[0, 4]])
    try:
        q_arm = ARM.ik(y, point=point, s=s, elbow="down")
    except UnreachableError as err:
        assert err.reason == "joint range"
    else:
        assert_coordinates_close(ARM.operation_coordinates(q_arm, point, s=s), y)


# -- bad inputs ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"y": np.zeros(4)}, "y"),
        ({"y": np.zeros((3, 6))}, "y"),
        ({"y": [0.5, np.nan, 0.4, 0.0, 0.0]}, "y"),
        ({"y": [0.5, 0.0, np.inf, 0.0, 0.0]}, "y"),
        ({"point": "Q"}, "point"),
        ({"s": -0.01}, "s"),
        ({"s": np.nan}, "s"),
        ({"elbow": "sideways"}, "elbow"),
    ],
)
def test_bad_inputs(kwargs, field):
    args = {"y": [0.5, 0.1, 0.4, -0.3, 0.0], "point": "T", "s": 0.0, "elbow": "up"} | kwargs
    with pytest.raises(ParameterError) as info:
        ARM.ik(args["y"], point=args["point"], s=args["s"], elbow=args["elbow"])
    assert info.value.field == field


@pytest.mark.parametrize("y", [["a", "b", "c", "d", "e"], [[0.5, 0.1, 0.4, 0.0, 0.0], [0.5]]])
def test_non_numeric_target_raises_parameter_error(y):
    """Regression: Arm.ik used to convert y itself and raise a bare ValueError."""
    for func in (ARM.ik, lambda y: inverse_kinematics(PARAMS, y)):
        with pytest.raises(ParameterError) as info:
            func(y)
        assert info.value.field == "y"


def test_docstring_example():
    q = ARM.ik([0.5, 0.1, 0.4, -0.3, 0.0], point="T")
    assert_coordinates_close(ARM.operation_coordinates(q, point="T"), [0.5, 0.1, 0.4, -0.3, 0.0])


def test_targets_so_large_they_overflow_are_unreachable_not_nan():
    # found by tests/test_fuzz.py::test_arm_api: the squares overflow, inf - inf is NaN, and NaN
    # passed the reach and range comparisons
    from mpcarm import Arm, UnreachableError

    with pytest.raises(UnreachableError):
        Arm.default().ik([0.0, 1.3407807929942597e154, 0.0, 0.0, 0.0], point="U", s=1.3407807929942597e154)
