"""Browser fixtures: Debian chromium driven by playwright, and a 127.0.0.1 file server.

The server's root holds ``viewer/`` (a link to the repository's viewer folder) and the
packages each test writes under ``packages/``. Tests skip with the reason where
chromium (looked up on PATH by `find_chromium`) or playwright is missing (``make test``
installs both).
"""

from __future__ import annotations

import functools
import http.server
import shutil
import threading
from pathlib import Path

import pytest

from unibtf.errors import UnibtfError
from unibtf.export.screenshot import CHROMIUM_ARGS, find_chromium

VIEWER_DIR = Path(__file__).resolve().parents[2] / "viewer"


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):  # keep pytest output clean
        pass


@pytest.fixture(scope="module")
def served_root(tmp_path_factory):
    """(root folder, base URL) of a server on 127.0.0.1 and a free port."""
    root = tmp_path_factory.mktemp("served")
    shutil.copytree(VIEWER_DIR, root / "viewer")
    (root / "packages").mkdir()
    handler = functools.partial(_QuietHandler, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield root, f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    try:
        chromium = find_chromium()
    except UnibtfError as e:
        pytest.skip(f"{e} (`make test` installs it)")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (pip install playwright)")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(profile), executable_path=chromium, headless=True,
            args=list(CHROMIUM_ARGS), viewport={"width": 900, "height": 600})
        yield ctx
        ctx.close()


@pytest.fixture
def page(browser):
    """A fresh page that records console errors and uncaught exceptions."""
    p = browser.new_page()
    p.console_errors = []
    p.on("console", lambda m: p.console_errors.append(m.text) if m.type == "error" else None)
    p.on("pageerror", lambda e: p.console_errors.append(f"uncaught: {e}"))
    yield p
    p.close()
