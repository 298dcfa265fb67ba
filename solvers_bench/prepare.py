"""``python -m solvers_bench.prepare``: what compiling before the loop does to a run's first and slowest steps.

Each measurement is one ``mpcarm run PROBLEM`` in a fresh process (one BLAS thread), as a user
runs it, read back from its ``summary.json`` and ``result.npz``: the preparation time
(``prepare_s``, absent for a tree without :meth:`mpcarm.control.MPC.prepare`), the first step's
controller time, the largest one and the steps over Ts, the median, and the process's wall time.

Two cache states per (tree, problem):

* ``empty``: every numba cache file (``__pycache__/*.nbi``, ``*.nbc``) of the tree's ``mpcarm``
  package is **deleted** first, so the run compiles every kernel it calls (what a fresh install
  or a changed source file costs);
* ``warm``: the run right after, whose kernels are all on disk (``--repeats`` runs).

``--trees`` takes other source trees (a checkout of another branch, e.g. the one before
``MPC.prepare``) to compare with; their cache files are deleted as well, so point it at copies
only. Prints a markdown table (and writes it with ``--out FILE``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ("paper_demo", "ur5_pick_place")


def clear_cache(tree: Path) -> int:
    """Delete the numba cache files of ``tree/mpcarm``; how many."""
    files = [p for ext in ("*.nbi", "*.nbc") for p in (tree / "mpcarm").rglob(f"__pycache__/{ext}")]
    for p in files:
        p.unlink()
    return len(files)


def measure(tree: Path, problem: str) -> dict:
    """One ``mpcarm run`` of ``problems/PROBLEM.toml`` with ``tree`` first on the path: its timing figures."""
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "mpcarm", "run", str(ROOT / "problems" / f"{problem}.toml"),
                               "--out", out, "--force"], env=env, capture_output=True, text=True, cwd=tree)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"mpcarm run {problem} failed:\n{proc.stderr[-3000:]}")
        summary = json.loads((Path(out) / "summary.json").read_text())
        total_ms = np.load(Path(out) / "result.npz")["step_times"][:, 3] * 1e3
    Ts_ms = summary["Ts"] * 1e3
    return {"prepare_s": summary.get("prepare_s"), "first_ms": float(total_ms[0]), "max_ms": float(total_ms.max()),
            "argmax": int(total_ms.argmax()), "over_Ts": int(np.sum(total_ms > Ts_ms)),
            "over_at": [int(k) for k in np.flatnonzero(total_ms > Ts_ms)[:5]],
            "median_ms": float(np.median(total_ms)), "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m solvers_bench.prepare", description=__doc__.split("\n")[0])
    p.add_argument("--trees", default=str(ROOT), help="comma-separated source trees (their numba caches are deleted)")
    p.add_argument("--problems", default=",".join(PROBLEMS), help="comma-separated problem names")
    p.add_argument("--repeats", type=int, default=2, help="warm runs per (tree, problem)")
    p.add_argument("--out", help="also write the table to this file")
    args = p.parse_args(argv)
    rows = ["| tree | problem | cache | prepare_s | first step (ms) | max step (ms) (at step) | steps over Ts "
            "(first ones) | median step (ms) | process wall (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for tree in (Path(t).resolve() for t in args.trees.split(",") if t):
        for problem in (x for x in args.problems.split(",") if x):
            clear_cache(tree)
            runs = [("empty", measure(tree, problem))] + [("warm", measure(tree, problem)) for _ in range(args.repeats)]
            for cache, m in runs:
                prep = "(none)" if m["prepare_s"] is None else f"{m['prepare_s']:.3f}"
                rows.append(f"| {tree.name} | {problem} | {cache} | {prep} | {m['first_ms']:.2f} | {m['max_ms']:.2f} "
                            f"({m['argmax']}) | {m['over_Ts']} {m['over_at']} | {m['median_ms']:.3f} | "
                            f"{m['wall_s']:.1f} |")
                print(rows[-1], flush=True)
    table = "\n".join(rows)
    print("\n" + table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
