"""Mosquitto as edge's broker: a child process configured from the same ``[broker]`` section.

It gets edge's rules as a ``password_file`` and an ``acl_file`` generated from the users file
(readable by the ``mosquitto`` user it drops to when started as root); its log is relayed and its
refusals counted, and a small client of the broker process publishes ``edge/broker`` there too.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import pwd
import re
import secrets
import socket
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

from edge import config, limits, users, wire
from edge.broker.common import (
    REPORT_CHECK,
    REPORT_EVERY,
    REPORT_TOPIC,
    SYS_CLIENTS,
    Running,
    _access,
    _check_tls_files,
    _log_crash,
    check_tls,
    report,
)
from edge.broker.interest import Interest
from edge.errors import ConfigError, EdgeError

log = logging.getLogger("edge.broker")

READY_TIMEOUT = 10.0  # s: Mosquitto must listen this soon after it starts
STOP_TIMEOUT = 5.0  # s: Mosquitto gets this long after SIGTERM, then SIGKILL
REPORTER = "_edge-broker"  # Mosquitto: the account of the broker process's own reporter

_WORD = re.compile(r"^[^\s#]+$")

@dataclass(frozen=True)
class MosquittoFiles:
    """The files beside mosquitto.conf that carry the users file's accounts and rules."""

    password_file: str | None = None  # None: no users file, the broker is open
    acl_file: str | None = None
    allow_anonymous: bool = True
    certfile: str | None = None  # the TLS pair, when copied for the mosquitto user
    keyfile: str | None = None
    user: str | None = None  # ``user`` option: "root" only when there is no mosquitto user


def mosquitto_conf(b: config.Broker, files: MosquittoFiles | None = None) -> str:
    """mosquitto.conf (2.0) for the same ``[broker]`` settings as amqtt gets.

    ``max_packet_size`` counts 1 + the remaining length, as the guard does for amqtt (2.0.11
    does not apply it to WebSockets). ``max_connections`` is per listener there, and only
    approximate: the count drifts below zero as clients leave (Mosquitto #1460) and WebSocket
    listeners ignore it (#3455). The WebSocket listener also ignores the bind address (#3045).
    Mosquitto 2.0 has no per-client publish rate nor per-address connection limit.
    """
    if not _WORD.match(b.host):
        raise ConfigError(f"broker.host = {b.host!r}: expected an address or host name")
    check_tls(b)
    f = files or MosquittoFiles()
    for path in (f.password_file, f.acl_file, f.certfile, f.keyfile, b.tls_cert, b.tls_key):
        if path and "\n" in path:
            raise ConfigError(f"{path!r}: a file name with a line break")
    lines = [
        "# Written by edge from its [broker] settings on every start; edit edge.toml instead.",
        "per_listener_settings false",
        f"allow_anonymous {'true' if f.allow_anonymous else 'false'}",
    ]
    if f.password_file:
        lines.append(f"password_file {f.password_file}")
    if f.acl_file:
        lines.append(f"acl_file {f.acl_file}")
    if f.user:
        lines.append(f"user {f.user}")
    lines += [
        "persistence false",
        "set_tcp_nodelay true",
        f"max_keepalive {b.keepalive_max}",
        "max_queued_messages 100",  # a slow consumer loses QoS 0 frames instead of growing memory
        f"max_packet_size {b.max_message_bytes}",
        "log_dest stderr",
        "log_type error",
        "log_type warning",
        "log_type notice",
        "log_type information",
        "log_type subscribe",  # who wants what: edge.broker.interest
        "log_timestamp_format %Y-%m-%dT%H:%M:%S",
        "sys_interval 5",  # $SYS/broker/clients/connected, relayed into edge/broker
        "",
        f"listener {b.port} {b.host}",
        f"max_connections {b.max_connections}",
    ]
    if b.ws_port:
        lines += ["", f"listener {b.ws_port} {b.host}", "protocol websockets",
                  f"max_connections {b.max_connections}"]
    if b.tls_port:
        lines += ["", f"listener {b.tls_port} {b.host}", f"certfile {f.certfile or b.tls_cert}",
                  f"keyfile {f.keyfile or b.tls_key}", f"max_connections {b.max_connections}"]
    return "\n".join(lines) + "\n"

def _run_dir() -> tuple[Path, bool]:
    """systemd's RuntimeDirectory= when set, else a private temp dir (True: ours to remove)."""
    runtime = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime and os.path.isdir(runtime):
        return Path(runtime), False
    return Path(tempfile.mkdtemp(prefix="edge-mosquitto-")), True


def _check_free(host: str, port: int) -> None:
    """EdgeError now if ``host:port`` cannot be bound: a listener of someone else's would
    otherwise answer the readiness probe for Mosquitto."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(addr)
    except OSError as exc:
        raise EdgeError(f"broker: cannot listen on {host} port {port}: "
                        f"{exc.strerror or exc}") from None


async def _until_listening(host: str, ports: list[int], exited: asyncio.Future[int],
                           timeout: float) -> None:
    deadline = time.monotonic() + timeout
    pending = list(ports)
    while pending:
        if exited.done():
            raise EdgeError(f"mosquitto exited with code {exited.result()} before listening "
                            "(its log is above)")
        if time.monotonic() > deadline:
            raise EdgeError(f"mosquitto did not listen on {host} port {pending[0]} within "
                            f"{timeout:g} s")
        try:
            _, w = await asyncio.wait_for(asyncio.open_connection(host, pending[0]), 1.0)
        except (OSError, TimeoutError):
            await asyncio.sleep(0.05)
            continue
        w.close()
        pending.pop(0)
    await asyncio.sleep(0.05)  # a listener that failed after the probed ones exits at once
    if exited.done():
        raise EdgeError(f"mosquitto exited with code {exited.result()} after starting "
                        "(its log is above)")


# Mosquitto's log lines that mean a refusal (2.0.11), and the counter each goes to
MOSQUITTO_BREACHES = (
    ("disconnected, not authorised", users.BAD_CREDENTIALS),
    ("due to oversize packet", "oversize"),
    ("has exceeded timeout", "silent"),
    ("due to malformed packet", "malformed"),
    ("due to protocol error", "malformed"),
    ("Protocol error from", "malformed"),
    ("Invalid protocol", "bad_protocol"),
    ("Invalid Will", "bad_protocol"),
    ("Outgoing messages are being dropped", "queue_full"),
)


def mosquitto_breach(line: str) -> str | None:
    """The breach counter one line of Mosquitto's log goes to, or None."""
    for needle, kind in MOSQUITTO_BREACHES:
        if needle in line:
            return kind
    return None

def _mosquitto_owner() -> tuple[int, int] | str | None:
    """Who Mosquitto will read its files as: None when it keeps our user (we are not root),
    (uid, gid) of ``mosquitto`` when it drops to it, "root" when that user does not exist."""
    if os.geteuid() != 0:
        return None
    try:
        pw = pwd.getpwnam("mosquitto")
    except KeyError:
        return "root"
    return pw.pw_uid, pw.pw_gid


def _mosquitto_files(b: config.Broker, access: users.Access, run_dir: Path
                     ) -> tuple[MosquittoFiles, list[Path], tuple[str, str] | None]:
    """Write the password, ACL (and, as root, TLS) files; (files, paths, reporter login)."""
    owner = _mosquitto_owner()
    written: list[Path] = []

    def write(name: str, data: bytes) -> str:
        path = run_dir / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        if isinstance(owner, tuple):
            os.chown(path, *owner)  # Mosquitto reads these after dropping root
        written.append(path)
        return str(path)

    if isinstance(owner, tuple):
        run_dir.chmod(0o711)  # the mosquitto user may go in, not list
    elif owner == "root":
        log.warning("running as root and there is no mosquitto user: Mosquitto is told "
                    "'user root' so it can read its files (run edge broker as another user)")
    files = MosquittoFiles(user="root" if owner == "root" else None)
    login = None
    if access.users is not None:
        if REPORTER in access.users:
            raise ConfigError(f"{b.users_file}: the account name {REPORTER} is edge's own")
        secret = secrets.token_urlsafe(18)
        # a random 144-bit secret needs no slow hash: 1000 rounds keep the start quick
        reporter = users.User(REPORTER, "daemon", "", users.hash_password(secret, 1000))
        passwords = users.mosquitto_passwords(access.users) + f"{REPORTER}:{reporter.hash}\n"
        acl = (users.mosquitto_acl(access.users)
               + f"\nuser {REPORTER}\ntopic write {REPORT_TOPIC}\ntopic read {SYS_CLIENTS}\n")
        files = MosquittoFiles(write("passwd", passwords.encode()), write("acl", acl.encode()),
                               access.allow_anonymous, user=files.user)
        login = (REPORTER, secret)
    if b.tls_port and isinstance(owner, tuple):
        # copies the mosquitto user can read; the site's key keeps its own owner and mode
        files = MosquittoFiles(files.password_file, files.acl_file, files.allow_anonymous,
                               write("tls-cert.pem", Path(b.tls_cert).read_bytes()),
                               write("tls-key.pem", Path(b.tls_key).read_bytes()), files.user)
    return files, written, login


async def _relay_log(stream: asyncio.StreamReader, breaches: limits.Breaches,
                     interest: Interest | None = None) -> None:
    """Pass Mosquitto's log on to our stderr, counting the refusals in it and following its
    clients' subscriptions (``interest``); until EOF."""
    out = getattr(sys.stderr, "buffer", None)
    while True:
        try:
            line = await stream.readline()
        except ValueError:  # a line over the stream's limit was dropped: go on
            continue
        if not line:
            return
        if out is not None:
            out.write(line)
            out.flush()
        else:
            sys.stderr.write(line.decode(errors="replace"))
        text = line.decode(errors="replace")
        kind = mosquitto_breach(text)
        if kind is not None:
            breaches.count(kind)
        if interest is not None:
            interest.feed(text)

async def _listen_sys(reader: asyncio.StreamReader, seen: list[int]) -> None:
    """Read the reporter's packets; keep the newest client count in ``seen``."""
    while True:
        kind, body = await wire.read_packet(reader)
        if kind >> 4 == 3:  # PUBLISH
            topic, payload = wire.parse_publish(kind, body)
            if topic == SYS_CLIENTS and payload.strip().isdigit():
                seen[:] = [int(payload)]


async def _mosquitto_reporter(host: str, port: int, login: tuple[str, str] | None,
                              access: users.Access, breaches: limits.Breaches,
                              interest: Interest) -> None:
    """A client of the Mosquitto child that publishes ``edge/broker`` (retained), with the
    client count from ``$SYS`` (less itself) and the filters clients hold (from its log);
    reconnects until cancelled."""
    started = time.monotonic()
    while True:
        seen: list[int] = []
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), 5.0)
        except (OSError, TimeoutError):
            await asyncio.sleep(1.0)
            continue
        try:
            writer.write(wire.connect(f"edge-broker-{os.getpid()}".encode(), 60, login))
            kind, body = await asyncio.wait_for(wire.read_packet(reader), 5.0)
            if kind != 0x20 or body[1:2] != b"\x00":
                log.error("mosquitto refused edge's reporter (CONNACK %s): no edge/broker",
                          body.hex())
                await asyncio.sleep(REPORT_EVERY)
                continue
            writer.write(wire.subscribe(SYS_CLIENTS))

            listener = asyncio.create_task(_listen_sys(reader, seen),
                                           name="edge-broker-reporter-read")
            last: tuple[int, dict[str, int], tuple[str, ...] | None] | None = None
            due = ping = 0.0
            try:
                while not listener.done():
                    now = time.monotonic()
                    filters = None if interest.unsure else interest.filters
                    state = (max(0, seen[0] - 1) if seen else 0, breaches.snapshot(), filters)
                    if state != last or now >= due:
                        last, due = state, now + REPORT_EVERY
                        doc = report("mosquitto", state[0], state[1], access, started, filters)
                        writer.write(wire.publish(REPORT_TOPIC, json.dumps(doc).encode(),
                                                  retain=True))
                    if now >= ping:
                        ping = now + 30.0
                        writer.write(wire.PINGREQ)  # keep-alive is 60 s
                    await writer.drain()
                    await asyncio.wait([listener], timeout=REPORT_CHECK)
            finally:
                listener.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await listener
        except (OSError, TimeoutError, asyncio.IncompleteReadError, EdgeError) as exc:
            log.debug("edge/broker reporter: %r; reconnecting", exc)
        finally:
            writer.close()
        await asyncio.sleep(1.0)


@contextlib.asynccontextmanager
async def _mosquitto(b: config.Broker) -> AsyncIterator[Running]:
    _check_tls_files(b)
    access = _access(b)
    _check_free(b.host, b.port)
    if b.ws_port:
        _check_free("0.0.0.0", b.ws_port)  # Mosquitto 2.0.11 binds it on every interface
    if b.tls_port:
        _check_free(b.host, b.tls_port)
    mosquitto_conf(b)  # refuses a bad host before anything is written
    run_dir, owned = _run_dir()
    path = run_dir / "mosquitto.conf"
    try:
        files, written, login = _mosquitto_files(b, access, run_dir)
    except BaseException:
        _remove([run_dir / n for n in ("passwd", "acl", "tls-cert.pem", "tls-key.pem")],
                run_dir, owned)
        raise
    conf = mosquitto_conf(b, files)
    written.append(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(conf)
    loop = asyncio.get_running_loop()
    breaches = limits.Breaches(log)
    try:
        proc = await asyncio.create_subprocess_exec(b.mosquitto_bin, "-c", str(path),
                                                    stdin=asyncio.subprocess.DEVNULL,
                                                    stderr=asyncio.subprocess.PIPE,
                                                    limit=1 << 20)
    except OSError as exc:
        _remove(written, run_dir, owned)
        raise EdgeError(f"broker.mosquitto_bin = {b.mosquitto_bin!r}: cannot run it "
                        f"({exc.strerror or exc}); install the mosquitto package") from None
    assert proc.stderr is not None
    interest = Interest()
    relay = asyncio.create_task(_relay_log(proc.stderr, breaches, interest),
                                name="edge-mosquitto-log")
    exited: asyncio.Future[int] = loop.create_future()
    stopping = False

    async def watch() -> None:
        code = await proc.wait()
        if not stopping and not exited.done():
            log.error("mosquitto exited with code %d", code)
            exited.set_result(code or 1)

    watcher = asyncio.create_task(watch(), name="edge-mosquitto-watch")
    running = Running("mosquitto", b.host, b.port, b.ws_port, exited, b.tls_port, breaches,
                      interest=interest)
    reporter: asyncio.Task[None] | None = None
    try:
        await _until_listening(running.local_host, [p for p in (b.port, b.ws_port) if p],
                               exited, READY_TIMEOUT)
        reporter = asyncio.create_task(
            _mosquitto_reporter(running.local_host, b.port, login, access, breaches,
                                interest),
            name="edge-broker-report")
        reporter.add_done_callback(_log_crash)
        yield running
    finally:
        stopping = True
        if reporter is not None:
            reporter.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reporter
        if proc.returncode is None:
            proc.terminate()  # Mosquitto exits 0 on SIGTERM
            try:
                await asyncio.wait_for(proc.wait(), STOP_TIMEOUT)
            except TimeoutError:
                log.error("mosquitto did not stop within %g s; killing it", STOP_TIMEOUT)
                proc.kill()
                await proc.wait()
        await watcher
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(relay, 1.0)
        _remove(written, run_dir, owned)


def _remove(paths: Path | list[Path], run_dir: Path, owned: bool) -> None:
    for path in [paths] if isinstance(paths, Path) else paths:
        with contextlib.suppress(OSError):
            path.unlink()
    if owned:
        with contextlib.suppress(OSError):
            run_dir.rmdir()
