"""Accounts, hashes and topic rules (the broker-side enforcement is tested in test_security)."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from edge import users
from edge.cli import cli
from edge.errors import ConfigError


def test_hash_round_trip_and_wrong_password() -> None:
    h = users.hash_password("s3cret", iterations=1000)
    assert h.startswith("$7$1000$")
    assert users.verify("s3cret", h) and not users.verify("s3cre", h)
    assert not users.verify("s3cret", "plain") and not users.verify("x", "$7$x$y$z")


@pytest.mark.parametrize(("user", "topic", "ok"), [
    (None, "skeleton/raw/k1", False),
    (None, "skeleton/corrected/k1", False),
    (None, "edge/control", False),
    (users.User("k", "sensor", "k1", ""), "skeleton/raw/k1", True),
    (users.User("k", "sensor", "k1", ""), "skeleton/raw/k2", False),
    (users.User("k", "sensor", "k1", ""), "skeleton/raw/+", False),
    (users.User("d", "daemon", "", ""), "skeleton/corrected/k1", True),
    (users.User("d", "daemon", "", ""), "edge/status", True),
    (users.User("d", "daemon", "", ""), "skeleton/raw/k1", False),
    (users.User("a", "admin", "", ""), "edge/control", True),
    (users.User("a", "admin", "", ""), "skeleton/corrected/k1", False),
])
def test_publish_rules(user: users.User | None, topic: str, ok: bool) -> None:
    assert users.may_publish(user, topic) is ok


@pytest.mark.parametrize(("user", "filt", "ok"), [
    (None, "skeleton/corrected/+", True),
    (None, "skeleton/corrected/#", True),
    (None, "skeleton/corrected/k1/raw", True),
    (None, "edge/info", True),
    (None, "#", False),
    (None, "skeleton/+/k1", False),
    (None, "edge/#", False),
    (None, "edge/control/reply/#", False),
    (users.User("a", "admin", "", ""), "edge/control/reply/abc", True),
    (users.User("d", "daemon", "", ""), "skeleton/raw/+", True),
])
def test_subscribe_rules(user: users.User | None, filt: str, ok: bool) -> None:
    assert users.may_subscribe(user, filt) is ok


def test_within() -> None:
    assert users.within("a/b", "a/+") and users.within("a/+/c", "a/#")
    assert not users.within("a/#", "a/+") and not users.within("a", "a/+")
    assert users.within("a", "a/#")  # MQTT: a/# matches a itself


def test_users_cli_add_list_remove(tmp_path: Path) -> None:
    cfg = tmp_path / "edge.toml"
    uf = tmp_path / "users"
    cfg.write_text(f'[broker]\nusers_file = "{uf}"\n')
    run = CliRunner().invoke
    r = run(cli, ["--config", str(cfg), "users", "add", "kin", "--role", "sensor",
                  "--sensor", "k1"])
    assert r.exit_code == 0, r.output
    password = r.output.split("password: ")[1].split()[0]
    assert "restart the broker" in r.output
    assert users.verify(password, users.load(uf)["kin"].hash)
    assert oct(uf.stat().st_mode & 0o777) == "0o640"
    r = run(cli, ["--config", str(cfg), "users", "add", "boss", "--role", "admin",
                  "--password", "pw"])
    assert r.exit_code == 0 and "password:" not in r.output
    r = run(cli, ["--config", str(cfg), "users", "list"])
    assert "kin" in r.output and "admin" in r.output and "$7$" not in r.output
    r = run(cli, ["--config", str(cfg), "users", "add", "x y", "--role", "admin"])
    assert r.exit_code != 0 and "user name 'x y'" in r.output
    r = run(cli, ["--config", str(cfg), "users", "add", "s2", "--role", "sensor"])
    assert r.exit_code != 0 and "--sensor" in r.output
    assert run(cli, ["--config", str(cfg), "users", "remove", "kin"]).exit_code == 0
    assert run(cli, ["--config", str(cfg), "users", "remove", "kin"]).exit_code != 0
    assert list(users.load(uf)) == ["boss"]
    r = run(cli, ["--config", str(cfg), "users", "add", "unity1", "--role", "bridge"])
    assert r.exit_code == 0 and users.load(uf)["unity1"].role == "bridge"
    r = run(cli, ["--config", str(cfg), "users", "add", "_edge-daemon", "--role", "daemon"])
    assert r.exit_code != 0 and "edge's own" in r.output  # edge's own accounts are not a site's


def test_bad_users_file_names_the_line(tmp_path: Path) -> None:
    uf = tmp_path / "users"
    uf.write_text("# c\nok:admin::$7$1$a$b\nbad:wizard::x\n")
    with pytest.raises(ConfigError, match=r"users:3: role 'wizard'"):
        users.load(uf)


@pytest.mark.skipif(shutil.which("mosquitto") is None, reason="mosquitto not installed")
def test_mosquitto_accepts_our_hashes(tmp_path: Path) -> None:
    from conftest import free_port

    u = {"k": users.User("k", "sensor", "k1", users.hash_password("pw"))}
    (tmp_path / "pw").write_text(users.mosquitto_passwords(u))
    port = free_port()
    stay = "user root\n" if os.geteuid() == 0 else ""  # else it drops to a user who can't read
    (tmp_path / "m.conf").write_text(f"{stay}listener {port} 127.0.0.1\nallow_anonymous false\n"
                                     f"password_file {tmp_path / 'pw'}\n")
    proc = subprocess.Popen(["mosquitto", "-c", str(tmp_path / "m.conf")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        from edge.supervise import wait_port

        time.sleep(0.2)
        wait_port("127.0.0.1", port, 5.0)  # refused CONNACK still answers: it is up
        pub = ["mosquitto_pub", "-p", str(port), "-t", "x", "-m", "1", "-u", "k"]
        assert subprocess.run([*pub, "-P", "pw"], timeout=10, check=False).returncode == 0
        assert subprocess.run([*pub, "-P", "no"], timeout=10, check=False).returncode != 0
    finally:
        proc.terminate()
        proc.wait(5)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give the file to another user")
def test_root_editing_keeps_the_owner_the_service_reads_it_as(tmp_path: Path) -> None:
    uf = tmp_path / "users"
    users.add(uf, "kin", "sensor", "k1", "pw")
    os.chown(uf, 65534, 65534)  # as if the broker's service user had made it
    users.add(uf, "boss", "admin", "", "pw")  # root edits it (sudo edge users add)
    st = uf.stat()
    assert (st.st_uid, st.st_gid, st.st_mode & 0o777) == (65534, 65534, 0o640)
