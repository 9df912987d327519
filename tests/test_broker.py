"""The broker, both backends, through real clients (paho, mosquitto_pub/_sub, raw sockets).

Each misbehaving client is a raw socket speaking MQTT 3.1.1 by hand: one that never reads, one
that never sends CONNECT, one that goes silent, one that sends an oversize PUBLISH.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import queue
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from conftest import (
    BACKENDS,
    CONNACK_OK,
    TESTER_LOGIN,
    BrokerProcess,
    PahoClient,
    connect_packet,
    free_port,
    mqtt_handshake,
    publish_packet,
    server_side_state,
    subscribe_packet,
)

from edge import broker, config
from edge.cli import cli
from edge.errors import ConfigError, EdgeError

Factory = Callable[..., BrokerProcess]
Clients = Callable[..., PahoClient]
MOSQUITTO_CLIENTS = shutil.which("mosquitto_pub") and shutil.which("mosquitto_sub")
LOGIN = ["-u", TESTER_LOGIN[0], "-P", TESTER_LOGIN[1]]  # mosquitto_pub/_sub as the tester
ESTABLISHED = "01"


def raw_client(b: BrokerProcess, *, keepalive: int = 60, subscribe: str | None = None,
               rcvbuf: int | None = None) -> socket.socket:
    """A raw socket with its CONNECT (and SUBSCRIBE) acknowledged."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)  # before connect: the window
    sock.settimeout(5.0)
    sock.connect((b.host, b.port))
    sock.sendall(connect_packet(f"raw-{sock.getsockname()[1]}", keepalive, TESTER_LOGIN))
    assert sock.recv(4) == CONNACK_OK
    if subscribe:
        sock.sendall(subscribe_packet(subscribe))
        assert sock.recv(5)[0] == 0x90  # SUBACK
    return sock


def wait_dropped(b: BrokerProcess, sock: socket.socket, timeout: float,
                 tick: Callable[[], None] = lambda: None) -> float:
    """Seconds until the broker let go of ``sock`` (its end closed or gone); fails at timeout."""
    start = time.monotonic()
    client_port = sock.getsockname()[1]
    while time.monotonic() - start < timeout:
        if server_side_state(b.port, client_port) != ESTABLISHED:
            return time.monotonic() - start
        tick()
        time.sleep(0.05)
    pytest.fail(f"{b.backend} still holds the connection after {timeout:g} s")


def closed_by_peer(sock: socket.socket, timeout: float) -> bool:
    """True when reading ``sock`` ends in EOF or a reset within ``timeout``."""
    sock.settimeout(timeout)
    try:
        while sock.recv(65536):
            pass
    except TimeoutError:
        return False
    except ConnectionError:
        pass
    return True


# ---- relay -------------------------------------------------------------------------------------

def test_relay_paho_and_mosquitto_clients(broker: BrokerProcess, mqtt_client: Clients,
                                          topic: str) -> None:
    sub = mqtt_client(broker)
    sub.subscribe(topic)
    pub = mqtt_client(broker)
    pub.publish(topic, b"from paho")
    assert sub.expect().payload == b"from paho"
    if not MOSQUITTO_CLIENTS:
        pytest.skip("mosquitto-clients not installed")
    subprocess.run(["mosquitto_pub", "-h", broker.host, "-p", str(broker.port), "-t", topic,
                    "-m", "from mosquitto_pub", *LOGIN], check=True, timeout=10)
    assert sub.expect().payload == b"from mosquitto_pub"
    with subprocess.Popen(["mosquitto_sub", "-h", broker.host, "-p", str(broker.port), "-t", topic,
                           "-C", "1", "-W", "5", *LOGIN], stdout=subprocess.PIPE) as ms:
        deadline = time.monotonic() + 5
        while ms.poll() is None and time.monotonic() < deadline:  # until its SUBACK
            pub.publish(topic, b"to mosquitto_sub")
            time.sleep(0.1)
        out, _ = ms.communicate(timeout=10)
    assert out.splitlines()[0] == b"to mosquitto_sub"


def test_websocket_client_receives(broker: BrokerProcess, mqtt_client: Clients,
                                   topic: str) -> None:
    sub = mqtt_client(broker, transport="websockets")
    sub.subscribe(topic)
    pub = mqtt_client(broker)
    payload = bytes(range(256)) * 6  # 1.5 KB, binary
    for _ in range(3):
        pub.publish(topic, payload)
    assert [sub.expect().payload for _ in range(3)] == [payload] * 3
    sub.publish(topic + "/back", b"x")  # and it can publish
    assert sub.connected.is_set()


def test_every_kind_of_subscriber_gets_every_message_in_order(
        broker: BrokerProcess, mqtt_client: Clients, topic: str) -> None:
    """One stream to QoS 0 and QoS 1 subscribers over TCP and a QoS 0 one over WebSockets (on
    amqtt the first kind gets one PUBLISH encoded once per message, edge.broker.fanout; the
    others amqtt's own per-copy flow), with payloads from empty to 20 KB: each gets them all,
    intact, in order."""
    subs = [mqtt_client(broker), mqtt_client(broker), mqtt_client(broker),
            mqtt_client(broker, transport="websockets")]
    for sub, qos in zip(subs, (0, 0, 1, 0), strict=True):
        sub.subscribe(topic, qos)
    pub = mqtt_client(broker)
    payloads = [b"", b"x", bytes(range(256)) * 80] + [b"%d " % i * (i * 37) for i in range(30)]
    for p in payloads:
        pub.publish(topic, p)
    for sub in subs:
        assert [bytes(sub.expect().payload) for _ in payloads] == payloads


def test_retained_message(broker: BrokerProcess, mqtt_client: Clients, topic: str) -> None:
    pub = mqtt_client(broker)
    pub.publish(topic, b"state", retain=True)
    time.sleep(0.2)
    late = mqtt_client(broker)
    late.subscribe(topic)
    msg = late.expect()
    assert (msg.payload, msg.retain) == (b"state", True)


# ---- protection --------------------------------------------------------------------------------

def test_oversize_publish_refused(broker: BrokerProcess, mqtt_client: Clients, topic: str) -> None:
    """max_message_bytes counts 1 + remaining length on both backends; one byte more drops."""
    limit = config.Broker().max_message_bytes
    sub = mqtt_client(broker)
    sub.subscribe(topic)
    fits = b"a" * (limit - 3 - len(topic))
    with raw_client(broker) as ok:
        ok.sendall(publish_packet(topic, fits))
        assert sub.expect().payload == fits
    with raw_client(broker) as big:
        big.sendall(publish_packet(topic, fits + b"b"))
        assert closed_by_peer(big, 5.0)
    with pytest.raises(queue.Empty):
        sub.expect(0.3)
    pub = mqtt_client(broker)  # and it keeps serving
    pub.publish(topic, b"after")
    assert sub.expect().payload == b"after"


def test_oversize_over_websocket_refused(amqtt_broker: BrokerProcess, mqtt_client: Clients,
                                         topic: str) -> None:
    """amqtt only: Mosquitto 2.0.11 does not apply max_packet_size to WebSockets."""
    sub = mqtt_client(amqtt_broker)
    sub.subscribe(topic)
    ws = mqtt_client(amqtt_broker, transport="websockets")
    ws.client.reconnect_delay_set(30, 30)
    ws.publish(topic, b"x" * (config.Broker().max_message_bytes + 1))
    assert ws.disconnected.wait(5.0)
    with pytest.raises(queue.Empty):
        sub.expect(0.3)
    mqtt_client(amqtt_broker, transport="websockets").publish(topic, b"after")
    assert sub.expect().payload == b"after"


@pytest.mark.parametrize("backend", BACKENDS)
def test_stalled_subscriber_dropped(backend: str, broker_factory: Factory, mqtt_client: Clients,
                                    topic: str) -> None:
    """A subscriber that never reads is let go; a healthy one gets everything meanwhile.

    amqtt: by the guard (send buffer full for stall_seconds), with keep-alive 60 s so that only
    the stall can be the cause. Mosquitto has no such check (its max_queued_messages bounds the
    memory instead); it lets go at 1.5 × keep-alive, so its stalled client asks for 2 s.
    """
    b = broker_factory(backend, stall_seconds=1.0)
    healthy = mqtt_client(b)
    healthy.subscribe(topic)
    stalled = raw_client(b, keepalive=60 if backend == "amqtt" else 2, subscribe=topic,
                         rcvbuf=4096)
    pub = mqtt_client(b)
    payload = b"s" * 16384
    sent = 0

    def publish_some() -> None:
        nonlocal sent
        for _ in range(20):  # 320 KB per tick, ~6 MB/s: fills the kernel's buffers quickly
            pub.client.publish(topic, payload)
            sent += 1

    took = wait_dropped(b, stalled, timeout=12.0, tick=publish_some)
    stalled.close()
    print(f"{backend}: stalled subscriber dropped after {took:.1f} s, {sent} messages")
    got = 0
    with contextlib.suppress(queue.Empty):
        while got < sent:
            healthy.expect(3.0)
            got += 1
    assert got == sent, f"healthy subscriber got {got} of {sent}"


def test_keepalive_enforced(broker: BrokerProcess) -> None:
    """A client silent for 1.5 × its keep-alive (1 s) is dropped: by amqtt's guard within a
    tick (0.5 s) of that; Mosquitto checks keep-alives only every few seconds (~5 s here)."""
    bound = 3.5 if broker.backend == "amqtt" else 9.0
    with raw_client(broker, keepalive=1) as silent:
        took = wait_dropped(broker, silent, timeout=bound)
    assert took > 1.4


def test_keepalive_out_of_range_refused(amqtt_broker: BrokerProcess) -> None:
    """amqtt refuses keep-alive 0 or > keepalive_max (CONNACK 2); Mosquitto 2.0.11 accepts
    both from MQTT 3.1.1 clients (max_keepalive is for v5 only there)."""
    for keepalive in (0, config.Broker().keepalive_max + 1):
        with socket.create_connection((amqtt_broker.host, amqtt_broker.port), timeout=5) as s:
            s.sendall(connect_packet("too-long", keepalive))
            assert s.recv(4) == b"\x20\x02\x00\x02"
            assert closed_by_peer(s, 5.0)
    with raw_client(amqtt_broker, keepalive=config.Broker().keepalive_max):
        pass


def test_no_connect_closed(broker_factory: Factory) -> None:
    """A connection that never sends CONNECT is closed after connect_timeout (amqtt; Mosquitto
    2.0.11 waits ~90 s, too long to test here)."""
    b = broker_factory("amqtt", connect_timeout=1.0)
    with socket.create_connection((b.host, b.port)) as idle:
        took = wait_dropped(b, idle, timeout=5.0)
    assert 0.9 < took < 2.5


def test_max_connections_refuses(broker_factory: Factory) -> None:
    """Past max_connections a client is closed at once (amqtt's own limit makes it wait).

    amqtt only: Mosquitto 2.0.11's per-listener count drifts below zero as clients disconnect
    (Mosquitto #1460) and WebSocket listeners ignore it (#3455).
    """
    b = broker_factory("amqtt", max_connections=2)

    def two_clients() -> tuple[socket.socket, socket.socket]:
        deadline = time.monotonic() + 3.0  # until the broker has seen earlier clients leave
        while True:
            socks: list[socket.socket] = []
            try:
                socks += [raw_client(b)]
                socks += [raw_client(b)]
                return socks[0], socks[1]
            except (AssertionError, OSError):
                for s in socks:
                    s.close()
                assert time.monotonic() < deadline, "two clients refused"
                time.sleep(0.05)

    first, second = two_clients()
    with first, second, socket.create_connection((b.host, b.port), 5) as third:
        third.sendall(connect_packet("third"))
        assert closed_by_peer(third, 5.0)
    a, b2 = two_clients()  # the slots free up again
    a.close()
    b2.close()


# ---- lifetime ----------------------------------------------------------------------------------

def test_sigterm_stops_cleanly(broker: BrokerProcess, mqtt_client: Clients, topic: str) -> None:
    """SIGTERM → exit 0 within a couple of seconds, even with a client that never sent CONNECT
    (it hangs amqtt's shutdown on Python 3.12+) and one that stopped reading."""
    client = mqtt_client(broker)
    client.subscribe(topic)
    idle = socket.create_connection((broker.host, broker.port))
    stalled = raw_client(broker, subscribe=topic, rcvbuf=4096)
    for _ in range(100):
        client.client.publish(topic, b"z" * 16384)
    time.sleep(0.3)
    start = time.monotonic()
    code = broker.stop()
    took = time.monotonic() - start
    idle.close()
    stalled.close()
    assert code == 0, broker.log()
    assert took < 3.0
    assert client.disconnected.wait(2.0)


def test_restart_on_same_ports(broker: BrokerProcess, mqtt_client: Clients, topic: str) -> None:
    assert broker.stop() == 0
    assert not mqtt_handshake(broker.host, broker.port, timeout=0.5)
    broker.start()
    sub = mqtt_client(broker, transport="websockets")
    sub.subscribe(topic)
    mqtt_client(broker).publish(topic, b"again")
    assert sub.expect().payload == b"again"


@pytest.mark.parametrize("backend", BACKENDS)
def test_running_in_process(backend: str, tmp_path: Path) -> None:
    """``async with broker.running(cfg, http=True)`` listens on entry (MQTT, WebSockets and the
    viewer's HTTP) and frees every port on exit."""
    if backend == "mosquitto" and shutil.which("mosquitto") is None:
        pytest.skip("mosquitto not installed")
    port, ws_port, http_port = free_port(), free_port(), free_port()
    cfg = config.with_overrides(config.Config(), {
        "broker.backend": backend, "broker.host": "127.0.0.1", "broker.port": port,
        "broker.ws_port": ws_port, "http.host": "127.0.0.1", "http.port": http_port,
        "broker.users_file": str(tmp_path / "users")})

    def get_config_json() -> Any:
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/config.json", timeout=5) as r:
            return json.load(r)

    async def main() -> None:
        async with broker.running(cfg, http=True) as b:
            assert (b.backend, b.port, b.ws_port, b.local_host) == (backend, port, ws_port,
                                                                    "127.0.0.1")
            assert await asyncio.to_thread(mqtt_handshake, "127.0.0.1", port)
            assert await asyncio.to_thread(mqtt_handshake, "127.0.0.1", ws_port, websocket=True)
            assert (await asyncio.to_thread(get_config_json))["ws_port"] == ws_port
            assert not b.exited.done()

    asyncio.run(asyncio.wait_for(main(), 20))
    assert not mqtt_handshake("127.0.0.1", port, timeout=0.5)
    with pytest.raises(urllib.error.URLError):
        get_config_json()


@pytest.mark.parametrize("backend", BACKENDS)
def test_port_in_use_is_an_error(backend: str, tmp_path: Path) -> None:
    """A port someone else listens on is an EdgeError (and Mosquitto is not taken as ready
    because that other listener answers)."""
    if backend == "mosquitto" and shutil.which("mosquitto") is None:
        pytest.skip("mosquitto not installed")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = config.with_overrides(config.Config(), {
            "broker.backend": backend, "broker.host": "127.0.0.1",
            "broker.port": taken.getsockname()[1], "broker.ws_port": 0,
            "broker.users_file": str(tmp_path / "users")})

        async def main() -> None:
            async with broker.running(cfg):
                pass

        with pytest.raises(EdgeError, match=r"cannot listen on 127\.0\.0\.1"):
            asyncio.run(main())


def test_cli_rejects_bad_options() -> None:
    r = CliRunner().invoke(cli, ["broker", "--port", "0"])
    assert r.exit_code == 1
    assert "broker.port = 0" in r.output
    r = CliRunner().invoke(cli, ["broker", "--backend", "nanomq"])
    assert r.exit_code == 2


# ---- pure parts --------------------------------------------------------------------------------

def test_mosquitto_conf_defaults() -> None:
    conf = broker.mosquitto_conf(config.Broker()).splitlines()
    for line in ("per_listener_settings false", "allow_anonymous true", "persistence false",
                 "set_tcp_nodelay true", "max_keepalive 60", "max_queued_messages 100",
                 "max_packet_size 65536", "log_dest stderr", "listener 1883 0.0.0.0",
                 "listener 9001 0.0.0.0", "protocol websockets", "max_connections 200"):
        assert line in conf
    # listener options follow their listener
    assert conf.index("protocol websockets") == conf.index("listener 9001 0.0.0.0") + 1
    assert not any(line.startswith("include_dir") or line.startswith("password_file")
                   for line in conf)


def test_mosquitto_conf_settings() -> None:
    b = config.Broker(host="127.0.0.1", port=2883, ws_port=0, max_message_bytes=4096,
                      keepalive_max=30, max_connections=5)
    conf = broker.mosquitto_conf(b).splitlines()
    assert "listener 2883 127.0.0.1" in conf
    assert "max_packet_size 4096" in conf
    assert "max_keepalive 30" in conf
    assert "max_connections 5" in conf
    assert not any("websockets" in line or line.startswith("listener 0") for line in conf)
    for bad in ("127.0.0.1 extra", "a\nlistener 1", "", "#x"):
        with pytest.raises(ConfigError, match=r"broker\.host"):
            broker.mosquitto_conf(config.Broker(host=bad))


def test_amqtt_config_is_minimal() -> None:
    d = broker.amqtt_config(config.Broker(host="127.0.0.1", port=2883, ws_port=2884))
    assert d["plugins"] == {"amqtt.plugins.authentication.AnonymousAuthPlugin":
                            {"allow_anonymous": True}}  # no logger plugins, no $SYS
    assert d["listeners"] == {"default": {"type": "tcp", "bind": "127.0.0.1:2883"},
                              "ws": {"type": "ws", "bind": "127.0.0.1:2884"}}
    d = broker.amqtt_config(config.Broker(host="::", ws_port=0), plugins={"x.Y": {}})
    assert d["listeners"] == {"default": {"type": "tcp", "bind": "[::]:1883"}}
    assert d["plugins"] == {"x.Y": {}}


def test_drop_reason() -> None:
    kw: dict[str, Any] = {"opened": 0.0, "last_read": 0.0, "connect_timeout": 10.0,
                          "stall_seconds": 5.0}
    assert broker.drop_reason(now=9.0, keep_alive=None, stalled_since=None, **kw) is None
    assert "no CONNECT" in str(broker.drop_reason(now=10.5, keep_alive=None, stalled_since=None,
                                                  **kw))
    assert broker.drop_reason(now=89.0, keep_alive=60, stalled_since=None, **kw) is None
    assert "silent" in str(broker.drop_reason(now=90.5, keep_alive=60, stalled_since=None, **kw))
    assert broker.drop_reason(now=4.0, keep_alive=60, stalled_since=0.0, **kw) is None
    assert "not reading" in str(broker.drop_reason(now=5.0, keep_alive=60, stalled_since=0.0,
                                                   **kw))


def test_framer_sizes_packets_across_reads() -> None:
    limit = 200
    small = publish_packet("t", b"x" * 100) + b"\xc0\x00" + publish_packet("t", b"y" * 194)
    f = broker.Framer(limit)
    for i in range(len(small)):  # one byte at a time, as amqtt reads headers
        assert f.feed(small[i:i + 1]) is None
    f = broker.Framer(limit)
    assert f.feed(small) is None  # all at once
    assert broker.Framer(limit).feed(publish_packet("t", b"z" * 196)) is None  # 4 + 196
    over = publish_packet("t", b"z" * 197)  # 1 + remaining length (2 + 1 + 197) = 201
    f = broker.Framer(limit)
    assert f.feed(over[:1]) is None  # type byte
    assert f.feed(over[1:2]) is None  # first length byte, continuation bit set
    assert f.feed(over[2:3]) == "packet of 201 bytes > max_message_bytes 200"  # before the body
    assert "malformed" in str(broker.Framer(limit).feed(b"\x30\xff\xff\xff\xff\x01"))
