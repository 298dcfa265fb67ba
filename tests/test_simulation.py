"""Closed-loop simulation: plant accuracy, energy, saturation, summary, files, paper targets."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mpcarm import Arm
from mpcarm.problem import load_problem
from mpcarm.references import make_reference
from mpcarm.simulation import Plant, simulate
from solvers_bench.grid import truncate

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
REQUIRED_KEYS = {
    "solver", "horizon", "Ts", "cartesian_rms_mm", "cartesian_max_mm", "joint_rms_rad", "joint_max_rad",
    "max_abs_tau", "tau_limit_excess", "qd_limit_excess", "q_limit_excess", "step_ms", "fallbacks",
}


@pytest.fixture(scope="module")
def demo():
    return load_problem(PROBLEMS / "paper_demo.toml")


@pytest.fixture(scope="module")
def demo_run(demo):
    return simulate(demo)


def test_plant_matches_a_tight_adaptive_integrator():
    arm = Arm.default()
    plant = Plant(arm, Ts=0.01, substeps=4)
    x = np.concatenate([[0.2, -0.5, 1.1, 0.3, 0.1], [0.3, -0.2, 0.4, 0.1, 0.5]])
    tau = np.array([1.0, -20.0, 8.0, 1.0, 0.1])
    xs, est = [x], []
    for _ in range(20):
        x, e = plant.step(x, tau)
        xs.append(x)
        est.append(e)

    def f(t, z):
        return np.concatenate([z[5:], arm.forward_dynamics(z[:5], z[5:], tau)])

    ref = solve_ivp(f, (0, 0.2), xs[0], method="DOP853", rtol=1e-12, atol=1e-13, t_eval=[0.2])
    err = np.max(np.abs(xs[-1] - ref.y[:, -1]))
    assert err < 1e-7
    # The Richardson estimate is of the right size: the accumulated true error lies
    # within an order of magnitude of the summed local estimates.
    assert 0.1 * sum(est) <= err <= 10 * sum(est)


def test_compiled_rk4_is_rk4_of_the_plant_derivative():
    # Plant._rk4 runs compiled; it must be the classical RK4 of eq. (12) as Plant.derivative states it.
    plant = Plant(Arm.default().with_payload(0.3), Ts=0.01, substeps=3)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, tau = rng.normal(size=10), rng.normal(size=5) * 10
        z, h = x.copy(), plant.Ts / 3
        for _ in range(3):
            k1 = plant.derivative(z, tau)
            k2 = plant.derivative(z + 0.5 * h * k1, tau)
            k3 = plant.derivative(z + 0.5 * h * k2, tau)
            k4 = plant.derivative(z + h * k3, tau)
            z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        np.testing.assert_allclose(plant._rk4(x, tau, 3), z, rtol=1e-13, atol=1e-13)


def test_plant_conserves_energy_in_free_motion():
    # tau = 0, no friction: energy is conserved up to the integrator's error, which falls
    # with the fourth power of the substep (RK4).
    arm = Arm.default().with_payload(0.25)
    x0 = np.concatenate([[0.0, -0.3, 0.9, 0.0, 0.0], [0.8, -0.6, 0.9, 1.0, 1.5]])
    e0 = arm.energy(x0[:5], x0[5:])
    drift = []
    for substeps in (2, 4):
        plant = Plant(arm, Ts=0.01, substeps=substeps)
        x = x0
        for _ in range(100):  # 1 s of free swinging under gravity, speeds up to ~9 rad/s
            x, _ = plant.step(x, np.zeros(5))
        drift.append(abs(arm.energy(x[:5], x[5:]) - e0))
    assert drift[1] < 1e-7 * abs(e0)
    assert drift[1] < drift[0] / 8


def test_paper_demo_meets_the_tracking_targets(demo_run):
    s = demo_run.summary()
    assert s["cartesian_rms_mm"] <= 0.5
    assert s["cartesian_max_mm"] <= 2.0
    assert s["integration_error_max"] < 1e-8
    assert s["tau_limit_excess"] <= 0 and s["qd_limit_excess"] <= 0 and s["q_limit_excess"] <= 0
    assert REQUIRED_KEYS <= set(s)
    # independent recomputation of the Cartesian error from the saved joint trajectory
    arm = Arm.default()
    y = arm.operation_coordinates(demo_run.q, "T")
    e = np.linalg.norm(y[:, :3] - demo_run.reference.y[: len(y), :3], axis=1)
    assert s["cartesian_max_mm"] == pytest.approx(1e3 * e.max(), rel=1e-9)


@pytest.mark.slow
def test_paper_demo_with_unknown_payload_stays_within_5mm():
    p = load_problem(PROBLEMS / "paper_demo_payload.toml")
    assert p.simulation.payload == 0.25 and p.simulation.controller_payload == 0.0
    s = simulate(p).summary()
    assert s["cartesian_max_mm"] <= 5.0


def test_saturation_and_limit_excess(demo, demo_run):
    # Tight torque limits: the plan exceeds them, the applied torque is clipped to them.
    tau_max = np.array([216.0, 8.0, 81.5, 20.7, 15.0])
    p = replace(demo, limits=replace(demo.limits, tau_max=tau_max))
    r = simulate(p, horizon=10, reference=demo_run.reference)
    s = r.summary()
    assert s["tau_limit_excess"] > 0
    assert np.all(np.abs(r.tau_applied) <= tau_max + 1e-12)
    assert s["tau_limit_excess"] == pytest.approx(np.max(np.abs(r.tau_planned) - tau_max))


def test_noise_is_seeded_and_mismatch_changes_the_plant(demo, demo_run):
    noisy = replace(demo, simulation=replace(demo.simulation, noise_q=1e-4, seed=3))
    a = simulate(noisy, horizon=5, reference=demo_run.reference)
    b = simulate(noisy, horizon=5, reference=demo_run.reference)
    np.testing.assert_array_equal(a.q, b.q)
    c = simulate(replace(noisy, simulation=replace(noisy.simulation, seed=4)), horizon=5,
                 reference=demo_run.reference)
    assert not np.array_equal(a.q, c.q)
    heavy = replace(demo, simulation=replace(demo.simulation, mass_scale=1.2))
    assert heavy.plant_arm().masses[0] == pytest.approx(1.2 * demo.arm.masses[0])
    assert heavy.controller_arm().masses[0] == demo.arm.masses[0]


def test_save_writes_npz_and_summary(demo_run, tmp_path):
    npz, summ = demo_run.save(tmp_path / "out")
    data = np.load(npz)
    np.testing.assert_array_equal(data["q"], demo_run.q)
    assert data["tau_planned"].shape == (len(demo_run.t) - 1, 5)
    s = json.loads(summ.read_text())
    assert REQUIRED_KEYS <= set(s)
    assert set(s["step_ms"]) >= {"median", "p99", "max"}
    assert not list((tmp_path / "out").glob("*.tmp"))


def _documented_keys(doc: str) -> set[str]:
    """The backticked names in the first cell of each row of the summary table of docs/simulation.md."""
    import re

    table = doc.split("`summary.json` keys:", 1)[1].split("\n\n", 2)[1]
    return {name for line in table.splitlines() if line.startswith("| ")
            for name in re.findall(r"`([^`]+)`", line.split("|")[1])}


def test_every_summary_key_is_documented():
    """Every key of ``summary()`` on a real short run appears in the summary table of docs/simulation.md."""
    p = load_problem(PROBLEMS / "paper_demo.toml")
    ref = make_reference(Arm(p.controller_arm()), p.path, p.path_limits, Ts=p.Ts, hold_start=p.hold_start,
                         hold_end=p.hold_end)
    keys = set(simulate(p, horizon=5, reference=truncate(ref, 15)).summary())
    documented = _documented_keys((PROBLEMS.parent / "docs" / "simulation.md").read_text())
    assert keys - documented == set()


def test_inaccurate_solves_are_counted_apart_from_fallbacks():
    """OSQP cold with a low iteration limit: steps it calls solved_inaccurate are used (not fallbacks) and counted."""
    from mpcarm.cli import format_summary
    from mpcarm.solvers import SolverSettings

    p = load_problem(PROBLEMS / "limits_fast_move.toml")
    ref = make_reference(Arm(p.controller_arm()), p.path, p.path_limits, Ts=p.Ts, hold_start=p.hold_start,
                         hold_end=p.hold_end)
    settings = replace(SolverSettings.default("osqp"), max_iter=200)
    r = simulate(p, solver="osqp", horizon=5, reference=truncate(ref, 40), warm_start=False, settings=settings)
    s = r.summary()
    inaccurate = r.status == "solved_inaccurate"
    assert s["inaccurate"] == int(np.sum(inaccurate)) > 0
    assert s["statuses"]["solved_inaccurate"] == s["inaccurate"]
    assert s["fallbacks"] == int(np.sum(np.char.startswith(r.status, "fallback")))
    assert np.all(np.isfinite(r.cost[inaccurate]))  # the plan was used: J of the QP's own solution
    text = format_summary(s)
    row = next(line for line in text.splitlines() if line.strip().startswith("inaccurate solves"))
    assert row.split()[2] == str(s["inaccurate"]) and "solved_inaccurate" in row
