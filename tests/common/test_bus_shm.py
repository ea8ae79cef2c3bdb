"""Large messages between real processes: shared memory on the local default, network without it.

common.bus.local_config turns on zenoh's SHM transport optimisation; these tests check that a
raw 720p RgbdFrame (~4.6 MB) published by one process arrives intact in another: through shared
memory with the default config, and over the loopback link (the path a peer on another machine
gets) when the receiver has ``shm=False``.
"""

from __future__ import annotations

import inspect
import json
import socket
import subprocess
import sys
import threading

import numpy as np
import zenoh

from common import codec
from common import messages as m
from common.bus import SHM_POOL_BYTES, SHM_THRESHOLD, TX_QUEUE_BATCHES, Bus, local_config
from tests.support import wait_for


def large_frame(seq: int) -> "m.RgbdFrame":
    """A 1280x720 frame, raw color and uint16 depth, whose content depends on seq (~4.6 MB)."""
    rng = np.random.default_rng(seq)
    h, w = 720, 1280
    return m.RgbdFrame(
        header=m.Header(stamp_ns=seq, seq=seq, frame_id="camera"),
        color=m.Image(encoding="rgb8", width=w, height=h, data=rng.integers(0, 256, (h, w, 3), dtype=np.uint8)),
        depth=rng.integers(0, 65536, (h, w), dtype=np.uint16),
        intrinsics=m.Intrinsics(width=w, height=h, fx=900.0, fy=900.0, cx=640.0, cy=360.0),
        camera_pose=m.Pose(position=(1.2, 0.0, 0.6)))


SENDER = """
import sys, time
import numpy as np
from common.bus import Bus
from common import messages as m
""" + inspect.getsource(large_frame) + """
bus = Bus.open(sys.argv[1], sys.argv[2])
pub = bus.publisher("camera/rgbd", m.RgbdFrame, express=False)
i = 0
while True:
    pub.put(large_frame(i))
    i += 1
    time.sleep(0.2)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _exchange(bus: Bus, sender_config, cell: str, want_shm: bool, n: int = 3) -> list[tuple[bool, bytes]]:
    """Start a sender process; collect n frames (and, if want_shm, until one came through SHM)."""
    got: list[tuple[bool, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        shm = sample.payload.as_shm() is not None
        data = sample.payload.to_bytes()
        with lock:
            if len(got) < n or (want_shm and shm and not any(s for s, _ in got)):
                got.append((shm, data))

    sub = bus.subscribe_raw(bus.keys.key("camera/rgbd"), on_sample)
    proc = subprocess.Popen([sys.executable, "-c", SENDER, str(sender_config), cell])
    try:
        def done() -> bool:
            with lock:
                return len(got) >= n and (not want_shm or any(s for s, _ in got))

        assert wait_for(done, 60), f"received {len(got)} large frames ({sum(s for s, _ in got)} through SHM)"
    finally:
        proc.kill()
        proc.wait()
        sub.undeclare()
    with lock:
        return list(got)


def _assert_intact(samples: list[tuple[bool, bytes]]) -> None:
    for _, data in samples:
        assert len(data) >= 4_000_000
        msg = codec.decode(data, m.RgbdFrame)
        expected = large_frame(msg.header.seq)
        np.testing.assert_array_equal(msg.color.data, expected.color.data)
        np.testing.assert_array_equal(msg.depth, expected.depth)
        assert msg.intrinsics == expected.intrinsics


def test_local_default_turns_on_shared_memory_and_deeper_tx_queues():
    conf = zenoh.Config.from_json5(json.dumps(local_config(7447)))  # zenoh accepts every field
    shm = json.loads(conf.get_json("transport/shared_memory"))
    assert shm["enabled"] is True and shm["transport_optimization"]["enabled"] is True
    assert shm["transport_optimization"]["pool_size"] == SHM_POOL_BYTES >= 3 * 4_608_353
    assert shm["transport_optimization"]["message_size_threshold"] == SHM_THRESHOLD
    size = json.loads(conf.get_json("transport/link/tx/queue/size"))
    assert size["real_time"] == size["interactive_high"] == size["data_low"] == TX_QUEUE_BATCHES
    off = local_config(7447, shm=False)["transport"]["shared_memory"]
    assert off["enabled"] is False and off["transport_optimization"]["enabled"] is False


def test_large_frame_crosses_processes_through_shared_memory(bus, zenoh_config_file, cell):
    samples = _exchange(bus, zenoh_config_file, cell, want_shm=True)
    assert any(shm for shm, _ in samples), "no frame came through shared memory"
    _assert_intact(samples)


def test_large_frame_reaches_a_peer_without_shared_memory(tmp_path, cell):
    # The sender keeps the local default (SHM on); the receiver has SHM off, as a peer that
    # cannot map this machine's memory (another host) would: zenoh sends it the frames over the link.
    port = _free_port()
    sender, receiver = tmp_path / "sender.json5", tmp_path / "receiver.json5"
    sender.write_text(json.dumps(local_config(port)))
    receiver.write_text(json.dumps(local_config(port, shm=False)))
    with Bus.open(receiver, cell) as bus:
        samples = _exchange(bus, sender, cell, want_shm=False)
    assert not any(shm for shm, _ in samples)
    _assert_intact(samples)
