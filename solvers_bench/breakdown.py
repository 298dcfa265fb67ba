"""Where a constrained controller step spends its time, call by call.

``python -m solvers_bench.breakdown [--backend daqp] [--formulation condensed] [--horizon 20]``
runs ``problems/limits_fast_move.toml`` once in closed loop, one BLAS thread, with a
``perf_counter`` around the calls a step makes (the QP builder's update, the backend's update,
warm start and solve, the controller's KKT check) and prints the median and p99 of each, the
first ``--warmup`` steps left out. The wrappers add about a microsecond per call.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from solvers_bench.results_md import add_results_options, command_line, write_result

_RECORDING = {"on": True}
"""Off while ``MPC.prepare`` runs its twin's steps before the loop (they are not the run's calls)."""


def _timed(fn: Callable, sink: list[float], paths: Counter | None = None, sets: Counter | None = None) -> Callable:
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        if not _RECORDING["on"]:
            return fn(*args, **kwargs)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        sink.append(time.perf_counter() - t0)
        raw = getattr(out, "raw", None)
        if paths is not None and isinstance(raw, dict):
            paths[raw.get("path", "-")] += 1
        if sets is not None and isinstance(raw, dict) and "warm_sets" in raw:  # riccati's warm check
            sets[(raw["warm_sets"], raw["warm_refinements"], raw.get("path") == "active set check")] += 1
        return out
    return wrapper


def run(problem_path: str, backend: str, formulation: str, horizon: int, warmup: int,
        paths: Counter | None = None, sets: Counter | None = None) -> list[tuple[str, float, float]]:
    """(call, median ms, p99 ms) for each timed call, then the step parts of the simulation.

    ``paths``, if given, counts the solves by ``Solution.raw["path"]`` (the daqp backend's
    "active set check" or "daqp"; "-" for backends that do not say). ``sets``, if given, counts
    the riccati backend's warm checks by ``(active sets solved, refinement steps, accepted)``
    (``raw["warm_sets"]``, ``raw["warm_refinements"]``: each set is one factorisation, each
    refinement step one back-solve).
    """
    from mpcarm.control import safeguard
    from mpcarm.qp import Builder
    from mpcarm.simulation import simulate
    from mpcarm.solvers import get_backend
    from solvers_bench.grid import bench_problem

    times: dict[str, list[float]] = defaultdict(list)
    cls = type(get_backend(backend))
    patched = [(Builder, "update", "QP builder: update"), (cls, "update", f"{backend}: update"),
               (cls, "warm_start", f"{backend}: warm_start"), (cls, "solve", f"{backend}: solve"),
               (safeguard, "check", "controller: acceptance check")]
    if backend == "riccati":  # the calls inside its update and solve (per call; not every solve makes each)
        from mpcarm.solvers import _riccati
        patched += [(cls, "_load", "riccati, in update: stage gather (load)"),
                    (cls, "_warm_polish", "riccati, in solve: warm active-set check"),
                    (cls, "_ipm", "riccati, in solve: interior point kernel (a cold solve)"),
                    (_riccati, "polish", "riccati, in solve: polish kernel (each call)"),
                    (cls, "_solution", "riccati, in solve: solution assembly")]
    from mpcarm.control.mpc import MPC

    prepare = MPC.prepare

    def unrecorded_prepare(self: MPC, *args, **kwargs) -> float:  # noqa: ANN002, ANN003
        _RECORDING["on"] = False
        try:
            return prepare(self, *args, **kwargs)
        finally:
            _RECORDING["on"] = True

    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in patched] + [(MPC, "prepare", prepare)]
    try:
        for owner, name, label in patched:
            setattr(owner, name, _timed(getattr(owner, name), times[label], paths if name == "solve" else None,
                                        sets if name == "solve" else None))
        MPC.prepare = unrecorded_prepare  # type: ignore[method-assign]
        result = simulate(bench_problem(problem_path), solver=backend, formulation=formulation, horizon=horizon)
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)
    rows = []
    for _, _, label in patched:
        t = np.asarray(times[label][warmup:] if label in CALLED_EVERY_STEP or not label.startswith("riccati,")
                       else times[label]) * 1e3
        if len(t):
            rows.append((label, float(np.median(t)), float(np.percentile(t, 99))))
    st = result.step_times[warmup:] * 1e3
    for i, part in enumerate(("model", "build", "solve", "total")):
        rows.append((f"step: {part}", float(np.median(st[:, i])), float(np.percentile(st[:, i], 99))))
    return rows


CALLED_EVERY_STEP = ("riccati, in update: stage gather (load)",)
"""The inner calls made once a step (their first ``warmup`` calls left out like the step's); the other
inner calls are made on some steps only, and every one of them counts."""


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.breakdown", description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1]
    parser.add_argument("--problem", default=str(root / "problems" / "limits_fast_move.toml"))
    parser.add_argument("--backend", default="daqp")
    parser.add_argument("--formulation", default="condensed")
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=10)
    add_results_options(parser, "breakdown")
    args = parser.parse_args(argv)
    paths: Counter = Counter()
    sets: Counter = Counter()
    with threadpool_limits(limits=1):
        rows = run(args.problem, args.backend, args.formulation, args.horizon, args.warmup, paths, sets)
    date = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    print(f"{args.backend}, {args.formulation}, N = {args.horizon}, {date}\n")
    print(markdown(rows, paths, sets))
    if args.results:
        title = (f"Where a step spends its time: {args.backend}, {args.formulation}, N = {args.horizon}, "
                 f"{Path(args.problem).stem}")
        body = (f"The first {args.warmup} steps left out; each call timed with `perf_counter` (the wrappers add "
                "about a microsecond per call).\n\n" + markdown(rows, paths, sets))
        path = write_result(args.results_name, title, command_line("solvers_bench.breakdown", argv), body,
                            out_dir=args.results, date=date)
        print(f"written {path}")
    return 0


def markdown(rows: list[tuple[str, float, float]], paths: Counter, sets: Counter | None = None) -> str:
    """The rows of :func:`run` as a markdown table, the solves by path and the warm checks by their work."""
    lines = ["| call | median (ms) | p99 (ms) |", "|---|---|---|"]
    lines += [f"| {label} | {med:.3f} | {p99:.3f} |" for label, med, p99 in rows]
    lines += ["", "Solves by path (Solution.raw['path']): " + ", ".join(f"{k} {v}" for k, v in paths.most_common())]
    if sets:
        by_sets: Counter = Counter()
        for (n, _, ok), c in sets.items():
            by_sets[(n, ok)] += c
        refine = sum(r * c for (_, r, _), c in sets.items()) / max(sum(n * c for (n, _, _), c in sets.items()), 1)
        lines += ["", "Warm checks by the active sets they solved (one factorisation each; accepted / failed): "
                  + ", ".join(f"{n}: {by_sets[(n, True)]} / {by_sets[(n, False)]}"
                              for n in sorted({n for n, _ in by_sets}))
                  + f"; refinement steps (back-solves) per set: {refine:.2f} on average"]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
