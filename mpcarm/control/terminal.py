"""Terminal ingredients: the terminal cost of the step's model (DARE) and its target.

The paper's criterion (18) stops at the horizon. Over a finite horizon nothing makes the plan care
what happens after it, which is why tight rate limits can drive the closed loop unstable
(docs/mpc.md, "Terminal cost"). The standard remedy (Rawlings, Mayne & Diehl, *Model Predictive
Control*, 2017, ch. 2) adds the cost-to-go of the unconstrained infinite-horizon problem: for the
frozen model ``x+ = A x + B u`` and the stage cost ``|qy q+|^2 + |qu u|^2`` the cost-to-go from
``x_N`` is ``x_N' P_N x_N`` with

    P_N = P - C' Q_y C,     P = DARE(A, B, C' Q_y C, Q_u),

``P`` the stabilising solution of the discrete algebraic Riccati equation. (The stage cost weighs
the *next* output, so the first term of the standard LQ cost, ``x_N' C'Q_y C x_N``, already is the
last stage's and is taken off.) With it, the MPC's value function equals the infinite-horizon
one wherever no limit binds after the horizon, which is the classical stability argument for the
frozen model: the optimal cost decreases along the model's trajectories.

:func:`dare` solves the equation by the structure-preserving doubling algorithm (Chu, Fan, Lin &
Wang, "Structure-preserving algorithms for periodic discrete-time algebraic Riccati equations",
Int. J. Control 77, 2004; SDA), compiled, because the model changes every step and
``scipy.linalg.solve_discrete_are`` (a generalised Schur method, the tests' reference) costs more
than a whole qr step at these sizes.

With a rate limit on u that the reference cannot follow the unconstrained cost-to-go is not
enough (docs/mpc.md): :func:`rate_terminal_weight` is the cost-to-go of a continuation that moves
the input at a quadratic rate penalty, on ``[x_N; u_{N-1}]``, with the penalty of :func:`rate_weight`.
It is used only where the rate limit is tight against what the reference asks
(:func:`rate_limit_tight`); with a looser limit the plain weight is the cost-to-go (the limit does
not bind beyond the horizon), and the rate-aware one, whose continuation pays a rate penalty that
the horizon's stages do not, only makes each step's plan differ more from the last one's shifted
(a poorer warm start, which first-order solvers pay for in iterations).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mpcarm.control._kernel import blocks_change, model_matrices
from mpcarm.exceptions import ParameterError
from mpcarm.qp.square_root import psd_root

TERMINALS = ("auto", "none", "dare")
"""``terminal`` settings: "auto" is "dare" (this module's terminal cost) for the constrained
backends and "none" (the paper's criterion) for "qr"."""

Q_REGULARISATION = 1e-9
"""Added to the state weight (relative to its largest entry) so that a joint with ``qy = 0`` is
still detectable; it changes P by a relative 1e-9."""


@njit(cache=True)
def _solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` by Gaussian elimination with partial pivoting (A square, small)."""
    n = A.shape[0]
    m = B.shape[1]
    a = A.copy()
    b = B.copy()
    for k in range(n):
        p = k
        big = abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > big:
                big = abs(a[i, k])
                p = i
        if big == 0.0:
            raise np.linalg.LinAlgError("singular matrix in the doubling algorithm")
        if p != k:
            for j in range(n):
                a[k, j], a[p, j] = a[p, j], a[k, j]
            for j in range(m):
                b[k, j], b[p, j] = b[p, j], b[k, j]
        piv = a[k, k]
        for i in range(k + 1, n):
            f = a[i, k] / piv
            if f != 0.0:
                for j in range(k, n):
                    a[i, j] -= f * a[k, j]
                for j in range(m):
                    b[i, j] -= f * b[k, j]
    for k in range(n - 1, -1, -1):
        for j in range(m):
            s = b[k, j]
            for i in range(k + 1, n):
                s -= a[k, i] * b[i, j]
            b[k, j] = s / a[k, k]
    return b


@njit(cache=True)
def _sda(A: np.ndarray, G: np.ndarray, H: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, int]:
    """The doubling iteration: returns (P, iterations); iterations = -1 when it did not converge."""
    n = A.shape[0]
    Ak = A.copy()
    Gk = G.copy()
    Hk = H.copy()
    eye = np.eye(n)
    for it in range(max_iter):
        W = eye + Gk @ Hk
        WA = _solve(W, Ak)  # W^-1 A
        WG = _solve(W, Gk)  # W^-1 G
        Gn = Gk + Ak @ WG @ Ak.T
        Hn = Hk + Ak.T @ Hk @ WA
        An = Ak @ WA
        diff = 0.0
        size = 0.0
        for i in range(n):
            for j in range(n):
                diff = max(diff, abs(Hn[i, j] - Hk[i, j]))
                size = max(size, abs(Hn[i, j]))
        Ak = An
        Gk = 0.5 * (Gn + Gn.T)
        Hk = 0.5 * (Hn + Hn.T)
        if diff <= tol * size:  # relative: the filter's P is of the size of the noise variances
            return Hk, it + 1
        if not np.isfinite(diff):
            return Hk, -1
    return Hk, -1


def dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-12,
         max_iter: int = 60) -> np.ndarray:
    """The stabilising solution P of ``P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q``.

    Parameters
    ----------
    A : numpy.ndarray, shape (n, n)
    B : numpy.ndarray, shape (n, m)
    Q : numpy.ndarray, shape (n, n)
        Symmetric positive semidefinite; (A, Q) detectable.
    R : numpy.ndarray, shape (m, m)
        Symmetric positive definite.
    tol : float
        Relative change of P at which the doubling stops (it converges quadratically).
    max_iter : int

    Raises
    ------
    numpy.linalg.LinAlgError
        No stabilising solution found (the doubling diverged or did not converge).
    """
    A = np.ascontiguousarray(A, dtype=float)
    G = np.ascontiguousarray(B @ np.linalg.solve(R, B.T), dtype=float)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(G)) and np.all(np.isfinite(Q))):
        raise np.linalg.LinAlgError("the Riccati equation's data are not finite")
    P, it = _sda(A, 0.5 * (G + G.T), np.ascontiguousarray(0.5 * (Q + Q.T), dtype=float), tol, max_iter)
    if it < 0 or not np.all(np.isfinite(P)):
        raise np.linalg.LinAlgError("the Riccati equation of the terminal cost has no stabilising solution "
                                    "(doubling did not converge)")
    return P


def terminal_weight(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, qy: np.ndarray, qu: np.ndarray) -> np.ndarray:
    """``P_N`` (nx, nx) of the frozen linear-like model (module docstring).

    Parameters
    ----------
    E, phi1, phi2 : numpy.ndarray, shape (nj, nj)
        Blocks of the model (16): ``A = [[I, Phi1], [0, E]]``, ``B = [[Phi2], [Phi1]]``.
    qy, qu : numpy.ndarray, shape (nj,)
        Square-root weights of the criterion (18).
    """
    P, Qy, _, _, _ = lq_solution(E, phi1, phi2, qy, qu)
    return P - Qy


def lq_solution(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, qy: np.ndarray, qu: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The infinite-horizon LQ problem of the frozen model with the criterion's weights.

    Returns ``(P, Qy, A, B, R)``: the DARE's stabilising solution (nx, nx) for the state weight
    ``Qy = diag(qy^2)`` on the angles (regularised by :data:`Q_REGULARISATION`) and ``R = diag(qu^2)``,
    with the model's ``A`` (nx, nx) and ``B`` (nx, nj) (eq. 16).
    """
    nj = len(qy)
    A, B = model_matrices(E, phi1, phi2)
    Qy = np.zeros((2 * nj, 2 * nj))
    Qy[:nj, :nj] = np.diag(qy**2)
    Q = Qy.copy()
    Q[np.diag_indices(2 * nj)] += Q_REGULARISATION * max(float(np.max(qy**2)), 1.0)
    R = np.diag(qu**2)
    return dare(A, B, Q, R), Qy, A, B, R


def rate_terminal_weight(E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, qy: np.ndarray, qu: np.ndarray,
                         r_du: np.ndarray) -> np.ndarray:
    """``P_N`` (nx + nj, nx + nj) on ``[x_N; u_{N-1}]``: the cost-to-go of a rate-penalised continuation.

    Beyond the horizon the input moves by ``du`` per step, ``u_i = u_{i-1} + du_i``, at the stage
    cost ``|qy q_{i+1}|^2 + |qu u_i|^2 + |r_du du_i|^2``. In the state ``xi = [x; u_prev]`` the
    stage cost weighs the next state only (plus ``du``), so the cost-to-go from ``xi_N`` is
    ``xi_N' (P - Q_a) xi_N`` with ``P = DARE(A_a, B_a, Q_a, diag(r_du^2))``,
    ``A_a = [[A, B], [0, I]]``, ``B_a = [[B], [I]]``, ``Q_a = blkdiag(C' Q_y C, Q_u)``.

    Parameters
    ----------
    E, phi1, phi2 : numpy.ndarray, shape (nj, nj)
    qy, qu : numpy.ndarray, shape (nj,)
    r_du : numpy.ndarray, shape (nj,)
        Square-root weight of the input's rate beyond the horizon (s^2/rad per step).
    """
    nj = len(qy)
    nx = 2 * nj
    Am, Bm = model_matrices(E, phi1, phi2)
    A = np.zeros((nx + nj, nx + nj))  # [[A, B], [0, I]]
    A[:nx, :nx], A[:nx, nx:], A[nx:, nx:] = Am, Bm, np.eye(nj)
    B = np.concatenate([Bm, np.eye(nj)])
    Qa = np.zeros((nx + nj, nx + nj))
    Qa[:nj, :nj] = np.diag(qy**2)
    Qa[nx:, nx:] = np.diag(qu**2)
    Q = Qa.copy()
    Q[np.diag_indices(nx + nj)] += Q_REGULARISATION * max(float(np.max(qy**2)), 1.0)
    P = dare(A, B, Q, np.diag(np.asarray(r_du, dtype=float) ** 2))
    return P - Qa


RATE_WEIGHT = 0.1
"""Factor of the rate-aware terminal cost's penalty, ``r_du = RATE_WEIGHT max(qy) / du_max``: the
value of the measured grid of docs/mpc.md (larger tracks worse, much smaller fails to stabilise
the tightest limits)."""


def rate_weight(weights: object, limits: object) -> np.ndarray | None:
    """``r_du`` (nj,) of the rate-aware terminal cost, or None without a rate limit (``du_max``)."""
    du_max = getattr(limits, "du_max", None)
    if du_max is None:
        return None
    return RATE_WEIGHT * float(np.max(weights.qy)) / np.asarray(du_max, dtype=float)


RATE_MARGIN = 4.0
"""The rate limit is tight (:func:`rate_limit_tight`) when some joint's ``du_max`` is below this
factor times the change per step of the acceleration its reference asks for. The plain weight loses
the closed loop only where ``du_max`` is about that demand or below; the factor leaves room above
it for the feedback's own moves, which change faster than the reference's where other limits bind
(the measured boundary: ``python -m solvers_bench.rate_terminal``, docs/results/rate_terminal.md)."""


def reference_rate_demand(w: np.ndarray, Ts: float) -> np.ndarray | None:
    """Per joint, the largest change per step of the acceleration a reference window asks for.

    ``max_i |w_{i+3} - 3 w_{i+2} + 3 w_{i+1} - w_i| / Ts^2`` (rad/s^2 per step): the third
    difference of the angles, the change of their second difference ``(w_{i+1} - 2 w_i +
    w_{i-1}) / Ts^2``. Up to the model's speed terms (``u = qdd + M^-1 N qd``, small at these
    speeds) it is the change per step of the moves that follow the reference, what ``du_max`` bounds.

    Parameters
    ----------
    w : numpy.ndarray, shape (N, nj)
        Joint-angle references of consecutive steps (rad).
    Ts : float
        Sampling period (s).

    Returns
    -------
    numpy.ndarray of shape (nj,), or None
        None when the window has fewer than 4 samples (no third difference).
    """
    w = np.asarray(w, dtype=float)
    if w.ndim != 2 or w.shape[0] < 4:
        return None
    return np.abs(np.diff(w, 3, axis=0)).max(axis=0) / Ts**2


def rate_limit_tight(w: np.ndarray, du_max: np.ndarray | None, Ts: float, margin: float = RATE_MARGIN) -> bool:
    """Whether the rate limit is tight against the reference window ``w``: the rate-aware weight's case.

    True when some joint's ``du_max`` is below ``margin`` times the window's demand
    (:func:`reference_rate_demand`), and when the window is too short to tell (fewer than 4
    samples: the rate-aware weight is the one that is stable either way). False without a rate
    limit. ``margin = inf`` is always tight, ``margin = 0`` never.

    Parameters
    ----------
    w : numpy.ndarray, shape (N, nj)
    du_max : numpy.ndarray of shape (nj,), or None
        The rate limit (rad/s^2 per step).
    Ts : float
    margin : float
        :data:`RATE_MARGIN` by default.
    """
    if du_max is None:
        return False
    if margin == np.inf:
        return True
    demand = reference_rate_demand(w, Ts)
    if demand is None:
        return True
    return bool(np.any(np.asarray(du_max, dtype=float) < margin * demand))


class TerminalWeight:
    """``P_N`` of each step, solved again only when the model has moved by more than ``tol``.

    The model changes every step, slowly. The weight is the exact DARE solution (of
    :func:`terminal_weight`, or :func:`rate_terminal_weight` with ``r_du`` and :attr:`rate_aware`)
    of the model it was last solved for, and that model differs from the step's by at most ``tol``
    relative to the largest entry of each of its blocks ``E``, ``Phi1``, ``Phi2``; ``tol = 0`` solves
    it at every step (the step's own DARE). :attr:`solves` counts the solutions. When the equation
    has no stabilising solution at a step, the last weight is kept (:attr:`failures` counts those
    steps); at the first step of a run that is a :class:`mpcarm.ParameterError`.

    With ``r_du`` the weight is (nx + nj, nx + nj) on ``[x_N; u_{N-1}]`` whichever of the two it is:
    the rate-aware one when :attr:`rate_aware`, else the plain one with zeros on ``u_{N-1}``, so that
    the controller can switch to the rate-aware weight within a run without changing its QP's
    layout. Switching solves the weight again at the next call.

    Parameters
    ----------
    qy, qu : numpy.ndarray, shape (nj,)
        Square-root weights of the criterion (18).
    r_du : numpy.ndarray or None, shape (nj,)
        Rate weight of the rate-aware cost; None for the plain one (nx, nx).
    tol : float
        Relative change of the model that triggers a new solution, >= 0.
    rate_aware : bool, optional
        The initial :attr:`rate_aware` (default: True with ``r_du``).
    """

    def __init__(self, qy: np.ndarray, qu: np.ndarray, r_du: np.ndarray | None = None, tol: float = 1e-3,
                 rate_aware: bool | None = None) -> None:
        self.qy, self.qu, self.r_du = qy, qu, r_du
        if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and np.isfinite(tol) and tol >= 0):
            raise ParameterError("terminal_tol", f"must be a finite number >= 0, got {tol!r}", tol)
        self.tol = float(tol)
        self._rate_aware = r_du is not None if rate_aware is None else bool(rate_aware)
        if self._rate_aware and r_du is None:
            raise ParameterError("rate_aware", "the rate-aware weight needs a rate weight r_du", rate_aware)
        self.solves = 0
        self.failures = 0
        self._model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._P: np.ndarray | None = None
        self.root: np.ndarray | None = None
        """``R`` with ``R' R`` the last weight returned (:func:`mpcarm.qp.square_root.psd_root`), solved with it."""

    @property
    def rate_aware(self) -> bool:
        """The rate-aware weight (True) or the plain one (False); settable only with ``r_du``."""
        return self._rate_aware

    @rate_aware.setter
    def rate_aware(self, value: bool) -> None:
        value = bool(value)
        if value and self.r_du is None:
            raise ParameterError("rate_aware", "the rate-aware weight needs a rate weight r_du", value)
        if value != self._rate_aware:
            self._rate_aware = value
            self._model = None  # solved again at the next call

    def _solve(self, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The weight of these blocks and its root."""
        if self.r_du is not None and self._rate_aware:
            P = rate_terminal_weight(E, phi1, phi2, self.qy, self.qu, self.r_du)
            if not np.all(np.isfinite(P)):
                raise np.linalg.LinAlgError("non-finite solution")
            return P, psd_root(P)
        P = terminal_weight(E, phi1, phi2, self.qy, self.qu)
        if not np.all(np.isfinite(P)):
            raise np.linalg.LinAlgError("non-finite solution")
        root = psd_root(P)
        if self.r_du is None:
            return P, root
        n, nj = P.shape[0], len(self.r_du)  # the plain weight on [x_N; u_{N-1}]: zeros on u_{N-1}
        P_pad, root_pad = np.zeros((n + nj, n + nj)), np.zeros((n + nj, n + nj))
        P_pad[:n, :n], root_pad[:n, :n] = P, root
        return P_pad, root_pad

    def __call__(self, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray) -> np.ndarray:
        """``P_N`` for the step's blocks, (nx, nx), or (nx + nj, nx + nj) with ``r_du``."""
        m = self._model
        if m is None or self._P is None or not blocks_change(E, phi1, phi2, *m) <= self.tol:
            try:
                P, root = self._solve(E, phi1, phi2)
            except np.linalg.LinAlgError as exc:
                if self._P is not None:  # keep the weight of the last model that had one
                    self.failures += 1
                    return self._P
                raise ParameterError("terminal", "the terminal cost's Riccati equation has no stabilising "
                                     f"solution at this state with these weights and Ts ({exc}); use "
                                     "terminal='none' or less extreme weights", "dare") from exc
            self._P = P
            self.root = root
            self._model = (E.copy(), phi1.copy(), phi2.copy())
            self.solves += 1
        return self._P


def check_terminal(value: object) -> str:
    """The ``terminal`` setting, or :class:`mpcarm.ParameterError`."""
    if not isinstance(value, str) or value not in TERMINALS:
        raise ParameterError("terminal", f"must be one of {', '.join(TERMINALS)}, got {value!r}", value)
    return value
