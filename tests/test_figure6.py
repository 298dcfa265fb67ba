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


def _cells(fig: Figure) -> dict[tuple[int, int], list]:
    """Axes by grid cell (row, column); the tracking-error cell holds its twin too."""
    cells: dict[tuple[int, int], list] = {}
    for ax in fig.axes:
        spec = ax.get_subplotspec()
        cells.setdefault((spec.rowspan.start, spec.colspan.start), []).append(ax)
    return cells


def test_layout_is_six_rows_by_two_columns(fig: Figure) -> None:
    cells = _cells(fig)
    assert set(cells) == {(r, c) for r in range(6) for c in range(2)}
    # one axes per cell, but two for the tracking errors: mrad on the left, mm on the right
    assert {cell: len(axs) for cell, axs in cells.items() if len(axs) != 1} == {(4, 1): 2}
    assert tuple(fig.get_size_inches()) == (12.0, 14.0)


def test_one_unit_per_axis(fig: Figure) -> None:
    import re

    for ax in fig.axes:
        if not ax.axison:
            continue
        units = re.findall(r"\(([^)]*)\)", ax.get_ylabel())
        assert len(units) == 1 and ";" not in units[0], ax.get_ylabel()
    left, right = _cells(fig)[(4, 1)]
    assert {left.get_ylabel().split("(")[-1], right.get_ylabel().split("(")[-1]} == {"mrad)", "mm)"}
    assert len(left.get_lines()) == 5 and len(right.get_lines()) == 1  # five joint errors; the Cartesian norm


def test_reference_and_actual_are_distinguishable(fig: Figure) -> None:
    """Every reference/actual pair differs in width, opacity, dash and markers, not only in the jerk row."""
    cells = _cells(fig)
    for cell, n in [((r, 0), 3) for r in range(4)] + [((r, 1), 2) for r in range(4)] + [((4, 0), 5)]:
        lines = cells[cell][0].get_lines()
        assert len(lines) == 2 * n, cell
        refs, acts = lines[:n], lines[n:]
        for ref, act in zip(refs, acts, strict=True):
            assert ref.get_color() == act.get_color(), cell
            assert ref.get_linestyle() == "-" and act.get_linestyle() == "--", cell
            assert ref.get_linewidth() >= 3 * act.get_linewidth() and ref.get_alpha() < 0.5, cell
            assert ref.get_marker() in ("None", None, "") and act.get_marker() not in ("None", None, ""), cell
        # coordinates sharing an axis: own markers, at staggered samples (x stays visible under z)
        assert len({a.get_marker() for a in acts}) == n, cell
        assert len({a.get_markevery()[0] for a in acts}) == n, cell


def test_legends_are_off_the_data(fig: Figure) -> None:
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [ax.get_window_extent(renderer) for ax in fig.axes if ax.axison]
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)
    assert len(legends) >= 6
    for leg in legends:
        box = leg.get_window_extent(renderer)
        assert not any(box.overlaps(b) for b in boxes), [t.get_text() for t in leg.get_texts()]


def test_title_label_is_an_option(result: SimulationResult) -> None:
    assert figure6(result)._suptitle.get_text().startswith("Fig. 6 - ")
    assert figure6(result, label="Figure 3")._suptitle.get_text().startswith("Figure 3 - ")
    plain = figure6(result, label=None)._suptitle.get_text()
    assert "Fig" not in plain.split("\n")[0] and "paper_demo" in plain


@pytest.mark.parametrize(("fmt", "magic"), [("svg", b"<?xml"), ("pdf", b"%PDF-")])
def test_vector_formats(result: SimulationResult, fig: Figure, tmp_path: Path, fmt: str, magic: bytes) -> None:
    by_suffix = save_figure6(result, tmp_path / f"fig6.{fmt}", figure=fig)
    data = by_suffix.read_bytes()
    assert data.startswith(magic) and len(data) > 10_000
    if fmt == "svg":  # vector, with its text kept as text
        text = data.decode()
        assert "<svg" in text and "<image" not in text and "closed-loop run" in text
    named = save_figure6(result, tmp_path / "figure.out", figure=fig, fmt=fmt)
    assert named.read_bytes()[:5] == data[:5]


def test_unknown_format_is_refused(result: SimulationResult, fig: Figure, tmp_path: Path) -> None:
    from mpcarm.exceptions import ParameterError

    with pytest.raises(ParameterError, match="format"):
        save_figure6(result, tmp_path / "fig6.jpg", figure=fig)
    with pytest.raises(ParameterError, match="'eps'"):
        save_figure6(result, tmp_path / "fig6.png", figure=fig, fmt="eps")
    assert list(tmp_path.iterdir()) == []


def test_reference_solid_actual_dashed(fig: Figure, result: SimulationResult) -> None:
    by_cell = {cell: axs[0] for cell, axs in _cells(fig).items()}
    # Rows 1-4 (Cartesian and derivatives) and row 5 left (joints): pairs solid/dashed.
    for cell in [(r, c) for r in range(4) for c in range(2)] + [(4, 0)]:
        styles = [line.get_linestyle() for line in by_cell[cell].get_lines()]
        assert styles.count("-") == styles.count("--") > 0, cell
    # Top left: x, y, z of the reference, drawn from the reference's samples.
    ref_x = by_cell[(0, 0)].get_lines()[0].get_ydata()
    np.testing.assert_allclose(ref_x, result.reference.y[: len(result.t), 0])
    # The joints row shows q_ref (solid, first the five bands) and q (dashed) of every joint.
    lines = by_cell[(4, 0)].get_lines()
    np.testing.assert_allclose(lines[0].get_ydata(), result.q_ref[:, 0])
    np.testing.assert_allclose(lines[5].get_ydata(), result.q[:, 0])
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
    assert "saturation" in ax_u.get_title(loc="left")


def test_save_into_missing_folder_fails_cleanly(result: SimulationResult, fig: Figure,
                                                tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        save_figure6(result, tmp_path / "missing" / "fig6.png", figure=fig)
