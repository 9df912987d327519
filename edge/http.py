"""The viewer's HTTP listener: the static files in ``edge/static`` and a generated ``/config.json``.

A deliberately small HTTP/1.1 server on asyncio streams, so that it can share the broker's event
loop on the Pi (``await serve(cfg.http, cfg.broker.ws_port)``) or run alone (``edge viewer``):

- GET and HEAD only (anything else is 405); no request bodies; keep-alive with an idle timeout.
- Paths resolve inside the static root only: no ``..``, no dotfiles, no symlinks leading out.
- Content types by suffix (``.js`` is ``text/javascript``), ``nosniff``, a same-origin CSP on pages.
- ``ETag``/``Last-Modified`` with 304 answers; ``vendor/`` is cacheable for a day, the rest is
  revalidated each time, ``/config.json`` is never stored. Text is gzipped once and kept in memory
  (compression and file reads run in a worker thread, off the broker's loop).

``/config.json`` tells the page where MQTT over WebSockets listens; the page connects to
``ws://<location.hostname>:<ws_port><ws_path>``, so it needs no configuration of its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import email.utils
import gzip
import hashlib
import json
import logging
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

from edge import __version__, config
from edge.errors import EdgeError

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("static")
WS_PATH = "/mqtt"  # MQTT.js's default; amqtt and mosquitto accept any path
SERVER = f"edge/{__version__}"

MAX_HEAD = 16384  # request line + headers, bytes
IDLE_TIMEOUT = 15.0  # s to wait for the next request on a kept-alive connection
POLL = 0.5  # s: an idle connection checks this often whether the server was closed
MAX_REQUESTS = 1000  # per connection
GZIP_MIN = 1024  # bytes; smaller bodies are sent as they are

TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".map": "application/json",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".ico": "image/x-icon",
    ".wasm": "application/wasm",
    ".txt": "text/plain; charset=utf-8",
    ".md": "text/plain; charset=utf-8",
    ".LICENSE": "text/plain; charset=utf-8",
}
COMPRESSIBLE = ("text/", "application/json", "image/svg+xml")

# The page, its scripts and styles come from this origin only; MQTT goes to the broker's ws port.
# (MQTT.js runs its keep-alive timers in a blob: worker so that they survive background tabs.)
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
       "connect-src 'self' ws: wss:; worker-src 'self' blob:; object-src 'none'; "
       "base-uri 'none'; frame-ancestors 'none'")

REASONS = {200: "OK", 304: "Not Modified", 400: "Bad Request", 404: "Not Found",
           405: "Method Not Allowed", 413: "Content Too Large",
           431: "Request Header Fields Too Large", 500: "Internal Server Error",
           505: "HTTP Version Not Supported"}


def content_type(name: str) -> str:
    """The Content-Type for a file name, by suffix; unknown suffixes are octet streams."""
    suffix = name[name.rfind("."):] if "." in name else ""
    return TYPES.get(suffix, TYPES.get(suffix.lower(), "application/octet-stream"))


def resolve(root: Path, target: str) -> Path | None:
    """The file under ``root`` that a request target names, or None (→ 404).

    ``/`` and any path ending in ``/`` mean its ``index.html``. Percent-escapes are decoded
    first; ``.``/``..`` segments, dotfiles, backslashes and NUL are refused outright, and the
    resolved path (symlinks followed) must still lie inside ``root``.
    """
    path = unquote(target_path(target), errors="strict")
    if not path.startswith("/") or "\x00" in path or "\\" in path:
        return None
    parts = [p for p in path.split("/") if p]
    if any(p.startswith(".") for p in parts):
        return None
    if not parts or path.endswith("/"):
        parts.append("index.html")
    base = root.resolve()
    real = base.joinpath(*parts).resolve()
    if not real.is_relative_to(base) or not real.is_file():
        return None
    return real


def target_path(target: str) -> str:
    """The path part of a request target (origin form, or absolute form ``http://host/path``)."""
    if target.startswith(("http://", "https://")):
        rest = target.split("//", 1)[1]
        target = rest[rest.find("/"):] if "/" in rest else "/"
    return target.split("?", 1)[0].split("#", 1)[0]


def config_json(ws_port: int) -> bytes:
    """The body of ``/config.json``: where the page finds MQTT over WebSockets."""
    doc = {"ws_port": ws_port, "ws_path": WS_PATH, "info_topic": "edge/info",
           "version": __version__}
    return (json.dumps(doc) + "\n").encode()


@dataclass(frozen=True)
class Entry:
    """One file as served: body, its gzip form (or None), validators and headers."""

    body: bytes
    gz: bytes | None
    ctype: str
    etag: str
    mtime: float
    key: tuple[int, int]  # (st_mtime_ns, st_size) the entry was read at


def _load(path: Path, key: tuple[int, int]) -> Entry:
    """Read (and gzip) one file; runs in a worker thread."""
    body = path.read_bytes()
    ctype = content_type(path.name)
    gz = None
    if len(body) >= GZIP_MIN and ctype.startswith(COMPRESSIBLE):
        gz = gzip.compress(body, compresslevel=6, mtime=0)
    etag = '"' + hashlib.sha256(body).hexdigest()[:20] + '"'
    return Entry(body, gz, ctype, etag, key[0] / 1e9, key)


class Files:
    """The static root with an in-memory cache, refreshed when a file's mtime or size changes."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._cache: dict[Path, Entry] = {}

    async def get(self, target: str) -> Entry | None:
        path = resolve(self.root, target)
        if path is None:
            return None
        try:
            st = path.stat()
        except OSError:
            return None
        key = (st.st_mtime_ns, st.st_size)
        entry = self._cache.get(path)
        if entry is None or entry.key != key:
            try:
                entry = await asyncio.to_thread(_load, path, key)
            except OSError:
                return None
            self._cache[path] = entry
        return entry


def _cache_control(target: str) -> str:
    if target.startswith("/vendor/"):
        return "public, max-age=86400"  # pinned third-party bundles (scripts/build-viewer)
    return "no-cache"  # revalidate: a 304 costs one round trip


def _not_modified(headers: dict[str, str], etag: str, mtime: float) -> bool:
    inm = headers.get("if-none-match")
    if inm is not None:
        tags = [t.strip().removeprefix("W/") for t in inm.split(",")]
        return "*" in tags or etag in tags
    ims = headers.get("if-modified-since")
    if ims is not None:
        with contextlib.suppress(TypeError, ValueError, IndexError):
            return int(mtime) <= email.utils.parsedate_to_datetime(ims).timestamp()
    return False


@dataclass(frozen=True)
class Request:
    """One parsed request head."""

    method: str
    target: str
    path: str
    headers: dict[str, str]
    keep: bool  # keep the connection open after answering


async def _read_head(reader: asyncio.StreamReader,
                     alive: Callable[[], bool]) -> bytes | int | None:
    """The next request head; 431 when too large; None to close (EOF, idle, server closed).

    Waits at most IDLE_TIMEOUT, in POLL slices so that an idle kept-alive connection ends soon
    after the server is closed (``Server.wait_closed`` waits for connections on Python ≥ 3.12).
    A timed-out ``readuntil`` consumes nothing, so a request split across slices is intact.
    """
    waited = 0.0
    while True:
        try:
            return await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), POLL)
        except TimeoutError:
            waited += POLL
            if waited >= IDLE_TIMEOUT or not alive():
                return None
        except asyncio.LimitOverrunError:
            return 431
        except asyncio.IncompleteReadError:
            return None


def parse_head(head: bytes) -> Request | int:
    """A request head (up to the blank line) as a Request, or the error status to answer."""
    lines = head.decode("latin-1").split("\r\n")
    words = lines[0].split()
    if len(words) != 3 or not words[2].startswith("HTTP/"):
        return 400
    method, target, version = words
    if version not in ("HTTP/1.0", "HTTP/1.1"):
        return 505
    headers: dict[str, str] = {}
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if sep:
            headers[name.strip().lower()] = value.strip()
    if "transfer-encoding" in headers or headers.get("content-length", "0") != "0":
        return 413  # no request bodies here
    conn = headers.get("connection", "").lower()
    keep = "close" not in conn if version == "HTTP/1.1" else "keep-alive" in conn
    return Request(method, target, target_path(target), headers, keep)


class Handler:
    """One connection: read requests, answer them, until close, timeout or error."""

    def __init__(self, files: Files, config_body: bytes) -> None:
        self.files = files
        self.config_body = config_body
        self.server: asyncio.Server | None = None  # set once listening

    def alive(self) -> bool:
        return self.server is None or self.server.is_serving()

    async def __call__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            for _ in range(MAX_REQUESTS):
                if not await self._one(reader, writer):
                    break
        except (ConnectionError, asyncio.IncompleteReadError, TimeoutError):
            pass
        except Exception:  # never let one client take the broker's loop down
            log.exception("http: error while serving a request")
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    async def _one(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        """Serve one request; True to keep the connection open for another."""
        head = await _read_head(reader, self.alive)
        if head is None:
            return False
        req = head if isinstance(head, int) else parse_head(head)
        if isinstance(req, int):
            await self._send(writer, req, keep=False)
            return False
        status = await self._answer(writer, req)
        log.debug("http: %s %s → %d", req.method, req.target[:80], status)
        return req.keep

    async def _answer(self, writer: asyncio.StreamWriter, req: Request) -> int:
        head_only = req.method == "HEAD"
        if req.method not in ("GET", "HEAD"):
            await self._send(writer, 405, keep=req.keep, extra={"Allow": "GET, HEAD"})
            return 405
        if req.path == "/config.json":
            await self._send(writer, 200, self.config_body, keep=req.keep, head_only=head_only,
                             extra={"Content-Type": "application/json",
                                    "Cache-Control": "no-store"})
            return 200
        try:
            entry = await self.files.get(req.target)
        except UnicodeDecodeError:
            entry = None
        if entry is None:
            await self._send(writer, 404, keep=req.keep, head_only=head_only)
            return 404
        # a 304 carries the same metadata as the 200 (caches update stored headers from it)
        extra = {"Content-Type": entry.ctype, "ETag": entry.etag,
                 "Last-Modified": email.utils.formatdate(entry.mtime, usegmt=True),
                 "Cache-Control": _cache_control(req.path)}
        if entry.gz is not None:
            extra["Vary"] = "Accept-Encoding"
        if entry.ctype.startswith("text/html"):
            extra["Content-Security-Policy"] = CSP
        if _not_modified(req.headers, entry.etag, entry.mtime):
            await self._send(writer, 304, b"", keep=req.keep, head_only=True, extra=extra)
            return 304
        body = entry.body
        if entry.gz is not None and "gzip" in req.headers.get("accept-encoding", "").lower():
            body = entry.gz
            extra["Content-Encoding"] = "gzip"
        await self._send(writer, 200, body, keep=req.keep, head_only=head_only, extra=extra)
        return 200

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, status: int, body: bytes | None = None, *,
                    keep: bool, head_only: bool = False,
                    extra: dict[str, str] | None = None) -> None:
        reason = REASONS[status]
        fields = {"Content-Type": "text/plain; charset=utf-8"}
        if body is None:
            body = f"{status} {reason}\n".encode()
        fields.update(extra or {})
        fields.update({
            "Date": email.utils.formatdate(usegmt=True),
            "Server": SERVER,
            "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer",
            "Connection": "keep-alive" if keep else "close",
        })
        if status != 304:
            fields["Content-Length"] = str(len(body))
        head = f"HTTP/1.1 {status} {reason}\r\n"
        head += "".join(f"{k}: {v}\r\n" for k, v in fields.items()) + "\r\n"
        writer.write(head.encode("latin-1") + (b"" if head_only else body))
        await writer.drain()


async def serve(cfg: config.Http, ws_port: int = 9001, *,
                root: Path | None = None) -> asyncio.Server | None:
    """Start the viewer's listener on ``cfg.host:cfg.port``; None when ``http.enabled`` is false.

    ``ws_port`` is the broker's MQTT-over-WebSockets port (``broker.ws_port``) that
    ``/config.json`` hands the page. The server is already serving when this returns; close it
    with ``server.close(); await server.wait_closed()`` or ``async with server``.
    Raises EdgeError when the port cannot be bound.
    """
    if not cfg.enabled:
        log.info("http: http.enabled is false, not serving the viewer")
        return None
    handler = Handler(Files(root or STATIC), config_json(ws_port))
    try:
        server = await asyncio.start_server(handler, cfg.host, cfg.port, limit=MAX_HEAD,
                                            reuse_address=True)
    except OSError as exc:
        raise EdgeError(f"http: cannot listen on {cfg.host}:{cfg.port}: "
                        f"{exc.strerror or exc}") from None
    handler.server = server
    log.info("http: viewer on http://%s:%d/ (MQTT over WebSockets on port %d)",
             cfg.host, cfg.port, ws_port)
    return server


async def _run(cfg: config.Config) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)  # signals only set the event
    server = await serve(dataclasses.replace(cfg.http, enabled=True), cfg.broker.ws_port)
    assert server is not None
    async with server:
        await stop.wait()


def run(cfg: config.Config) -> None:
    """Serve the viewer until SIGINT/SIGTERM (``edge viewer``); ignores ``http.enabled``."""
    asyncio.run(_run(cfg))
