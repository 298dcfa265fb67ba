"""The paper's Fig. 6: time histories of a closed-loop run.

Layout (6 rows x 2 columns; the left column holds positions, the right orientations):

1. Cartesian coordinates of the operating point: ``x, y, z`` (m) left, ``b_y, c_x``
   (rad) right.
2. Their velocities, 3. accelerations and 4. jerks. The reference values come from the
   :class:`~mpcarm.references.JointReference` (analytic derivatives of the timed path);
   the actual ones are finite differences (:func:`numpy.gradient`) of the simulated
   coordinates.
5. Joint coordinates ``q1 .. q_nj`` (rad) left; tracking errors right: the joint errors
   (mrad) on the left axis, the norm of the Cartesian position error (mm) on its own right
   axis (one unit per axis).
6. Control actions ``tau`` (N m) designed by the MPC left (planned, and applied after
   actuator saturation when the two differ); the MPC parameters used right.

Throughout, one colour per coordinate; the reference is a wide, light solid band and the
actual (simulated) trajectory a thin dashed line with sparse markers on top of it, so that
the two stay distinguishable where the tracking is exact (they coincide to the line width
at the paper demo's errors). Each coordinate has its own marker, and coordinates sharing
an axis place their markers at staggered samples, so that a coordinate whose curve lies
under another (x under z, both 0.45 m, at point T) still shows. Legends sit above their
axes, outside the data. The caption under the axes repeats the MPC parameters (horizon N,
Ts, the diagonals of Q_yW and Q_u, solver), the operating point, the payload and the
tracking numbers (RMS and maximum Cartesian error, mm).

The figure is built on a bare :class:`matplotlib.figure.Figure` with an Agg canvas, so
no pyplot global state is touched and no display is needed. :func:`save_figure6` writes
PNG, SVG or PDF (vector).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from mpcarm.simulation.simulate import SimulationResult

FIGSIZE = (12.0, 14.0)
"""Size of the figure (inches)."""

DPI = 120
"""Resolution of the saved PNG (dots per inch)."""

FORMATS = ("png", "svg", "pdf")
"""File formats :func:`save_figure6` writes (SVG and PDF are vector formats)."""

TITLE_LABEL = "Fig. 6"
"""Default label that starts the title (``figure6(..., label=None)`` leaves it out)."""

_POS = ("x", "y", "z")
_ORI = ("b_y", "c_x")
_ORI_TEX = (r"$b_y$", r"$c_x$")
_POS_COLOURS = ("tab:blue", "tab:orange", "tab:green")
_ORI_COLOURS = ("tab:purple", "tab:brown")
_JOINT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
                  "tab:gray", "tab:olive", "tab:cyan")
_REF = {"linestyle": "-", "linewidth": 3.6, "alpha": 0.3, "solid_capstyle": "butt"}
_ACT = {"linestyle": "--", "linewidth": 1.0, "markersize": 4.0, "markerfacecolor": "white",
        "markeredgewidth": 0.9}
_POS_MARKERS = ("o", "s", "^")
_ORI_MARKERS = ("D", "v")
_JOINT_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "*")
_N_MARKS = 14  # markers per actual line
_DERIV_NAMES = ("coordinates", "velocities", "accelerations", "jerks")
_POS_UNITS = ("m", "m/s", r"m/s$^2$", r"m/s$^3$")
_ORI_UNITS = ("rad", "rad/s", r"rad/s$^2$", r"rad/s$^3$")
_JERK_CLIP = 2.0  # the actual jerk axis is clipped to this many times the reference range


_TASK_COLOUR = "tab:purple"
"""The band that marks where a task-space constraint bound (:func:`mark_task_binding`)."""


def _diag(values: Any) -> str:
    """``diag(a, b, ...)`` of a weight vector, compact number format."""
    return "diag(" + ", ".join(f"{float(v):g}" for v in np.ravel(values)) + ")"


def _derivatives(t: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """``[y, y', y'', y''']`` of sampled data by repeated :func:`numpy.gradient`.

    Returns NaN arrays for the derivatives when there are too few samples.
    """
    out = [y]
    for _ in range(3):
        prev = out[-1]
        if len(t) < 3:
            out.append(np.full_like(prev, np.nan))
        else:
            out.append(np.gradient(prev, t, axis=0, edge_order=2))
    return out


def _tracking(result: SimulationResult) -> dict[str, float]:
    """RMS and maximum Cartesian (mm) and joint (rad) tracking errors, and the path deviation (mm)."""
    e_cart = np.linalg.norm(result.y[:, :3] - result.y_ref[:, :3], axis=1) * 1e3
    e_joint = np.abs(result.q - result.q_ref)
    return {
        "cart_rms": float(np.sqrt(np.mean(e_cart**2))),
        "cart_max": float(np.max(e_cart)),
        "joint_rms": float(np.sqrt(np.mean(e_joint**2))),
        "joint_max": float(np.max(e_joint)),
        "path_max": float(np.max(result.path_deviation()) * 1e3),
        "path_rms": float(np.sqrt(np.mean(result.path_deviation() ** 2)) * 1e3),
    }


def _payload_text(result: SimulationResult) -> str:
    sim = result.problem.simulation
    text = f"payload {sim.payload:g} kg (controller model {sim.controller_payload:g} kg)"
    if getattr(sim, "mass_scale", 1.0) != 1.0:
        text += f", plant masses x{sim.mass_scale:g}"
    if getattr(sim, "noise_q", 0.0) or getattr(sim, "noise_qd", 0.0):
        text += f", noise q {sim.noise_q:g} rad / qd {sim.noise_qd:g} rad/s"
    return text


def figure6_caption(result: SimulationResult) -> str:
    """The caption of :func:`figure6`: MPC parameters, operating point, payload, errors.

    Parameters
    ----------
    result : SimulationResult
        A closed-loop run.

    Returns
    -------
    str
        Two lines of text, e.g. ``"MPC: N = 20, Ts = 0.01 s, ..."``.
    """
    p = result.problem
    err = _tracking(result)
    return (
        f"MPC: N = {result.horizon}, Ts = {p.Ts:g} s, Q_yW = {_diag(p.weights.qy)}, "
        f"Q_u = {_diag(p.weights.qu)}, solver {result.solver}.  "
        f"Operating point {p.path.point}, {_payload_text(result)}.\n"
        f"Tracking of point {p.path.point}: Cartesian error RMS {err['cart_rms']:.3g} mm, "
        f"max {err['cart_max']:.3g} mm; joint error RMS {err['joint_rms']:.3g} rad, "
        f"max {err['joint_max']:.3g} rad; deviation from the path max {err['path_max']:.3g} mm, "
        f"RMS {err['path_rms']:.3g} mm.  "
        "Reference: wide light lines; actual (simulated): dashed lines with markers."
    )


def _joint_styles(nj: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Colours and markers of nj joints (the paper's five first; they repeat past ten joints)."""
    k = len(_JOINT_COLOURS)
    return (tuple(_JOINT_COLOURS[j % k] for j in range(nj)), tuple(_JOINT_MARKERS[j % k] for j in range(nj)))


def _actual_handles(names: tuple[str, ...], colours: tuple[str, ...], markers: tuple[str, ...]) -> list[Line2D]:
    """Legend handles of the coordinates: their colour and marker (the style legend explains the lines)."""
    return [Line2D([], [], color=c, marker=m, label=n, **_ACT) for n, c, m in zip(names, colours, markers, strict=True)]


def _parameter_text(result: SimulationResult) -> str:
    """The MPC parameters block of the bottom-right panel."""
    p = result.problem
    err = _tracking(result)
    tau_changed = bool(np.any(np.abs(result.tau_planned - result.tau_applied) > 0.0))
    rows = [
        ("problem", p.name),
        ("horizon N", f"{result.horizon}"),
        ("Ts", f"{p.Ts:g} s"),
        ("Q_yW", _diag(p.weights.qy)),
        ("Q_u", _diag(p.weights.qu)),
        ("solver", result.solver),
        ("point", p.path.point),
        ("payload", f"{p.simulation.payload:g} kg (model {p.simulation.controller_payload:g} kg)"),
        ("Cart. error", f"RMS {err['cart_rms']:.3g} mm, max {err['cart_max']:.3g} mm"),
        ("joint error", f"RMS {err['joint_rms']:.3g} rad, max {err['joint_max']:.3g} rad"),
        ("saturation", "active" if tau_changed else "never active"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _legend_above(ax: Axes, handles: list | None = None, *, ncol: int) -> None:
    """A frameless legend above the axes, right-aligned: outside the data."""
    kw = {"handles": handles} if handles is not None else {}
    ax.legend(**kw, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=ncol, fontsize=7.5, frameon=False,
              borderaxespad=0.15, handlelength=2.6, columnspacing=1.0)


def _style_axes(ax: Axes, ylabel: str, show_x: bool) -> None:
    ax.set_ylabel(ylabel, fontsize=9)
    ax.grid(True, linewidth=0.4, alpha=0.6)
    ax.tick_params(labelsize=8)
    ax.margins(x=0.0)
    if show_x:
        ax.set_xlabel("t (s)", fontsize=9)
    else:
        ax.tick_params(labelbottom=False)


def _plot_pair(
    ax: Axes,
    t: np.ndarray,
    ref: np.ndarray,
    act: np.ndarray,
    names: tuple[str, ...],
    colours: tuple[str, ...],
    markers: tuple[str, ...],
    clip: bool = False,
) -> bool:
    """Plot reference (wide light band) and actual (dashed, markers) columns; return True when clipped.

    All reference bands are drawn first, then the actual lines on top, in the order of ``names``;
    the markers of coordinate j start at sample ``j * spacing / len(names)``, so curves lying on
    one another keep their own markers visible.
    """
    spacing = max(len(t) // _N_MARKS, 1)
    for j, (name, colour) in enumerate(zip(names, colours, strict=True)):
        ax.plot(t, ref[:, j], color=colour, label=f"{name} reference", **_REF)
    for j, (name, colour, marker) in enumerate(zip(names, colours, markers, strict=True)):
        ax.plot(t, act[:, j], color=colour, marker=marker, markevery=(j * spacing // len(names), spacing),
                label=name, **_ACT)
    if not clip:
        return False
    lo, hi = float(np.min(ref)), float(np.max(ref))
    if hi - lo <= 1e-9:  # a flat reference gives no range to clip to (it would zoom into round-off)
        return False
    span = hi - lo
    a_lo, a_hi = np.nanmin(act), np.nanmax(act)
    if np.isfinite(a_lo) and (a_lo < lo - _JERK_CLIP * span or a_hi > hi + _JERK_CLIP * span):
        pad = 0.5 * span
        ax.set_ylim(lo - pad, hi + pad)
        return True
    return False


def mark_task_binding(ax: Axes, result: SimulationResult) -> list:
    """Shade the times where a task-space constraint bound (:meth:`SimulationResult.task_binding`) on ``ax``.

    One light band per stretch of steps where any constraint was within its binding tolerance of
    its margin. Returns the legend handle (a list of one patch), empty when no constraint bound.
    """
    from matplotlib.patches import Patch

    bound = result.task_binding()
    if bound is None or not np.any(bound):
        return []
    t = np.asarray(result.t)
    any_bound = np.any(bound, axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], any_bound.astype(int), [0]])))
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[start], t[stop - 1] + dt, color=_TASK_COLOUR, alpha=0.25, linewidth=0, zorder=0)
    from mpcarm.control.task_space import constraint_names

    names = ", ".join(n for n, b in zip(constraint_names(result.problem.limits.task), bound.any(axis=0), strict=True)
                      if b)
    return [Patch(color=_TASK_COLOUR, alpha=0.25, label=f"task constraint bound ({names})")]


def figure6(result: SimulationResult, path: str | os.PathLike[str] | None = None, *,
            label: str | None = TITLE_LABEL) -> Figure:
    """Draw the paper's Fig. 6 for a closed-loop run.

    Parameters
    ----------
    result : SimulationResult
        The run, from :func:`mpcarm.simulation.simulate`.
    path : str or os.PathLike, optional
        When given, the figure is also written there, in the format of its suffix (see
        :func:`save_figure6`).
    label : str or None
        What the title starts with (default ``"Fig. 6"``); None or ``""`` leaves it out, for a
        paper that numbers its own figures.

    For a URDF arm (``result.rotation`` not None) the figure is
    :func:`mpcarm.report.arm_figure.arm_figure`: the frame's position and orientation errors and
    the joints against their limits.

    Returns
    -------
    matplotlib.figure.Figure
        The paper's arm: a 12 x 14 inch figure with a 6 x 2 grid of axes (the bottom-right one holds the
        parameter text and has its frame turned off) and one more axes, the right-hand
        (Cartesian error, mm) axis twinned with the tracking-error panel; the caption is a
        figure text under the axes, the title the figure's suptitle.
    """
    if result.rotation is not None:  # a URDF arm: its frame's pose errors, its joints against their limits
        from mpcarm.report.arm_figure import arm_figure

        fig = arm_figure(result, label=label)
        if path is not None:
            save_figure6(result, path, figure=fig)
        return fig
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(6, 2, left=0.075, right=0.93, top=0.925, bottom=0.075,
                            hspace=0.42, wspace=0.2)
    n = len(result.t)
    t = np.asarray(result.t)
    ref = result.reference
    ref_y = [np.asarray(a)[:n] for a in (ref.y, ref.yd, ref.ydd, ref.yddd)]
    act_y = _derivatives(t, np.asarray(result.y))

    axes: list[list[Axes]] = [[None, None] for _ in range(6)]  # type: ignore[list-item]
    for row in range(6):
        for col in range(2):
            share = axes[0][col] if row > 0 and not (row == 5 and col == 1) else None
            axes[row][col] = fig.add_subplot(grid[row, col], sharex=share)

    # Rows 1-4: Cartesian coordinates and their derivatives.
    for k in range(4):
        left, right = axes[k]
        clipped = _plot_pair(left, t, ref_y[k][:, :3], act_y[k][:, :3], _POS, _POS_COLOURS, _POS_MARKERS,
                             clip=k == 3)
        clipped |= _plot_pair(right, t, ref_y[k][:, 3:], act_y[k][:, 3:], _ORI_TEX, _ORI_COLOURS, _ORI_MARKERS,
                              clip=k == 3)
        note = "\n[actual clipped]" if clipped else ""
        _style_axes(left, f"position {_DERIV_NAMES[k]}\n({_POS_UNITS[k]}){note}", show_x=False)
        _style_axes(right, f"orientation {_DERIV_NAMES[k]}\n({_ORI_UNITS[k]}){note}", show_x=False)
    _legend_above(axes[0][0], _actual_handles(_POS, _POS_COLOURS, _POS_MARKERS), ncol=3)
    _legend_above(axes[0][1], _actual_handles(_ORI_TEX, _ORI_COLOURS, _ORI_MARKERS), ncol=2)
    axes[0][0].set_title(f"Position of point {result.problem.path.point}", fontsize=10, loc="left")
    axes[0][1].set_title(f"Orientation of point {result.problem.path.point}", fontsize=10, loc="left")

    # Row 5: joint coordinates and tracking errors.
    nj = np.asarray(result.q).shape[1]
    colours, markers = _joint_styles(nj)
    q_names = tuple(f"$q_{j + 1}$" for j in range(nj))
    ax_q, ax_e = axes[4]
    _plot_pair(ax_q, t, np.asarray(result.q_ref), np.asarray(result.q), q_names, colours, markers)
    _style_axes(ax_q, "joint coordinates\n(rad)", show_x=False)
    _legend_above(ax_q, _actual_handles(q_names, colours, markers), ncol=nj)
    e_q = (np.asarray(result.q) - np.asarray(result.q_ref)) * 1e3
    for j in range(nj):
        ax_e.plot(t, e_q[:, j], color=colours[j], linewidth=1.0, label=rf"$\Delta q_{j + 1}$")
    e_cart = np.linalg.norm(np.asarray(result.y)[:, :3] - np.asarray(result.y_ref)[:, :3], axis=1) * 1e3
    _style_axes(ax_e, "joint errors\n" + r"$\Delta q = q - q_{ref}$ (mrad)", show_x=False)
    ax_c = ax_e.twinx()  # the Cartesian error in its own unit, on its own axis
    ax_c.plot(t, e_cart, color="black", linewidth=1.1, label=r"$\|e_{xyz}\|$ (right)")
    ax_c.set_ylabel("Cartesian position error (mm)", fontsize=9)
    ax_c.tick_params(labelsize=8)
    ax_c.margins(x=0.0)
    ax_c.set_ylim(0.0, 1.05 * max(float(np.max(e_cart)), 1e-12))
    handles = ax_e.get_lines() + ax_c.get_lines() + mark_task_binding(ax_e, result)
    _legend_above(ax_e, handles, ncol=nj + 1)

    # Row 6: control actions and the MPC parameters.
    ax_u, ax_p = axes[5]
    tu = t[: len(result.tau_planned)]
    saturated = bool(np.any(np.abs(result.tau_planned - result.tau_applied) > 0.0))
    for j in range(nj):
        ax_u.step(tu, result.tau_planned[:, j], where="post", color=colours[j],
                  linewidth=1.3, label=rf"$\tau_{j + 1}$")
        if saturated:
            ax_u.step(tu, result.tau_applied[:, j], where="post", color=colours[j],
                      linestyle="--", linewidth=1.0)
    _style_axes(ax_u, "control actions\n(N m)", show_x=True)
    _legend_above(ax_u, ncol=nj)
    ax_u.set_title("planned (solid)" + (", applied after saturation (dashed)" if saturated
                                        else " = applied (no saturation)"), fontsize=9, loc="left", pad=14)
    for row in range(4):
        axes[row][1].tick_params(labelbottom=False)
    axes[4][1].tick_params(labelbottom=True)
    axes[4][1].set_xlabel("t (s)", fontsize=9)

    ax_p.set_axis_off()
    ax_p.set_title("MPC parameters", fontsize=10, loc="left")
    ax_p.text(0.0, 1.0, _parameter_text(result), transform=ax_p.transAxes, va="top", ha="left",
              family="monospace", fontsize=8.5)

    style_legend = [
        Line2D([], [], color="0.2", label="reference", **_REF),
        Line2D([], [], color="0.2", marker="o", label="actual (simulated)", **_ACT),
    ]
    fig.legend(handles=style_legend, loc="upper right", ncol=2, fontsize=9, frameon=False,
               bbox_to_anchor=(0.985, 0.995))
    p = result.problem
    title = f"{label} - closed-loop run '{p.name}'" if label else f"Closed-loop run '{p.name}'"
    if p.description:
        title += f"\n{p.description}"
    fig.suptitle(title, x=0.075, ha="left", y=0.995, va="top", fontsize=11)
    fig.text(0.075, 0.012, figure6_caption(result), ha="left", va="bottom", fontsize=8.5, wrap=True)
    if path is not None:
        save_figure6(result, path, figure=fig)
    return fig


def figure_format(path: str | os.PathLike[str], fmt: str | None = None) -> str:
    """The file format of Fig. 6 for ``path``: ``fmt`` if given, else the suffix (``png``, ``svg``, ``pdf``).

    Raises
    ------
    ParameterError
        The format (or the suffix) is not one of :data:`FORMATS`.
    """
    from mpcarm.exceptions import ParameterError

    name = (fmt if fmt is not None else Path(path).suffix.lstrip(".")).lower()
    if name not in FORMATS:
        what = f"format {fmt!r}" if fmt is not None else f"the suffix of {os.fspath(path)!r}"
        raise ParameterError("format", f"{what} is not one of {', '.join(FORMATS)}", fmt or os.fspath(path))
    return name


def save_figure6(
    result: SimulationResult,
    path: str | os.PathLike[str],
    figure: Figure | None = None,
    fmt: str | None = None,
) -> Path:
    """Write Fig. 6 of a run as PNG, SVG or PDF, atomically.

    The image goes to a temporary file in the destination folder, which is then renamed
    over ``path`` (:func:`os.replace`), so a reader never sees a half-written file.

    Parameters
    ----------
    result : SimulationResult
        The run.
    path : str or os.PathLike
        Destination file; its folder must exist.
    figure : matplotlib.figure.Figure, optional
        An already drawn :func:`figure6` of ``result`` (saves drawing it again).
    fmt : {"png", "svg", "pdf"}, optional
        File format; default: the suffix of ``path``. SVG and PDF are vector figures (text
        kept as text in SVG, fonts embedded in PDF); PNG is written at :data:`DPI`.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ParameterError
        An unknown format (or suffix, when ``fmt`` is not given).
    """
    dest = Path(path)
    kind = figure_format(dest, fmt)
    fig = figure6(result) if figure is None else figure
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as fh:
            if kind == "svg":
                with matplotlib.rc_context({"svg.fonttype": "none"}):  # text stays text (editable, searchable)
                    fig.savefig(fh, format=kind)
            else:
                fig.savefig(fh, format=kind, dpi=DPI)
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()
    return dest
