"""The numba dispatchers of mpcarm and their compiled signatures, and a closed loop that records them.

:func:`dispatchers` walks every loaded mpcarm module for numba ``CPUDispatcher`` objects: the
module's own attributes, the functions and methods of its classes, ``functools.partial`` objects
and the closures of its functions (a kernel made by a factory and kept in a closure), to a small
depth. :func:`signatures` maps each one (``module.qualname``) to the set of type signatures it
has compiled or loaded from numba's disk cache in this process.

Run as a script (``python tests/compiled_paths.py CONFIG_JSON``), it simulates one configuration
in a fresh interpreter and prints, as JSON, the signatures that were new during the run loop:
those a dispatcher gained between the first step of the prepared controller (after
:meth:`mpcarm.control.MPC.prepare` and the plant's prepare) and the end of the run. A fresh
interpreter, since numba's dispatchers are the process's: in the test process other tests have
already compiled most paths, and a loop would compile nothing new whatever prepare did.
"""

from __future__ import annotations

import functools
import json
import sys
import types
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def dispatchers() -> dict[str, Any]:
    """Every numba ``CPUDispatcher`` reachable from a loaded mpcarm module, by ``module.qualname``."""
    from numba.core.registry import CPUDispatcher

    found: dict[str, Any] = {}
    seen: set[int] = set()

    def visit(obj: Any, depth: int) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, CPUDispatcher):
            found[f"{obj.py_func.__module__}.{obj.py_func.__qualname__}"] = obj
            return
        if depth > 3:
            return
        if isinstance(obj, functools.partial):
            visit(obj.func, depth + 1)
            for a in obj.args:
                visit(a, depth + 1)
        elif isinstance(obj, (staticmethod, classmethod)):
            visit(obj.__func__, depth + 1)
        elif isinstance(obj, types.FunctionType):
            for cell in obj.__closure__ or ():
                try:
                    visit(cell.cell_contents, depth + 1)
                except ValueError:  # an empty cell
                    pass
        elif isinstance(obj, type) and obj.__module__.startswith("mpcarm"):
            for value in vars(obj).values():
                visit(value, depth + 1)

    for name, module in list(sys.modules.items()):
        if name == "mpcarm" or name.startswith("mpcarm."):
            for value in list(vars(module).values()):
                visit(value, 0)
    return found


def signatures() -> dict[str, set[str]]:
    """The type signatures each dispatcher of :func:`dispatchers` holds now."""
    return {name: {str(sig) for sig in d.signatures} for name, d in dispatchers().items()}


def new_signatures(before: dict[str, set[str]], after: dict[str, set[str]]) -> dict[str, list[str]]:
    """Per dispatcher, the signatures ``after`` has that ``before`` had not (a dispatcher absent before: all)."""
    out = {name: sorted(sigs - before.get(name, set())) for name, sigs in after.items()}
    return {name: sigs for name, sigs in out.items() if sigs}


def run_loop(config: dict[str, Any]) -> dict[str, Any]:
    """Simulate ``config``: ``problem``, ``solver``; optional ``options``, ``time_budget``, ``prediction``.

    ``max_steps`` (optional) truncates the reference (a problem of the paper's arm).

    Returns ``{"new": new_signatures(...), "dispatchers": n, "compiled": n with a signature,
    "steps": K, "prepare_s": s, "statuses": {...}}``.
    """
    from mpcarm.control.mpc import MPC
    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate
    from mpcarm.solvers import SolverSettings

    problem = load_problem(ROOT / "problems" / f"{config['problem']}.toml")
    for key in ("time_budget", "prediction"):
        if key in config:
            problem = replace(problem, **{key: config[key]})
    reference = None
    if config.get("max_steps"):
        reference = problem.make_reference(problem.controller_model())
        n = config["max_steps"] + 1
        per_sample = ("t", "y", "yd", "ydd", "yddd", "q", "qd", "qdd", "segment", "sigma", "sigmad", "sigmadd",
                      "sigmaddd")  # (solvers_bench.grid.truncate)
        reference = replace(reference, **{k: getattr(reference, k)[:n] for k in per_sample
                                         if getattr(reference, k, None) is not None})
    settings = SolverSettings(options=config["options"]) if config.get("options") else None
    state: dict[str, Any] = {}
    step = MPC.step

    def recording_step(self: MPC, x: Any, w: Any) -> Any:
        if self.prepared and "before" not in state:  # the run's first step (prepare's twin is not prepared)
            state["before"] = signatures()
        return step(self, x, w)

    MPC.step = recording_step  # type: ignore[method-assign]
    try:
        result = simulate(problem, solver=config["solver"], settings=settings, reference=reference)
    finally:
        MPC.step = step  # type: ignore[method-assign]
    after = signatures()
    summary = result.summary()
    return {"new": new_signatures(state["before"], after), "dispatchers": len(after),
            "compiled": sum(1 for s in after.values() if s), "steps": summary["steps"],
            "prepare_s": summary["prepare_s"], "statuses": summary["statuses"]}


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    print(json.dumps(run_loop(json.loads(sys.argv[1]))))
