"""Smoke tests of the benchmark harness ``solvers_bench``: run, report, export, study (process pool and Dask)."""

from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

import closed_loops
import numpy as np
import pytest

from solvers_bench.__main__ import main
from solvers_bench.results import Table, read_rows
from solvers_bench.shgeom import normalised_shgeom, shgeom

TINY = ["--quick", "--problems", "paper_demo", "--horizons", "5", "--backends", "qr,clarabel,qpsolvers:daqp",
        "--max-steps", "40"]


def test_shgeom_matches_qpbenchmark_definition() -> None:
    v = np.array([1.0, 10.0, 100.0])
    assert shgeom(v, 10.0) == pytest.approx(np.exp(np.mean(np.log(v + 10.0))) - 10.0)
    assert shgeom(np.array([5.0, 5.0]), 1.0) == pytest.approx(5.0)
    with pytest.raises(ValueError):
        shgeom(np.array([-1.0]), 10.0)
    norm = normalised_shgeom({"a": np.array([1.0, 2.0]), "b": np.array([1.0, 2.0])},
                             {"a": np.array([True, True]), "b": np.array([True, False])}, time_limit=1000.0)
    assert norm["a"] == 1.0 and norm["b"] > 10.0


def test_table_resume(tmp_path: Path) -> None:
    t = Table(tmp_path / "x.csv", ["a", "b", "v"], ["a", "b"])
    t.append({"a": "p", "b": 1, "v": 0.5})
    with (tmp_path / "x.csv").open("a") as fh:  # a row cut short by Ctrl-C
        fh.write("q,2")
    t2 = Table(tmp_path / "x.csv", ["a", "b", "v"], ["a", "b"])
    assert t2.done(("p", 1)) and not t2.done(("q", 3))
    with pytest.raises(ValueError):
        Table(tmp_path / "x.csv", ["other"], ["other"])


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench")
    assert main(["run", *TINY, "--out", str(out)]) == 0
    return out


def test_run_writes_rows_machine_and_report(results: Path) -> None:
    closed = read_rows(results / "closed_loop.csv")
    # qr (1) + clarabel (cold, 2 formulations) + daqp (warm and cold, 2 formulations)
    assert len(closed) == 7
    assert all(r["status"] == "ok" for r in closed)
    assert {r["start"] for r in closed} == {"n/a", "cold", "warm"}
    for r in closed:
        assert float(r["total_median_ms"]) > 0 and int(r["timed_steps"]) == 30
        assert float(r["cartesian_rms_mm"]) >= 0
        assert int(r["inaccurate"]) == json.loads(r["statuses"]).get("solved_inaccurate", 0)
    opened = read_rows(results / "open_loop.csv")
    assert opened and {r["start"] for r in opened} == {"cold", "warm"}
    assert all(r["success"] == "True" for r in opened)
    machine = json.loads((results / "machine.json").read_text())
    assert machine["cores"] >= 1 and machine["versions"]["numpy"] and "thread_env" in machine
    md = (results / "report.md").read_text()
    for section in ("## Closed loop", "## Open loop", "## Limitations", "shifted geom. mean",
                    "successes slower than Ts", "Solver options that differ", "check_duality_gap", "| inaccurate |"):
        assert section in md
    assert (results / "report.html").read_text().count("<img") >= 4
    for png in ("steps_paper_demo.png", "horizon_paper_demo.png", "open_loop.png", "pareto.png", "tracking.png"):
        assert (results / png).stat().st_size > 1000


def _kept(r: dict[str, str]) -> bool:
    from solvers_bench.robots import HARD_TOL

    return all(float(r[k]) <= HARD_TOL for k in ("tau_limit_excess", "qd_limit_excess", "q_limit_excess"))


def test_report_opens_with_findings_then_plots_and_links_each_runs_view(results: Path) -> None:
    from solvers_bench.closed_loop import cell_id
    from solvers_bench.grid import Cell

    md = (results / "report.md").read_text()
    sections = [line for line in md.splitlines() if line.startswith("## ")]
    assert sections[:3] == ["## Findings", "## Plots", "## Closed loop"]
    assert "Kept the limits" in md and "Fastest" in md  # the criterion is stated
    # The findings row: the fastest run that kept the limits, found here from the CSV rows (one repeat each).
    closed = [r for r in read_rows(results / "closed_loop.csv") if r["status"] == "ok"]
    kept = [r for r in closed if _kept(r)]
    assert kept
    best = min(kept, key=lambda r: float(r["total_median_ms"]))
    route = f"{best['backend']} {best['formulation']}" + ("" if best["start"] == "n/a" else f" {best['start']}")
    def section(name: str) -> str:
        return md.split(f"\n## {name}\n", 1)[1].split("\n## ", 1)[0]

    findings = section("Findings")
    assert f"| paper_demo | 5 | {route} | {float(best['total_median_ms']):.3f} |" in findings
    assert f"{len(kept)} / {len(closed)}" in findings
    # Every closed-loop run links its view, which is there, and the views share one viewer script.
    want = {f"views/{cell_id(Cell(r['problem'], r['backend'], r['formulation'], int(r['horizon']), r['start'], 0))}"
            ".html" for r in closed if r["repeat"] == "0"}
    table = section("Closed loop")
    assert set(re.findall(r"\[view\]\((views/[^)]+)\)", table)) == want
    for link in want:
        page = (results / link).read_text()
        assert '<script src="meshcat.min.js"></script>' in page and len(page) < 200_000
    assert (results / "views" / "meshcat.min.js").stat().st_size > 100_000


def test_findings_take_the_fastest_route_that_kept_every_limit() -> None:
    from solvers_bench.report import findings, findings_section

    def run(ms: float, tau: float = -1.0, qd: float = -0.1, q: float = -0.2) -> dict[str, float]:
        return {"total_median_ms": ms, "total_p99_ms": 2 * ms, "deadline_misses": 0.0, "timed_steps": 30.0,
                "fallbacks": 0.0, "cartesian_rms_mm": 1.0, "tau_limit_excess": tau, "qd_limit_excess": qd,
                "q_limit_excess": q}

    agg = {("p", "5", "qr", "square-root", "n/a"): run(0.1, tau=0.5),        # fastest, breaks the torque limit
           ("p", "5", "daqp", "condensed", "warm"): run(0.4),
           ("p", "5", "clarabel", "sparse", "cold"): run(0.3, q=1e-3),         # breaks the position limit
           ("p", "5", "osqp", "sparse", "warm"): run(0.9),
           ("p", "10", "qr", "square-root", "n/a"): run(0.2, qd=0.01)}        # the only run at N = 10, broke one
    (f5, f10) = findings(agg)
    assert (f5["horizon"], f5["best"], f5["fastest"], f5["kept"], f5["runs"]) == (
        5, ("p", "5", "daqp", "condensed", "warm"), ("p", "5", "qr", "square-root", "n/a"), 2, 4)
    assert (f10["horizon"], f10["best"], f10["kept"]) == (10, None, 0)
    text = "\n".join(findings_section(agg))
    assert "| p | 5 | daqp condensed warm | 0.400 |" in text and "qr square-root, 0.100 ms (torque +0.5 N m)" in text
    assert "| p | 10 | none |" in text and "speed +0.01 rad/s" in text


@pytest.mark.slow
def test_report_html_fits_1200_px_sorts_by_any_column_and_opens_the_views(results: Path) -> None:
    """In headless Chromium at 1200 px nothing passes the page's width; a click on a header sorts the rows."""
    from browser_support import assert_fits, chromium, click_header, external_urls, headers, rows, table_index

    from mpcarm.report import browser

    exe = chromium()
    page = results / "report.html"
    assert not external_urls(page.read_text())
    with browser.HeadlessChromium(exe, width=1200, height=900) as b:
        b.open_page(page)
        assert_fits(b, page)
        t = table_index(b, "total median")
        head = headers(b, t)
        before = rows(b, t)
        assert len(before) == len(read_rows(results / "closed_loop.csv"))
        total, form = head.index("total median"), head.index("formulation")
        assert click_header(b, t, total) == "ascending"  # numbers numerically
        after = rows(b, t)
        assert [r[total] for r in after] == sorted((r[total] for r in before), key=float)
        assert sorted(after) == sorted(before)  # whole rows moved
        assert click_header(b, t, total) == "descending"
        assert [r[total] for r in rows(b, t)] == sorted((r[total] for r in before), key=float, reverse=True)
        assert click_header(b, t, form) == "ascending"  # text
        assert [r[form] for r in rows(b, t)] == sorted(r[form] for r in before)
        views = b.evaluate("Array.from(document.querySelectorAll('a[href^=\"views/\"]'))"
                           ".map(function (a) { return a.getAttribute('href'); })")
        assert views
        b.open_view(results / views[0])  # it plays: the page reports its scene drawn
    with browser.HeadlessChromium(exe, width=800, height=900) as b:  # narrower: tables may scroll, the page not
        b.open_page(page)
        assert_fits(b, page, tables_too=False)


@pytest.mark.slow
def test_the_published_bench_tables_fit_1200_px(tmp_path: Path) -> None:
    """The widest tables the harness has published (docs/results/bench.md, the default grid's) fit a 1200 px page."""
    from browser_support import assert_fits, chromium

    from mpcarm.report import browser
    from solvers_bench.markdown_html import to_html

    md = (Path(__file__).resolve().parents[1] / "docs" / "results" / "bench.md").read_text()
    assert md.count("\n| limits_fast_move |") > 20  # the long table, so the test means something
    page = tmp_path / "bench.html"
    page.write_text(to_html(md, "bench"))
    with browser.HeadlessChromium(chromium(), width=1200, height=900) as b:
        b.open_page(page)
        assert_fits(b, page)


def test_run_takes_a_urdf_robot_problem(tmp_path: Path) -> None:
    out = tmp_path / "robot"
    assert main(["run", "--problems", "ur5_pick_place", "--backends", "qr,daqp", "--horizons", "5",
                 "--formulations", "condensed", "--max-steps", "25", "--repeats", "1", "--no-open-loop",
                 "--out", str(out)]) == 0
    closed = read_rows(out / "closed_loop.csv")
    assert {r["backend"] for r in closed} == {"qr", "daqp"} and all(r["status"] == "ok" for r in closed)
    assert all(r["problem"] == "ur5_pick_place" and int(r["fallbacks"]) == 0 for r in closed)
    assert "| ur5_pick_place |" in (out / "report.md").read_text()
    assert (out / "steps_ur5_pick_place.png").stat().st_size > 1000


def test_rerun_skips_done_rows_and_report_command(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = (results / "closed_loop.csv").read_text(), (results / "open_loop.csv").read_text()
    assert main(["run", *TINY, "--out", str(results)]) == 0
    assert ((results / "closed_loop.csv").read_text(), (results / "open_loop.csv").read_text()) == before
    assert "0 runs, 7 already done" in capsys.readouterr().err
    assert main(["report", str(results)]) == 0


def test_export_readable_with_numpy_scipy(results: Path, tmp_path: Path) -> None:
    from solvers_bench.export import load_qp

    assert main(["export", str(results), "--out", str(tmp_path)]) == 0
    with (tmp_path / "index.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and {r["formulation"] for r in rows} == {"condensed", "sparse"}
    for r in rows:
        qp = load_qp(tmp_path / r["file"])
        assert qp["P"].shape == (int(r["n"]), int(r["n"])) and qp["A"].shape == (int(r["m"]), int(r["n"]))
        with np.load(tmp_path / r["solution"]) as s:
            x, y = s["x"], s["y"]
        Ax = qp["A"] @ x
        assert np.all(Ax >= qp["l"] - 1e-6) and np.all(Ax <= qp["u"] + 1e-6)
        assert np.max(np.abs(qp["P"] @ x + qp["q"] + qp["A"].T @ y)) < 1e-5
        assert 0.5 * x @ (qp["P"] @ x) + qp["q"] @ x == pytest.approx(float(r["ref_objective"]), abs=1e-8)


@pytest.mark.parametrize("argv", [
    ["run", "--backends", "nope"],
    ["run", "--problems", "no_such_problem"],
    ["run", "--horizons", "x"],
    ["report", "/nonexistent/dir"],
    ["export", "/nonexistent/dir", "--out", "/tmp/x"],
    ["study", "other-study"],
    ["study", "estimator-class", "--backends", "daqp"],
    ["study", "estimator-class", "--problems", "no_such_problem"],
    ["realtime", "--backends", "nope"],
    ["realtime", "--problem", "no_such_problem"],
    ["realtime", "--core", "9999"],
    ["realtime", "--budgets", "problem,some"],
    ["realtime", "--time-law", "fast"],
    ["realtime", "--repeats", "0"],
])
def test_user_errors_one_line_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err


def test_estimator_class_study(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from solvers_bench.study_estimator import CSV, QUICK

    results = tmp_path / "results"
    argv = ["study", "estimator-class", "--quick", "--problems", "paper_demo", "--max-steps", "40", "--out",
            str(tmp_path), "--results", str(results)]
    assert main(argv) == 0
    rows = read_rows(tmp_path / CSV)
    members = len(QUICK.payloads) * len(QUICK.mass_scales) * len(QUICK.noises)
    assert len(rows) == 2 * members and all(r["status"] == "ok" for r in rows)
    assert {r["estimator"] for r in rows} == {"on", "off"}
    generated = (results / "estimator_class.md").read_text()  # its own name, not the other study's
    assert generated.startswith("<!-- generated by solvers_bench.results_md")
    assert f"python -m solvers_bench {' '.join(argv)}" in generated
    assert "## Summary" in generated and "## Every member" in generated
    assert generated.count("| paper_demo |") >= members
    assert not (results / "study.md").exists()
    assert main(argv) == 0  # resumed: nothing left to run, the same rows
    assert len(read_rows(tmp_path / CSV)) == 2 * members


STUDY = ["study", "constrained-vs-unconstrained", "--quick", "--problems", "limits_fast_move", "--backends", "clarabel",
         "--max-steps", "40"]


def test_study_process_pool(tmp_path: Path) -> None:
    assert main([*STUDY, "--mc-samples", "1", "--out", str(tmp_path)]) == 0
    rows = read_rows(tmp_path / "study.csv")
    # 2 controllers x (2 nominal + 1 Monte-Carlo + 4 estimation + 2 time-law cases)
    assert len(rows) == 18 and all(r["status"] == "ok" for r in rows)
    md = (tmp_path / "study.md").read_text()
    assert "What the limits cost" in md and "Monte Carlo" in md
    assert "What estimation buys" in md and "What the time law costs" in md
    est = {(r["controller"], r["case"].split("__")[3], r["estimator"]): r for r in rows if r["part"] == "estimation"}
    assert set(est) == {(c, w, e) for c in ("qr", "clarabel") for w in ("payload", "noise") for e in ("off", "input")}
    assert {r["time_law"] for r in rows if r["part"] == "time law"} == {"path", "limits"}
    assert "path-parameter limits" in md and "| inaccurate |" in md  # why the fast move lags; honest statuses
    assert (tmp_path / "overlay_limits_fast_move_p0.25.png").exists()
    assert len(json.loads(rows[0]["near_tau"])) == 5


def test_study_dask_local_cluster(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cl:
        assert main([*STUDY, "--mc-samples", "0", "--scheduler", cl.scheduler_address, "--out", str(tmp_path)]) == 0
    rows = read_rows(tmp_path / "study.csv")
    assert len(rows) == 16 and {r["controller"] for r in rows} == {"qr", "clarabel"}
    assert (tmp_path / "study.html").exists()


def test_study_soft_limits_quick(tmp_path: Path) -> None:
    from solvers_bench.results_md import GENERATED

    out, res = tmp_path / "out", tmp_path / "results"
    assert main(["study", "soft-limits", "--quick", "--max-steps", "60", "--out", str(out), "--results", str(res)]) == 0
    text = (res / "soft_limits.md").read_text()
    assert text.splitlines()[0] == GENERATED and "python -m solvers_bench study soft-limits --quick" in text
    for section in ("## Bend by horizon and by rate limit", "## Why the penalty alone bends", "## What it costs"):
        assert section in text
    rows = json.loads((out / "soft_limits.json").read_text())["rows"]
    assert {r["N"] for r in rows if r["part"] == "horizon"} == {5, 10} and all("diagnosis" in r for r in rows)
    for r in rows:  # the exact mode's excess is the hard run's wherever the hard run never fell back
        if r["hard"]["fallbacks"] == 0:
            for g, tol in (("velocity", 1e-3), ("position", 1e-3), ("du", 1e-6)):
                assert r["exact"]["excess"][g] <= max(r["hard"]["excess"][g], 0.0) + tol


def test_breakdown_times_each_call_of_a_step():
    from collections import Counter

    from solvers_bench import breakdown

    paths = Counter()
    rows = {label: (med, p99) for label, med, p99 in breakdown.run(
        str(Path(__file__).resolve().parents[1] / "problems" / "limits_fast_move.toml"), "daqp", "condensed", 5, 10,
        paths)}
    assert set(paths) <= {"active set check", "daqp"} and paths["active set check"] > 0
    for label in ("QP builder: update", "daqp: update", "daqp: solve", "controller: acceptance check", "step: total"):
        assert rows[label][0] > 0 and rows[label][1] >= rows[label][0]
    assert rows["step: total"][0] > rows["daqp: solve"][0]
    from mpcarm.solvers.daqp_ import DAQPBackend
    assert not hasattr(DAQPBackend.solve, "__wrapped__") and DAQPBackend.solve.__name__ == "solve"  # restored


def test_breakdown_of_riccati_times_its_inner_calls_and_counts_its_paths():
    from collections import Counter

    from solvers_bench import breakdown

    paths, sets = Counter(), Counter()
    rows = {label: (med, p99) for label, med, p99 in breakdown.run(
        str(Path(__file__).resolve().parents[1] / "problems" / "limits_fast_move.toml"), "riccati", "sparse", 5, 10,
        paths, sets)}
    assert set(paths) <= {"active set check", "interior point", "interior point after a failed warm check"}
    # every warm check counted by its sets (>= 1 factorisation) and whether it was accepted, as the paths say
    assert sum(c for (_, _, ok), c in sets.items() if ok) == paths["active set check"]
    assert sum(c for (_, _, ok), c in sets.items() if not ok) == paths["interior point after a failed warm check"]
    assert all(n >= 1 and refine >= 0 for n, refine, _ in sets)
    assert "Warm checks by the active sets they solved" in breakdown.markdown([], paths, sets)
    assert paths["active set check"] > paths["interior point after a failed warm check"]  # the warm check holds
    assert 1 <= paths["interior point"] <= 3  # the first step (and a set-up again): no warm start yet
    for label in ("riccati, in update: stage gather (load)", "riccati, in solve: warm active-set check",
                  "riccati, in solve: polish kernel (each call)", "riccati, in solve: solution assembly"):
        assert rows[label][0] > 0
    assert rows["riccati: solve"][0] > rows["riccati, in solve: solution assembly"][0]
    from mpcarm.solvers import _riccati
    from mpcarm.solvers.riccati_ import RiccatiBackend
    assert RiccatiBackend._load.__name__ == "_load" and hasattr(_riccati.polish, "py_func")  # restored (numba)


def test_agreement_table(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """``solvers_bench.agreement``: DAQP's own backend against DAQP through qpsolvers, at each kind of settings."""
    import mpcarm.simulation
    from solvers_bench import agreement

    def shared(problem, solver=None, **options):  # noqa: ANN001, ANN003, ANN202
        # agreement.main captures the same four closed loops (two problems, two formulations) at each
        # settings: run once (tests/closed_loops.py). Its problems are solvers_bench.grid.bench_problem's.
        assert problem.reference.time_law == "path"
        return closed_loops.run(f"{problem.name}/path law", lambda: problem, solver, **options)

    monkeypatch.setattr(mpcarm.simulation, "simulate", shared)
    for args in (["--settings", "tight"], ["--settings", "default"], ["--eps", "1e-8"]):
        assert agreement.main(["--backends", "daqp", *args]) == 0
        table = capsys.readouterr().out.split("\n\n")[-1]
        rows = {line.split(" | ")[1]: line.split(" | ") for line in table.splitlines() if line.startswith("| daqp |")}
        assert set(rows) == {"condensed *", "sparse"}  # its preferred formulation is marked
        worst_u = float(rows["condensed *"][2].split(" / ")[0])
        assert worst_u < 1e-8 and rows["condensed *"][4].startswith("0 of ")


def test_rebuild_comparison_agrees_with_daqp() -> None:
    """``solvers_bench.rebuild``: the rebuilt QPs (qpsolvers, a new CVXPY problem) give DAQP's U."""
    from solvers_bench import rebuild

    res = rebuild.run(horizon=5, every=100)
    assert res["qps"] >= 2
    rows = res["rows"]
    exact = ("qpsolvers (DAQP), dense QP rebuilt", "cvxpy (DAQP), problem rebuilt", "mpcarm cvxpy:DAQP, built once")
    assert set(rows) >= {*exact, "mpcarm daqp, built once"}
    for label in exact:
        assert rows[label]["max_u_diff"] < 1e-6, label  # exact active-set solutions of the same QPs
    assert all(np.isfinite(r["median"]) and r["median"] > 0 for r in rows.values())
    assert "| variant |" in rebuild.markdown(res)


def test_no_open_loop_still_captures_and_export_writes_readme(tmp_path: Path) -> None:
    """``run --no-open-loop`` captures the QPs; ``export`` documents them, with the rows free on both sides."""
    from solvers_bench.export import load_qp

    res, out = tmp_path / "res", tmp_path / "set"
    assert main(["run", "--quick", "--no-open-loop", "--problems", "limits_fast_move", "--backends", "clarabel",
                 "--formulations", "sparse", "--horizons", "5", "--max-steps", "25", "--out", str(res)]) == 0
    assert not (res / "open_loop.csv").exists() or not read_rows(res / "open_loop.csv")
    assert main(["export", str(res), "--out", str(out)]) == 0
    rows = read_rows(out / "index.csv")
    assert {r["step"] for r in rows} >= {"0"}
    text = (out / "README.md").read_text()
    for needle in ("## Format", "## Sign convention of y", "## Licence", "## Provenance", "[start, stop]",
                   "Explicit zeros are kept", "A'y = 0", json.loads((res / "machine.json").read_text())["command"]):
        assert needle in text, needle
    for r in rows:
        qp = load_qp(out / r["file"])
        free = np.flatnonzero(np.isneginf(qp["l"]) & np.isposinf(qp["u"]))
        listed = [line for line in text.splitlines() if line.startswith(f"| {r['file']} |")]
        assert bool(listed) == bool(len(free)), r["file"]
        if len(free):  # the first move's rate-limit rows, free at step 0 only
            assert r["step"] == "0"
            ranges = [tuple(map(int, part.split("-"))) for part in listed[0].split("|")[2].split(",")]
            assert [i for r0, *r1 in ranges for i in range(r0, (r1 or [r0])[0] + 1)] == free.tolist()
            with np.load(out / r["solution"]) as sol:
                assert np.all(sol["y"][free] == 0.0)  # as the README says: they constrain nothing
        with np.load(out / r["file"]) as d:
            u0, u1 = d["u_slice"]
            assert 0 <= u0 < u1 <= qp["P"].shape[0] and d["s_slice"].shape == (2,)


def test_longest_run_of_misses() -> None:
    from solvers_bench.realtime import longest_run

    assert longest_run(np.array([], dtype=bool)) == 0
    assert longest_run(np.array([False, True, True, False, True, True, True])) == 3
    assert longest_run(np.ones(4, dtype=bool)) == 4


def test_realtime_quick_run_structure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``realtime --quick``: pinned to one core, one BLAS thread, load recorded; numbers agree with the samples."""
    import os

    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    results = tmp_path / "results"
    assert main(["realtime", "--quick", "--out", str(tmp_path), "--results", str(results)]) == 0
    assert (os.sched_getaffinity(0) if affinity is not None else None) == affinity  # restored
    generated = (results / "realtime.md").read_text()  # the tables under the command and the machine
    assert generated.startswith("<!-- generated by solvers_bench.results_md")
    assert "python -m solvers_bench realtime --quick" in generated and "## Deadline misses" in generated
    assert "realtime_hist.png" not in generated  # the plots stay in --out
    data = json.loads((tmp_path / "realtime.json").read_text())
    m = data["machine"]
    if affinity is not None:
        assert m["core"] in affinity and m["affinity_before"] == sorted(affinity)
    assert len(m["load_before"]) == 3 and len(m["load_after"]) == 3 and set(m["blas_threads"]) == {1}
    deadlines = data["grid"]["deadlines_ms"]
    assert deadlines == [10.0, 5.0, 2.0]
    assert {(r["backend"], r["horizon"]) for r in data["runs"]} == {("qr", 5), ("daqp", 5)}
    for r in data["runs"]:
        with np.load(tmp_path / "realtime_steps" / r["samples"]) as d:
            t = d["total_ms"]
        assert r["steps"] == len(t) > 0 and r["median_ms"] == pytest.approx(np.median(t))
        assert r["median_ms"] <= r["p90_ms"] <= r["p99_ms"] <= r["p99.9_ms"] <= r["max_ms"]
        for dl in deadlines:
            late = [x > dl for x in t]
            worst, run = 0, 0
            for flag in late:  # the longest run of consecutive misses, counted step by step
                run = run + 1 if flag else 0
                worst = max(worst, run)
            assert r["misses"][f"{dl:g}"] == sum(late) and r["worst_run"][f"{dl:g}"] == worst
    md = (tmp_path / "realtime.md").read_text()
    for needle in ("## Distribution (ms)", "## Deadline misses", "worst run at 2 ms", "Machine load", "pinned to core",
                   "![step-time histogram](realtime_hist.png)", "![step-time CDF](realtime_cdf.png)"):
        assert needle in md, needle
    assert sum(line.startswith("| qr | 5 | none |") for line in md.splitlines()) == 3  # one row in each table
    for png in ("realtime_hist.png", "realtime_cdf.png"):
        assert (tmp_path / png).read_bytes().startswith(b"\x89PNG") and (tmp_path / png).stat().st_size > 5000
    assert str(tmp_path / "realtime.md") in capsys.readouterr().out


def test_realtime_repeats_interleave_the_cells_and_divide_by_the_reference(tmp_path: Path) -> None:
    """``repeats``: every cell's runs pooled (steps = runs x timed steps); its median over the reference's at its N."""
    from solvers_bench.realtime import RealtimeGrid, run_realtime

    grid = RealtimeGrid(problem="paper_demo", backends=("qr", "daqp"), horizons=(5,), max_steps=30, warmup=5,
                        repeats=2, reference="qr")
    data = run_realtime(grid, tmp_path, progress=False)
    by = {r["backend"]: r for r in data["runs"]}
    assert set(by) == {"qr", "daqp"}
    for r in by.values():
        with np.load(tmp_path / "realtime_steps" / r["samples"]) as d:
            t = d["total_ms"]
        assert r["runs"] == 2 and r["steps"] == len(t) == 2 * (30 - 5) and r["median_ms"] == pytest.approx(np.median(t))
    assert by["qr"]["median_over_reference"] == 1.0
    assert by["daqp"]["median_over_reference"] == pytest.approx(by["daqp"]["median_ms"] / by["qr"]["median_ms"])
    md = (tmp_path / "realtime.md").read_text()
    assert "÷ qr" in md and "p99 ÷ median" in md and "2 closed-loop run(s) of each" in md and "interleaved" in md
    with pytest.raises(ValueError, match="repeats"):
        run_realtime(RealtimeGrid(problem="paper_demo", backends=("qr",), horizons=(5,), repeats=0), tmp_path,
                     progress=False)


def test_realtime_takes_the_1khz_problem_with_its_budget_and_its_own_time_law(tmp_path: Path) -> None:
    """The 1 kHz problem: riccati with the file's budget and without, lqr once; Ts's column; parts; tracking."""
    from dataclasses import replace

    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate
    from solvers_bench.grid import truncate

    argv = ["realtime", "--problem", "paper_1khz", "--backends", "riccati,lqr", "--horizons", "50", "--time-law",
            "problem", "--budgets", "problem,none", "--max-steps", "30", "--out", str(tmp_path)]
    assert main(argv) == 0
    data = json.loads((tmp_path / "realtime.json").read_text())
    problem = load_problem(Path(__file__).resolve().parents[1] / "problems" / "paper_1khz.toml")
    assert data["time_law"] == problem.reference.time_law == "limits" and data["Ts_problem_ms"] == 1.0
    assert data["deadlines_ms"] == [10.0, 5.0, 2.0, 1.0]
    runs = {(r["backend"], r["budget_ms"]): r for r in data["runs"]}
    assert set(runs) == {("riccati", problem.time_budget * 1e3), ("riccati", None), ("lqr", None)}
    free = simulate(replace(problem, time_budget=None), reference=truncate(problem.make_reference(), 30))
    assert runs["riccati", None]["cartesian_rms_mm"] == free.summary()["cartesian_rms_mm"]  # the same closed loop
    for r in data["runs"]:
        for part in ("model_build", "solve"):
            p = r["parts"][part]
            assert 0 < p["median_ms"] <= p["p99_ms"] <= p["max_ms"]
        with np.load(tmp_path / "realtime_steps" / r["samples"]) as d:
            assert r["parts"]["solve"]["max_ms"] == pytest.approx(np.max(d["solve_ms"]))
            assert np.all(d["model_build_ms"] + d["solve_ms"] <= d["total_ms"] + 1e-9)
        assert r["misses"]["1"] == int(np.sum(np.load(tmp_path / "realtime_steps" / r["samples"])["total_ms"] > 1.0))
    md = (tmp_path / "realtime.md").read_text()
    assert "## Parts of the step and tracking" in md and "misses at 1 ms" in md
    assert f"| riccati | 50 | {problem.time_budget * 1e3:g} ms |" in md


@pytest.mark.parametrize("module", ["solvers_bench.micro", "solvers_bench.breakdown", "solvers_bench.rebuild",
                                    "solvers_bench.constrained", "solvers_bench.realtime", "solvers_bench.__main__"])
def test_every_harness_module_loads_numpy_with_one_blas_thread(module: str) -> None:
    # The package sets the thread variables before numpy loads; a module that imported numpy (or
    # mpcarm) first would leave BLAS at its default, and the machine block of a results file would say so.
    import subprocess
    import sys

    code = (f"import {module}, threadpoolctl; "
            "print(sorted({i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas'}))")
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[1]", (module, out.stdout, out.stderr[-500:])


def test_the_solver_benchmarks_keep_the_fast_move_a_stress_case() -> None:
    # solvers_bench gives every problem the path-parameter law (BENCH_TIME_LAW): on the fast move its
    # reference asks for more joint speed than the limits allow, so that the benchmarks' QPs have
    # binding limits; the problem's own default law (limit-aware) stays within them.
    from mpcarm.problem import load_problem
    from solvers_bench.grid import bench_problem, problem_path

    bench, own = bench_problem("limits_fast_move"), load_problem(problem_path("limits_fast_move"))
    assert bench.reference.time_law == "path" and own.reference.time_law == "limits"
    qd_max = bench.limits.qd_max
    assert np.any(np.max(np.abs(bench.make_reference().qd), axis=0) > qd_max)
    assert np.all(np.max(np.abs(own.make_reference().qd), axis=0) <= qd_max)


def test_conditioning_scaling_keeps_the_optimum_and_makes_the_slack_diagonal_one() -> None:
    # solvers_bench.conditioning's change of variables s = sigma s': truth is DAQP on both QPs
    # (the same U, the slacks scaled back equal), and the objective at corresponding points.
    from dataclasses import replace

    from mpcarm.simulation import simulate
    from mpcarm.solvers import SolverSettings, get_backend
    from solvers_bench.conditioning import scaled_slacks
    from solvers_bench.grid import bench_problem

    p = bench_problem("limits_fast_move")
    r = simulate(replace(p, terminal="none", estimator=None), solver="qpsolvers:daqp", formulation="condensed",
                 horizon=10, capture_every=90)
    assert len(r.qps) >= 2
    for _, qp in r.qps:
        sq, sigma = scaled_slacks(qp)
        np.testing.assert_allclose(sq.P.diagonal()[sq.s_slice], 1.0, rtol=1e-12)
        sols = []
        for q in (qp, sq):
            be = get_backend("qpsolvers:daqp", SolverSettings.tight())
            be.setup(q)
            sols.append(be.solve().x)
        np.testing.assert_allclose(sq.inputs(sols[1]), qp.inputs(sols[0]), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(sols[1][sq.s_slice] * sigma, sols[0][qp.s_slice], rtol=1e-6, atol=1e-9)
        z = sols[0].copy()
        z[qp.s_slice] += 0.1
        zs = z.copy()
        zs[sq.s_slice] /= sigma
        assert sq.objective(zs) == pytest.approx(qp.objective(z), rel=1e-12)


def test_crossover_is_the_horizon_from_which_on_a_route_stays_faster() -> None:
    from solvers_bench.report import crossover

    slow = {10: 1.0, 20: 2.0, 40: 8.0, 80: 30.0}
    assert crossover({10: 2.0, 20: 1.5, 40: 4.0, 80: 9.0}, slow) == 20
    assert crossover({10: 0.5, 20: 3.0, 40: 4.0, 80: 9.0}, slow) == 40  # faster at 10, not at 20: from 40 on
    assert crossover({10: 0.5, 20: 1.0, 40: 9.0, 80: 40.0}, slow) is None  # slower at the largest N
    assert crossover({160: 1.0}, slow) is None  # no common horizon


def test_horizon_sweep_runs_its_routes_without_capturing_and_reports_them(tmp_path: Path) -> None:
    # The real harness on a small sweep: the grid's own cells plus the sweep's, no QP captured from
    # the sweep's horizons, and the report's table, crossovers and plot.
    from dataclasses import asdict

    from mpcarm.solvers import available
    from solvers_bench.closed_loop import run_closed_loop
    from solvers_bench.grid import FAST_ROUTES, Grid, Sweep, closed_loop_cells
    from solvers_bench.report import write_report
    from solvers_bench.results import write_machine

    sweep = Sweep(problem="limits_fast_move", routes=FAST_ROUTES[:4], horizons=(5, 12))
    grid = Grid(problems=("limits_fast_move",), backends=("qr", "daqp"), horizons=(5,), formulations=("condensed",),
                repeats=1, max_steps=25, warmup=5, capture_every=10, capture_backend="daqp", open_loop=False,
                sweep=sweep)
    cells, _ = closed_loop_cells(grid, available())
    keys = [c.key() for c in cells]
    assert len(keys) == len(set(keys))  # the grid's qr and daqp at N = 5 are not run twice
    assert {(c.backend, c.formulation, c.horizon) for c in cells} == {
        (b, f, h) for b, f in FAST_ROUTES[:4] for h in (5, 12)}
    out = tmp_path / "sweep"
    write_machine(out, {"command": "test", "grid": asdict(grid)})
    run_closed_loop(grid, out, available(), progress=False)
    rows = read_rows(out / "closed_loop.csv")
    assert len(rows) == 9 and all(r["status"] == "ok" for r in rows)  # daqp of the grid: warm and cold
    index = read_rows(out / "qps" / "index.csv")
    assert index and {r["horizon"] for r in index} == {"5"}  # the grid's horizon only
    md = write_report(out).read_text()
    section = md[md.index("## Horizon sweep"):]
    for route in ("qr square-root", "lqr riccati-recursion", "daqp condensed", "riccati sparse"):
        line = next(ln for ln in section.splitlines() if ln.startswith(f"| {route} |"))
        assert line.count("(") == 2 and "-" not in line.split("|")[2]  # a time at both horizons
    assert "`riccati` (sparse) against `daqp` (condensed):" in section
    assert "`lqr` (riccati-recursion) against `qr` (square-root):" in section
    assert (out / "sweep.png").stat().st_size > 1000


def test_step_vs_baseline_compares_two_trees_in_one_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # This tree against itself (the same code twice): a closed-loop row and both rows of each micro
    # comparison, finite ratios; and a directory that is no checkout is one error line, exit 2.
    from solvers_bench import step_vs_baseline

    root = Path(step_vs_baseline.__file__).resolve().parents[1]
    res = step_vs_baseline.compare(root, pairs=1, repeats=200, rounds=1, loops=1, micro=True,
                                   cases=(("paper_demo", "qr", 10),))
    assert {(r["this_row"], r["N"]) for r in res["rows"]} == {
        ("step total", "10"), ("qr_step", "10"), ("qr_step", "20"), ("qr_step_estimator", "10"),
        ("qr_step_estimator", "20")}
    for r in res["rows"]:
        assert len(r["baseline"]) == len(r["this"]) == 1 and r["baseline"][0] > 0 and r["this"][0] > 0
    md = step_vs_baseline.markdown(res, "self")
    assert md.count("\n| the ") == 4 and md.count("\n| closed loop `paper_demo`, qr, N = 10 |") == 1
    assert "ratio (median)" in md
    assert step_vs_baseline.main(["--baseline", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err


def test_study_task_space_part(tmp_path: Path) -> None:
    """The study's new rows: the shipped box problem with its task-space constraint and without it."""
    assert main(["study", "constrained-vs-unconstrained", "--quick", "--problems", "paper_box", "--backends", "riccati",
                 "--mc-samples", "0", "--max-steps", "20", "--out", str(tmp_path)]) == 0
    rows = {(r["controller"], r["task"]): r for r in read_rows(tmp_path / "study.csv") if r["part"] == "task space"}
    assert set(rows) == {(c, t) for c in ("qr", "riccati") for t in ("with", "without")}
    assert all(r["status"] == "ok" and int(r["steps"]) > 20 for r in rows.values())  # whole runs
    assert float(rows["riccati", "with"]["task_clearance_mm"]) >= -1.0
    assert float(rows["riccati", "without"]["task_clearance_mm"]) < -5.0  # without the box: through it
    assert float(rows["riccati", "with"]["end_error_mm"]) < 0.1
    md = (tmp_path / "study.md").read_text()
    assert "## What the task-space constraints keep" in md
    assert "| paper_box | riccati | with |" in md and "| paper_box | riccati | without |" in md
