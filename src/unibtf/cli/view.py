"""``unibtf view MATERIAL``: serve the WebGL viewer and a material package on 127.0.0.1."""

from __future__ import annotations

import tempfile
import threading
from pathlib import Path

from .command import arg, command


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
        from ..export.viewer_server import start_viewer_server

        with tempfile.TemporaryDirectory(prefix="unibtf-view-") as tmp:
            package = self.material
            if not (package / "package.json").is_file():
                from ..export.package import export_material_from

                package = export_material_from(self.material, Path(tmp) / "package",
                                               model=self.model, latent_size=self.latent_size,
                                               onnx=False)
            server = start_viewer_server(package, self.port)
            print(f"serving {package} at {server.url}", flush=True)
            if self.browser:
                import webbrowser

                webbrowser.open(server.url)
            try:
                threading.Event().wait()
            except KeyboardInterrupt:
                print("stopped")
            finally:
                server.close()
        return 0
