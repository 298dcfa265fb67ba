"""Headless Chromium in the tests: find it or skip saying why, and what a page's layout and tables show.

The pages are opened with :class:`mpcarm.report.browser.HeadlessChromium` (the DevTools protocol over
a pipe). Without Chromium the tests that need it skip with the install hint; ``.ci/run`` installs it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from mpcarm.report import browser

NAMESPACES = ("http://www.w3.org/", "http://www.collada.org/2005/11/COLLADASchema")
"""The only http(s) addresses a page may hold: XML namespaces, names and not places to load from."""


def chromium() -> str:
    """The Chromium executable, or skip the test saying how to install it."""
    exe = browser.find_chromium()
    if exe is None:
        pytest.skip(f"headless Chromium not found: {browser.INSTALL_HINT} (.ci/run installs it)")
    return exe


def urls(text: str) -> set[str]:
    """The http(s) addresses in a text."""
    return set(re.findall(r"https?://[^\s\"'<>)\\&]+", text))


def external_urls(text: str) -> list[str]:
    """The http(s) addresses of a page that are not XML namespaces (what it could load from elsewhere)."""
    return sorted(u for u in urls(text) if not u.startswith(NAMESPACES))


def assert_fits(b: browser.HeadlessChromium, page: Path, *, tables_too: bool = True) -> dict:
    """The open page is no wider than its window; with ``tables_too``, no table scrolls inside its wrapper."""
    o = b.overflow()
    assert o["scrollWidth"] <= o["clientWidth"], f"{page.name} overflows the page: {o}"
    assert not o["wide"], f"{page.name}: elements pass the window's right edge: {o['wide']}"
    if tables_too:
        assert not o["scrolled"], f"{page.name}: tables wider than the page scroll in their wrapper: {o['scrolled']}"
    return o


def table_index(b: browser.HeadlessChromium, header: str) -> int:
    """The index (among the page's tables) of the first table with a header cell ``header``."""
    i = b.evaluate("Array.from(document.querySelectorAll('table')).findIndex(function (t) { return t.tHead && "
                   "Array.from(t.tHead.rows[0].cells).some(function (c) { return c.textContent.trim() === "
                   f"{json.dumps(header)}; }}); }})")
    assert i >= 0, f"no table with a header {header!r}"
    return i


def headers(b: browser.HeadlessChromium, table: int) -> list[str]:
    """The header texts of the page's table number ``table``."""
    return b.evaluate(f"Array.from(document.querySelectorAll('table')[{table}].tHead.rows[0].cells)"
                      ".map(function (c) { return c.textContent.trim(); })")


def rows(b: browser.HeadlessChromium, table: int) -> list[list[str]]:
    """The cells' text of the page's table number ``table``, in the rows' order on the page."""
    return b.evaluate(f"Array.from(document.querySelectorAll('table')[{table}].tBodies[0].rows).map(function (r) "
                      "{ return Array.from(r.cells).map(function (c) { return c.textContent.trim(); }); })")


def click_header(b: browser.HeadlessChromium, table: int, column: int) -> str:
    """Click a header cell of the page's table number ``table`` (a click event); its ``aria-sort`` afterwards."""
    return b.evaluate(f"(function () {{ var th = document.querySelectorAll('table')[{table}].tHead.rows[0]"
                      f".cells[{column}]; th.dispatchEvent(new MouseEvent('click', {{bubbles: true}})); "
                      "return th.getAttribute('aria-sort'); })()")
