"""The MuJoCo plant (:class:`mpcarm.simulation.MujocoPlant`) against Pinocchio and physics.

Truth, independent of the code under test:

* MuJoCo's M(q) (``mj_fullM``) and g(q) (``qfrc_bias`` at rest) equal Pinocchio's (CRBA,
  generalized gravity) to round-off at random states within the limits, for the UR5, the Panda
  with its fingers locked, every other arm of ``ROBOTS``, the paper's arm, a payload added by the
  plant, and a hand-written MJCF file against the URDF of the same arm;
* one period under a held torque (zero, and a constant torque within the limits) equals an RK4
  integration of Pinocchio's ``aba`` with the URDF's viscous damping (read by Pinocchio) with a
  thousand small steps, to the integrator's order: the error falls 16-fold per halving of the
  step for MuJoCo's RK4, 2-fold for its Euler, and the plant's own error estimate is that error;
* a torque beyond the limits acts as the limit itself (MuJoCo's clamped motors);
* a MuJoCo model whose joints are not the URDF's is refused, naming the difference.
"""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from robot_support import random_q, rel

from mpcarm import ModelError, ParameterError, SimulationError
from mpcarm.model import PinocchioModel, paper_arm_urdf
from mpcarm.model.robots import ROBOTS, package_dirs, robot_urdf
from mpcarm.model.urdf_edit import add_payload
from mpcarm.simulation import MujocoPlant

mujoco = pytest.importorskip("mujoco")  # an optional dependency (mpcarm imports it only in MujocoPlant)

try:
    robot_urdf("ur5")
    HAVE_ERD = True
except ModelError:
    HAVE_ERD = False
needs_erd = pytest.mark.skipif(not HAVE_ERD, reason="example-robot-data is not installed (mpcarm[robots])")

STATES = 20
TOL = 1e-10


def with_damping(xml: str, damping: float) -> str:
    """The URDF with ``<dynamics damping>`` on every movable joint."""
    root = ET.fromstring(xml)
    for joint in root.findall("joint"):
        if joint.get("type") in ("revolute", "continuous", "prismatic"):
            for old in joint.findall("dynamics"):
                joint.remove(old)
            ET.SubElement(joint, "dynamics", damping=repr(damping), friction="0")
    return ET.tostring(root, encoding="unicode")


def arm(name: str) -> tuple[str, dict[str, float]]:
    """(URDF text, locked joints) of a test arm."""
    if name == "paper":
        return paper_arm_urdf(), {}
    if name == "paper_damped":
        return with_damping(paper_arm_urdf(), 0.01), {}
    return robot_urdf(name).read_text(), dict(ROBOTS[name].locked_joints)


def pair(name: str, Ts: float = 0.01, substeps: int = 10, **kw) -> tuple[PinocchioModel, MujocoPlant]:
    xml, locked = arm(name)
    continuous = ROBOTS[name].continuous if name in ROBOTS else "refuse"
    model = PinocchioModel(xml, locked, continuous=continuous)
    plant = MujocoPlant(xml, Ts, substeps, locked_joints=locked, joint_names=model.joint_names, **kw)
    return model, plant


# -- M and g ----------------------------------------------------------------------------------
ARMS = ["paper"] + (list(ROBOTS) if HAVE_ERD else [])


@pytest.mark.parametrize("name", ARMS)
def test_mass_matrix_and_gravity_equal_pinocchios(name):
    model, plant = pair(name)
    assert plant.nj == model.nq and plant.joint_names == model.joint_names
    assert np.array_equal(plant.tau_max, model.tau_max)
    rng = np.random.default_rng(10)
    for _ in range(STATES):
        q = random_q(model, rng)
        assert rel(plant.mass_matrix(q), model.mass_matrix(q)) < TOL
        assert rel(plant.gravity(q), model.gravity(q)) < TOL
    qd = rng.uniform(-1.0, 1.0, model.nq)
    assert rel(plant.nonlinear_effects(q, qd), model.nonlinear_effects(q, qd)) < TOL


@needs_erd
def test_the_default_joint_order_is_pinocchios():
    xml, locked = arm("panda")
    model = PinocchioModel(xml, locked)
    plant = MujocoPlant(xml, 0.01, locked_joints=locked)
    assert plant.joint_names == model.joint_names
    full = MujocoPlant(xml, 0.01)
    assert full.joint_names == PinocchioModel(xml).joint_names and full.nj == 9


def test_a_permuted_joint_order_permutes_the_terms():
    model = PinocchioModel(paper_arm_urdf())
    order = [4, 0, 3, 1, 2]
    plant = MujocoPlant(paper_arm_urdf(), 0.01, joint_names=[model.joint_names[i] for i in order])
    q = random_q(model, np.random.default_rng(11))
    M, g = model.mass_matrix(q), model.gravity(q)
    assert rel(plant.mass_matrix(q[order]), M[np.ix_(order, order)]) < TOL
    assert rel(plant.gravity(q[order]), g[order]) < TOL


def test_a_payload_of_the_plant_equals_the_arm_written_with_it():
    mass = 1.3
    written = PinocchioModel(paper_arm_urdf(payload=mass))
    plant = MujocoPlant(paper_arm_urdf(payload=0.0), 0.01, payload=mass, payload_frame="P")
    bare = MujocoPlant(paper_arm_urdf(payload=0.0), 0.01)
    rng = np.random.default_rng(12)
    for _ in range(STATES):
        q = random_q(written, rng)
        assert rel(plant.mass_matrix(q), written.mass_matrix(q)) < TOL
        assert rel(plant.gravity(q), written.gravity(q)) < TOL
    assert rel(bare.gravity(q), plant.gravity(q)) > 1e-3  # the payload is there


def test_urdf_inertias_are_kept_as_they_are():
    """MuJoCo adds no armature, fuses no link and computes no inertia from geometry."""
    _, plant = pair("paper")
    m = plant.model
    assert np.all(m.dof_armature == 0.0)
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)}
    links = {link.get("name") for link in ET.fromstring(paper_arm_urdf()).findall("link")}
    assert links <= names  # fusestatic off: every link a body
    assert m.ngeom == 0  # no geometry loaded without contacts
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT


# -- one period against RK4 of Pinocchio's aba --------------------------------------------------
def rk4_reference(model: PinocchioModel, x: np.ndarray, tau: np.ndarray, Ts: float, n: int) -> np.ndarray:
    """``n`` RK4 steps of ``qdd = aba(q, qd, tau - D qd)``, D the URDF's damping as Pinocchio reads it."""
    nj, h, D = model.nq, Ts / n, model.model.damping.copy()

    def f(x):
        q, qd = x[:nj], x[nj:]
        return np.concatenate([qd, model.forward_dynamics(q, qd, tau - D * qd)])

    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def start(model: PinocchioModel, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([random_q(model, rng, margin=0.3), rng.uniform(-0.5, 0.5, model.nq)])


@pytest.mark.parametrize("name,accel", [("paper_damped", 0.0), ("paper_damped", 3.0)]
                         + ([("ur5", 0.0), ("panda", 0.0), ("panda", 3.0)] if HAVE_ERD else []))
def test_a_period_matches_rk4_of_pinocchio_to_fourth_order(name, accel):
    """Zero torque (free fall), or a torque that holds gravity and accelerates each joint by ``accel`` rad/s^2."""
    Ts = 0.05
    model, _ = pair(name)
    x0 = start(model, 13)
    q0 = x0[:model.nq]
    tau = np.zeros(model.nq)
    if accel:
        tau = model.gravity(q0) + model.mass_matrix(q0) @ (accel * np.where(np.arange(model.nq) % 2, 1.0, -1.0))
        assert np.all(np.abs(tau) < model.tau_max)  # within the limits: no saturation here
    truth = rk4_reference(model, x0, tau, Ts, 1000)
    q_end = truth[:model.nq]
    assert np.all((q_end > model.q_min) & (q_end < model.q_max))  # no hard stop reached on the way
    errors, estimates = [], []
    for n in (4, 8):
        _, plant = pair(name, Ts, n)
        assert np.array_equal(plant.damping, model.model.damping)
        x1, estimate = plant.step(x0, tau)
        errors.append(np.max(np.abs(x1 - truth)))
        estimates.append(estimate)
        assert 0.5 < estimate / errors[-1] < 2.0  # the estimate is the error
    assert 10.0 < errors[0] / errors[1] < 25.0  # 2^4 = 16: fourth order
    assert errors[1] < 1e-5


def test_euler_is_first_order_and_its_estimate_holds():
    Ts, name = 0.02, "paper_damped"
    model, _ = pair(name)
    x0 = start(model, 14)
    tau = np.zeros(model.nq)
    truth = rk4_reference(model, x0, tau, Ts, 400)
    errors = []
    for n in (10, 20):
        _, plant = pair(name, Ts, n, integrator="Euler")
        x1, estimate = plant.step(x0, tau)
        errors.append(np.max(np.abs(x1 - truth)))
        assert 0.5 < estimate / errors[-1] < 2.0
    assert 1.6 < errors[0] / errors[1] < 2.5  # first order


def test_step_keeps_the_plant_interface():
    model, plant = pair("paper")
    x0 = start(model, 15)
    x1, err = plant.step(x0, np.zeros(plant.nj))
    assert x1.shape == (2 * plant.nj,) and isinstance(err, float) and math.isfinite(err)
    assert plant.Ts == 0.01 and plant.substeps == 10
    assert plant.model.opt.timestep == pytest.approx(plant.Ts / plant.substeps, rel=1e-15)
    again, err2 = plant.step(x0, np.zeros(plant.nj))
    assert np.array_equal(again, x1) and err2 == err  # from the state given, not from the last one


# -- saturation -----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper"] + (["ur5"] if HAVE_ERD else []))
def test_torque_beyond_the_limits_acts_as_the_limit(name):
    model, plant = pair(name)
    x0 = start(model, 16)
    signs = np.where(np.arange(plant.nj) % 2, 1.0, -1.0)
    big = 3.0 * plant.tau_max * signs
    limit = plant.tau_max * signs
    x_big, e_big = plant.step(x0, big)
    assert np.array_equal(plant.tau_applied, limit)
    x_lim, e_lim = plant.step(x0, limit)
    assert np.array_equal(x_big, x_lim) and e_big == e_lim
    x_free, _ = plant.step(x0, np.zeros(plant.nj))
    assert np.max(np.abs(x_lim - x_free)) > 1e-3  # the torque acts
    within = 0.5 * limit
    plant.step(x0, within)
    assert np.array_equal(plant.tau_applied, within)  # unchanged below the limit


# -- MJCF files and joint mismatches --------------------------------------------------------------
TWO_LINK_URDF = """<robot name="two_link">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.25 0 0" rpy="0 0 0"/><mass value="2"/>
    <inertia ixx="0.01" iyy="0.05" izz="0.05" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.1 0 0.02" rpy="0 0 0"/><mass value="0.5"/>
    <inertia ixx="0.001" iyy="0.002" izz="0.003" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l3"><inertial><origin xyz="0 0.05 0" rpy="0 0 0"/><mass value="0.3"/>
    <inertia ixx="0.0004" iyy="0.0004" izz="0.0002" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.5"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="20" velocity="3"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/><origin xyz="0.5 0 0"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="0.3" effort="50" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0.2 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="5" velocity="3"/></joint>
</robot>"""

TWO_LINK_MJCF = """<mujoco model="two_link">
  <compiler angle="radian"/>
  <worldbody>
    <body name="base">
      <body name="l1" pos="0 0 0.5">
        <joint name="j1" type="hinge" axis="0 1 0" range="-2 2"/>
        <inertial pos="0.25 0 0" mass="2" diaginertia="0.01 0.05 0.05"/>
        <body name="l2" pos="0.5 0 0">
          <joint name="j2" type="slide" axis="1 0 0" range="0 0.3"/>
          <inertial pos="0.1 0 0.02" mass="0.5" diaginertia="0.001 0.002 0.003"/>
          <body name="l3" pos="0.2 0 0">
            <joint name="J3" type="hinge" axis="0 0 1" range="-1 1"/>
            <inertial pos="0 0.05 0" mass="0.3" diaginertia="0.0004 0.0004 0.0002"/>
          </body>
        </body>
      </body>
    </body>
    EXTRA
  </worldbody>
  <actuator><position name="servo" joint="j1" kp="100"/></actuator>
</mujoco>"""


def mjcf_file(tmp_path, *, j3: str = "j3", extra: str = "") -> str:
    path = tmp_path / "two_link.xml"
    path.write_text(TWO_LINK_MJCF.replace('"J3"', f'"{j3}"').replace("EXTRA", extra))
    return str(path)


def test_an_mjcf_of_the_arm_equals_its_urdf(tmp_path):
    model = PinocchioModel(TWO_LINK_URDF)
    from_mjcf = MujocoPlant(TWO_LINK_URDF, 0.02, 5, mjcf=mjcf_file(tmp_path))
    from_urdf = MujocoPlant(TWO_LINK_URDF, 0.02, 5)
    assert from_mjcf.joint_names == model.joint_names == ("j1", "j2", "j3")
    assert from_mjcf.model.nu == 3  # the MJCF's servo replaced by one motor per joint
    assert np.array_equal(from_mjcf.tau_max, [20.0, 50.0, 5.0])
    rng = np.random.default_rng(17)
    for _ in range(STATES):
        q = random_q(model, rng)
        assert rel(from_mjcf.mass_matrix(q), model.mass_matrix(q)) < TOL
        assert rel(from_mjcf.gravity(q), model.gravity(q)) < TOL
    x0 = np.array([0.3, 0.1, -0.2, 0.5, 0.0, 1.0])
    tau = np.array([4.0, -80.0, 1.0])  # j2 saturates
    a, ea = from_mjcf.step(x0, tau)
    b, eb = from_urdf.step(x0, tau)
    assert np.max(np.abs(a - b)) < 1e-12 and abs(ea - eb) < 1e-12


def test_an_mjcf_payload_equals_the_urdf_payload(tmp_path):
    mass, xyz = 0.8, (0.03, 0.0, 0.01)
    want = PinocchioModel(add_payload(TWO_LINK_URDF, "l3", mass, xyz))
    plant = MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=mjcf_file(tmp_path), payload=mass, payload_frame="l3",
                        payload_xyz=xyz)
    q = random_q(want, np.random.default_rng(18))
    assert rel(plant.mass_matrix(q), want.mass_matrix(q)) < TOL
    assert rel(plant.gravity(q), want.gravity(q)) < TOL
    with pytest.raises(ModelError, match="no body 'hand'"):
        MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=mjcf_file(tmp_path), payload=mass, payload_frame="hand")


def test_an_mjcf_whose_joints_are_not_the_urdfs_is_refused(tmp_path):
    with pytest.raises(ModelError) as info:
        MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=mjcf_file(tmp_path, j3="wrist"))
    message = str(info.value)
    assert "do not match" in message and "j3" in message and "wrist" in message
    assert info.value.value == {"missing": ["j3"], "extra": ["wrist"]}
    # a joint the URDF locks is still a joint of the MJCF
    with pytest.raises(ModelError, match="j3"):
        MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=mjcf_file(tmp_path), locked_joints={"j3": 0.1})
    slide = mjcf_file(tmp_path).replace("two_link.xml", "slide.xml")
    with open(slide, "w") as f:
        f.write(TWO_LINK_MJCF.replace('"J3" type="hinge"', '"j3" type="slide"').replace("EXTRA", ""))
    with pytest.raises(ModelError, match=r"another kind: j3 \(slide in MuJoCo, hinge in the URDF\)"):
        MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=slide)
    free = '<body name="ball" pos="1 0 0"><freejoint name="float"/><inertial pos="0 0 0" mass="1" ' \
           'diaginertia="1 1 1"/></body>'
    with pytest.raises(ModelError, match="neither hinge nor slide"):
        MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=mjcf_file(tmp_path, extra=free))
    with pytest.raises(ModelError, match="no such MJCF"):
        MujocoPlant(TWO_LINK_URDF, 0.02, mjcf=tmp_path / "none.xml")


def test_bad_arguments_are_refused():
    xml = TWO_LINK_URDF
    with pytest.raises(ModelError, match="missing: j3"):
        MujocoPlant(xml, 0.01, joint_names=["j1", "j2"])
    with pytest.raises(ModelError, match="j4"):
        MujocoPlant(xml, 0.01, joint_names=["j1", "j2", "j4"])
    with pytest.raises(ParameterError, match="Ts"):
        MujocoPlant(xml, -0.01)
    with pytest.raises(ParameterError, match="substeps"):
        MujocoPlant(xml, 0.01, 0)
    with pytest.raises(ParameterError, match="integrator"):
        MujocoPlant(xml, 0.01, integrator="leapfrog")
    with pytest.raises(ParameterError, match="payload_frame"):
        MujocoPlant(xml, 0.01, payload=1.0)
    with pytest.raises(ModelError, match="'hand'"):
        MujocoPlant(xml, 0.01, payload=1.0, payload_frame="hand")
    with pytest.raises(ModelError, match="no such URDF"):
        MujocoPlant("/nonexistent/arm.urdf", 0.01)
    with pytest.raises(ModelError, match="locked_joints"):
        MujocoPlant(xml, 0.01, locked_joints={"j9": 0.0})
    plant = MujocoPlant(xml, 0.01)
    with pytest.raises(ParameterError, match="x"):
        plant.step(np.zeros(5), np.zeros(3))
    with pytest.raises(ParameterError, match="tau"):
        plant.step(np.zeros(6), [0.0, math.nan, 0.0])


def test_an_inertia_mujoco_refuses_is_a_model_error_not_altered():
    """Pinocchio takes an inertia that breaks the triangle inequality; MuJoCo would have to alter it: refused."""
    bad = TWO_LINK_URDF.replace('ixx="0.001" iyy="0.002" izz="0.003"', 'ixx="0.001" iyy="0.001" izz="0.003"')
    assert PinocchioModel(bad).nq == 3
    with pytest.raises(ModelError, match="A \\+ B >= C"):
        MujocoPlant(bad, 0.01)


def test_a_diverging_state_raises_instead_of_resetting(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory
    plant = MujocoPlant(TWO_LINK_URDF, 0.01)
    with pytest.raises(SimulationError, match="diverged"):
        plant.step(np.array([0.0, 0.1, 0.0, 1e12, 0.0, 0.0]), np.zeros(3))


# -- continuous joints, contacts, imports -------------------------------------------------------
@needs_erd
def test_continuous_joints_have_no_hard_stop():
    _, plant = pair("kinova")
    kinds = {j.get("name"): j.get("type") for j in ET.fromstring(robot_urdf("kinova").read_text()).findall("joint")}
    for name in plant.joint_names:
        jid = mujoco.mj_name2id(plant.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert bool(plant.model.jnt_limited[jid]) == (kinds[name] != "continuous"), name


@needs_erd
def test_contacts_load_the_collision_meshes():
    xml, locked = arm("ur5")
    plant = MujocoPlant(xml, 0.01, locked_joints=locked, contacts=True, package_dirs=package_dirs())
    assert plant.model.ngeom > 0 and plant.model.nmesh > 0
    assert not plant.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    with pytest.raises(ModelError, match="package_dirs"):
        MujocoPlant(xml, 0.01, contacts=True)  # the meshes' package:// names unresolved
    _, off = pair("ur5")
    q = random_q(PinocchioModel(xml), np.random.default_rng(19))
    assert rel(plant.mass_matrix(q), off.mass_matrix(q)) < TOL  # geometry adds no inertia


def test_import_mpcarm_loads_neither_mujoco_nor_pinocchio():
    """``import mpcarm`` and the names of this work load neither; only a MujocoPlant loads MuJoCo."""
    code = ("import sys\n"
            "def loaded(): return sorted(m for m in ('mujoco', 'pinocchio') if m in sys.modules)\n"
            "import mpcarm; print(loaded())\n"
            "import mpcarm.model; from mpcarm.model import ROBOTS, load_robot, urdf_edit; print(loaded())\n"
            "import mpcarm.simulation; from mpcarm.simulation import MujocoPlant; print('mujoco' in sys.modules)\n"
            "MujocoPlant(mpcarm.model.paper_arm_urdf(), 0.01); print('mujoco' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:4] == ["[]", "[]", "False", "True"]


def test_a_closed_loop_on_mujoco_equals_the_loop_on_the_rk4_plant():
    """The paper's arm (no damping) under MPC: MuJoCo's plant and the RK4 plant over aba give the same run."""
    from mpcarm.control import MPC
    from mpcarm.simulation import Plant

    model = PinocchioModel(paper_arm_urdf())
    Ts, N, steps = 0.01, 10, 60
    q0 = np.array([0.2, -0.4, 1.0, 0.3, 0.1])
    w = np.tile(q0 + 0.05, (N, 1))
    runs = []
    for plant in (MujocoPlant(paper_arm_urdf(), Ts, 10, joint_names=model.joint_names), Plant(model, Ts, 10)):
        ctrl = MPC(model, horizon=N, Ts=Ts, solver="qr")
        x = np.concatenate([q0, np.zeros(model.nq)])
        for _ in range(steps):
            tau = np.clip(ctrl.step(x, w).tau, -model.tau_max, model.tau_max)
            x, err = plant.step(x, tau)
            assert err < 1e-8
        runs.append(x)
    assert np.max(np.abs(runs[0][:model.nq] - (q0 + 0.05))) < 0.025  # more than halfway to the target
    assert np.max(np.abs(runs[0] - runs[1])) < 1e-8
