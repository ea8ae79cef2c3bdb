"""Simulated-cell benchmark (issue 4). Prints one JSON object.

Each figure comes from a real `handover-sim` process on a private loopback zenoh port, doing
everything it does in the demo (physics at 1 kHz, control ticks, robot/state, clock, body
tracking, rendering with depth noise, publishing) with nothing commanding the robot:

- rtf_360p: real-time factor achieved (from its `clock` messages: sim seconds per wall second,
  over the run after start-up) at 640x360 / 15 FPS with a rigid object (systematic banana);
  the sim never runs faster than 1.0, so 1.0 means it keeps up;
- cores_360p: CPU cores it used meanwhile (process CPU time / wall time, from /proc);
- rtf_720p / cores_720p: the same at 1280x720 (the paper's resolution);
- rtf_deformable / cores_deformable: the hand towel (compliant panel chain) at 360p;
- rtf_clutter / cores_clutter: the banana beside a bin of five objects at 360p;
- rtf_truth / cores_truth: 360p with sim/truth on (a full-resolution segmentation pass per frame);
- cpu_per_sim_s_*: CPU seconds per simulated second, the cost that does not depend on how
  loaded the machine is (cores needed at rtf 1.0);
- capacity_360p: sim seconds per wall second with pacing off (in-process World + renderer +
  depth noise, no bus): the headroom above real time.

Usage: python bench/sim.py [--seconds 15] [--quick]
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

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import messages as m  # noqa: E402
from common.bus import Bus, local_config  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / tick  # utime + stime


def run_service(scenario: str, seconds: float, extra: list[str]) -> dict:
    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "zenoh.json5"
        conf.write_text(json.dumps(local_config(port)))
        cell = f"bench{os.getpid()}"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        log = open(Path(tmp) / "sim.log", "wb")
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.sim.service", "--zenoh-config", str(conf), "--cell", cell,
             "--scenario", scenario, "--set", "judge.timeout_s=600", *extra],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            with Bus.open(conf, cell) as bus:
                clock = bus.subscribe("clock", m.Clock, queue=1)
                rgbd = bus.subscribe("camera/rgbd", m.RgbdFrame, queue=1)
                deadline = time.monotonic() + 60
                while clock.latest() is None or rgbd.latest() is None:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError(f"handover-sim did not start:\n{(Path(tmp) / 'sim.log').read_text()[-3000:]}")
                    time.sleep(0.05)
                time.sleep(1.0)  # past start-up
                w0, c0, s0, f0 = time.monotonic(), _cpu_s(proc.pid), clock.latest().header.stamp_ns, rgbd.received
                time.sleep(seconds)
                w1, c1, s1, f1 = time.monotonic(), _cpu_s(proc.pid), clock.latest().header.stamp_ns, rgbd.received
        finally:
            proc.terminate()
            proc.wait(10)
            log.close()
    wall = w1 - w0
    sim = (s1 - s0) * 1e-9
    return {"rtf": round(sim / wall, 3), "cores": round((c1 - c0) / wall, 3),
            "cpu_per_sim_s": round((c1 - c0) / max(sim, 1e-9), 3),
            "camera_fps_sim": round((f1 - f0) / max(sim, 1e-9), 2)}


def capacity(scenario: str, seconds: float) -> float:
    """Unpaced sim seconds per wall second: physics, control ticks, rendering, depth noise."""
    import numpy as np

    from services.sim.camera import CameraRenderer, DepthBias, kinect_depth
    from services.sim.config import DepthNoiseConfig
    from services.sim.scenario import load_scenario
    from services.sim.world import World

    world = World(load_scenario(scenario), 0)
    r = CameraRenderer(world.model, "kinect", 640, 360, world.label_of_geom, world.flags_of_geom)
    cfg = DepthNoiseConfig()
    rng = np.random.default_rng(0)
    bias = DepthBias.sample(cfg, rng)
    pose = world.camera_pose()
    world.step_to(1.0)
    t0, s0 = time.perf_counter(), world.time
    next_frame = world.time
    while world.time - s0 < seconds:
        world.tick()
        if world.time >= next_frame:
            next_frame += 1 / 15
            r.update_scene(world.data, r.scenes[0])
            fr = r.render_scene(r.scenes[0], 0, pose, segmentation=False)
            kinect_depth(fr.depth_m, fr.color, cfg, bias, rng, fr.dark, fr.shiny)
    rate = (world.time - s0) / (time.perf_counter() - t0)
    r.close()
    return round(rate, 3)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=15.0, help="measured wall seconds per configuration")
    p.add_argument("--quick", action="store_true", help="5 s per configuration, 360p only")
    args = p.parse_args()
    secs = 5.0 if args.quick else args.seconds
    out: dict = {}
    r = run_service("systematic_banana_flat", secs, [])
    out.update(rtf_360p=r["rtf"], cores_360p=r["cores"], cpu_per_sim_s_360p=r["cpu_per_sim_s"],
               camera_fps_sim_360p=r["camera_fps_sim"])
    if not args.quick:
        for key, scenario, extra in (("720p", "systematic_banana_flat", ["--resolution", "720p"]),
                                     ("deformable", "household_a_hand_towel", []),
                                     ("clutter", "clutter_banana", []),
                                     ("truth", "systematic_banana_flat", ["--truth"])):
            r = run_service(scenario, secs, extra)
            out.update({f"rtf_{key}": r["rtf"], f"cores_{key}": r["cores"], f"cpu_per_sim_s_{key}": r["cpu_per_sim_s"]})
    out["capacity_360p"] = capacity("systematic_banana_flat", 3.0 if args.quick else 5.0)
    out["cpu_count"] = os.cpu_count()
    out["load_avg_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
