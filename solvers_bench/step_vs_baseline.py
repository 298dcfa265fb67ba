"""The qr controller step of this tree against an older checkout, measured in one run, interleaved.

``python -m solvers_bench.step_vs_baseline --baseline DIR [--pairs K] [--results docs/results]``

``DIR`` is a checkout of an earlier commit (``git worktree add DIR COMMIT``). The command runs
``python -m solvers_bench.micro --json`` (``make bench``) ``K`` times in each tree, alternating
(baseline, this tree, baseline, ...), each with the same interpreter, one BLAS thread, and the
tree's own code first on ``sys.path``. Alternating spreads the shared machine's slow spells over
both trees; the table gives, per tree and row, the best and the median of the ``K`` runs (each run
itself the best of its rounds) and the ratio of this tree to the baseline. The question it answers
is issue #13's: the step with today's defaults (the disturbance estimator on: the row "+ estimator,
on a run") against the step of the tree before it (whose default had no estimator: its plain row).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from solvers_bench.results_md import add_results_options, command_line, write_result

ROOT = Path(__file__).resolve().parents[1]

COMPARED = (("qr_step", "qr_step", "the plain step at random states, both trees"),
            ("qr_step", "qr_step_estimator", "the baseline's default (no estimator) against today's default "
                                             "(the estimator on, along a run)"))
"""(baseline row, this tree's row, what the comparison is)."""


def _run_micro(tree: Path, repeats: int, rounds: int) -> dict:
    """``solvers_bench.micro --json`` in ``tree`` (its own code first on the path); the parsed JSON."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "micro.json"
        env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                   MKL_NUM_THREADS="1")
        subprocess.run([sys.executable, "-m", "solvers_bench.micro", "--repeats", str(repeats), "--rounds",
                        str(rounds), "--json", str(out)], cwd=tree, env=env, check=True, capture_output=True,
                       text=True)
        return json.loads(out.read_text())


def compare(baseline: Path, pairs: int, repeats: int, rounds: int) -> dict:
    """Run the pairs and collect the total medians (µs) of every compared row, per tree and horizon."""
    runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    for _ in range(pairs):
        runs["baseline"].append(_run_micro(baseline, repeats, rounds))
        runs["this"].append(_run_micro(ROOT, repeats, rounds))
    rows = []
    for base_key, this_key, what in COMPARED:
        for n in ("10", "20"):
            b = [r[base_key][n]["total"]["median_us"] for r in runs["baseline"] if base_key in r]
            t = [r[this_key][n]["total"]["median_us"] for r in runs["this"] if this_key in r]
            if b and t:
                rows.append({"what": what, "N": n, "baseline_row": base_key, "this_row": this_key,
                             "baseline": b, "this": t})
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "machine": runs["this"][0]["machine"], "pairs": pairs,
            "repeats": repeats, "rounds": rounds, "rows": rows}


def markdown(res: dict, baseline: str) -> str:
    """The comparison table of :func:`compare`'s result (``baseline``: the baseline's label)."""
    lines = [f"{res['pairs']} runs of `python -m solvers_bench.micro --repeats {res['repeats']} --rounds "
             f"{res['rounds']}` in each tree, alternating (the baseline `{baseline}` first), one BLAS thread. "
             "Each run's figure is the total median of the step in µs (the best of its rounds); best and "
             "median are over the runs; the ratio is this tree's over the baseline's.", "",
             "| comparison | N | baseline row | this tree's row | baseline best | this best | ratio (best) "
             "| baseline median | this median | ratio (median) | runs (baseline; this) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        bb, tb = min(r["baseline"]), min(r["this"])
        bm, tm = statistics.median(r["baseline"]), statistics.median(r["this"])
        runs = ", ".join(f"{v:.1f}" for v in r["baseline"]) + "; " + ", ".join(f"{v:.1f}" for v in r["this"])
        lines.append(f"| {r['what']} | {r['N']} | `{r['baseline_row']}` | `{r['this_row']}` | {bb:.1f} | {tb:.1f} | "
                     f"{tb / bb:.3f} | {bm:.1f} | {tm:.1f} | {tm / bm:.3f} | {runs} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the comparison, print its table and, with ``--results DIR``, write it there."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.step_vs_baseline",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="a checkout of the earlier commit (git worktree add)")
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5000)
    parser.add_argument("--rounds", type=int, default=3)
    add_results_options(parser, "step_vs_baseline")
    args = parser.parse_args(argv)
    base = Path(args.baseline)
    if not (base / "solvers_bench" / "micro.py").is_file():
        print(f"error: {base} is not a checkout of mpcarm with solvers_bench/micro.py", file=sys.stderr)
        return 2
    if args.pairs < 1:
        print("error: --pairs must be >= 1", file=sys.stderr)
        return 2
    res = compare(base, args.pairs, args.repeats, args.rounds)
    label = base.name
    head = subprocess.run(["git", "-C", str(base), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        label = f"{head.stdout.strip()}"
    md = markdown(res, label)
    print(md)
    if args.results:
        path = write_result(args.results_name, "The qr step against an earlier tree, one interleaved run",
                            command_line("solvers_bench.step_vs_baseline", argv), md, res["machine"],
                            args.results, res["date"])
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
