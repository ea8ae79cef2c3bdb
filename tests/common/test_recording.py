"""Record -> inspect -> replay, and a recorder killed mid-write (issue 2, items 5 and 8)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from common import messages as m
from common.errors import RecordingError
from common.recording import Recorder, inspect, read_messages, replay
from tests.support import wait_for


def state(i: int) -> m.RobotState:
    return m.RobotState(header=m.Header(stamp_ns=1_000_000_000 + i * 1_000_000, seq=i), q=np.full(7, float(i)),
                        dq=np.zeros(7), gripper_width=0.04, ee_pose=m.Pose(position=(0.1, 0.2, 0.3)))


def _record(bus, path, n=50):
    rec = Recorder(path, bus)
    time.sleep(0.3)
    pub = bus.publisher("robot/state", m.RobotState)
    cmd = bus.publisher("planner/command", m.MotionCommand)
    for i in range(n):
        pub.put(state(i))
        if i % 10 == 0:
            cmd.put(m.MotionCommand(header=m.Header(stamp_ns=i), mode="hold", deadline_ns=i + 1))
        time.sleep(0.002)
    assert wait_for(lambda: rec.written >= n + n // 10, 5)
    rec.close()


def test_record_inspect_replay_in_order(bus, tmp_path, zenoh_config_file, cell):
    path = tmp_path / "run.mcap"
    _record(bus, path)
    ins = inspect(path)
    keys = set(ins.channels)
    assert {bus.keys.robot_state, bus.keys.command} <= keys
    st = ins.channels[bus.keys.robot_state]
    assert st.count == 50 and st.schema == "RobotState" and not ins.truncated
    # stored publish time is the header stamp
    first = next(read_messages(path, ["robot/state"]))
    assert first.publish_time_ns == 1_000_000_000

    out = subprocess.run([sys.executable, "-m", "common.cli", "inspect", "--json", str(path)],
                         capture_output=True, text=True, timeout=30)
    assert json.loads(out.stdout)["channels"][bus.keys.robot_state]["count"] == 50

    got = bus.subscribe("robot/state", m.RobotState, queue=1000)
    cmds = bus.subscribe("planner/command", m.MotionCommand, queue=100)
    clock = bus.subscribe("clock", m.Clock, queue=10_000)
    time.sleep(0.2)
    sent = replay(path, bus, rate=5.0)
    assert sent == 50  # planner/command refused by default
    assert wait_for(lambda: got.received >= 50, 5)
    seqs = [x.header.seq for x in got.drain()]
    assert seqs == list(range(50))
    assert cmds.received == 0
    # the replayed clock ends at the last state's stamp (the last clock message may still be in
    # flight when the last state arrives: collect, bounded, until it is in)
    stamps: list[int] = []

    def clock_done() -> bool:
        stamps.extend(c.header.stamp_ns for c in clock.drain())
        return bool(stamps) and stamps[-1] == state(49).header.stamp_ns

    assert wait_for(clock_done, 5), stamps[-3:]
    assert stamps == sorted(stamps)


def test_replay_refuses_actuating_keys_unless_allowed(bus, tmp_path):
    path = tmp_path / "run.mcap"
    _record(bus, path, n=20)
    with pytest.raises(RecordingError, match="actuating"):
        replay(path, bus, rate=10.0, keys=["planner/command"])
    cmds = bus.subscribe("planner/command", m.MotionCommand, queue=100)
    time.sleep(0.2)
    replay(path, bus, rate=10.0, keys=["planner/command"], allow_actuation=True)
    assert wait_for(lambda: cmds.received == 2, 5)


RECORD_CMD = [sys.executable, "-m", "common.cli", "record", "--flush", "0.2"]


def test_killed_recorder_leaves_a_readable_file(bus, tmp_path, zenoh_config_file, cell):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(RECORD_CMD + ["-o", str(path), "--cell", cell, "--zenoh-config", str(zenoh_config_file)])
    stop = threading.Event()
    pub = bus.publisher("robot/state", m.RobotState)

    def publish():
        i = 0
        while not stop.is_set():
            pub.put(state(i))
            i += 1
            time.sleep(0.002)

    t = threading.Thread(target=publish)
    try:
        assert wait_for(lambda: "recorder" in bus.live_services(timeout=0.3), 15)
        t.start()
        time.sleep(2.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        stop.set()
        if t.is_alive():
            t.join()
        proc.kill()
    ins = inspect(path)
    assert ins.truncated
    assert ins.channels[bus.keys.robot_state].count > 100
    msgs = [r.decode() for r in read_messages(path, ["robot/state"])]
    assert all(isinstance(x, m.RobotState) for x in msgs)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match="does not exist"):
        inspect(tmp_path / "nope.mcap")
