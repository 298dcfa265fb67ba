"""The demonstration behind ``make demo``: the paper's Section V run, then a UR5 from its URDF.

``python -m mpcarm.demo`` runs, each through the same code path as ``mpcarm run PROBLEM --out
runs/NAME --force`` (the demo may overwrite its own output folders, relative to the working
directory):

1. ``problems/paper_demo.toml``: the paper's 5-DOF arm tracking its arc-and-line path (Fig. 6);
2. ``problems/ur5_pick_place.toml``: a UR5 of example-robot-data, read from its URDF through
   Pinocchio, doing a pick-and-place in pose space with every limit on.

After each run it prints the summary and the line ``Figure: <absolute path to fig6.png>``.
"""

from __future__ import annotations

from pathlib import Path

from mpcarm.cli import main as cli_main

PROBLEMS_DIR = Path(__file__).resolve().parents[1] / "problems"
"""The problem files shipped with the repository."""

DEMO_PROBLEM = PROBLEMS_DIR / "paper_demo.toml"
"""The paper's problem the demo runs first."""

DEMO_OUT = Path("runs") / "paper_demo"
"""Its output folder (relative to the working directory)."""

ROBOT_PROBLEM = PROBLEMS_DIR / "ur5_pick_place.toml"
"""The URDF robot's problem the demo runs second."""

ROBOT_OUT = Path("runs") / "ur5_pick_place"
"""Its output folder (relative to the working directory)."""


def main() -> int:
    """Run the demo.

    Returns
    -------
    int
        Exit code of :func:`mpcarm.cli.main` (0 when both runs succeed; the first failure's otherwise).
    """
    for problem, out in ((DEMO_PROBLEM, DEMO_OUT), (ROBOT_PROBLEM, ROBOT_OUT)):
        code = cli_main(["run", str(problem), "--out", str(out), "--force"])
        if code != 0:
            return code
        print(f"Figure: {(out / 'fig6.png').resolve()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
