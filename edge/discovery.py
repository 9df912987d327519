"""Zero-config discovery: DNS-SD over mDNS tells where an appliance's broker and viewer are.

One appliance advertises up to three services under one instance name, ``edge on <host>``:

- ``_mqtt._tcp`` on ``broker.port`` (1883): MQTT over TCP (sensors, Unity, the daemon);
- ``_mqtt-ws._tcp`` on ``broker.ws_port`` (9001): MQTT over WebSockets; none when 0;
- ``_http._tcp`` on ``http.port`` (8080): the web viewer; none when ``http.enabled`` is off;

each with the same TXT record (``txt(cfg)``): ``format=SKEL/1``, ``topic=skeleton/corrected/+``,
``raw=skeleton/raw/+``, ``info=edge/info``, ``status=edge/status``, ``version=…`` (the HTTP one
adds ``path=/``).

Two ways to advertise, the same records either way: avahi-daemon with the service file that
``avahi_xml(cfg)`` renders (systemd/avahi/edge.service; scripts/install puts it in
/etc/avahi/services), or, on a host without Avahi, python-zeroconf (the ``discovery`` extra) in
the broker's process: ``with discovery.advertise(cfg): ...``, a no-op without zeroconf or when
Avahi already serves the file. ``discover(timeout)`` browses for appliances (``edge discover``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

from edge import FORMAT, __version__, config
from edge.errors import EdgeError

log = logging.getLogger("edge.discovery")

DOMAIN = "local."
TYPES = {"mqtt": "_mqtt._tcp", "ws": "_mqtt-ws._tcp", "http": "_http._tcp"}
SCHEMES = {"mqtt": "mqtt", "ws": "ws", "http": "http"}
INFO_TOPIC = "edge/info"  # as edge.daemon.INFO_TOPIC (a test keeps them equal)
STATUS_TOPIC = "edge/status"
AVAHI_SERVICES = Path("/etc/avahi/services/edge.service")
AVAHI_SOCKET = Path("/run/avahi-daemon/socket")
WILDCARD = ("", "0.0.0.0", "::")


# -- the records, pure ----------------------------------------------------------------------
@dataclass(frozen=True)
class Service:
    """One DNS-SD service of the appliance: ``kind`` (mqtt, ws, http), type, port, TXT."""

    kind: str
    type: str
    port: int
    txt: tuple[tuple[str, str], ...]


def txt(cfg: config.Config) -> dict[str, str]:
    """The TXT record every service carries: what a client needs before it connects."""
    dc = cfg.daemon
    return {
        "format": FORMAT,
        "topic": f"{dc.corrected_prefix}/+",
        "raw": f"{dc.raw_prefix}/+",
        "info": INFO_TOPIC,
        "status": STATUS_TOPIC,
        "version": __version__,
    }


def services(cfg: config.Config) -> list[Service]:
    """The services ``cfg`` runs: MQTT always, WebSockets unless port 0, HTTP if enabled."""
    common = txt(cfg)
    out = [Service("mqtt", TYPES["mqtt"], cfg.broker.port, tuple(common.items()))]
    if cfg.broker.ws_port:
        out.append(Service("ws", TYPES["ws"], cfg.broker.ws_port, tuple(common.items())))
    if cfg.http.enabled:
        out.append(Service("http", TYPES["http"], cfg.http.port,
                           (*common.items(), ("path", "/"))))
    return out


def instance_name(hostname: str | None = None) -> str:
    """``edge on <host>``: the instance name all of one appliance's services share."""
    return f"edge on {(hostname or socket.gethostname()).split('.')[0]}"


def avahi_xml(cfg: config.Config) -> str:
    """The Avahi service file (avahi.service(5)) advertising ``services(cfg)``."""
    lines = [
        '<?xml version="1.0" standalone="no"?>',
        '<!DOCTYPE service-group SYSTEM "avahi-service.dtd">',
        "<!-- edge appliance, for avahi-daemon: /etc/avahi/services/edge.service.",
        "     Rendered by edge.discovery.avahi_xml from /etc/edge/edge.toml (scripts/install);",
        "     python-zeroconf advertises the same records where Avahi is absent. -->",
        "<service-group>",
        '  <name replace-wildcards="yes">edge on %h</name>',
    ]
    for s in services(cfg):
        lines += ["  <service>", f"    <type>{s.type}</type>", f"    <port>{s.port}</port>"]
        lines += [f"    <txt-record>{escape(f'{k}={v}')}</txt-record>" for k, v in s.txt]
        lines.append("  </service>")
    lines.append("</service-group>")
    return "\n".join(lines) + "\n"


def avahi_serves(service_file: Path = AVAHI_SERVICES, avahi_socket: Path = AVAHI_SOCKET) -> bool:
    """True when avahi-daemon runs and has edge's service file: it advertises for us."""
    return service_file.exists() and avahi_socket.exists()


# -- advertising with python-zeroconf -------------------------------------------------------
def _zeroconf() -> Any:
    """The zeroconf module, or None when the ``discovery`` extra is not installed."""
    try:
        import zeroconf
    except ImportError:
        return None
    return zeroconf


def local_addresses() -> list[str]:
    """This host's IPv4 addresses, loopback last (and only if there is nothing else)."""
    import ifaddr

    found = sorted({str(ip.ip) for a in ifaddr.get_adapters() for ip in a.ips
                    if ip.is_IPv4 and isinstance(ip.ip, str)})
    outside = [a for a in found if not a.startswith("127.")]
    return outside or [a for a in found if a.startswith("127.")]


class Advertiser:
    """Registers the services from a thread of its own, until ``close()``.

    Probing and announcing take ~2 s, which the caller does not wait for; the thread runs its
    own event loop, so this works the same from plain code and from inside an asyncio program.
    """

    def __init__(self, cfg: config.Config, name: str | None = None,
                 addresses: Sequence[str] | None = None, interfaces: Any = None) -> None:
        zc = _zeroconf()
        host = (cfg.broker.host if cfg.broker.host not in WILDCARD else None)
        self.addresses = list(addresses or ([host] if host else local_addresses()))
        self.name = name or instance_name()
        server = f"{socket.gethostname().split('.')[0]}.{DOMAIN}"
        self.infos = [
            zc.ServiceInfo(f"{s.type}.{DOMAIN}", f"{self.name}.{s.type}.{DOMAIN}", port=s.port,
                           properties=dict(s.txt), server=server,
                           parsed_addresses=self.addresses)
            for s in services(cfg)
        ]
        self.interfaces = zc.InterfaceChoice.All if interfaces is None else interfaces
        self.registered = threading.Event()
        self.failed: str | None = None
        self._stop = threading.Event()
        self._wake: Callable[[], object] = lambda: None
        self._thread = threading.Thread(target=self._run, name="mdns-advertise", daemon=True)

    def start(self) -> Advertiser:
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except Exception as exc:  # zeroconf raises its own types; advertising is best effort
            self.failed = str(exc)
            log.warning("mDNS advertisement failed: %s", exc)

    async def _serve(self) -> None:
        """Probe and announce all services at once, then answer until ``close()``."""
        from zeroconf.asyncio import AsyncZeroconf

        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        self._wake = lambda: loop.call_soon_threadsafe(stop.set)
        if self._stop.is_set():
            return
        try:
            conf = AsyncZeroconf(interfaces=self.interfaces)
        except OSError as exc:
            self.failed = str(exc)
            log.warning("cannot advertise over mDNS: %s", exc)
            return
        try:
            announced = await asyncio.gather(*(
                conf.async_register_service(info, allow_name_change=True)
                for info in self.infos))
            await asyncio.gather(*announced)
            for info in self.infos:
                log.info("advertising %s on port %d", info.name, info.port)
            self.registered.set()
            if not self._stop.is_set():
                await stop.wait()
        finally:
            await conf.async_close()  # unregisters: sends the goodbye packets

    def close(self, timeout: float = 5.0) -> None:
        """Withdraw the services (goodbye packets) and stop the thread, waiting ``timeout`` s."""
        self._stop.set()
        self._wake()
        if self._thread.is_alive():
            self._thread.join(timeout)


@contextlib.contextmanager
def advertise(cfg: config.Config, *, name: str | None = None,
              addresses: Sequence[str] | None = None,
              defer_to_avahi: bool = True) -> Iterator[Advertiser | None]:
    """Advertise the appliance over mDNS while the block runs; yields the Advertiser or None.

    None (and nothing sent) when python-zeroconf is not installed, or when avahi-daemon runs
    with edge's service file (``defer_to_avahi``), since Avahi then advertises the same records.
    """
    if _zeroconf() is None:
        log.info("python-zeroconf not installed: not advertising (pip install 'edge[discovery]')")
        yield None
        return
    if defer_to_avahi and avahi_serves():
        log.info("avahi-daemon advertises %s", AVAHI_SERVICES)
        yield None
        return
    adv = Advertiser(cfg, name=name, addresses=addresses).start()
    try:
        yield adv
    finally:
        adv.close()


# -- browsing -------------------------------------------------------------------------------
@dataclass
class Appliance:
    """One appliance found: its instance name, host, addresses, ports by kind and TXT."""

    name: str
    host: str
    addresses: list[str] = field(default_factory=list)
    ports: dict[str, int] = field(default_factory=dict)
    txt: dict[str, str] = field(default_factory=dict)

    def urls(self) -> dict[str, str]:
        """``{"mqtt": "mqtt://10.0.0.2:1883", "ws": "ws://…:9001", "http": "http://…:8080/"}``."""
        where = self.addresses[0] if self.addresses else self.host
        if ":" in where:
            where = f"[{where}]"
        return {k: f"{SCHEMES[k]}://{where}:{p}" + ("/" if k == "http" else "")
                for k, p in sorted(self.ports.items(), key=lambda kv: list(TYPES).index(kv[0]))}

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "host": self.host, "addresses": self.addresses,
                "ports": self.ports, "urls": self.urls(), "topic": self.txt.get("topic"),
                "format": self.txt.get("format"), "version": self.txt.get("version"),
                "txt": self.txt}


def describe(a: Appliance) -> str:
    """One line for ``edge discover``."""
    urls = "  ".join(a.urls().values())
    return (f"{a.name}  {a.host}  {urls}  {a.txt.get('topic', '?')}  "
            f"{a.txt.get('format', '?')}")


def _decode(props: dict[bytes, bytes | None]) -> dict[str, str]:
    return {k.decode("utf-8", "replace"): (v or b"").decode("utf-8", "replace")
            for k, v in props.items()}


def group(found: Sequence[tuple[str, str, str, list[str], int, dict[str, str]]]
          ) -> list[Appliance]:
    """Resolved services ``(kind, instance, server, addresses, port, txt)`` → appliances.

    Only edge's (TXT ``format=SKEL/…``) count; services are grouped by their server.
    """
    out: dict[str, Appliance] = {}
    for kind, instance, server, addresses, port, props in found:
        if not props.get("format", "").startswith("SKEL/"):
            continue
        host = server.rstrip(".")
        a = out.setdefault(host, Appliance(name=instance, host=host))
        if kind == "mqtt":
            a.name = instance
        a.ports[kind] = port
        a.addresses = sorted(set(a.addresses) | set(addresses))
        a.txt = {**props, **a.txt} if kind != "mqtt" else {**a.txt, **props}
    return sorted(out.values(), key=lambda a: (a.name, a.host))


def discover(timeout: float = 3.0, interfaces: Any = None) -> list[Appliance]:
    """Browse mDNS for ``timeout`` s and return the edge appliances that answered."""
    zc = _zeroconf()
    if zc is None:
        raise EdgeError("edge discover needs python-zeroconf: pip install 'edge[discovery]'")
    names: set[tuple[str, str]] = set()
    lock = threading.Lock()

    class Listener(zc.ServiceListener):  # type: ignore[misc, name-defined]
        def add_service(self, _zc: Any, type_: str, name: str) -> None:
            with lock:
                names.add((type_, name))

        def update_service(self, _zc: Any, type_: str, name: str) -> None:
            self.add_service(_zc, type_, name)

        def remove_service(self, _zc: Any, type_: str, name: str) -> None:
            with lock:
                names.discard((type_, name))

    kinds = {f"{t}.{DOMAIN}": k for k, t in TYPES.items()}
    try:
        conf = zc.Zeroconf(interfaces=zc.InterfaceChoice.All if interfaces is None
                           else interfaces)
    except OSError as exc:
        raise EdgeError(f"cannot open the mDNS socket: {exc}") from None
    try:
        browser = zc.ServiceBrowser(conf, list(kinds), Listener())
        deadline = time.monotonic() + timeout
        time.sleep(max(0.0, deadline - time.monotonic()))
        browser.cancel()
        found = []
        with lock:
            todo = sorted(names)
        for type_, name in todo:
            info = zc.ServiceInfo(type_, name)
            if not info.load_from_cache(conf) and not info.request(conf, 1000):
                continue
            instance = name[: -len(type_) - 1] if name.endswith("." + type_) else name
            found.append((kinds[type_], instance, info.server or "", info.parsed_addresses(),
                          int(info.port or 0), _decode(info.properties)))
    finally:
        conf.close()
    return group(found)
