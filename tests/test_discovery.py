"""edge.discovery: the DNS-SD records, the Avahi file, and advertise → discover across two
network namespaces joined by a veth pair (root only; made and removed by the test)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import pytest

from edge import FORMAT, config, discovery

ROOT = Path(__file__).resolve().parent.parent
AVAHI_FILE = ROOT / "systemd" / "avahi" / "edge.service"
HAVE_ZEROCONF = importlib.util.find_spec("zeroconf") is not None


def test_services_follow_the_config() -> None:
    cfg = config.Config()
    got = {s.kind: (s.type, s.port) for s in discovery.services(cfg)}
    assert got == {"mqtt": ("_mqtt._tcp", 1883), "ws": ("_mqtt-ws._tcp", 9001),
                   "http": ("_http._tcp", 8080)}
    txt = discovery.txt(cfg)
    assert txt["format"] == FORMAT == "SKEL/1"
    assert txt["topic"] == "skeleton/corrected/+"
    assert txt["raw"] == "skeleton/raw/+"
    small = config.with_overrides(cfg, {"broker.ws_port": "0", "http.enabled": "false",
                                        "daemon.corrected_prefix": "vr/out"})
    only = discovery.services(small)
    assert [s.kind for s in only] == ["mqtt"]
    assert dict(only[0].txt)["topic"] == "vr/out/+"


def test_topics_agree_with_the_daemon() -> None:
    if importlib.util.find_spec("edge.daemon") is None:
        pytest.skip("edge/daemon.py not written yet")
    daemon = importlib.import_module("edge.daemon")
    assert discovery.INFO_TOPIC == daemon.INFO_TOPIC
    assert discovery.STATUS_TOPIC == daemon.STATUS_TOPIC


def test_the_avahi_file_is_the_default_rendering() -> None:
    def strip(text: str) -> list[str]:  # the version changes with every release
        return [ln for ln in text.splitlines() if "version=" not in ln]

    rendered = discovery.avahi_xml(config.Config())
    assert strip(AVAHI_FILE.read_text()) == strip(rendered), (
        "regenerate: python -c 'from edge import config, discovery; "
        "print(discovery.avahi_xml(config.Config()), end=\"\")' > systemd/avahi/edge.service")
    tree = ET.fromstring(rendered)
    assert tree.tag == "service-group"
    name = tree.find("name")
    assert name is not None
    assert name.text == "edge on %h"
    assert name.get("replace-wildcards") == "yes"
    services = {s.findtext("type"): s for s in tree.findall("service")}
    assert set(services) == {"_mqtt._tcp", "_mqtt-ws._tcp", "_http._tcp"}
    for s in discovery.services(config.Config()):
        el = services[s.type]
        assert el.findtext("port") == str(s.port)
        assert [t.text for t in el.findall("txt-record")] == [f"{k}={v}" for k, v in s.txt]


def test_avahi_serves_needs_the_daemon_and_the_file(tmp_path: Path) -> None:
    f, sock = tmp_path / "edge.service", tmp_path / "socket"
    assert not discovery.avahi_serves(f, sock)
    f.write_text("x")
    assert not discovery.avahi_serves(f, sock)
    sock.write_text("")
    assert discovery.avahi_serves(f, sock)


def test_group_keeps_edge_appliances_only() -> None:
    edge_txt = discovery.txt(config.Config())
    found = [
        ("mqtt", "edge on pi", "pi.local.", ["10.0.0.2"], 1883, edge_txt),
        ("ws", "edge on pi", "pi.local.", ["10.0.0.2"], 9001, edge_txt),
        ("http", "edge on pi", "pi.local.", ["10.0.0.2"], 8080, {**edge_txt, "path": "/"}),
        ("http", "printer", "printer.local.", ["10.0.0.9"], 80, {"path": "/"}),
        ("mqtt", "some broker", "nas.local.", ["10.0.0.5"], 1883, {}),
    ]
    (a,) = discovery.group(found)
    assert (a.name, a.host, a.addresses) == ("edge on pi", "pi.local", ["10.0.0.2"])
    assert a.urls() == {"mqtt": "mqtt://10.0.0.2:1883", "ws": "ws://10.0.0.2:9001",
                        "http": "http://10.0.0.2:8080/"}
    d = a.to_dict()
    assert d["topic"] == "skeleton/corrected/+"
    assert d["format"] == "SKEL/1"
    assert "mqtt://10.0.0.2:1883" in discovery.describe(a)


def test_without_zeroconf_advertise_is_a_no_op_and_discover_says_why() -> None:
    code = """
import sys
sys.modules["zeroconf"] = None  # as without the discovery extra
from edge import config, discovery
with discovery.advertise(config.Config()) as adv:
    assert adv is None
from edge.cli import main
sys.argv = ["edge", "discover", "--timeout", "0.1"]
main()
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30, cwd=ROOT, check=False)
    assert out.returncode == 1, out
    assert "pip install 'edge[discovery]'" in out.stderr


# -- two network namespaces --------------------------------------------------------------------
@dataclasses.dataclass
class Netns:
    a: str
    b: str
    addr_a: str
    addr_b: str

    def run(self, ns: str, *argv: str, **kw: object) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["ip", "netns", "exec", ns, *argv], capture_output=True,
                              text=True, check=False, **kw)  # type: ignore[call-overload, no-any-return]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def netns() -> Iterator[Netns]:
    """Two namespaces, A and B, one veth pair between them, private addresses inside only."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("iproute2 not installed")
    tag = f"{os.getpid() % 100000}"
    n = Netns(f"edge-t{tag}a", f"edge-t{tag}b", "10.231.7.1", "10.231.7.2")
    made: list[str] = []
    try:
        for ns in (n.a, n.b):
            try:
                _ip("netns", "add", ns)
            except subprocess.CalledProcessError as exc:
                pytest.skip(f"cannot create a network namespace: {exc.stderr.decode().strip()}")
            made.append(ns)
        va, vb = f"ed{tag}a", f"ed{tag}b"
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", n.a)
        _ip("link", "set", vb, "netns", n.b)
        for ns, dev, addr in ((n.a, va, n.addr_a), (n.b, vb, n.addr_b)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
        yield n
    finally:
        for ns in made:  # deleting a namespace deletes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10, check=False)


_ADVERTISE = """
import sys
from edge import config, discovery
cfg = config.Config()
with discovery.advertise(cfg, defer_to_avahi=False) as adv:
    assert adv is not None
    ok = adv.registered.wait(15)
    print("registered" if ok else f"failed: {adv.failed}", adv.addresses, flush=True)
    sys.stdin.read()  # until the test closes it
"""


@pytest.mark.skipif(not HAVE_ZEROCONF, reason="python-zeroconf not installed (edge[discovery])")
def test_discover_finds_an_appliance_in_another_namespace(netns: Netns) -> None:
    edge = [sys.executable, "-m", "edge", "discover"]
    # nothing advertises yet: nothing found, exit 2
    empty = netns.run(netns.b, *edge, "--timeout", "0.5", "--json", timeout=30, cwd=ROOT)
    assert empty.returncode == 2, empty
    assert json.loads(empty.stdout) == []

    adv = subprocess.Popen(["ip", "netns", "exec", netns.a, sys.executable, "-c", _ADVERTISE],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert adv.stdout is not None
        line = adv.stdout.readline()
        assert line.startswith("registered"), (line, adv.stderr and adv.stderr.read())
        assert netns.addr_a in line
        found = netns.run(netns.b, *edge, "--timeout", "2", "--json", timeout=30, cwd=ROOT)
        assert found.returncode == 0, found
        (a,) = json.loads(found.stdout)
        assert a["addresses"] == [netns.addr_a]
        assert a["ports"] == {"mqtt": 1883, "ws": 9001, "http": 8080}
        assert a["topic"] == "skeleton/corrected/+"
        assert a["format"] == "SKEL/1"
        assert a["urls"]["mqtt"] == f"mqtt://{netns.addr_a}:1883"
        assert a["name"] == discovery.instance_name()
        text = netns.run(netns.b, *edge, "--timeout", "1", timeout=30, cwd=ROOT)
        assert text.returncode == 0, text
        assert f"ws://{netns.addr_a}:9001" in text.stdout, text
    finally:
        assert adv.stdin is not None
        adv.stdin.close()
        try:
            adv.wait(10)
        except subprocess.TimeoutExpired:
            adv.kill()
            adv.wait()
