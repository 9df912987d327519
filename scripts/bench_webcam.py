"""The webcam sensor, measured on this machine (scripts/bench-webcam; docs/sensors.md).

1. Cost per frame of each stage on the astronaut video (tests/sensor_video.py): decode
   (OpenCV), MediaPipe Pose, the Kinect mapping and placement, SKEL/1 serialisation.
2. Live: ``edge sensor webcam``'s loop playing the video in real time to an amqtt broker on
   loopback: frames published per second and the capture → publish delay, and capture →
   arrival at a subscriber on the same machine (the same clock).
3. Steadiness beside a real Kinect v2: per-bone length spread (sd) and the jitter of the
   upper-body joints (RMS of the second difference per frame, per axis), on the webcam video
   (a smooth synthetic sway: its true second difference is < 1 mm) and on the bundled Kinect v2
   recording Ges01_wavehand (a person standing, waving one hand; the torso joints compared).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import paho.mqtt.client as paho

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import sensor_video

from edge import config, importers, mqtt, supervise, users
from edge.core import frame, landmarks, topology
from edge.sensors import webcam

K = topology.get("kinect_v2").index
BONES = [("ShoulderLeft", "ShoulderRight"), ("ShoulderLeft", "ElbowLeft"),
         ("ShoulderRight", "ElbowRight"), ("ElbowRight", "WristRight"), ("Neck", "Head"),
         ("SpineShoulder", "SpineBase")]
STEADY = ["Head", "SpineShoulder", "ShoulderLeft", "ShoulderRight"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stages(video: Path) -> dict[str, float]:
    """Median ms per frame of each stage, over the whole video."""
    import cv2

    est = webcam.Estimator()
    cap = cv2.VideoCapture(str(video))
    cost: dict[str, list[float]] = {"decode": [], "mediapipe": [], "map+place": [],
                                    "serialize": []}
    tracker = webcam.Tracker()
    seq = 0
    while True:
        t0 = time.perf_counter()
        ok, img = cap.read()
        t1 = time.perf_counter()
        if not ok:
            break
        found = est.landmarks(img)
        t2 = time.perf_counter()
        body = None
        if found is not None:
            body = landmarks.to_kinect(est.mapping, *found, img.shape[1], img.shape[0], est.fov)
        t3 = time.perf_counter()
        seq += 1
        frame.serialize(frame.Frame(seq, t0, tracker.bodies(body)))
        t4 = time.perf_counter()
        for k, a, b in (("decode", t0, t1), ("mediapipe", t1, t2), ("map+place", t2, t3),
                        ("serialize", t3, t4)):
            cost[k].append((b - a) * 1000)
    est.close()
    cap.release()
    return {k: float(np.median(v)) for k, v in cost.items()}


def live(video: Path, work: Path) -> dict[str, float]:
    """Play the video in real time to a loopback amqtt broker; fps and delays."""
    port = free_port()
    cfg_path = work / "edge.toml"
    users.add(work / "users", "bench", "sensor", "bench", "pw-bench")
    users.add(work / "users", "edge", "daemon", "", "pw-daemon")  # may read raw frames
    cfg_path.write_text(f'[http]\nenabled = false\n[broker]\nusers_file = "{work / "users"}"\n')
    broker = subprocess.Popen([sys.executable, "-m", "edge", "--config", str(cfg_path), "broker",
                               "--host", "127.0.0.1", "--port", str(port), "--ws-port", "0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not supervise.wait_port("127.0.0.1", port, 20.0):
            raise RuntimeError("broker did not start")
        cm = config.Mqtt(host="127.0.0.1", port=port, username="bench", password="pw-bench")
        arrivals: list[float] = []
        sub = mqtt.client(config.Mqtt(host="127.0.0.1", port=port, username="edge",
                                      password="pw-daemon"), "bench-sub")
        ready = threading.Event()
        sub.on_connect = lambda *_a: ready.set()

        def on_message(_c: paho.Client, _u: object, msg: paho.MQTTMessage) -> None:
            arrivals.append(time.monotonic() - frame.parse(msg.payload).t)

        sub.on_message = on_message
        sub.connect("127.0.0.1", port)
        sub.loop_start()
        ready.wait(10)
        sub.subscribe("skeleton/raw/bench")
        time.sleep(0.3)
        stats = webcam.run(cm, "skeleton/raw/bench", video=str(video))
        time.sleep(0.5)
        sub.loop_stop()
        sub.disconnect()
    finally:
        broker.terminate()
        broker.wait(10)
    arr = np.array(arrivals) * 1000
    return {"fps": stats.rate(), "sent": stats.sent,
            "pub_p50": stats.delay_ms(0.5), "pub_p95": stats.delay_ms(0.95),
            "arr_p50": float(np.median(arr)), "arr_p95": float(np.quantile(arr, 0.95))}


def steadiness(xyz: np.ndarray) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Bone length sd (mm) per bone; second-difference RMS (mm, x y z) per steady joint."""
    bones = {f"{a}–{b}": float(np.linalg.norm(xyz[:, K[a]] - xyz[:, K[b]], axis=1).std() * 1000)
             for a, b in BONES}
    jitter = {}
    for n in STEADY:
        p = xyz[:, K[n]]
        acc = p[2:] - 2 * p[1:-1] + p[:-2]
        jitter[n] = np.sqrt((acc ** 2).mean(axis=0)) * 1000
    return bones, jitter


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the test video")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        video = sensor_video.write(work / "astronaut.avi", seconds=args.seconds)
        cost = stages(video)
        print(f"per frame, median ms ({sensor_video.WIDTH}×{sensor_video.HEIGHT}):")
        for k, v in cost.items():
            print(f"  {k:10s} {v:7.2f}")
        print(f"  {'total':10s} {sum(cost.values()):7.2f}  → at most "
              f"{1000 / sum(cost.values()):.1f} fps on one core")
        r = live(video, work)
        print(f"live, {args.seconds:g} s video at 30 fps in real time to amqtt on loopback:")
        print(f"  published {r['sent']:.0f} frames at {r['fps']:.1f} fps")
        print(f"  capture → publish  p50 {r['pub_p50']:.1f} ms  p95 {r['pub_p95']:.1f} ms")
        print(f"  capture → arrival  p50 {r['arr_p50']:.1f} ms  p95 {r['arr_p95']:.1f} ms")
        est = webcam.Estimator()
        bodies = [b for _, b in webcam.frames(webcam.capture(video=str(video), realtime=False),
                                               est)]
        est.close()
        cam = np.stack([b[0].xyz for b in bodies if b and b[0].xyz is not None])
    laban = Path(__file__).resolve().parent.parent / "tests" / "data" / "Ges01_wavehand.csv"
    kin = np.stack([frame.parse(r.payload).bodies[0].xyz for r in importers.laban(laban)])
    (cb, cj), (kb, kj) = steadiness(cam), steadiness(kin)
    print("bone length sd, mm:            webcam   Kinect v2   ratio")
    for k in cb:
        print(f"  {k:28s} {cb[k]:7.1f} {kb[k]:9.1f} {cb[k] / max(kb[k], 1e-9):8.1f}×")
    print("jitter (2nd difference RMS), mm   webcam x y z        Kinect v2 x y z")
    for n in STEADY:
        print(f"  {n:14s} {np.array2string(cj[n], precision=1):>22s} "
              f"{np.array2string(kj[n], precision=1):>22s}")


if __name__ == "__main__":
    main()
