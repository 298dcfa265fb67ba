"""Problem files: one TOML file describes a whole closed-loop run.

The schema is documented in ``docs/problem_files.md``. Every key is checked: an unknown or
missing key, a wrong type or an invalid value raises :class:`mpcarm.ProblemFileError`
naming the dotted key (``mpc.horizon``) and the file.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from mpcarm import _validate
from mpcarm.arm.arm import Arm
from mpcarm.arm.kinematics import POINTS
from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.control.estimation import DISTURBANCES, NOISE_MAX, EstimatorSettings
from mpcarm.control.ltv import PREDICTIONS
from mpcarm.control.settings import GROUPS, SOFT_MODES, LimitSettings, Weights
from mpcarm.control.task_space import Box, Plane, Sphere, TaskConstraint
from mpcarm.control.terminal import TERMINALS
from mpcarm.exceptions import ModelError, MpcarmError, ParameterError, PathError, ProblemFileError
from mpcarm.model.base import RobotModel
from mpcarm.model.description import RobotDescription
from mpcarm.model.urdf_edit import rpy_matrix
from mpcarm.references import (
    DEFAULT_FRACTION,
    TIME_LAWS,
    Arc,
    JointLimits,
    JointPath,
    JointReference,
    Line,
    Path,
    PathLimits,
    PoseArc,
    PoseLine,
    PosePath,
    make_pose_reference,
    make_reference,
)

_MISSING = object()

PLANTS = ("rk4", "mujoco")
"""The simulated arms of ``[simulation] plant``: RK4 over the model's dynamics, or MuJoCo's physics."""


@dataclass(frozen=True)
class SimulationSettings:
    """Plant options.

    Attributes
    ----------
    payload : float
        Payload at P carried by the plant (kg), 0..0.25 in the paper.
    controller_payload : float
        Payload the controller's model assumes (kg).
    mass_scale : float
        Plant link masses and inertias are the model's times this (model mismatch).
    noise_q, noise_qd : float
        Standard deviation of Gaussian measurement noise (rad, rad/s).
    seed : int
        Seed of the noise generator.
    substeps : int
        Integrator substeps per sampling period (RK4's, or MuJoCo's time steps).
    plant : {"rk4", "mujoco"}
        ``"rk4"``: the controller's own model (with the payload and mass mismatch) integrated by
        RK4 (:class:`mpcarm.simulation.Plant`); ``"mujoco"``: MuJoCo's physics of the same URDF,
        or of :attr:`mjcf` (:class:`mpcarm.simulation.MujocoPlant`, URDF arms only).
    mjcf : pathlib.Path or None
        An MJCF model for the MuJoCo plant, in place of the URDF.
    contacts : bool
        Let MuJoCo compute contacts (off by default: the arm moves in free space).
    """

    payload: float = 0.0
    controller_payload: float = 0.0
    mass_scale: float = 1.0
    noise_q: float = 0.0
    noise_qd: float = 0.0
    seed: int = 0
    substeps: int = 4
    plant: str = "rk4"
    mjcf: FsPath | None = None
    contacts: bool = False


@dataclass(frozen=True)
class ReferenceSettings:
    """How the reference is timed (the ``[reference]`` table).

    Attributes
    ----------
    time_law : {"path", "limits"}
        ``"path"``: the path-parameter limits only; ``"limits"``: also the run's joint
        limits (``[limits]``: speeds, torques through the controller's model, accelerations
        ``qdd_max``), see :mod:`mpcarm.references.limit_aware`. Default: ``"limits"`` when
        the file has a ``[limits]`` table, else ``"path"``.
    limit_fraction : float
        Share of each joint limit the ``"limits"`` reference may use, in (0, 1].
    qdd_max : numpy.ndarray or None, shape (nj,)
        Joint acceleration limits of the ``"limits"`` reference (rad/s^2); ``None``: none.
    """

    time_law: str = "path"
    limit_fraction: float = DEFAULT_FRACTION
    qdd_max: np.ndarray | None = None


@dataclass(frozen=True)
class Problem:
    """A closed-loop run: arm, path, references, controller, limits and plant options.

    The arm is the paper's (:attr:`arm`, its parameters; :attr:`robot` None) or a URDF arm
    (:attr:`robot`; :attr:`arm` None). The path is the paper's operation-space :class:`Path`
    for the paper's arm, a pose or joint path (:class:`~mpcarm.references.PosePath`,
    :class:`~mpcarm.references.JointPath`) for a URDF arm.
    """

    name: str
    arm: ArmParameters | None
    path: Any
    path_limits: PathLimits
    Ts: float = 0.01
    horizon: int = 20
    weights: Weights = field(default_factory=Weights)
    solver: str = "qr"
    formulation: str = "auto"
    time_budget: float | None = None
    terminal: str = "auto"
    prediction: str = "frozen"
    estimator: EstimatorSettings | None = field(default_factory=EstimatorSettings)
    limits: LimitSettings = field(default_factory=LimitSettings)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    hold_start: float = 0.2
    hold_end: float = 0.5
    description: str = ""
    source: str | None = None
    reference: ReferenceSettings = field(default_factory=ReferenceSettings)
    robot: RobotDescription | None = None
    constraint_keys: tuple[str, ...] = ()
    """The problem file's key of each task constraint of ``limits.task`` (e.g. ``"constraints.box[0]"``)."""

    # -- the arm -----------------------------------------------------------------------
    @property
    def point(self) -> str:
        """The controlled point: the paper's operating point (E, F, T, P, U, V) or the URDF arm's frame."""
        return self.path.point if self.robot is None else self.robot.frame

    def limit_model(self) -> ArmParameters | RobotModel:
        """What the joint limits left out of ``[limits]`` come from: the paper's parameters or the URDF."""
        return self.arm if self.robot is None else self.robot.base_model

    def controller_model(self) -> Arm | RobotModel:
        """The controller's model: the paper's :class:`Arm` (its payload), or the URDF arm's with its payload."""
        if self.robot is None:
            return Arm(self.controller_arm())
        return self.robot.model(payload=self.simulation.controller_payload)

    def plant_model(self) -> Arm | RobotModel:
        """The simulated arm as a model: the controller's with the plant's payload and mass mismatch."""
        if self.robot is None:
            return Arm(self.plant_arm())
        s = self.simulation
        return self.robot.model(payload=s.payload, mass_scale=s.mass_scale)

    def tool_poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The controlled point's pose along joint angles ``q`` of shape (K, nj).

        The paper's arm: its operation coordinates (K, 5) and None; a URDF arm: its frame's
        positions (K, 3, m) and rotations (K, 3, 3).
        """
        if self.robot is None:
            return Arm(self.arm).operation_coordinates(q, point=self.path.point, s=self.path.s), None
        model = self.robot.base_model
        pos = np.empty((len(q), 3))
        rot = np.empty((len(q), 3, 3))
        for k, qk in enumerate(q):
            pos[k], rot[k] = model.frame_placement(np.ascontiguousarray(qk, dtype=float), self.robot.frame)
        return pos, rot

    def plant_arm(self) -> ArmParameters:
        """Parameters of the simulated arm (payload and mass mismatch applied); the paper's arm only."""
        self._paper_only("plant_arm")
        s = self.simulation
        return self.arm.replace(
            masses=self.arm.masses * s.mass_scale,
            inertias=self.arm.inertias * s.mass_scale,
            payload=s.payload,
        )

    def controller_arm(self) -> ArmParameters:
        """Parameters of the controller's model of the arm; the paper's arm only."""
        self._paper_only("controller_arm")
        return self.arm.replace(payload=self.simulation.controller_payload)

    def _paper_only(self, what: str) -> None:
        if self.robot is not None:
            raise ParameterError("problem", f"{what}() is the paper's arm's parameters; {self.name} is a URDF arm "
                                 "(use controller_model(), plant_model())", self.name)

    def joint_limits(self) -> JointLimits:
        """The joint limits the ``"limits"`` time law keeps: ``[limits]`` resolved, ``limit_fraction``."""
        lim = self.limits.resolved(self.limit_model())
        return JointLimits(qd_max=lim.qd_max, tau_max=lim.tau_max, qdd_max=self.reference.qdd_max,
                           fraction=self.reference.limit_fraction)

    def make_reference(self, arm: Arm | None = None, time_law: str | None = None) -> JointReference:
        """Plan the run's reference with its time law, for the controller's model of the arm.

        Parameters
        ----------
        arm : Arm or RobotModel, optional
            The arm whose dynamics the ``"limits"`` law uses; default the controller's
            model, :meth:`controller_model`.
        time_law : {"path", "limits"}, optional
            Overrides ``self.reference.time_law``.

        Returns
        -------
        JointReference
        """
        arm = self.controller_model() if arm is None else arm
        law = self.reference.time_law if time_law is None else time_law
        if self.robot is not None:
            return make_pose_reference(arm, self.path, self.path_limits, Ts=self.Ts, hold_start=self.hold_start,
                                       hold_end=self.hold_end, time_law=law,
                                       joint_limits=self.joint_limits() if law == "limits" else None)
        return make_reference(arm, self.path, self.path_limits, Ts=self.Ts, hold_start=self.hold_start,
                              hold_end=self.hold_end, time_law=law,
                              joint_limits=self.joint_limits() if law == "limits" else None)


# -- reading ---------------------------------------------------------------------------
class _Table:
    """A TOML table that records which keys were read, to reject unknown ones."""

    def __init__(self, data: Any, key: str, src: str | None, nj: int = NJ) -> None:
        if not isinstance(data, dict):
            raise ProblemFileError(key or "(top level)", f"must be a table, got {type(data).__name__}", src)
        self.data, self.key, self.src, self.used = data, key, src, set()
        self.nj = nj  # the arm's joints: the length of per-joint vectors (set once the arm is read)

    def _k(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, message: str) -> ProblemFileError:
        return ProblemFileError(self._k(name), message, self.src)

    def get(self, name: str, default: Any = _MISSING) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "missing key")
            return default
        return self.data[name]

    def table(self, name: str, required: bool = False) -> _Table:
        return _Table(self.get(name, _MISSING if required else {}), self._k(name), self.src, self.nj)

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        lo: float | None = None,
        hi: float | None = None,
        strict_lo: bool = False,
    ) -> float:
        value = self.get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, f"must be a number, got {value!r}")
        value = float(value)
        if not np.isfinite(value):
            raise self.error(name, f"must be finite, got {value}")
        if lo is not None and (value <= lo if strict_lo else value < lo):
            raise self.error(name, f"must be {'>' if strict_lo else '>='} {lo}, got {value}")
        if hi is not None and value > hi:
            raise self.error(name, f"must be <= {hi}, got {value}")
        return value

    def checked(self, name: str, check: Any, default: Any = _MISSING, **kw: Any) -> Any:
        """``check(dotted key, value, **kw)``, a :mod:`mpcarm._validate` helper.

        Its ParameterError becomes a ProblemFileError naming the key (and the joint) and the file.
        """
        value = self.get(name, default)
        try:
            return check(self._k(name), value, **kw)
        except ParameterError as exc:
            raise ProblemFileError(exc.field, exc.message, self.src) from exc

    def joints(self, name: str, default: Any = _MISSING, **kw: Any) -> np.ndarray | None:
        """A per-joint vector of the arm (nj entries, :func:`mpcarm._validate.joint_vector`); None if absent."""
        if self.get(name, default) is None:
            return None
        return self.checked(name, _validate.joint_vector, default, n=self.nj, **kw)

    def integer(self, name: str, default: Any = _MISSING, lo: int | None = None, hi: int | None = None) -> int:
        value = self.get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"must be an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(name, f"must lie in [{lo}, {hi}], got {value}")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.get(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false, got {value!r}")
        return value

    def string(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None) -> str:
        value = self.get(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {choices}, got {value!r}")
        return value

    def vector(
        self, name: str, size: int, default: Any = _MISSING, scalar_ok: bool = False, positive: bool = False
    ) -> np.ndarray | None:
        value = self.get(name, default)
        if value is None:
            return None
        if scalar_ok and isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * size
        if (
            not isinstance(value, list)
            or len(value) != size
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        ):
            raise self.error(
                name, f"must be a list of {size} numbers{' or one number' if scalar_ok else ''}, got {value!r}"
            )
        arr = np.array(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.error(name, "must be finite")
        if positive and np.any(arr <= 0.0):
            raise self.error(name, f"every entry must be > 0, got {value}")
        return arr

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (known here: {', '.join(sorted(self.used))})")


def _read_robot(t: _Table, base_dir: FsPath | None) -> RobotDescription:
    """The ``[arm]`` table of a URDF arm: ``urdf`` or ``robot``, ``frame``, ``locked_joints``.

    The model is built here, so a URDF that does not parse, a frame or a joint to lock that it
    lacks, or an unknown robot name is an error of the problem file, naming the key.
    """
    from mpcarm.model import robots

    if "file" in t.data:
        raise t.error("file", "is the paper's arm's parameter file; a URDF arm takes urdf or robot, not both")
    if "urdf" in t.data and "robot" in t.data:
        raise t.error("robot", "give either urdf (a file) or robot (a name of example-robot-data), not both")
    spec = None
    if "robot" in t.data:
        name = t.string("robot")
        try:
            spec = robots.robot_spec(name)
            urdf = robots.robot_urdf(name)
        except ModelError as exc:
            raise t.error("robot", exc.message) from exc
        key = "robot"
    else:
        urdf = FsPath(t.string("urdf"))
        if not urdf.is_absolute() and base_dir is not None:
            urdf = base_dir / urdf
        if not urdf.is_file():
            raise t.error("urdf", f"no such URDF file: {urdf}")
        key = "urdf"
    frame = t.string("frame", _MISSING if spec is None else spec.frame)
    raw_locked = t.get("locked_joints", None)
    if raw_locked is None:
        locked = dict(spec.locked_joints) if spec is not None else {}
    else:
        if not isinstance(raw_locked, dict):  # {joint name: value}: the names are the URDF's, not keys of a schema
            raise t.error("locked_joints", f"must be a table of joint names and values, got {raw_locked!r}")
        locked = {}
        for j, v in raw_locked.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise t.error("locked_joints", f"joint {j!r}: the value must be a finite number (rad or m), got {v!r}")
            locked[j] = float(v)
    t.finish()
    robot = RobotDescription(urdf=urdf, frame=frame, locked_joints=locked, robot=spec.name if spec else None,
                             continuous=spec.continuous if spec else "revolute")
    try:
        model = robot.base_model
    except ModelError as exc:
        where = {"locked_joints": "locked_joints"}.get(exc.field, key)
        raise t.error(where, exc.message) from exc
    if frame not in model.frame_names:
        known = ", ".join(f for f in model.frame_names if f not in ("universe", "root_joint"))
        raise t.error("frame", f"{model.name} ({urdf}) has no frame {frame!r}; its frames are: {known}")
    return robot


def _check_joint_limits(limits: LimitSettings, model: RobotModel, t: _Table) -> None:
    """Every enabled limit group has a finite limit on every joint (a URDF may lack some)."""
    lim = limits.resolved(model)
    wanted = {"torque": (("tau_max",), "effort (torque)"), "velocity": (("qd_max",), "velocity"),
              "position": (("q_min", "q_max"), "position")}
    for group, (names, what) in wanted.items():
        if group not in limits.enabled():
            continue
        for name in names:
            values = getattr(lim, name)
            bad = np.flatnonzero(~np.isfinite(values) | ((values <= 0) if name in ("tau_max", "qd_max") else False))
            if len(bad):
                joint = model.joint_names[bad[0]]
                raise t.error(group, f"joint {joint!r} of {model.name} has no {what} limit in its URDF; give "
                              f"limits.{name}, or set limits.{group} = false")


def _read_path_timing(t: _Table) -> tuple[PathLimits, float, float]:
    """A path table's ``[path.limits]`` and its holds; the table is then finished."""
    lim = t.table("limits", required=True)
    limits = PathLimits(
        v_max=lim.number("v_max", lo=0.0, strict_lo=True),
        a_max=lim.number("a_max", lo=0.0, strict_lo=True),
        j_max=lim.number("j_max", lo=0.0, strict_lo=True),
    )
    lim.finish()
    hold_start = t.checked("hold_start", _validate.seconds, 0.2, lo=0.0, hi=60.0)
    hold_end = t.checked("hold_end", _validate.seconds, 0.5, lo=0.0, hi=60.0)
    t.finish()
    return limits, hold_start, hold_end


def _read_path(t: _Table) -> tuple[Path, PathLimits, float, float]:
    point = t.string("point", "T", choices=("F", "T", "P", "U", "V"))
    s = t.number("s", 0.0, lo=0.0)
    start = t.vector("start", 5)
    raw = t.get("segments")
    if not isinstance(raw, list) or not raw:
        raise t.error("segments", "must be a non-empty array of tables [[path.segments]]")
    segments: list[Line | Arc] = []
    for i, item in enumerate(raw):
        seg = _Table(item, f"{t.key}.segments[{i}]", t.src)
        kind = seg.string("type", choices=("line", "arc"))
        to = seg.vector("to", 5)
        segments.append(Line(to=to) if kind == "line" else Arc(via=seg.vector("via", 3), to=to))
        seg.finish()
    limits, hold_start, hold_end = _read_path_timing(t)
    try:
        path = Path(start=start, segments=segments, point=point, s=s)
    except PathError as exc:  # a degenerate segment (an arc through collinear points, ...)
        raise t.error(f"segments[{exc.segment}]", str(exc)) from exc
    except ParameterError as exc:
        raise t.error(exc.field, exc.message) from exc
    return path, limits, hold_start, hold_end


def _read_robot_path(t: _Table, robot: RobotDescription) -> tuple[Any, PathLimits, float, float]:
    """The ``[path]`` of a URDF arm: a pose path of its frame (lines, arcs) or joint waypoints.

    ``start`` is the joint configuration the arm starts in (its frame's pose there starts a pose
    path); each ``[[path.segments]]`` is a ``line`` or an ``arc`` of the frame's position, to
    ``to`` (and through ``via``), with the orientation held, or turned by slerp to ``rpy``
    (roll, pitch, yaw about the base's fixed x, y, z axes, the URDF's convention); or a
    ``joints`` segment to the joint vector ``to``. A path is of one kind or the other.
    """
    from scipy.spatial.transform import Rotation

    model = robot.base_model
    nj = model.nq
    start = t.vector("start", nj)
    raw = t.get("segments")
    if not isinstance(raw, list) or not raw:
        raise t.error("segments", "must be a non-empty array of tables [[path.segments]]")
    pose_segments: list[PoseLine | PoseArc] = []
    waypoints = [start]
    kinds = []
    for i, item in enumerate(raw):
        seg = _Table(item, f"{t.key}.segments[{i}]", t.src, nj)
        kind = seg.string("type", choices=("line", "arc", "joints"))
        if kinds and (kind == "joints") != (kinds[0] == "joints"):
            raise seg.error("type", f"is {kind!r}, but segment 0 is {kinds[0]!r}: a path is pose segments (line, "
                            "arc) or joint segments (joints), not both")
        kinds.append(kind)
        if kind == "joints":
            waypoints.append(seg.vector("to", nj))
        else:
            to = seg.vector("to", 3)
            rpy = seg.vector("rpy", 3, None)
            rot = None if rpy is None else Rotation.from_euler("xyz", rpy).as_matrix()
            pose_segments.append(PoseLine(to=to, rotation=rot) if kind == "line"
                                 else PoseArc(via=seg.vector("via", 3), to=to, rotation=rot))
        seg.finish()
    limits, hold_start, hold_end = _read_path_timing(t)
    outside = np.flatnonzero((start < model.q_min) | (start > model.q_max))
    if len(outside):
        j = outside[0]
        raise t.error("start", f"joint {model.joint_names[j]!r} starts at {start[j]:.6g}, outside its range "
                      f"[{model.q_min[j]:.6g}, {model.q_max[j]:.6g}]")
    try:
        if kinds[0] == "joints":
            path: Any = JointPath(np.array(waypoints), frame=robot.frame)
        else:
            path = PosePath(start, pose_segments, robot.frame, model=model)
    except PathError as exc:  # a degenerate segment (no motion, an arc through collinear points)
        raise t.error(f"segments[{exc.segment}]", str(exc)) from exc
    except ParameterError as exc:
        raise t.error(exc.field, exc.message) from exc
    return path, limits, hold_start, hold_end


def problem_from_dict(data: dict[str, Any], source: str | None = None, base_dir: FsPath | None = None) -> Problem:
    """Build a :class:`Problem` from parsed TOML (see ``docs/problem_files.md``)."""
    top = _Table(data, "", source)
    name = top.string("name")
    description = top.string("description", "")
    arm_t = top.table("arm")
    robot = None
    if "urdf" in arm_t.data or "robot" in arm_t.data:
        arm, robot = None, _read_robot(arm_t, base_dir)
        top.nj = robot.base_model.nq
    else:
        arm_file = arm_t.string("file", "default")
        arm_t.finish()
    if robot is not None:
        pass  # read above
    elif arm_file == "default":
        arm = ArmParameters.default()
    else:
        arm_path = FsPath(arm_file)
        if not arm_path.is_absolute() and base_dir is not None:
            arm_path = base_dir / arm_path
        try:
            arm = ArmParameters.load(arm_path)
        except ParameterError as exc:  # name the arm file once, and the bad parameter in it
            detail = exc.message if exc.field == "file" else f"{arm_path}: {exc}"
            raise ProblemFileError("arm.file", detail, source) from exc
        except MpcarmError as exc:
            raise ProblemFileError("arm.file", f"{arm_path}: {exc}", source) from exc

    if robot is None:
        path, path_limits, hold_start, hold_end = _read_path(top.table("path", required=True))
    else:
        path, path_limits, hold_start, hold_end = _read_robot_path(top.table("path", required=True), robot)
    own = arm if robot is None else robot.base_model  # the limits [limits] leaves out

    mpc = top.table("mpc", required=True)
    Ts = mpc.checked("Ts", _validate.sampling_period, 0.01)
    horizon = mpc.checked("horizon", _validate.horizon, 20)
    solver = mpc.string("solver", "qr")
    formulation = mpc.string("formulation", "auto", choices=("auto", "condensed", "sparse"))
    time_budget = mpc.get("time_budget", None)
    if time_budget is not None:
        time_budget = mpc.checked("time_budget", _validate.seconds, lo=0.0, lo_open=True)
    terminal = mpc.string("terminal", "auto", choices=TERMINALS)
    prediction = mpc.string("prediction", "frozen", choices=PREDICTIONS)
    wt = mpc.table("weights")
    qy = wt.joints("qy", 1.0, positive=True, allow_zero=True)
    qu = wt.joints("qu", 0.01, positive=True)
    wt.finish()
    weights = Weights(qy=qy, qu=qu)
    mpc.finish()

    lt = top.table("limits")
    soft_t = lt.table("soft")
    soft = {g: soft_t.boolean(g, LimitSettings().soft[g]) for g in GROUPS}
    soft_t.finish()
    q_min = lt.joints("q_min", None, scalar_ok=False)
    q_max = lt.joints("q_max", None, scalar_ok=False)
    if q_min is not None or q_max is not None:  # the range against the other end (the arm's if not set)
        try:
            _validate.joint_order("limits.q_min" if q_min is not None else "the arm's q_min",
                                  own.q_min if q_min is None else q_min,
                                  "limits.q_max" if q_max is not None else "the arm's q_max",
                                  own.q_max if q_max is None else q_max, blame="lo" if q_min is not None else "hi")
        except ParameterError as exc:
            raise ProblemFileError(exc.field, exc.message, source) from exc
    try:
        limits = LimitSettings(
            torque=lt.boolean("torque", True),
            velocity=lt.boolean("velocity", True),
            position=lt.boolean("position", True),
            tau_max=lt.joints("tau_max", None, scalar_ok=False, positive=True),
            qd_max=lt.joints("qd_max", None, scalar_ok=False, positive=True),
            q_min=q_min,
            q_max=q_max,
            du_max=lt.joints("du_max", None, positive=True),
            soft=soft,
            soft_l1=lt.number("soft_l1", 10.0, lo=0.0, strict_lo=True),
            soft_l2=lt.number("soft_l2", 0.1, lo=0.0, strict_lo=True),
            margin=lt.number("margin", 0.005, lo=0.0, hi=0.49),
            soft_mode=lt.string("soft_mode", "exact", choices=SOFT_MODES),
        )
        limits.resolved(own)
    except ParameterError as exc:  # not expected after the checks above; named all the same
        raise ProblemFileError(exc.field, exc.message, source) from exc
    if robot is not None:
        _check_joint_limits(limits, robot.base_model, lt)
    lt.finish()
    point = path.point if robot is None else robot.frame
    frames = POINTS if robot is None else robot.base_model.frame_names
    task, keys = _read_constraints(top.table("constraints"), point, frames)
    limits = replace(limits, task=task)

    rt = top.table("reference")
    qdd_max = rt.vector("qdd_max", top.nj, None, scalar_ok=True, positive=True)
    reference = ReferenceSettings(
        time_law=rt.string("time_law", "limits" if "limits" in data else "path", choices=TIME_LAWS),
        limit_fraction=rt.number("limit_fraction", DEFAULT_FRACTION, lo=0.0, hi=1.0, strict_lo=True),
        qdd_max=qdd_max,
    )
    rt.finish()

    et = top.table("estimator")
    disturbance = et.string("disturbance", "input", choices=DISTURBANCES + ("off",))
    est_kw = {name: et.number(name, lo=0.0, strict_lo=True)
              for name in ("noise_q", "noise_qd", "process_x", "process_d", "process_dy")
              if et.get(name, None) is not None}
    if et.get("initial_d", None) is not None:
        est_kw["initial_d"] = et.number("initial_d", lo=0.0)
    for key in ("gate", "release"):  # probabilities in (0, 1] (EstimatorSettings checks the upper end)
        if et.get(key, None) is not None:
            est_kw[key] = et.number(key, lo=0.0, strict_lo=True)
    if et.get("offset_tol", None) is not None:  # m, the materiality test (0: off)
        est_kw["offset_tol"] = et.number("offset_tol", lo=0.0)
    et.finish()

    st = top.table("simulation")
    sim = SimulationSettings(
        payload=st.number("payload", 0.0, lo=0.0, hi=100.0),
        controller_payload=st.number("controller_payload", 0.0, lo=0.0, hi=100.0),
        mass_scale=st.number("mass_scale", 1.0, lo=0.0, hi=10.0, strict_lo=True),
        noise_q=st.number("noise_q", 0.0, lo=0.0),
        noise_qd=st.number("noise_qd", 0.0, lo=0.0),
        seed=st.integer("seed", 0, lo=0),
        substeps=st.integer("substeps", 4, lo=1, hi=1000),
        plant=st.string("plant", "rk4", choices=PLANTS),
        mjcf=_file(st, "mjcf", base_dir),
        contacts=st.boolean("contacts", False),
    )
    if sim.plant == "mujoco" and robot is None:
        raise st.error("plant", "the MuJoCo plant needs a URDF arm ([arm] urdf or robot); the paper's arm is "
                       "simulated by RK4")
    if (sim.mjcf is not None or sim.contacts) and sim.plant != "mujoco":
        raise st.error("mjcf" if sim.mjcf is not None else "contacts", 'applies to plant = "mujoco" only')
    if sim.plant == "mujoco" and sim.mass_scale != 1.0:
        raise st.error("mass_scale", "scales the RK4 plant's masses; the MuJoCo plant's come from its model")
    st.finish()
    estimator = None
    if disturbance != "off":  # on by default; the filter assumes the simulation's noise unless told
        for noise in ("noise_q", "noise_qd"):
            if noise not in est_kw and 0 < getattr(sim, noise) <= NOISE_MAX:
                est_kw[noise] = getattr(sim, noise)
        try:
            estimator = EstimatorSettings(disturbance=disturbance, **est_kw)
        except ParameterError as exc:
            raise ProblemFileError(f"estimator.{exc.field}", exc.message, source) from exc
    top.finish()
    return Problem(
        name=name,
        arm=arm,
        path=path,
        path_limits=path_limits,
        Ts=Ts,
        horizon=horizon,
        weights=weights,
        solver=solver,
        formulation=formulation,
        time_budget=time_budget,
        terminal=terminal,
        prediction=prediction,
        estimator=estimator,
        limits=limits,
        simulation=sim,
        hold_start=hold_start,
        hold_end=hold_end,
        description=description,
        source=source,
        reference=reference,
        robot=robot,
        constraint_keys=keys,
    )


CONSTRAINT_KINDS = ("plane", "sphere", "box")
"""The tables of ``[constraints]``: ``[[constraints.plane]]``, ``[[constraints.sphere]]``, ``[[constraints.box]]``."""


def _read_constraints(ct: _Table, point: str, frames: tuple[str, ...]
                      ) -> tuple[tuple[TaskConstraint, ...], tuple[str, ...]]:
    """The task-space constraints of ``[constraints]`` (docs/problem_files.md) and each one's key.

    ``point`` (the path's point or the URDF arm's frame) is the default frame; ``frames`` those the arm has.
    """
    out: list[TaskConstraint] = []
    keys: list[str] = []
    for kind in CONSTRAINT_KINDS:
        items = ct.get(kind, [])
        if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
            raise ct.error(kind, f"must be an array of tables [[constraints.{kind}]]")
        for i, item in enumerate(items):
            t = _Table(item, ct._k(f"{kind}[{i}]"), ct.src)
            frame = t.string("point", point)
            if frame not in frames:
                raise t.error("point", f"the arm has no frame {frame!r}; its frames are: {', '.join(frames)}")
            common = dict(margin=t.number("margin", 0.0, lo=0.0), soft=t.boolean("soft", False),
                          name=t.string("name", f"{kind} {len(out) + 1}"))
            try:
                if kind == "plane":
                    normal = t.vector("normal", 3)
                    if not np.linalg.norm(normal) > 0:
                        raise t.error("normal", "must not be zero (a direction)")
                    if ("offset" in t.data) == ("through" in t.data):
                        raise t.error("offset", "give the plane's offset (n . p on the plane, n the unit normal) "
                                      "or a point on it, through = [x, y, z] (one of them)")
                    through = t.vector("through", 3, None)
                    c: TaskConstraint = Plane(frame, normal, t.number("offset", 0.0), through, **common)
                elif kind == "sphere":
                    c = Sphere(frame, t.vector("centre", 3), t.number("radius", lo=0.0), **common)
                else:
                    rpy = t.vector("rpy", 3, None)
                    c = Box(frame, t.vector("centre", 3), t.vector("half_extents", 3, positive=True),
                            None if rpy is None else rpy_matrix(rpy), **common)
            except ParameterError as exc:
                raise t.error(exc.field.split(".")[-1], exc.message) from exc
            t.finish()
            if c.name in (o.name for o in out):
                raise t.error("name", f"another constraint is named {c.name!r}; names must be unique")
            out.append(c)
            keys.append(t.key)
    ct.finish()
    return tuple(out), tuple(keys)


def _file(t: _Table, name: str, base_dir: FsPath | None) -> FsPath | None:
    """An optional file name, relative to the problem file; it must exist."""
    value = t.get(name, None)
    if value is None:
        return None
    path = FsPath(t.string(name))
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if not path.is_file():
        raise t.error(name, f"no such file: {path}")
    return path


def load_problem(path: str | FsPath) -> Problem:
    """Read a problem file.

    Raises
    ------
    ProblemFileError
        The file is missing, not TOML, or breaks the schema (the key is named).
    """
    path = FsPath(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ProblemFileError("(file)", "no such problem file", str(path)) from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ProblemFileError("(file)", f"not valid TOML: {exc}", str(path)) from exc
    except OSError as exc:  # a directory, no permission, ...
        raise ProblemFileError("(file)", f"cannot read: {exc.strerror or exc}", str(path)) from exc
    return problem_from_dict(data, source=str(path), base_dir=path.parent)
