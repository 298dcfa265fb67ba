"""The package's layering: who may import whom, and who may touch the arm's private members.

Walks every module's imports with :mod:`ast` (module-level and function-local alike):

* ``mpcarm.qp`` (the optimal-control problem and its QPs) imports neither ``mpcarm.control``,
  ``mpcarm.solvers`` nor ``mpcarm.simulation``;
* ``mpcarm.solvers`` imports neither ``mpcarm.control`` nor ``mpcarm.simulation``;
* nothing outside ``mpcarm/arm/`` reads ``._rb``, ``._chain`` or imports ``mpcarm.arm._kernel``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "mpcarm"
FORBIDDEN = {
    "mpcarm/qp": ("mpcarm.control", "mpcarm.solvers", "mpcarm.simulation"),
    "mpcarm/solvers": ("mpcarm.control", "mpcarm.simulation"),
}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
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


def test_the_walker_sees_function_local_and_relative_imports(tmp_path):
    # The check above is only as good as its walker: a deliberately bad module must be caught.
    mod = ROOT / "mpcarm" / "qp" / "_layer_probe_tmp.py"
    mod.write_text("def f():\n    from mpcarm.control import mpc\n    from ..solvers import base\n")
    try:
        names = [n for _, n in _imports(mod)]
        assert "mpcarm.control" in names and "mpcarm.solvers" in names
    finally:
        mod.unlink()


def test_the_plant_rk4_moved_to_simulation_is_the_plant_derivative():
    # simulation/_kernel.rk4 (from the arm's public dynamics_data) = RK4 of Plant.derivative.
    from mpcarm.arm import Arm
    from mpcarm.simulation.plant import Plant

    plant = Plant(Arm.default().with_payload(0.3), Ts=0.01, substeps=3)
    x = np.array([0.1, -0.4, 1.1, 0.2, 0.3, 0.5, -0.2, 0.4, 0.1, -0.3])
    tau = np.array([0.5, 10.0, 5.0, 1.0, 0.1])
    h, z = plant.Ts / 3, x.copy()
    for _ in range(3):
        k1 = plant.derivative(z, tau)
        k2 = plant.derivative(z + 0.5 * h * k1, tau)
        k3 = plant.derivative(z + 0.5 * h * k2, tau)
        k4 = plant.derivative(z + h * k3, tau)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(plant._rk4(x, tau, 3), z, rtol=1e-12, atol=1e-12)
