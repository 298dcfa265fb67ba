"""Real arms of ``example-robot-data`` (:mod:`mpcarm.model.robots`) and URDF edits (:mod:`mpcarm.model.urdf_edit`).

Truth, independent of the code under test:

* every arm of ``ROBOTS`` loads in :class:`~mpcarm.model.PinocchioModel` with its default frame and
  with position, speed and torque limits on each joint (position limits infinite exactly on the
  joints the URDF calls continuous), and every ``package://`` mesh of its URDF resolves to a file;
* :func:`lock_joints` gives the kinematics (every frame's placement) and the dynamics (M, g) of
  Pinocchio's own ``buildReducedModel`` (``PinocchioModel(locked_joints=...)``) at random states;
* :func:`add_payload`: M and g of the edited URDF are those of the unedited arm plus the point
  mass's ``m J^T J`` and ``m g0 J_z^T``, with J the point's Jacobian computed from the unedited
  model's frame Jacobian; on the paper's arm it equals the URDF written with that payload at P;
* :func:`matrix_rpy` inverts :func:`rpy_matrix` to round-off, at the gimbal lock too;
* :func:`movable_joints` is Pinocchio's order of ``q`` on a branched tree.
"""

from __future__ import annotations

import importlib.metadata
import math
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from robot_support import random_q, rel

from mpcarm import ModelError, ParameterError
from mpcarm.model import PinocchioModel, paper_arm_urdf, robots, urdf_edit
from mpcarm.model.robots import ROBOTS, example_robot_data_dir, load_robot, package_dirs, robot_urdf
from mpcarm.model.urdf_edit import add_payload, lock_joints, matrix_rpy, movable_joints, rpy_matrix, strip_geometry

try:
    importlib.metadata.distribution(robots.DISTRIBUTION)
    HAVE_ERD = True
except importlib.metadata.PackageNotFoundError:
    HAVE_ERD = False
needs_erd = pytest.mark.skipif(not HAVE_ERD, reason="example-robot-data is not installed (mpcarm[robots])")

STATES = 20


# -- the robots -----------------------------------------------------------------------------
@needs_erd
def test_robots_dir_found_from_the_distribution():
    robots_dir = example_robot_data_dir()
    assert robots_dir.name == "robots" and robots_dir.is_dir()
    assert (robots_dir / "ur_description").is_dir() and (robots_dir / "panda_description").is_dir()
    dist = importlib.metadata.distribution(robots.DISTRIBUTION)
    assert str(robots_dir.resolve()).startswith(str(dist.locate_file("").resolve()))


@needs_erd
@pytest.mark.parametrize("name", list(ROBOTS))
def test_each_robot_loads_with_limits_and_its_frame(name):
    spec = ROBOTS[name]
    path = robot_urdf(name)
    assert path.is_file() and path == example_robot_data_dir() / spec.urdf
    model = load_robot(name)
    assert spec.frame in model.frame_names
    assert not set(spec.locked_joints) & set(model.joint_names)
    root = ET.fromstring(path.read_text())
    kinds = {j.get("name"): j.get("type") for j in root.findall("joint")}
    for j, joint in enumerate(model.joint_names):
        continuous = kinds[joint] == "continuous"
        assert continuous == (model.q_min[j] == -math.inf) == (model.q_max[j] == math.inf), joint
        if not continuous:
            assert model.q_min[j] < model.q_max[j], joint
        assert 0.0 < model.qd_max[j] < math.inf, joint
        assert 0.0 < model.tau_max[j] < math.inf, joint
    rng = np.random.default_rng(0)
    q = random_q(model, rng)
    M = model.mass_matrix(q)
    assert np.all(np.linalg.eigvalsh(M) > 0.0)  # every joint drives some inertia
    position, _ = model.frame_placement(q, spec.frame)
    assert np.all(np.isfinite(position))


@needs_erd
def test_panda_fingers_locked_by_default_and_replaced_by_a_mapping():
    default = load_robot("panda")
    assert default.nq == 7
    fingers = ("panda_finger_joint1", "panda_finger_joint2")
    assert not set(fingers) & set(default.joint_names)
    full = load_robot("panda", locked_joints={})
    assert full.nq == 9 and set(fingers) <= set(full.joint_names)
    one = load_robot("panda", locked_joints={"panda_finger_joint1": 0.01})
    assert one.nq == 8 and "panda_finger_joint2" in one.joint_names
    # the default lock is the spec's: the same dynamics as locking at the spec's values by hand
    by_hand = PinocchioModel(robot_urdf("panda"), dict(ROBOTS["panda"].locked_joints))
    q = random_q(default, np.random.default_rng(1))
    assert np.array_equal(default.mass_matrix(q), by_hand.mass_matrix(q))


@needs_erd
@pytest.mark.parametrize("name", list(ROBOTS))
def test_package_dirs_resolve_every_mesh(name):
    text = robot_urdf(name).read_text()
    uris = [e.get("filename") for e in ET.fromstring(text).iter("mesh")]
    assert uris and all(u.startswith("package://") for u in uris), "the URDF names its meshes by package://"
    resolved = ET.fromstring(urdf_edit.resolve_package_uris(text, package_dirs()))
    files = [e.get("filename") for e in resolved.iter("mesh")]
    assert len(files) == len(uris)
    for f in files:
        assert not f.startswith("package:") and pathlib.Path(f).is_file(), f


def test_unknown_robot_names_the_known_ones():
    with pytest.raises(ModelError) as info:
        load_robot("ur6")
    message = str(info.value)
    assert "'ur6'" in message and "\n" not in message
    for name in ROBOTS:
        assert name in message
    assert info.value.field == "robot"
    with pytest.raises(ModelError, match="known robots"):
        robot_urdf(None)  # type: ignore[arg-type]


def test_missing_package_says_how_to_install(monkeypatch):
    """The package's absence cannot be had with it installed: the metadata look-up is made to fail."""
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(robots.importlib.metadata, "distribution", missing)
    with pytest.raises(ModelError, match=r"pip install 'mpcarm\[robots\]'"):
        example_robot_data_dir()
    with pytest.raises(ModelError, match="not installed"):
        load_robot("ur5")


def test_robot_specs_are_read_only():
    spec = ROBOTS["panda"]
    with pytest.raises(TypeError):
        spec.locked_joints["panda_finger_joint1"] = 0.0  # type: ignore[index]
    with pytest.raises(TypeError):
        ROBOTS["x"] = spec  # type: ignore[index]


# -- lock_joints ----------------------------------------------------------------------------
def _placements(model: PinocchioModel, q: np.ndarray) -> dict[str, np.ndarray]:
    return {f: model.frame_transform(q, f) for f in model.frame_names if f != "universe"}


def _lock_cases():
    cases = [("paper arm, roll joint", paper_arm_urdf(), {"joint5": 0.7}),
             ("paper arm, two joints", paper_arm_urdf(), {"joint2": -0.4, "joint4": 1.1})]
    if HAVE_ERD:
        cases += [
            ("panda, fingers (one unaligned prismatic)", robot_urdf("panda").read_text(),
             {"panda_finger_joint1": 0.013, "panda_finger_joint2": 0.031}),
            ("panda, fingers and joint 4", robot_urdf("panda").read_text(),
             {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02, "panda_joint4": -1.3}),
            ("ur5, wrist 3", robot_urdf("ur5").read_text(), {"wrist_3_joint": 2.2, "shoulder_lift_joint": -0.6}),
            ("kinova, a continuous joint", robot_urdf("kinova").read_text(), {"j2s6s200_joint_4": -2.5}),
        ]
    return cases


@pytest.mark.parametrize("label,xml,locked", _lock_cases(), ids=[c[0] for c in _lock_cases()])
def test_lock_joints_equals_pinocchio_reduced_model(label, xml, locked):
    reduced = PinocchioModel(xml, locked, continuous="revolute")
    edited_xml = lock_joints(xml, locked)
    edited = PinocchioModel(edited_xml, continuous="revolute")
    assert edited.joint_names == reduced.joint_names
    assert set(reduced.frame_names) <= set(edited.frame_names)
    kinds = {j.get("name"): j.get("type") for j in ET.fromstring(edited_xml).findall("joint")}
    assert all(kinds[name] == "fixed" for name in locked)
    rng = np.random.default_rng(2)
    for _ in range(STATES):
        q = random_q(reduced, rng)
        assert rel(edited.mass_matrix(q), reduced.mass_matrix(q)) < 1e-12
        assert rel(edited.gravity(q), reduced.gravity(q)) < 1e-12
        want = _placements(reduced, q)
        got = _placements(edited, q)
        for frame, T in want.items():
            assert np.allclose(got[frame], T, rtol=0.0, atol=1e-13), frame


def test_lock_joints_errors():
    xml = paper_arm_urdf()
    with pytest.raises(ModelError) as info:
        lock_joints(xml, {"joint9": 0.0})
    assert "joint9" in str(info.value) and "joint1" in str(info.value) and info.value.field == "locked_joints"
    fixed = next(j.get("name") for j in ET.fromstring(xml).findall("joint") if j.get("type") == "fixed")
    with pytest.raises(ModelError, match="fixed"):
        lock_joints(xml, {fixed: 0.0})
    with pytest.raises(ParameterError, match="joint1"):
        lock_joints(xml, {"joint1": math.nan})
    with pytest.raises(ModelError, match="well-formed"):
        lock_joints("<robot><link></robot>", {})
    with pytest.raises(ModelError, match="not <robot>"):
        strip_geometry("<mujoco/>")


def test_rpy_round_trip_at_any_pitch():
    rng = np.random.default_rng(3)
    angles = list(rng.uniform(-math.pi, math.pi, (200, 3)))
    for pitch in (math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-9, -math.pi / 2 + 1e-13):
        angles += [np.array([r, pitch, y]) for r, y in rng.uniform(-math.pi, math.pi, (20, 2))]
    for rpy in angles:
        R = rpy_matrix(rpy)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-15)
        back = rpy_matrix(matrix_rpy(R))
        assert np.max(np.abs(back - R)) < 4e-16, rpy


# -- add_payload ----------------------------------------------------------------------------
def _point_jacobian(model: PinocchioModel, q: np.ndarray, frame: str, xyz: np.ndarray) -> np.ndarray:
    """The linear Jacobian (3, nq) of the point ``xyz`` fixed in ``frame``, from the frame's own Jacobian."""
    _, R = model.frame_placement(q, frame)
    J = model.frame_jacobian(q, frame)
    r = R @ xyz
    skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    return J[:3] - skew @ J[3:]


def _payload_cases():
    cases = [("paper arm at link5", paper_arm_urdf(payload=0.0), "link5", 1.7, (0.05, -0.02, 0.11))]
    if HAVE_ERD:
        cases += [("ur5 at tool0", robot_urdf("ur5").read_text(), "tool0", 3.0, (0.0, 0.03, 0.08)),
                  ("panda at its TCP", lock_joints(robot_urdf("panda").read_text(), ROBOTS["panda"].locked_joints),
                   "panda_hand_tcp", 0.9, (0.0, 0.0, 0.0))]
    return cases


@pytest.mark.parametrize("label,xml,link,mass,xyz", _payload_cases(), ids=[c[0] for c in _payload_cases()])
def test_add_payload_adds_a_point_mass(label, xml, link, mass, xyz):
    bare = PinocchioModel(xml)
    loaded = PinocchioModel(add_payload(xml, link, mass, xyz))
    assert loaded.joint_names == bare.joint_names
    g0 = -bare.gravity_vector[2]
    rng = np.random.default_rng(4)
    for _ in range(STATES):
        q = random_q(bare, rng)
        Jp = _point_jacobian(bare, q, link, np.asarray(xyz, dtype=float))
        assert rel(loaded.mass_matrix(q), bare.mass_matrix(q) + mass * Jp.T @ Jp) < 1e-12
        assert rel(loaded.gravity(q), bare.gravity(q) + mass * g0 * Jp[2]) < 1e-12


def test_add_payload_equals_the_paper_arm_written_with_it():
    mass = 1.3
    written = PinocchioModel(paper_arm_urdf(payload=mass))
    edited = PinocchioModel(add_payload(paper_arm_urdf(payload=0.0), "P", mass))
    rng = np.random.default_rng(5)
    for _ in range(STATES):
        q = random_q(written, rng)
        assert rel(edited.mass_matrix(q), written.mass_matrix(q)) < 1e-12
        assert rel(edited.gravity(q), written.gravity(q)) < 1e-12


def test_add_payload_names_and_errors():
    xml = paper_arm_urdf(payload=0.0)
    once = add_payload(xml, "link5", 1.0)
    twice = add_payload(once, "link5", 1.0)
    links = [link.get("name") for link in ET.fromstring(twice).findall("link")]
    assert "link5_payload" in links and "link5_payload_2" in links
    by_joint = PinocchioModel(add_payload(xml, "joint5", 1.0))  # a joint: its child link, link5
    by_link = PinocchioModel(once)
    q = np.full(5, 0.3)
    assert rel(by_joint.gravity(q), by_link.gravity(q)) < 1e-14
    with pytest.raises(ModelError) as info:
        add_payload(xml, "hand", 1.0)
    assert "'hand'" in str(info.value) and "link5" in str(info.value) and info.value.field == "payload_frame"
    with pytest.raises(ParameterError, match="payload"):
        add_payload(xml, "link5", -1.0)
    with pytest.raises(ParameterError, match="xyz"):
        add_payload(xml, "link5", 1.0, (0.0, 1.0))
    with pytest.raises(ModelError, match="taken"):
        add_payload(xml, "link5", 1.0, name="link4")


# -- strip_geometry, movable_joints ----------------------------------------------------------
@needs_erd
def test_strip_geometry_keeps_the_dynamics():
    xml = robot_urdf("panda").read_text()
    stripped = strip_geometry(xml)
    root = ET.fromstring(stripped)
    assert not any(link.find(t) is not None for link in root.iter("link") for t in ("visual", "collision"))
    assert "package://" not in stripped
    a, b = PinocchioModel(xml), PinocchioModel(stripped)
    q = random_q(a, np.random.default_rng(6))
    assert np.array_equal(a.mass_matrix(q), b.mass_matrix(q)) and np.array_equal(a.gravity(q), b.gravity(q))


def test_movable_joints_in_pinocchios_order_on_a_tree():
    def link(n):
        return (f'<link name="{n}"><inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" '
                'iyz="0"/></inertial></link>')

    def joint(n, parent, child, kind="revolute"):
        return (f'<joint name="{n}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>')

    # siblings in the document in the reverse of their names' order, a fixed joint in between
    xml = ("<robot name='tree'>" + "".join(link(n) for n in ("b", "a1", "a2", "c1", "c2", "d", "e"))
           + joint("zz", "b", "a1") + joint("yy", "a1", "a2") + joint("aa", "b", "c1") + joint("mm", "c1", "c2")
           + joint("bb", "c1", "d") + joint("fix", "d", "e", "fixed") + "</robot>")
    assert movable_joints(xml) == PinocchioModel(xml).joint_names == ("aa", "bb", "mm", "zz", "yy")
    with pytest.raises(ModelError, match="one tree"):
        movable_joints("<robot name='two'>" + link("a") + link("b") + "</robot>")
