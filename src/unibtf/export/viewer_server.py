"""Serving the web viewer and one material package from 127.0.0.1 (``unibtf view``).

The viewer's static files come from the repository's ``viewer/`` folder when unibtf is
an editable install (found relative to this package), else from the copy shipped in the
wheel as ``unibtf/viewer_static``. URLs: ``/viewer/...`` the page, ``/pkg/...`` the
package; the page opens ``/viewer/index.html?pkg=/pkg/``.

What is served: only regular files whose resolved path (symlinks followed) lies inside
the folder their URL names, so a link in a package to ``/etc/passwd`` or to a folder
elsewhere answers 404 like a missing file; never a directory listing; only requests
whose ``Host`` is ``127.0.0.1:PORT`` or ``localhost:PORT`` (403 otherwise: a page from
another site whose name was rebound to 127.0.0.1 cannot read the files); a URL that
decodes to a NUL byte or to invalid UTF-8 answers 400.
"""

from __future__ import annotations

import functools
import http.server
import os
import threading
from pathlib import Path
from urllib.parse import unquote, urlsplit

from ..errors import ParameterError, UnibtfError

__all__ = ["viewer_static_dir", "start_viewer_server", "ViewerServer"]


def viewer_static_dir() -> Path:
    """The folder holding the viewer's index.html (repository first, then the wheel's copy)."""
    here = Path(__file__).resolve().parent.parent  # src/unibtf
    for candidate in (here.parent.parent / "viewer", here / "viewer_static"):
        if (candidate / "index.html").is_file():
            return candidate
    raise UnibtfError(f"the viewer's files are missing: neither {here.parent.parent / 'viewer'} "
                      f"nor {here / 'viewer_static'} holds index.html")


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Maps /viewer/* to the static folder and /pkg/* to the package folder, nothing else."""

    def __init__(self, *args, viewer: Path, package: Path, **kwargs):
        self._roots = {"viewer": viewer, "pkg": package}
        super().__init__(*args, directory=str(viewer), **kwargs)

    def _host_allowed(self) -> bool:
        port = self.server.server_address[1]
        host = (self.headers.get("Host") or "").strip().lower()
        return host in (f"127.0.0.1:{port}", f"localhost:{port}")

    def _resolve(self, url: str) -> Path | int:
        """The regular file ``url`` names, resolved; else the HTTP status to answer."""
        try:
            decoded = unquote(urlsplit(url).path, errors="strict")
        except UnicodeDecodeError:
            return 400
        if "\x00" in decoded:
            return 400
        parts = [p for p in decoded.split("/") if p]
        if not parts or parts[0] not in self._roots or any(p in ("..", ".") for p in parts):
            return 404
        root = self._roots[parts[0]]
        try:
            target = root.joinpath(*parts[1:]).resolve(strict=True)
        except (OSError, RuntimeError, ValueError):  # missing, a link loop, a bad name
            return 404
        if not target.is_relative_to(root) or not target.is_file():
            return 404  # outside the folder (through a link), a folder, a device
        return target

    def send_head(self):
        if not self._host_allowed():
            self.send_error(403, "unexpected Host header (use 127.0.0.1 or localhost)")
            return None
        target = self._resolve(self.path)
        if isinstance(target, int):
            self.send_error(target)
            return None
        self._target = target
        return super().send_head()

    def translate_path(self, path: str) -> str:
        # only reached from send_head, after _resolve accepted the URL
        return str(self._target)

    def list_directory(self, path):  # never reached (folders are 404); no listings
        self.send_error(404)
        return None

    def end_headers(self):
        self.send_header("Cache-Control", "no-store")  # a re-export shows at once
        super().end_headers()

    def log_message(self, *args):
        pass


class ViewerServer:
    """A running server: ``.url`` opens the viewer on the package; ``.close()`` stops it."""

    def __init__(self, httpd: http.server.ThreadingHTTPServer, thread: threading.Thread):
        self.httpd = httpd
        self.thread = thread
        host, port = httpd.server_address[:2]
        self.base = f"http://{host}:{port}/"
        self.url = f"{self.base}viewer/index.html?pkg=/pkg/"

    def close(self) -> None:
        """Stop the server and its thread."""
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)


def start_viewer_server(package_dir: str | os.PathLike, port: int = 0) -> ViewerServer:
    """Serve the viewer and ``package_dir`` on 127.0.0.1:``port`` (0: a free port) in a
    background thread."""
    package_dir = Path(package_dir).resolve()
    if not (package_dir / "package.json").is_file():
        raise UnibtfError(f"{package_dir}: not a material package (no package.json)")
    handler = functools.partial(_Handler, viewer=viewer_static_dir().resolve(),
                                package=package_dir)
    try:
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as e:
        raise ParameterError("port", f"cannot listen on 127.0.0.1:{port} ({e.strerror}); pick "
                                     f"another {ParameterError.NAME}") from None
    thread = threading.Thread(target=httpd.serve_forever, name="unibtf-view", daemon=True)
    thread.start()
    return ViewerServer(httpd, thread)
