"""``report.html`` of a run: its summary table, Fig. 6 and the 3-D view on one self-contained page.

``mpcarm run PROBLEM --report`` writes it beside the run's other files (:func:`write_run_report`):

* **the summary**: the rows the command line prints (:func:`mpcarm.cli.summary_rows` of the run's
  ``summary()``, the same dictionary ``summary.json`` holds), as a table;
* **Fig. 6**: the PNG of the run, inside the page as a ``data:`` URI;
* **the 3-D view**: the run's ``view.html``, inside the page as an ``<iframe srcdoc>`` (the page
  holds the view's whole text, so it plays without the file beside it); with ``--no-view``, or
  when the view could not be written, a line saying so instead;
* the files of the run, linked by their names (relative: they work where the folder is).

The page loads nothing from elsewhere: it stands alone and works offline, like ``view.html``.
``mpcarm view RESULT_DIR`` rewrites it (with the new view) when the folder has one
(:func:`rewrite_run_report`).
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mpcarm.report.page import data_uri, page, table, write_text_atomic

REPORT_FILE = "report.html"
"""The file name ``mpcarm run --report`` writes."""

_MIME = {".png": "image/png", ".svg": "image/svg+xml"}


def run_report_html(summary: Mapping[str, Any], rows: Sequence[tuple[str, str]], *, figure: bytes | None,
                    figure_mime: str = "image/png", view_html: str | None = None, view_note: str | None = None,
                    files: Sequence[str] = ()) -> str:
    """The text of a run's ``report.html``.

    Parameters
    ----------
    summary : mapping
        The run's ``summary()`` (for its name, problem file and solver).
    rows : sequence of (str, str)
        The summary table: (label, value) as the command line prints them (:func:`mpcarm.cli.summary_rows`).
    figure : bytes or None
        Fig. 6 (PNG, or SVG with ``figure_mime``); None: the page says it is missing.
    figure_mime : str
        Its MIME type.
    view_html : str, optional
        The run's ``view.html``: embedded in an ``<iframe srcdoc>``.
    view_note : str, optional
        What the page says where the view would be, when ``view_html`` is None.
    files : sequence of str
        Names of the run's files in its folder, linked relative to the page.

    Returns
    -------
    str
    """
    name = str(summary.get("problem", "?"))
    esc = html.escape
    parts = [f"<h1>mpcarm run '{esc(name)}'</h1>"]
    source = summary.get("problem_file")
    parts.append("<p class=\"note\">" + (f"Problem file <code>{esc(str(source))}</code>. " if source else "")
                 + "The summary below is the one <code>mpcarm run</code> printed (its numbers are in "
                 "<code>summary.json</code>, docs/simulation.md explains each).</p>")
    nav = ["<a href=\"#summary\">summary</a>", "<a href=\"#fig6\">Fig. 6</a>", "<a href=\"#view\">3-D view</a>"]
    parts.append("<p>" + " &middot; ".join(nav) + "</p>")
    parts.append("<h2 id=\"summary\">Summary</h2>")
    parts.append(table(["quantity", "value"], [[esc(label), esc(value)] for label, value in rows], sortable=False,
                       css_class="facts", numbers=False))
    if files:
        parts.append("<p>Files: " + ", ".join(f"<a href=\"{esc(f)}\">{esc(f)}</a>" for f in files) + "</p>")
    parts.append("<h2 id=\"fig6\">Fig. 6</h2>")
    if figure is None:
        parts.append("<p class=\"note\">No figure (the run wrote no fig6.png).</p>")
    else:
        parts.append(f"<img alt=\"Fig. 6 of the run {esc(name)}\" src=\"{data_uri(figure, figure_mime)}\">")
    parts.append("<h2 id=\"view\">3-D view</h2>")
    if view_html is None:
        parts.append(f"<p class=\"note\" id=\"view-skipped\">{esc(view_note or 'The view was not written.')}</p>")
    else:
        parts.append("<p class=\"note\">The run's motion (view.html, embedded): drag to turn, scroll to zoom, "
                     "space to play or pause; <a href=\"view.html\">view.html</a> opens it alone.</p>")
        parts.append(f"<iframe class=\"view\" title=\"3-D view of the run {esc(name)}\" "
                     f"srcdoc=\"{html.escape(view_html, quote=True)}\"></iframe>")
    return page(f"mpcarm run {name}", "\n".join(parts), script=False)


def write_run_report(path: str | Path, summary: Mapping[str, Any], rows: Sequence[tuple[str, str]], *,
                     figure: bytes | None, figure_mime: str = "image/png", view: str | Path | None = None,
                     view_note: str | None = None, files: Sequence[str] = ()) -> Path:
    """Write a run's ``report.html`` (:func:`run_report_html`), atomically.

    Parameters
    ----------
    path : str or pathlib.Path
        The page to write.
    summary, rows, figure, figure_mime, view_note, files
        As :func:`run_report_html`.
    view : str or pathlib.Path, optional
        The run's ``view.html`` file, embedded; None: ``view_note`` instead.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    view_html = Path(view).read_text(encoding="utf-8") if view is not None else None
    text = run_report_html(summary, rows, figure=figure, figure_mime=figure_mime, view_html=view_html,
                           view_note=view_note, files=files)
    return write_text_atomic(path, text)


def folder_figure(folder: Path) -> tuple[bytes | None, str]:
    """Fig. 6 of a result folder: ``fig6.png``, else ``fig6.svg``; (None, "") when it has neither."""
    for suffix in (".png", ".svg"):
        f = folder / f"fig6{suffix}"
        if f.is_file():
            return f.read_bytes(), _MIME[suffix]
    return None, ""


def rewrite_run_report(folder: str | Path, rows_of: Any) -> Path | None:
    """Rewrite ``folder/report.html`` from the folder's files, if the folder has one; else do nothing.

    Parameters
    ----------
    folder : str or pathlib.Path
        A run's folder (``summary.json``, ``fig6.png``, ``view.html``).
    rows_of : callable
        ``summary -> [(label, value), ...]``: :func:`mpcarm.cli.summary_rows`.

    Returns
    -------
    pathlib.Path or None
        The page, or None when there was none.
    """
    folder = Path(folder)
    target = folder / REPORT_FILE
    if not target.is_file():
        return None
    summary = json.loads((folder / "summary.json").read_text())
    figure, mime = folder_figure(folder)
    view = folder / "view.html"
    files = [f for f in ("result.npz", "summary.json", "fig6.png", "fig6.svg", "fig6.pdf", "view.html")
             if (folder / f).is_file()]
    return write_run_report(target, summary, rows_of(summary), figure=figure, figure_mime=mime or "image/png",
                            view=view if view.is_file() else None, view_note="The run wrote no view.html.",
                            files=files)
