"""Fig. 6 for any arm: the tool's pose errors and the joints against their limits.

The paper's Fig. 6 (:mod:`mpcarm.report.figure6`) plots its arm's five operation coordinates
and their derivatives. A URDF arm's controlled frame has a position and an orientation on SO(3)
instead, and n joints, so its figure shows (4 rows x 2 columns):

1. the frame's position ``x, y, z`` (m), reference and actual | its position error per axis
   and its norm (mm);
2. the joint coordinates ``q_1 .. q_n`` (rad), reference and actual | the orientation error,
   the rotation vector of ``R_ref^T R`` in the frame (mrad) and its angle;
3. each joint's speed as a share of its limit, ``qd_j / qd_max_j`` | each joint's planned
   torque as a share of its limit, ``tau_j / tau_max_j``, with the limits at +-1 drawn;
4. the joint tracking errors (mrad) | the run's parameters and numbers.

The styles are Fig. 6's: the reference a wide light band, the actual a thin dashed line
with sparse markers.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mpcarm.report.figure6 import (
    _POS,
    _POS_COLOURS,
    _POS_MARKERS,
    DPI,
    TITLE_LABEL,
    _actual_handles,
    _joint_styles,
    _legend_above,
    _plot_pair,
    _style_axes,
    mark_task_binding,
)

if TYPE_CHECKING:
    from mpcarm.simulation.simulate import SimulationResult


def rotation_error_vectors(rotation: np.ndarray, rotation_ref: np.ndarray) -> np.ndarray:
    """The rotation vectors (rad) of ``R_ref^T R``, shape (K, 3): the orientation error in the reference frame.

    Parameters
    ----------
    rotation, rotation_ref : numpy.ndarray, shape (K, 3, 3)
        Actual and reference orientations.

    Returns
    -------
    numpy.ndarray, shape (K, 3)
        ``log(R_ref^T R)`` as axis times angle; its norm is the angle of
        :meth:`mpcarm.simulation.SimulationResult.orientation_error`.
    """
    from scipy.spatial.transform import Rotation

    rel = np.einsum("kji,kjl->kil", rotation_ref, rotation)
    return Rotation.from_matrix(rel).as_rotvec()


def _parameter_text(result: SimulationResult) -> str:
    p = result.problem
    s = result.summary()
    rows = [
        ("problem", p.name),
        ("robot", f"{s['robot']} ({s['joints']} joints), frame {p.point}"),
        ("plant", s["plant"]),
        ("horizon N", f"{result.horizon}"),
        ("Ts", f"{p.Ts:g} s"),
        ("solver", result.solver),
        ("payload", f"{p.simulation.payload:g} kg (model {p.simulation.controller_payload:g} kg)"),
        ("position error", f"RMS {s['cartesian_rms_mm']:.3g} mm, max {s['cartesian_max_mm']:.3g} mm"),
        ("orientation err.", f"RMS {s['orientation_rms_mrad']:.3g} mrad, max {s['orientation_max_mrad']:.3g} mrad"),
        ("torque limit", f"worst planned excess {s['tau_limit_excess']:.3g} N m"),
        ("speed limit", f"worst excess {s['qd_limit_excess']:.3g} rad/s"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def arm_figure(result: SimulationResult, *, label: str | None = TITLE_LABEL) -> Figure:
    """Draw the figure of a URDF arm's run (the layout in the module docstring).

    Parameters
    ----------
    result : SimulationResult
        A run with the frame's orientation (``result.rotation`` and ``rotation_ref`` not None).
    label : str or None
        What the title starts with.

    Returns
    -------
    matplotlib.figure.Figure
        A 12 x 11 inch figure with a 4 x 2 grid of axes (the bottom-right one holds text).
    """
    fig = Figure(figsize=(12.0, 11.0), dpi=DPI)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 2, left=0.075, right=0.97, top=0.9, bottom=0.075, hspace=0.45, wspace=0.22)
    axes = [[fig.add_subplot(grid[r, c]) for c in range(2)] for r in range(4)]
    t = np.asarray(result.t)
    nj = result.q.shape[1]
    colours, markers = _joint_styles(nj)
    q_names = tuple(f"$q_{j + 1}$" for j in range(nj))
    lim = result.limits

    ax, ax_e = axes[0]
    _plot_pair(ax, t, result.y_ref[:, :3], result.y[:, :3], _POS, _POS_COLOURS, _POS_MARKERS)
    _style_axes(ax, "frame position\n(m)", show_x=False)
    _legend_above(ax, _actual_handles(_POS, _POS_COLOURS, _POS_MARKERS), ncol=3)
    ax.set_title(f"Position of frame {result.problem.point}", fontsize=10, loc="left")
    e = (result.y[:, :3] - result.y_ref[:, :3]) * 1e3
    for j, name in enumerate(_POS):
        ax_e.plot(t, e[:, j], color=_POS_COLOURS[j], linewidth=1.0, label=f"e_{name}")
    ax_e.plot(t, np.linalg.norm(e, axis=1), color="black", linewidth=1.2, label="|e|")
    _style_axes(ax_e, "position error\n(mm)", show_x=False)
    _legend_above(ax_e, ax_e.get_lines() + mark_task_binding(ax_e, result), ncol=4)

    ax_q, ax_r = axes[1]
    _plot_pair(ax_q, t, result.q_ref, result.q, q_names, colours, markers)
    _style_axes(ax_q, "joint coordinates\n(rad)", show_x=False)
    _legend_above(ax_q, _actual_handles(q_names, colours, markers), ncol=min(nj, 7))
    rv = rotation_error_vectors(result.rotation, result.rotation_ref) * 1e3
    for j, name in enumerate(("r_x", "r_y", "r_z")):
        ax_r.plot(t, rv[:, j], color=_POS_COLOURS[j], linewidth=1.0, label=name)
    ax_r.plot(t, np.linalg.norm(rv, axis=1), color="black", linewidth=1.2, label="angle")
    _style_axes(ax_r, "orientation error\n" + r"log($R_{ref}^T R$) (mrad)", show_x=False)
    _legend_above(ax_r, ncol=4)

    ax_v, ax_t = axes[2]
    for j in range(nj):
        ax_v.plot(t, result.qd[:, j] / lim.qd_max[j], color=colours[j], linewidth=1.0, label=q_names[j])
    tu = t[: len(result.tau_planned)]
    for j in range(nj):
        ax_t.step(tu, result.tau_planned[:, j] / lim.tau_max[j], where="post", color=colours[j], linewidth=1.0,
                  label=rf"$\tau_{j + 1}$")
    for a, what in ((ax_v, "joint speed / limit\n" + r"$\dot q_j / \dot q_{max,j}$"),
                    (ax_t, "planned torque / limit\n" + r"$\tau_j / \tau_{max,j}$")):
        for side in (-1.0, 1.0):
            a.axhline(side, color="red", linewidth=0.8, linestyle=":")
        _style_axes(a, what, show_x=False)
        _legend_above(a, ncol=min(nj, 7))

    ax_j, ax_p = axes[3]
    e_q = (result.q - result.q_ref) * 1e3
    for j in range(nj):
        ax_j.plot(t, e_q[:, j], color=colours[j], linewidth=1.0, label=rf"$\Delta q_{j + 1}$")
    _style_axes(ax_j, "joint errors\n(mrad)", show_x=True)
    _legend_above(ax_j, ncol=min(nj, 7))
    for a in (axes[2][1],):
        a.tick_params(labelbottom=True)
        a.set_xlabel("t (s)", fontsize=9)
    ax_p.set_axis_off()
    ax_p.set_title("run", fontsize=10, loc="left")
    ax_p.text(0.0, 1.0, _parameter_text(result), transform=ax_p.transAxes, va="top", ha="left",
              family="monospace", fontsize=8.5)
    p = result.problem
    title = f"{label} - closed-loop run '{p.name}'" if label else f"Closed-loop run '{p.name}'"
    if p.description:
        title += f"\n{p.description}"
    fig.suptitle(title, x=0.075, ha="left", y=0.995, va="top", fontsize=11)
    return fig
