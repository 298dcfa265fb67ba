"""``python -m solvers_bench realtime``: jitter and deadlines of the controller step, per backend and horizon.

What an embedded user asks before choosing a backend: not the median step time but its
distribution, how often a step misses its sampling period, and how many misses come in a row
(one late step is absorbed by holding the torque; a run of them is not).

The process is pinned to one core (``os.sched_setaffinity``) and runs with one BLAS thread (the
thread variables set by ``solvers_bench.__main__`` and ``threadpoolctl``), serially, and records the
machine load (``os.getloadavg``) before and after, since other work on the machine shows up in the
tail. Each (backend, horizon, time budget) is one closed-loop :func:`mpcarm.simulation.simulate`
run, or ``--repeats`` of them interleaved with the other cells' (per horizon the backends in turn,
the whole sequence repeated: a slow spell of the shared machine falls on every backend alike); the
per-step ``total`` time (model + build + solve + torque) of its runs after ``warmup`` discarded
steps is the sample, and each run's median is also given over the median of ``lqr`` (the
unconstrained Riccati step, the floor) at the same horizon. Deadlines are checked at Ts = 10, 5 and
2 ms and at the problem's own Ts (the step's work does not depend on Ts, the controller's model
does: a 2 ms column answers "could this backend run at 500 Hz", on this problem's QP sizes). The
reference has the benchmarks' time law (:data:`solvers_bench.grid.BENCH_TIME_LAW`) unless the grid
keeps the problem's own (``time_law=None``, ``--time-law problem``); each run's time budget is the
problem's ``[mpc] time_budget`` or none (``budgets``: a backend with deadlines keeps to it, the
others fall back when a solve takes longer; the unconstrained ones run once, without). Beside the
distribution, each run reports its tracking (Cartesian RMS and max), its deadline stops and
fallbacks, and the model + build part of the step (what a solve's time budget must leave room for).

Output in ``--out``: ``realtime.json`` (every number), ``realtime.md`` (tables), ``realtime_hist.png``
(histograms) and ``realtime_cdf.png`` (empirical CDFs with the deadlines), ``realtime_steps/*.npz``
(the samples).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench.grid import BENCH_TIME_LAW
from solvers_bench.results import atomic_save_npz, atomic_write_text, write_machine

DEADLINES_MS = (10.0, 5.0, 2.0)
"""Sampling periods (ms) at which deadline misses are counted."""

PERCENTILES = (50.0, 90.0, 99.0, 99.9)


@dataclass(frozen=True)
class RealtimeGrid:
    """What the real-time study runs.

    Attributes
    ----------
    problem : str
        Problem name (``problems/NAME.toml``) or path.
    backends : tuple of str
        Backends (missing ones are skipped and listed).
    horizons : tuple of int
    max_steps : int or None
        Truncate the run to this many steps (None: the whole reference).
    warmup : int
        Steps left out of the sample.
    deadlines_ms : tuple of float
        Sampling periods (ms) at which misses are counted; the problem's own Ts is added.
    core : int or None
        The core to pin the process to (None: the last core the process may use).
    time_law : str or None
        The reference's time law (``"path"``, ``"limits"``); None: the problem's own.
    budgets : tuple of str
        The time budgets each constrained backend runs with: ``"problem"`` (the problem's
        ``time_budget``, none if it has none) and/or ``"none"``.
    repeats : int
        Closed-loop runs of every cell, interleaved: the cells run in turn (per horizon, backend
        after backend), ``repeats`` times over, so that a slow spell of the shared machine falls on
        every backend alike; a cell's sample is the timed steps of all its runs.
    reference : str or None
        The backend whose median every run's median is divided by (``"lqr"``, the unconstrained
        Riccati step: the floor), per horizon; None: no ratio column.
    """

    problem: str
    backends: tuple[str, ...]
    horizons: tuple[int, ...]
    max_steps: int | None = None
    warmup: int = 10
    deadlines_ms: tuple[float, ...] = DEADLINES_MS
    core: int | None = None
    time_law: str | None = BENCH_TIME_LAW
    budgets: tuple[str, ...] = ("problem",)
    repeats: int = 1
    reference: str | None = "lqr"


BUDGETS = ("problem", "none")
"""What a run's time budget may be: the problem's ``[mpc] time_budget``, or none."""

DEFAULT = RealtimeGrid(problem="limits_fast_move",
                       backends=("qr", "lqr", "osqp", "clarabel", "daqp", "qpsolvers:daqp", "riccati"),
                       horizons=(10, 20))
QUICK = RealtimeGrid(problem="paper_demo", backends=("qr", "daqp"), horizons=(5,), max_steps=60)


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of consecutive True values in ``mask`` (0 when there is none).

    Parameters
    ----------
    mask : numpy.ndarray of bool, shape (K,)

    Returns
    -------
    int
    """
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return 0
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int(np.max(stops - starts))


def step_statistics(total_ms: np.ndarray, deadlines_ms: Sequence[float]) -> dict[str, Any]:
    """Distribution, deadline misses and the worst run of consecutive misses of one sample of step times.

    Parameters
    ----------
    total_ms : numpy.ndarray, shape (K,)
        Step times (ms), in the order of the steps.
    deadlines_ms : sequence of float

    Returns
    -------
    dict
        ``steps``, ``median_ms``, ``p90_ms``, ``p99_ms``, ``p99.9_ms``, ``max_ms``, ``mean_ms``,
        ``std_ms`` and, per deadline ``D`` (as text, e.g. ``"10"``), ``misses[D]`` (steps longer
        than D), ``miss_rate[D]`` and ``worst_run[D]`` (longest run of consecutive misses).
    """
    t = np.asarray(total_ms, dtype=float)
    out: dict[str, Any] = {"steps": int(len(t))}
    for p in PERCENTILES:
        out["median_ms" if p == 50.0 else f"p{p:g}_ms"] = float(np.percentile(t, p))
    out |= {"max_ms": float(np.max(t)), "mean_ms": float(np.mean(t)), "std_ms": float(np.std(t))}
    out["misses"], out["miss_rate"], out["worst_run"] = {}, {}, {}
    for d in deadlines_ms:
        late = t > d
        key = f"{d:g}"
        out["misses"][key] = int(np.sum(late))
        out["miss_rate"][key] = float(np.mean(late)) if len(t) else 0.0
        out["worst_run"][key] = longest_run(late)
    return out


def pin_to_one_core(core: int | None = None) -> tuple[int | None, set[int] | None]:
    """Pin this process to one core; return (the core, the previous affinity), or (None, None) where unsupported."""
    if not hasattr(os, "sched_setaffinity"):
        return None, None
    before = os.sched_getaffinity(0)
    chosen = max(before) if core is None else core
    if chosen not in before:
        raise ValueError(f"core {chosen} is not one this process may use ({sorted(before)})")
    os.sched_setaffinity(0, {chosen})
    return chosen, before


def _load() -> list[float] | None:
    try:
        return [float(x) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def deadlines_of(grid: RealtimeGrid, Ts: float) -> tuple[float, ...]:
    """The grid's deadlines (ms) and the problem's own sampling period ``Ts`` (s), longest first."""
    return tuple(sorted(set(grid.deadlines_ms) | {round(Ts * 1e3, 9)}, reverse=True))


def run_realtime(grid: RealtimeGrid, out: Path, command: str = "", progress: bool = True) -> dict[str, Any]:
    """Run the study and write its files into ``out``; return what ``realtime.json`` holds.

    Parameters
    ----------
    grid : RealtimeGrid
    out : pathlib.Path
    command : str
        The command line, recorded.
    progress : bool
        Show a progress bar.

    Returns
    -------
    dict
        ``machine`` (with ``core``, ``load_before``, ``load_after``, BLAS threads), ``grid``,
        ``deadlines_ms`` (:func:`deadlines_of`), ``skipped`` (backends not installed) and ``runs``:
        one entry per (backend, horizon, budget) with ``backend``, ``horizon``, ``budget_ms``
        (None: none), ``formulation``, ``fallbacks``, ``inaccurate``, ``deadline_stops``,
        ``cartesian_rms_mm``, ``cartesian_max_mm``, ``parts`` (median, p99 and max of the
        ``model + build`` and ``solve`` parts, ms) and the numbers of :func:`step_statistics`.
    """
    from dataclasses import replace

    from threadpoolctl import threadpool_info, threadpool_limits
    from tqdm import tqdm

    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate
    from mpcarm.solvers import available, get_backend
    from solvers_bench.grid import problem_path, truncate

    unknown = [b for b in grid.budgets if b not in BUDGETS]
    if unknown:
        raise ValueError(f"budgets {unknown}: each is one of {BUDGETS}")
    out.mkdir(parents=True, exist_ok=True)
    problem = load_problem(problem_path(str(grid.problem)))
    if grid.time_law is not None:  # the benchmarks' time law (grid.BENCH_TIME_LAW) unless the problem's own
        problem = replace(problem, reference=replace(problem.reference, time_law=grid.time_law))
    ref = truncate(problem.make_reference(), grid.max_steps)
    deadlines = deadlines_of(grid, problem.Ts)
    avail = set(available())
    backends = [b for b in grid.backends if b in avail]
    skipped = [b for b in grid.backends if b not in avail]
    if grid.repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {grid.repeats}")
    cells = []
    for h in grid.horizons:  # per horizon, backend after backend: interleaved (the grid's repeats)
        for b in backends:
            budgets = grid.budgets if get_backend(b).enforces_limits else ("none",)  # qr, lqr: no solve to budget
            seen = set()
            for which in budgets:
                budget = problem.time_budget if which == "problem" else None
                if budget not in seen:
                    seen.add(budget)
                    cells.append((b, h, budget))
    samples: dict[tuple, list] = {cell: [] for cell in cells}
    load_before = _load()
    core, before = pin_to_one_core(grid.core)
    try:
        with threadpool_limits(limits=1):
            blas_threads = [lib.get("num_threads") for lib in threadpool_info()]
            order = [cell for _ in range(grid.repeats) for cell in cells]
            for backend, horizon, budget in tqdm(order, desc="realtime", unit="run", disable=not progress):
                res = simulate(replace(problem, time_budget=budget), solver=backend, horizon=horizon, reference=ref)
                samples[(backend, horizon, budget)].append(res)
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
    runs = [_run_entry(cell, samples[cell], grid.warmup, deadlines, out) for cell in cells]
    if grid.reference is not None:
        floor = {r["horizon"]: r["median_ms"] for r in runs if r["backend"] == grid.reference and r["steps"]}
        for r in runs:
            r["median_over_reference"] = (r["median_ms"] / floor[r["horizon"]] if r["horizon"] in floor and
                                          r["steps"] else None)
    load_after = _load()
    machine = write_machine(out, {"command": command, "realtime_grid": asdict(grid)})
    data = {"machine": {"cpu": machine.get("cpu"), "cores": machine.get("cores"), "core": core,
                        "affinity_before": sorted(before) if before is not None else None,
                        "load_before": load_before, "load_after": load_after, "blas_threads": blas_threads,
                        "date": machine.get("date"), "command": command},
            "grid": asdict(grid), "problem": problem.name, "Ts_problem_ms": problem.Ts * 1e3,
            "time_law": ref.time_law, "deadlines_ms": list(deadlines), "skipped": skipped, "runs": runs}
    atomic_write_text(out / "realtime.json", json.dumps(data, indent=2) + "\n")
    _plots(out, data)
    atomic_write_text(out / "realtime.md", markdown(data))
    return data


def _run_entry(cell: tuple, results: list, warmup: int, deadlines: Sequence[float], out: Path) -> dict[str, Any]:
    """One cell's entry of ``realtime.json`` from its closed-loop runs (the timed steps of all of them pooled).

    The step-time statistics and parts pool the runs' steps after ``warmup``; fallbacks, inaccurate
    solves and deadline stops are summed over the runs, the tracking is the first run's (the runs
    differ in their timing only, unless a deadline acts). The samples are written to
    ``out/realtime_steps/NAME.npz``.
    """
    backend, horizon, budget = cell
    times = np.concatenate([r.step_times[warmup:] if len(r.step_times) > warmup else r.step_times for r in results])
    status = np.concatenate([r.status[warmup:] if len(r.status) > warmup else r.status for r in results])
    total_ms = times[:, 3] * 1e3
    summaries = [r.summary() for r in results]
    s = summaries[0]
    name = f"{backend.replace(':', '-')}__N{horizon}{'' if budget is None else '__budget'}.npz"
    atomic_save_npz(out / "realtime_steps" / name, total_ms=total_ms, status=status.astype("U32"),
                    model_build_ms=(times[:, 0] + times[:, 1]) * 1e3, solve_ms=times[:, 2] * 1e3)
    parts = {part: {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)),
                    "max_ms": float(np.max(t))}
             for part, t in (("model_build", (times[:, 0] + times[:, 1]) * 1e3),
                             ("solve", times[:, 2] * 1e3))} if len(times) else {}
    return {"backend": backend, "horizon": horizon, "budget_ms": None if budget is None else budget * 1e3,
            "formulation": s["formulation"], "runs": len(results),
            "fallbacks": sum(x["fallbacks"] for x in summaries), "inaccurate": sum(x["inaccurate"] for x in summaries),
            "deadline_stops": sum(x["deadline_stops"] for x in summaries), "cartesian_rms_mm": s["cartesian_rms_mm"],
            "cartesian_max_mm": s["cartesian_max_mm"], "parts": parts, "samples": name,
            **step_statistics(total_ms, deadlines)}


def _budget(r: dict[str, Any]) -> str:
    b = r.get("budget_ms")
    return "none" if b is None else f"{b:g} ms"


def _label(r: dict[str, Any]) -> str:
    return f"{r['backend']} N={r['horizon']}" + ("" if r.get("budget_ms") is None else f" budget {_budget(r)}")


def _plots(out: Path, data: dict[str, Any]) -> None:
    """``realtime_hist.png`` and ``realtime_cdf.png``."""
    from matplotlib.figure import Figure

    runs = data["runs"]
    samples = [np.load(out / "realtime_steps" / r["samples"])["total_ms"] for r in runs]
    deadlines = data.get("deadlines_ms", data["grid"]["deadlines_ms"])
    lo = max(min((float(np.min(s)) for s in samples if len(s)), default=0.01), 1e-3)
    hi = max(max((float(np.max(s)) for s in samples if len(s)), default=10.0), max(deadlines))
    bins = np.geomspace(lo * 0.9, hi * 1.1, 60)
    for kind in ("hist", "cdf"):
        fig = Figure(figsize=(9, 5), dpi=100, layout="constrained")
        ax = fig.add_subplot()
        for i, (r, s) in enumerate(zip(runs, samples, strict=True)):
            colour = f"C{i % 10}"
            if kind == "hist":
                ax.hist(s, bins=bins, histtype="step", color=colour, label=_label(r))
            else:
                x = np.sort(s)
                ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", color=colour, label=_label(r))
        for d in deadlines:
            ax.axvline(d, color="k", ls=":", lw=0.9)
            ax.annotate(f"Ts = {d:g} ms", (d, 1.0), xycoords=("data", "axes fraction"), rotation=90, va="top",
                        ha="right", fontsize=7)
        ax.set_xscale("log")
        ax.set_xlabel("controller step time (ms)")
        ax.set_ylabel("steps" if kind == "hist" else "fraction of steps ≤ t")
        ax.set_title(f"{data['problem']}: step-time {'histogram' if kind == 'hist' else 'CDF'} "
                     f"(one core, one BLAS thread)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.savefig(out / f"realtime_{kind}.png")


def markdown(data: dict[str, Any]) -> str:
    """The report ``realtime.md`` of :func:`run_realtime`'s data."""
    m, runs = data["machine"], data["runs"]
    dl = [f"{d:g}" for d in data.get("deadlines_ms", data["grid"]["deadlines_ms"])]
    repeats = int(data["grid"].get("repeats", 1))
    ref = data["grid"].get("reference")
    if ref is not None and not any(r["backend"] == ref for r in runs):
        ref = None  # not in the run: no ratio column

    def load(v: list[float] | None) -> str:
        return "?" if v is None else " / ".join(f"{x:.2f}" for x in v)

    lines = [
        "# Real-time study: jitter and deadlines", "",
        f"Command `{m['command'] or 'python -m solvers_bench realtime'}`, date {m['date']}. Problem "
        f"`{data['problem']}` (its own Ts {data['Ts_problem_ms']:g} ms; time law `{data.get('time_law', '?')}`), "
        f"{runs[0]['steps'] if runs else 0} timed steps per cell ({repeats} closed-loop run(s) of each, their "
        f"first {data['grid']['warmup']} steps discarded). "
        f"Process pinned to core {m['core']} of {m['cpu']} ({m['cores']} cores), BLAS threads {m['blas_threads']}, "
        "runs serial" + (", interleaved: per horizon the backends in turn, the whole sequence repeated"
                         if repeats > 1 else "") +
        ". Step time: `perf_counter` around the controller step (model, build, solve, torque).", "",
        f"Machine load (1 / 5 / 15 min) before {load(m['load_before'])}, after {load(m['load_after'])}: a load "
        "near or above the number of cores means other work shared the CPU and the tail (p99.9, max, runs of "
        "misses) is partly theirs.", "",
        "## Distribution (ms)", "",
        (f"`÷ {ref}`: the run's median over `{ref}`'s median at the same N (the same run; `{ref}` is the "
         "unconstrained Riccati step, the floor a constrained step is measured against); `p99 ÷ median`: the "
         "run's own tail.\n\n" if ref else "") +
        "| backend | N | budget | formulation | median | p90 | p99 | p99.9 | max | mean ± std | "
        + (f"÷ {ref} | " if ref else "") + "p99 ÷ median | fallbacks | inaccurate |",
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if ref else "") + "---|---|---|",
    ]
    for r in runs:
        over = r.get("median_over_reference")
        ratio = (("-" if over is None else f"{over:.2f}") + " | ") if ref else ""
        tail = f"{r['p99_ms'] / r['median_ms']:.2f}" if r["steps"] and r["median_ms"] > 0 else "-"
        lines.append(f"| {r['backend']} | {r['horizon']} | {_budget(r)} | {r['formulation']} | {r['median_ms']:.3f} | "
                     f"{r['p90_ms']:.3f} | {r['p99_ms']:.3f} | {r['p99.9_ms']:.3f} | {r['max_ms']:.3f} | "
                     f"{r['mean_ms']:.3f} ± {r['std_ms']:.3f} | {ratio}{tail} | {r['fallbacks']} | "
                     f"{r['inaccurate']} |")
    lines += ["", "## Parts of the step and tracking", "",
              "The model + build part of the step (the dynamics, the discretisation, the QP's update: what a "
              "solve's time budget must leave room for) and the solve (ms, over the timed steps); the run's "
              "tracking (Cartesian error of the controlled point, mm, the whole run) and its steps that a "
              "deadline stopped (`deadline_reason` set: the step used the best feasible iterate or the "
              "fallback's plan, the better by the step's QP objective).", "",
              "| backend | N | budget | model + build median | model + build p99 | model + build max | solve median | "
              "solve p99 | RMS error (mm) | max error (mm) | deadline stops |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        p = r.get("parts") or {}
        mb, sv = p.get("model_build"), p.get("solve")
        cells = (f"{mb['median_ms']:.3f} | {mb['p99_ms']:.3f} | {mb['max_ms']:.3f} | {sv['median_ms']:.3f} | "
                 f"{sv['p99_ms']:.3f}") if mb and sv else "- | - | - | - | -"
        rms, mx = r.get("cartesian_rms_mm"), r.get("cartesian_max_mm")
        track = "- | -" if rms is None else f"{rms:.4g} | {mx:.4g}"
        lines.append(f"| {r['backend']} | {r['horizon']} | {_budget(r)} | {cells} | {track} | "
                     f"{r.get('deadline_stops', '-')} |")
    lines += ["", "## Deadline misses", "",
              "Steps longer than Ts, of the timed steps, and the worst run of consecutive misses (a controller "
              "that holds the last torque over a late step survives one miss; a run of them is a run of "
              "open-loop periods).", "",
              "| backend | N | budget | " + " | ".join(f"misses at {d} ms | worst run at {d} ms" for d in dl) + " |",
              "|---|---|---|" + "---|---|" * len(dl)]
    for r in runs:
        cells = " | ".join(f"{r['misses'][d]}/{r['steps']} ({100 * r['miss_rate'][d]:.1f} %) | {r['worst_run'][d]}"
                           for d in dl)
        lines.append(f"| {r['backend']} | {r['horizon']} | {_budget(r)} | {cells} |")
    if data["skipped"]:
        lines += ["", f"Not installed, skipped: {', '.join(data['skipped'])}."]
    lines += ["", "## Plots", "", "![step-time histogram](realtime_hist.png)", "",
              "![step-time CDF](realtime_cdf.png)", "",
              "## Limitations", "",
              "- A Python process on a general-purpose OS, not a real-time kernel: the tail includes the "
              "interpreter, the garbage collector and the scheduler; a C controller on an RTOS has another.",
              "- One run per cell on one machine; the p99.9 and the max rest on a few steps.",
              "- The deadline columns other than the problem's own Ts reuse its step times: the QP sizes do "
              "not depend on Ts, but the limits that bind (and the solver's work) may.", ""]
    return "\n".join(lines)


def main_realtime(out: Path, quick: bool, problem: str | None, backends: Sequence[str] | None,
                  horizons: Sequence[int] | None, max_steps: int | None, core: int | None, command: str,
                  progress: bool = True, time_law: str | None = None, budgets: Sequence[str] | None = None,
                  repeats: int | None = None) -> Path:
    """Build the grid from the command line, run it, and return the path of ``realtime.md``.

    ``time_law``: ``"path"``, ``"limits"`` or ``"problem"`` (the problem's own); None: the grid's.
    """
    import dataclasses

    grid = QUICK if quick else DEFAULT
    over = {k: v for k, v in (("problem", problem), ("backends", tuple(backends or ()) or None),
                              ("horizons", tuple(horizons or ()) or None), ("max_steps", max_steps),
                              ("core", core), ("budgets", tuple(budgets or ()) or None), ("repeats", repeats))
            if v is not None}
    if time_law is not None:
        over["time_law"] = None if time_law == "problem" else time_law
    grid = dataclasses.replace(grid, **over)
    run_realtime(grid, out, command, progress)
    return out / "realtime.md"
