"""``python -m solvers_bench report RESULTS_DIR``: report.md, report.html and PNG plots from a results directory.

The report opens with its findings (:func:`findings`: per problem and horizon, the fastest route that
kept the limits, by the criterion it states) and the plots, then the tables. ``report.html`` is the
same text as a page whose tables fit it and sort by any column (:mod:`solvers_bench.markdown_html`),
and links each closed-loop run's 3-D view: ``views/KEY.html``, written here from the motion the run
kept in ``steps/KEY.npz`` (:func:`write_views`; the views share one copy of meshcat's viewer,
``views/meshcat.min.js``).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench.markdown_html import to_html
from solvers_bench.results import CLOSED_CSV, MACHINE_JSON, OPEN_CSV, STEPS_DIR, atomic_write_text, read_rows
from solvers_bench.robots import HARD_TOL
from solvers_bench.shgeom import SHIFT, dwarfing_time_limit, normalised_shgeom

VIEWS_DIR = "views"
"""The folder of the results directory that holds the closed-loop runs' views."""
EXCESS = (("tau_limit_excess", "torque", "N m"), ("qd_limit_excess", "speed", "rad/s"),
          ("q_limit_excess", "position", "rad"))
"""The limits a run must keep to count in the findings: its largest excess over each, at most :data:`HARD_TOL`."""

#: Shift (microseconds) of the shifted geometric mean (qpbenchmark's sh = 10).
SHIFT_US = SHIFT
#: The least time limit (microseconds) a failed solve counts as: a thousand control periods of
#: the problems (Ts = 10 ms); raised when a success is so slow that it would not dwarf it.
TIME_LIMIT_FLOOR_US = 1e7

LIMITATIONS = """\
- Times are wall-clock `perf_counter` around Python calls: the Python wrapper of each solver
  (argument conversion, qpsolvers' checks, matrix copies) is included, which favours solvers with
  thin bindings; a C loop would be faster for all of them.
- One machine, one run of the grid (a few repeats at most): the CPU is shared with other work, so p99
  and max carry noise; medians are the robust numbers.
- The qpsolvers backends are stateless: every solve sets the solver up again, and their "warm start"
  is an initial guess only; backends without warm-start support run cold (closed loop) and, in the
  open-loop "warm" rows, only reuse the set-up solver (update).
- OSQP with the condensed formulation, by any route (slower than the control period per step on the fast
  move, with many steps falling back: docs/results/constrained.md), is excluded from the grids; cvxpy backends are
  not in the default grid at all.
- The open-loop QPs are captured from the closed-loop runs of one backend on one arm model: they are
  a small, correlated test set, not a general QP benchmark; the success tolerances are absolute.
- Closed-loop tracking errors depend on the problem and on truncated runs (`max_steps`), not only on the solver.
"""


def _f(r: dict[str, str], k: str) -> float:
    try:
        return float(r[k])
    except (KeyError, ValueError):
        return float("nan")


def _num(v: float, spec: str) -> str:
    return "-" if not np.isfinite(v) else format(v, spec)


def _fig() -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), dpi=100, layout="constrained")
    return fig, fig.add_subplot()


def _label(r: dict[str, str]) -> str:
    return f"{r['backend']} {r['formulation']}" + ("" if r["start"] in ("n/a", "cold") else f" {r['start']}")


def closed_loop_table(rows: list[dict[str, str]], views: dict[tuple[str, ...], str] | None = None
                      ) -> tuple[str, dict[tuple[str, ...], dict[str, float]]]:
    """Markdown table aggregated over repeats (median of the per-run statistics), with a link to each run's view.

    ``views`` maps the key (problem, N, backend, formulation, start) to the view's address relative
    to the report (:func:`write_views`); a row without one shows ``-``.
    """
    views = views or {}
    groups: dict[tuple[str, ...], list[dict[str, str]]] = defaultdict(list)
    for r in rows:
        if r["status"] == "ok":
            groups[(r["problem"], r["horizon"], r["backend"], r["formulation"], r["start"])].append(r)
    agg: dict[tuple[str, ...], dict[str, float]] = {}
    cols = ("total_median_ms", "total_p99_ms", "total_max_ms", "solve_median_ms", "iterations_median",
            "deadline_misses", "fallbacks", "inaccurate", "cartesian_rms_mm", "joint_rms_rad", "tau_limit_excess",
            "qd_limit_excess", "q_limit_excess", "timed_steps")
    for k, rs in groups.items():
        agg[k] = {c: float(np.nanmedian([_f(r, c) for r in rs])) if any(np.isfinite(_f(r, c)) for r in rs)
                  else float("nan") for c in cols} | {"repeats": len(rs)}
    lines = ["| problem | N | backend | formulation | start | total median | p99 | max | solve median | iterations "
             "| deadline misses | fallbacks | inaccurate | Cartesian RMS (mm) | joint RMS (rad) | tau excess (N m) "
             "| qd excess (rad/s) | repeats | view |", "|" + "---|" * 19]
    for k in sorted(agg, key=lambda k: (k[0], int(k[1]), agg[k]["total_median_ms"])):
        a = agg[k]
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {k[4]} | {a['total_median_ms']:.3f} | "
                     f"{a['total_p99_ms']:.3f} | {a['total_max_ms']:.2f} | {a['solve_median_ms']:.3f} | "
                     f"{_num(a['iterations_median'], '.0f')} | {a['deadline_misses']:.0f}/{a['timed_steps']:.0f} | "
                     f"{a['fallbacks']:.0f} | {_num(a['inaccurate'], '.0f')} | {a['cartesian_rms_mm']:.3f} | "
                     f"{a['joint_rms_rad']:.2e} | "
                     f"{a['tau_limit_excess']:.3g} | {a['qd_limit_excess']:.3g} | {a['repeats']} | "
                     f"{_view_link(views, k)} |")
    return "\n".join(lines), agg


def _view_link(views: dict[tuple[str, ...], str], key: tuple[str, ...]) -> str:
    return f"[view]({views[key]})" if key in views else "-"


def kept_limits(a: dict[str, float]) -> bool:
    """Whether an aggregated run kept every limit of :data:`EXCESS` (each largest excess at most :data:`HARD_TOL`)."""
    return all(np.isfinite(a.get(k, float("nan"))) and a[k] <= HARD_TOL for k, _, _ in EXCESS)


def findings(agg: dict[tuple[str, ...], dict[str, float]]) -> list[dict[str, Any]]:
    """Per (problem, horizon): the fastest route that kept the limits, and the fastest of all.

    Fastest: the least median controller step time (``total_median_ms``, model + build + solve; the
    median over repeats). Kept the limits: :func:`kept_limits`.

    Returns
    -------
    list of dict
        Sorted by problem and horizon; each has ``problem``, ``horizon`` (int), ``runs`` (routes run),
        ``kept`` (how many kept the limits), ``best`` (the key of the fastest that kept them, or None)
        and ``fastest`` (the key of the fastest of all).
    """
    groups: dict[tuple[str, int], list[tuple[str, ...]]] = defaultdict(list)
    for k, a in agg.items():
        if np.isfinite(a["total_median_ms"]):
            groups[(k[0], int(k[1]))].append(k)
    out = []
    for (prob, h), keys in sorted(groups.items()):
        keys.sort(key=lambda k: (agg[k]["total_median_ms"], k))
        kept = [k for k in keys if kept_limits(agg[k])]
        out.append({"problem": prob, "horizon": h, "runs": len(keys), "kept": len(kept),
                    "best": kept[0] if kept else None, "fastest": keys[0]})
    return out


def _route(k: tuple[str, ...]) -> str:
    return f"{k[2]} {k[3]}" + ("" if k[4] == "n/a" else f" {k[4]}")


def findings_section(agg: dict[tuple[str, ...], dict[str, float]],
                     views: dict[tuple[str, ...], str] | None = None) -> list[str]:
    """Markdown of :func:`findings`: the criterion, then one row per problem and horizon."""
    views = views or {}
    lines = ["## Findings", "",
             "Per problem and horizon N, the fastest route (backend, formulation, start) that kept the limits. "
             f"*Kept the limits*: over the whole run, the largest excess of the planned torque, of the speed and of "
             f"the position over their limits is at most {HARD_TOL:g} (N m, rad/s, rad: solver tolerances). "
             "*Fastest*: the least median controller step time (model + build + solve; the median over repeats) "
             "among the routes run at that N. The unconstrained `qr` and `lqr` count when their run stayed within "
             "the limits. Deadline misses and fallbacks are shown, not weighed; the last column names the fastest "
             "route of all when it broke a limit, and by how much.", "",
             "| problem | N | fastest that kept the limits | median step (ms) | p99 (ms) | deadline misses "
             "| fallbacks | Cartesian RMS (mm) | kept / runs | fastest of all, if it broke a limit | view |",
             "|" + "---|" * 11]
    for f in findings(agg):
        b, fast = f["best"], f["fastest"]
        if fast == b:
            other = "the same"
        else:
            a = agg[fast]
            broke = ", ".join(f"{what} +{a[k]:.3g} {unit}" for k, what, unit in EXCESS
                              if not (np.isfinite(a[k]) and a[k] <= HARD_TOL))
            other = f"{_route(fast)}, {a['total_median_ms']:.3f} ms ({broke})"
        if b is None:
            lines.append(f"| {f['problem']} | {f['horizon']} | none | - | - | - | - | - | 0 / {f['runs']} | "
                         f"{other} | - |")
            continue
        a = agg[b]
        lines.append(f"| {f['problem']} | {f['horizon']} | {_route(b)} | {a['total_median_ms']:.3f} | "
                     f"{a['total_p99_ms']:.3f} | {a['deadline_misses']:.0f}/{a['timed_steps']:.0f} | "
                     f"{a['fallbacks']:.0f} | {a['cartesian_rms_mm']:.3f} | {f['kept']} / {f['runs']} | {other} | "
                     f"{_view_link(views, b)} |")
    return lines + [""]


def write_views(out: Path, rows: list[dict[str, str]]) -> tuple[dict[tuple[str, ...], str], str | None]:
    """Write the 3-D view of each closed-loop run (its repeat 0) into ``views/``, from its ``steps/KEY.npz``.

    A view newer than its run's file is kept. Runs whose file holds no motion (an older harness's)
    get none.

    Returns
    -------
    views : dict
        (problem, N, backend, formulation, start) -> ``views/KEY.html``.
    note : str or None
        Why no view was written (meshcat missing), else None.
    """
    from mpcarm.report.view import VIEWER_SCRIPT, ViewUnavailable, available, write_view, write_viewer_script
    from solvers_bench.closed_loop import cell_id, run_data
    from solvers_bench.grid import Cell

    if not available():
        return {}, "the views are not written: they need meshcat (pip install 'mpcarm[view]')"
    views: dict[tuple[str, ...], str] = {}
    problems: dict[str, Any] = {}
    folder = out / VIEWS_DIR
    for r in rows:
        if r["status"] != "ok" or r["repeat"] != "0":
            continue
        key = cell_id(Cell(r["problem"], r["backend"], r["formulation"], int(r["horizon"]), r["start"], 0))
        steps, page = out / STEPS_DIR / f"{key}.npz", folder / f"{key}.html"
        if not steps.exists():
            continue
        if not (page.exists() and page.stat().st_mtime >= steps.stat().st_mtime):
            run = run_data(steps, problems)
            if run is None:
                continue
            if not (folder / VIEWER_SCRIPT).exists():
                write_viewer_script(folder)
            try:
                write_view(run, page, viewer_src=VIEWER_SCRIPT)
            except ViewUnavailable as exc:
                return views, f"the views are not written: {exc}"
        views[(r["problem"], r["horizon"], r["backend"], r["formulation"], r["start"])] = f"{VIEWS_DIR}/{key}.html"
    return views, None


def _route_times(agg: dict[tuple[str, ...], dict[str, float]], problem: str, backend: str,
                 form: str) -> dict[int, dict[str, float]]:
    """The aggregated statistics of one route on one problem by horizon (its warm start where it has one)."""
    rank = {"warm": 0, "n/a": 1, "cold": 2}
    best: dict[int, tuple[int, dict[str, float]]] = {}
    for k, a in agg.items():
        if (k[0], k[2], k[3]) == (problem, backend, form):
            h, r = int(k[1]), rank.get(k[4], 3)
            if h not in best or r < best[h][0]:
                best[h] = (r, a)
    return {h: a for h, (_, a) in best.items()}


def crossover(faster: dict[int, float], slower: dict[int, float]) -> int | None:
    """The smallest horizon from which on ``faster``'s time is below ``slower``'s at every larger common one.

    None when it is not below at the largest common horizon (or there is none).
    """
    common = sorted(set(faster) & set(slower))
    n = None
    for h in reversed(common):
        if faster[h] < slower[h]:
            n = h
        else:
            break
    return n


SWEEP_PAIRS = ((("riccati", "sparse"), ("daqp", "condensed")), (("riccati", "sparse"), ("clarabel", "sparse")),
               (("lqr", "riccati-recursion"), ("qr", "square-root")))
"""The crossovers the report states: (route, the route it is compared with)."""


def sweep_section(agg: dict[tuple[str, ...], dict[str, float]], sweep: dict[str, Any] | None) -> list[str]:
    """Markdown of the horizon sweep: median step time (and p99/median) by route and N, and the crossovers."""
    if not sweep:
        return []
    prob = Path(str(sweep["problem"])).stem
    hs = [int(h) for h in sweep["horizons"]]
    routes = [tuple(r) for r in sweep["routes"]]
    times = {r: _route_times(agg, prob, *r) for r in routes}
    lines = ["## Horizon sweep", "",
             f"The fastest routes on `{prob}` (every limit on, the path time law) over the horizons "
             f"{', '.join(map(str, hs))}: median step time in ms (model + build + solve), and in brackets the "
             "ratio p99 / median. One run per cell (the warm start where the backend has one).", "",
             "| route | " + " | ".join(f"N = {h}" for h in hs) + " |", "|---|" + "---|" * len(hs)]
    for r in routes:
        cells = []
        for h in hs:
            a = times[r].get(h)
            cells.append("-" if a is None else
                         f"{a['total_median_ms']:.3g} ({a['total_p99_ms'] / a['total_median_ms']:.2g})")
        lines.append(f"| {r[0]} {r[1]} | " + " | ".join(cells) + " |")
    lines.append("")
    for a, b in SWEEP_PAIRS:
        if a not in times or b not in times:
            continue
        fa = {h: v["total_median_ms"] for h, v in times[a].items() if h in hs}
        fb = {h: v["total_median_ms"] for h, v in times[b].items() if h in hs}
        if not set(fa) & set(fb):
            continue
        n = crossover(fa, fb)
        lines.append(f"- `{a[0]}` ({a[1]}) against `{b[0]}` ({b[1]}): " + (
            f"faster from N = {n} on (at every swept N from there)." if n is not None else
            "not faster at the largest swept N."))
    return lines + [""]


def open_loop_table(rows: list[dict[str, str]], deadline_us: float
                    ) -> tuple[str, dict[str, dict[str, float]], dict[str, float]]:
    """qpbenchmark-style table per (backend, start) over the QPs every solver saw.

    Returns
    -------
    table : str
        Markdown.
    stats : dict
        Per "backend formulation (start)": QPs, success rate, deadline misses, shifted geometric mean, ...
    time_limits : dict
        Per formulation, the time (us) a failed solve counted as.
    """
    by: dict[str, dict[tuple[str, ...], dict[str, str]]] = defaultdict(dict)
    for r in rows:
        by[f"{r['backend']} {r['formulation']} ({r['start']})"][(r["problem"], r["horizon"], r["step"])] = r
    stats: dict[str, dict[str, float]] = {}
    limits: dict[str, float] = {}
    if not by:
        return "(no open-loop rows)", stats, limits
    times, succ = {}, {}
    norm: dict[str, float] = {}
    # Each formulation is its own test set: compare solvers on the QPs they all attempted.
    for form in sorted({r["formulation"] for r in rows}):
        names = [n for n in by if f" {form} (" in n]
        common = set.intersection(*(set(by[n]) for n in names))
        for name in names:
            d = by[name]
            qs = sorted(common)
            t = np.array([_f(d[q], "time_ms") * 1e3 for q in qs])
            s = np.array([d[q]["success"] == "True" for q in qs])
            times[name], succ[name] = t, s
            stats[name] = {"qps": len(qs), "success_rate": float(np.mean(s)) if len(s) else float("nan"),
                           "deadline_misses": int(np.sum(t[s] > deadline_us)),
                           "median_ms": float(np.median(t[s]) / 1e3) if s.any() else float("nan"),
                           "max_primal": max((_f(d[q], "primal") for q in qs), default=float("nan")),
                           "max_dual": max((_f(d[q], "dual") for q in qs), default=float("nan"))}
        slowest = max((float(times[n][succ[n]].max()) for n in names if succ[n].any()), default=0.0)
        limits[form] = dwarfing_time_limit(slowest, SHIFT_US, TIME_LIMIT_FLOOR_US)
        norm |= normalised_shgeom({n: times[n] for n in names}, {n: succ[n] for n in names}, limits[form], SHIFT_US)
    lines = ["| backend formulation (start) | QPs | success rate (%) | shifted geom. mean (best = 1) "
             "| median time of the successes (ms) | successes slower than Ts "
             "| max primal residual | max dual residual |", "|---|---|---|---|---|---|---|---|"]
    for name in sorted(stats, key=lambda n: (n.split(" ")[1], norm[n])):
        s = stats[name]
        s["shgeom"] = norm[name]
        lines.append(f"| {name} | {s['qps']:.0f} | {100 * s['success_rate']:.1f} | {norm[name]:.2f} | "
                     f"{_num(s['median_ms'], '.3f')} | {s['deadline_misses']} | {s['max_primal']:.1e} | "
                     f"{s['max_dual']:.1e} |")
    return "\n".join(lines), stats, limits


def solver_options() -> list[str]:
    """Where mpcarm's options for a solver reached through qpsolvers differ from the solver's defaults."""
    from mpcarm.solvers import qpsolvers_
    from mpcarm.solvers.profiles import PROFILES

    out = [f"- `qpsolvers:{name}`, both formulations: "
           + ", ".join(f"`{k}={v!r}`" for k, v in p.route("qpsolvers").fixed.items()) + " (the solver's default "
           "differs; the reason is in its profile, `mpcarm/solvers/profiles.py`)"
           for name, p in PROFILES.items() if p.route("qpsolvers").fixed]
    out += [f"- `qpsolvers:{solver}`, sparse formulation: the solver gets the augmented Hessian "
            f"`P + rho A_eq' A_eq` (and `q - rho A_eq' b`), rho = {qpsolvers_.AUGMENT_RHO:g}, because it needs a "
            "Hessian definite on the whole space (`DEFINITE_ONLY`); the optimum is the QP's" for solver in
            qpsolvers_.DEFINITE_ONLY]
    out.append("- The tolerances and iteration limits every backend gets from `SolverSettings.default` are mapped to "
               "each solver's keywords by the solver profiles (`mpcarm/solvers/profiles.py`, one keyword map per "
               "route).")
    return out


def _plots(out: Path, rows: list[dict[str, str]], agg: dict, ostats: dict,
           sweep: dict[str, Any] | None = None) -> list[tuple[str, str]]:
    figs: list[tuple[str, str]] = []
    ok = [r for r in rows if r["status"] == "ok"]
    # 1. step-time distributions per backend (largest horizon of each problem, repeat 0)
    from solvers_bench.closed_loop import cell_id
    from solvers_bench.grid import Cell

    for prob in sorted({r["problem"] for r in ok}):
        hmax = max(int(r["horizon"]) for r in ok if r["problem"] == prob)
        sel = [r for r in ok if r["problem"] == prob and int(r["horizon"]) == hmax and r["repeat"] == "0"]
        data, labels = [], []
        for r in sorted(sel, key=lambda r: _f(r, "total_median_ms")):
            f = out / STEPS_DIR / (cell_id(Cell(r["problem"], r["backend"], r["formulation"], hmax, r["start"], 0))
                                   + ".npz")
            if f.exists():
                with np.load(f) as d:
                    data.append(d["step_times"][int(d["warmup"]):, 3] * 1e3)
                labels.append(_label(r))
        if not data:
            continue
        fig, ax = _fig()
        ax.boxplot(data, orientation="horizontal", whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
        ax.set_yticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_xscale("log")
        ax.axvline(10.0, color="r", ls=":", label="Ts")
        ax.set_xlabel("controller step time (ms), whiskers p1..p99")
        ax.set_title(f"{prob}, N = {hmax}: step-time distribution")
        name = f"steps_{prob}.png"
        fig.savefig(out / name)
        figs.append((f"Step-time distribution, {prob}", name))
    # 2. time against horizon, log-log, condensed solid, sparse dashed
    for prob in sorted({k[0] for k in agg}):
        fig, ax = _fig()
        series: dict[tuple[str, str, str], list[tuple[int, float]]] = defaultdict(list)
        for k, a in agg.items():
            if k[0] == prob:
                series[(k[2], k[3], k[4])].append((int(k[1]), a["total_median_ms"]))
        for i, ((b, form, start), pts) in enumerate(sorted(series.items())):
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", color=f"C{i % 10}",
                    ls="-" if form != "sparse" else "--", label=f"{b} {form} {start}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("horizon N")
        ax.set_ylabel("median step time (ms)")
        ax.set_title(f"{prob}: time against horizon (solid condensed / square-root, dashed sparse)")
        ax.legend(fontsize=6, ncols=2)
        name = f"horizon_{prob}.png"
        fig.savefig(out / name)
        figs.append((f"Time against horizon, {prob}", name))
    # 2b. the horizon sweep's routes alone
    if sweep:
        prob = Path(str(sweep["problem"])).stem
        fig, ax = _fig()
        for i, r in enumerate(tuple(r) for r in sweep["routes"]):
            pts = sorted((h, a["total_median_ms"]) for h, a in _route_times(agg, prob, *r).items())
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", color=f"C{i % 10}",
                        ls="--" if r[1] == "sparse" else "-", label=f"{r[0]} {r[1]}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("horizon N")
        ax.set_ylabel("median step time (ms)")
        ax.set_title(f"{prob}: horizon sweep of the fastest routes")
        ax.legend(fontsize=7)
        fig.savefig(out / "sweep.png")
        figs.append(("Horizon sweep", "sweep.png"))
    # 3. success rate and shifted geometric mean
    if ostats:
        names = sorted(ostats, key=lambda n: (n.split(" ")[1], ostats[n]["shgeom"]))
        fig, ax = _fig()
        y = np.arange(len(names))
        ax.barh(y - 0.2, [ostats[n]["shgeom"] for n in names], 0.4, label="shifted geom. mean (best = 1)")
        ax.barh(y + 0.2, [100 * ostats[n]["success_rate"] / 100 for n in names], 0.4, label="success rate (1 = 100 %)")
        ax.set_yticks(y, names, fontsize=7)
        ax.legend(fontsize=7)
        ax.set_title("open loop: success rate and normalised shifted geometric mean of time")
        fig.savefig(out / "open_loop.png")
        figs.append(("Open loop: success and time", "open_loop.png"))
    # 4. tracking error per backend, and 5. time against error
    if agg:
        fig, ax = _fig()
        fig2, ax2 = _fig()
        keys = sorted(agg, key=lambda k: (k[0], int(k[1]), k[2], k[3], k[4]))
        labels = [f"{k[0]} N{k[1]} {k[2]} {k[3]} {k[4]}" for k in keys]
        ax.barh(range(len(keys)), [agg[k]["cartesian_rms_mm"] for k in keys])
        ax.set_yticks(range(len(keys)), labels, fontsize=5)
        ax.set_xlabel("Cartesian RMS tracking error (mm)")
        ax.set_title("tracking error per run")
        fig.savefig(out / "tracking.png")
        for i, prob in enumerate(sorted({k[0] for k in keys})):
            ks = [k for k in keys if k[0] == prob]
            ax2.scatter([agg[k]["total_median_ms"] for k in ks], [agg[k]["cartesian_rms_mm"] for k in ks],
                        color=f"C{i}", label=prob, s=12)
            for k in ks:
                ax2.annotate(f"{k[2]} N{k[1]}", (agg[k]["total_median_ms"], agg[k]["cartesian_rms_mm"]), fontsize=5)
        ax2.set_xscale("log")
        ax2.set_xlabel("median step time (ms)")
        ax2.set_ylabel("Cartesian RMS error (mm)")
        ax2.set_title("time against error (lower left is better)")
        ax2.legend(fontsize=7)
        fig2.savefig(out / "pareto.png")
        figs += [("Tracking error", "tracking.png"), ("Time against error", "pareto.png")]
    return figs


def write_report(out: str | Path) -> Path:
    """Write ``report.md``, ``report.html`` and the PNGs into the results directory; return report.md."""
    out = Path(out)
    machine = json.loads((out / MACHINE_JSON).read_text()) if (out / MACHINE_JSON).exists() else {}
    rows = read_rows(out / CLOSED_CSV)
    orows = read_rows(out / OPEN_CSV)
    ts_ms = float(next((r["Ts_ms"] for r in rows if r.get("Ts_ms")), 10.0))
    views, views_note = write_views(out, rows)
    ctab, agg = closed_loop_table(rows, views)
    otab, ostats, limits = open_loop_table(orows, ts_ms * 1e3)
    sweep = machine.get("grid", {}).get("sweep")
    figs = _plots(out, rows, agg, ostats, sweep)
    excl = json.loads((out / "excluded.json").read_text()) if (out / "excluded.json").exists() else []
    errors = [r for r in rows if r["status"] != "ok"]
    blas = ", ".join(f"{b.get('internal_api')} {b.get('version')} ({b.get('num_threads')} thread(s))"
                     for b in machine.get("blas", []))
    vers = ", ".join(f"{k} {v}" for k, v in machine.get("versions", {}).items() if v)
    md = [
        "# Solver benchmark report", "",
        f"Results directory `{out.name}`, command `{machine.get('command', 'python -m solvers_bench run')}`, "
        f"date {machine.get('date', '?')}.", "",
        f"Machine: {machine.get('cpu', '?')}, {machine.get('cores', '?')} cores, Python {machine.get('python', '?')}; "
        f"BLAS: {blas or '?'}; thread variables {machine.get('thread_env', {})}. Timing runs serial, one BLAS thread.",
        "", f"Versions: {vers}.", "",
        *findings_section(agg, views),
        "## Plots", ""]
    for title, name in figs:
        md += [f"### {title}", "", f"![{title}]({name})", ""]
    md += [
        "## Closed loop", "",
        f"{len(rows)} runs. Times in ms per controller step (model + build + solve), first "
        f"{machine.get('grid', {}).get('warmup', '?')} steps discarded; deadline misses count steps longer than "
        f"Ts = {ts_ms:g} ms; fallbacks count the steps whose solve the controller rejected, *inaccurate* the "
        "steps it used although the solver called them `solved_inaccurate` (they passed its KKT check, "
        "docs/simulation.md: a plan feasible to about 1e-3, of unknown optimality). Each cell is the median over "
        "repeats of the per-run statistic. *view*: the run's motion in 3-D (its first repeat; "
        + (views_note or f"`{VIEWS_DIR}/` in the results directory") + ").", "",
        ctab, "",
    ]
    if errors:
        md += ["Runs that failed:", ""] + [f"- {r['backend']} {r['formulation']} N={r['horizon']}: {r['error']}"
                                          for r in errors] + [""]
    if excl:
        md += ["Excluded from the grid:", ""] + [f"- {b} ({f}): {why}" for b, f, why in excl] + [""]
    md += sweep_section(agg, sweep)
    limit_text = ", ".join(f"{form} {t / 1e6:.3g} s" for form, t in limits.items())
    md += ["## Open loop", "",
           f"{len(orows)} solves of the captured QPs. Success: status ok and primal, dual and complementarity "
           "residuals (inf-norm, absolute) within 1e-4. Time: perf_counter around setup + solve (cold) or update + "
           "warm_start + solve (warm).", "",
           "The ranking is qpbenchmark's shifted geometric mean of the solve times, exp(mean(log(t + sh))) - sh, "
           f"t in microseconds and sh = {SHIFT_US:g} us, normalised so that the best (backend, start) of each "
           "formulation scores 1.0, over the QPs every (backend, start) attempted. As in qpbenchmark, a successful "
           "solve counts at its measured time, however slow, and a failed one at a time limit far above every "
           "success: the smallest limit, at least a thousand control periods, for which a solver that fails half "
           "the QPs scores worse than any solver that solves them all (`solvers_bench.shgeom."
           f"dwarfing_time_limit`); here {limit_text}. So a solver that fails QPs ranks behind one that solves "
           "them, and speed separates solvers that solve equally many. The control period is a separate matter: "
           "the column 'successes slower than Ts' counts the solves that succeeded but missed the "
           f"Ts = {ts_ms:g} ms deadline, and the median time is that of the successes.", "",
           otab, "", "Solver options that differ from the solvers' defaults:", "", *solver_options(), ""]
    md += ["## Limitations", "", "What the numbers do not show:", "", LIMITATIONS]
    text = "\n".join(md)
    atomic_write_text(out / "report.md", text)
    atomic_write_text(out / "report.html", to_html(text, "solver benchmark report"))
    return out / "report.md"
