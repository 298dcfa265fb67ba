"""Measure view.html: its size, the time writing it adds to a run, how soon headless Chromium shows the arm.

``python -m solvers_bench.view [--results docs/results]`` runs three closed loops (one BLAS thread):
the Panda's line and arc with its path speed lowered so that the motion lasts at least 10 s, the UR5
pick-and-place and the paper's demo as shipped; writes each one's ``view.html`` (the first time in
the process, with meshcat's imports, as ``mpcarm run`` pays it, then the median of three more); and
opens each page in headless Chromium (``mpcarm.report.browser``, SwiftShader's software WebGL) three
times, each a fresh load, timing the navigation until the page reports the scene drawn
(``window.mpcarmView.ready``). Without Chromium the browser column says so.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
LONG_S = 10.0
"""The Panda run lasts at least this long (s)."""


def _long_panda():  # noqa: ANN202 - a Problem
    """The Panda's line and arc, its path speed lowered until the planned motion lasts >= LONG_S."""
    from mpcarm.problem import load_problem

    p = load_problem(PROBLEMS / "panda_line_arc.toml")
    lim = p.path_limits
    scale = 1.0
    while True:
        q = replace(p, name=f"panda_line_arc, v_max x {scale:.2g}", path_limits=replace(lim, v_max=lim.v_max * scale))
        if q.make_reference().t[-1] >= LONG_S:
            return q
        scale *= 0.8


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    from threadpoolctl import threadpool_limits

    from mpcarm.problem import load_problem
    from mpcarm.report import browser
    from mpcarm.report.view import write_view
    from mpcarm.simulation import simulate
    from solvers_bench.results_md import add_results_options, command_line, write_result

    ap = argparse.ArgumentParser(prog="python -m solvers_bench.view", description=__doc__.splitlines()[0])
    ap.add_argument("--loads", type=int, default=3, help="page loads per view in the browser (default 3)")
    add_results_options(ap, "view")
    args = ap.parse_args(argv)
    problems = [_long_panda(), load_problem(PROBLEMS / "ur5_pick_place.toml"),
                load_problem(PROBLEMS / "paper_demo.toml")]
    rows = []
    exe = browser.find_chromium()
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(limits=1):
        for i, problem in enumerate(problems):
            result = simulate(problem)
            page = Path(tmp) / f"view{i}.html"
            start = time.perf_counter()
            write_view(result, page)
            first = time.perf_counter() - start
            again = []
            for _ in range(3):
                start = time.perf_counter()
                write_view(result, page)
                again.append(time.perf_counter() - start)
            shown = "no Chromium"
            if exe is not None:
                with browser.HeadlessChromium(exe, width=960, height=640) as b:
                    loads = [b.open_view(page, "t=1") for _ in range(args.loads)]
                shown = f"{loads[0]:.2f} / {statistics.median(loads):.2f}"
            rows.append((problem.name, result.summary()["robot"], float(result.t[-1]), result.wall_time,
                         page.stat().st_size / 1e6, first, statistics.median(again), shown))
            print(rows[-1], file=sys.stderr, flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = ["| run | arm | motion (s) | run wall time (s) | view.html (MB) | writing it, first in the process (s) "
             "| writing it again, median of 3 (s) | shown in headless Chromium, first load / median (s) |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {n} | {a} | {d:.1f} | {w:.1f} | {mb:.2f} | {f:.2f} | {m:.2f} | {s} |"
              for n, a, d, w, mb, f, m, s in rows]
    body = "\n".join(lines) + "\n"
    body += ("\nThe page embeds meshcat's viewer (about 0.85 MB of JavaScript), each mesh file once and the motion at "
             "30 frames per second, gzip-compressed and base64-encoded. \"Shown\" is from the navigation to the page "
             "reporting its scene drawn, in a browser already started; Chromium renders WebGL in software here "
             "(SwiftShader), slower than on a GPU. The first load is in a browser just started, the later ones "
             f"reload the page. The machine's load average (1 min) when the table was made: {load:.1f} "
             f"on {os.cpu_count()} cores.\n")
    print(body)
    if args.results:
        print(write_result(args.results_name, "view.html: size, writing time, time to show",
                           command_line("solvers_bench.view", argv), body, out_dir=args.results))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
