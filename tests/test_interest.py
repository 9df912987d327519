"""Who subscribes on Mosquitto (edge.broker.interest), from its log: the lines as Mosquitto
2.0.11 writes them, and a real Mosquitto under ``broker.running`` with real paho clients."""

from __future__ import annotations

import asyncio
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import paho.mqtt.client as paho
import pytest
from conftest import PahoClient, free_port

from edge import broker, config
from edge.broker.interest import Interest

RIG = "skeleton/rig/k1"


def feed(it: Interest, *lines: str) -> None:
    for line in lines:
        it.feed(f"2026-12-22T03:00:00: {line}\n")


def test_filters_follow_connects_subscriptions_and_disconnects() -> None:
    it = Interest()
    assert not it.wants(RIG)
    feed(it, "New connection from 127.0.0.1:58605 on port 1883.",
         "New client connected from 127.0.0.1:58605 as alpha one (p2, c1, k60).",
         "alpha one 0 skeleton/rig/#", "alpha one 0 skeleton/corrected/k1")
    assert it.wants(RIG) and it.wants("skeleton/rig/k2") and not it.wants("skeleton/raw/k1")
    feed(it, "Client alpha one disconnected.")
    assert not it.wants(RIG)
    # a persistent session keeps its filters while away, and has them back on return
    feed(it, "New client connected from 127.0.0.1:1 as keeper (p2, c0, k60, u'viewer').",
         "keeper 1 skeleton/rig/+", "Client keeper closed its connection.")
    assert it.wants(RIG)
    feed(it, "New client connected from 127.0.0.1:2 as keeper (p2, c1, k60).")
    assert not it.wants(RIG)  # …until it starts a clean one
    # every way of going that Mosquitto logs
    for gone in ("Client {} disconnected.", "Client {} closed its connection.",
                 "Client {} has exceeded timeout, disconnecting.",
                 "Socket error on client {}, disconnecting.",
                 "Client {} disconnected due to protocol error."):
        feed(it, "New client connected from 127.0.0.1:3 as b 0 c (p2, c1, k60).",
             "b 0 c 2 skeleton/rig/k1")
        assert it.wants(RIG)
        feed(it, gone.format("b 0 c"))
        assert not it.wants(RIG), gone
    assert not it.unsure


def test_a_subscription_it_cannot_place_makes_everything_wanted() -> None:
    it = Interest()
    feed(it, "mosquitto version 2.0.11 running", "Opening ipv4 listen socket on port 1883.",
         "Client <unknown> disconnected, not authorised.")
    assert not it.wants(RIG)
    feed(it, "stranger 0 skeleton/corrected/k1")  # its connect line was never seen
    assert it.unsure and it.wants(RIG)


def _wait(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.skipif(shutil.which("mosquitto") is None, reason="mosquitto not installed")
def test_a_real_mosquitto_tells_who_wants_the_rig(tmp_path: Path) -> None:
    """Anonymous readers subscribe and go; a persistent reader keeps its interest while away."""
    port = free_port()
    cfg = config.with_overrides(config.Config(), {
        "broker.backend": "mosquitto", "broker.host": "127.0.0.1", "broker.port": port,
        "broker.ws_port": 0, "broker.users_file": str(tmp_path / "users")})

    def clients(it: Interest) -> None:
        assert not it.wants(RIG)
        reader = PahoClient("127.0.0.1", port, client_id="rig reader")
        other = PahoClient("127.0.0.1", port)
        try:
            other.subscribe("skeleton/corrected/+")
            reader.subscribe("skeleton/rig/#")
            assert _wait(lambda: it.wants(RIG))
        finally:
            reader.close()
        assert _wait(lambda: not it.wants(RIG))
        keeper = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id="keeper",
                             clean_session=False)
        keeper.connect("127.0.0.1", port)
        keeper.loop_start()
        try:
            keeper.subscribe(RIG, 1)
            assert _wait(lambda: it.wants(RIG))
        finally:
            keeper.disconnect()
            keeper.loop_stop()
        other.close()
        assert _wait(lambda: not other.client.is_connected())
        assert it.wants(RIG) and not it.unsure

    async def main() -> None:
        async with broker.running(cfg) as b:
            assert isinstance(b.interest, Interest)
            await asyncio.to_thread(clients, b.interest)

    asyncio.run(asyncio.wait_for(main(), 60))
