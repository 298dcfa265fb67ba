"""A minimal markdown-to-HTML converter for the reports: headings, paragraphs, lists, tables, images, code.

The page is made of :mod:`mpcarm.report.page`'s parts: its style (the tables fit the page: a small
font, wrapping headers, a table still too wide scrolls inside its wrapper) and its sorting script
(click a header to sort by that column). Nothing is loaded from elsewhere.
"""

from __future__ import annotations

import html
import re

from mpcarm.report.page import page, table


def _inline(text: str) -> str:
    t = html.escape(text, quote=False)
    t = re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r'<img alt="\1" src="\2">', t)
    t = re.sub(r"\[([^\]]+)\]\(([^)]+)\)", r'<a href="\2">\1</a>', t)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)
    t = re.sub(r"(?<![\w*])\*(\w[^*]*?)\*(?![\w*])", r"<em>\1</em>", t)
    return t


def _cell(text: str) -> str:
    """A table cell: :func:`_inline`, with a break opportunity (``<wbr>``) after each ``_ : /`` of its text.

    Names such as ``limits_fast_move`` or ``qpsolvers:proxqp`` may then wrap, so that wide tables
    fit the page; the text (what the sorting reads) is unchanged.
    """
    parts = re.split(r"(<[^>]*>)", _inline(text))
    return "".join(p if p.startswith("<") else re.sub(r"([_:/])(?=\w)", r"\1<wbr>", p) for p in parts)


def to_html(md: str, title: str = "report") -> str:
    """Convert the subset of markdown the reports use into a standalone HTML page (sortable tables)."""
    out: list[str] = []
    lines = md.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            out.append("<pre>" + html.escape("\n".join(lines[i + 1:j])) + "</pre>")
            i = j + 1
            continue
        m = re.match(r"(#{1,6}) (.*)", line)
        if m:
            n = len(m.group(1))
            out.append(f"<h{n}>{_inline(m.group(2))}</h{n}>")
        elif line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            body = [r for r in rows[1:] if not all(set(c) <= set("-: ") for c in r)]
            out.append(table([_cell(c) for c in rows[0]], [[_cell(c) for c in r] for r in body]))
            continue
        elif line.startswith("- "):
            items = []
            while i < len(lines) and lines[i].startswith("- "):
                item = lines[i][2:]
                while i + 1 < len(lines) and lines[i + 1].startswith("  ") and lines[i + 1].strip():
                    i += 1
                    item += " " + lines[i].strip()
                items.append(f"<li>{_inline(item)}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
            continue
        elif line.strip():
            para = [line]
            while i + 1 < len(lines) and lines[i + 1].strip() and not re.match(r"(#|\||- |```)", lines[i + 1]):
                i += 1
                para.append(lines[i])
            out.append("<p>" + _inline(" ".join(para)) + "</p>")
        i += 1
    return page(title, "\n".join(out))
