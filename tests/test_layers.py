"""The package's layering: who may import whom, and who may touch the arm's private members.

Walks every module's imports with :mod:`ast` (module-level and function-local alike):

* every package of mpcarm sits in a layer (:data:`LAYERS`: the exceptions, the arm and the
  optimal-control problem, the robot models and the solvers, the controller and the references,
  the problem files, the simulation, the reports, the command line) and imports only lower layers:
  ``mpcarm.qp`` never imports ``mpcarm.control`` or ``mpcarm.solvers``, ``mpcarm.references``
  never imports ``mpcarm.control``;
* every module of mpcarm is in the table (a new package must be placed in it);
* nothing outside ``mpcarm/arm/`` reads ``._rb``, ``._chain`` or imports ``mpcarm.arm._kernel``.

(That the plant's RK4, moved to ``mpcarm/simulation/``, is RK4 of ``Plant.derivative``:
``tests/test_simulation.py``.)
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "mpcarm"
LAYERS: tuple[tuple[str, ...], ...] = (
    ("exceptions", "_validate"),
    ("arm", "qp"),
    ("model", "solvers"),
    ("control", "references"),
    ("problem",),
    ("simulation",),
    ("report",),
    ("cli", "demo", "__main__", "__init__"),
)
"""Every module of mpcarm by layer, lowest first: a module imports only its own package and lower layers."""

LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}

FORBIDDEN = {
    f"mpcarm/{name}": tuple(f"mpcarm.{other}" for other, j in LAYER.items() if j >= LAYER[name] and other != name)
    for name in LAYER if (PKG / name).is_dir()
}
"""Per package folder, the packages it must not import (its own layer and every layer above)."""


def _imports(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """(line, module) of every import in ``path`` (or in ``source``, read as if it were ``path``)."""
    tree = ast.parse(path.read_text() if source is None else source, filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            base = node.module
            if node.level:  # relative: resolve against the module's package
                parts = path.relative_to(ROOT).with_suffix("").parts[: -node.level]
                base = ".".join(parts + (node.module,))
            out += [(node.lineno, base)] + [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return out


def _modules(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_lower_layers_never_import_upper_ones(folder):
    bad = [f"{p.relative_to(ROOT)}:{line} imports {name}"
           for p in _modules(folder) for line, name in _imports(p)
           if any(name == f or name.startswith(f + ".") for f in FORBIDDEN[folder])]
    assert not bad, "\n".join(bad)


def test_every_module_has_a_layer():
    names = {p.relative_to(PKG).parts[0].removesuffix(".py") for p in PKG.iterdir()
             if (p.suffix == ".py") or (p.is_dir() and (p / "__init__.py").exists())}
    assert names <= set(LAYER), f"not in LAYERS: {sorted(names - set(LAYER))}"


def test_top_level_modules_import_only_lower_layers():
    bad = []
    for name in LAYER:
        p = PKG / f"{name}.py"
        if not p.exists():
            continue
        for line, mod in _imports(p):
            parts = mod.split(".")
            if parts[0] == "mpcarm" and len(parts) > 1 and parts[1] in LAYER and LAYER[parts[1]] > LAYER[name]:
                bad.append(f"{p.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "\n".join(bad)


def test_nothing_outside_the_arm_touches_its_private_members():
    bad = []
    for folder in ("mpcarm", "solvers_bench"):
        for p in _modules(folder):
            if p.is_relative_to(PKG / "arm"):
                continue
            text = p.read_text()
            for attr in ("._rb", "._chain"):
                if attr in text:
                    bad.append(f"{p.relative_to(ROOT)} reads {attr}")
            bad += [f"{p.relative_to(ROOT)}:{line} imports {name}" for line, name in _imports(p)
                    if name.startswith("mpcarm.arm._kernel")]
    assert not bad, "\n".join(bad)


def test_the_walker_sees_function_local_and_relative_imports():
    # The check above is only as good as its walker: a deliberately bad module must be caught.
    source = "def f():\n    from mpcarm.control import mpc\n    from ..solvers import base\n"
    names = [n for _, n in _imports(ROOT / "mpcarm" / "qp" / "probe.py", source)]
    assert "mpcarm.control" in names and "mpcarm.solvers" in names
