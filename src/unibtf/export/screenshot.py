"""A screenshot of the web viewer showing a material package, taken by headless chromium.

`screenshot_viewer(package_dir, out_png)` serves the viewer and the package on 127.0.0.1
(`viewer_server`), opens it in Debian's chromium through playwright (software WebGL2:
SwiftShader), waits until the full-resolution image is refined and saves a PNG.
Used for ``docs/viewer.png``:

    python -m unibtf.export.screenshot PKG docs/viewer.png --query "shape=1&light=40,30"
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from ..atomic import atomic_output
from ..errors import UnibtfError
from .viewer_server import start_viewer_server

__all__ = ["screenshot_viewer", "find_chromium", "CHROMIUM_ARGS", "CHROMIUM_NAMES"]

CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync")
"""Flags that run Debian chromium headless as root (no sandbox, no GPU, no network chatter)."""

CHROMIUM_NAMES = ("chromium", "chromium-browser")
"""Program names looked up on PATH, in order (Debian's package installs ``chromium``)."""


def find_chromium() -> str:
    """The chromium executable on PATH (``$UNIBTF_CHROMIUM`` names another); raises if none."""
    named = os.environ.get("UNIBTF_CHROMIUM")
    for name in ((named,) if named else CHROMIUM_NAMES):
        found = shutil.which(name)
        if found:
            return found
    raise UnibtfError(f"{named or ' / '.join(CHROMIUM_NAMES)}: chromium is not on PATH "
                      f"(apt-get install chromium, or set UNIBTF_CHROMIUM to its path)")


def screenshot_viewer(package_dir: str | os.PathLike, out_png: str | os.PathLike,
                      size: tuple[int, int] = (1000, 640), query: str = "",
                      chromium: str | None = None, timeout_s: float = 300) -> dict:
    """Save a PNG of the viewer on ``package_dir``; returns the page's ``viewerState``.

    ``query``: extra URL parameters (``shape=0&tiling=3&light=40,30&ab=1``); ``chromium``:
    the browser's executable (default: `find_chromium`).
    """
    if chromium is None:
        chromium = find_chromium()
    elif not Path(chromium).is_file():
        raise UnibtfError(f"{chromium}: chromium is not installed there (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    server = start_viewer_server(package_dir)
    try:
        with tempfile.TemporaryDirectory(prefix="unibtf-chromium-") as profile, \
                sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile, executable_path=chromium, headless=True, args=list(CHROMIUM_ARGS),
                viewport={"width": size[0], "height": size[1]})
            try:
                page = ctx.new_page()
                page.goto(server.url + ("&" + query if query else ""))
                page.wait_for_function("window.viewerState.refined || window.viewerState.error",
                                       timeout=timeout_s * 1000)
                state = page.evaluate("window.viewerState")
                if state.get("error"):
                    raise UnibtfError(f"{package_dir}: the viewer reports: {state['error']}")
                with atomic_output(out_png) as tmp:
                    page.screenshot(path=str(tmp.with_suffix(".png")))
                    tmp.with_suffix(".png").replace(tmp)
                return state
            finally:
                ctx.close()
    finally:
        server.close()


def _main() -> None:
    p = argparse.ArgumentParser(description="Screenshot of the unibtf viewer on a package")
    p.add_argument("package")
    p.add_argument("out_png")
    p.add_argument("--query", default="", help="extra URL parameters, e.g. shape=0&tiling=3")
    p.add_argument("--width", type=int, default=1000)
    p.add_argument("--height", type=int, default=640)
    a = p.parse_args()
    state = screenshot_viewer(a.package, a.out_png, (a.width, a.height), a.query)
    print(f"wrote {a.out_png} (full-resolution refine took {state.get('fullMs', 0):.0f} ms)")


if __name__ == "__main__":
    _main()
