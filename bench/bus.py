"""Bus and recorder micro-benchmarks (issue 2). Prints one JSON object.

- rgbd720_codec_ms: encode + decode of a 1280x720 RgbdFrame, raw color and uint16 depth
- rgbd720_jpeg_ms: the same with JPEG color (encode and decode of the JPEG included)
- rgbd720_fps: frames/s from one process to another on loopback with none lost
- recorder_drops / recorder_cpu: a `handover record` process over `--duration` seconds of
  30 FPS 720p RgbdFrame plus 1 kHz RobotState (messages lost, cores it used);
  recorder_drops_rgbd / recorder_drops_state split the loss by stream

Every process uses common.bus.local_config (shared memory for large payloads); `--no-shm` turns
shared memory off, which is the path frames take to a peer on another machine.

Usage: python bench/bus.py [--duration 60] [--quick] [--no-shm]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import codec  # noqa: E402
from common import messages as m  # noqa: E402
from common.bus import Bus, local_config  # noqa: E402


def frame(jpeg: bool, seq: int = 0) -> m.RgbdFrame:
    rng = np.random.default_rng(seq)
    h, w = 720, 1280
    color = np.zeros((h, w, 3), np.uint8)
    color[:] = rng.integers(0, 255, (1, w, 3), dtype=np.uint8)  # structured, JPEG-friendly
    if jpeg:
        import cv2

        _, buf = cv2.imencode(".jpg", color, [cv2.IMWRITE_JPEG_QUALITY, 90])
        img = m.Image(encoding="jpeg", width=w, height=h, data=buf.reshape(-1))
    else:
        img = m.Image(encoding="rgb8", width=w, height=h, data=color)
    return m.RgbdFrame(
        header=m.Header(stamp_ns=time.time_ns(), seq=seq, frame_id="camera"), color=img,
        depth=rng.integers(400, 3000, (h, w), dtype=np.uint16),
        intrinsics=m.Intrinsics(width=w, height=h, fx=900.0, fy=900.0, cx=640.0, cy=360.0),
        camera_pose=m.Pose(position=(1.2, 0.0, 0.6)))


def codec_ms(jpeg: bool, n: int = 30) -> float:
    import cv2

    color = frame(False).color.data
    msg = frame(False)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        if jpeg:
            _, buf = cv2.imencode(".jpg", color, [cv2.IMWRITE_JPEG_QUALITY, 90])
            msg = msg.model_copy(update={"color": m.Image(encoding="jpeg", width=1280, height=720,
                                                          data=buf.reshape(-1))})
        out = codec.decode(codec.encode(msg), m.RgbdFrame)
        if jpeg:
            cv2.imdecode(out.color.data, cv2.IMREAD_COLOR)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


SENDER = """
import sys, time
sys.path.insert(0, sys.argv[3])
from bench.bus import frame
from common.bus import Bus
from common import messages as m
bus = Bus.open(sys.argv[1], "bench")
pub = bus.publisher(sys.argv[2], m.RgbdFrame, express=False)
msg = frame(False)
time.sleep(1.5)
n = int(sys.argv[4]); period = float(sys.argv[5])
t0 = time.perf_counter()
for i in range(n):
    pub.put(msg.model_copy(update={"header": m.Header(stamp_ns=time.time_ns(), seq=i)}))
    if period:
        nxt = t0 + (i + 1) * period
        d = nxt - time.perf_counter()
        if d > 0: time.sleep(d)
time.sleep(1.0)
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_fps(conf_path: str, n: int = 300) -> tuple[float, int]:
    """Publish n frames as fast as they go; fps = received / span, drops = n - received."""
    bus = Bus.open(conf_path, "bench")
    stamps: list[float] = []
    sub = bus.subscribe("camera/rgbd", m.RgbdFrame, queue=10_000,
                        on_message=lambda msg: stamps.append(time.perf_counter()))
    p = subprocess.Popen([sys.executable, "-c", SENDER, conf_path, "camera/rgbd", str(ROOT), str(n), "0"])
    p.wait(timeout=300)
    time.sleep(0.5)
    bus.close()
    got = sub.received
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else float("inf")
    return (got - 1) / span, n - got


STATE_SENDER = """
import sys, time, numpy as np
from common.bus import Bus
from common import messages as m
bus = Bus.open(sys.argv[1], "bench")
pub = bus.publisher("robot/state", m.RobotState)
time.sleep(1.5)
n = int(sys.argv[2]); t0 = time.perf_counter()
for i in range(n):
    pub.put(m.RobotState(header=m.Header(stamp_ns=time.time_ns(), seq=i), q=np.zeros(7), dq=np.zeros(7),
                         gripper_width=0.08, ee_pose=m.Pose(position=(0.3, 0, 0.5))))
    d = t0 + (i + 1) * 1e-3 - time.perf_counter()
    if d > 0: time.sleep(d)
time.sleep(1.0)
"""


def recorder(conf_path: str, duration: float) -> tuple[dict[str, int], float]:
    """Messages lost per stream (camera/rgbd, robot/state) and the recorder's cores."""
    from common.recording import inspect

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        rec = subprocess.Popen([sys.executable, "-m", "common.cli", "record", "-o", str(out), "--cell", "bench",
                                "--zenoh-config", conf_path], cwd=ROOT, stderr=subprocess.DEVNULL)
        time.sleep(1.0)
        n_rgbd, n_state = int(duration * 30), int(duration * 1000)
        s1 = subprocess.Popen([sys.executable, "-c", SENDER, conf_path, "camera/rgbd", str(ROOT),
                               str(n_rgbd), str(1 / 30)], cwd=ROOT)
        s2 = subprocess.Popen([sys.executable, "-c", STATE_SENDER, conf_path, str(n_state)], cwd=ROOT)
        t0 = time.monotonic()
        cpu0 = _cpu(rec.pid)
        s1.wait()
        s2.wait()
        cpu = (_cpu(rec.pid) - cpu0) / (time.monotonic() - t0)
        time.sleep(1.0)
        rec.send_signal(2)
        rec.wait(timeout=60)
        ins = inspect(out)
        got = {s: sum(c.count for k, c in ins.channels.items() if k.endswith(s))
               for s in ("camera/rgbd", "robot/state")}
        return {"camera/rgbd": n_rgbd - got["camera/rgbd"], "robot/state": n_state - got["robot/state"]}, cpu


def _cpu(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="recorder test length in seconds")
    ap.add_argument("--quick", action="store_true", help="10 s recorder test, fewer frames")
    ap.add_argument("--no-shm", action="store_true", help="shared memory off (frames over loopback TCP)")
    args = ap.parse_args()
    duration = 10.0 if args.quick else args.duration
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "z.json5"
        conf.write_text(json.dumps(local_config(_port(), shm=not args.no_shm)))
        fps, fps_drops = loopback_fps(str(conf), 150 if args.quick else 300)
        drops, cpu = recorder(str(conf), duration)
    print(json.dumps({
        "rgbd720_codec_ms": round(codec_ms(False), 2),
        "rgbd720_jpeg_ms": round(codec_ms(True), 2),
        "rgbd720_fps": round(fps, 1),
        "rgbd720_fps_drops": fps_drops,
        "recorder_drops": sum(drops.values()),
        "recorder_drops_rgbd": drops["camera/rgbd"],
        "recorder_drops_state": drops["robot/state"],
        "recorder_cpu": round(cpu, 2),
        "recorder_duration_s": duration,
        "shm": not args.no_shm,
        # 1-minute load average at start and end (the end includes this script's own processes)
        "load_avg_1m": [round(load0, 2), round(os.getloadavg()[0], 2)],
    }))


if __name__ == "__main__":
    main()
