"""Reference paths and their joint references (issue: path references).

* :mod:`mpcarm.references.path` -- lines and arcs in operation space at an operating
  point (:class:`Line`, :class:`Arc`, :class:`Path`).
* :mod:`mpcarm.references.timing` -- the time law: one rest-to-rest Ruckig profile of the
  path parameter per segment, smoothed by a moving average so that the jerk is
  continuous (:class:`PathLimits`, :func:`default_smoothing`).
* :mod:`mpcarm.references.joint_reference` -- validation of the whole path and the
  mapping to joint references by the analytic inverse kinematics
  (:func:`make_reference`, :class:`JointReference`).
* :mod:`mpcarm.references.limit_aware` -- the limit-aware time law: TOPP-RA within the
  joint speed, torque and acceleration limits, made jerk-limited by two moving averages
  and verified (:class:`JointLimits`, ``time_law="limits"`` of :func:`make_reference`).

Any arm (a :class:`mpcarm.model.RobotModel`):

* :mod:`mpcarm.references.pose_path` -- pose paths of a frame, lines and arcs of the position
  with the orientation held or slerped (:class:`PosePath`, :class:`PoseLine`, :class:`PoseArc`,
  :class:`Pose`), and joint-space waypoints (:class:`JointPath`).
* :mod:`mpcarm.references.diff_ik` -- the differential IK along a pose path, with pink, refined
  to the exact pose (:class:`DiffIK`).
* :mod:`mpcarm.references.general` -- the joint reference of either, timed by the same law
  (:func:`make_pose_reference`).

Examples
--------
>>> from mpcarm import Arm
>>> from mpcarm.references import PathLimits, make_reference, paper_demo_path
>>> ref = make_reference(Arm.default(), paper_demo_path(), PathLimits(0.08, 0.3, 3.0),
...                      Ts=0.01, hold_start=0.2, hold_end=0.5)
>>> ref.window(0, 10).shape
(10, 5)
>>> ref.smoothing  # default moving-average width (s)
0.1
"""

from mpcarm.references.diff_ik import DiffIK, SegmentIK
from mpcarm.references.general import make_pose_reference
from mpcarm.references.joint_reference import (
    JointReference,
    SegmentSamples,
    check_path,
    make_reference,
)
from mpcarm.references.limit_aware import (
    DEFAULT_FRACTION,
    TIME_LAWS,
    JointLimits,
    LimitAwareProfile,
    LimitUsage,
    MarginNote,
    reduced_fraction,
    segment_usage,
)
from mpcarm.references.path import Arc, Line, Path, SegmentGeometry, paper_demo_path
from mpcarm.references.pose_path import (
    JointPath,
    JointSegmentGeometry,
    Pose,
    PoseArc,
    PoseLine,
    PosePath,
    PoseSegmentGeometry,
)
from mpcarm.references.timing import (
    PathLimits,
    SegmentProfile,
    default_smoothing,
    paper_demo_limits,
    plan_segment,
)

__all__ = [
    "DEFAULT_FRACTION",
    "TIME_LAWS",
    "Arc",
    "DiffIK",
    "JointLimits",
    "JointPath",
    "JointReference",
    "JointSegmentGeometry",
    "LimitAwareProfile",
    "LimitUsage",
    "Line",
    "MarginNote",
    "Path",
    "PathLimits",
    "Pose",
    "PoseArc",
    "PoseLine",
    "PosePath",
    "PoseSegmentGeometry",
    "SegmentGeometry",
    "SegmentIK",
    "SegmentProfile",
    "SegmentSamples",
    "check_path",
    "default_smoothing",
    "make_pose_reference",
    "make_reference",
    "paper_demo_limits",
    "paper_demo_path",
    "plan_segment",
    "reduced_fraction",
    "segment_usage",
]
