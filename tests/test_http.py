"""The viewer's HTTP listener (edge/http.py): paths, types, caching, limits, CLI, package data."""

from __future__ import annotations

import asyncio
import gzip
import hashlib
import http.client
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from edge import config
from edge import http as web
from edge.cli import cli
from edge.errors import EdgeError

ROOT = Path(__file__).resolve().parents[1]
VENDOR = web.STATIC / "vendor"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Loop:
    """An asyncio loop in a thread, for running the server beside synchronous clients."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def run(self, coro: Any, timeout: float = 10.0) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def close(self) -> None:
        async def cancel_the_rest() -> None:
            tasks = asyncio.all_tasks() - {asyncio.current_task()}
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        self.run(cancel_the_rest())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


@pytest.fixture(scope="module")
def loop() -> Iterator[Loop]:
    lp = Loop()
    yield lp
    lp.close()


def start(loop: Loop, root: Path | None = None, ws_port: int = 9001) -> tuple[asyncio.Server, int]:
    port = free_port()
    server = loop.run(web.serve(config.Http(host="127.0.0.1", port=port), ws_port, root=root))
    assert server is not None
    return server, port


def stop(loop: Loop, server: asyncio.Server) -> None:
    async def close() -> None:
        server.close()
        await server.wait_closed()

    loop.run(close())


@pytest.fixture(scope="module")
def site(loop: Loop) -> Iterator[int]:
    """The real static root on a free port, ws port 9123."""
    server, port = start(loop, ws_port=9123)
    yield port
    stop(loop, server)


def get(port: int, path: str, method: str = "GET",
        headers: dict[str, str] | None = None) -> tuple[http.client.HTTPResponse, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request(method, path, headers=headers or {})
    resp = conn.getresponse()
    body = resp.read()
    conn.close()
    return resp, body


def raw(port: int, data: bytes) -> bytes:
    """Send bytes, read the whole answer until the server closes."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


# -- pure parts -----------------------------------------------------------------------------

@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """static/{index.html, a.js, sub/index.html, .secret, out -> ../outside.txt}, outside.txt."""
    root = tmp_path / "static"
    (root / "sub").mkdir(parents=True)
    (root / "index.html").write_text("<p>home</p>")
    (root / "a.js").write_text("export const a = 1;\n")
    (root / "sub" / "index.html").write_text("<p>sub</p>")
    (root / ".secret").write_text("hidden")
    (tmp_path / "outside.txt").write_text("outside")
    (root / "out").symlink_to(tmp_path / "outside.txt")
    return root


def test_resolve_maps_paths_inside_the_root(tree: Path) -> None:
    assert web.resolve(tree, "/") == (tree / "index.html").resolve()
    assert web.resolve(tree, "/index.html?x=1#top") == (tree / "index.html").resolve()
    assert web.resolve(tree, "/sub/") == (tree / "sub" / "index.html").resolve()
    assert web.resolve(tree, "/a.js") == (tree / "a.js").resolve()
    assert web.resolve(tree, "/%61.js") == (tree / "a.js").resolve()
    assert web.resolve(tree, "http://edge.local:8080/a.js") == (tree / "a.js").resolve()


@pytest.mark.parametrize("target", [
    "/../outside.txt", "/sub/../../outside.txt", "/%2e%2e/outside.txt",
    "/sub/..%2f..%2foutside.txt", "/.secret", "/sub/./index.html", "/out", "/..\\outside.txt",
    "/a.js%00.html", "/sub", "/missing.js", "a.js", "", "//outside.txt", "/%ff.js",
])
def test_resolve_refuses_everything_else(tree: Path, target: str) -> None:
    try:
        assert web.resolve(tree, target) is None
    except UnicodeDecodeError:  # undecodable escapes: the server answers 404 too
        assert target == "/%ff.js"


def test_content_types() -> None:
    assert web.content_type("app.js") == "text/javascript; charset=utf-8"
    assert web.content_type("index.html") == "text/html; charset=utf-8"
    assert web.content_type("style.css") == "text/css; charset=utf-8"
    assert web.content_type("three.LICENSE").startswith("text/plain")
    assert web.content_type("favicon.svg") == "image/svg+xml"
    assert web.content_type("blob") == "application/octet-stream"


# -- over the wire --------------------------------------------------------------------------

def test_index_app_and_vendor_are_served_with_types_and_cache_headers(site: int) -> None:
    resp, body = get(site, "/")
    assert resp.status == 200
    assert resp.getheader("Content-Type") == "text/html; charset=utf-8"
    assert b'src="app.js"' in body
    assert "default-src 'self'" in (resp.getheader("Content-Security-Policy") or "")
    assert resp.getheader("X-Content-Type-Options") == "nosniff"
    assert resp.getheader("Cache-Control") == "no-cache"
    assert resp.getheader("Content-Length") == str(len(body))
    for path in ("/app.js", "/skel.js", "/vendor/three.min.js", "/vendor/mqtt.min.js"):
        resp, body = get(site, path)
        assert resp.status == 200, path
        assert resp.getheader("Content-Type") == "text/javascript; charset=utf-8", path
        assert body == (web.STATIC / path[1:]).read_bytes()
    resp, _ = get(site, "/vendor/three.min.js")
    assert resp.getheader("Cache-Control") == "public, max-age=86400"
    resp, _ = get(site, "/style.css")
    assert resp.getheader("Content-Type") == "text/css; charset=utf-8"


def test_config_json_names_the_ws_port_and_is_not_cached(site: int) -> None:
    resp, body = get(site, "/config.json?nocache=1")
    assert resp.status == 200
    assert resp.getheader("Content-Type") == "application/json"
    assert resp.getheader("Cache-Control") == "no-store"
    doc = json.loads(body)
    assert doc["ws_port"] == 9123
    assert doc["ws_path"] == "/mqtt"
    assert doc["info_topic"] == "edge/info"


def test_head_sends_headers_only(site: int) -> None:
    resp, body = get(site, "/app.js", method="HEAD")
    assert resp.status == 200
    assert body == b""
    assert resp.getheader("Content-Length") == str((web.STATIC / "app.js").stat().st_size)


def test_errors_404_405(site: int) -> None:
    for path in ("/nope.js", "/../pyproject.toml", "/%2e%2e/http.py", "/vendor/../../http.py",
                 "/vendor/"):
        resp, _ = get(site, path)
        assert resp.status == 404, path
    for method in ("POST", "PUT", "DELETE", "OPTIONS"):
        resp, _ = get(site, "/", method=method)
        assert resp.status == 405, method
        assert resp.getheader("Allow") == "GET, HEAD"


def test_etag_and_last_modified_give_304(site: int) -> None:
    resp, _ = get(site, "/app.js")
    etag, modified = resp.getheader("ETag"), resp.getheader("Last-Modified")
    assert etag
    assert modified
    resp, body = get(site, "/app.js", headers={"If-None-Match": etag})
    assert (resp.status, body) == (304, b"")
    assert resp.getheader("ETag") == etag
    # caches merge a 304's headers into the stored ones: the type must stay right
    assert resp.getheader("Content-Type") == "text/javascript; charset=utf-8"
    assert resp.getheader("Content-Length") is None
    resp, body = get(site, "/app.js", headers={"If-Modified-Since": modified})
    assert (resp.status, body) == (304, b"")
    resp, _ = get(site, "/app.js", headers={"If-None-Match": '"other"'})
    assert resp.status == 200


def test_gzip_when_asked(site: int) -> None:
    resp, body = get(site, "/vendor/three.min.js", headers={"Accept-Encoding": "gzip, br"})
    assert resp.getheader("Content-Encoding") == "gzip"
    assert resp.getheader("Vary") == "Accept-Encoding"
    assert gzip.decompress(body) == (VENDOR / "three.min.js").read_bytes()
    assert len(body) < (VENDOR / "three.min.js").stat().st_size / 2
    resp, body = get(site, "/vendor/three.min.js")
    assert resp.getheader("Content-Encoding") is None


def test_keep_alive_serves_several_requests_on_one_connection(site: int) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", site, timeout=5)
    for path in ("/", "/style.css", "/config.json"):
        conn.request("GET", path)
        resp = conn.getresponse()
        resp.read()
        assert resp.status == 200
        assert resp.getheader("Connection") == "keep-alive"
    conn.close()


def test_malformed_requests_are_answered_and_closed(site: int) -> None:
    assert raw(site, b"garbage\r\n\r\n").startswith(b"HTTP/1.1 400 ")
    assert raw(site, b"GET / HTTP/2.0\r\n\r\n").startswith(b"HTTP/1.1 505 ")
    body = b"GET / HTTP/1.1\r\nContent-Length: 3\r\n\r\nabc"
    assert raw(site, body).startswith(b"HTTP/1.1 413 ")
    huge = b"GET / HTTP/1.1\r\nX-Big: " + b"a" * 40000 + b"\r\n\r\n"
    assert raw(site, huge).startswith(b"HTTP/1.1 431 ")
    # HTTP/1.0 without keep-alive: one answer, then the server closes
    out = raw(site, b"GET /config.json HTTP/1.0\r\n\r\n")
    assert out.startswith(b"HTTP/1.1 200 ")
    assert b"Connection: close" in out


def test_a_request_split_across_idle_polls_is_intact(site: int) -> None:
    with socket.create_connection(("127.0.0.1", site), timeout=5) as s:
        s.sendall(b"GET /config.json HT")
        time.sleep(web.POLL * 1.6)  # the server's wait_for times out in between
        s.sendall(b"TP/1.1\r\nConnection: close\r\n\r\n")
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    assert out.startswith(b"HTTP/1.1 200 ")
    assert out.endswith(web.config_json(9123))


def test_idle_connections_end_when_the_server_closes(loop: Loop) -> None:
    server, port = start(loop)
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"GET /config.json HTTP/1.1\r\n\r\n")
        assert s.recv(65536).startswith(b"HTTP/1.1 200 ")
        t0 = time.monotonic()
        stop(loop, server)
        assert s.recv(1) == b""  # closed by the server, not by the idle timeout
        assert time.monotonic() - t0 < web.IDLE_TIMEOUT / 3


def test_symlink_and_dotfile_in_a_custom_root(loop: Loop, tree: Path) -> None:
    server, port = start(loop, root=tree)
    try:
        assert get(port, "/sub/")[1] == b"<p>sub</p>"
        assert get(port, "/out")[0].status == 404
        assert get(port, "/.secret")[0].status == 404
        # a changed file is served fresh, not from the cache
        assert get(port, "/a.js")[1] == b"export const a = 1;\n"
        (tree / "a.js").write_text("export const a = 22;\n")
        assert get(port, "/a.js")[1] == b"export const a = 22;\n"
    finally:
        stop(loop, server)


def test_disabled_serves_nothing(loop: Loop) -> None:
    assert loop.run(web.serve(config.Http(enabled=False, port=free_port()))) is None


def test_port_in_use_is_an_edge_error(loop: Loop, site: int) -> None:
    with pytest.raises(EdgeError, match=f"cannot listen on 127.0.0.1:{site}"):
        loop.run(web.serve(config.Http(host="127.0.0.1", port=site)))


# -- the static files themselves ------------------------------------------------------------

def test_vendored_files_match_versions_txt() -> None:
    lines = (VENDOR / "VERSIONS.txt").read_text().splitlines()
    sums = [ln.split() for ln in lines if re.fullmatch(r"[0-9a-f]{64}  \S+", ln)]
    assert {name for _, name in sums} == {"three.min.js", "three.LICENSE", "mqtt.min.js",
                                          "mqtt.LICENSE"}
    for digest, name in sums:
        assert hashlib.sha256((VENDOR / name).read_bytes()).hexdigest() == digest, name
    assert "MIT" in (VENDOR / "three.LICENSE").read_text()
    assert "MIT" in (VENDOR / "mqtt.LICENSE").read_text()


def test_own_files_load_nothing_from_elsewhere() -> None:
    for name in ("index.html", "app.js", "skel.js", "style.css"):
        text = (web.STATIC / name).read_text()
        assert not re.search(r"https?://|//cdn|unpkg|jsdelivr", text), name
        for ref in re.findall(r"""(?:src|href)="([^"]+)\"""", text):
            assert (web.STATIC / ref).is_file(), (name, ref)
        for ref in re.findall(r"""from '(\./[^']+)'""", text):
            assert (web.STATIC / ref).is_file(), (name, ref)


# -- the CLI --------------------------------------------------------------------------------

def test_viewer_command_help() -> None:
    result = CliRunner().invoke(cli, ["viewer", "--help"])
    assert result.exit_code == 0
    assert "--ws-port" in result.output


def test_viewer_command_serves_until_sigterm(tmp_path: Path) -> None:
    port = free_port()
    env = {**os.environ, "EDGE_CONFIG": str(tmp_path / "none.toml")}
    (tmp_path / "none.toml").write_text("[http]\nenabled = false\n")  # edge viewer serves anyway
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge", "viewer", "--host", "127.0.0.1", "--port", str(port),
         "--ws-port", "9234"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 15
        while True:
            try:
                _, body = get(port, "/config.json")
                break
            except OSError:
                assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
                assert time.monotonic() < deadline
                time.sleep(0.1)
        assert json.loads(body)["ws_port"] == 9234
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_viewer_command_reports_a_busy_port(site: int) -> None:
    result = CliRunner().invoke(cli, ["viewer", "--host", "127.0.0.1", "--port", str(site)])
    assert result.exit_code == 1
    assert "cannot listen" in result.output


@pytest.mark.slow
def test_wheel_carries_the_static_files(tmp_path: Path) -> None:
    # build from a copy of what the wheel is made of: a work tree may hold large ignored output
    src = tmp_path / "src"
    shutil.copytree(ROOT / "edge", src / "edge",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        if (ROOT / name).exists():
            shutil.copy(ROOT / name, src / name)
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(src)],
        capture_output=True, text=True, timeout=300, check=False)
    if out.returncode != 0 and "Could not find a version" in out.stderr:  # no package index
        pytest.skip(f"cannot build a wheel here: {out.stderr.strip()[-200:]}")
    assert out.returncode == 0, out.stderr
    (wheel,) = tmp_path.glob("edge-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for rel in ("index.html", "app.js", "skel.js", "style.css", "favicon.svg",
                "vendor/three.min.js", "vendor/mqtt.min.js", "vendor/three.LICENSE",
                "vendor/mqtt.LICENSE", "vendor/VERSIONS.txt"):
        assert f"edge/static/{rel}" in names, rel
