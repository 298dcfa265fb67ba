"""The model layer (mpcarm.model): the RobotModel interface, PaperArmModel, PinocchioModel, the URDF.

* The paper's arm written as a URDF and read by Pinocchio equals the hand-written model (Table I,
  eq. 1-12) to round-off: frames, Jacobians, Jdot qd, M, g, N qd, at random states, for several
  parameter sets with payloads; and a closed loop's torques replayed through it give the same motion.
* Against independent truth: Jacobians and Jdot qd against finite differences of the placements;
  M against rnea, g against finite differences of the potential energy summed from the URDF's own
  masses, N qd against the Lagrangian identity from finite differences of M; aba and rnea inverse.
* ``terms`` (the controller's hot path): C qd is the Coriolis torque of rnea, Mdot = C + C' (the
  Christoffel form, by finite differences of M); the paper model's terms are the Arm's arrays.
* PaperArmModel equals the Arm's own methods bit for bit.
* Every error names what is wrong.
"""

import ast
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

import mpcarm
from mpcarm import Arm, ArmParameters, ModelError, ParameterError
from mpcarm.model import PaperArmModel, PinocchioModel, RobotModel, paper_arm_urdf, write_paper_arm_urdf

ROOT = Path(__file__).resolve().parents[1]
NJ = 5
N_STATES = 25
REL = 1e-12  # URDF vs hand-written model, relative to the compared quantity's scale
H = 1e-6  # central finite differences
FD_TOL = 1e-7
FRAMES = ("E", "F", "T", "P", "U", "V")
STROKE = 0.03


def _close(got, want, tol=REL, what=""):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    scale = max(1.0, float(np.max(np.abs(want))))
    err = float(np.max(np.abs(got - want)))
    assert err <= tol * scale, f"{what}: error {err:.3g} > {tol:.1g} x {scale:.3g}"


# -- parameter sets ---------------------------------------------------------------------------
def _random_inertia(rng):
    while True:
        moments = rng.uniform(0.001, 0.05, 3)
        s = np.sort(moments)
        if s[0] + s[1] >= s[2] * 1.001:
            break
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    inertia = R @ np.diag(moments) @ R.T
    return 0.5 * (inertia + inertia.T)


def _random_parameters(seed):
    """Random lengths, masses, off-axis centres of mass and rotated inertias, and a payload."""
    rng = np.random.default_rng(seed)
    lengths = dict(zip(("l1", "l2", "l3", "l4", "l5", "l6"), rng.uniform(0.05, 0.5, 6), strict=True))
    return ArmParameters.default().replace(
        h0=rng.uniform(0.0, 0.3), masses=rng.uniform(0.2, 5.0, NJ), coms=rng.uniform(-0.2, 0.2, (NJ, 3)),
        inertias=np.array([_random_inertia(rng) for _ in range(NJ)]), payload=rng.uniform(0.05, 0.5), **lengths)


PARAMETER_SETS = {
    "default": ArmParameters.default(),
    "default+payload": ArmParameters.default().replace(payload=0.25),
    "random0": _random_parameters(0),
    "random1": _random_parameters(1),
}


@pytest.fixture(scope="module", params=list(PARAMETER_SETS))
def pair(request):
    """(paper model, URDF model, states q, qd) of one parameter set."""
    params = PARAMETER_SETS[request.param]
    paper = PaperArmModel(Arm(params), stroke=STROKE)
    urdf = PinocchioModel(paper_arm_urdf(params, stroke=STROKE))
    rng = np.random.default_rng(list(PARAMETER_SETS).index(request.param))
    q = rng.uniform(params.q_min, params.q_max, (N_STATES, NJ))
    qd = rng.uniform(-2.0, 2.0, (N_STATES, NJ))
    return paper, urdf, q, qd


@pytest.fixture(scope="module")
def arm7():
    return PinocchioModel(paper_arm_urdf(extra_wrist_joints=2, stroke=STROKE, payload=0.2))


# -- the paper's arm as a URDF equals the hand-written model ---------------------------------
def test_urdf_arm_has_the_papers_joints_frames_and_limits(pair):
    paper, urdf, _, _ = pair
    assert isinstance(urdf, RobotModel) and isinstance(paper, RobotModel)
    assert urdf.nq == urdf.nv == paper.nq == 5
    assert urdf.joint_names == paper.joint_names == ("joint1", "joint2", "joint3", "joint4", "joint5")
    assert set(FRAMES) <= set(urdf.frame_names) and paper.frame_names == FRAMES
    p = paper.arm.params
    for got, want in ((urdf.q_min, p.q_min), (urdf.q_max, p.q_max), (urdf.qd_max, p.qd_max),
                      (urdf.tau_max, p.tau_max)):
        np.testing.assert_array_equal(got, want)  # written with repr: read back exactly
    np.testing.assert_array_equal(urdf.gravity_vector, paper.gravity_vector)
    assert urdf.name == paper.name == "mpcarm_paper_arm"


def test_urdf_frames_equal_the_papers(pair):
    paper, urdf, qs, qds = pair
    for q, qd in zip(qs, qds, strict=True):
        for f in FRAMES:
            (p1, R1), (p2, R2) = urdf.frame_placement(q, f), paper.frame_placement(q, f)
            _close(p1, p2, what=f"position of {f}")
            _close(R1, R2, what=f"rotation of {f}")
            _close(urdf.frame_jacobian(q, f), paper.frame_jacobian(q, f), what=f"J of {f}")
            _close(urdf.frame_jdot_qd(q, qd, f), paper.frame_jdot_qd(q, qd, f), what=f"Jdot qd of {f}")


def test_urdf_dynamics_equal_the_papers(pair):
    paper, urdf, qs, qds = pair
    rng = np.random.default_rng(5)
    for q, qd in zip(qs, qds, strict=True):
        _close(urdf.mass_matrix(q), paper.mass_matrix(q), what="M")
        _close(urdf.gravity(q), paper.gravity(q), what="g")
        _close(urdf.coriolis(q, qd), paper.coriolis(q, qd), what="N qd")
        _close(urdf.nonlinear_effects(q, qd), paper.nonlinear_effects(q, qd), what="N qd + g")
        _close(urdf.potential_energy(q), paper.potential_energy(q), what="V")
        qdd = rng.uniform(-3.0, 3.0, NJ)
        _close(urdf.inverse_dynamics(q, qd, qdd), paper.inverse_dynamics(q, qd, qdd), what="rnea")
        tau = rng.uniform(-1.0, 1.0, NJ) * paper.tau_max * 0.2
        _close(urdf.forward_dynamics(q, qd, tau), paper.forward_dynamics(q, qd, tau), tol=1e-11, what="aba")


def test_urdf_payload_argument_and_writer(tmp_path):
    params = ArmParameters.default()
    assert paper_arm_urdf(params, payload=0.25) == paper_arm_urdf(params.replace(payload=0.25))
    assert paper_arm_urdf(params.replace(payload=0.25), payload=0.0) == paper_arm_urdf(params)
    path = write_paper_arm_urdf(tmp_path / "arm.urdf", params, 0.25, stroke=0.01)
    assert path.read_text() == paper_arm_urdf(params, 0.25, stroke=0.01)
    from_file = PinocchioModel(path)
    q = np.array([0.3, -0.2, 0.5, 0.1, -0.7])
    _close(from_file.mass_matrix(q), PaperArmModel(Arm(params.replace(payload=0.25))).mass_matrix(q))
    assert "U" not in PinocchioModel(paper_arm_urdf(params)).frame_names  # U, V only with a stroke
    root = ET.fromstring(path.read_text())
    assert root.tag == "robot" and len(root.findall("joint[@type='revolute']")) == NJ


@pytest.mark.parametrize("payload, scale", [(0.25, 1.0), (0.0, 1.1), (0.4, 0.9)])
def test_modified_model_is_the_paper_arm_with_that_payload_and_mass_scale(payload, scale):
    """PinocchioModel.modified (the plant of a URDF arm) against the hand-written arm with the same change."""
    params = ArmParameters.default()
    base = PinocchioModel(paper_arm_urdf(params))
    mod = base.modified(payload=payload, frame="P", mass_scale=scale)
    want = PaperArmModel(Arm(params.replace(masses=params.masses * scale, inertias=params.inertias * scale,
                                            payload=payload)))
    rng = np.random.default_rng(7)
    for _ in range(10):
        q, qd = rng.uniform(params.q_min, params.q_max), rng.uniform(-1.0, 1.0, NJ)
        _close(mod.mass_matrix(q), want.mass_matrix(q), what="M")
        _close(mod.gravity(q), want.gravity(q), what="g")
        _close(mod.nonlinear_effects(q, qd), want.nonlinear_effects(q, qd), what="N qd + g")
    q = np.array([0.3, -0.2, 0.5, 0.1, -0.7])
    assert not np.allclose(mod.gravity(q), base.gravity(q))  # the base model is left as it was
    _close(base.gravity(q), PaperArmModel(Arm(params)).gravity(q), what="base g")
    assert mod.joint_names == base.joint_names and np.array_equal(mod.tau_max, base.tau_max)
    with pytest.raises(ParameterError, match="frame"):
        base.modified(payload=0.1)
    with pytest.raises(ModelError, match="no frame 'nowhere'"):
        base.modified(payload=0.1, frame="nowhere")
    with pytest.raises(ParameterError, match="mass_scale"):
        base.modified(mass_scale=0.0)


def _rk4(model, x, tau, Ts, n):
    """The plant's scheme (mpcarm/simulation/_kernel.py): n RK4 steps over Ts, the torque held."""
    h = Ts / n
    nq = model.nq

    def f(z):
        return np.concatenate([z[nq:], model.forward_dynamics(z[:nq], z[nq:], tau)])

    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def test_closed_loop_with_the_urdf_model_as_the_plant(monkeypatch):
    """paper_demo run twice: with the plant of mpcarm.simulation, then with the URDF model's aba as the plant.

    Each period of the run, from its recorded state and applied torque, the URDF plant lands on the
    next recorded state to round-off; and the closed loops agree to round-off accumulation. (Replaying
    the applied torques open loop would not: the arm under gravity is open-loop unstable and the
    difference grows ~20-fold every 0.5 s, from 1e-16 to 3e-13 at 2 s and 8e-4 at the run's end, 5.7 s.)
    """
    from mpcarm.problem import load_problem
    from mpcarm.simulation import plant as plant_module
    from mpcarm.simulation import simulate

    problem = load_problem(ROOT / "problems" / "paper_demo.toml")
    res = simulate(problem)
    assert res.diverged is None and len(res.tau_applied) > 100
    model = PinocchioModel(paper_arm_urdf(problem.plant_arm()))
    n = problem.simulation.substeps
    X = np.column_stack([res.q, res.qd])
    # the plant keeps the result of 2n RK4 steps (n more give its error estimate)
    one_step = np.array([_rk4(model, X[k], tau, problem.Ts, 2 * n) for k, tau in enumerate(res.tau_applied)])
    assert np.max(np.abs(one_step - X[1:])) < 1e-13

    steps = []

    class URDFPlant(plant_module.Plant):
        def step(self, x, tau):
            steps.append(1)
            fine = _rk4(model, np.asarray(x, dtype=float), tau, self.Ts, 2 * self.substeps)
            coarse = _rk4(model, np.asarray(x, dtype=float), tau, self.Ts, self.substeps)
            return fine, float(np.max(np.abs(fine - coarse)) / 15.0)

    monkeypatch.setattr(plant_module, "Plant", URDFPlant)  # what make_plant builds
    urdf_run = simulate(problem)
    assert len(steps) == len(res.tau_applied)  # the run's plant was the URDF's
    assert urdf_run.diverged is None and urdf_run.q.shape == res.q.shape
    assert np.max(np.abs(urdf_run.q - res.q)) < 1e-9, np.max(np.abs(urdf_run.q - res.q))
    assert np.max(np.abs(urdf_run.qd - res.qd)) < 1e-8
    assert np.max(np.abs(urdf_run.tau_applied - res.tau_applied)) < 1e-6
    np.testing.assert_allclose(urdf_run.integration_error, res.integration_error, rtol=1e-3, atol=1e-15)


# -- PaperArmModel is the Arm ----------------------------------------------------------------
def test_paper_model_is_the_arm_bit_for_bit():
    arm = Arm.default().with_payload(0.2)
    model = PaperArmModel(arm, stroke=STROKE)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(arm.params.q_min, arm.params.q_max)
        qd = rng.uniform(-2.0, 2.0, NJ)
        M, N, g = arm.dynamics(q, qd)
        np.testing.assert_array_equal(model.mass_matrix(q), arm.mass_matrix(q))
        np.testing.assert_array_equal(model.mass_matrix(q), M)
        np.testing.assert_array_equal(model.gravity(q), g)
        np.testing.assert_array_equal(model.coriolis(q, qd), N @ qd)
        np.testing.assert_array_equal(model.nonlinear_effects(q, qd), N @ qd + g)
        np.testing.assert_array_equal(model.nonlinear_effects(q, qd), arm.inverse_dynamics(q, qd, np.zeros(NJ)))
        tau = rng.uniform(-5.0, 5.0, NJ)
        np.testing.assert_array_equal(model.forward_dynamics(q, qd, tau), arm.forward_dynamics(q, qd, tau))
        np.testing.assert_array_equal(model.inverse_dynamics(q, qd, tau), arm.inverse_dynamics(q, qd, tau))
        assert model.potential_energy(q) == arm.energy(q, np.zeros(NJ))
        for f in FRAMES:
            pos, R = model.frame_placement(q, f)
            T = arm.fk(q, f, STROKE)
            np.testing.assert_array_equal(pos, T[:3, 3])
            np.testing.assert_array_equal(R, T[:3, :3])
            np.testing.assert_array_equal(model.frame_transform(q, f), T)
            np.testing.assert_allclose(model.frame_jacobian(q, f)[:3], arm.jacobian(q, f, STROKE)[:3],
                                       rtol=0, atol=1e-15)
    p = arm.params
    assert model.nq == 5 and model.stroke == STROKE
    for got, want in ((model.q_min, p.q_min), (model.q_max, p.q_max), (model.qd_max, p.qd_max),
                      (model.tau_max, p.tau_max)):
        np.testing.assert_array_equal(got, want)
        assert not got.flags.writeable
    assert PaperArmModel().arm.params == ArmParameters.default()
    assert PaperArmModel(ArmParameters.default()).arm.params == ArmParameters.default()


def test_paper_model_angular_rows_match_the_operation_coordinates():
    """The tool's elevation b_y = q4 - q2 - q3 turns about the horizontal axis z1 (normal to the arm's plane)."""
    model = PaperArmModel()
    q = np.array([0.4, -0.3, 0.8, 0.2, -0.6])
    J = model.frame_jacobian(q, "T")
    Jy = model.arm.jacobian(q, "T")
    z1 = model.arm.frames(q)[1, :3, 2]
    np.testing.assert_allclose(z1 @ J[3:], Jy[3], atol=1e-15)  # joints 2-4 about -z1, -z1, +z1
    np.testing.assert_allclose(model.frame_jacobian(q, "E")[:, 3:], 0.0, atol=0)  # E: joints 1-3 only


# -- against finite differences ---------------------------------------------------------------
def _models():
    return {"paper": PaperArmModel(Arm.default().with_payload(0.2), stroke=STROKE),
            "urdf7": PinocchioModel(paper_arm_urdf(extra_wrist_joints=2, stroke=STROKE, payload=0.2))}


MODELS = _models()


def _state(model, seed):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.q_min), model.q_min, -np.pi)
    hi = np.where(np.isfinite(model.q_max), model.q_max, np.pi)
    return rng.uniform(0.9 * lo, 0.9 * hi), rng.uniform(-1.5, 1.5, model.nq)


def _skew_vector(S):
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2.0


@pytest.mark.parametrize("name", list(MODELS))
def test_frame_jacobian_vs_finite_differences(name):
    model = MODELS[name]
    for seed in range(4):
        q, _ = _state(model, seed)
        for f in ("E", "F", "T", "P", "U", "V"):
            J = model.frame_jacobian(q, f)
            assert J.shape == (6, model.nq)
            J_fd = np.empty((6, model.nq))
            for k in range(model.nq):
                dq = np.zeros(model.nq)
                dq[k] = H
                (pp, Rp), (pm, Rm) = model.frame_placement(q + dq, f), model.frame_placement(q - dq, f)
                _, R = model.frame_placement(q, f)
                J_fd[:3, k] = (pp - pm) / (2 * H)
                J_fd[3:, k] = _skew_vector((Rp - Rm) / (2 * H) @ R.T)  # dR/dq R' = [w]x, base frame
            _close(J, J_fd, tol=FD_TOL, what=f"{name} J of {f}")


@pytest.mark.parametrize("name", list(MODELS))
def test_frame_jdot_qd_vs_finite_differences(name):
    model = MODELS[name]
    for seed in range(4):
        q, qd = _state(model, seed)
        for f in ("E", "T", "U"):
            fd = (model.frame_jacobian(q + H * qd, f) @ qd - model.frame_jacobian(q - H * qd, f) @ qd) / (2 * H)
            _close(model.frame_jdot_qd(q, qd, f), fd, tol=FD_TOL, what=f"{name} Jdot qd of {f}")


def _urdf_potential(model, urdf_text, q):
    """V = g0 sum m_i z_i from the URDF's <inertial> entries and the links' placements."""
    total = 0.0
    for link in ET.fromstring(urdf_text).iter("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        mass = float(inertial.find("mass").get("value"))
        com = np.array([float(x) for x in inertial.find("origin").get("xyz").split()])
        pos, R = model.frame_placement(q, link.get("name"))
        total += mass * (pos + R @ com)[2]
    return -model.gravity_vector[2] * total


@pytest.mark.parametrize("k", [1, 2])
def test_extra_wrist_joints(k):
    text = paper_arm_urdf(extra_wrist_joints=k, payload=0.2)
    model = PinocchioModel(text)
    assert model.nq == model.nv == 5 + k
    assert model.joint_names == ("joint1", "joint2", "joint3", "joint4", *(f"wrist{j + 1}" for j in range(k)),
                                 "joint5")
    assert model.name == f"mpcarm_paper_arm_{5 + k}dof"
    assert {"E", "F", "T", "P"} <= set(model.frame_names)
    assert model.q_min.shape == model.qd_max.shape == model.tau_max.shape == (5 + k,)
    assert np.all(np.isfinite(model.q_min)) and np.all(model.tau_max > 0)
    for seed in range(8):
        q, _ = _state(model, seed)
        M = model.mass_matrix(q)
        assert M.shape == (5 + k, 5 + k)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M)[0] > 0.0
        V = _urdf_potential(model, text, q)
        _close(model.potential_energy(q), V, tol=1e-12, what="computePotentialEnergy vs the URDF's masses")
        g_fd = np.empty(model.nq)
        for j in range(model.nq):
            dq = np.zeros(model.nq)
            dq[j] = H
            g_fd[j] = (_urdf_potential(model, text, q + dq) - _urdf_potential(model, text, q - dq)) / (2 * H)
        _close(model.gravity(q), g_fd, tol=FD_TOL, what="g = dV/dq")


def test_pinocchio_dynamics_identities(arm7):
    """M from rnea with unit accelerations; N qd from the Lagrangian; aba and rnea inverse."""
    model = arm7
    n = model.nq
    zero = np.zeros(n)
    for seed in range(6):
        q, qd = _state(model, seed)
        M = model.mass_matrix(q)
        g = model.gravity(q)
        _close(np.column_stack([model.inverse_dynamics(q, zero, e) - g for e in np.eye(n)]), M, what="M by rnea")
        _close(model.inverse_dynamics(q, zero, zero), g, what="g by rnea")
        _close(model.nonlinear_effects(q, qd), model.inverse_dynamics(q, qd, zero), what="nle vs rnea")
        _close(model.coriolis(q, qd) + g, model.nonlinear_effects(q, qd), what="coriolis + g")
        # Lagrange: N qd = dM/dt qd - 1/2 d/dq (qd' M qd)
        Mdot = (model.mass_matrix(q + H * qd) - model.mass_matrix(q - H * qd)) / (2 * H)
        grad = np.empty(n)
        for j in range(n):
            dq = np.zeros(n)
            dq[j] = H
            grad[j] = (qd @ model.mass_matrix(q + dq) @ qd - qd @ model.mass_matrix(q - dq) @ qd) / (2 * H)
        _close(model.coriolis(q, qd), Mdot @ qd - 0.5 * grad, tol=FD_TOL, what="N qd by Lagrange")
        tau = np.random.default_rng(seed).uniform(-2.0, 2.0, n)
        qdd = model.forward_dynamics(q, qd, tau)
        _close(model.inverse_dynamics(q, qd, qdd), tau, tol=1e-11, what="rnea(aba(tau))")
        _close(qdd, np.linalg.solve(M, tau - model.nonlinear_effects(q, qd)), tol=1e-11, what="aba vs M^-1")


@pytest.mark.parametrize("k", [0, 2])
def test_pinocchio_terms_against_rnea(k):
    """terms(q, qd) = (M, C, g): C qd = rnea(q, qd, 0) - g, and Mdot = C + C' (finite differences of M)."""
    model = PinocchioModel(paper_arm_urdf(extra_wrist_joints=k, payload=0.2))
    n = model.nq
    zero = np.zeros(n)
    for seed in range(4):
        q, qd = _state(model, seed)
        M, C, g = model.terms(q, qd)
        assert M.shape == C.shape == (n, n) and g.shape == (n,)
        np.testing.assert_array_equal(M, M.T)
        _close(M, model.mass_matrix(q), what="M")
        g_rnea = model.inverse_dynamics(q, zero, zero)
        _close(g, g_rnea, what="g by rnea")
        _close(C @ qd, model.inverse_dynamics(q, qd, zero) - g_rnea, what="C qd by rnea")
        _close(C @ qd, model.nonlinear_effects(q, qd) - model.gravity(q), what="C qd = nle - g")
        Mdot = (model.mass_matrix(q + H * qd) - model.mass_matrix(q - H * qd)) / (2 * H)
        _close(C + C.T, Mdot, tol=FD_TOL, what="Mdot = C + C'")


def test_paper_model_terms_are_the_arms_and_the_urdfs(pair):
    paper, urdf, qs, qds = pair
    for q, qd in zip(qs[:5], qds[:5], strict=True):
        for got, want in zip(paper.terms(q, qd), paper.arm.terms(q, qd), strict=True):
            np.testing.assert_array_equal(got, want)  # the Arm's arrays, bit for bit
        for got, want, what in zip(urdf.terms(q, qd), paper.terms(q, qd), "MCg", strict=True):
            _close(got, want, what=f"{what} of the URDF vs the paper's")  # the same (Christoffel) C


def test_locked_joints_give_the_sub_blocks_of_the_full_model(arm7):
    """The 7-joint arm with its wrist joints locked at given angles: the rows and columns of the others."""
    locked = {"wrist1": 0.3, "wrist2": -0.5}
    reduced = PinocchioModel(paper_arm_urdf(extra_wrist_joints=2, stroke=STROKE, payload=0.2), locked_joints=locked)
    assert reduced.nq == 5 and reduced.joint_names == ("joint1", "joint2", "joint3", "joint4", "joint5")
    keep = [arm7.joint_names.index(j) for j in reduced.joint_names]
    np.testing.assert_array_equal(reduced.q_max, arm7.q_max[keep])
    for seed in range(5):
        q, qd = _state(reduced, seed)
        qf, qdf = np.zeros(7), np.zeros(7)
        qf[keep], qdf[keep] = q, qd
        qf[[4, 5]] = [0.3, -0.5]
        _close(reduced.mass_matrix(q), arm7.mass_matrix(qf)[np.ix_(keep, keep)], what="M")
        _close(reduced.gravity(q), arm7.gravity(qf)[keep], what="g")
        _close(reduced.nonlinear_effects(q, qd), arm7.nonlinear_effects(qf, qdf)[keep], what="nle")
        for f in ("E", "T", "U"):
            _close(reduced.frame_placement(q, f)[0], arm7.frame_placement(qf, f)[0], what=f)
            _close(reduced.frame_jacobian(q, f), arm7.frame_jacobian(qf, f)[:, keep], what=f"J {f}")


# -- other URDFs and the errors --------------------------------------------------------------
def _link(name):
    return (f'<link name="{name}"><inertial><origin xyz="0.1 0 0" rpy="0 0 0"/><mass value="1"/>'
            '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>')


def _toy(kind, limit='<limit lower="-1" upper="1" velocity="2" effort="3"/>'):
    """Two links: joint j1 of type ``kind`` about y, then a prismatic joint j2 along x."""
    return (f'<robot name="toy"><link name="base"/>{_link("a")}{_link("b")}'
            f'<joint name="j1" type="{kind}"><parent link="base"/><child link="a"/><axis xyz="0 1 0"/>{limit}</joint>'
            '<joint name="j2" type="prismatic"><parent link="a"/><child link="b"/><origin xyz="0.2 0 0"/>'
            '<axis xyz="1 0 0"/><limit lower="-0.1" upper="0.1" velocity="0.5" effort="50"/></joint></robot>')


def test_revolute_and_prismatic_toy():
    model = PinocchioModel(_toy("revolute"))
    assert model.nq == 2 and model.joint_names == ("j1", "j2")
    np.testing.assert_array_equal(model.q_min, [-1.0, -0.1])
    np.testing.assert_array_equal(model.tau_max, [3.0, 50.0])
    q = np.array([0.3, 0.05])
    M = model.mass_matrix(q)
    # link b: a point-like mass 1 kg at 0.3 + q2 m along the rotated x axis, plus its inertia
    r_b = 0.2 + q[1] + 0.1
    assert M[1, 1] == pytest.approx(1.0)
    assert M[0, 0] == pytest.approx(0.02 + 1.0 * 0.1**2 + 0.02 + 1.0 * r_b**2)


def test_continuous_joints_refused_locked_or_read_as_revolute():
    with pytest.raises(ModelError) as info:
        PinocchioModel(_toy("continuous", '<limit velocity="2" effort="3"/>'))
    assert info.value.field == "joint 'j1'" and "continuous" in str(info.value) and "lock it" in str(info.value)
    assert isinstance(info.value, ParameterError) and isinstance(info.value, ValueError)
    locked = PinocchioModel(_toy("continuous"), locked_joints={"j1": 0.4})
    assert locked.joint_names == ("j2",)
    as_revolute = PinocchioModel(_toy("continuous", '<limit velocity="2" effort="3"/>'), continuous="revolute")
    assert as_revolute.nq == 2
    np.testing.assert_array_equal(as_revolute.q_min, [-np.inf, -0.1])
    np.testing.assert_array_equal(as_revolute.q_max, [np.inf, 0.1])
    np.testing.assert_array_equal(as_revolute.qd_max, [2.0, 0.5])
    no_limit = PinocchioModel(_toy("continuous", ""), continuous="revolute")
    np.testing.assert_array_equal(no_limit.tau_max, [np.inf, 50.0])
    # the same mechanics as the revolute version, and the locked model is its sub-block at j1 = 0.4
    q = np.array([0.4, 0.05])
    _close(as_revolute.mass_matrix(q), PinocchioModel(_toy("revolute")).mass_matrix(q))
    _close(locked.gravity(q[1:]), PinocchioModel(_toy("revolute")).gravity(q)[1:])


@pytest.mark.parametrize(("make", "field", "words"), [
    (lambda: PinocchioModel("<robot><link"), "urdf", ("not well-formed XML",)),
    (lambda: PinocchioModel("<sdf/>"), "urdf", ("root element is <sdf>",)),
    (lambda: PinocchioModel('<robot name="r"><link name="a"/><joint name="j" type="revolute"><parent link="a"/>'
                            '<child link="missing"/></joint></robot>'), "urdf", ("not a valid URDF",)),
    (lambda: PinocchioModel("/no/such/arm.urdf"), "urdf", ("no such URDF file", "/no/such/arm.urdf")),
    (lambda: PinocchioModel(42), "urdf", ("int",)),
    (lambda: PinocchioModel(paper_arm_urdf(), locked_joints={"finger": 0.0}), "locked_joints",
     ("'finger'", "joint1")),
    (lambda: PinocchioModel(_toy("floating", "")), "joint 'j1'", ("JointModelFreeFlyer", "revolute and prismatic")),
    (lambda: PinocchioModel(_toy("planar", "")), "joint 'j1'", ("JointModelPlanar",)),
    (lambda: MODELS["urdf7"].frame_jacobian(np.zeros(7), "tool0"), "frame", ("'tool0'", "link5")),
    (lambda: MODELS["paper"].frame_placement(np.zeros(5), "Q"), "frame", ("'Q'", "E, F, T, P, U, V")),
    (lambda: MODELS["paper"].frame_jdot_qd(np.zeros(5), np.zeros(5), "e"), "frame", ("'e'",)),
])
def test_model_errors_name_what_is_wrong(make, field, words):
    with pytest.raises(ModelError) as info:
        make()
    assert info.value.field == field
    for word in words:
        assert word in str(info.value), (word, str(info.value))


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize(("call", "field"), [
    (lambda m: m.mass_matrix(np.zeros(m.nq + 1)), "q"),
    (lambda m: m.gravity([np.nan] * m.nq), "q"),
    (lambda m: m.nonlinear_effects(np.zeros(m.nq), "fast"), "qd"),
    (lambda m: m.forward_dynamics(np.zeros(m.nq), np.zeros(m.nq), [np.inf] * m.nq), "tau"),
    (lambda m: m.inverse_dynamics(np.zeros(m.nq), np.zeros(m.nq), None), "qdd"),
    (lambda m: m.frame_placement(np.zeros((2, m.nq)), "T"), "q"),
    (lambda m: m.frame_jdot_qd(np.zeros(m.nq), np.zeros(3), "T"), "qd"),
])
def test_bad_vectors_raise_parameter_errors(name, call, field):
    with pytest.raises(ParameterError) as info:
        call(MODELS[name])
    assert info.value.field == field


def test_other_bad_arguments():
    with pytest.raises(ParameterError, match="extra_wrist_joints"):
        paper_arm_urdf(extra_wrist_joints=-1)
    with pytest.raises(ParameterError, match="extra_wrist_joints"):
        paper_arm_urdf(extra_wrist_joints=1.5)
    with pytest.raises(ParameterError, match="payload"):
        paper_arm_urdf(payload=-1.0)
    with pytest.raises(ParameterError, match="params"):
        paper_arm_urdf("default")
    with pytest.raises(ParameterError) as info:
        PaperArmModel(stroke=-0.01)
    assert info.value.field == "s"
    with pytest.raises(ParameterError, match="arm"):
        PaperArmModel("arm")
    with pytest.raises(ParameterError, match="continuous"):
        PinocchioModel(paper_arm_urdf(), continuous="wrap")
    with pytest.raises(ParameterError, match="locked_joints"):
        PinocchioModel(paper_arm_urdf(), locked_joints={"joint5": "up"})
    with pytest.raises(ParameterError, match="gravity"):
        PinocchioModel(paper_arm_urdf(), gravity=float("nan"))
    np.testing.assert_array_equal(PinocchioModel(paper_arm_urdf(), gravity=9.81).gravity_vector, [0.0, 0.0, -9.81])
    # overflowing dynamics: the Arm's error, naming the input
    with pytest.raises(ParameterError) as info:
        MODELS["paper"].nonlinear_effects(np.zeros(5), np.full(5, 1e200))
    assert info.value.field == "qd"


# -- the package ------------------------------------------------------------------------------
def test_model_error_is_exported_and_a_parameter_error():
    assert issubclass(ModelError, ParameterError) and issubclass(ModelError, ValueError)
    assert mpcarm.ModelError is ModelError and "ModelError" in mpcarm.__all__


def test_model_layer_imports_only_the_arm():
    """mpcarm/model sits on mpcarm.arm: it imports no controller, QP, solver, reference or simulation."""
    upper = ("mpcarm.control", "mpcarm.qp", "mpcarm.solvers", "mpcarm.simulation", "mpcarm.references",
             "mpcarm.report", "mpcarm.problem", "mpcarm.cli", "mpcarm.arm._kernel")
    bad = []
    for path in sorted((ROOT / "mpcarm" / "model").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.name} imports {n}" for n in names if any(n == u or n.startswith(u + ".") for u in upper)]
        assert "._rb" not in path.read_text() and "._chain" not in path.read_text()
    assert not bad, bad


def test_importing_the_model_layer_does_not_import_pinocchio():
    code = "import sys, mpcarm.model; assert 'pinocchio' not in sys.modules; mpcarm.model.PinocchioModel; " \
           "assert 'pinocchio' in sys.modules"
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
