"""Headless Chromium for ``view.html``: open the page, wait until it shows the arm, take screenshots.

A small driver of the Chrome DevTools Protocol over ``--remote-debugging-pipe`` (the protocol's
JSON messages on two pipes, file descriptors 3 and 4 of the browser), standard library only: no
websocket client, no Playwright. WebGL runs on SwiftShader, Chromium's software renderer, so no GPU
or display is needed.

Used by the view's browser test (``tests/test_view.py``), by ``python -m solvers_bench.view`` (the
page's size and how soon it shows the arm) and to make the README's screenshot
(``python -m mpcarm.report.browser VIEW.html docs/img/view.png --t 2``).

Chromium is found as ``$MPCARM_CHROMIUM``, else ``chromium``, ``chromium-browser``, ``google-chrome``
on the ``PATH`` (:func:`find_chromium`). On Debian: ``apt-get install chromium``.
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mpcarm.exceptions import MpcarmError

NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
"""Executables :func:`find_chromium` looks for on the ``PATH``."""

INSTALL_HINT = "install Chromium (Debian: apt-get install -y chromium) or set MPCARM_CHROMIUM to its executable"
"""How to get a browser."""


OVERFLOW_JS = """(function () {
  var root = document.documentElement, width = root.clientWidth, wide = [], scrolled = [];
  document.querySelectorAll("body *").forEach(function (el) {
    var r = el.getBoundingClientRect();
    if (r.width > 0 && r.right > width + 0.5 && wide.length < 20 && !el.closest("div.table-wrap"))
      wide.push({tag: el.tagName, id: el.id, cls: String(el.className), right: r.right});
  });
  document.querySelectorAll("div.table-wrap").forEach(function (el, i) {
    if (el.scrollWidth > el.clientWidth)
      scrolled.push({index: i, scrollWidth: el.scrollWidth, clientWidth: el.clientWidth});
  });
  return {scrollWidth: root.scrollWidth, clientWidth: width, wide: wide, scrolled: scrolled};
})()"""
"""What :meth:`HeadlessChromium.overflow` runs in the page: the document's widths and what passes the window."""


class BrowserError(MpcarmError, RuntimeError):
    """Chromium is missing, failed, timed out, or the page reported an error."""


def find_chromium() -> str | None:
    """The Chromium executable: ``$MPCARM_CHROMIUM``, else the first of :data:`NAMES` on the ``PATH``, else None."""
    env = os.environ.get("MPCARM_CHROMIUM")
    if env:
        return shutil.which(env) or (env if Path(env).is_file() else None)
    for name in NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def _high_fd(fd: int) -> int:
    """``fd`` moved to a number >= 10 (close-on-exec), so that the child's dup2 onto 3 and 4 clobbers nothing."""
    new = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return new


class HeadlessChromium:
    """A headless Chromium with one page, driven over the DevTools pipe.

    Parameters
    ----------
    executable : str, optional
        Default :func:`find_chromium`.
    width, height : int
        The page's size (CSS pixels; one device pixel each).
    timeout : float
        Seconds any one wait may take.

    Raises
    ------
    BrowserError
        No Chromium, or it does not start.
    """

    def __init__(self, executable: str | None = None, *, width: int = 960, height: int = 640,
                 timeout: float = 60.0) -> None:
        exe = executable or find_chromium()
        if exe is None:
            raise BrowserError(f"no Chromium found; {INSTALL_HINT}")
        self.width, self.height, self.timeout = int(width), int(height), float(timeout)
        self._profile = tempfile.TemporaryDirectory(prefix="mpcarm-chromium-")
        cmd_r, cmd_w = os.pipe()
        resp_r, resp_w = os.pipe()
        cmd_r, resp_w = _high_fd(cmd_r), _high_fd(resp_w)

        def child_fds() -> None:  # the browser reads commands on fd 3 and writes answers on fd 4
            os.dup2(cmd_r, 3)
            os.dup2(resp_w, 4)

        args = [exe, "--headless", "--remote-debugging-pipe", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--hide-scrollbars", "--mute-audio", "--no-first-run", "--no-default-browser-check",
                "--disable-extensions", "--disable-background-networking", "--disable-sync",
                f"--user-data-dir={self._profile.name}", f"--window-size={self.width},{self.height}", "about:blank"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to run as root with its sandbox
        try:
            self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, close_fds=False, preexec_fn=child_fds)
        except OSError as exc:
            self._profile.cleanup()
            raise BrowserError(f"cannot start {exe}: {exc}") from exc
        finally:
            os.close(cmd_r)
            os.close(resp_w)
        self._out, self._in = cmd_w, resp_r
        self._buf = b""
        self._id = 0
        self._session: str | None = None
        try:
            target = self.call("Target.createTarget", {"url": "about:blank"}, session=False)["targetId"]
            self._session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True},
                                      session=False)["sessionId"]
            self.call("Emulation.setDeviceMetricsOverride", {"width": self.width, "height": self.height,
                                                            "deviceScaleFactor": 1, "mobile": False})
            self.call("Page.enable")
        except BaseException:
            self.close()
            raise

    # -- the protocol ----------------------------------------------------------------------------
    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"Chromium did not answer within {self.timeout:g} s")
            ready, _, _ = select.select([self._in], [], [], left)
            if ready:
                chunk = os.read(self._in, 1 << 20)
                if not chunk:
                    raise BrowserError(f"Chromium exited (status {self._proc.poll()})")
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def call(self, method: str, params: dict[str, Any] | None = None, *, session: bool = True,
             timeout: float | None = None) -> dict[str, Any]:
        """Send one DevTools command and return its result.

        Raises
        ------
        BrowserError
            The command failed, or no answer within ``timeout`` (default :attr:`timeout`).
        """
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session and self._session is not None:
            msg["sessionId"] = self._session
        data = json.dumps(msg).encode("utf-8") + b"\0"
        while data:
            data = data[os.write(self._out, data):]
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            answer = self._read_message(deadline)
            if answer.get("id") == self._id:
                if "error" in answer:
                    raise BrowserError(f"{method}: {answer['error'].get('message', answer['error'])}")
                return answer.get("result", {})

    def evaluate(self, expression: str, *, await_promise: bool = False) -> Any:
        """The value of a JavaScript expression in the page (a promise awaited with ``await_promise``)."""
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": await_promise})
        if "exceptionDetails" in res:
            raise BrowserError(f"the page raised: {res['exceptionDetails'].get('text', '')} "
                               f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res.get("result", {}).get("value")

    # -- pages -----------------------------------------------------------------------------------
    def open_page(self, path: str | Path, ready: str = "document.readyState === 'complete'",
                  fragment: str = "") -> float:
        """Load a page (``#fragment`` appended) and wait until the JavaScript expression ``ready`` is true.

        Returns
        -------
        float
            Seconds from the navigation until ``ready`` held.

        Raises
        ------
        BrowserError
            ``ready`` did not hold within :attr:`timeout`, or raised.
        """
        url = Path(path).resolve().as_uri() + (f"#{fragment}" if fragment else "")
        self.call("Page.navigate", {"url": "about:blank"})  # a new document, even if only the fragment differs
        start = time.monotonic()
        self.call("Page.navigate", {"url": url})
        while True:
            try:
                done = self.evaluate(f"(function () {{ try {{ return !!({ready}); }} "
                                     "catch (e) { return false; } })()")
            except BrowserError:
                done = False  # the navigation replaced the context under the call
            elapsed = time.monotonic() - start
            if done and self.evaluate("document.readyState") == "complete":
                return elapsed
            if elapsed > self.timeout:
                raise BrowserError(f"{path}: {ready} did not hold within {self.timeout:g} s")
            time.sleep(0.02)

    def overflow(self) -> dict[str, Any]:
        """How the open page fits its window: :data:`OVERFLOW_JS`'s answer.

        Returns
        -------
        dict
            ``scrollWidth`` and ``clientWidth`` of the document (it overflows when the first is larger),
            ``wide``: up to 20 elements, outside the table wrappers, whose right edge passes ``clientWidth``
            (tag, id, class, right edge), and ``scrolled``: the ``div.table-wrap`` wrappers whose content is
            wider than they are (they scroll inside), each with its ``scrollWidth`` and ``clientWidth``.
        """
        return self.evaluate(OVERFLOW_JS)

    # -- the view --------------------------------------------------------------------------------
    def open_view(self, path: str | Path, fragment: str = "") -> float:
        """Load a ``view.html`` (``#fragment`` appended) and wait until it shows the arm.

        Returns
        -------
        float
            Seconds from the navigation to ``window.mpcarmView.ready`` (the scene drawn and rendered).

        Raises
        ------
        BrowserError
            The page reported an error, or was not ready within :attr:`timeout`.
        """
        url = Path(path).resolve().as_uri() + (f"#{fragment}" if fragment else "")
        self.call("Page.navigate", {"url": "about:blank"})  # a new document, even if only the fragment differs
        start = time.monotonic()
        self.call("Page.navigate", {"url": url})
        while True:
            state = self.evaluate("window.mpcarmView ? {ready: window.mpcarmView.ready, "
                                  "error: window.mpcarmView.error} : null")
            elapsed = time.monotonic() - start
            if state and state.get("error"):
                raise BrowserError(f"{path}: the page failed: {state['error']}")
            if state and state.get("ready"):
                return elapsed
            if elapsed > self.timeout:
                raise BrowserError(f"{path} did not show the scene within {self.timeout:g} s")
            time.sleep(0.02)

    def show(self, t: float, hide: Sequence[str] = ()) -> None:
        """Seek the open view to time ``t`` (s), paused, with the parts ``hide`` hidden; wait until it is drawn.

        The same as opening the page with ``#t=<t>&hide=<...>`` (it sets that fragment).
        """
        frag = f"t={float(t)!r}" + (f"&hide={','.join(hide)}" if hide else "")
        self.evaluate(f"window.mpcarmView.show({json.dumps(frag)})", await_promise=True)

    def screenshot(self) -> bytes:
        """The page as a PNG."""
        data = self.call("Page.captureScreenshot", {"format": "png"})["data"]
        return base64.b64decode(data)

    def close(self) -> None:
        """Close the browser (and its temporary profile)."""
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            try:
                self.call("Browser.close", session=False, timeout=5.0)
            except (BrowserError, OSError):
                pass
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for fd in (getattr(self, "_out", None), getattr(self, "_in", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._out = self._in = None
        self._profile.cleanup()

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def screenshot_view(view: str | Path, out: str | Path, t: float, *, hide: Sequence[str] = (), width: int = 960,
                    height: int = 640, executable: str | None = None) -> float:
    """Open a ``view.html`` at time ``t`` (its ``#t=`` fragment) and write a PNG screenshot of it.

    Returns
    -------
    float
        Seconds until the page showed the arm.
    """
    frag = f"t={float(t)!r}" + (f"&hide={','.join(hide)}" if hide else "")
    with HeadlessChromium(executable, width=width, height=height) as browser:
        ready = browser.open_view(view, frag)
        Path(out).write_bytes(browser.screenshot())
    return ready


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mpcarm.report.browser VIEW.html OUT.png [--t T] [--size WxH]``: one screenshot."""
    parser = argparse.ArgumentParser(prog="python -m mpcarm.report.browser", description=main.__doc__)
    parser.add_argument("view")
    parser.add_argument("out")
    parser.add_argument("--t", type=float, default=0.0, help="animation time (s)")
    parser.add_argument("--size", default="960x640", help="page size WxH (pixels)")
    args = parser.parse_args(argv)
    w, h = (int(x) for x in args.size.lower().split("x"))
    ready = screenshot_view(args.view, args.out, args.t, width=w, height=h)
    print(f"{args.out}: shown after {ready:.2f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
