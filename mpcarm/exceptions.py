"""Exceptions of mpcarm.

Every error the package raises derives from :class:`MpcarmError` and also from the
built-in exception it refines (``ParameterError`` is a ``ValueError``), so callers may
catch either. Each exception carries its context as attributes, so a caller can act on
it rather than parse the message.
"""

from __future__ import annotations

from typing import Any


class MpcarmError(Exception):
    """Base class of every error raised by mpcarm.

    Attributes
    ----------
    problem_file : str or None
        The problem file whose content caused the error (its path or its unknown solver), when
        the error was raised by running one; ``str()`` then starts ``"<file>: <key>: "`` like a
        :class:`ProblemFileError`. Set by :meth:`in_problem`.
    problem_key : str or None
        The dotted key of that file, e.g. ``"path.segments[1]"`` or ``"mpc.solver"``.
    """

    problem_file: str | None = None
    problem_key: str | None = None

    def in_problem(self, path: str | None, key: str) -> MpcarmError:
        """Record that the error comes from ``key`` of the problem file ``path`` (no-op if ``None``).

        Returns
        -------
        MpcarmError
            ``self``, to be re-raised.
        """
        if path is not None:
            self.problem_file, self.problem_key = path, key
        return self

    def __str__(self) -> str:
        text = super().__str__()
        return text if self.problem_file is None else f"{self.problem_file}: {self.problem_key}: {text}"


class ParameterError(MpcarmError, ValueError):
    """An arm parameter (or another numeric input) is missing, malformed or out of range.

    Attributes
    ----------
    field : str
        Name of the offending field, e.g. ``"masses"`` or ``"inertias[2]"``.
    value : Any
        The value that was given (may be ``None`` when the field is missing).
    message : str
        What is wrong, without the field (the string of the error is ``"field: message"``).
    """

    def __init__(self, field: str, message: str, value: Any = None) -> None:
        self.field = field
        self.value = value
        self.message = message
        super().__init__(f"{field}: {message}")


class ModelError(ParameterError):
    """A robot model cannot be built or asked what it was asked (:mod:`mpcarm.model`).

    A URDF that does not parse, a joint the model layer does not support (only revolute and
    prismatic joints, ``nq == nv``; a continuous joint must be locked or read as revolute), a joint
    to lock or a frame that the model does not have. A :class:`ParameterError`, so a ``ValueError``.

    Attributes
    ----------
    field : str
        What is wrong, e.g. ``"urdf"``, ``"frame"``, ``"locked_joints"`` or ``"joint 'finger'"``.
    value : Any
        The offending name or value.
    message : str
        What is wrong, without the field; names the robot and, for a missing name, the names known.
    """


class ProblemFileError(MpcarmError, ValueError):
    """A problem file is invalid.

    Attributes
    ----------
    key : str
        Dotted key of the offending entry, e.g. ``"mpc.horizon"``.
    path : str or None
        The file, when the problem was read from one.
    """

    def __init__(self, key: str, message: str, path: str | None = None) -> None:
        self.key = key
        self.path = path
        where = f"{path}: " if path else ""
        super().__init__(f"{where}{key}: {message}")


class UnreachableError(MpcarmError, ValueError):
    """An operation-space target has no inverse-kinematics solution.

    Attributes
    ----------
    target : numpy.ndarray
        The target ``[x, y, z, b_y, c_x]`` (m, m, m, rad, rad) that failed.
    reason : str
        Why: ``"outside reach"``, ``"joint range"``, ``"too close to the base axis"``.
    point : str
        Operating point the target refers to.
    joint : int or None
        For ``reason == "joint range"``: the 1-based joint that left its range.
    index : tuple or None
        For a batch: the index of the first failing target.
    """

    def __init__(
        self,
        target: Any,
        reason: str,
        detail: str,
        *,
        point: str = "",
        joint: int | None = None,
        index: tuple[int, ...] | None = None,
    ) -> None:
        self.target = target
        self.reason = reason
        self.point = point
        self.joint = joint
        self.index = index
        at = f" at batch index {index}" if index is not None and index != () else ""
        super().__init__(f"target {target} at point {point}{at} is unreachable ({reason}): {detail}")


class PathError(MpcarmError, ValueError):
    """A reference path leaves the workspace or the joint ranges, or is malformed.

    Attributes
    ----------
    segment : int
        0-based index of the offending segment.
    s : float or None
        Path parameter (m from the segment start) where it fails.
    target : numpy.ndarray or None
        The operation-space sample ``[x, y, z, b_y, c_x]`` that failed.
    reason : str
        Short reason, e.g. ``"outside reach"`` or ``"joint range"``.
    joint : int or None
        The 1-based joint that makes the segment infeasible, where one does (the
        limit-aware time law: ``reason`` ``"joint speed"``, ``"torque"`` or ``"limits"``).
    """

    def __init__(
        self,
        segment: int,
        message: str,
        *,
        s: float | None = None,
        target: Any = None,
        reason: str = "",
        joint: int | None = None,
    ) -> None:
        self.segment = segment
        self.s = s
        self.target = target
        self.reason = reason
        self.joint = joint
        at = f" at s = {s:.6g} m" if s is not None else ""
        super().__init__(f"path segment {segment}{at}: {message}")


class SolverNotFound(MpcarmError, LookupError):
    """The requested solver backend is unknown or not installed.

    Attributes
    ----------
    solver : str
        The name that was asked for.
    available : list of str
        The backends that are installed.
    import_error : str
        Why the backend of that name failed to load (``"ModuleNotFoundError: ..."``), when it is
        installed (a plug-in, or a package that is present but broken); else ``""``.
    """

    def __init__(self, solver: str, available: list[str], hint: str = "", import_error: str = "") -> None:
        self.solver = solver
        self.available = list(available)
        self.import_error = import_error
        extra = f" {hint}" if hint else ""
        what = f"failed to load ({import_error})" if import_error else "is not available"
        super().__init__(f"solver {solver!r} {what}; installed backends: {', '.join(self.available)}.{extra}")


class SolverError(MpcarmError, RuntimeError):
    """A QP solve failed and strict mode was asked for (otherwise the step falls back).

    Attributes
    ----------
    solver : str
        Backend name.
    status : str
        The backend's status, or ``"exception"``, ``"non_finite"``, ``"time_budget"``,
        ``"kkt"``.
    step : int or None
        Controller step index.
    """

    def __init__(self, solver: str, status: str, detail: str = "", step: int | None = None) -> None:
        self.solver = solver
        self.status = status
        self.step = step
        at = f" at step {step}" if step is not None else ""
        super().__init__(f"solver {solver!r} failed{at}: {status}" + (f" ({detail})" if detail else ""))


class SimulationError(MpcarmError, FloatingPointError):
    """A closed-loop run diverged before it produced a single usable step.

    A run that diverges later stops cleanly instead and reports ``summary()["diverged"]``
    (:mod:`mpcarm.simulation.divergence`); only a divergence at the very first step, with nothing
    to keep, raises this.
    """


class InfeasibleError(SolverError, ValueError):
    """The QP of a step (or a problem) is infeasible, and strict mode was asked for.

    A backend reported ``primal_infeasible`` (no input sequence meets the hard limits) or
    ``dual_infeasible`` (the criterion is unbounded). Without ``strict`` the step falls back
    instead. Soften the limit groups (``limits.soft``), widen the limits, or slow the path.
    It is a :class:`SolverError` (so a ``RuntimeError``) and also a ``ValueError``.

    Attributes
    ----------
    solver : str
        Backend name.
    status : str
        ``"primal_infeasible"`` or ``"dual_infeasible"``.
    step : int or None
        Controller step index.
    """


class MpcarmWarning(UserWarning):
    """Base class of the warnings mpcarm issues: the work goes on, but something is worth knowing.

    The command line (:mod:`mpcarm.cli`) prints each as one line ``warning: <message>``.
    """


class FormulationWarning(MpcarmWarning):
    """A backend was asked for a QP formulation on which its solver is known to fail often.

    Issued by :class:`mpcarm.control.mpc.MPC` when ``formulation`` overrides the backend's
    preference with one listed in its ``poor_formulations`` (measured in docs/constrained.md):
    the run goes on, but many steps will fall back.
    """


class PlannerWarning(MpcarmWarning):
    """The limit-aware time law planned a segment with less than the planning margin of a joint.

    Issued by :func:`mpcarm.references.make_reference` (``time_law="limits"``), once per segment and
    joint, when the gravity torque of a joint on a segment leaves less than ``1 - fraction`` of its
    ``tau_max`` (or when no timing fits within ``fraction tau_max``), but the arm can still follow
    the segment within ``tau_max`` itself. The segment is planned at the margin that is left; the
    message names the segment, the joint and that margin, and the reference keeps the details in
    ``JointReference.planner_notes`` (:class:`mpcarm.references.MarginNote`).
    """


class NoSolverProfile(SolverNotFound):
    """No solver profile (:mod:`mpcarm.solvers.profiles`) matches a backend name.

    A :class:`SolverNotFound`, so a ``LookupError``.

    Attributes
    ----------
    solver : str
        The name that was asked for.
    reason : str
        What did not match.
    available : list of str
        The solvers that have a profile.
    """

    def __init__(self, solver: str, reason: str, known: list[str]) -> None:
        self.solver = solver
        self.reason = reason
        self.available = list(known)
        Exception.__init__(
            self,
            f"no solver profile for {solver!r}: {reason}; names are '<solver>' (native), 'qpsolvers:<solver>', "
            f"'cvxpy:<SOLVER>' or 'cvxpy', for the solvers {', '.join(self.available)} (mpcarm/solvers/profiles.py)",
        )
