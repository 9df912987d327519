"""The paper's method as a plain numpy program: the yardstick ``scripts/bench`` times edge against.

What an engineer would write from the paper (/work/shared/paper.md §3.2–3.4) with numpy and
nothing of edge: read a JSON Lines recording, parse each SKEL/1 message line by line, and per
body keep a five-sample moving average of each bone's length (a length more than 5 % off the
average is set to the average), estimate untracked joints along the parent's (or the bone's last)
direction at the average length, and run a constant-velocity Kalman filter per joint, vectorised
over the joints; every body is predicted to each tick of a 60 Hz grid and written out as SKEL/1.

    python scripts/paper_numpy.py in.jsonl out.jsonl
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RATE, WINDOW, TOLERANCE, TIMEOUT = 60.0, 5, 0.05, 0.5
Q, R = 3.0, 1e-4  # process noise (m²/s³) and measurement variance (m²)
table = tomllib.loads((ROOT / "edge/core/topologies/kinect_v2.toml").read_text())
NAMES = [row[0] for row in table["joints"]]
INDEX = {n: i for i, n in enumerate(NAMES)}
PARENT = np.array([INDEX.get(row[1], -1) for row in table["joints"]])
CHILD = np.nonzero(PARENT >= 0)[0]  # one bone per joint but the root
J = len(NAMES)


def _depth(j: int) -> int:
    d = 0
    while PARENT[j] >= 0:
        j, d = int(PARENT[j]), d + 1
    return d


# bones in an order where a parent's position is final before its children's
ORDER = sorted(CHILD.tolist(), key=_depth)


class Body:
    """One person: bone-length rings, last bone directions and a Kalman filter per joint."""

    def __init__(self, xyz: np.ndarray) -> None:
        self.ring = np.zeros((J, WINDOW))
        self.count = np.zeros(J, dtype=int)
        self.last_dir = np.zeros((J, 3))
        self.x = xyz.copy()  # position (J,3)
        self.v = np.zeros((J, 3))  # velocity
        self.p = np.stack([np.full(J, R), np.zeros(J), np.full(J, 1.0)])  # P00 P01 P11 (3,J)
        self.t = 0.0
        self.arrival = 0.0

    def correct(self, xyz: np.ndarray, tracked: np.ndarray) -> np.ndarray:
        """§3.2 average fit and §3.3 estimate, one bone at a time from the root outwards."""
        out = xyz.copy()
        for j in ORDER:
            p = PARENT[j]
            n = min(self.count[j], WINDOW)
            mean = self.ring[j, :n].mean() if n else 0.0
            if tracked[j] and tracked[p]:
                d = xyz[j] - xyz[p]
                length = float(np.linalg.norm(d))
                unit = d / length if length > 0 else self.last_dir[j]
                self.last_dir[j] = unit
                if n < WINDOW or abs(length - mean) <= TOLERANCE * mean:
                    self.ring[j, self.count[j] % WINDOW] = length
                    self.count[j] += 1
                    out[j] = out[p] + unit * length
                else:
                    out[j] = out[p] + unit * mean
            elif not tracked[j] and n:
                grand = PARENT[p]
                if grand >= 0 and np.any(self.last_dir[p]):
                    unit = self.last_dir[p]  # a limb follows its parent's direction
                else:
                    unit = self.last_dir[j]
                out[j] = out[p] + unit * mean
        return out

    def predict(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """x = F x, P = F P Fᵀ + Q for a constant-velocity model, dt seconds ahead."""
        p00, p01, p11 = self.p
        q00, q01, q11 = Q * dt**3 / 3, Q * dt**2 / 2, Q * dt
        p = np.stack([p00 + 2 * dt * p01 + dt * dt * p11 + q00, p01 + dt * p11 + q01, p11 + q11])
        return self.x + dt * self.v, p

    def update(self, z: np.ndarray, t: float) -> None:
        """The Kalman update of every joint with measurement z (J,3)."""
        dt = max(t - self.t, 0.0)
        x, p = self.predict(dt)
        v = self.v
        s = p[0] + R  # innovation variance
        k0, k1 = p[0] / s, p[1] / s  # K = P Hᵀ S⁻¹
        y = z - x
        self.x = x + k0[:, None] * y
        self.v = v + k1[:, None] * y
        self.p = np.stack([(1 - k0) * p[0], (1 - k0) * p[1], p[2] - k1 * p[1]])
        self.t = t


def parse(text: str) -> tuple[int, float, list[tuple[str, np.ndarray, np.ndarray]]]:
    lines = text.splitlines()
    head = dict(w.split("=", 1) for w in lines[0].split()[1:])
    bodies: list[tuple[str, np.ndarray, np.ndarray]] = []
    for line in lines[1:]:
        words = line.split()
        if not words:
            continue
        if words[0] == "body":
            if len(words) == 2:
                bodies.append((words[1], np.zeros((J, 3)), np.zeros(J, dtype=bool)))
            continue
        _, xyz, tracked = bodies[-1]
        j = INDEX[words[0]]
        xyz[j] = [float(words[1]), float(words[2]), float(words[3])]
        tracked[j] = words[4] in ("T", "2")
    return int(head["seq"]), float(head["t"]), bodies


def serialize(seq: int, t: float, src: int, bodies: dict[str, np.ndarray]) -> str:
    out = [f"SKEL/1 seq={seq} t={t:.6f} src={src}"]
    for bid, xyz in bodies.items():
        out.append(f"body {bid}")
        out += [f"{n} {x:.4f} {y:.4f} {z:.4f} T" for n, (x, y, z) in zip(NAMES, xyz.tolist(),
                                                                         strict=True)]
    return "\n".join(out) + "\n"


def main() -> None:
    src, dst = sys.argv[1], sys.argv[2]
    records = [json.loads(line) for line in Path(src).read_text().splitlines() if line.strip()]
    people: dict[str, Body] = {}
    out: list[str] = []
    anchor, k, seq, newest = None, 1, 0, 0
    offset = 0.0  # sensor clock - arrival clock, from the newest frame
    for rec in [*records, None]:
        arrival = rec["t"] if rec is not None else float("inf")
        while anchor is not None and anchor + k / RATE <= arrival and people:
            now = anchor + k / RATE
            pose = {}
            for bid, b in list(people.items()):
                if now - b.arrival > TIMEOUT:
                    del people[bid]
                    continue
                pose[bid] = b.predict(now + offset - b.t)[0]
            seq += 1
            out.append(json.dumps({"t": round(now, 6), "topic": "skeleton/corrected/bench",
                                   "payload": serialize(seq, now + offset, newest, pose)}))
            k += 1
        if rec is None:
            break
        newest, t, bodies = parse(rec["payload"])
        offset = t - arrival
        if anchor is None:
            anchor = arrival
        for bid, xyz, tracked in bodies:
            b = people.get(bid)
            if b is None:
                b = people[bid] = Body(xyz)
                b.t = t
            b.update(b.correct(xyz, tracked), t)
            b.arrival = arrival
    Path(dst).write_text("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
