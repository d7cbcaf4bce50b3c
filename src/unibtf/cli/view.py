"""``unibtf view MATERIAL``: serve the WebGL viewer and a material package on 127.0.0.1.

A MATERIAL that is not a package is exported first into a temporary folder
``unibtf-view-HOST-PID-RANDOM`` in the system's temporary directory (``TMPDIR``). It is
removed when the command ends: normally, on Ctrl-C (SIGINT), and on SIGTERM / SIGHUP,
which are turned into a clean exit while the command runs. A SIGKILL cannot be caught;
the next ``unibtf view`` removes such folders whose process is gone (the naming rule
and the staleness test of `unibtf.atomic`).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import tempfile
import threading
from pathlib import Path

from .command import arg, command

_TEMP_PREFIX = "unibtf-view-"


def _sweep_stale_view_folders(root: Path) -> None:
    """Remove the temporary packages of ``unibtf view`` runs that were killed."""
    from ..atomic import owner_is_gone

    pattern = re.compile(rf"{_TEMP_PREFIX}([0-9a-f]{{8}})-(\d+)-[A-Za-z0-9_]+")
    with contextlib.suppress(OSError), os.scandir(root) as it:
        for entry in it:
            m = pattern.fullmatch(entry.name)
            if (m and entry.is_dir(follow_symlinks=False) and owner_is_gone(m[1], int(m[2]))
                    and entry.stat(follow_symlinks=False).st_uid == os.getuid()):
                shutil.rmtree(entry.path, ignore_errors=True)


@contextlib.contextmanager
def _signals_exit():
    """While active, SIGTERM and SIGHUP raise SystemExit(128 + signal) in the main
    thread, so that ``finally`` blocks and context managers clean up."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    previous = {}
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None:
            previous[sig] = signal.signal(sig, _exit)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@command("view")
class View:
    """Serve the browser viewer with a material on 127.0.0.1 and print its URL.

    MATERIAL is a package folder written by `unibtf export`, or anything `unibtf export`
    accepts (it is exported to a temporary folder first). Stop with Ctrl-C.

    Example: unibtf view out/fabric12_pkg
    Example: unibtf view data/db/fabric12.h5 --port 8000 --browser
    """

    material: Path = arg(help="package folder, latent-map file or BTF", positional=True)
    port: int = arg(0, help="port on 127.0.0.1 (0: any free port)")
    browser: bool = arg(False, help="open the URL in the default web browser")
    model: str = arg("default", help="codec for a non-package MATERIAL ('default': shipped)")
    latent_size: int | None = arg(None, help="latent size of the shipped model")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..atomic import owner_tag
        from ..errors import UnibtfError
        from ..export.viewer_server import start_viewer_server

        if not 0 <= self.port <= 65535:
            raise UnibtfError(f"--port must be 0 .. 65535 (0: any free port), got {self.port}")
        _sweep_stale_view_folders(Path(tempfile.gettempdir()))
        with _signals_exit(), \
                tempfile.TemporaryDirectory(prefix=f"{_TEMP_PREFIX}{owner_tag()}-") as tmp:
            package = self.material
            if not (package / "package.json").is_file():
                from ..export.package import export_material_from

                package = export_material_from(self.material, Path(tmp) / "package",
                                               model=self.model, latent_size=self.latent_size,
                                               onnx=False)
            server = start_viewer_server(package, self.port)
            try:  # from here on Ctrl-C is a clean stop (a test sends it right after the URL)
                print(f"serving {package} at {server.url}", flush=True)
                if self.browser:
                    import webbrowser

                    webbrowser.open(server.url)
                threading.Event().wait()
            except KeyboardInterrupt:
                print("stopped")
            finally:
                server.close()
        return 0
