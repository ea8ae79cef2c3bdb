"""The perception daemon as a real process: frames published over zenoh give clouds; bad frames
are rejected and counted."""

from __future__ import annotations

import time

import msgpack
import numpy as np

from common import codec
from common import messages as m
from services.perception import synthetic as syn
from tests.support import wait_for


def _frames(stamp_ns):
    frame, body, _ = syn.frame_messages(syn.hand_scene(), 320, 180, stamp_ns=stamp_ns)
    return frame, body


def test_service_publishes_clouds_and_counts_rejected_frames(bus, start_service):
    svc = start_service("services.perception.service", "--set", "segmenter=depth")
    clouds = bus.subscribe("perception/clouds", m.HandObjectClouds, queue=16)
    metrics = bus.subscribe("metrics/perception", m.ServiceMetrics, queue=1)
    rgbd = bus.publisher("camera/rgbd", m.RgbdFrame)
    body_pub = bus.publisher("camera/body", m.BodyFrame)
    assert wait_for(lambda: metrics.latest() is not None, 20.0), svc.log()

    stamps = []
    for k in range(5):
        stamp = time.time_ns()
        frame, body = _frames(stamp)
        # body tracking is late: the image goes first
        rgbd.put(frame)
        time.sleep(0.03)
        body_pub.put(body)
        stamps.append(stamp)
        time.sleep(0.08)
    got = []
    wait_for(lambda: got.extend(clouds.drain()) or len(got) >= 5, 10.0)
    assert len(got) >= 4, svc.log()
    assert {c.header.source_stamp_ns for c in got} <= set(stamps)
    c = got[-1]
    assert c.header.frame_id == "base" and len(c.hand_points) > 50 and len(c.object_points) > 50
    assert np.allclose(c.palm.position, (0.05, 0.02, 0.8), atol=1e-6)  # camera pose = identity here

    # bad frames: zero focal length and NaN depth never decode; wrong sizes decode but are refused
    frame, body = _frames(time.time_ns())
    raw = codec._plain(frame)
    raw["intrinsics"]["fx"] = 0.0
    rgbd.put_bytes(msgpack.packb({"type": "RgbdFrame", "v": 1, **raw}, default=codec._default))
    raw = codec._plain(frame)
    raw["depth"] = np.full(frame.depth.shape, np.nan, dtype=np.float32)
    rgbd.put_bytes(msgpack.packb({"type": "RgbdFrame", "v": 1, **raw}, default=codec._default))
    wrong = frame.model_copy(update={"intrinsics": syn.intrinsics(640, 360)})
    rgbd.put(wrong)
    body_pub.put(body)

    def bad_counted():
        mm = metrics.latest()
        return mm is not None and mm.counters.get("bad_frame", 0) >= 1

    # one at a time: a service that is behind skips every pending frame but the newest, so on a
    # loaded machine the wrong-sized frame can be skipped, not refused, and never counted (the
    # likely cause of one failed clean-clone run)
    assert wait_for(bad_counted, 10.0), (metrics.latest(), svc.log())
    # a frame without a tracked hand, sent again until counted: as with the wrong-sized frame, a
    # service that is behind may skip it (seen once in a clean-clone run)
    sent = [0.0]

    def counted():
        mm = metrics.latest()
        ok = mm is not None and mm.decode_errors.get("camera/rgbd", 0) >= 2 and \
            mm.counters.get("bad_frame", 0) >= 1 and mm.counters.get("no_palm", 0) >= 1
        if not ok and time.monotonic() - sent[0] > 0.5:
            frame, body = _frames(time.time_ns())
            rgbd.put(frame)
            body_pub.put(body.model_copy(update={"tracked": False}))
            sent[0] = time.monotonic()
        return ok and mm
    mm = wait_for(counted, 15.0)
    assert mm, (metrics.latest(), svc.log())
    assert mm.counters.get("published", 0) >= 4
    assert svc.alive()


def test_service_on_a_replayed_recording_publishes_clouds(bus, start_service, tmp_path):
    rec = tmp_path / "handover.mcap"
    # 40 frames: the first ones may go out before zenoh has linked the test to the service
    syn.write_recording(rec, n_frames=40, seed=5, with_object=True, width=320, height=180)
    clouds = bus.subscribe("perception/clouds", m.HandObjectClouds, queue=32)
    rgbd = bus.subscribe("camera/rgbd", m.RgbdFrame, queue=32)
    svc = start_service("services.perception.service", "--set", "segmenter=depth", "--set", "source.camera=replay",
                        "--set", "source.body=replay", "--set", f"source.replay_path={rec}")
    got = []
    wait_for(lambda: got.extend(clouds.drain()) or len(got) >= 8, 20.0)
    assert len(got) >= 8, svc.log()
    # replayed stamps are moved to now, and the frames are republished for the recorder
    assert abs(got[-1].header.stamp_ns - time.time_ns()) < 5e9
    assert rgbd.received >= 8
    assert all(len(c.object_points) >= 30 for c in got)
