"""The appliance image's parts that can be tested alone, in seconds and without root: the
settings and their validation, the disk layout arithmetic, assembling a tiny disk from files,
the boot-time setup script against a scratch root, and the syntax of every script.

The build itself (scripts/build-image, ~25 min) and the boot test (scripts/boot-test, a few
minutes under emulation) are separate commands: docs/image.md.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
IMAGE = REPO / "image"
BOOT_SCRIPT = IMAGE / "files/usr/local/sbin/edge-image-boot"
SCRIPTS = [
    REPO / "scripts/build-image",
    REPO / "scripts/boot-test",
    IMAGE / "lib.sh",
    BOOT_SCRIPT,
    *sorted((IMAGE / "steps").iterdir()),
    *sorted((IMAGE / "hooks").iterdir()),
]
EDGE_BIN = Path(sys.executable).with_name("edge")


def lib(script: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run bash with image/lib.sh sourced, in the repository."""
    return subprocess.run(["bash", "-c", f"set -euo pipefail; . image/lib.sh; {script}"],
                          cwd=REPO, capture_output=True, text=True, check=False,
                          env={**os.environ, **(env or {})})


# --- scripts --------------------------------------------------------------------------------

@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: str(p.relative_to(REPO)))
def test_script_syntax(path: Path) -> None:
    """bash -n of every script; the ones that run are executable and strict."""
    subprocess.run(["bash", "-n", str(path)], check=True)
    text = path.read_text()
    if path.name != "lib.sh":
        assert path.stat().st_mode & stat.S_IXUSR, f"{path} is not executable"
        assert "set -euo pipefail" in text


def test_steps_are_numbered() -> None:
    names = [p.name for p in (IMAGE / "steps").iterdir()]
    assert names, "no steps"
    for n in names:
        assert n[:2].isdigit() and n[2] == "-", n
    assert len({n[:2] for n in names}) == len(names), "two steps share a number"


# --- settings -------------------------------------------------------------------------------

def test_defaults_are_valid() -> None:
    r = lib("settings_load image/defaults; settings_validate image/defaults; "
            "echo $EDGE_IMAGE_HOSTNAME $EDGE_IMAGE_BOOT_MB")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["edge", "128"]


def test_every_key_has_a_rule() -> None:
    keys = lib("settings_keys image/defaults").stdout.split()
    assert "BOOT_MB" in keys
    assert "HOSTNAME" in keys
    text = (IMAGE / "lib.sh").read_text()
    for k in keys:
        assert f"{k})" in text or f"|{k})" in text or f"{k}|" in text, f"no rule for {k}"


@pytest.mark.parametrize(("key", "value", "accepted"), [
    ("BOOT_MB", "12", "from 64 to 2048"),
    ("BOOT_MB", "big", "whole number"),
    ("HOSTNAME", "Edge_1", "host name label"),
    ("HOSTNAME", "-edge", "host name label"),
    ("SUITE", "trixie", "bookworm"),
    ("COMPRESS", "zip", "xz or none"),
    ("XZ_LEVEL", "10", "0 to 9"),
    ("MIRROR", "ftp://x", "URL"),
    ("TIMEZONE", "Mars/Olympus", "zone"),
    ("CACHE", "relative/dir", "absolute"),
])
def test_bad_setting_names_key_value_and_accepted(key: str, value: str, accepted: str) -> None:
    r = lib(f"settings_load image/defaults {key}={value}; settings_validate image/defaults")
    assert r.returncode == 3
    assert f"setting {key}='{value}'" in r.stderr
    assert accepted in r.stderr


def test_environment_then_arguments_override() -> None:
    r = lib("settings_load image/defaults BOOT_MB=128; "
            "echo $EDGE_IMAGE_BOOT_MB $EDGE_IMAGE_HOSTNAME",
            env={"EDGE_IMAGE_HOSTNAME": "stage", "EDGE_IMAGE_BOOT_MB": "512"})
    assert r.stdout.split() == ["128", "stage"]


def test_unknown_setting_is_refused() -> None:
    r = lib("settings_load image/defaults NOPE=1")
    assert r.returncode == 3
    assert "unknown setting NOPE" in r.stderr
    r = lib("settings_load image/defaults novalue")
    assert r.returncode == 3


# --- the declared contents ------------------------------------------------------------------

def entries(name: str) -> list[str]:
    return lib(f"list_file image/{name}").stdout.split("\n")[:-1]


def test_packages() -> None:
    pkgs = entries("packages")
    for p in ("raspi-firmware", "linux-image-arm64", "avahi-daemon", "python3-numpy",
              "python3-click", "python3-systemd", "mosquitto", "python3-venv",
              "initramfs-tools", "openssh-server"):
        assert p in pkgs
    assert "python3-paho-mqtt" not in pkgs  # bookworm's is 1.6; edge needs >= 2 (image/wheels)
    assert len(pkgs) == len(set(pkgs))
    assert all(" " not in p for p in pkgs)


def test_wheels() -> None:
    wheels = entries("wheels")
    assert any(w.startswith("amqtt") for w in wheels)
    paho = next(w for w in wheels if w.startswith("paho-mqtt"))
    version = paho.split("=")[-1].lstrip(">")
    assert int(version.split(".")[0]) >= 2


def test_initramfs_modules_have_no_trailing_comments() -> None:
    """initramfs-tools passes what follows a module name as its parameters."""
    mods = entries("initramfs-modules")
    assert "bcm2835" in mods  # the Pi 3's SD driver
    assert "sdhci_iproc" in mods  # the Pi 4's
    assert "ext4" in mods
    for m in mods:
        name = m.removeprefix("?")
        assert name.replace("_", "").replace("-", "").isalnum(), repr(m)


def test_exclude_rules() -> None:
    for rule in entries("exclude"):
        assert rule[0] in "+-" and rule[1] == "/", rule


def test_boot_unit_runs_before_the_services() -> None:
    unit = (IMAGE / "files/etc/systemd/system/edge-image-boot.service").read_text()
    before = next(line for line in unit.splitlines() if line.startswith("Before="))
    for u in ("edge.service", "edge-broker.service", "edge-correct.service", "ssh.service"):
        assert u in before
    assert "ExecStart=/usr/local/sbin/edge-image-boot boot" in unit


# --- disk layout ----------------------------------------------------------------------------

def test_layout_arithmetic() -> None:
    r = lib("layout 4 256 700")
    boot_start, boot_n, root_start, root_n, total = map(int, r.stdout.split())
    assert (boot_start, boot_n) == (8192, 256 * 2048)
    assert root_start == boot_start + boot_n
    assert root_n == 700 * 2048
    assert total == root_start + root_n
    for s in (boot_start, root_start):
        assert s % 2048 == 0  # MiB-aligned


def test_sfdisk_script() -> None:
    text = lib("sfdisk_script 4 256 700 0x1234abcd").stdout
    assert "label: dos" in text  # MBR: the Pi 3 needs it
    assert "label-id: 0x1234abcd" in text
    assert "start=8192, size=524288, type=c, bootable" in text
    assert "start=532480, size=1433600, type=83" in text


@pytest.mark.parametrize(("used_kib", "files"), [(0, 0), (600_000, 40_000), (1, 1)])
def test_root_size(used_kib: int, files: int) -> None:
    mb = int(lib(f"root_mb {used_kib} {files} 128 4096").stdout)
    assert mb % 4 == 0
    assert mb * 1024 >= used_kib * 1.05 + 128 * 1024 + 40 * 1024
    assert mb * 1024 < used_kib * 1.05 + 128 * 1024 + 40 * 1024 + (files + 4096) / 4 + 4 * 1024 + 1


needs_disk_tools = pytest.mark.skipif(
    not all(shutil.which(c) for c in ("mkfs.vfat", "mcopy", "mdir", "mkfs.ext4", "sfdisk",
                                      "debugfs")),
    reason="needs dosfstools, mtools, e2fsprogs and fdisk")


@needs_disk_tools
def test_assemble_tiny_disk(tmp_path: Path) -> None:
    """The build's assembly, on a tiny tree: files, not loop devices or mounts."""
    boot = tmp_path / "boot"
    (boot / "overlays").mkdir(parents=True)
    (boot / "config.txt").write_text("arm_64bit=1\n")
    (boot / "overlays/x.dtbo").write_bytes(b"\0" * 100)
    root = tmp_path / "root"
    (root / "etc/systemd/system/edge.target.wants").mkdir(parents=True)
    (root / "boot/firmware").mkdir(parents=True)
    (root / "etc/hostname").write_text("edge\n")
    os.symlink("/lib/systemd/system/edge-broker.service",
               root / "etc/systemd/system/edge.target.wants/edge-broker.service")
    img = tmp_path / "disk.img"
    r = lib(f"make_boot_fs {boot} {tmp_path}/boot.vfat 64; "
            f"make_root_fs {root} {tmp_path}/root.ext4 8 64; "
            f"assemble_disk {img} 1 64 8 {tmp_path}/boot.vfat {tmp_path}/root.ext4")
    assert r.returncode == 0, r.stderr
    assert img.stat().st_size == (1 + 64 + 8) * 2**20
    dump = subprocess.run(["sfdisk", "--dump", str(img)], capture_output=True, text=True,
                          check=True).stdout
    assert "label: dos" in dump
    assert f"{img}1 : start=        2048, size=      131072, type=c, bootable" in dump
    assert f"{img}2 : start=      133120, size=       16384, type=83" in dump
    fat = f"{img}@@{2048 * 512}"
    listing = subprocess.run(["mdir", "-i", fat, "-b", "::"], capture_output=True, text=True,
                             check=True).stdout
    assert "::/config.txt" in listing
    assert "::/overlays/" in listing
    ext4 = tmp_path / "root-out.ext4"
    subprocess.run(["dd", f"if={img}", f"of={ext4}", "bs=1M", "skip=65", "status=none"],
                   check=True)
    out = subprocess.run(["debugfs", "-R", "stat /etc/systemd/system/edge.target.wants/"
                          "edge-broker.service", str(ext4)], capture_output=True, text=True,
                         check=True).stdout
    assert "Type: symlink" in out
    label = subprocess.run(["debugfs", "-R", "stats", str(ext4)], capture_output=True,
                           text=True, check=True).stdout
    assert "Filesystem volume name:   RASPIROOT" in label


# --- the boot-time setup script, against a scratch root -------------------------------------

STUBS = ("systemctl", "sfdisk", "partx", "resize2fs", "lsblk", "findmnt", "ssh-keygen",
         "chpasswd")


@pytest.fixture
def scratch(tmp_path: Path) -> dict[str, Path]:
    """A root with /etc and an empty FAT-like boot directory, and logging stubs on PATH."""
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    (root / "etc/hostname").write_text("edge\n")
    (root / "etc/group").write_text(f"root:x:0:\nedge:x:{os.getgid()}:\n")
    boot = tmp_path / "boot"
    boot.mkdir()
    bindir = tmp_path / "bin"
    bindir.mkdir()
    log = tmp_path / "calls.log"
    for name in STUBS:
        out = 'echo vda' if name == "lsblk" else ""
        (bindir / name).write_text(f'#!/bin/sh\necho "{name} $*" >> {log}\n'
                                   f'cat > /dev/null <&0 2>/dev/null || true\n{out}\n')
        (bindir / name).chmod(0o755)
    return {"root": root, "boot": boot, "bin": bindir, "log": log}


def boot_script(s: dict[str, Path], *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PATH": f"{s['bin']}:{os.environ['PATH']}", "EDGE_ROOT": str(s["root"]),
           "EDGE_BOOT": str(s["boot"]), "EDGE_BIN": str(EDGE_BIN),
           "EDGE_PYTHON": sys.executable, "EDGE_ROOT_DEV": "/dev/vda2"}
    return subprocess.run([str(BOOT_SCRIPT), *args], capture_output=True, text=True, env=env,
                          check=False, stdin=subprocess.DEVNULL)


def calls(s: dict[str, Path]) -> list[str]:
    return s["log"].read_text().splitlines() if s["log"].exists() else []


def _passwords(text: str) -> dict[str, str]:
    return {m[0]: m[1] for m in re.findall(r"user (sensor|admin) +password (\S+)", text)}


def test_credentials(scratch: dict[str, Path]) -> None:
    from edge import users

    r = boot_script(scratch, "credentials")
    assert r.returncode == 0, r.stderr
    users_file = scratch["root"] / "etc/edge/users"
    assert stat.S_IMODE(users_file.stat().st_mode) == 0o640
    accounts = users.load(users_file)  # edge's own format: the broker enforces it
    assert {(u.name, u.role, u.sensor) for u in accounts.values()} == {
        ("sensor", "sensor", "kinect"), ("admin", "admin", ""), ("edge-daemon", "daemon", "")}
    creds = (scratch["boot"] / "edge-credentials.txt").read_bytes()
    assert b"\r\n" in creds  # any PC's editor shows the lines
    text = creds.decode()
    pw = _passwords(text)
    assert pw["sensor"] != pw["admin"]
    for p in pw.values():
        assert len(p) == 19 and p.count("-") == 3
    assert users.verify(pw["sensor"], accounts["sensor"].hash)
    assert users.verify(pw["admin"], accounts["admin"].hash)
    assert "mqtt://edge.local:1883" in text and "skeleton/raw/kinect" in text
    env = scratch["root"] / "etc/edge/daemon.env"
    assert stat.S_IMODE(env.stat().st_mode) == 0o640
    daemon = dict(line.split("=", 1) for line in env.read_text().split())
    assert daemon["EDGE_USER"] == "edge-daemon"
    assert users.verify(daemon["EDGE_PASSWORD"], accounts["edge-daemon"].hash)
    assert "$7$" not in text and daemon["EDGE_PASSWORD"] not in text
    assert not list((scratch["root"] / "var/lib/edge-image").glob("credentials.pending*"))
    # a second run keeps them
    r = boot_script(scratch, "credentials")
    assert "kept the existing" in r.stdout
    assert users.load(users_file) == accounts


def test_credentials_given_on_the_card_are_kept(scratch: dict[str, Path]) -> None:
    from edge import users

    (scratch["boot"] / "edge-credentials.txt").write_text(
        "  user sensor   password site-sensor-pw\r\n  user admin    password site-admin-pw\r\n")
    assert boot_script(scratch, "credentials").returncode == 0
    accounts = users.load(scratch["root"] / "etc/edge/users")
    assert users.verify("site-sensor-pw", accounts["sensor"].hash)
    assert users.verify("site-admin-pw", accounts["admin"].hash)
    assert _passwords((scratch["boot"] / "edge-credentials.txt").read_text()) == {
        "sensor": "site-sensor-pw", "admin": "site-admin-pw"}


def test_credentials_wait_for_the_boot_partition(scratch: dict[str, Path]) -> None:
    """No boot partition at first: the accounts are made, the file any PC reads comes later."""
    from edge import users

    scratch["boot"].rmdir()
    r = boot_script(scratch, "credentials")
    assert r.returncode == 1
    assert "not mounted" in r.stdout
    accounts = users.load(scratch["root"] / "etc/edge/users")
    scratch["boot"].mkdir()
    r = boot_script(scratch, "credentials")
    assert r.returncode == 0, r.stderr
    pw = _passwords((scratch["boot"] / "edge-credentials.txt").read_text())
    assert users.verify(pw["sensor"], accounts["sensor"].hash)
    assert users.verify(pw["admin"], accounts["admin"].hash)
    (scratch["boot"] / "edge-credentials.txt").unlink()  # the user deleted it, as told
    assert boot_script(scratch, "credentials").returncode == 0
    assert not (scratch["boot"] / "edge-credentials.txt").exists()


@pytest.mark.skipif(not EDGE_BIN.exists(), reason="edge is not installed beside this Python")
def test_config_from_boot_partition(scratch: dict[str, Path]) -> None:
    (scratch["boot"] / "edge.toml").write_text("[broker]\r\nport = 1884\r\n")
    r = boot_script(scratch, "config")
    assert r.returncode == 0, r.stderr
    applied = scratch["root"] / "etc/edge/edge.toml"
    assert tomllib.loads(applied.read_text()) == {"broker": {"port": 1884}}
    assert "\r" not in applied.read_text()
    assert stat.S_IMODE(applied.stat().st_mode) == 0o664
    assert "<port>1884</port>" in (scratch["root"] / "etc/avahi/services/edge.service").read_text()
    assert not (scratch["boot"] / "edge.toml").exists()
    assert (scratch["boot"] / "edge.toml.applied").exists()


@pytest.mark.skipif(not EDGE_BIN.exists(), reason="edge is not installed beside this Python")
def test_bad_config_is_reported_and_not_applied(scratch: dict[str, Path]) -> None:
    (scratch["root"] / "etc/edge").mkdir()
    (scratch["root"] / "etc/edge/edge.toml").write_text("# kept\n")
    (scratch["boot"] / "edge.toml").write_text("[broker]\nport = 99999\n")
    r = boot_script(scratch, "config")
    assert r.returncode == 1
    assert (scratch["root"] / "etc/edge/edge.toml").read_text() == "# kept\n"
    error = (scratch["boot"] / "edge.toml.error").read_text()
    assert "broker.port" in error
    assert (scratch["boot"] / "edge.toml").exists()


def test_wifi(scratch: dict[str, Path]) -> None:
    (scratch["boot"] / "edge-wifi.txt").write_text(
        "# my network\r\ncountry=gb\r\nssid=Lab \"5G\"\r\npsk=correct horse battery\r\n")
    r = boot_script(scratch, "wifi")
    assert r.returncode == 0, r.stderr
    conf = (scratch["root"] / "etc/wpa_supplicant/wpa_supplicant-wlan0.conf")
    text = conf.read_text()
    assert stat.S_IMODE(conf.stat().st_mode) == 0o600
    assert "country=GB" in text
    ssid_hex = b'Lab "5G"'.hex()
    assert f"ssid={ssid_hex}" in text
    psk = hashlib.pbkdf2_hmac("sha1", b"correct horse battery", b'Lab "5G"', 4096, 32).hex()
    assert f"psk={psk}" in text
    assert "correct horse" not in text
    assert "systemctl enable wpa_supplicant@wlan0.service" in calls(scratch)
    assert not (scratch["boot"] / "edge-wifi.txt").exists()  # the passphrase leaves the card
    assert "correct horse" not in (scratch["boot"] / "edge-wifi.txt.applied").read_text()


def test_wifi_standard_vector(scratch: dict[str, Path]) -> None:
    """IEEE 802.11i Annex H.4 test vector: "password" on "IEEE" → f42c6fc5…"""
    (scratch["boot"] / "edge-wifi.txt").write_text("country=DE\nssid=IEEE\npsk=password\n")
    assert boot_script(scratch, "wifi").returncode == 0
    text = (scratch["root"] / "etc/wpa_supplicant/wpa_supplicant-wlan0.conf").read_text()
    assert "psk=f42c6fc52df0ebef9ebb4b90b38a5f902e83fe1b135a70e23aed762e9710a12e" in text


def test_bad_wifi(scratch: dict[str, Path]) -> None:
    (scratch["boot"] / "edge-wifi.txt").write_text("country=Britain\nssid=x\npsk=short\n")
    r = boot_script(scratch, "wifi")
    assert r.returncode == 1
    assert (scratch["boot"] / "edge-wifi.txt.error").exists()
    assert not (scratch["root"] / "etc/wpa_supplicant").exists()
    assert calls(scratch) == []


def test_no_ssh_unless_asked(scratch: dict[str, Path]) -> None:
    assert boot_script(scratch, "ssh").returncode == 0
    assert calls(scratch) == []


def test_ssh_with_keys(scratch: dict[str, Path]) -> None:
    key = "ssh-ed25519 AAAAC3NzaC1lZDI1NTE5AAAAIExample user@pc"
    (scratch["boot"] / "ssh").write_text(f"{key}\r\n")
    r = boot_script(scratch, "ssh")
    assert r.returncode == 0, r.stderr
    assert (scratch["root"] / "root/.ssh/authorized_keys").read_text() == f"{key}\n"
    log = calls(scratch)
    assert f"ssh-keygen -A -f {scratch['root']}" in log
    assert "systemctl enable ssh.service" in log
    assert not any(c.startswith("chpasswd") for c in log)
    assert not (scratch["boot"] / "ssh").exists()


def test_ssh_without_keys_makes_a_root_password(scratch: dict[str, Path]) -> None:
    (scratch["boot"] / "ssh").write_text("")
    boot_script(scratch, "credentials")
    r = boot_script(scratch, "ssh")
    assert r.returncode == 0, r.stderr
    assert f"chpasswd -R {scratch['root']}" in calls(scratch)
    sshd = (scratch["root"] / "etc/ssh/sshd_config.d/edge.conf").read_text()
    assert "PermitRootLogin yes" in sshd
    creds = (scratch["boot"] / "edge-credentials.txt").read_text()
    assert "ssh root@edge.local   password " in creds


def test_grow(scratch: dict[str, Path]) -> None:
    r = boot_script(scratch, "grow")
    assert r.returncode == 0, r.stderr
    log = calls(scratch)
    assert "sfdisk --quiet --no-reread --no-tell-kernel -N 2 /dev/vda" in log
    assert "partx --update --nr 2 /dev/vda" in log
    assert "resize2fs /dev/vda2" in log


def test_boot_runs_the_first_boot_once(scratch: dict[str, Path]) -> None:
    r = boot_script(scratch, "boot")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (scratch["root"] / "var/lib/edge-image/firstboot.done").exists()
    assert sum(c.startswith("resize2fs") for c in calls(scratch)) == 1
    r = boot_script(scratch, "boot")
    assert r.returncode == 0
    assert sum(c.startswith("resize2fs") for c in calls(scratch)) == 1


def test_usage() -> None:
    r = subprocess.run([str(BOOT_SCRIPT)], capture_output=True, text=True, check=False)
    assert r.returncode == 3
    assert "edge-image-boot boot" in r.stderr


def test_the_host_check_names_every_package_docs_image_md_does(tmp_path: Path) -> None:
    """scripts/build-image checks for, and docs/image.md names, the same host packages, with
    arch-test (mmdebstrap needs it for a foreign architecture); a host without them is told
    which packages to install (here: a PATH with none of their programs)."""
    script = (REPO / "scripts/build-image").read_text()
    listed = re.search(r'HOST_PACKAGES="([^"]*)"', script, re.S)
    assert listed is not None
    packages = listed.group(1).replace("\\\n", " ").split()
    assert "arch-test" in packages
    docs = (REPO / "docs/image.md").read_text()
    line = re.search(r"`apt-get install ([^`]*)`", docs)
    assert line is not None and line.group(1).split() == packages
    checked = set(re.findall(r"^\s*need ([a-z0-9.-]+) ", script, re.M))
    assert checked == set(packages)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("bash", "sh", "sed", "grep", "cat", "mkdir", "dirname", "date", "id", "uname",
                 "tr", "cut", "sort", "head", "tail", "wc", "printf", "env", "ls", "find"):
        found = shutil.which(tool)
        if found:
            (bin_dir / tool).symlink_to(found)
    r = subprocess.run(["bash", str(REPO / "scripts/build-image"), "--check"], cwd=REPO,
                       capture_output=True, text=True, check=False,
                       env={**os.environ, "PATH": str(bin_dir)})
    assert r.returncode == 1, r.stderr
    assert "missing host packages:" in r.stderr and "arch-test" in r.stderr, r.stderr
    assert f"apt-get install {' '.join(packages)}" in r.stderr
