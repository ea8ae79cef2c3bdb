"""handover-sim: the simulated cell on the bus, standing in for the camera, the person and the Franka.

    handover-sim --list
    handover-sim --scenario systematic_banana_45 --seed 3
    handover-sim --scenario clutter_mug --episodes 10 --truth --resolution 720p
    handover-sim --object path/to/thing.obj --object-mass 0.3

It owns time (DESIGN "Clock and simulation"): every stamp it writes is sim time, it publishes
`clock` (>= 250 Hz, with the real-time factor it achieves) and steps the physics at the
requested factor (default 1.0, never faster; slower when the CPU cannot keep up, and `clock`
says so). Every other service runs with --sim-time against it.

Publishes: clock, robot/state (250 Hz; control ticks once per state), camera/rgbd (15 FPS), camera/body (15 Hz, delivered
with the tracker's latency), sim/episode (start, presented, released, end), sim/truth (only with
--truth), metrics/sim. Consumes: robot/command (JointCommand), robot/gripper (GripperCommand).

Loop: the common.service skeleton calls `step()` once per control tick (rate_hz, 250 Hz of sim
time, one robot/state each: control ticks once per state). Its clock here is the sim's own (`WorldClock`): `now_ns` is sim time and `sleep_until`
waits the wall time that the requested real-time factor gives that sim time, so the skeleton's
`Rate` paces the sim and its metrics carry sim stamps. Rendering runs in a thread of its own
(MuJoCo releases the GIL while llvmpipe rasterises), so the physics and robot/state keep their
rate while a frame is drawn; a frame that is not finished when the next is due holds the physics
(the frame rate in sim time is exact; the real-time factor pays).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import argparse  # noqa: E402
import collections  # noqa: E402
import logging  # noqa: E402
import queue  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from common import messages as m  # noqa: E402
from common.bus import Bus  # noqa: E402
from common.clock import Clock  # noqa: E402
from common.errors import ConfigError  # noqa: E402
from common.service import Service, build_arg_parser, run_service  # noqa: E402
from services.sim.body import BodyTrackerSim  # noqa: E402
from services.sim.camera import CameraRenderer, DepthBias, NoiseBank, intrinsics_from_fovy, kinect_depth  # noqa: E402
from services.sim.config import SimConfig  # noqa: E402
from services.sim.scenario import list_scenarios, load_scenario  # noqa: E402
from services.sim.world import World, mat_to_quat  # noqa: E402

log = logging.getLogger("services.sim")
NS = 1_000_000_000
COMMAND_KEYS = ("robot/command", "robot/gripper")


def matrix_to_pose(T: np.ndarray) -> m.Pose:
    """(4, 4) -> Pose; common.geometry's batched conversion costs ~0.2 ms, this ~15 us (hot path)."""
    return m.Pose(position=(float(T[0, 3]), float(T[1, 3]), float(T[2, 3])),
                  quaternion=tuple(float(v) for v in mat_to_quat(T[:3, :3])))


class WorldClock(Clock):
    """Sim time as the service's clock; sleeping paces it against the wall at `rtf`."""

    def __init__(self, rtf: float):
        self.rtf = rtf
        self.t_ns = 0
        self._anchor_wall = time.monotonic()
        self._anchor_sim = 0
        self._samples: collections.deque[tuple[float, int]] = collections.deque(maxlen=1000)  # ~2 s
        self.reanchors = 0

    def now_ns(self) -> int:
        return self.t_ns

    def advance(self, t_ns: int) -> None:
        self.t_ns = t_ns
        now = time.monotonic()
        self._samples.append((now, t_ns))
        # Behind schedule (a stall, a slow machine): catch up at most 20 ms, more would run
        # visibly faster than the requested factor; start pacing again from here.
        due = self._anchor_wall + (t_ns - self._anchor_sim) / NS / self.rtf
        if now - due > 0.02:
            self._anchor_wall, self._anchor_sim = now, t_ns
            self.reanchors += 1

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        due = self._anchor_wall + (t_ns - self._anchor_sim) / NS / self.rtf
        left = due - time.monotonic()
        if left > 0:
            if stop is not None:
                return not stop.wait(left)
            time.sleep(left)
        return not (stop is not None and stop.is_set())

    def achieved_rtf(self) -> float:
        if len(self._samples) < 2:
            return self.rtf
        (w0, s0), (w1, s1) = self._samples[0], self._samples[-1]
        return float((s1 - s0) / NS / max(w1 - w0, 1e-9))


class RenderWorker:
    """The camera's thread: owns the GL context, rasterises captured scenes, adds depth noise,
    and hands finished frames to `sink` (which publishes them)."""

    def __init__(self, sink):
        self.sink = sink
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._idle = threading.Event()
        self._idle.set()
        self._ready = threading.Event()
        self.renderer: CameraRenderer | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="render", daemon=True)
        self._thread.start()

    def set_world(self, world: World, width: int, height: int) -> None:
        self._ready.clear()
        self._put(("world", world, width, height))
        self._ready.wait()
        if self.error is not None:
            raise self.error

    def submit(self, job: dict, timeout: float = 30.0, stop: threading.Event | None = None) -> float | None:
        """Queue one frame; waits (returns the seconds waited) while the previous is unfinished.
        None, the frame dropped, when `stop` is set meanwhile: a daemon asked to stop must not
        sit out a slow frame (seen once in CI: the sim still running 15 s after SIGINT)."""
        t0 = time.monotonic()
        while not self._idle.wait(0.05 if stop is not None else timeout):
            if stop is not None and stop.is_set():
                return None
            if time.monotonic() - t0 >= timeout:
                raise TimeoutError(f"the camera renderer did not finish a frame in {timeout:.0f} s")
        waited = time.monotonic() - t0
        self._idle.clear()
        self._put(("frame", job))
        return waited

    def wait_idle(self, timeout: float = 30.0) -> None:
        self._idle.wait(timeout)

    def close(self) -> None:
        self._put(("stop",))
        self._thread.join(5.0)

    def _put(self, item) -> None:
        self._jobs.put(item)

    def _run(self) -> None:
        while True:
            item = self._jobs.get()
            kind = item[0]
            try:
                if kind == "stop":
                    break
                if kind == "world":
                    _, world, width, height = item
                    if self.renderer is not None:
                        self.renderer.close()
                    try:
                        self.renderer = CameraRenderer(world.model, "kinect", width, height,
                                                       world.label_of_geom, world.flags_of_geom)
                    except Exception as exc:  # no GL: say what to install or set
                        raise ConfigError(
                            f"offscreen rendering failed ({exc}); the sim renders with MUJOCO_GL=egl "
                            f"(now {os.environ.get('MUJOCO_GL')!r}): install Mesa's EGL (libegl1, libgl1-mesa-dri) "
                            "or set MUJOCO_GL=osmesa, or run without images: --set camera.enabled=false"
                        ) from None
                    self._ready.set()
                    continue
                self.sink(self.renderer, item[1])
            except BaseException as exc:  # surfaced to the physics thread, never silent
                self.error = exc
                log.exception("camera renderer failed")
                self._ready.set()
            finally:
                if kind == "frame":
                    self._idle.set()
        if self.renderer is not None:
            self.renderer.close()


class SimService(Service):
    name = "sim"
    Config = SimConfig

    def __init__(self, config: SimConfig, bus: Bus, clock: Clock):
        super().__init__(config, bus, clock)
        self.cfg: SimConfig = config
        if config.sim_time:
            log.warning("--sim-time ignored: the sim is the clock")
        self.clock = WorldClock(config.rtf)
        self.episode_index = 0
        self.time_offset_ns = 0
        self.world: World | None = None
        self._end_at: float | None = None

    # --- setup -------------------------------------------------------------------------------
    def setup(self) -> None:
        self.scenario = load_scenario(self.cfg.scenario)
        # The render thread runs numpy under the GIL; Python's default 5 ms switch interval would
        # let it hold the physics thread up to 5 ms, longer than one 4 ms control tick.
        sys.setswitchinterval(0.001)
        b = self.bus
        self.sub_joint = b.subscribe("robot/command", m.JointCommand, queue=1)
        self.sub_gripper = b.subscribe("robot/gripper", m.GripperCommand, queue=16)
        self.pub_clock = b.publisher("clock", m.Clock)
        self.pub_state = b.publisher("robot/state", m.RobotState)
        self.pub_rgbd = b.publisher("camera/rgbd", m.RgbdFrame)
        self.pub_body = b.publisher("camera/body", m.BodyFrame)
        self.pub_episode = b.publisher("sim/episode", m.EpisodeEvent)
        self.pub_truth = b.publisher("sim/truth", m.GroundTruth) if self.cfg.truth else None
        w, h = self.cfg.camera.size
        self.width, self.height = w, h
        self.intrinsics = intrinsics_from_fovy(w, h, self.cfg.camera.fovy_deg)
        self.render = RenderWorker(self._finish_frame) if self.cfg.camera.enabled else None
        self._wait_for_services()
        self._start_episode()

    def _wait_for_services(self) -> None:
        """Block until the health tokens of ``wait_for`` are visible (links to those peers are up).

        In peer mode a new process learns the others by gossip and opens a link to each; a
        message published before the link to a subscriber exists is not delivered to it. The
        episode's "start" is sent once, so a planner that missed it would carry the last
        episode's task (seen: 29 s stuck in "drop"). A token is declared over the same link as
        the subscriptions, so once it is visible the subscriptions are too.
        """
        want = set(self.cfg.wait_for)
        if not want:
            return
        t_end = time.monotonic() + self.cfg.wait_for_s
        live: set[str] = set()
        while time.monotonic() < t_end and not self.stop_event.is_set():
            live = set(self.bus.live_services(timeout=0.3))
            if want <= live:
                time.sleep(0.1)  # declarations that trail the token on the link
                return
            time.sleep(0.05)
        log.warning("starting without %s: their health tokens did not show within %.0f s",
                    sorted(want - live), self.cfg.wait_for_s)

    def teardown(self) -> None:
        if self.render is not None:
            self.render.wait_idle(5.0)
            self.render.close()
        log.info("stopped after %d episode(s); %s", self.episode_index, self.metrics.counters)

    # --- episodes ----------------------------------------------------------------------------
    def _start_episode(self) -> None:
        cfg = self.cfg
        seed = cfg.seed + self.episode_index
        # the last frame of the previous episode must not meet this episode's noise and pose
        if self.render is not None:
            self.render.wait_idle()
        if self.world is not None:
            self.time_offset_ns = self.sim_ns() + int(self.world.control_dt * NS)
        self.world = World(
            self.scenario, seed, object_override=cfg.object, object_mass=cfg.object_mass,
            timestep=cfg.timestep, control_dt=1.0 / cfg.rate_hz, camera=cfg.camera,
            driver=cfg.driver, judge=cfg.judge,
        )
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
        self.noise_rng = np.random.default_rng(rng.integers(1 << 62))
        self.depth_bias = DepthBias.sample(cfg.depth_noise, rng)
        self.noise_bank = NoiseBank(np.random.default_rng(rng.integers(1 << 62)), self.height, self.width)
        self.tracker = BodyTrackerSim(cfg.body, np.random.default_rng(rng.integers(1 << 62)))
        self.camera_pose = self.world.camera_pose()
        self.camera_pose_msg = matrix_to_pose(self.camera_pose)
        if self.render is not None:
            self.render.set_world(self.world, self.width, self.height)
        self.frame_period = 1.0 / cfg.camera.fps
        self.next_frame = 0.0
        self.state_period = 1.0 / cfg.driver.state_hz
        self.next_state = 0.0
        self.clock_period = 1.0 / cfg.clock_hz
        self.next_clock = 0.0
        self._end_at = None
        self._rejected_seen = 0
        self._rejected_by_reason: dict[str, int] = {}
        self.clock.advance(self.sim_ns())
        self._episode_event("start")
        log.info("episode %d: scenario %s, object %s, seed %d", self.episode_index, self.scenario.name,
                 self.object_name, seed)

    @property
    def object_name(self) -> str:
        w = self.world
        if w is None or w.object_spec is None:
            return ""
        return str(w.object_spec.name)

    def sim_ns(self, t_s: float | None = None) -> int:
        t = self.world.time if t_s is None else t_s
        return self.time_offset_ns + int(round(t * NS))

    def _header(self, topic: str, t_s: float | None = None, frame_id: str = "base") -> m.Header:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return m.Header(stamp_ns=self.sim_ns(t_s), seq=seq, frame_id=frame_id)

    def _episode_event(self, kind: str, ev=None) -> None:
        msg = m.EpisodeEvent(
            header=self._header("episode", ev.t_s if ev is not None else None),
            event=kind, scenario=self.scenario.name[:128], object=self.object_name[:128],
            seed=self.cfg.seed + self.episode_index,
            success=ev.success if ev is not None else None,
            flags=list(ev.flags) if ev is not None else [],
            time_to_handover_s=ev.time_to_handover_s if ev is not None else None,
            attempts=ev.attempts if ev is not None else 0,
        )
        self.pub_episode.put(msg)
        self.metrics.count(f"episode_{kind}")
        if kind == "released":
            self.metrics.count(f"released_by_{ev.cause}")
            log.info("episode %d: the giver lets go (%s)", self.episode_index,
                     "both pads held the object for the hold time" if ev.cause == "pads"
                     else "a robot part other than the pads touched the object for the hold time: "
                     + (self.world.judge.release_part or "?"))
        if kind == "end":
            self.metrics.count("episode_success" if ev.success else "episode_failure")
            if ev.cause:
                log.info("episode %d: %s", self.episode_index, ev.cause)
            for f in ev.flags:
                self.metrics.count(f"flag_{f}")
            log.info("episode %d ended: success=%s flags=%s time_to_handover=%s attempts=%d",
                     self.episode_index, ev.success, list(ev.flags), ev.time_to_handover_s, ev.attempts)

    # --- one control tick --------------------------------------------------------------------
    def step(self) -> None:
        if self.render is not None and self.render.error is not None:
            raise self.render.error
        w = self.world
        self._take_commands(w)
        w.tick()
        t = w.time
        self.clock.advance(self.sim_ns())
        for ev in w.take_events():
            self._episode_event(ev.kind, ev)
            if ev.kind == "end":
                self._end_at = t + self.cfg.episode_gap_s
        if t + 1e-9 >= self.next_state:
            self.next_state += self.state_period
            self._publish_state(w)
        if t + 1e-9 >= self.next_clock:
            self.next_clock += self.clock_period
            self.pub_clock.put(m.Clock(header=self._header("clock"), rtf=max(0.0, self.clock.achieved_rtf())))
        if self.tracker.due(t):
            self.tracker.capture(t, w.keypoints(), self.camera_pose, self.intrinsics)
        for obs in self.tracker.ready(t):
            self._publish_body(obs)
        if self.render is not None and t + 1e-9 >= self.next_frame:
            self.next_frame += self.frame_period
            self._capture_frame(w)
        if self._end_at is not None and t >= self._end_at:
            self.episode_index += 1
            if self.cfg.episodes and self.episode_index >= self.cfg.episodes:
                self.stop_event.set()
                return
            self._start_episode()

    def _take_commands(self, w: World) -> None:
        robot = w.robot
        now = w.time
        cmd = self.sub_joint.take()
        if cmd is not None:
            robot.command(cmd, now)
        for g in self.sub_gripper.drain():
            robot.command_gripper(g)
        if robot.rejected_total != self._rejected_seen:
            for reason, n in robot.rejected.items():
                new = n - self._rejected_by_reason.get(reason, 0)
                if new:
                    self.metrics.count(f"rejected_{reason}", new)
                    self.metrics.count("rejected_commands", new)
                    self._rejected_by_reason[reason] = n
            self._rejected_seen = robot.rejected_total

    def _publish_state(self, w: World) -> None:
        c = w.last_contacts
        s = w.robot.state(both_pads_touch=bool(c is not None and c.both_pads))
        self.pub_state.put(m.RobotState(
            header=self._header("state"), q=s.q, dq=s.dq,
            gripper_width=float(np.clip(s.gripper_width, 0.0, 0.1)), grasped=s.grasped,
            ee_pose=matrix_to_pose(s.tcp),
        ))

    def _publish_body(self, obs) -> None:
        kps = {k: m.Keypoint(position=tuple(float(x) for x in p), confidence=c) for k, (p, c) in obs.keypoints.items()}
        self.pub_body.put(m.BodyFrame(header=self._header("body", obs.capture_s, frame_id="camera"),
                                      tracked=obs.tracked, keypoints=kps))
        self.metrics.count("body_frames")

    def _capture_frame(self, w: World) -> None:
        r = self.render.renderer
        scene = r.scenes[self._seq.get("rgbd", 0) % 2]
        r.update_scene(w.data, scene)
        truth = w.truth() if self.cfg.truth else None
        waited = self.render.submit({"scene": scene, "stamp_ns": self.sim_ns(), "truth": truth,
                                     "seq": self._seq.get("rgbd", 0)}, stop=self.stop_event)
        if waited is None:
            return  # stopping
        self._seq["rgbd"] = self._seq.get("rgbd", 0) + 1
        if waited > 0.001:
            self.metrics.count("render_waits")

    # --- render thread -----------------------------------------------------------------------
    def _finish_frame(self, renderer: CameraRenderer, job: dict) -> None:
        t0 = time.perf_counter()
        fr = renderer.render_scene(job["scene"], job["stamp_ns"], self.camera_pose, segmentation=self.cfg.truth)
        depth = kinect_depth(fr.depth_m, fr.color, self.cfg.depth_noise, self.depth_bias, self.noise_rng,
                             invalid_mask=fr.dark, shiny_mask=fr.shiny,
                             min_depth_m=self.cfg.camera.min_depth_m, max_depth_m=self.cfg.camera.max_depth_m,
                             bank=self.noise_bank)
        header = m.Header(stamp_ns=job["stamp_ns"], seq=job["seq"], frame_id="camera")
        self.pub_rgbd.put(m.RgbdFrame(
            header=header,
            color=m.Image(encoding="rgb8", width=self.width, height=self.height, data=fr.color),
            depth=depth, intrinsics=self.intrinsics, camera_pose=self.camera_pose_msg,
        ))
        if self.pub_truth is not None and job["truth"] is not None:
            tr = job["truth"]
            self.pub_truth.put(m.GroundTruth(
                header=m.Header(stamp_ns=job["stamp_ns"], seq=job["seq"], frame_id="base"),
                segmentation=fr.labels,
                object_pose=matrix_to_pose(tr.object_pose) if tr.object_pose is not None else None,
                palm_pose=matrix_to_pose(tr.palm_pose),
                camera_stamp_ns=job["stamp_ns"],
            ))
        self.metrics.count("camera_frames")
        self.metrics.latency_ms((time.perf_counter() - t0) * 1e3)


def _parser() -> argparse.ArgumentParser:
    p = build_arg_parser(SimService)
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--scenario", help="scenario name (see --list) or path to a scenario TOML")
    p.add_argument("--seed", type=int, help="seed of the first episode (episode i uses seed + i)")
    p.add_argument("--object", help="object name overriding the scenario's, or an OBJ/STL mesh path (metres)")
    p.add_argument("--object-mass", type=float, help="mass in kg for --object PATH")
    p.add_argument("--episodes", type=int, help="run N episodes, then exit (0 = forever)")
    p.add_argument("--truth", action="store_true", default=None, help="publish sim/truth (evaluation only)")
    p.add_argument("--resolution", choices=["360p", "720p"], help="camera resolution (default 360p)")
    p.add_argument("--fps", type=float, help="camera frame rate (default 15)")
    p.add_argument("--rtf", type=float, help="requested real-time factor, <= 1 (default 1)")
    return p


def _extra(args: argparse.Namespace) -> dict:
    return {
        "scenario": args.scenario, "seed": args.seed, "object": args.object, "object_mass": args.object_mass,
        "episodes": args.episodes, "truth": args.truth, "camera.resolution": args.resolution,
        "camera.fps": args.fps, "rtf": args.rtf,
    }


def list_main() -> int:
    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:36s} {sc.group:12s} {sc.object or '(bare hand)':22s} {sc.description}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--list" in argv:
        return list_main()
    return run_service(SimService, argv, parser=_parser(), extra_from_args=_extra)


if __name__ == "__main__":
    sys.exit(main())
