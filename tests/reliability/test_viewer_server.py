"""The viewer's HTTP server (``unibtf view``) over real requests on 127.0.0.1.

It serves regular files inside the package and viewer folders only: no file or folder
reached through a link that leaves them, no listings, no other Host, no NUL bytes.
"""

from __future__ import annotations

import http.client
import json
import os

import pytest

from unibtf.export.viewer_server import start_viewer_server, viewer_static_dir


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A server on a package with links into and out of itself (one per module)."""
    tmp_path = tmp_path_factory.mktemp("served")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_text("top secret")
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "package.json").write_text(json.dumps({"name": "t"}))
    (pkg / "sub" / "latents.bin").write_bytes(bytes(range(256)))
    os.symlink(outside / "secret.txt", pkg / "leak.txt")          # a file outside
    os.symlink(outside, pkg / "elsewhere")                        # a folder outside
    os.symlink(pkg / "sub" / "latents.bin", pkg / "alias.bin")    # a file inside
    os.symlink(pkg / "nowhere", pkg / "dangling")
    server = start_viewer_server(pkg)
    yield server
    server.close()


def _get(server, path, host=None, method="GET"):
    port = server.httpd.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        if host is not False:  # False: no Host header at all
            conn.putheader("Host", f"127.0.0.1:{port}" if host is None else host)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def test_package_and_viewer_files_are_served(served):
    assert _get(served, "/pkg/package.json") == (200, b'{"name": "t"}')
    assert _get(served, "/pkg/sub/latents.bin") == (200, bytes(range(256)))
    assert _get(served, "/pkg/alias.bin") == (200, bytes(range(256)))  # link kept inside
    status, body = _get(served, "/viewer/index.html?pkg=/pkg/")
    assert status == 200 and body == (viewer_static_dir() / "index.html").read_bytes()
    assert _get(served, "/pkg/package.json", method="HEAD") == (200, b"")


@pytest.mark.parametrize("path", ["/pkg/leak.txt", "/pkg/elsewhere/secret.txt",
                                  "/pkg/elsewhere/", "/pkg/elsewhere", "/pkg/dangling"])
def test_links_out_of_the_package_are_not_followed(served, path):
    status, body = _get(served, path)
    assert status == 404 and b"top secret" not in body and b"secret.txt" not in body


@pytest.mark.parametrize("path", ["/pkg/", "/pkg/sub/", "/pkg/sub", "/viewer/", "/", "/pkg"])
def test_no_directory_listings(served, path):
    status, body = _get(served, path)
    assert status == 404
    assert b"latents.bin" not in body and b"index.html" not in body


@pytest.mark.parametrize("path", ["/pkg/../outside/secret.txt", "/pkg/%2e%2e/outside/secret.txt",
                                  "/other/package.json", "/pkg/%2fetc%2fpasswd"])
def test_paths_outside_the_two_folders_are_not_found(served, path):
    status, body = _get(served, path)
    assert status == 404 and b"top secret" not in body


@pytest.mark.parametrize("host", ["evil.example:{port}", "127.0.0.1:1", "127.0.0.1",
                                  "localhost", "", False])
def test_other_host_headers_are_refused(served, host):
    port = served.httpd.server_address[1]
    status, body = _get(served, "/pkg/package.json",
                        host=host if host is False else host.format(port=port))
    assert status == 403 and b'"name"' not in body


def test_localhost_host_is_accepted(served):
    port = served.httpd.server_address[1]
    assert _get(served, "/pkg/package.json", host=f"LOCALHOST:{port}")[0] == 200


@pytest.mark.parametrize("path", ["/pkg/package.json%00", "/pkg/%00/x", "/pkg/%ff%fe.json"])
def test_nul_bytes_and_bad_utf8_answer_400(served, path):
    status, _ = _get(served, path)
    assert status == 400
    assert _get(served, "/pkg/package.json")[0] == 200  # the server is still up
