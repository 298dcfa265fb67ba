"""Tests of the Lagrange dynamics (eq. 10-12) against Pinocchio and against physics.

The Pinocchio model is built here from the same :class:`ArmParameters`, joint by joint,
without using mpcarm's own kinematics or dynamics: it is an independent implementation.
"""

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

from mpcarm import Arm, ArmParameters, ParameterError
from mpcarm.arm.dynamics import GRAVITY

NJ = 5
N_STATES = 20
TOL = 1e-9  # Pinocchio cross-checks, relative to the scale of the compared quantity
FD_TOL = 1e-7  # finite-difference checks (h = 1e-6, central)
H = 1e-6


# -- an independent model in Pinocchio ------------------------------------------------------
def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def dh_rest(p):
    """``Tz(d_i) Tx(a_i) Rx(alpha_i)`` of Table I, i = 1..4: DH frame i in joint frame i."""
    d = (p.l1, 0.0, 0.0, 0.0)
    a = (0.0, p.l2, p.l3, p.l4)
    alpha = (np.pi / 2, 0.0, 0.0, 0.0)
    return [pin.SE3(_rot_x(alpha[i]), np.array([a[i], 0.0, d[i]])) for i in range(4)]


def build_pinocchio(p):
    """Pinocchio model of the arm.

    Joint frame k is DH frame k-1 turned by the joint: Rz(q1), Rz(-q2), Rz(-q3), Rz(q4)
    (theta = -q is a rotation about -z), and for joint 5 Rx(q5) about x of DH frame 4,
    so joint frame 5 is DH frame 5. DH frame i = joint frame i * dh_rest[i] for i <= 4.
    """
    model = pin.Model()
    rest = dh_rest(p)
    placements = [pin.SE3(np.eye(3), np.array([0.0, 0.0, p.h0]))] + rest
    joints = [
        pin.JointModelRZ(),
        pin.JointModelRevoluteUnaligned(0.0, 0.0, -1.0),
        pin.JointModelRevoluteUnaligned(0.0, 0.0, -1.0),
        pin.JointModelRZ(),
        pin.JointModelRX(),
    ]
    parent = 0
    for k in range(NJ):
        parent = model.addJoint(parent, joints[k], placements[k], f"joint{k + 1}")
    for i in range(NJ):
        X = rest[i] if i < 4 else pin.SE3.Identity()
        lever = X.translation + X.rotation @ p.coms[i]
        inertia = X.rotation @ p.inertias[i] @ X.rotation.T
        model.appendBodyToJoint(i + 1, pin.Inertia(p.masses[i], lever, inertia),
                                pin.SE3.Identity())
    if p.payload > 0.0:
        point_p = np.array([p.l5 + p.l6, 0.0, 0.0])  # P in joint frame 5 = DH frame 5
        model.appendBodyToJoint(NJ, pin.Inertia(p.payload, point_p, np.zeros((3, 3))),
                                pin.SE3.Identity())
    model.gravity.linear = np.array([0.0, 0.0, -GRAVITY])
    return model


# -- parameter sets and states -------------------------------------------------------------
def _random_inertia(rng):
    while True:
        moments = rng.uniform(0.001, 0.05, 3)
        s = np.sort(moments)
        if s[0] + s[1] >= s[2] * 1.001:  # triangle inequality, with a margin
            break
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    inertia = R @ np.diag(moments) @ R.T
    return 0.5 * (inertia + inertia.T)


def random_parameters(seed):
    rng = np.random.default_rng(seed)
    lengths = dict(zip(("l1", "l2", "l3", "l4", "l5", "l6"), rng.uniform(0.05, 0.5, 6),
                       strict=True))
    return ArmParameters.default().replace(
        h0=rng.uniform(0.0, 0.3),
        masses=rng.uniform(0.2, 5.0, NJ),
        coms=rng.uniform(-0.2, 0.2, (NJ, 3)),
        inertias=np.array([_random_inertia(rng) for _ in range(NJ)]),
        payload=rng.uniform(0.0, 0.25),
        **lengths,
    )


PARAMETER_SETS = {
    "default": ArmParameters.default(),
    "default+payload": ArmParameters.default().replace(payload=0.25),
    **{f"random{seed}": random_parameters(seed) for seed in range(6)},
}


@pytest.fixture(scope="module", params=list(PARAMETER_SETS), ids=list(PARAMETER_SETS))
def case(request):
    """(arm, pinocchio model, pinocchio data, states) for one parameter set."""
    params = PARAMETER_SETS[request.param]
    arm = Arm(params)
    model = build_pinocchio(params)
    rng = np.random.default_rng(list(PARAMETER_SETS).index(request.param))
    q = rng.uniform(params.q_min, params.q_max, (N_STATES, NJ))
    qd = rng.uniform(-1.5, 1.5, (N_STATES, NJ))
    return arm, model, model.createData(), q, qd


def assert_close(got, want, tol=TOL, what=""):
    scale = max(1.0, float(np.max(np.abs(want))))
    err = float(np.max(np.abs(np.asarray(got) - np.asarray(want))))
    assert err <= tol * scale, f"{what}: error {err:.3g} > {tol:.1g} x scale {scale:.3g}"


def test_random_parameters_are_valid_and_varied():
    seen = {p.l2 for p in PARAMETER_SETS.values()}
    assert len(seen) == len(PARAMETER_SETS) - 1  # the two default sets share l2
    assert sum(p.payload > 0 for p in PARAMETER_SETS.values()) >= 6


# -- Pinocchio cross-checks ----------------------------------------------------------------
def test_pinocchio_model_matches_fk(case):
    arm, model, data, qs, _ = case
    rest = dh_rest(arm.params)
    for q in qs:
        pin.forwardKinematics(model, data, q)
        frames = arm.frames(q)
        np.testing.assert_allclose(data.oMi[5].translation, arm.fk(q, "F")[:3, 3], atol=1e-14)
        np.testing.assert_allclose(data.oMi[5].homogeneous, frames[5], atol=1e-14)
        for i in range(1, 5):
            np.testing.assert_allclose((data.oMi[i] * rest[i - 1]).homogeneous, frames[i],
                                       atol=1e-14)


def test_mass_matrix_vs_crba(case):
    arm, model, data, qs, _ = case
    for q in qs:
        M_pin = pin.crba(model, data, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        assert_close(arm.mass_matrix(q), M_pin, what="M")
        assert_close(arm.dynamics(q, np.zeros(NJ))[0], M_pin, what="M from dynamics()")


def test_gravity_vs_pinocchio(case):
    arm, model, data, qs, qds = case
    for q, qd in zip(qs, qds, strict=True):
        g_pin = pin.computeGeneralizedGravity(model, data, q)
        assert_close(arm.dynamics(q, qd)[2], g_pin, what="g")


def test_coriolis_vs_pinocchio(case):
    arm, model, data, qs, qds = case
    for q, qd in zip(qs, qds, strict=True):
        _, N, g = arm.dynamics(q, qd)
        nle = pin.nonLinearEffects(model, data, q, qd)
        c_pin = nle - pin.computeGeneralizedGravity(model, data, q)
        assert_close(N @ qd, c_pin, what="N qd")
        assert_close(N @ qd + g, nle, what="N qd + g")
        np.testing.assert_allclose(pin.rnea(model, data, q, qd, np.zeros(NJ)), nle, atol=1e-12)


def test_inverse_dynamics_vs_rnea(case):
    arm, model, data, qs, qds = case
    rng = np.random.default_rng(11)
    for q, qd in zip(qs, qds, strict=True):
        qdd = rng.uniform(-3.0, 3.0, NJ)
        assert_close(arm.inverse_dynamics(q, qd, qdd), pin.rnea(model, data, q, qd, qdd),
                     what="tau")


def test_inverse_dynamics_many_vs_rnea(case):
    arm, model, data, qs, qds = case
    qdds = np.random.default_rng(12).uniform(-3.0, 3.0, qs.shape)
    taus = arm.inverse_dynamics_many(qs, qds, qdds)
    assert taus.shape == qs.shape
    for q, qd, qdd, tau in zip(qs, qds, qdds, taus, strict=True):
        assert_close(tau, pin.rnea(model, data, q, qd, qdd), what="tau")


def test_inverse_dynamics_many_bad_inputs():
    arm = Arm.default()
    z = np.zeros((3, NJ))
    for args, field in [((np.zeros(NJ), np.zeros(NJ), np.zeros(NJ)), "q"), ((z, z[:2], z), "qd"),
                        ((z, z, np.full((3, NJ), np.nan)), "qdd"), ((z, z, np.zeros((3, 4))), "qdd"),
                        ((np.full((3, NJ), 1e200), np.full((3, NJ), 1e200), z), None)]:
        with pytest.raises(ParameterError) as info:
            arm.inverse_dynamics_many(*args)
        assert field is None or info.value.field == field


def test_forward_dynamics_vs_aba(case):
    arm, model, data, qs, qds = case
    rng = np.random.default_rng(12)
    for q, qd in zip(qs, qds, strict=True):
        tau = rng.uniform(-1.0, 1.0, NJ) * arm.params.tau_max * 0.2
        qdd = arm.forward_dynamics(q, qd, tau)
        assert_close(qdd, pin.aba(model, data, q, qd, tau), what="qdd")
        # And the two directions are inverses of each other.
        assert_close(arm.inverse_dynamics(q, qd, qdd), tau, what="tau(qdd(tau))")


# -- physics -------------------------------------------------------------------------------
def _numeric_dM(arm, q):
    """dM[k, i, j] = dM_ij/dq_k by central differences."""
    dM = np.empty((NJ, NJ, NJ))
    for k in range(NJ):
        dq = np.zeros(NJ)
        dq[k] = H
        dM[k] = (arm.mass_matrix(q + dq) - arm.mass_matrix(q - dq)) / (2 * H)
    return dM


def test_mass_matrix_symmetric_positive_definite(case):
    arm, _, _, qs, _ = case
    for q in qs:
        M = arm.mass_matrix(q)
        assert M.shape == (NJ, NJ)
        np.testing.assert_allclose(M, M.T, atol=1e-15 * np.max(np.abs(M)), rtol=0)
        assert np.linalg.eigvalsh(M)[0] > 0.0


def test_mass_matrix_gradient_vs_finite_differences(case):
    arm, _, _, qs, _ = case
    for q in qs[:10]:
        dM = arm.mass_matrix_gradient(q)
        assert dM.shape == (NJ, NJ, NJ)
        assert_close(dM, _numeric_dM(arm, q), tol=FD_TOL, what="dM/dq")
        np.testing.assert_allclose(dM, dM.transpose(0, 2, 1), atol=1e-14)


def test_coriolis_is_christoffel(case):
    arm, _, _, qs, qds = case
    for q, qd in zip(qs[:10], qds[:10], strict=True):
        dM = _numeric_dM(arm, q)  # dM[k, i, j]
        # Gamma[i, j, k] = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2
        gamma = 0.5 * (np.einsum("kij->ijk", dM) + np.einsum("jik->ijk", dM)
                       - np.einsum("ijk->ijk", dM))
        N_fd = np.einsum("ijk,k->ij", gamma, qd)
        _, N, _ = arm.dynamics(q, qd)
        assert_close(N, N_fd, tol=FD_TOL, what="N")


def test_mdot_minus_2n_is_skew(case):
    arm, _, _, qs, qds = case
    for q, qd in zip(qs, qds, strict=True):
        _, N, _ = arm.dynamics(q, qd)
        Mdot = np.tensordot(qd, arm.mass_matrix_gradient(q), axes=(0, 0))
        Mdot_fd = (arm.mass_matrix(q + H * qd) - arm.mass_matrix(q - H * qd)) / (2 * H)
        assert_close(Mdot, Mdot_fd, tol=FD_TOL, what="Mdot")
        S = Mdot - 2 * N
        assert_close(S, -S.T, tol=1e-12, what="Mdot - 2N skew")
        # Equivalent statement: N + N' = Mdot.
        assert_close(N + N.T, Mdot, tol=1e-12, what="N + N'")


def test_gravity_is_gradient_of_potential(case):
    arm, _, _, qs, _ = case
    zero = np.zeros(NJ)
    for q in qs:
        g = arm.dynamics(q, zero)[2]
        g_fd = np.empty(NJ)
        for k in range(NJ):
            dq = np.zeros(NJ)
            dq[k] = H
            g_fd[k] = (arm.energy(q + dq, zero) - arm.energy(q - dq, zero)) / (2 * H)
        assert_close(g, g_fd, tol=FD_TOL, what="g = dV/dq")


def test_energy_terms(case):
    """E = qd' M qd / 2 + g0 sum m_i z_i, potential zero at z = 0, COMs from the frames."""
    arm, _, _, qs, qds = case
    p = arm.params
    for q, qd in zip(qs, qds, strict=True):
        frames = arm.frames(q)
        z = [(frames[i + 1] @ np.append(p.coms[i], 1.0))[2] for i in range(NJ)]
        potential = GRAVITY * (np.dot(p.masses, z) + p.payload * arm.fk(q, "P")[2, 3])
        kinetic = 0.5 * qd @ arm.mass_matrix(q) @ qd
        assert arm.energy(q, qd) == pytest.approx(kinetic + potential, rel=1e-13, abs=1e-13)


def test_gravity_pulls_down():
    """Stretched horizontally (q = 0), gravity turns joint 2 towards positive q2 (down)."""
    arm = Arm.default()
    p = arm.params
    g = arm.dynamics(np.zeros(NJ), np.zeros(NJ))[2]
    frames = arm.frames(np.zeros(NJ))
    x = [(frames[i + 1] @ np.append(p.coms[i], 1.0))[0] for i in range(NJ)]
    # dV/dq2 = -g0 * sum over links 2..5 of m_i x_i (the shoulder axis is at x = 0).
    np.testing.assert_allclose(g[1], -GRAVITY * np.dot(p.masses[1:], x[1:]), rtol=1e-12)
    assert g[1] < 0.0
    np.testing.assert_allclose(g[0], 0.0, atol=1e-12)  # joint 1 axis is vertical
    np.testing.assert_allclose(g[4], 0.0, atol=1e-12)  # link 5 COM on the roll axis


def test_payload_is_a_point_mass_at_p():
    """Adding m at P adds m Jp' Jp to M and m g0 dz_P/dq to g."""
    arm = Arm.default()
    loaded = arm.with_payload(0.25)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = rng.uniform(arm.params.q_min, arm.params.q_max)
        Jp = arm.jacobian(q, "P")[:3]
        np.testing.assert_allclose(loaded.mass_matrix(q) - arm.mass_matrix(q),
                                   0.25 * Jp.T @ Jp, atol=1e-13)
        g0 = arm.dynamics(q, np.zeros(NJ))[2]
        g1 = loaded.dynamics(q, np.zeros(NJ))[2]
        np.testing.assert_allclose(g1 - g0, 0.25 * GRAVITY * Jp[2], atol=1e-12)


def test_with_payload_returns_new_arm():
    arm = Arm.default()
    loaded = arm.with_payload(0.25)
    assert loaded is not arm
    assert isinstance(loaded, Arm)
    assert loaded.params.payload == 0.25
    assert arm.params.payload == 0.0
    assert arm.params == ArmParameters.default()
    assert loaded.params == arm.params.replace(payload=0.25)
    q = np.array([0.1, -0.4, 1.0, 0.3, 0.2])
    np.testing.assert_array_equal(arm.mass_matrix(q), Arm.default().mass_matrix(q))
    with pytest.raises(ParameterError):
        arm.with_payload(-1.0)


@pytest.mark.parametrize(
    "args",
    [
        (np.zeros(4), np.zeros(NJ)),
        (np.zeros((2, NJ)), np.zeros((2, NJ))),
        (np.zeros(NJ), [0.0, 0.0, np.nan, 0.0, 0.0]),
        ([0.0, 0.0, np.inf, 0.0, 0.0], np.zeros(NJ)),
    ],
)
def test_dynamics_bad_inputs(args):
    arm = Arm.default()
    with pytest.raises(ParameterError):
        arm.dynamics(*args)
    with pytest.raises(ParameterError):
        arm.inverse_dynamics(*args, np.zeros(NJ))
    with pytest.raises(ParameterError):
        arm.forward_dynamics(*args, np.zeros(NJ))
    with pytest.raises(ParameterError):
        arm.energy(*args)


# -- energy conservation -------------------------------------------------------------------
def _free_motion_drift(arm, seed):
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(arm.params.q_min, arm.params.q_max)
    qd0 = rng.uniform(-1.0, 1.0, NJ)
    tau = np.zeros(NJ)

    def rhs(_t, x):
        return np.concatenate([x[NJ:], arm.forward_dynamics(x[:NJ], x[NJ:], tau)])

    sol = solve_ivp(rhs, (0.0, 2.0), np.concatenate([q0, qd0]), method="DOP853",
                    rtol=1e-10, atol=1e-12)
    assert sol.success, sol.message
    energy = np.array([arm.energy(x[:NJ], x[NJ:]) for x in sol.y.T])
    kinetic = np.array([0.5 * x[NJ:] @ arm.mass_matrix(x[:NJ]) @ x[NJ:] for x in sol.y.T])
    assert np.ptp(kinetic) > 0.1  # the arm really moved (it falls under gravity)
    return np.max(np.abs(energy - energy[0])) / (np.max(kinetic) + 1.0)


@pytest.mark.parametrize(
    "arm", [Arm.default(), Arm.default().with_payload(0.25), Arm(random_parameters(3))],
    ids=["default", "payload", "random"],
)
def test_energy_is_conserved_in_free_motion(arm):
    assert _free_motion_drift(arm, seed=7) < 1e-7
