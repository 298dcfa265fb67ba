"""The paper's Fig. 6 drawn from a real closed-loop run."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from mpcarm.problem import load_problem
from mpcarm.report import figure6, figure6_caption, save_figure6
from mpcarm.simulation import SimulationResult, simulate

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def result() -> SimulationResult:
    return simulate(load_problem(ROOT / "problems" / "paper_demo.toml"), horizon=10)


@pytest.fixture(scope="module")
def fig(result: SimulationResult) -> Figure:
    return figure6(result)


def _texts(fig: Figure) -> str:
    parts = [t.get_text() for t in fig.texts]
    if fig._suptitle is not None:
        parts.append(fig._suptitle.get_text())
    return "\n".join(parts)


def test_layout_is_six_rows_by_two_columns(fig: Figure) -> None:
    specs = [ax.get_subplotspec() for ax in fig.axes]
    assert len(fig.axes) == 12
    assert {s.rowspan.start for s in specs} == set(range(6))
    assert {s.colspan.start for s in specs} == {0, 1}
    assert tuple(fig.get_size_inches()) == (12.0, 14.0)


def test_reference_solid_actual_dashed(fig: Figure, result: SimulationResult) -> None:
    by_cell = {(ax.get_subplotspec().rowspan.start, ax.get_subplotspec().colspan.start): ax
               for ax in fig.axes}
    # Rows 1-4 (Cartesian and derivatives) and row 5 left (joints): pairs solid/dashed.
    for cell in [(r, c) for r in range(4) for c in range(2)] + [(4, 0)]:
        styles = [line.get_linestyle() for line in by_cell[cell].get_lines()]
        assert styles.count("-") == styles.count("--") > 0, cell
    # Top left: x, y, z of the reference, drawn from the reference's samples.
    ref_x = by_cell[(0, 0)].get_lines()[0].get_ydata()
    np.testing.assert_allclose(ref_x, result.reference.y[: len(result.t), 0])
    # The joints row shows q_ref (solid) and q (dashed) of every joint.
    lines = by_cell[(4, 0)].get_lines()
    np.testing.assert_allclose(lines[0].get_ydata(), result.q_ref[:, 0])
    np.testing.assert_allclose(lines[1].get_ydata(), result.q[:, 0])
    # Bottom left: the five torques; bottom right: the parameter panel, no frame.
    assert len(by_cell[(5, 0)].get_lines()) == 5
    assert not by_cell[(5, 1)].axison


def test_caption_gives_mpc_parameters_and_errors(fig: Figure, result: SimulationResult) -> None:
    caption = figure6_caption(result)
    assert "N = 10" in caption
    assert "Ts = 0.01 s" in caption
    assert "Q_yW = diag(1, 1, 1, 1, 1)" in caption
    assert "Q_u = diag(0.001, 0.001, 0.001, 0.001, 0.001)" in caption
    assert "solver qr" in caption
    assert "point T" in caption
    assert "payload 0 kg" in caption
    rms = result.summary()["cartesian_rms_mm"]
    assert f"RMS {rms:.3g} mm" in caption
    texts = _texts(fig)
    assert caption in texts
    assert "paper_demo" in texts


def test_save_figure6_writes_png_atomically(result: SimulationResult, fig: Figure,
                                            tmp_path: Path) -> None:
    dest = tmp_path / "fig6.png"
    dest.write_bytes(b"stale")
    assert save_figure6(result, dest, figure=fig) == dest
    data = dest.read_bytes()
    assert data.startswith(PNG_MAGIC)
    assert len(data) > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["fig6.png"]  # no temporary left over
    # 12 x 14 in at 120 dpi: width and height from the IHDR chunk.
    assert int.from_bytes(data[16:20], "big") == 1440
    assert int.from_bytes(data[20:24], "big") == 1680


def test_figure6_with_path_saves(result: SimulationResult, tmp_path: Path) -> None:
    # A saturated run: the applied torques differ from the planned ones and are drawn too.
    tau_max = 0.9 * np.max(np.abs(result.tau_planned), axis=0)
    sat = dataclasses.replace(result, tau_applied=np.clip(result.tau_planned, -tau_max, tau_max))
    dest = tmp_path / "sat.png"
    fig = figure6(sat, dest)
    assert dest.read_bytes().startswith(PNG_MAGIC)
    ax_u = next(ax for ax in fig.axes if ax.get_subplotspec().rowspan.start == 5
                and ax.get_subplotspec().colspan.start == 0)
    assert len(ax_u.get_lines()) == 10
    assert "saturation" in ax_u.get_title()


def test_save_into_missing_folder_fails_cleanly(result: SimulationResult, fig: Figure,
                                                tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        save_figure6(result, tmp_path / "missing" / "fig6.png", figure=fig)
