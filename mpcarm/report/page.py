"""Self-contained HTML pages: the style and the table sorting the reports share.

The run's ``report.html`` (:mod:`mpcarm.report.run_report`) and the ``solvers_bench`` reports
(``report.html``, ``study.html``, through ``solvers_bench.markdown_html``) are made of these parts, so
that they look and behave alike:

* :data:`STYLE`: a page at most 1180 px wide that fits narrower windows: tables in a small font with
  wrapping headers, numbers right-aligned, images scaled to the width. A table still wider than the
  page scrolls inside its wrapper (``div.table-wrap``), never the page.
* :data:`SORT_SCRIPT`: click a header of a ``table.sortable`` to sort its rows by that column,
  again to reverse; a column whose cells all start with a number (or are empty, ``-``) sorts
  numerically, the others as text (digits in text by value). ``window.mpcarmSort(table, column,
  descending)`` does the same from a script.

Nothing here loads anything from elsewhere: no external style sheet, font or script.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Sequence
from pathlib import Path

STYLE = """
*, *::before, *::after { box-sizing: border-box; }
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; font-size: 15px; line-height: 1.45;
  color: #111; max-width: 1180px; margin: 0 auto; padding: 0 12px 32px; }
h1 { font-size: 1.55em; } h2 { font-size: 1.3em; margin-top: 1.6em; } h3 { font-size: 1.08em; }
p, li { overflow-wrap: anywhere; }
img { max-width: 100%; height: auto; }
pre { white-space: pre-wrap; overflow-wrap: anywhere; background: #f6f7f9; padding: 6px 8px; }
code { font-size: 0.92em; overflow-wrap: anywhere; }
.table-wrap { max-width: 100%; overflow-x: auto; margin: 0.6em 0 1em; }
table { border-collapse: collapse; font-size: 12px; line-height: 1.3; }
th, td { border: 1px solid #c8ccd2; padding: 2px 4px; text-align: left; vertical-align: top; }
th { background: #eef1f5; font-weight: 600; font-size: 11px; overflow-wrap: anywhere; }
td { overflow-wrap: break-word; }
td.num { text-align: right; white-space: nowrap; font-variant-numeric: tabular-nums; }
tbody tr:nth-child(even) { background: #f9fafb; }
table.sortable th { cursor: pointer; user-select: none; }
table.sortable th:hover { background: #dde3ea; }
table.sortable th[aria-sort="ascending"]::after { content: " \\25B2"; font-size: 0.8em; }
table.sortable th[aria-sort="descending"]::after { content: " \\25BC"; font-size: 0.8em; }
table.facts td:first-child { font-weight: 600; white-space: nowrap; }
.note { color: #555; }
iframe.view { width: 100%; height: 620px; border: 1px solid #c8ccd2; }
"""
"""The reports' style sheet (inlined into each page)."""

SORT_SCRIPT = r"""
(function () {
  "use strict";
  var NUMBER = /^[-+\u2212]?(\d+\.?\d*|\.\d+)([eE][-+\u2212]?\d+)?/;
  function text(cell) {
    var v = cell ? cell.getAttribute("data-sort") : "";
    return (v === null ? cell.textContent : v).trim();
  }
  function number(s) {
    var m = NUMBER.exec(s);
    return m ? parseFloat(m[0].replace(/\u2212/g, "-")) : null;
  }
  function blank(s) { return s === "" || s === "-" || s === "\u2013"; }
  function sortTable(table, column, descending) {
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var keys = rows.map(function (r, i) {
      var s = text(r.cells[column]);
      return { s: s, n: number(s), i: i, row: r };
    });
    var numeric = keys.every(function (k) { return k.n !== null || blank(k.s); });
    var sign = descending ? -1 : 1;
    keys.sort(function (a, b) {
      var ea = blank(a.s), eb = blank(b.s);
      if (ea || eb) return ea === eb ? a.i - b.i : (ea ? 1 : -1);  // empty cells last, either way
      var c = numeric ? a.n - b.n : a.s.localeCompare(b.s, undefined, { numeric: true, sensitivity: "base" });
      return c !== 0 ? sign * c : a.i - b.i;  // stable
    });
    keys.forEach(function (k) { body.appendChild(k.row); });
    var heads = table.tHead.rows[0].cells;
    for (var j = 0; j < heads.length; j++)
      heads[j].setAttribute("aria-sort", j === column ? (descending ? "descending" : "ascending") : "none");
    return numeric;
  }
  window.mpcarmSort = sortTable;
  document.querySelectorAll("table.sortable").forEach(function (table) {
    if (!table.tHead || !table.tBodies.length) return;
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, j) {
      th.setAttribute("aria-sort", "none");
      th.title = "sort by this column (again: reverse)";
      th.addEventListener("click", function () {
        sortTable(table, j, th.getAttribute("aria-sort") === "ascending");
      });
    });
  });
})();
"""
"""The script that sorts ``table.sortable`` by the clicked column (inlined into each page)."""

_NUMERIC = re.compile(r"^[-+\u2212]?(\d+\.?\d*|\.\d+)([eE][-+\u2212]?\d+)?(\s*[/%(].*)?$")


def is_number(cell_text: str) -> bool:
    """Whether a cell reads as a number (``1.5``, ``-2e-3``, ``0/190``, ``12 (3)``): right-aligned by :data:`STYLE`."""
    return bool(_NUMERIC.match(cell_text.strip()))


def table(header: Sequence[str], rows: Sequence[Sequence[str]], *, sortable: bool = True,
          css_class: str = "", plain: Sequence[Sequence[str]] | None = None, numbers: bool = True) -> str:
    """An HTML table in its wrapper: ``<div class="table-wrap"><table>`` with ``<thead>`` and ``<tbody>``.

    Parameters
    ----------
    header : sequence of str
        The header cells, HTML.
    rows : sequence of sequence of str
        The body cells, HTML.
    sortable : bool
        Sorted by a click on a header (:data:`SORT_SCRIPT`).
    css_class : str
        More classes of the table.
    plain : sequence of sequence of str, optional
        The cells' text without markup, to tell numbers (right-aligned); default ``rows`` with tags removed.
    numbers : bool
        Right-align the cells that read as numbers (:func:`is_number`).

    Returns
    -------
    str
    """
    classes = " ".join(c for c in ("sortable" if sortable else "", css_class) if c)
    plain = plain if plain is not None else [[html.unescape(re.sub(r"<[^>]+>", "", c)) for c in r] for r in rows]
    head = "".join(f"<th>{c}</th>" for c in header)
    body = "".join("<tr>" + "".join(f'<td class="num">{c}</td>' if numbers and is_number(t) else f"<td>{c}</td>"
                                    for c, t in zip(r, p, strict=False)) + "</tr>\n" for r, p in zip(rows, plain,
                                                                                                 strict=True))
    cls = f' class="{classes}"' if classes else ""
    return f'<div class="table-wrap"><table{cls}><thead><tr>{head}</tr></thead><tbody>\n{body}</tbody></table></div>'


def data_uri(data: bytes, mime: str) -> str:
    """``data:<mime>;base64,...`` of ``data``: an image inside the page."""
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def page(title: str, body: str, *, script: bool = True) -> str:
    """A whole page: ``<head>`` with the title, :data:`STYLE` and a viewport; ``body`` (HTML); :data:`SORT_SCRIPT`.

    Parameters
    ----------
    title : str
        Plain text.
    body : str
        HTML.
    script : bool
        Include the sorting script.

    Returns
    -------
    str
    """
    js = f"<script>{SORT_SCRIPT}</script>\n" if script else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head>\n<body>\n{body}\n{js}</body></html>\n")


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file beside it: no half-written page is left."""
    out = Path(path)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
