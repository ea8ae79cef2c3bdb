"""handover-sim as a real process on loopback zenoh: what it publishes, and what it does with commands."""

import subprocess
import sys

import msgpack
import numpy as np
from common import messages as m
from common.robot.limits import Q_HOME, Q_MAX
from tests.support import wait_for


def test_list_prints_the_scenarios():
    out = subprocess.run([sys.executable, "-m", "services.sim.service", "--list"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert "systematic_banana_flat" in out and "bare_hand" in out and "household_b_t_shirt" in out


def test_publishes_and_obeys(bus, start_service):
    clock = bus.subscribe("clock", m.Clock, queue=1000)
    state = bus.subscribe("robot/state", m.RobotState, queue=1000)
    rgbd = bus.subscribe("camera/rgbd", m.RgbdFrame, queue=4)
    body = bus.subscribe("camera/body", m.BodyFrame, queue=100)
    episode = bus.subscribe("sim/episode", m.EpisodeEvent, queue=10)
    truth = bus.subscribe("sim/truth", m.GroundTruth, queue=4)
    metrics = bus.subscribe("metrics/sim", m.ServiceMetrics, queue=1)
    cmd = bus.publisher("robot/command", m.JointCommand)
    grip = bus.publisher("robot/gripper", m.GripperCommand)
    sim = start_service("services.sim.service", "--scenario", "systematic_banana_flat", "--seed", "3", "--truth",
                        "--set", "body.latency_s=0.1")
    assert wait_for(lambda: rgbd.latest() is not None and body.received > 3, timeout=60), sim.log()
    assert sim.alive(), sim.log()

    frame = rgbd.latest()
    assert frame.depth.shape == (360, 640) and frame.color.data.shape == (360, 640, 3)
    assert frame.header.frame_id == "camera" and frame.intrinsics.width == 640
    assert (frame.depth > 0).mean() > 0.3
    # truth matches camera frames by stamp
    tr = wait_for(truth.latest, timeout=30)
    assert tr is not None and tr.segmentation.shape == (360, 640) and tr.camera_stamp_ns is not None
    assert set(np.unique(tr.segmentation)) <= {0, 1, 2, 3} and (tr.segmentation == 3).any()

    # clock and state are on sim time, at >= 250 Hz of it
    clocks = clock.drain()
    stamps = np.array([c.header.stamp_ns for c in clocks]) * 1e-9
    assert len(stamps) > 50 and np.all(np.diff(stamps) > 0)
    assert np.median(np.diff(stamps)) <= 1 / 250 + 1e-6
    states = state.drain()
    s_stamps = np.array([s.header.stamp_ns for s in states]) * 1e-9
    assert np.median(np.diff(s_stamps)) <= 1 / 250 + 1e-6
    assert np.allclose(states[-1].q, Q_HOME, atol=0.02)
    assert abs(stamps[-1] - s_stamps[-1]) < 0.1  # same time base
    assert 0.0 < clocks[-1].rtf <= 1.05
    ev = episode.drain()
    assert ev and ev[0].event == "start" and ev[0].scenario == "systematic_banana_flat" and ev[0].seed == 3

    # bad commands: garbage bytes, NaN, out of limits; none moves the arm, all are counted
    cmd.put_bytes(b"\x00garbage")
    nan = msgpack.packb({"type": "JointCommand", "v": 1, "header": {"stamp_ns": 1, "seq": 0, "frame_id": "base",
                                                                     "source_stamp_ns": None},
                         "q": [float("nan")] * 7, "dq": [0.0] * 7, "ddq": [0.0] * 7})
    cmd.put_bytes(nan)
    beyond = Q_HOME.copy()
    beyond[3] = Q_MAX[3] + 0.2
    hdr = m.Header(stamp_ns=states[-1].header.stamp_ns)
    cmd.put(m.JointCommand(header=hdr, q=beyond, dq=np.zeros(7), ddq=np.zeros(7)))

    def counted():
        msg = metrics.latest()
        if msg is None:
            return None
        dec = msg.decode_errors.get("robot/command", 0)
        rej = msg.counters.get("rejected_position_limit", 0)
        return msg if dec >= 2 and rej >= 1 else None

    mm = wait_for(counted, timeout=20)
    assert mm is not None, metrics.latest()
    assert mm.counters.get("rejected_commands", 0) >= 1
    assert sim.alive()

    # a good command moves joint 1; when commands stop the arm holds
    target = Q_HOME.copy()
    for k in range(150):
        latest = state.latest()
        target[0] = min(target[0] + 0.002, 0.2)
        cmd.put(m.JointCommand(header=m.Header(stamp_ns=latest.header.stamp_ns), q=target.copy(),
                               dq=np.zeros(7), ddq=np.zeros(7)))
        wait_for(lambda: state.latest() is not latest, timeout=1.0, interval=0.002)
    assert wait_for(lambda: state.latest().q[0] > 0.15, timeout=20), state.latest().q
    grip.put(m.GripperCommand(header=m.Header(stamp_ns=state.latest().header.stamp_ns), action="move", width=0.02))
    assert wait_for(lambda: abs(state.latest().gripper_width - 0.02) < 0.003, timeout=30), state.latest().gripper_width
    q_stop = state.latest().q.copy()
    assert wait_for(lambda: np.allclose(state.latest().q, q_stop, atol=0.02) and np.abs(state.latest().dq).max() < 0.01,
                    timeout=20)
    assert sim.stop() == 0, sim.log()[-4000:]


def test_runs_n_episodes_then_exits(bus, start_service):
    episode = bus.subscribe("sim/episode", m.EpisodeEvent, queue=50)
    sim = start_service("services.sim.service", "--scenario", "bare_hand", "--episodes", "2", "--seed", "10",
                        "--set", "judge.timeout_s=0.5", "--set", "episode_gap_s=0.1", "--fps", "5")
    assert wait_for(lambda: sim.proc.poll() is not None, timeout=90), sim.log()
    assert sim.proc.returncode == 0, sim.log()
    evs = episode.drain()
    ends = [e for e in evs if e.event == "end"]
    assert [e.seed for e in evs if e.event == "start"] == [10, 11]
    assert len(ends) == 2 and all(e.flags == ["timeout"] and e.success is False for e in ends)


def test_runs_without_the_camera(bus, start_service):
    state = bus.subscribe("robot/state", m.RobotState, queue=1)
    body = bus.subscribe("camera/body", m.BodyFrame, queue=10)
    rgbd = bus.subscribe("camera/rgbd", m.RgbdFrame, queue=1)
    sim = start_service("services.sim.service", "--scenario", "systematic_mayo_bottle_flat",
                        "--set", "camera.enabled=false", "--set", "body.latency_s=0.05")
    assert wait_for(lambda: state.received > 50 and body.received > 3, timeout=60), sim.log()
    assert rgbd.received == 0
    assert sim.stop() == 0, sim.log()[-4000:]


def test_first_episode_waits_for_the_named_services(bus, start_service):
    import time

    episode = bus.subscribe("sim/episode", m.EpisodeEvent, queue=10)
    state = bus.subscribe("robot/state", m.RobotState, queue=1)
    sim = start_service("services.sim.service", "--scenario", "systematic_mayo_bottle_flat",
                        "--set", "camera.enabled=false", "--set", 'wait_for=["late_planner"]')
    time.sleep(3.0)
    assert sim.alive(), sim.log()
    # no peer named late_planner yet: no episode has started and the world is not stepping
    assert episode.received == 0 and state.received == 0
    bus.declare_health("late_planner")
    ev = wait_for(episode.latest, timeout=30)
    assert ev is not None and ev.event == "start", sim.log()
    assert wait_for(lambda: state.received > 10, timeout=30), sim.log()
    assert sim.stop() == 0, sim.log()[-4000:]


def test_a_stopping_sim_does_not_wait_out_a_slow_frame():
    # the render thread stuck in its sink (a slow frame): submit waits for it, but returns None
    # as soon as the stop event is set instead of sitting out its 30 s
    import threading

    from services.sim.service import RenderWorker

    release = threading.Event()
    worker = RenderWorker(sink=lambda renderer, job: release.wait(10.0))
    stop = threading.Event()
    assert worker.submit({"n": 0}, stop=stop) is not None  # idle: queued at once
    threading.Timer(0.2, stop.set).start()
    # the first frame is still in the sink (for 10 s): without the stop this returned after it
    assert worker.submit({"n": 1}, stop=stop) is None
    release.set()
    worker.close()
