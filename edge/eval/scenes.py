"""Simulated scenes to files, for other tools and tests: ``edge eval --write-scenes DIR``.

Each scene is a directory ``DIR/<slug>/`` holding

* ``scene.jsonl`` — the raw recording (JSONL records at arrival times, SKEL/1 payloads), ready
  for ``edge clean scene.jsonl out.jsonl --rate 60``;
* ``truth.npz`` — the truth on the receiver clock (the records' ``t``): ``t`` (T,) and ``xyz``
  (T, 25, 3) m on the mocap's fine grid (interpolate linearly for any display time), ``tc`` (C,)
  the capture instants, ``capture`` (C, 25, 3) the exact truth at them, ``state`` (C, 25) what
  the sensor reported, ``sensor_t`` (C,) the captures on the sensor's clock, ``sent`` and
  ``arrival`` (the link), ``flag_<name>`` (C, 25) which effect hit which joint; multi-sensor
  scenes hold the keys of ``edge.eval.multi.MultiScene.arrays``;
* ``scene.json`` — what the scene is: its setting (every parameter), the joint names, and for
  multi-sensor scenes the sensors, the people and the true extrinsics.

Files are written atomically (``edge.atomic``, ``recording.atomic_writer``).
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from edge import atomic
from edge.core import recording, topology
from edge.core.recording import Record
from edge.eval import family, multi


def slug(name: str) -> str:
    """A directory name for a setting name."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "scene"


def _jsonable(obj: Any) -> Any:
    """Dataclasses, paths (their names), tuples, dicts and numpy values as plain JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [_jsonable(x) for x in obj]
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    return obj.name if isinstance(obj, Path) else obj


def write(dst: Path, records: list[Record], arrays: dict[str, np.ndarray],
          meta: dict[str, Any]) -> Path:
    """Write one scene directory (see the module docstring); returns it."""
    dst.mkdir(parents=True, exist_ok=True)
    with recording.atomic_writer(dst / "scene.jsonl") as w:
        w.write_all(records)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    atomic.write_bytes(dst / "truth.npz", buf.getvalue())
    meta = {"joints": list(topology.get("kinect_v2").joints), **meta}
    atomic.write_text(dst / "scene.json", json.dumps(_jsonable(meta), indent=1) + "\n")
    return dst


def single_arrays(scene: family.Scene) -> dict[str, np.ndarray]:
    """The truth arrays of a single-sensor scene."""
    tr = scene.truth
    out: dict[str, np.ndarray] = {
        "t": tr.t, "xyz": tr.xyz, "tc": tr.tc, "capture": scene.capture, "state": tr.state,
        "sensor_t": scene.sensor_t, "sent": scene.sent, "arrival": scene.arrival,
        "raw": scene.raw,
    }
    out.update({f"flag_{k}": v for k, v in scene.flags.items()})
    return out


def write_single(dst: Path, setting: family.Setting) -> Path:
    """Simulate one setting of the family and write it."""
    scene = family.make(setting)
    meta = {"kind": "single", "name": setting.name, "setting": setting,
            "topics": [scene.records[0].topic] if scene.records else [], "body": "1"}
    return write(dst, scene.records, single_arrays(scene), meta)


def write_multi(dst: Path, setting: multi.MultiSetting) -> Path:
    """Simulate one multi-sensor scene and write it."""
    scene = multi.make(setting)
    return write(dst, scene.records, scene.arrays(), scene.meta())


def write_all(root: Path, quick: bool = False, data: Path | None = None) -> list[Path]:
    """Every setting of the family under ``root/single`` and every multi-sensor scene under
    ``root/multi``."""
    out = [write_single(root / "single" / slug(s.name), s) for s in family.family(quick, data)]
    out += [write_multi(root / "multi" / slug(s.name), s) for s in multi.settings(quick)]
    return out
