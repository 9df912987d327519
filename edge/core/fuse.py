"""Several sensors, one skeleton per person: calibration, association and fusion (docs/fusion.md).

``Fusion.push(sensor, frame, arrival)`` takes every raw frame of the fused sensors (after the
sensor's own pipeline accepted it); ``tick(now)`` returns the fused stream's frame, 60 Hz, in the
reference sensor's camera space, once two or more sensors have been seen.

* **Time.** Sensors have unrelated clocks. Each sensor's offset (arrival − capture, the smallest
  delay seen, following a slow drift) puts its captures on the receiver's clock; fused frames are
  stamped on the reference sensor's clock (``t + offset − offset_ref``).
* **Calibration.** A non-reference sensor's frames are paired with the reference's frames around
  the same instant (interpolated) and fed to its ``calibrate.Calibration``; it is fused once its
  pose is usable.
* **Association.** Each calibrated body is linked to a fused track (one id per person, the lowest
  free number) by the distance of its torso centre; links are sticky while the sensor keeps its
  body id, and a track lives while any sensor still sees it.
* **Fusion.** For every incoming frame, one fused measurement per track: each sensor's newest
  measurement of each joint, extrapolated to the frame's instant, weighted by its information
  matrix (per-sensor per-joint noise estimated online, 1.5× larger along that sensor's viewing
  ray, more for a stale one), its tracking state and how side-on the body is to that sensor.
  The fused frames feed an ordinary ``SensorPipeline``: the same Kalman bank and estimator as
  every sensor.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import observe, topology
from edge.core.calibrate import Calibration, Runner, mirror_index
from edge.core.fit import solve
from edge.core.frame import Body, Frame, I, N, T
from edge.core.observe import ALONG, Seen, Stream, Track
from edge.core.pipeline import SensorPipeline
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
States = npt.NDArray[np.int8]

VEL_SIGMA = 0.3  # m/s: uncertainty of the velocity a stale measurement is extrapolated with
STALE = 0.15  # s: a sensor's measurement older than this is not fused
MAX_AHEAD = 0.1  # s: longest extrapolation of a measurement
STATE_WEIGHT = {T: 1.0, I: 0.1, N: 1e-4}
_WEIGHT = np.array([STATE_WEIGHT.get(c, 1e-4) for c in range(5)])  # by state code (N I T F E)
_RANK = np.array([2 if c == T else 1 if c == I else 0 for c in range(5)], dtype=np.int8)
FACING_GAIN = 0.2  # per frame: how fast the facing agreement follows
FACING_SWITCH = 0.25  # the agreement beyond which a body's labelling is taken as mirrored
ASSOC = 0.6  # m: a body this close to a track (torso centres) joins it
SPLIT = 0.9  # m: a linked body this far from the track's other sensors leaves it
PAIR_GAP = 0.12  # s: reference frames further apart than this are not interpolated
HISTORY = 1.0  # s of reference frames kept for pairing
MAX_CANDIDATES = 12  # candidate pairings of body ids kept per sensor before its pose is known
CANDIDATE_FRAMES = 300  # co-observations each candidate keeps
CANDIDATE_CHANCE = 20.0  # s: a candidate that has not fitted by then makes room for another
CANDIDATE_FED = 1.0  # s: a candidate given no frame for this long makes room too


class Fusion:
    """The fused stream's state: streams, calibrations, tracks and the fused pipeline."""

    def __init__(self, cfg: config.Config, topo: Topology | None = None,
                 runner: Runner | None = None) -> None:
        self.cfg, self.runner = cfg, runner  # (runner: where calibrations solve; None: at once)
        self.topo = topo or topology.get("kinect_v2")
        self.mirror = mirror_index(self.topo)
        self.geo = observe.Geometry(self.topo)
        self.streams: dict[str, Stream] = {}
        self.reference = cfg.fusion.reference or (cfg.fusion.sensors[0] if cfg.fusion.sensors
                                                  else "")
        self.tracks: dict[int, Track] = {}
        self.ended: list[int] = []
        self.pipe = SensorPipeline(cfg.pipeline, self.topo)
        self.seq = 0
        self.last_fused_t = -math.inf
        self.src = (-1, "")
        self.saved: dict[str, dict[str, object]] = {}  # restored calibrations not yet seen

    # -- configuration -------------------------------------------------------------------
    def wants(self, sensor: str) -> bool:
        fc = self.cfg.fusion
        return fc.enabled and (not fc.sensors or sensor in fc.sensors) and sensor != fc.name

    @property
    def active(self) -> bool:
        """Two or more sensors seen, and the reference among them."""
        return len(self.streams) >= 2 and self.reference in self.streams

    def configure(self, cfg: config.Config) -> None:
        self.cfg = cfg
        self.pipe.configure(cfg.pipeline)

    def _stream(self, sensor: str, now: float) -> Stream:
        s = self.streams.get(sensor)
        if s is None:
            if not self.reference:
                self.reference = sensor  # the first to appear (clean sorts by time, then name)
            calib = None if sensor == self.reference else Calibration(
                self.topo, seed=sum(map(ord, sensor)), runner=self.runner)
            s = self.streams[sensor] = Stream(sensor, calib)
            if calib is not None and sensor in self.saved:
                with contextlib.suppress(ValueError):  # a bad saved pose: calibrate again
                    calib.restore(self.saved.pop(sensor), now)
        return s

    # -- input ---------------------------------------------------------------------------
    def push(self, sensor: str, fr: Frame, arrival: float) -> None:
        """One raw frame of ``sensor`` that its own pipeline accepted."""
        if not self.wants(sensor) or fr.topology != self.topo.name:
            return
        s = self._stream(sensor, arrival)
        if s.last_t is not None and (fr.t <= s.last_t and abs(fr.t - s.last_t) < 2.0):
            return  # stale or duplicate (a clock jump beyond 2 s starts again)
        if s.last_t is not None and abs(fr.t - s.last_t) >= 2.0:
            s.offset, s.bodies = None, {}
        s.last_t, s.last_seq, s.arrived = fr.t, fr.seq, arrival
        if s.calib is not None:
            s.calib.collect(arrival)  # a solve whose instant has come
        delay = arrival - fr.t
        if s.offset is None or delay < s.offset:
            s.offset = delay
        else:
            s.offset += 0.002 * (delay - s.offset)
        rx = fr.t + s.offset  # capture, on the receiver clock
        if len(self.streams) < 2:
            return  # one sensor: nothing to fuse or calibrate against (yet)
        bodies = {b.id: (b.xyz, b.state) for b in fr.bodies
                  if b.xyz is not None and b.state is not None}
        for b in fr.bodies:
            if b.lost:
                s.bodies.pop(b.id, None)
        ref = self.streams.get(self.reference)
        t_ref = rx - (ref.offset if ref is not None and ref.offset is not None else 0.0)
        lag = s.calib.lag if s.calib is not None and s.calib.usable else 0.0
        self._observe(s, bodies, t_ref + lag, arrival)
        self._calibrate(s, rx, bodies, arrival)
        if not self.active:
            return
        self._associate(s, arrival)
        t_out = max(t_ref, self.last_fused_t + 1e-4)
        fused = self._frame(t_out)
        if fused is not None:
            self.src = (fr.seq, sensor)
            self.last_fused_t = t_out
            self.pipe.push(fused, arrival)

    def _observe(self, s: Stream, bodies: dict[str, tuple[Array, States]], t: float,
                 arrival: float) -> None:
        """Update what ``s`` sees of each body: noise, visibility, reference-space position,
        for all the frame's bodies at once."""
        pose = None if s.calib is None else (s.calib.pose if s.calib.usable else None)
        for bid in [b for b in s.bodies if b not in bodies]:
            if arrival - s.bodies[bid].arrived > self.cfg.pipeline.timeout:
                del s.bodies[bid]
        if not bodies:
            return
        ids = list(bodies)
        to_ref = None if pose is None and s.calib is not None else (
            np.copy if pose is None else pose.apply)
        seen = observe.see(self.geo, [s.bodies.get(bid) for bid in ids],
                           np.array([bodies[bid][0] for bid in ids]),
                           np.array([bodies[bid][1] for bid in ids]), t, arrival,
                           self.cfg.pipeline.noise_tracked ** 2, to_ref)
        s.bodies.update(zip(ids, seen, strict=True))

    # -- calibration ---------------------------------------------------------------------
    def _calibrate(self, s: Stream, rx: float, bodies: dict[str, tuple[Array, States]],
                   now: float) -> None:
        ref = self.streams.get(self.reference)
        if s.calib is None:  # the reference: keep its history, pair what waited for it
            s.history.append((rx, bodies))
            while s.history and s.history[0][0] < rx - HISTORY:
                s.history.popleft()
            for other in self.streams.values():
                while other.pending and other.pending[0][0] <= rx:
                    t0, b0 = other.pending.popleft()
                    self._pair(other, t0, b0, now)
            return
        if ref is None or not bodies:
            return
        moving = {bid: (x, st, observe.velocity(s.bodies.get(bid))) for bid, (x, st) in
                  bodies.items()}
        if ref.history and ref.history[-1][0] >= rx:
            self._pair(s, rx, moving, now)
        else:
            s.pending.append((rx, moving))
            while s.pending and s.pending[0][0] < rx - HISTORY:
                s.pending.popleft()

    def _pair(self, s: Stream, rx: float, bodies: dict[str, tuple[Array, States, Array | None]],
              now: float) -> None:
        ref = self.streams[self.reference]
        hist = ref.history
        k = next((i for i in range(len(hist)) if hist[i][0] >= rx), None)
        if k is None or k == 0 or s.calib is None:
            return
        (t0, b0), (t1, b1) = hist[k - 1], hist[k]
        if t1 - t0 > PAIR_GAP:
            return
        w = (rx - t0) / max(t1 - t0, 1e-9)
        refs: dict[str, tuple[Array, npt.NDArray[np.bool_]]] = {}
        for bid, (x0, s0) in b0.items():
            if bid in b1:
                x1, s1 = b1[bid]
                refs[bid] = ((1 - w) * x0 + w * x1, (s0 == T) & (s1 == T))
        calib = s.calib
        pairs: list[tuple[str, str]] = []
        if len(refs) == 1 and len(bodies) == 1:
            pairs = [(next(iter(refs)), next(iter(bodies)))]
        elif calib.usable and calib.pose is not None and refs and bodies:
            used: set[str] = set()
            centres = {rid: self.geo.centre(xr, (mr * T).astype(np.int8))
                       for rid, (xr, mr) in refs.items()}
            for bid, (x, st, _v) in bodies.items():
                c = self.geo.centre(calib.pose.apply(x), st)
                best = min(((observe.norm(c - cr), rid) for rid, cr in centres.items()
                            if rid not in used), default=(math.inf, ""))
                if best[0] < ASSOC:
                    used.add(best[1])
                    pairs.append((best[1], bid))
        elif refs and bodies:
            self._candidates(s, refs, bodies, now)
            return
        for rid, bid in pairs:
            xr, mr = refs[rid]
            xo, so, vo = bodies[bid]
            calib.add(xr, mr, xo, so == T, now, vo)

    def _candidates(self, s: Stream, refs: dict[str, tuple[Array, npt.NDArray[np.bool_]]],
                    bodies: dict[str, tuple[Array, States, Array | None]], now: float) -> None:
        """Several people and no pose yet: a pairing of a reference body with one of this
        sensor's is a candidate; a wrong pairing (two people moving differently) never fits,
        the first that does becomes the sensor's calibration. At most ``MAX_CANDIDATES`` are
        kept: the pairings whose bones are most alike in length (a person's own, whatever the
        viewpoint) take the free places first, and a candidate gives its place up only once it
        is no longer fed or has had ``CANDIDATE_CHANCE`` s to fit, so the kept ones gather the
        frames they need (with four people or more there are more pairings than places)."""
        pairs = [(rid, bid) for rid in refs for bid in bodies]
        if len(pairs) > MAX_CANDIDATES:
            pairs = observe.alike(self.topo, pairs, refs,
                                  {bid: (x, st == T) for bid, (x, st, _v) in bodies.items()})
        for key in pairs:
            cand = s.candidates.get(key)
            if cand is None:
                if len(s.candidates) >= MAX_CANDIDATES:
                    done = [k for k, c in s.candidates.items()
                            if now - c.last_added > CANDIDATE_FED
                            or now - c.first_added > CANDIDATE_CHANCE]
                    if not done:
                        continue
                    del s.candidates[min(done, key=lambda k: s.candidates[k].last_added)]
                cand = s.candidates[key] = Calibration(  # taken up at once: the first to fit
                    self.topo, sum(map(ord, s.name)), CANDIDATE_FRAMES, apply_after=0.0)  # wins
            xr, mr = refs[key[0]]
            xo, so, vo = bodies[key[1]]
            cand.add(xr, mr, xo, so == T, now, vo)
            if cand.usable and s.calib is not None:
                s.calib.absorb(cand)
                s.candidates.clear()
                return

    # -- association ---------------------------------------------------------------------
    def _usable(self, s: Stream) -> bool:
        return s.calib is None or s.calib.usable

    def _associate(self, s: Stream, now: float) -> None:
        timeout = self.cfg.pipeline.timeout
        for tid, tr in list(self.tracks.items()):  # drop links to bodies gone or unusable
            for name, bid in list(tr.links.items()):
                st = self.streams.get(name)
                if st is None or bid not in st.bodies or not self._usable(st) or (
                        now - st.bodies[bid].arrived > timeout):
                    del tr.links[name]
            if not tr.links:
                del self.tracks[tid]
                self.ended.append(tid)
        if not self._usable(s):
            return
        linked: dict[str, int] = {bid: tid for tid, tr in self.tracks.items()
                  for n, bid in tr.links.items() if n == s.name}
        for bid, seen in s.bodies.items():
            if seen.centre is None or seen.arrived != now:
                continue
            c = seen.centre
            had = linked.get(bid)
            if had is not None:
                others = self._others_centre(self.tracks[had], s.name)
                if others is None or observe.norm(c - others) < SPLIT:
                    continue
                del self.tracks[had].links[s.name]
            best, best_d = None, ASSOC
            for tid2, tr in self.tracks.items():
                if s.name in tr.links or tr.centre is None:
                    continue
                d = observe.norm(c - tr.centre)
                if d < best_d:
                    best, best_d = tid2, d
            if best is None:
                if len(self.tracks) >= self.cfg.pipeline.max_bodies:
                    continue
                best = next(i for i in range(1, len(self.tracks) + 2)
                            if i not in self.tracks and i not in self.ended)
                self.tracks[best] = Track(centre=c)
            self.tracks[best].links[s.name] = bid
        for tr in self.tracks.values():
            bid2 = tr.links.get(s.name)
            seen2 = s.bodies.get(bid2) if bid2 is not None else None
            if seen2 is None or seen2.xyz is None:
                continue
            # this sensor's labels against the track's (positions), then the track's own
            # labels against everyone's feet: flipped when they say the track is mirrored
            was = tr.swap.get(s.name)
            if tr.xyz is not None:
                tr.swap[s.name] = self.geo.swapped(seen2, tr.xyz, bool(was))
                if (was is not None and tr.swap[s.name] != was and seen2.prev is not None
                        and tr.turned(s.name, now, float(self.geo.frontal(
                            seen2.raw[None], seen2.state[None])[0]))):  # the body turned
                    tr.xyz = tr.xyz[self.mirror]
                    tr.swap = {n: not v for n, v in tr.swap.items()}
            swap = tr.swap.setdefault(s.name, False)
            if seen2.feet > 0:
                evidence = -seen2.agree if swap else seen2.agree
                tr.facing += FACING_GAIN * seen2.feet * (evidence - tr.facing)
                if tr.facing < -FACING_SWITCH:
                    tr.swap = {n: not v for n, v in tr.swap.items()}
                    tr.facing = -tr.facing
                    if tr.xyz is not None:
                        tr.xyz = tr.xyz[self.mirror]

    def _others_centre(self, tr: Track, skip: str) -> Array | None:
        cs = [b.centre for n, bid in tr.links.items() if n != skip
              for b in [self.streams[n].bodies.get(bid)] if b is not None and b.centre is not None]
        if len(cs) <= 1:  # (the usual: one other sensor; the mean of one is itself)
            return cs[0] if cs else None
        mean: Array = np.add.reduce(np.array(cs)) / len(cs)
        return mean

    # -- fusion --------------------------------------------------------------------------
    def _frame(self, t: float) -> Frame | None:
        tids: list[int] = []
        parts: list[list[tuple[Stream, Seen, bool]]] = []
        for tid, tr in sorted(self.tracks.items()):
            mine = [(self.streams[n], seen, tr.swap.get(n, False))
                    for n, bid in sorted(tr.links.items())
                    for seen in [self.streams[n].bodies.get(bid)]
                    if seen is not None and seen.xyz is not None and t - seen.t <= STALE
                    and not self.streams[n].suspect]
            if mine:
                tids.append(tid)
                parts.append(mine)
        bodies: list[Body] = []
        if tids:
            xyz, state = self._combine(parts, t)
            for k, tid in enumerate(tids):
                tr = self.tracks[tid]
                tr.centre = self.geo.centre(xyz[k], state[k])
                tr.xyz = xyz[k]
                bodies.append(Body(str(tid), xyz[k], state[k]))
        room = max(self.cfg.pipeline.max_bodies - len(bodies), 0)
        bodies += [Body(str(tid)) for tid in self.ended[:room]]
        self.ended = self.ended[room:]
        if not bodies:
            return None
        self.seq += 1
        return Frame(self.seq, t, tuple(bodies))

    def _combine(self, parts: list[list[tuple[Stream, Seen, bool]]], t: float
                 ) -> tuple[Array, npt.NDArray[np.int8]]:
        """Information-weighted mean of each joint over the sensors at time ``t``, for K
        tracks at once (``parts[k]``: what each sensor saw of track k): positions (K,J,3)
        and states (K,J). Every sensor's measurement of every track is weighed in one pass;
        each track's information is then summed over its sensors in their order."""
        flat = [p for mine in parts for p in mine]
        J = self.topo.n_joints
        dt = np.array([min(max(t - seen.t, 0.0), MAX_AHEAD) for _s, seen, _w in flat])
        xyz = np.array([seen.xyz for _s, seen, _w in flat])  # (P,J,3)
        vel = np.array([seen.v for _s, seen, _w in flat])
        x = xyz + vel * dt[:, None, None]
        perm = np.array([self.mirror if swap else np.arange(J) for _s, _seen, swap in flat])
        rows = np.arange(len(flat))[:, None]
        x = x[rows, perm]
        var = np.array([seen.var for _s, seen, _w in flat])[rows, perm]  # (P,J)
        side = np.array([seen.side for _s, seen, _w in flat])[rows, perm]
        st = np.array([seen.state for _s, seen, _w in flat])[rows, perm]
        origin = np.array([np.zeros(3) if s.calib is None or s.calib.pose is None
                           else s.calib.pose.translation for s, _seen, _w in flat])
        ray = x - origin[:, None, :]
        ray /= np.maximum(np.linalg.norm(ray, axis=-1, keepdims=True), 1e-9)
        stale = ((VEL_SIGMA * dt) ** 2)[:, None]
        base = var + stale
        a = ALONG * ALONG - 1.0
        va = var * a
        k = va / (base + va)
        w = _WEIGHT[st] * side
        eye = np.eye(3)
        m = (eye - k[..., None, None] * (ray[..., :, None] * ray[..., None, :])) * (
            w / base)[..., None, None]  # (P,J,3,3)
        mx = np.einsum("pjik,pjk->pji", m, x)
        rank = _RANK[st]
        K, n = len(parts), len(parts[0])
        if all(len(mine) == n for mine in parts):  # (the usual: every track seen alike)
            m, mx = m.reshape(K, n, J, 3, 3), mx.reshape(K, n, J, 3)
            info, vec = m[:, 0] + 0.0, mx[:, 0] + 0.0  # (+ 0.0: the sums start at +0.0)
            for q in range(1, n):  # in each track's sensor order
                info += m[:, q]
                vec += mx[:, q]
            best = rank.reshape(K, n, J).max(axis=1)
        else:
            info, vec = np.zeros((K, J, 3, 3)), np.zeros((K, J, 3))
            best = np.zeros((K, J), dtype=np.int8)
            i = 0
            for kk, mine in enumerate(parts):
                for _ in mine:
                    info[kk] += m[i]
                    vec[kk] += mx[i]
                    np.maximum(best[kk], rank[i], out=best[kk])
                    i += 1
        out: Array = solve(info + 1e-12 * eye, vec)
        state = np.where(best == 2, T, np.where(best == 1, I, N)).astype(np.int8)
        return out, state

    # -- output --------------------------------------------------------------------------
    def tick(self, now: float) -> Frame | None:
        """The fused frame for receiver time ``now`` (None: nothing to send)."""
        if not self.active:
            return None
        out = self.pipe.tick(now)
        if out is None:
            return None
        extra = {"src": str(self.src[0]), "from": self.src[1],
                 "sensors": ",".join(self.contributing(now))}
        if out.topology != "kinect_v2":
            extra["topo"] = out.topology
        return Frame(out.seq, out.t, out.bodies, extra)

    def contributing(self, now: float) -> list[str]:
        """The sensors fused now: the reference and every calibrated one, heard from lately."""
        timeout = self.cfg.pipeline.timeout
        return sorted(n for n, s in self.streams.items()
                      if self._usable(s) and now - s.arrived <= max(timeout, 1.0))

    # -- calibration state ---------------------------------------------------------------
    def calibration(self, now: float) -> dict[str, object]:
        """Every sensor's calibration, for edge/status, edge/calibration and the state file."""
        sensors: dict[str, object] = {}
        for name, s in sorted(self.streams.items()):
            if s.calib is None:
                sensors[name] = {"state": "reference", "residual": 0.0, "age": None,
                                 "rotation": np.eye(3).tolist(), "translation": [0.0] * 3}
            else:
                sensors[name] = s.calib.export(now)
        for name, data in self.saved.items():
            sensors.setdefault(name, {**data, "state": "saved"})
        return {"reference": self.reference, "name": self.cfg.fusion.name, "sensors": sensors}

    def restore(self, data: dict[str, object], now: float) -> None:
        """Take back saved calibrations (``calibration()``'s output) for the same reference."""
        if not isinstance(data, dict):
            return
        ref, sensors = data.get("reference"), data.get("sensors")
        if not isinstance(ref, str) or not isinstance(sensors, dict):
            return
        if self.reference and ref != self.reference:
            return  # calibrated against another reference: start again
        self.reference = self.reference or ref
        for name, entry in sensors.items():
            if name == self.reference or not isinstance(entry, dict) or "rotation" not in entry:
                continue
            s = self.streams.get(name)
            if s is not None and s.calib is not None:
                try:
                    s.calib.restore(entry, now)
                except ValueError:
                    continue
            else:
                self.saved[name] = entry

    def reset(self, sensor: str | None = None) -> list[str]:
        """Forget the calibration of ``sensor`` (all when None); returns the sensors reset."""
        done = []
        for name in ([sensor] if sensor else list(self.streams) + list(self.saved)):
            self.saved.pop(name, None)
            s = self.streams.get(name)
            if s is not None and s.calib is not None:
                s.calib = Calibration(self.topo, seed=sum(map(ord, name)), runner=self.runner)
                s.pending.clear()
                for seen in s.bodies.values():  # placed by the forgotten pose: not any more
                    seen.xyz = seen.centre = None
            done.append(name)
        return sorted(set(done) - {self.reference})


class FusedOutput:
    """The fused stream as a ``clean.SensorFilter``: frames go in through ``Fusion.push``."""

    def __init__(self, fusion: Fusion) -> None:
        self.fusion = fusion

    def push(self, frame: Frame, arrival: float) -> str | None:  # noqa: ARG002 - the protocol
        return None

    def tick(self, now: float) -> Frame | None:
        return self.fusion.tick(now)
