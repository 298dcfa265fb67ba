"""State and disturbance estimation: a Kalman filter on the linear-like model.

The controller of :mod:`mpcarm.control.mpc` plans on the linear-like model (13)-(16) of the
nominal arm. A payload it does not know about, a mass mismatch or a friction torque make the
real arm accelerate differently from ``u``, and the plan then leaves a steady offset. The
remedy of offset-free MPC (Pannocchia & Rawlings, "Disturbance models for offset-free
model-predictive control", AIChE J. 49, 2003; Maeder, Borrelli & Morari, "Linear offset-free
model predictive control", Automatica 45, 2009) is to estimate a constant disturbance with the
state and let the plan compensate it. :class:`KalmanEstimator` estimates, from the measurement
``y = [q, qd] + noise`` (rad, rad/s), the state ``x = [q, qd]`` (nx,), ``nx = 2 nj`` for ``nj`` joints, and one of

* ``disturbance="input"`` (default): a constant input disturbance ``d`` (nj,) in rad/s^2 that
  **adds to u**, ``x+ = A x + B (u + d)``, ``d+ = d``, ``y = x``. A torque the model misses,
  ``tau_dist``, is the disturbance ``d = M^-1 tau_dist``; the unknown payload's gravity gives
  ``d = M^-1 (g_model - g_true)`` at rest (``tau = M u + g``, ``M qdd + N qd + g = tau``).
* ``disturbance="output"``: a constant offset ``d_y`` (nj,) in rad of the measured joint angles,
  ``y = [q + d_y, qd]``, ``d_y+ = d_y``, ``x+ = A x + B u``.
* ``disturbance="none"``: the state alone (``d_hat`` is zero).

``A = [[I, Phi1], [0, E]]`` and ``B = [[Phi2], [Phi1]]`` are the step's exact zero-order-hold
model (16) at ``Ts`` (:func:`step_model`), the model noise is white (``process_x`` on every state,
``process_d`` on the random walk of ``d``, ``process_dy`` on that of ``d_y``, all per step) and so
is the measurement noise (``noise_q``, ``noise_qd``).

**The model's step.** Model (16) holds the ``M``, ``N`` and ``g`` of the step's start over the
whole step, while the arm moves under the held torque ``tau_k``; the controller's own model of
the arm then accelerates by ``f(x) = M(q)^-1 (tau_k - g(q)) - K(x) qd`` (``K = M^-1 N``), not by
the frozen ``u_k - K_k qd``. A filter that predicts with the frozen model reads that difference,
which grows with the speed of the motion, as a disturbance, and the plan then compensates an
error of its own discretisation (with the nominal arm, too). So the controller's path
(:meth:`KalmanEstimator.correct_step` with ``K``, after :meth:`KalmanEstimator.predict_applied`)
corrects each prediction for it: the difference is zero at the step's start and
``da = f(x_{k+1}) - (u_k - K_k qd_{k+1})`` at its end, where the new step's ``M``, ``g`` and ``K``
(the controller evaluates them at the measured state anyway) give ``f``; taken linear over the
step, it adds ``Ts da / 2`` to the predicted speeds and ``Ts^2 da / 6`` to the angles. The
prediction is then the controller's model of the arm to second order in ``Ts`` (a trapezoidal
step), and ``d`` is what that model misses, ``d = M^-1 tau_dist``, during the motion as at rest:
with the nominal arm it stays at the size of the second-order remainder. The plan keeps
model (16) (the paper's), so the compensation is only of the disturbance. The public
:meth:`KalmanEstimator.correct` and :meth:`KalmanEstimator.predict` take the step model alone
and predict with it.

**The start** (``disturbance="input"``). A steady-state filter started at ``d = 0`` is tuned for
a disturbance that changes by ``process_d`` per step, and takes many steps to reach one that is
there from the first sample: the unknown payload pulls the arm from the start, while the
estimate converges, and the state estimate, which follows the model, lags the measured sag. So
the filter starts time-varying: from the prior covariance ``diag(R, initial_d^2 I)`` (the first
state is the measured one, the disturbance unknown), each step's gain is
``L_k = P_k C' (C P_k C' + R)^-1`` with ``P_k`` propagated by the model,
``P_{k+1} = A_a (I - L_k C) P_k A_a' + Q``. The disturbance is then set by the first samples as
fast as their noise allows (the optimal estimate from that prior) and its estimate settles as
the samples add up; once ``L_k`` is within ``gain_tol`` (relative, largest entry) of the
steady-state gain of the step's model, the filter takes that gain for good
(:attr:`KalmanEstimator.starting`). Each step of the start costs an nz x nz (``nz = 3 nj``) covariance update in
the same compiled calls. ``initial_d = 0`` skips the start (the steady-state gain from the
first step, ``d`` from zero).

**The gate** (``disturbance="input"``). Where the plant is the controller's model there is no
disturbance to remove, and planning from the estimate can only cost: the disturbance estimate
passes the measurement noise into the plan (one to one into u), the state estimate differs from
the measurement by its filtered noise, and without noise the trapezoidal step's second-order
remainder reads as a tiny disturbance. Over the class of ``docs/results/estimator_class.md``
these made the nominal member's worst error larger than the estimator-off controller's, at noise
level (the only members where the estimator lost). So the controller uses the estimate only once
the disturbance is statistically significant: after each correction the statistic
``T = d_hat' P_dd^-1 d_hat`` (:attr:`KalmanEstimator.statistic`), with ``P_dd`` the a posteriori
covariance of ``d`` (the start's time-varying one while it lasts, then the steady-state one),
is compared with chi-square quantiles of ``nd`` degrees of freedom (:func:`chi2_quantile`): the
estimate is engaged (:attr:`KalmanEstimator.engaged`) once ``T`` reaches the quantile of
upper-tail probability ``gate`` (:attr:`KalmanEstimator.engage_threshold`) and released when it
falls below that of ``release`` (:attr:`KalmanEstimator.release_threshold`, the median by default;
the hysteresis keeps a disturbance near the threshold from switching every step). While it is
not engaged, the controller plans from the measured state without a disturbance, as the
estimator-off controller does, and the filter runs on behind it with the applied moves; so a
plant without a disturbance gives exactly the estimator-off run. Without a disturbance ``T`` is
at most chi-square: during the start the estimate from the vague prior spreads as its posterior,
so ``gate`` is the false-alarm probability of one sample; afterwards the random-walk model's
posterior overstates the spread of the estimate of a disturbance that does not walk, and ``T`` is
smaller. A real disturbance is seen at the first sample after the first step (``qd`` then shows
it), where an unknown payload or a mass error of a per cent or more gives ``T`` far above the
threshold: the gate engages at once, and the run is the ungated filter's from there (the estimate
of the first sample is zero in both). The smallest disturbance that engages is about
``sqrt(engage_threshold)`` posterior standard deviations of ``d`` (with the default ``gate = 1e-9``,
``nd = 5``: 7.1), set by the noise the filter assumes (the defaults when the measurement has
none); smaller ones leave the estimator-off run's offset. ``gate = 1`` engages from the first
sample (no gate). The measured effect, over the class and over small disturbances around the
threshold (where a mass error's own offset can happen to lower the estimator-off run's worst error
below the nominal controller's, which the compensated run then gives back):
``docs/results/estimator_class.md``.

**Tuning.** The process noise ``process_x`` of the states is small: with the step corrected as
above, the model misses only the disturbance, and the disturbance has a state of its own. The
disturbance's random walk ``process_d`` sets how fast its estimate follows it against how much
of the measurement noise it passes to the plan (one to one into ``u``). An unknown payload's
disturbance changes as the arm moves (its gravity with the configuration, its inertia with the
acceleration), so the estimate must follow it within a few steps, and it can when the speeds are
measured well; but a disturbance estimate is a filtered sum of speed innovations, and with
noisy speeds a fast one adds more noise to the plan than the feedback of the raw measurement
does. The default therefore falls in proportion to the speed noise the filter assumes,
``process_d = s_d^2 Ts / noise_qd`` with ``s_d = DISTURBANCE_SCALE`` (:func:`default_process_d`):
at the default noise and ``Ts = 0.01`` s it is ``s_d`` per step (error dynamics of a few steps),
with ten times the noise a tenth (a filter ten times slower). Its measured effect over a class
of payloads, mass errors and noise levels, against the controller without the estimator:
``docs/results/estimator_class.md`` (``python -m solvers_bench study estimator-class``).

**Detectability.** The input-disturbance model is detectable: with the state measured, ``d`` is
seen through ``qd+ = E qd + Phi1 (u + d)`` and ``Phi1 ~ Ts I`` is invertible (the rank test of
Pannocchia & Rawlings, ``rank [[I - A, -B], [C, 0]] = nx + nj``, holds). The output-disturbance model
is **not**: in the linear-like model the joint angles feed nothing (gravity is compensated by
``tau = M u + g``, the angle column of ``A`` is ``[I; 0]``), so ``q`` is a pure integrator of
``qd`` and only the sum ``q + d_y`` can be seen. Integrating ``qd`` gives ``q`` up to a
constant, and that constant is exactly ``d_y``: the direction ``(q, qd, d_y) = (c, 0, -c)`` is
unobservable with eigenvalue 1 (the known failure of output disturbances on integrating plants,
Pannocchia & Rawlings 2003). No stabilising steady-state gain exists for that model (the
covariance along that direction grows without bound), so the output variant solves the
Riccati equation of its detectable part, the model of ``[s, qd]`` with ``s = q + d_y`` (the
same ``A``, process noise ``process_x^2 + process_dy^2`` on ``s``), and fixes the split by the
convention of DMC: the model's ``q`` is never corrected by the angle measurement (it is the
model's integral of the corrected speed), and every correction of ``s`` goes to ``d_y``. So
``d_y`` is the offset of the measured angles from the model's integral of the estimated
speeds, and its value is defined relative to the angles given to :meth:`KalmanEstimator.reset`.
The error of ``q_hat + d_y`` converges; the split keeps whatever the integrated speed error
left (eigenvalue 1). So under an input disturbance (a payload), which biases the speed estimate
of the "output" and "none" variants (nothing in their model accounts for the missing
acceleration), ``q_hat`` and ``d_y`` of the "output" variant ramp in opposite directions
without bound while their sum stays right: use the sum, not ``q_hat``, for the angle limits.
:func:`detectable` is the rank (PBH) test of these claims; the gain computation itself checks
that the error dynamics of its solution are stable.

**Steady state, and when the gain is re-solved.** After the start, the steady-state gain ``L``
of the filter Riccati equation (:func:`mpcarm.control.terminal.dare`, the compiled doubling
algorithm) makes a step two small products (:meth:`KalmanEstimator.correct`,
:meth:`KalmanEstimator.predict`) instead of a covariance update. The model changes every step,
but slowly and little: ``A`` differs from the double integrator's by ``K Ts`` with
``K = M^-1 N`` proportional to the joint speeds, and the gain's relative change is about six
times the largest change of ``A`` (measured on the paper's demo path). The gain is solved at
the first :meth:`correct` after construction or :meth:`reset` and again only when the step's
model has moved from the one the gain was solved for by more than ``gain_tol`` (relative,
largest entry): ``max(||A - A_g||_max / ||A_g||_max, ||B - B_g||_max / ||B_g||_max) > gain_tol``.
On the shipped runs the model moves by a few tenths of a per cent over a whole run, and the
default ``gain_tol = 1e-3`` (the gain within a fraction of a per cent of the model's own) solves
the gain at a few per cent of the steps; :attr:`KalmanEstimator.solves` counts the solves. A
solve costs far more than a step of the filter, so a run that cannot afford one inside a period
should raise ``gain_tol``.

**Use in the controller.** At step k, with the model ``(A, B)`` evaluated at the measured state:

1. ``x_hat, d_hat = est.correct(y_k, A, B)`` (the controller: :meth:`KalmanEstimator.correct_step`
   with the model's blocks, ``M``, ``g`` and ``K``, one compiled call); if not
   :attr:`KalmanEstimator.engaged` (the gate), plan from ``y_k`` with no disturbance (as without
   the estimator) and go to 3;
2. plan from ``x0 = x_hat`` with, in every stage of the prediction, the affine term
   ``c = B d_hat`` (``x_{i+1} = A x_i + B u_i + c``; input variant) and the input target
   ``u_ref = -d_hat`` in the input penalty, ``|Q_u (u_i - u_ref)|^2``, so that the penalty on u
   does not fight the compensation (the plan's ``u + d_hat`` is what accelerates the model arm,
   and the plan tracks without offset); the torque is still ``tau = M u + g``. (The controller
   solves this problem in ``v = u + d``, where it is the paper's problem without ``c`` and
   ``u_ref``: :class:`mpcarm.control.MPC`, Notes.) For the output
   variant the predicted outputs are ``q_i + d_y``: shift the reference by ``-d_y``;
3. ``est.predict(u_k, A, B)`` with the applied move ``u_k`` (the controller:
   :meth:`KalmanEstimator.predict_applied`, which also keeps the step for the next correction).

:meth:`predict` takes the controller's planned move; when the actuators saturate the torque,
the move that was really applied is ``M^-1 (tau_applied - g)``; passing the planned one
instead makes the estimator see the saturation as a transient disturbance. A step without a
measurement is a :meth:`predict` without a :meth:`correct`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.special
from numba import njit
from scipy.linalg import lapack

from mpcarm import _validate
from mpcarm.control import _kernel
from mpcarm.control.terminal import dare, lq_solution
from mpcarm.exceptions import ParameterError

DISTURBANCES = ("input", "output", "none")
"""``EstimatorSettings.disturbance`` values."""

NOISE_MAX = 1e6
"""Largest standard deviation the settings accept (its square must stay a finite float)."""

GATE = 1e-9
"""Default ``EstimatorSettings.gate``: the engage test's false-alarm probability per sample."""

RELEASE = 0.5
"""Default ``EstimatorSettings.release``: the release threshold is the statistic's median."""

OFFSET_TOL = 4e-5
"""Default ``EstimatorSettings.offset_tol`` (m): an input disturbance whose static offset of the
controlled point, left uncompensated, is smaller is not used (module docstring, "The gate")."""

DISTURBANCE_SCALE = 1e-2
"""``s_d`` (rad/s^2) of the default random walk of the input disturbance, ``s_d^2 Ts / noise_qd``
(:func:`default_process_d`)."""


def default_process_d(noise_qd: float, Ts: float) -> float:
    """The default ``process_d`` (rad/s^2 per step): ``DISTURBANCE_SCALE^2 Ts / noise_qd``.

    Inversely proportional to the speed noise the filter assumes (module docstring, "Tuning"):
    with the default ``noise_qd`` at ``Ts = 0.01`` s it is ``DISTURBANCE_SCALE`` itself, ten times
    the noise gives a tenth.

    Parameters
    ----------
    noise_qd : float
        Standard deviation of the speed measurement noise (rad/s), > 0.
    Ts : float
        Sampling period (s), > 0.
    """
    return DISTURBANCE_SCALE**2 * Ts / noise_qd


@dataclass(frozen=True)
class EstimatorSettings:
    """Model and noise of :class:`KalmanEstimator`.

    Attributes
    ----------
    disturbance : {"input", "output", "none"}
        The disturbance estimated with the state: ``d`` (rad/s^2) adding to u, an offset ``d_y``
        (rad) of the measured joint angles, or none (module docstring).
    noise_q : float
        Standard deviation of the angle measurement noise the filter assumes (rad), > 0.
    noise_qd : float
        Standard deviation of the speed measurement noise (rad/s), > 0.
    process_x : float
        Standard deviation of the model noise of every state per step (rad for ``q``, rad/s for
        ``qd``), > 0: how far the filter lets the state wander from the model's prediction.
    process_d : float or None
        Standard deviation of the random walk of the input disturbance per step (rad/s^2), > 0
        (``disturbance="input"``). It sets how fast the estimate follows the disturbance against
        how much of the measurement noise it passes on. ``None`` (default): from the speed noise,
        :func:`default_process_d` (``DISTURBANCE_SCALE^2 Ts / noise_qd``; module docstring,
        "Tuning"); the estimator's :attr:`KalmanEstimator.process_d` is the value used.
    process_dy : float
        Standard deviation of the random walk of the angle offset per step (rad), > 0
        (``disturbance="output"``). The default equals ``noise_q``.
    gain_tol : float
        Relative change of the step's model (largest entry, module docstring) beyond which the
        gain is solved again, >= 0 (0: whenever the model changes at all). It also ends the
        start: the time-varying gain gives way to the steady-state one once they agree within
        ``gain_tol`` (relative, largest entry; 0: the filter stays time-varying).
    initial_d : float
        Standard deviation of the input disturbance before the first measurement (rad/s^2),
        >= 0 (``disturbance="input"``). The filter starts time-varying from this prior (and the
        measurement noise on the first state), so that the first samples set the disturbance,
        as fast as their noise allows (module docstring, "The start"). The default is vague
        against any disturbance the speeds resolve in a step; 0 starts from the steady-state
        gain, with the disturbance's estimate at zero.
    gate : float
        The significance test of the input disturbance (module docstring, "The gate"): the
        probability, without a disturbance, that one sample's statistic
        ``d_hat' P_dd^-1 d_hat`` exceeds the engage threshold (chi-square with ``nd`` degrees of
        freedom), in (0, 1]. Until it does, the controller plans from the measured state, as
        without the estimator. 1 engages at once (no gate).
    release : float
        The release threshold's probability, in (0, 1]: an engaged disturbance is released (the
        controller plans from the measurement again) when its statistic falls below the chi-square
        quantile of this upper-tail probability, or of ``gate`` when that is larger (the release
        threshold is at most the engage one). The default, 0.5, is the median.
    offset_tol : float
        The materiality test of the input disturbance (module docstring, "The gate"), in m, >= 0:
        a significant disturbance is used only once the static offset it would leave in the
        controlled point (``frame``) if the controller ignored it (:func:`static_offset`) reaches
        ``offset_tol``; then it stays in use until the significance test releases it. 0, or no
        ``frame``, skips the test. The default, 0.04 mm, is below the 0.05 mm after-motion offset
        the estimator is held to.
    frame : str or None
        The controlled point of the materiality test, a frame of the controller's model
        (:attr:`mpcarm.model.RobotModel.frame_names`). :func:`mpcarm.simulation.simulate` sets the
        problem's point when it is None.
    """

    disturbance: str = "input"
    noise_q: float = 1e-5
    noise_qd: float = 1e-4
    process_x: float = 1e-6
    process_d: float | None = None
    process_dy: float = 1e-5
    gain_tol: float = 1e-3
    initial_d: float = 10.0
    gate: float = GATE
    release: float = RELEASE
    offset_tol: float = OFFSET_TOL
    frame: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.disturbance, str) or self.disturbance not in DISTURBANCES:
            raise ParameterError("disturbance", f"must be 'input', 'output' or 'none', got {self.disturbance!r}",
                                 self.disturbance)
        for name in ("noise_q", "noise_qd", "process_x", "process_d", "process_dy"):
            if name == "process_d" and self.process_d is None:
                continue
            v = _validate.number(name, getattr(self, name), lower=0.0, strict=True)
            if v > NOISE_MAX:
                raise ParameterError(name, f"must be at most {NOISE_MAX:g} (a standard deviation in rad, rad/s or "
                                     f"rad/s^2 per step), got {v:g}", v)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "gain_tol", _validate.number("gain_tol", self.gain_tol, lower=0.0))
        v = _validate.number("initial_d", self.initial_d, lower=0.0)
        if v > NOISE_MAX:
            raise ParameterError("initial_d", f"must be at most {NOISE_MAX:g} (a standard deviation in rad/s^2), "
                                 f"got {v:g}", v)
        object.__setattr__(self, "initial_d", v)
        gate = _validate.number("gate", self.gate, lower=0.0, strict=True)
        if gate > 1.0:
            raise ParameterError("gate", f"must be a probability in (0, 1], got {self.gate!r}", self.gate)
        release = _validate.number("release", self.release, lower=0.0, strict=True)
        if release > 1.0:
            raise ParameterError("release", f"must be a probability in (0, 1], got {self.release!r}", self.release)
        object.__setattr__(self, "gate", gate)
        object.__setattr__(self, "release", release)
        object.__setattr__(self, "offset_tol", _validate.number("offset_tol", self.offset_tol, lower=0.0))
        if self.frame is not None and not isinstance(self.frame, str):
            raise ParameterError("frame", f"must be a frame name (str) or None, got {self.frame!r}", self.frame)


def static_offset_map(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, qy: np.ndarray, qu: np.ndarray
                      ) -> np.ndarray:
    """The map S (nx, nj) from a constant input disturbance d to the steady state ``x = S d`` it leaves.

    The controller that ignores d is the infinite-horizon LQ law of the frozen model (16) with the
    criterion's weights, ``u = -K x`` with ``K = (R + B'PB)^-1 B'PA``
    (:func:`~mpcarm.control.terminal.lq_solution`): the MPC's unconstrained law when it has the
    DARE terminal cost, and close to it with a horizon that settles. The plant
    ``x+ = A x + B (u + d)`` then rests at ``x = (I - A + B K)^-1 B d``: the angles' offset
    ``x[:nj]`` (rad) and no speed.

    Parameters
    ----------
    E, phi1, phi2 : numpy.ndarray, shape (nj, nj)
        Blocks of the model (16): ``A = [[I, Phi1], [0, E]]``, ``B = [[Phi2], [Phi1]]``.
    qy, qu : numpy.ndarray, shape (nj,)
        Square-root weights of the criterion (18).
    """
    P, _, A, B, R = lq_solution(E, phi1, phi2, qy, qu)
    BtP = B.T @ P
    K = np.linalg.solve(R + BtP @ B, BtP @ A)
    return np.linalg.solve(np.eye(A.shape[0]) - A + B @ K, B)


def static_offset(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, qy: np.ndarray, qu: np.ndarray,
                  d: np.ndarray) -> np.ndarray:
    """The steady state (nx,) a constant input disturbance d (nj,) in rad/s^2 leaves: :func:`static_offset_map` @ d."""
    return static_offset_map(E, phi1, phi2, qy, qu) @ d


def step_model(M: np.ndarray, N: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The discrete linear-like model (16) of one state: ``A`` (nx, nx) and ``B`` (nx, nj), ``nx = 2 nj``.

    Parameters
    ----------
    M : numpy.ndarray, shape (nj, nj)
        Mass matrix (kg m^2), symmetric positive definite.
    N : numpy.ndarray, shape (nj, nj)
        Coriolis matrix (kg m^2/s) of :meth:`mpcarm.Arm.terms`.
    Ts : float
        Sampling period (s).

    Returns
    -------
    A : numpy.ndarray, shape (nx, nx)
        ``[[I, Phi1], [0, E]]`` with ``E = e^{-K Ts}``, ``K = M^-1 N`` (the controller's model).
    B : numpy.ndarray, shape (nx, nj)
        ``[[Phi2], [Phi1]]`` (s^2, s).
    """
    _, K, info = lapack.dposv(M, N)
    if info != 0:
        raise np.linalg.LinAlgError(f"mass matrix is not positive definite (dposv info={info})")
    E, phi1, phi2 = _kernel.zoh_blocks(-K, float(Ts))
    nj = E.shape[0]
    A = np.zeros((2 * nj, 2 * nj))
    A[:nj, :nj] = np.eye(nj)
    A[:nj, nj:] = phi1
    A[nj:, nj:] = E
    return A, np.concatenate([phi2, phi1])


def detectable(A: np.ndarray, C: np.ndarray, tol: float = 1e-9) -> bool:
    """True when ``(A, C)`` is detectable: the PBH rank test on every eigenvalue with ``|lambda| >= 1``.

    Parameters
    ----------
    A : numpy.ndarray, shape (n, n)
    C : numpy.ndarray, shape (m, n)
    tol : float
        Relative tolerance of the rank (of the smallest singular value of ``[lambda I - A; C]``
        against the largest of ``[A; C]``).
    """
    n = A.shape[0]
    scale = max(float(np.linalg.norm(np.vstack([A, C]), 2)), 1.0)
    for lam in np.linalg.eigvals(A):
        if abs(lam) < 1.0 - 1e-12:
            continue
        s = np.linalg.svd(np.vstack([lam * np.eye(n) - A, C.astype(complex)]), compute_uv=False)
        if s[-1] <= tol * scale:
            return False
    return True


def chi2_quantile(p: float, dof: int) -> float:
    """The chi-square quantile of upper-tail probability ``p`` with ``dof`` degrees of freedom.

    ``2 Q^-1(dof / 2, p)`` with ``Q`` the regularised upper incomplete gamma function (SciPy's
    ``chi2.isf`` without importing ``scipy.stats``); 0 for ``p = 1``.
    """
    return 0.0 if p >= 1.0 else 2.0 * float(scipy.special.gammainccinv(0.5 * dof, p))


def _model_change(A: np.ndarray, B: np.ndarray, Ag: np.ndarray, Bg: np.ndarray) -> float:
    """``max(||A - Ag||_max / ||Ag||_max, ||B - Bg||_max / ||Bg||_max)``; inf when A or B is not finite."""
    return max(_kernel.relative_change(A, Ag), _kernel.relative_change(B, Bg))


@njit(cache=True)
def _correct(z_pred: np.ndarray, y: np.ndarray, L: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``z_pred + L (y - C z_pred)``; NaN in the first entry when y is not finite."""
    m, n = C.shape
    e = np.empty(m)
    for i in range(m):
        v = y[i]
        if not math.isfinite(v):
            out = np.empty(n)
            out[0] = math.nan
            return out
        for j in range(n):
            v -= C[i, j] * z_pred[j]
        e[i] = v
    z = z_pred.copy()
    for i in range(n):
        v = 0.0
        for j in range(m):
            v += L[i, j] * e[j]
        z[i] += v
    return z


@njit(cache=True)
def _statistic(z: np.ndarray, nx: int, P: np.ndarray, W: np.ndarray) -> float:
    """``d' P_dd^-1 d`` of the disturbance ``d = z[nx:]``.

    ``P`` (nz, nz): the start's a posteriori covariance (its block ``[nx:, nx:]`` is solved); an
    empty ``P``: ``W`` (nd, nd) is the inverse of the steady-state one's block. NaN when z is not finite.
    """
    nd = z.shape[0] - nx
    d = z[nx:].copy()
    if P.shape[0] > 0:
        Pd = np.empty((nd, nd))
        for i in range(nd):
            for j in range(nd):
                Pd[i, j] = 0.5 * (P[nx + i, nx + j] + P[nx + j, nx + i])
        x = _spd_solve(Pd, d)
        t = 0.0
        for i in range(nd):
            t += d[i] * x[i]
        return t
    t = 0.0
    for i in range(nd):
        v = 0.0
        for j in range(nd):
            v += W[i, j] * d[j]
        t += d[i] * v
    return t


@njit(cache=True)
def _blocks_change(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, Eg: np.ndarray, phi1g: np.ndarray,
                   phi2g: np.ndarray) -> float:
    """:func:`_model_change` of ``A = [[I, Phi1], [0, E]]``, ``B = [[Phi2], [Phi1]]`` from their blocks.

    The same number without forming A and B: the identity and zero blocks add nothing to
    ``||A - A_g||_max`` and the identity's 1 to ``||A_g||_max``; inf when a block is not finite.
    """
    dE = dp1 = dp2 = 0.0
    nE = np1 = np2 = 0.0
    n = E.shape[0]
    for i in range(n):
        for j in range(n):
            e, a, b = E[i, j], phi1[i, j], phi2[i, j]
            if not (math.isfinite(e) and math.isfinite(a) and math.isfinite(b)):
                return math.inf
            dE = max(dE, abs(e - Eg[i, j]))
            dp1 = max(dp1, abs(a - phi1g[i, j]))
            dp2 = max(dp2, abs(b - phi2g[i, j]))
            nE = max(nE, abs(Eg[i, j]))
            np1 = max(np1, abs(phi1g[i, j]))
            np2 = max(np2, abs(phi2g[i, j]))
    change_a = max(dp1, dE) / max(max(1.0, np1, nE), 1e-300)
    change_b = max(dp2, dp1) / max(max(np2, np1), 1e-300)
    return max(change_a, change_b)


@njit(cache=True)
def _spd_solve(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``M^-1 b`` for a small symmetric positive definite M (Cholesky, no allocation beyond the factor)."""
    n = b.shape[0]
    Lc = np.zeros((n, n))
    for j in range(n):
        v = M[j, j]
        for k in range(j):
            v -= Lc[j, k] * Lc[j, k]
        if not v > 0.0:  # not positive definite (or NaN): the general solve says so
            return np.linalg.solve(M, b)
        Lc[j, j] = math.sqrt(v)
        for i in range(j + 1, n):
            w = M[i, j]
            for k in range(j):
                w -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = w / Lc[j, j]
    x = b.copy()
    for i in range(n):
        for k in range(i):
            x[i] -= Lc[i, k] * x[k]
        x[i] /= Lc[i, i]
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            x[i] -= Lc[k, i] * x[k]
        x[i] /= Lc[i, i]
    return x


@njit(cache=True)
def _within_step(z_pred: np.ndarray, M: np.ndarray, g: np.ndarray, K: np.ndarray, mem: np.ndarray,
                 Ts: float) -> np.ndarray:
    """The prediction ``z_pred`` with the change of the model's own dynamics within the last step.

    The step's model (16) holds the ``M``, ``N`` and ``g`` of the step's start; under the held
    torque ``tau_k`` the controller's model of the arm accelerates by
    ``f(x) = M(q)^-1 (tau_k - g(q)) - K(x) qd``, which leaves the frozen model's ``u_k - K_k qd`` by
    ``e(t)``: zero at the start, ``da = f(x_{k+1}) - (u_k - K_k qd_{k+1})`` at the end (``M``, ``g``
    and ``K = M^-1 N`` of the new step give ``f(x_{k+1})``; ``qd_{k+1}`` is the predicted speed).
    With e linear over the step, it adds ``Ts da / 2`` to the speeds and ``Ts^2 da / 6`` to the
    angles. ``mem`` (n + 2, n): the last step's ``K_k`` (rows 0..n-1), its applied torque (row n)
    and applied move (row n + 1).
    """
    n = M.shape[0]
    rhs = np.empty(n)
    for i in range(n):
        rhs[i] = mem[n, i] - g[i]
    a = _spd_solve(M, rhs)  # M^-1 (tau_k - g)
    z = z_pred.copy()
    for i in range(n):
        s = a[i] - mem[n + 1, i]
        for j in range(n):
            s += (mem[i, j] - K[i, j]) * z_pred[n + j]
        z[i] += Ts * Ts / 6.0 * s
        z[n + i] += 0.5 * Ts * s
    return z


@njit(cache=True)
def _start_correct(z_pred: np.ndarray, y: np.ndarray, P: np.ndarray, r: np.ndarray, L: np.ndarray,
                   tol: float) -> tuple[np.ndarray, bool]:
    """The time-varying measurement update of the start: ``(z, done)``, ``P`` updated in place.

    ``C = [I, 0]``: the gain is ``L_k = P[:, :m] (P[:m, :m] + diag(r))^-1`` of the a priori
    covariance ``P`` (nz, nz), the estimate ``z = z_pred + L_k (y - z_pred[:m])`` and ``P``
    becomes the a posteriori ``P - L_k P[:m, :]``. ``done`` when ``L_k`` is within ``tol``
    (relative, largest entry) of the steady-state gain ``L``. NaN in z's first entry when y is
    not finite (P unchanged).
    """
    m = r.shape[0]
    nz = P.shape[0]
    for i in range(m):
        if not math.isfinite(y[i]):
            out = z_pred.copy()
            out[0] = math.nan
            return out, False
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            S[i, j] = 0.5 * (P[i, j] + P[j, i])
        S[i, i] += r[i]
    PC = np.empty((m, nz))  # P[:m, :] = (P C')'
    for i in range(m):
        for j in range(nz):
            PC[i, j] = P[i, j]
    X = np.linalg.solve(S, PC)  # (m, nz): L_k' (P is symmetric)
    z = z_pred.copy()
    dmax = 0.0
    lmax = 0.0
    for i in range(nz):
        v = 0.0
        for k in range(m):
            v += X[k, i] * (y[k] - z_pred[k])
            dmax = max(dmax, abs(X[k, i] - L[i, k]))
            lmax = max(lmax, abs(L[i, k]))
        z[i] += v
    for i in range(nz):
        for j in range(nz):
            v = 0.0
            for k in range(m):
                v += X[k, i] * PC[k, j]
            P[i, j] -= v
    for i in range(nz):  # keep it symmetric
        for j in range(i + 1, nz):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    return z, dmax <= tol * lmax


@njit(cache=True)
def _propagate(P: np.ndarray, Aa: np.ndarray, q: np.ndarray) -> None:
    """The start's covariance time update in place: ``P = A_a P A_a' + diag(q)``."""
    nz = P.shape[0]
    T = np.zeros((nz, nz))
    for i in range(nz):
        for k in range(nz):
            a = Aa[i, k]
            if a != 0.0:
                for j in range(nz):
                    T[i, j] += a * P[k, j]
    for i in range(nz):
        for j in range(i, nz):
            v = 0.0
            for k in range(nz):
                v += T[i, k] * Aa[j, k]
            P[i, j] = v
            P[j, i] = v
        P[i, i] += q[i]


@njit(cache=True)
def _augmented_blocks(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, nd: int) -> np.ndarray:
    """``A_a`` of the estimator's model from the blocks of eq. (16): ``[[A, B], [0, I]]`` (nd = n) or ``A`` (0)."""
    n = E.shape[0]
    nz = 2 * n + nd
    Aa = np.eye(nz)
    for i in range(n):
        for j in range(n):
            Aa[i, n + j] = phi1[i, j]
            Aa[n + i, n + j] = E[i, j]
            if nd:
                Aa[i, 2 * n + j] = phi2[i, j]
                Aa[n + i, 2 * n + j] = phi1[i, j]
    return Aa


@njit(cache=True)
def _update(z_pred: np.ndarray, y: np.ndarray, L: np.ndarray, C: np.ndarray, M: np.ndarray, g: np.ndarray,
            shift: bool, K: np.ndarray, mem: np.ndarray, within: bool, Ts: float, P: np.ndarray, r: np.ndarray,
            start: bool, tol: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """The measurement update of one step: ``(z, g_plan, starting)``.

    The prediction is first corrected by :func:`_within_step` (``within``: the last step was the
    controller's, ``mem`` holds it); a ``K`` (n, n) of this step is kept in ``mem`` for the next.
    Then the start's time-varying update (:func:`_start_correct`, while ``start``; ``starting`` is
    False once it has met the steady-state gain) or :func:`_correct` with ``L``. ``g_plan`` is
    ``g - M d`` of the corrected input disturbance with ``shift``, else ``g``.
    """
    n = g.shape[0]
    zp = _within_step(z_pred, M, g, K, mem, Ts) if within else z_pred
    if K.shape[0] == n:
        for i in range(n):
            for j in range(n):
                mem[i, j] = K[i, j]
    starting = start
    if start:
        z, met = _start_correct(zp, y, P, r, L, tol)
        starting = not met
    else:
        z = _correct(zp, y, L, C)
    if shift and math.isfinite(z[0]):
        return z, _kernel.shifted_gravity(M, g, z[2 * n:]), starting
    return z, g, starting


@njit(cache=True)
def _measurement_step(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, y: np.ndarray, z_pred: np.ndarray,
                      L: np.ndarray, C: np.ndarray, Eg: np.ndarray, phi1g: np.ndarray, phi2g: np.ndarray,
                      tol: float, M: np.ndarray, g: np.ndarray, shift: bool, K: np.ndarray, mem: np.ndarray,
                      within: bool, Ts: float, P: np.ndarray, r: np.ndarray,
                      start: bool) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    """``(z, g_plan, starting, done)`` in one call: :func:`_update` when the gain fits the step's model.

    ``done`` is False (and nothing is updated) when the model of eq. (16) has moved from the
    gain's ``(Eg, phi1g, phi2g)`` by more than ``tol`` (:func:`_blocks_change`) or is not finite:
    the gain must be solved again first.
    """
    if not _blocks_change(E, phi1, phi2, Eg, phi1g, phi2g) <= tol:
        return z_pred, g, start, False
    z, g_plan, starting = _update(z_pred, y, L, C, M, g, shift, K, mem, within, Ts, P, r, start, tol)
    return z, g_plan, starting, True


@njit(cache=True)
def _predict(z: np.ndarray, u: np.ndarray, A: np.ndarray, B: np.ndarray, input_disturbance: bool) -> np.ndarray:
    """``x+ = A x + B (u [+ d])``, ``d+ = d``; NaN in the first entry when u, A or B is not finite."""
    nx, nu = B.shape
    out = z.copy()
    v = np.empty(nu)
    for j in range(nu):
        v[j] = u[j] + z[nx + j] if input_disturbance else u[j]
        if not math.isfinite(u[j]):
            out[0] = math.nan
            return out
    for i in range(nx):
        s = 0.0
        for j in range(nx):
            s += A[i, j] * z[j]
        for j in range(nu):
            s += B[i, j] * v[j]
        out[i] = s
    for i in range(nx):
        if not math.isfinite(out[i]):
            out[0] = math.nan
    return out


@njit(cache=True)
def _predict_blocks(z: np.ndarray, v: np.ndarray, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray,
                    input_disturbance: bool) -> np.ndarray:
    """:func:`_predict` with ``A``, ``B`` given by their blocks of eq. (16); the same sums, in the same order."""
    n = E.shape[0]
    nx = 2 * n
    out = z.copy()
    w = np.empty(n)
    for j in range(n):
        w[j] = v[j] + z[nx + j] if input_disturbance else v[j]
        if not math.isfinite(v[j]):
            out[0] = math.nan
            return out
    for i in range(n):  # q+ = q + Phi1 qd + Phi2 w;  qd+ = E qd + Phi1 w
        sq = z[i]
        sv = 0.0
        for j in range(n):
            sq += phi1[i, j] * z[n + j]
            sv += E[i, j] * z[n + j]
        for j in range(n):
            sq += phi2[i, j] * w[j]
            sv += phi1[i, j] * w[j]
        out[i] = sq
        out[n + i] = sv
    for i in range(nx):
        if not math.isfinite(out[i]):
            out[0] = math.nan
    return out


@njit(cache=True)
def _predict_applied(z: np.ndarray, u: np.ndarray, tau: np.ndarray, M: np.ndarray, g: np.ndarray,
                     tau_max: np.ndarray, shift: np.ndarray, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray,
                     input_disturbance: bool, mem: np.ndarray, P: np.ndarray, q: np.ndarray,
                     start: bool) -> np.ndarray:
    """:func:`_predict_blocks` with the move the actuators apply (:func:`mpcarm.control._kernel.applied_move`).

    Keeps the applied torque ``clip(tau, +-tau_max)`` and move in rows n and n + 1 of ``mem``
    (:func:`_within_step`) and, while ``start``, propagates the start's covariance ``P``.
    """
    n = u.shape[0]
    v = _kernel.applied_move(u, tau, M, g, tau_max, shift)
    for j in range(n):
        mem[n, j] = min(max(tau[j], -tau_max[j]), tau_max[j])
        mem[n + 1, j] = v[j]
    out = _predict_blocks(z, v, E, phi1, phi2, input_disturbance)
    if start and math.isfinite(out[0]):
        _propagate(P, _augmented_blocks(E, phi1, phi2, z.shape[0] - 2 * n), q)
    return out


class KalmanEstimator:
    """Steady-state Kalman filter of the state and a constant disturbance (module docstring).

    Parameters
    ----------
    Ts : float
        Sampling period (s) of the models given to :meth:`correct` and :meth:`predict`
        (:meth:`model` builds them).
    settings : EstimatorSettings, optional
        Disturbance model and noise levels; defaults to ``EstimatorSettings()``.
    nj : int, optional
        Joints of the model (keyword only). By default the estimator takes its size from the
        first arrays it is given (the measurement's ``2 nj`` entries, the model's ``B`` (nx, nj), the
        blocks (nj, nj) of :meth:`correct_step`); later arrays of another size are refused.

    Attributes
    ----------
    nj, nx, nz : int or None
        Joints, states ``2 nj`` and estimated states ``nx + nd``; None until the size is known.
    nd : int or None
        Disturbance states: nj (input, output) or 0 (none).
    process_d : float
        The random walk of the input disturbance per step (rad/s^2): the settings' own, or
        :func:`default_process_d` of their ``noise_qd`` at this ``Ts``.
    solves : int
        Riccati solves since construction (the gain re-solves, module docstring).
    statistic : float
        The gate's ``d_hat' P_dd^-1 d_hat`` of the latest correction (module docstring, "The
        gate"; 0 before one, and for the other disturbance models or ``gate = 1``).
    engage_threshold, release_threshold : float
        Its chi-square thresholds: :func:`chi2_quantile` of the settings' ``gate`` and of
        ``max(release, gate)`` with ``nd`` degrees of freedom (0 without the input disturbance;
        None until the size is known).

    Notes
    -----
    The estimate is ``z = [x, d]`` (nz,) (``[x]`` for "none"). A step is :meth:`correct` with the
    new measurement, which returns ``(x_hat, d_hat)``, then :meth:`predict` with the applied
    move. The filter is the current-estimator form: with ``z_pred`` the prediction of the
    previous step, ``z = z_pred + L (y - C z_pred)``, ``L = P C' (C P C' + R)^-1``, ``P`` the
    (a priori) stabilising solution of ``P = A_a P A_a' - A_a P C' (C P C' + R)^-1 C P A_a' + Q``,
    and ``z_pred+ = A_a z + B_a u``. The a priori estimation error evolves by
    ``A_a (I - L C)`` (:attr:`error_dynamics`). The input disturbance's filter starts
    time-varying, with ``P`` propagated, until its gain meets ``L`` (:attr:`starting`; module
    docstring, "The start").
    """

    def __init__(self, Ts: float, settings: EstimatorSettings | None = None, *, nj: int | None = None) -> None:
        self.Ts = _validate.sampling_period("Ts", Ts)
        if settings is None:
            settings = EstimatorSettings()
        if not isinstance(settings, EstimatorSettings):
            raise ParameterError("settings", f"must be an EstimatorSettings, got {type(settings).__name__}", settings)
        self.settings = settings
        self.disturbance = settings.disturbance
        self._input = self.disturbance == "input"
        s = settings
        self.process_d = s.process_d if s.process_d is not None else default_process_d(s.noise_qd, self.Ts)
        self._gated = self._input and s.gate < 1.0  # the significance test (module docstring, "The gate")
        self._engaged = not self._gated
        self.statistic = 0.0
        self._no_K = np.zeros((0, 0))
        self.nj: int | None = None
        self.nx: int | None = None
        self.nd: int | None = None
        self.nz: int | None = None
        self.engage_threshold: float | None = None
        self.release_threshold: float | None = None
        if nj is not None:
            if isinstance(nj, bool) or not isinstance(nj, int | np.integer) or nj < 1:
                raise ParameterError("nj", f"must be a positive integer (the joints), got {nj!r}", nj)
            self._size(int(nj))
        self._K_kept = False  # mem holds the K of the step being updated
        self._within = False  # mem holds the whole last step: the next update corrects for it
        self._P_start: np.ndarray | None = None  # the start's covariance (None: the steady-state gain)
        self._blocks_g: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the gain's E, Phi1, Phi2
        self.solves = 0
        self._L: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._Ag: np.ndarray | None = None
        self._Bg: np.ndarray | None = None
        self._z_pred: np.ndarray | None = None
        self._z: np.ndarray | None = None

    def _size(self, nj: int) -> None:
        """Allocate for ``nj`` joints (the constructor's ``nj``, else the first arrays given)."""
        s = self.settings
        nx = 2 * nj
        self.nj, self.nx = nj, nx
        self.nd = 0 if self.disturbance == "none" else nj
        self.nz = nx + self.nd
        self._r = np.concatenate([np.full(nj, s.noise_q**2), np.full(nj, s.noise_qd**2)])
        self._R = np.diag(self._r)
        self._q = np.concatenate([np.full(nx, s.process_x**2), np.full(self.nd, self.process_d**2)])
        self._start_prior = (np.concatenate([self._r, np.full(nj, s.initial_d**2)])
                             if self._input and s.initial_d > 0 else None)
        self.engage_threshold = chi2_quantile(s.gate, self.nd) if self._input else 0.0
        self.release_threshold = chi2_quantile(max(s.release, s.gate), self.nd) if self._input else 0.0
        self._Wd = np.zeros((self.nd, self.nd))  # the inverse of the steady-state posterior covariance of d
        C = np.zeros((nx, self.nz))  # y = [q, qd]
        C[:, :nx] = np.eye(nx)
        if self.disturbance == "output":
            C[:nj, nx:] = np.eye(nj)  # y_q = q + d_y
        self._C = C
        self._zero_d = np.zeros(nj)
        self._zero_d.flags.writeable = False
        self._zero_M = np.zeros((nj, nj))
        self._mem = np.zeros((nj + 2, nj))  # the last step's K, applied torque and move (_within_step)

    def _size_from(self, name: str, n: int, per_joint: int) -> None:
        """Size from an array's length ``n`` of ``per_joint`` entries a joint (before any size)."""
        if self.nj is None:
            if n < per_joint or n % per_joint:
                raise ParameterError(name, f"must have {per_joint} entries a joint, got length {n}")
            self._size(n // per_joint)

    # -- models -------------------------------------------------------------------------------
    def model(self, M: np.ndarray, N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step's model ``(A, B)`` at this estimator's Ts, from ``M`` and ``N`` (:func:`step_model`)."""
        return step_model(M, N, self.Ts)

    def augmented(self, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The estimator's model ``(A_a, B_a, C)`` of the step model ``(A, B)``.

        Returns
        -------
        A_a : numpy.ndarray, shape (nz, nz)
            ``[[A, B], [0, I]]`` (input), ``[[A, 0], [0, I]]`` (output) or ``A`` (none).
        B_a : numpy.ndarray, shape (nz, nj)
            ``[[B], [0]]``.
        C : numpy.ndarray, shape (nx, nz)
            ``[I, 0]`` (input, none) or ``[[I, 0, I], [0, I, 0]]`` (output).
        """
        if self.nj is None:
            _check_shape("B", B, B.shape if isinstance(B, np.ndarray) and B.ndim == 2 else (0, 0))
            self._size_from("B", B.shape[0], 2)
        nx = self.nx
        Aa = np.eye(self.nz)
        Aa[:nx, :nx] = A
        if self._input:
            Aa[:nx, nx:] = B
        Ba = np.zeros((self.nz, self.nj))
        Ba[:nx] = B
        return Aa, Ba, self._C.copy()

    # -- the gain -----------------------------------------------------------------------------
    @property
    def starting(self) -> bool:
        """True while the input disturbance's filter is time-varying (the start, module docstring).

        From :meth:`reset` (or the first :meth:`correct`) until its gain has met the steady-state
        one; always False for ``initial_d = 0`` and the other disturbance models.
        """
        if self._z_pred is not None:
            return self._P_start is not None
        return self._input and self.settings.initial_d > 0

    @property
    def engaged(self) -> bool:
        """True when the plan is to use the estimate (module docstring, "The gate").

        For the input disturbance with a gate (``gate < 1``): False from :meth:`reset` until the
        disturbance's statistic (:attr:`statistic`) reaches :attr:`engage_threshold`, and again
        once it falls below :attr:`release_threshold`; while False the controller plans from the
        measured state, as without the estimator (the filter runs on). Always True otherwise.
        """
        return self._engaged

    @property
    def gain(self) -> np.ndarray | None:
        """The steady-state gain ``L`` (nz, nx), or ``None`` before the first :meth:`correct`.

        During the start (:attr:`starting`) the filter uses the time-varying gain instead.

        Units: the rows of ``q`` (and ``d_y``) are per rad or rad/s of innovation as the columns
        are ``[q, qd]``. For "output" the ``q`` rows are zero (module docstring).
        """
        return None if self._L is None else self._L.copy()

    @property
    def covariance(self) -> np.ndarray | None:
        """The a priori steady-state error covariance ``P`` of the DARE, or ``None`` before the first solve.

        Shape (nz, nz) = (3 nj, 3 nj) for "input" (``[q, qd, d]``: rad^2, (rad/s)^2, (rad/s^2)^2),
        (nx, nx) for "none", and (nx, nx) of ``[q + d_y, qd]`` for "output" (the split of the sum has no
        steady-state covariance). The a posteriori covariance is ``(I - L C) P``.
        """
        return None if self._P is None else self._P.copy()

    @property
    def error_dynamics(self) -> np.ndarray | None:
        """``A_a (I - L C)`` (nz, nz) of the model the gain was solved for, or ``None`` before it."""
        if self._L is None:
            return None
        Aa, _, C = self.augmented(self._Ag, self._Bg)
        return Aa @ (np.eye(self.nz) - self._L @ C)

    def _solve_gain(self, A: np.ndarray, B: np.ndarray) -> None:
        """Solve the filter DARE for the model (A, B) and keep the gain (module docstring)."""
        if not _validate.all_finite(A):
            raise ParameterError("A", "the step model must be finite", A)
        if not _validate.all_finite(B):
            raise ParameterError("B", "the step model must be finite", B)
        s = self.settings
        nj, nx = self.nj, self.nx
        if self.disturbance == "output":  # the detectable part: [s, qd], s = q + d_y
            Am, Cm = A, np.eye(nx)
            Q = np.diag(np.concatenate([np.full(nj, s.process_x**2 + s.process_dy**2), np.full(nj, s.process_x**2)]))
        else:
            Am, _, Cm = self.augmented(A, B)
            Q = np.diag(self._q)
        try:
            P = dare(Am.T, Cm.T, Q, self._R)  # the compiled doubling algorithm (tested against SciPy's)
            P = 0.5 * (P + P.T)
            L = scipy.linalg.solve(Cm @ P @ Cm.T + self._R, Cm @ P, assume_a="pos").T  # P C' (C P C' + R)^-1
            rho = float(np.max(np.abs(np.linalg.eigvals(Am - Am @ L @ Cm))))
        except (np.linalg.LinAlgError, ValueError) as exc:
            rho, why = math.inf, f" ({exc})"
        else:
            why = f" (spectral radius of the error dynamics {rho:.6g})"
        if not rho < 1.0:  # (Am, Cm) not detectable: no stabilising gain
            raise ParameterError("A", f"the {self.disturbance}-disturbance model of this step has no stabilising "
                                 f"steady-state gain from y = [q, qd]{why}", A)
        if self.disturbance == "output":  # every correction of s goes to d_y, none to q
            Lr = L
            L = np.zeros((self.nz, nx))
            L[nj:nx] = Lr[nj:]
            L[nx:] = Lr[:nj]
        if self._gated:  # the steady-state a posteriori covariance of d, for the gate's statistic
            Pd = (P - L @ (Cm @ P))[nx:, nx:]
            self._Wd = np.ascontiguousarray(np.linalg.inv(0.5 * (Pd + Pd.T)))
        self._P = P
        self._L = np.ascontiguousarray(L)
        self._Ag = np.array(A, dtype=float, order="C")
        self._Bg = np.array(B, dtype=float, order="C")
        blocks = (self._Ag[nj:, nj:].copy(), self._Ag[:nj, nj:].copy(), self._Bg[:nj].copy())  # E, Phi1, Phi2
        Ab, Bb = _kernel.model_matrices(*blocks)
        structured = np.array_equal(Ab, self._Ag) and np.array_equal(Bb, self._Bg)
        self._blocks_g = blocks if structured else None  # (a model of another form: no block test)
        self.solves += 1

    # -- the steps ----------------------------------------------------------------------------
    def reset(self, x0: np.ndarray) -> None:
        """Start from the state ``x0 = [q, qd]`` (nx,) (rad, rad/s) and a zero disturbance.

        The gain is solved again at the next :meth:`correct`, and the input disturbance's
        filter starts time-varying again from its prior (``initial_d``; module docstring).

        Raises
        ------
        ParameterError
            ``x0`` is not nx finite numbers (``field`` ``"x0"``).
        """
        if self.nj is None:
            x0 = np.asarray(x0, dtype=float) if isinstance(x0, list | tuple) else x0
            self._size_from("x0", len(x0) if isinstance(x0, np.ndarray) and x0.ndim == 1 else 0, 2)
        x0 = _vector("x0", x0, self.nx)
        z = np.zeros(self.nz)
        z[:self.nx] = x0
        self._z_pred = z
        self._z = None
        self._L = None
        self._P_start = None if self._start_prior is None else np.diag(self._start_prior)
        self._K_kept = self._within = False
        self._engaged = not self._gated
        self.statistic = 0.0

    def correct(self, y: np.ndarray, A: np.ndarray, B: np.ndarray,
                trusted: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Measurement update with the new measurement.

        Parameters
        ----------
        y : numpy.ndarray, shape (nx,)
            Measured ``[q, qd]`` (rad, rad/s).
        A : numpy.ndarray, shape (nx, nx)
            The current step's discrete model (:func:`step_model`); used for the gain only (it
            is solved again when the model has moved by more than ``gain_tol``).
        B : numpy.ndarray, shape (nx, nj)
            Its input matrix (s^2, s).
        trusted : bool
            Skip the type and shape checks (the controller's own float64 arrays of the right
            shapes); finiteness is still checked.

        Returns
        -------
        x_hat : numpy.ndarray, shape (nx,)
            Estimated ``[q, qd]`` (rad, rad/s), read-only.
        d_hat : numpy.ndarray, shape (nj,)
            Estimated disturbance, read-only: ``d`` (rad/s^2, adds to u) for "input", ``d_y``
            (rad, adds to the measured angles) for "output", zeros for "none".

        Raises
        ------
        ParameterError
            ``y``, ``A`` or ``B`` of the wrong shape or not finite (``field`` names it), or a
            model without a stabilising gain.

        Notes
        -----
        Before any :meth:`reset`, the first call starts from ``x = y`` and a zero disturbance.
        A second call without a :meth:`predict` in between corrects the same prediction again
        (the previous measurement of the step is forgotten).
        """
        if not trusted:
            if self.nj is None:
                _check_shape("B", B, B.shape if isinstance(B, np.ndarray) and B.ndim == 2 else (0, 0))
                self._size_from("B", B.shape[0], 2)
            y = _checked_step("y", y, self.nx, "finite numbers [q, qd]", A, B, self.nj)
        elif self.nj is None:
            self._size(B.shape[1])
        self._start(y)
        if self._L is None or not _model_change(A, B, self._Ag, self._Bg) <= self.settings.gain_tol:
            self._solve_gain(A, B)
        self._K_kept = False
        z, _, starting = _update(self._z_pred, y, self._L, self._C, self._zero_M, self._zero_d, False, self._no_K,
                                 self._mem, False, self.Ts, self._start_cov(), self._r, self._P_start is not None,
                                 self.settings.gain_tol)
        return self._corrected(z, y, starting)

    def _start(self, y: np.ndarray) -> None:
        """Before any state: start from the measurement ``y`` (a ParameterError if it is not finite)."""
        if self._z_pred is None:
            if not _validate.all_finite(y):
                raise ParameterError("y", f"must be {self.nx} finite numbers [q, qd]", y)
            self.reset(y)

    def _start_cov(self) -> np.ndarray:
        """The start's covariance, or an empty placeholder for the compiled calls."""
        return self._no_K if self._P_start is None else self._P_start

    def _corrected(self, z: np.ndarray, y: np.ndarray, starting: bool) -> tuple[np.ndarray, np.ndarray]:
        """Keep the corrected estimate z (read-only) and return ``(x_hat, d_hat)``; NaN: y was not finite."""
        if math.isnan(z[0]):
            raise ParameterError("y", f"must be {self.nx} finite numbers [q, qd]", y)
        if self._gated:  # the test of d against its a posteriori covariance (the start's, while it lasts)
            P = self._P_start
            t = _statistic(z, self.nx, self._no_K if P is None else P, self._Wd)
            self.statistic = t
            self._engaged = not t < self.release_threshold if self._engaged else t >= self.engage_threshold
        if not starting:
            self._P_start = None
        z.flags.writeable = False
        self._z = z
        return z[:self.nx], (z[self.nx:] if self.nd else self._zero_d)

    def correct_blocks(self, y: np.ndarray, E: np.ndarray, phi1: np.ndarray,
                       phi2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`correct` with the model given by its blocks of eq. (16), in one compiled call.

        The controller's path (trusted arrays: float64 of the right shapes; finiteness is still
        checked). ``A = [[I, Phi1], [0, E]]``, ``B = [[Phi2], [Phi1]]`` ((nj, nj) blocks).

        Returns
        -------
        x_hat, d_hat : numpy.ndarray, shapes (nx,) and (nj,)
            As :meth:`correct`.
        A, B : numpy.ndarray, shapes (nx, nx) and (nx, nj)
            The step's model, for :meth:`predict`.
        """
        if self.nj is None:
            self._size(E.shape[0])
        x, d, _ = self.correct_step(y, E, phi1, phi2, self._zero_M, self._zero_d, shift=False)
        return (x, d, *_kernel.model_matrices(E, phi1, phi2))

    def correct_step(self, y: np.ndarray, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, M: np.ndarray,
                     g: np.ndarray, shift: bool = True,
                     K: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`correct` with the model's blocks of eq. (16), and the gravity of the plan's variables.

        The controller's path, one compiled call (trusted float64 arrays; finiteness is still
        checked). ``A = [[I, Phi1], [0, E]]``, ``B = [[Phi2], [Phi1]]`` ((nj, nj) blocks) are formed only
        when the gain is solved again. ``M`` (nj, nj) and ``g`` (nj,) (N m) are the step's mass matrix
        and gravity.

        With ``K = M^-1 N`` (nj, nj) (1/s) of the step, the prediction is first corrected for how
        the model's own dynamics changed within the last step (module docstring, "The model's
        step"), when that step was :meth:`predict_applied` after a ``correct_step`` with its K:
        the estimated disturbance is then what the controller's model of the arm misses, not the
        frozen step model's own error. Without K (or after :meth:`correct`, :meth:`predict`) the
        prediction is the step model's.

        Returns
        -------
        x_hat, d_hat : numpy.ndarray, shapes (nx,) and (nj,)
            As :meth:`correct`.
        g_plan : numpy.ndarray, shape (nj,)
            ``g - M d_hat`` for the input disturbance when ``shift`` (the torque rows
            ``tau = M v + g_plan`` in the plan's variables ``v = u + d``), else ``g`` itself.
        """
        if self.nj is None:
            self._size(E.shape[0])
        shift = shift and self._input
        if K is None:
            Kk, within = self._no_K, False
        else:
            Kk, within = K, self._within
        tol = self.settings.gain_tol
        P = self._P_start
        done = False
        if self._L is not None and self._z_pred is not None and self._blocks_g is not None:
            z, g_plan, starting, done = _measurement_step(
                E, phi1, phi2, y, self._z_pred, self._L, self._C, *self._blocks_g, tol, M, g, shift, Kk, self._mem,
                within, self.Ts, self._no_K if P is None else P, self._r, P is not None)
        if not done:
            self._start(y)
            self._solve_gain(*_kernel.model_matrices(E, phi1, phi2))
            P = self._P_start
            z, g_plan, starting = _update(self._z_pred, y, self._L, self._C, M, g, shift, Kk, self._mem, within,
                                          self.Ts, self._no_K if P is None else P, self._r, P is not None, tol)
        self._K_kept = K is not None
        self._within = False
        return (*self._corrected(z, y, starting), g_plan)

    def predict(self, u: np.ndarray, A: np.ndarray, B: np.ndarray, trusted: bool = False) -> None:
        """Time update to the next step with the applied move.

        Parameters
        ----------
        u : numpy.ndarray, shape (nj,)
            The move applied over the step (rad/s^2): the controller's ``u`` (module docstring
            on saturation). The input disturbance adds to it.
        A : numpy.ndarray, shape (nx, nx)
            The step's discrete model (the one the move was planned on).
        B : numpy.ndarray, shape (nx, nj)
        trusted : bool
            Skip the type and shape checks (as in :meth:`correct`).

        Raises
        ------
        ParameterError
            ``u``, ``A`` or ``B`` of the wrong shape or not finite, or no state yet (``"x0"``:
            call :meth:`reset` or :meth:`correct` first).

        Notes
        -----
        Without a :meth:`correct` since the last prediction (a missed measurement) it predicts
        from the last prediction.
        """
        if not trusted:
            u = _checked_step("u", u, self.nj, "finite numbers (rad/s^2)", A, B, self.nj)
        z_pred = _predict(self._last_state(), u, A, B, self._input)
        if math.isnan(z_pred[0]):
            for name, a in (("u", u), ("A", A), ("B", B)):
                if not _validate.all_finite(a):
                    raise ParameterError(name, "must be finite", a)
            raise ParameterError("x0", "the prediction overflowed (the state or disturbance estimate diverged)")
        if self._P_start is not None:
            _propagate(self._P_start, self.augmented(A, B)[0], self._q)
        self._z_pred = z_pred
        self._z = None
        self._K_kept = self._within = False

    def predict_applied(self, u: np.ndarray, tau: np.ndarray, M: np.ndarray, g: np.ndarray, tau_max: np.ndarray,
                        shift: np.ndarray, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray) -> None:
        """:meth:`predict` with the move the actuators apply when they saturate the planned torque.

        The controller's path (trusted float64 arrays), with the step's model by its blocks
        ``E``, ``phi1``, ``phi2`` (nj, nj) of eq. (16) (as :meth:`correct_step`). The planned torque
        is ``tau = M v + g`` with ``v = u + shift``; when some ``|tau_j| > tau_max_j`` the move is
        ``M^-1 (clip(tau, +-tau_max) - g) - shift`` instead of ``u`` (anti-windup: with the
        planned move the saturation looks like a disturbance). Vectors (nj,), M (nj, nj).
        """
        P = self._P_start
        z_pred = _predict_applied(self._last_state(), u, tau, M, g, tau_max, shift, E, phi1, phi2, self._input,
                                  self._mem, self._no_K if P is None else P, self._q, P is not None)
        if math.isnan(z_pred[0]):
            for name, a in (("u", u), ("tau", tau), ("M", M), ("g", g), ("E", E), ("phi1", phi1), ("phi2", phi2)):
                if not _validate.all_finite(a):
                    raise ParameterError(name, "must be finite", a)
            raise ParameterError("x0", "the prediction overflowed (the state or disturbance estimate diverged)")
        self._z_pred = z_pred
        self._z = None
        self._within = self._K_kept  # the next correct_step corrects for this step (its K, torque and move)
        self._K_kept = False

    def _last_state(self) -> np.ndarray:
        """What a time update starts from: the corrected estimate, else the last prediction."""
        z = self._z if self._z is not None else self._z_pred
        if z is None:
            raise ParameterError("x0", "the estimator has no state yet: call reset(x0) or correct(y) first")
        return z

    @property
    def state(self) -> np.ndarray | None:
        """The latest estimate ``z = [x, d]`` (nz,): the corrected one, else the prediction; ``None`` before any."""
        z = self._z if self._z is not None else self._z_pred
        return None if z is None else z.copy()


def _vector(name: str, value: object, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, f"must be {n} finite numbers, got {value!r}", value) from exc
    if arr.shape != (n,) or not _validate.all_finite(arr):
        raise ParameterError(name, f"must be {n} finite numbers, got shape {arr.shape}", value)
    return arr


def _checked_step(name: str, v: object, n: int | None, what: str, A: object, B: object, nj: int | None) -> np.ndarray:
    """The vector ``v`` (n,) of an untrusted :meth:`KalmanEstimator.correct` / ``predict`` call, A and B checked.

    ``n`` and ``nj`` None: the estimator has no size yet (a :meth:`KalmanEstimator.predict` before any state).
    """
    if n is None:
        raise ParameterError("x0", "the estimator has no state yet: call reset(x0) or correct(y) first")
    if not isinstance(v, np.ndarray) or v.dtype != np.float64:
        v = _vector(name, v, n)
    elif v.shape != (n,):
        raise ParameterError(name, f"must be {n} {what}, got shape {v.shape}", v)
    _check_shape("A", A, (2 * nj, 2 * nj))
    _check_shape("B", B, (2 * nj, nj))
    return v


def _check_shape(name: str, a: object, shape: tuple[int, int]) -> None:
    if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != np.float64:
        got = a.shape if isinstance(a, np.ndarray) else type(a).__name__
        raise ParameterError(name, f"must be a float array of shape {shape}, got {got}", a)
