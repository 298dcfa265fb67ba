"""The demonstration behind ``make demo``: the paper's Section V run and its Fig. 6.

``python -m mpcarm.demo`` runs ``problems/paper_demo.toml`` through the same code path
as ``mpcarm run problems/paper_demo.toml --out runs/paper_demo --force`` (the demo may
overwrite its own output folder, relative to the working directory), prints the summary
and, last, the line ``Figure: <absolute path to fig6.png>``.
"""

from __future__ import annotations

from pathlib import Path

from mpcarm.cli import main as cli_main

PROBLEMS_DIR = Path(__file__).resolve().parents[1] / "problems"
"""The problem files shipped with the repository."""

DEMO_PROBLEM = PROBLEMS_DIR / "paper_demo.toml"
"""The problem the demo runs."""

DEMO_OUT = Path("runs") / "paper_demo"
"""Output folder of the demo (relative to the working directory)."""


def main() -> int:
    """Run the demo.

    Returns
    -------
    int
        Exit code of :func:`mpcarm.cli.main` (0 on success).
    """
    code = cli_main(["run", str(DEMO_PROBLEM), "--out", str(DEMO_OUT), "--force"])
    if code == 0:
        print(f"Figure: {(DEMO_OUT / 'fig6.png').resolve()}")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
