"""The default estimator does not make tracking worse: members of the class of docs/results/estimator_class.md.

Each member is a shipped problem file with its ``[simulation]`` changed (an unknown payload, a
plant mass scale, measurement noise), run with the estimator a problem file gives by default and
with ``disturbance = "off"`` (the paper's controller), through the study's own run
(:func:`solvers_bench.study_estimator.run_one`). The comparison is of the two runs, no figure is
written here: the estimator's worst error of the whole run (the first hold counting like any other
part) is at most the one without it, and without noise its after-motion offset (0.3 s after the
motion) is within the target of the offset-free tests (:data:`AFTER_TARGET_MM`). The estimator's
gate (``mpcarm/control/estimation.py``, "The gate"): without a disturbance the run with the
estimator is the run without it, bit for bit; with one it is the ungated estimator's run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpcarm.problem import problem_from_dict
from mpcarm.simulation import simulate
from solvers_bench.grid import problem_path, truncate
from solvers_bench.study_estimator import AFTER_TARGET_MM, _file_data, run_one

MEMBERS = {
    "issue": ("paper_demo", 0.25, 1.1, 1e-4),  # the payload and mass error with noise, the filter told the noise
    "heavy": ("paper_demo", 0.5, 1.2, 0.0),  # the heaviest payload and mass error, no noise
    "mass": ("paper_demo", 0.0, 0.9, 1e-4),  # a mass error alone, with noise
    "shipped": ("paper_demo_payload", 0.25, 1.0, 0.0),  # the shipped payload demo as it stands
    "small mass": ("paper_demo", 0.0, 1.05, 0.0),  # small disturbances: the gate engages, the offset goes
    "small payload": ("paper_demo", 0.05, 1.0, 0.0),
}


def _run(problem: str, payload: float, scale: float, noise: float, estimator: str) -> dict:
    row = run_one({"run": f"{problem}-{estimator}", "problem": problem, "solver": "", "payload": payload,
                   "mass_scale": scale, "noise_q": noise, "seed": 1, "estimator": estimator})
    assert row["status"] == "ok", row
    return row


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, dict]]:
    """Every member's two runs (on, off), run once for the module."""
    return {name: {est: _run(*member, est) for est in ("on", "off")} for name, member in MEMBERS.items()}


@pytest.mark.parametrize("name", sorted(MEMBERS))
def test_the_estimator_does_not_make_the_worst_error_larger(runs: dict, name: str) -> None:
    on, off = runs[name]["on"], runs[name]["off"]
    assert on["cartesian_max_mm"] <= off["cartesian_max_mm"], (name, on, off)
    assert on["cartesian_rms_mm"] <= off["cartesian_rms_mm"], (name, on, off)


@pytest.mark.parametrize("name", sorted(n for n, m in MEMBERS.items() if m[3] == 0.0))
def test_without_noise_the_after_motion_offset_is_removed(runs: dict, name: str) -> None:
    on, off = runs[name]["on"], runs[name]["off"]
    assert on["after_motion_mm"] <= AFTER_TARGET_MM < off["after_motion_mm"], (name, on, off)


@pytest.mark.slow
def test_the_fast_move_with_the_heaviest_member_and_its_constrained_solver() -> None:
    """limits_fast_move (clarabel, torque-limited base) with 0.5 kg and masses x1.2: the member whose
    offset settles last after the motion."""
    on, off = (_run("limits_fast_move", 0.5, 1.2, 0.0, est) for est in ("on", "off"))
    assert on["cartesian_max_mm"] <= off["cartesian_max_mm"], (on, off)
    assert on["after_motion_mm"] <= AFTER_TARGET_MM, on


def _short_run(problem: str, payload: float, scale: float, noise: float, estimator: str, steps: int = 120):
    """The first ``steps`` steps of a member (the first hold and the start of the motion).

    ``estimator``: "on" (the default, gated), "ungated" (``gate = 1``) or "off".
    """
    data = _file_data(problem)
    data["simulation"] = dict(data.get("simulation", {}), payload=payload, mass_scale=scale, noise_q=noise,
                              noise_qd=10 * noise, seed=3)
    if estimator == "off":
        data["estimator"] = {"disturbance": "off"}
    path = problem_path(problem)
    p = problem_from_dict(data, source=str(path), base_dir=path.parent)
    if estimator == "ungated":
        p = dataclasses.replace(p, estimator=dataclasses.replace(p.estimator, gate=1.0))
    return simulate(p, reference=truncate(p.make_reference(), steps))


@pytest.mark.parametrize("noise", [0.0, 1e-4])
def test_without_a_disturbance_the_run_is_the_estimator_off_run(noise: float) -> None:
    on, off = (_short_run("paper_demo", 0.0, 1.0, noise, est) for est in ("on", "off"))
    np.testing.assert_array_equal(on.q, off.q)
    np.testing.assert_array_equal(on.tau_planned, off.tau_planned)
    if noise:  # and the ungated estimator's is another (it plans from the filtered noise)
        assert not np.array_equal(_short_run("paper_demo", 0.0, 1.0, noise, "ungated").q, on.q)


def test_with_a_small_disturbance_the_run_is_the_ungated_estimators() -> None:
    # a 5 % mass error is significant at the first sample that sees it (after the first step, where
    # both plan from the measurement with d = 0): the gate engages there
    on, ungated = (_short_run("paper_demo", 0.0, 1.05, 1e-5, est) for est in ("on", "ungated"))
    np.testing.assert_array_equal(on.q, ungated.q)
    np.testing.assert_array_equal(on.tau_planned, ungated.tau_planned)


@pytest.mark.slow
def test_the_fast_move_without_a_disturbance_is_the_estimator_off_run() -> None:
    """limits_fast_move (clarabel), the nominal member without noise: on the table before the gate,
    the estimator's worst error was larger there by the remainder of its within-step prediction."""
    on, off = (_run("limits_fast_move", 0.0, 1.0, 0.0, est) for est in ("on", "off"))
    assert on["cartesian_max_mm"] == off["cartesian_max_mm"] and on["cartesian_rms_mm"] == off["cartesian_rms_mm"]


def test_the_static_offset_is_the_rest_state_of_the_lq_law_that_ignores_the_disturbance() -> None:
    """:func:`static_offset` against the closed loop run to rest, its gain from SciPy's DARE."""
    import scipy.linalg

    from mpcarm.control import _kernel
    from mpcarm.control.estimation import static_offset
    from mpcarm.model import PaperArmModel

    model, Ts = PaperArmModel(), 0.01
    q, qy, qu = np.array([0.3, 0.8, -0.6, 0.4, 0.2]), np.full(5, 30.0), np.full(5, 0.05)
    M, N, _ = model.terms(q, np.zeros(5))
    E, phi1, phi2 = _kernel.zoh_blocks(-np.linalg.solve(M, N), Ts)
    A, B = _kernel.model_matrices(E, phi1, phi2)
    Q = np.zeros((10, 10))
    Q[:5, :5] = np.diag(qy**2)
    R = np.diag(qu**2)
    P = scipy.linalg.solve_discrete_are(A, B, Q + 1e-9 * 900 * np.eye(10), R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    d = np.array([0.02, -0.05, 0.01, 0.03, -0.01])
    x = np.zeros(10)
    for _ in range(20000):
        x = A @ x + B @ (-K @ x + d)
    np.testing.assert_allclose(static_offset(E, phi1, phi2, qy, qu, d), x, rtol=1e-6, atol=1e-12)


@pytest.mark.slow
def test_a_disturbance_below_the_offset_tolerance_is_left_as_the_estimator_off_run_leaves_it() -> None:
    """limits_fast_move without noise, plant masses x0.998: the mass error is significant but its offset is
    below ``offset_tol``. Without the materiality test the compensated run lost to the estimator-off run
    here (the small error's own offset happened to cancel part of the nominal controller's worst error)."""
    on, off = (_run("limits_fast_move", 0.0, 0.998, 0.0, est) for est in ("on", "off"))
    assert on["cartesian_max_mm"] == off["cartesian_max_mm"] and on["cartesian_rms_mm"] == off["cartesian_rms_mm"]
    assert on["after_motion_mm"] <= AFTER_TARGET_MM


def test_the_materiality_tests_frame_must_be_one_of_the_models() -> None:
    from mpcarm import Arm
    from mpcarm.control.estimation import EstimatorSettings
    from mpcarm.control.mpc import MPC
    from mpcarm.exceptions import ParameterError

    with pytest.raises(ParameterError, match="estimator.frame.*'Q' is not a frame") as err:
        MPC(Arm.default(), estimator=EstimatorSettings(frame="Q"))
    assert isinstance(err.value, ValueError)
    with pytest.raises(ParameterError, match="offset_tol"):
        EstimatorSettings(offset_tol=-1.0)
