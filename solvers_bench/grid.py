"""The benchmark grids: which problems, backends, horizons, formulations and starts to run.

A :class:`Grid` is expanded by :func:`closed_loop_cells` into one :class:`Cell` per closed-loop
run. Exclusions (slow or pointless combinations) are decided here, in one place, so that the
report can list them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS_DIR = ROOT / "problems"

#: Samples of :class:`mpcarm.references.JointReference` that are one entry per sample.
_PER_SAMPLE = ("t", "y", "yd", "ydd", "yddd", "q", "qd", "qdd", "segment", "sigma", "sigmad", "sigmadd", "sigmaddd")


@dataclass(frozen=True)
class Sweep:
    """A horizon sweep: the fastest routes on one problem over long horizons (issue #15).

    Its cells are run with the grid's (one repeat each) and land in the same ``closed_loop.csv``;
    the report gives their step times against N (a table, the crossovers and a log-log plot).
    They supply no captured QPs (the open-loop pass stays at the grid's horizons).

    Attributes
    ----------
    problem : str
        Problem name or path.
    routes : tuple of (str, str)
        ``(backend, formulation)``; the unconstrained backends take their method name
        (:data:`UNCONSTRAINED`).
    horizons : tuple of int
        Horizons N.
    """

    problem: str
    routes: tuple[tuple[str, str], ...]
    horizons: tuple[int, ...]


FAST_ROUTES = (("qr", "square-root"), ("lqr", "riccati-recursion"), ("daqp", "condensed"), ("riccati", "sparse"),
               ("clarabel", "sparse"))
"""The sweep's routes: the unconstrained baseline (QR and Riccati forms) and the fastest constrained ones."""


@dataclass(frozen=True)
class Grid:
    """What ``python -m solvers_bench run`` runs.

    Attributes
    ----------
    problems : tuple of str
        Problem names (files ``problems/NAME.toml``) or paths to problem files.
    backends : tuple of str
        Backend names (``mpcarm.solvers.available()``); missing ones are skipped.
    horizons : tuple of int
        MPC horizons N.
    formulations : tuple of str
        ``"condensed"``, ``"sparse"`` (the unconstrained "qr" and "lqr" have their own: UNCONSTRAINED).
    repeats : int
        Closed-loop repeats of every cell (timing noise).
    max_steps : int or None
        Truncate every run to this many steps (None: the whole reference).
    warmup : int
        Steps discarded from the timing statistics.
    capture_every : int
        Keep every ``capture_every``-th QP of the capture runs for the open-loop pass.
    capture_backend : str
        The backend whose repeat-0 runs supply the captured QPs (its warm runs when it supports
        warm starts, else its cold ones; clarabel has none). Captured also without ``open_loop``.
    open_loop : bool
        Run the open-loop pass.
    sweep : Sweep or None
        A horizon sweep run with the grid (None: none).
    """

    problems: tuple[str, ...]
    backends: tuple[str, ...]
    horizons: tuple[int, ...]
    formulations: tuple[str, ...] = ("condensed", "sparse")
    repeats: int = 3
    max_steps: int | None = None
    warmup: int = 10
    capture_every: int = 10
    capture_backend: str = "clarabel"
    open_loop: bool = True
    sweep: Sweep | None = None


SWEEP = Sweep(problem="limits_fast_move", routes=FAST_ROUTES, horizons=(10, 20, 40, 80, 160))
"""The default grid's horizon sweep: the fast move, every limit on, N = 10..160."""

DEFAULT = Grid(
    # Sized to run in about 15-25 minutes on the 2-core machine; FULL is the whole grid (hours).
    problems=("paper_demo", "limits_fast_move"),
    backends=("qr", "osqp", "clarabel", "daqp", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp"),
    horizons=(10, 20),
    repeats=1,
    max_steps=200,
    capture_every=20,
    sweep=SWEEP,
)
FULL = Grid(
    problems=("paper_demo", "paper_demo_payload", "limits_fast_move"),
    backends=("qr", "osqp", "clarabel", "daqp", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp",
              "qpsolvers:quadprog", "qpsolvers:highs"),
    horizons=(5, 10, 20, 40),
    repeats=3,
    sweep=SWEEP,
)

QUICK = Grid(
    problems=("paper_demo", "limits_fast_move"),
    backends=("qr", "osqp", "clarabel", "daqp", "qpsolvers:daqp"),
    horizons=(5, 20),
    repeats=1,
    max_steps=150,
    capture_every=15,
    sweep=Sweep(problem="limits_fast_move", routes=FAST_ROUTES[:4], horizons=(10, 40, 160)),
)


@dataclass(frozen=True)
class Cell:
    """One closed-loop run: the key of a row of ``closed_loop.csv``."""

    problem: str
    backend: str
    formulation: str
    horizon: int
    start: str
    repeat: int

    def key(self) -> tuple[str, ...]:
        """The resume key (all strings, as read back from the CSV)."""
        return (self.problem, self.backend, self.formulation, str(self.horizon), self.start, str(self.repeat))


def problem_path(name: str) -> Path:
    """The file of a problem given by name (``problems/NAME.toml``) or path."""
    p = Path(name)
    if p.suffix == ".toml":
        return p
    return PROBLEMS_DIR / f"{name}.toml"


BENCH_TIME_LAW = "path"
"""The time law the solver benchmarks give a problem's reference: the path-parameter law. On the
fast move its reference asks for more than the joint limits allow, so that the limits bind and the
QPs are the solvers' stress case; the limit-aware law (the problems' default when they have
``[limits]``) keeps the reference within the limits and leaves them mostly inactive."""


def bench_problem(name: str | Path) -> Any:
    """The problem of ``name`` (a name or a path) with the solver benchmarks' time law, :data:`BENCH_TIME_LAW`."""
    from dataclasses import replace

    from mpcarm.problem import load_problem

    problem = load_problem(problem_path(str(name)))
    return replace(problem, reference=replace(problem.reference, time_law=BENCH_TIME_LAW))


def problem_name(name: str) -> str:
    """The short name of a problem given by name or path."""
    return Path(name).stem


def excluded(backend: str, formulation: str) -> str | None:
    """Why a (backend, formulation) pair is left out of the grids, or None."""
    if backend not in UNCONSTRAINED:
        from mpcarm.solvers import available, get_backend

        forms = get_backend(backend).formulations if backend in available() else None
        if forms is not None and formulation not in forms:
            return f"{backend} solves the {' or '.join(forms)} formulation only"
    if backend in ("osqp", "qpsolvers:osqp", "cvxpy:OSQP", "cvxpy") and formulation == "condensed":
        return ("OSQP on the condensed formulation: slower than the control period per step, many steps falling back "
                "(docs/results/constrained.md)")
    return None


UNCONSTRAINED = {"qr": "square-root", "lqr": "riccati-recursion"}
"""The unconstrained backends (no QP, no formulation) -> the name of their method in the cells."""


def supports_warm_start(backend: str) -> bool:
    """Whether the MPC warm_start flag changes anything for this backend."""
    from mpcarm.solvers import get_backend

    if backend in UNCONSTRAINED:
        return False
    return bool(get_backend(backend).supports_warm_start)


def closed_loop_cells(grid: Grid, available: list[str]) -> tuple[list[Cell], list[tuple[str, str, str]]]:
    """Expand a grid into cells.

    Parameters
    ----------
    grid : Grid
    available : list of str
        Installed backends.

    Returns
    -------
    cells : list of Cell
    skipped : list of (backend, formulation, reason)
    """
    cells: list[Cell] = []
    skipped: list[tuple[str, str, str]] = []
    for backend in grid.backends:
        if backend not in available:
            skipped.append((backend, "*", "not installed"))
            continue
        forms = (UNCONSTRAINED[backend],) if backend in UNCONSTRAINED else grid.formulations
        for form in forms:
            why = excluded(backend, form)
            if why:
                skipped.append((backend, form, why))
                continue
            starts = ("warm", "cold") if supports_warm_start(backend) else ("n/a",) if backend in UNCONSTRAINED \
                else ("cold",)
            for prob in grid.problems:
                for h in grid.horizons:
                    for start in starts:
                        for rep in range(grid.repeats):
                            cells.append(Cell(problem_name(prob), backend, form, h, start, rep))
    if grid.sweep is not None:
        cells += _sweep_cells(grid.sweep, available, {c.key() for c in cells}, skipped)
    # Problem-major order: all backends of one problem and horizon together.
    order = {problem_name(p): i for i, p in enumerate(grid.problems)}
    cells.sort(key=lambda c: (order.get(c.problem, len(order)), c.horizon, c.repeat))
    return cells, skipped


def _sweep_cells(sweep: Sweep, available: list[str], have: set[tuple[str, ...]],
                 skipped: list[tuple[str, str, str]]) -> list[Cell]:
    """The sweep's cells that the grid does not already run (one repeat, the route's natural start)."""
    cells = []
    for backend, form in sweep.routes:
        if backend not in available:
            skipped.append((backend, form, "not installed (horizon sweep)"))
            continue
        start = "warm" if supports_warm_start(backend) else "n/a" if backend in UNCONSTRAINED else "cold"
        for h in sweep.horizons:
            cell = Cell(problem_name(sweep.problem), backend, form, h, start, 0)
            if cell.key() not in have:
                cells.append(cell)
                have.add(cell.key())
    return cells


def in_grid(cell: Cell, grid: Grid) -> bool:
    """Whether a cell is one of the grid's own (not only of its horizon sweep)."""
    return cell.horizon in grid.horizons and cell.problem in {problem_name(p) for p in grid.problems}


def truncate(reference: object, max_steps: int | None) -> object:
    """A copy of a :class:`~mpcarm.references.JointReference` with at most ``max_steps + 1`` samples."""
    if max_steps is None or len(reference) <= max_steps + 1:  # type: ignore[arg-type]
        return reference
    n = max_steps + 1
    return dataclasses.replace(reference, **{k: getattr(reference, k)[:n] for k in _PER_SAMPLE})
