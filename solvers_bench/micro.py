"""Micro-benchmarks of the per-step work: dynamics (M, N, g) and the qr controller step.

Run ``python -m solvers_bench.micro`` (``make bench``). Timings are wall-clock
``time.perf_counter`` over many repetitions after a warm-up, with one BLAS thread (small
dense matrices are fastest that way, and it keeps the numbers comparable): the thread
count is set before numpy loads (by the package, ``solvers_bench/__init__.py``) and checked
with threadpoolctl. Reported: median, p99 and max in microseconds, and the machine's CPU, BLAS
and versions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from importlib import metadata

import numpy as np

if __name__ == "__main__":  # run as a program: say so when the bench extra is missing
    from solvers_bench import require_bench

    require_bench(("threadpoolctl",))
from threadpoolctl import threadpool_info, threadpool_limits

from solvers_bench.results_md import add_results_options, command_line, write_result


def machine_info() -> dict[str, object]:
    """CPU, cores, BLAS libraries with their thread counts, and package versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {}
    for pkg in ("mpcarm", "numpy", "scipy", "osqp", "clarabel", "qpsolvers", "cvxpy", "ruckig", "pin", "pin-pink",
                "mujoco"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    blas = [
        {k: lib.get(k) for k in ("internal_api", "version", "num_threads", "architecture")}
        for lib in threadpool_info()
    ]
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "blas": blas,
            "versions": versions}


def time_call(fn: Callable[[], object], repeats: int, warmup: int = 200) -> dict[str, float]:
    """Time ``fn`` ``repeats`` times after ``warmup`` discarded calls; microseconds."""
    for _ in range(warmup):
        fn()
    samples = np.empty(repeats)
    clock = time.perf_counter
    for i in range(repeats):
        t0 = clock()
        fn()
        samples[i] = clock() - t0
    samples *= 1e6
    return {"median_us": float(np.median(samples)), "p99_us": float(np.percentile(samples, 99)),
            "max_us": float(samples.max()), "repeats": repeats}


def bench_dynamics(repeats: int) -> dict[str, object]:
    """``Arm.dynamics(q, qd)``: M, N and g together, at random states (public API)."""
    from mpcarm import Arm

    arm = Arm.default()
    rng = np.random.default_rng(0)
    nj = len(arm.params.qd_max)
    states = rng.uniform(-1.0, 1.0, (64, 2 * nj))
    it = iter(range(10**9))

    def call() -> None:
        x = states[next(it) % 64]
        arm.dynamics(x[:nj], x[nj:])

    return time_call(call, repeats)


def _run_trajectory(horizon: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """States and reference windows of a closed-loop run of the paper demo (qr, raw state), in order."""
    from dataclasses import replace

    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate
    from solvers_bench.grid import problem_path

    p = replace(load_problem(problem_path("paper_demo")), estimator=None)
    r = simulate(p, horizon=horizon)
    xs = [np.concatenate([q, qd]) for q, qd in zip(r.q[:-1], r.qd[:-1], strict=True)]
    return xs, [r.reference.window(k, horizon) for k in range(len(xs))]


def bench_qr_step(horizon: int, repeats: int, estimator: bool = False, trajectory: bool = False) -> dict[str, object]:
    """``MPC.step`` with solver "qr": model, discretisation, build, QR, torque; split by part.

    By default at random states near a pose (the historical rows). ``trajectory``: along the states
    of a closed-loop run of the paper demo, in order (restarting the controller, untimed, at the
    run's end), which is what a disturbance estimator needs: at random states its gain would be
    solved at every step. ``estimator``: with the problem files' default ``[estimator]``.
    """
    from mpcarm import Arm
    from mpcarm.control import MPC, Weights
    from mpcarm.control.estimation import EstimatorSettings

    arm = Arm.default()
    ctrl = MPC(arm, horizon=horizon, Ts=0.01, weights=Weights(qy=1.0, qu=0.001),
               estimator=EstimatorSettings() if estimator else None)
    if trajectory:
        xs, ws = _run_trajectory(horizon)
    else:
        rng = np.random.default_rng(1)
        q = np.array([0.1, -0.5, 1.2, 0.3, 0.0])  # a pose of the paper's arm
        nj = ctrl.nj
        xs = [np.concatenate([q + rng.uniform(-0.1, 0.1, nj), rng.uniform(-0.3, 0.3, nj)]) for _ in range(64)]
        ws = [np.tile(x[:nj] + 0.01, (horizon, 1)) for x in xs]
    n = len(xs)
    for i in range(200):
        if trajectory and i % n == 0:
            ctrl.reset()
        ctrl.step(xs[i % n], ws[i % n])
    parts: dict[str, list[float]] = {"model": [], "build": [], "solve": [], "total": []}
    for i in range(repeats):
        if trajectory and i % n == 0:
            ctrl.reset()
        res = ctrl.step(xs[i % n], ws[i % n])
        for k in parts:
            parts[k].append(res.timings[k] * 1e6)
    return {
        k: {"median_us": float(np.median(v)), "p99_us": float(np.percentile(v, 99)), "max_us": float(np.max(v))}
        for k, v in parts.items()
    } | {"horizon": horizon, "repeats": repeats}


def main(argv: list[str] | None = None) -> int:
    """Run the micro-benchmarks and print a table and JSON."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.micro", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5000)
    parser.add_argument("--rounds", type=int, default=3,
                        help="repeat each measurement this often and keep the round with the lowest median "
                             "(the machine is shared; the spread of the round medians is reported)")
    parser.add_argument("--json", help="also write the results to this file")
    add_results_options(parser, "micro")
    args = parser.parse_args(argv)

    def best(measure: Callable[[], dict], key: Callable[[dict], float]) -> dict:
        rounds = [measure() for _ in range(max(1, args.rounds))]
        out = min(rounds, key=key)
        out["round_medians_us"] = [round(key(r), 1) for r in rounds]
        return out

    with threadpool_limits(limits=1):
        results = {
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "machine": machine_info(),
            "rounds": args.rounds,
            "dynamics": best(lambda: bench_dynamics(args.repeats), lambda r: r["median_us"]),
            "qr_step": {
                str(n): best(lambda n=n: bench_qr_step(n, args.repeats // 2), lambda r: r["total"]["median_us"])
                for n in (10, 20)
            },
            "qr_step_trajectory": {
                str(n): best(lambda n=n: bench_qr_step(n, args.repeats // 2, trajectory=True),
                             lambda r: r["total"]["median_us"])
                for n in (10, 20)
            },
            "qr_step_estimator": {
                str(n): best(lambda n=n: bench_qr_step(n, args.repeats // 2, estimator=True, trajectory=True),
                             lambda r: r["total"]["median_us"])
                for n in (10, 20)
            },
        }
    d = results["dynamics"]
    print(f"Arm.dynamics (M, N, g): median {d['median_us']:.1f} us, p99 {d['p99_us']:.1f} us, max {d['max_us']:.1f} us")
    for label, key in (("qr step", "qr_step"), ("qr step on a run", "qr_step_trajectory"),
                       ("qr step + estimator on a run", "qr_step_estimator")):
        for n, r in results[key].items():
            parts = ("model", "build", "solve", "total")
            row = ", ".join(f"{k} {r[k]['median_us']:.1f}/{r[k]['p99_us']:.1f}" for k in parts)
            print(f"{label} N={n} (median/p99 us): {row}")
    print(f"machine: {results['machine']['cpu']}, {results['machine']['cores']} cores, "
          f"BLAS {[(b['internal_api'], b['num_threads']) for b in results['machine']['blas']]}")
    print()
    print(markdown(results))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    if args.results:
        path = write_result(args.results_name, "Per-step building blocks: dynamics and the qr controller step",
                            command_line("solvers_bench.micro", argv), markdown(results), results["machine"],
                            args.results, results["date"])
        print(f"written {path}")
    return 0


def markdown(results: dict) -> str:
    """The results as the markdown tables quoted in docs/dynamics.md and docs/mpc.md."""
    m = results["machine"]
    blas = ", ".join(f"{b['internal_api']} {b['version']} ({b['num_threads']} thread)" for b in m["blas"])
    lines = [
        f"Measured {results['date']} with `python -m solvers_bench.micro` on {m['cpu']}, {m['cores']} cores, "
        f"Python {m['python']}, numpy {m['versions']['numpy']}, scipy {m['versions']['scipy']}, BLAS {blas}. "
        f"Each row is the best of {results['rounds']} rounds (lowest median); the medians of all rounds were "
        f"{results['dynamics']['round_medians_us']} µs (dynamics), "
        + ", ".join(f"{r['round_medians_us']} µs (qr step total, N = {n})" for n, r in results["qr_step"].items())
        + ", " + ", ".join(f"{r['round_medians_us']} µs (on a run, N = {n})"
                           for n, r in results.get("qr_step_trajectory", {}).items())
        + ", " + ", ".join(f"{r['round_medians_us']} µs (with the estimator on a run, N = {n})"
                           for n, r in results.get("qr_step_estimator", {}).items())
        + ". *On a run*: along the states of a closed-loop run of the paper demo, in order (the plain rows: "
        "random states near a pose). *With the estimator*: the problem files' default `[estimator]` (a "
        "Kalman filter with an input disturbance, docs/mpc.md), whose steady-state gain is solved again "
        "when the model has moved (at random states it would be solved at every step); compare it with "
        "the row on the same run.",
        "",
        "| call | part | median (µs) | p99 (µs) | max (µs) |",
        "|---|---|---|---|---|",
    ]
    d = results["dynamics"]
    lines.append(f"| `Arm.dynamics(q, qd)` | M, N, g | {d['median_us']:.1f} | {d['p99_us']:.1f} | {d['max_us']:.1f} |")
    for label, key in (("qr `MPC.step`", "qr_step"), ("qr `MPC.step` on a run", "qr_step_trajectory"),
                       ("qr `MPC.step` + estimator, on a run", "qr_step_estimator")):
        for n, r in results.get(key, {}).items():
            for part in ("model", "build", "solve", "total"):
                p = r[part]
                lines.append(f"| {label}, N = {n} | {part} | {p['median_us']:.1f} | {p['p99_us']:.1f} "
                             f"| {p['max_us']:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
