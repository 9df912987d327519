"""The daemon's side of fusion: the fused stream, the calibration topic and the state file.

``Fused`` wraps one ``edge.core.fuse.Fusion`` for the daemon: frames in, the serialized fused
frame out each tick, the calibration published retained on ``edge/calibration`` and kept in
``<state dir>/calibration.json`` (written atomically, read back at start) so that a restart does
not calibrate again. The state directory is ``$EDGE_STATE_DIR``, else systemd's
``$STATE_DIRECTORY`` (``/var/lib/edge``); without either the calibration lives in memory only.
Control requests ``{"cmd": "calibration", "action": "show"|"reset", "sensor": name}`` arrive
through the daemon's ``edge/control`` handler.
"""

from __future__ import annotations

import json
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from edge import atomic, config
from edge.core import frame
from edge.core.fuse import Fusion
from edge.errors import ConfigError

log = logging.getLogger("edge.fusion")

CALIBRATION_TOPIC = "edge/calibration"
STATE_FILE = "calibration.json"
SAVE_EVERY = 10.0  # s: the state file is rewritten at most this often (when it changed)


def state_path() -> Path | None:
    """Where the calibration is kept across restarts (None: nowhere)."""
    folder = os.environ.get("EDGE_STATE_DIR") or os.environ.get("STATE_DIRECTORY", "")
    folder = folder.split(":")[0]  # systemd may list several
    return Path(folder) / STATE_FILE if folder else None


def summary(calibration: dict[str, Any]) -> dict[str, Any]:
    """Per sensor: state, residual (mm), age (s), for edge/status."""
    out: dict[str, Any] = {}
    for name, c in calibration.get("sensors", {}).items():
        res = c.get("residual")
        out[name] = {"state": c.get("state"),
                     "residual_mm": None if res is None else round(1e3 * float(res), 1),
                     "age": c.get("age")}
    return out


class Fused:
    """The fused stream of a running daemon."""

    def __init__(self, cfg: config.Config, now: float, path: Path | None = None) -> None:
        # calibrations solve in a thread of their own (taken up at a fixed instant, so the
        # output is edge clean's): the 60 Hz loop never waits for a refinement
        self.solver = ThreadPoolExecutor(max_workers=1, thread_name_prefix="edge-calibrate")
        self.fusion = Fusion(cfg, runner=self.solver.submit)
        self.path = path
        self.saved_at = now
        self.dirty = False
        self.last_states: dict[str, Any] = {}
        self.warned = False  # the missing reference told
        if path is not None and path.exists():
            try:
                data = json.loads(path.read_text())
                saved = float(data.get("saved_at", time.time()))
                for entry in data.get("sensors", {}).values():
                    if isinstance(entry, dict) and isinstance(entry.get("age"), (int, float)):
                        entry["age"] = float(entry["age"]) + max(time.time() - saved, 0.0)
                self.fusion.restore(data, now)
                log.info("calibration restored from %s", path)
            except (OSError, ValueError, TypeError, AttributeError) as exc:
                log.warning("ignoring calibration state %s: %s", path, exc)

    @property
    def name(self) -> str:
        return self.fusion.cfg.fusion.name

    def configure(self, cfg: config.Config) -> None:
        self.fusion.configure(cfg)

    def push(self, sensor: str, fr: frame.Frame, now: float) -> None:
        fu = self.fusion
        fu.push(sensor, fr, now)
        if not self.warned and len(fu.streams) >= 2 and not fu.active:  # no reference yet
            self.warned = True  # (once: a configured reference may come later)
            log.warning("fusion: the reference sensor %r has not appeared (sensors seen: %s): "
                        "no fused stream until it does; set [fusion] reference to one of them, "
                        "or leave it empty", fu.reference, ", ".join(sorted(fu.streams)))

    def tick(self, now: float) -> frame.Frame | None:
        return self.fusion.tick(now)

    def calibration(self, now: float) -> dict[str, Any]:
        return self.fusion.calibration(now)

    def changed(self, now: float) -> bool:
        """Whether any sensor's calibration state or pose changed since the last call."""
        cal = self.calibration(now)["sensors"]
        states = {n: (c.get("state"), c.get("rotation"), c.get("translation"))
                  for n, c in cal.items()}
        if states != self.last_states:
            self.last_states = states
            self.dirty = True
            return True
        return False

    def save(self, now: float, force: bool = False) -> None:
        """Write the state file (atomically) when the calibration changed, at most every
        ``SAVE_EVERY`` s."""
        if self.path is None or not self.dirty or (not force and now - self.saved_at < SAVE_EVERY):
            return
        data = {**self.calibration(now), "saved_at": round(time.time(), 3)}
        try:
            atomic.write_text(self.path, json.dumps(data, indent=1) + "\n", mode=0o640)
            self.saved_at, self.dirty = now, False
        except OSError as exc:
            log.warning("cannot save the calibration to %s: %s", self.path, exc)
            self.saved_at = now

    def control(self, req: dict[str, Any], now: float) -> dict[str, Any]:
        """``calibration`` control request → reply data (raises ConfigError on a bad one)."""
        action = req.get("action", "show")
        sensor = req.get("sensor") or None
        if sensor is not None and not isinstance(sensor, str):
            raise ConfigError("calibration: 'sensor' must be a sensor name")
        if action == "reset":
            done = self.fusion.reset(sensor)
            self.dirty = True
            self.save(now, force=True)
            log.info("calibration reset: %s", ", ".join(done) or "nothing to reset")
            return {"reset": done, **self.calibration(now)}
        if action != "show":
            raise ConfigError(f"calibration: unknown action {action!r}; expected show or reset")
        data = self.calibration(now)
        if sensor is not None:
            data["sensors"] = {k: v for k, v in data["sensors"].items() if k == sensor}
        return data
