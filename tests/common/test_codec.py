"""Codec round trips and every kind of bad input (issue 2, item 2)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common import codec
from common import messages as m
from common.errors import DecodeError


def rgbd(h=4, w=6, jpeg=False) -> m.RgbdFrame:
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    if jpeg:
        import cv2

        ok, buf = cv2.imencode(".jpg", color)
        img = m.Image(encoding="jpeg", width=w, height=h, data=buf.reshape(-1))
    else:
        img = m.Image(encoding="rgb8", width=w, height=h, data=color)
    return m.RgbdFrame(
        header=m.Header(stamp_ns=123, seq=4, frame_id="camera"),
        color=img,
        depth=rng.integers(0, 5000, (h, w), dtype=np.uint16),
        intrinsics=m.Intrinsics(width=w, height=h, fx=500.0, fy=500.0, cx=w / 2, cy=h / 2),
        camera_pose=m.Pose(position=(1.0, 0.0, 0.5), quaternion=(0.0, 1.0, 0.0, 0.0)),
    )


def sample_messages() -> list[m.Message]:
    h = m.Header(stamp_ns=10, seq=1)
    pose = m.Pose(position=(0.5, 0.0, 0.4))
    return [
        m.Clock(header=h, rtf=0.9),
        rgbd(),
        rgbd(jpeg=True),
        m.BodyFrame(header=h, tracked=True, keypoints={"palm": m.Keypoint(position=(0.1, 0.2, 0.8), confidence=0.9)}),
        m.HandObjectClouds(header=h, hand_points=np.zeros((5, 3), np.float32),
                           object_points=np.ones((7, 3), np.float32), palm=pose),
        m.GraspSet(header=h, poses=np.tile(np.eye(4), (3, 1, 1)), scores=np.ones(3, np.float32),
                   ids=np.arange(3, dtype=np.int64), widths=np.full(3, 0.08, np.float32)),
        m.MotionCommand(header=h, mode="track_pose", target=pose, deadline_ns=20,
                        obstacles=np.zeros((2, 3), np.float32)),
        m.MotionCommand(header=h, mode="follow_path", path=np.zeros((4, 7)), deadline_ns=20),
        m.TaskStatus(header=h, state="approach", grasp_id=3, grasp_score=0.7),
        m.RobotState(header=h, q=np.zeros(7), dq=np.zeros(7), gripper_width=0.08, ee_pose=pose),
        m.JointCommand(header=h, q=np.zeros(7), dq=np.zeros(7), ddq=np.zeros(7)),
        m.GripperCommand(header=h, action="grasp", width=0.0),
        m.ControlStatus(header=h, mode="track_pose", state="moving"),
        m.Estop(header=h),
        m.EpisodeEvent(header=h, event="end", scenario="s", object="mug", success=False, flags=["drop"]),
        m.GroundTruth(header=h, segmentation=np.zeros((4, 6), np.uint8), object_pose=pose),
        m.ServiceMetrics(header=h, service="x", counters={"a": 1}),
    ]


def assert_same(a, b) -> None:
    assert type(a) is type(b)
    for name in type(a).model_fields:
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and np.array_equal(va, vb)
        elif isinstance(va, m.Model):
            assert_same(va, vb)
        else:
            assert va == vb, name


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    out = codec.decode(codec.encode(msg), type(msg))
    assert_same(msg, out)
    assert_same(msg, codec.decode_any(codec.encode(msg)))


def test_every_message_has_a_json_schema():
    for cls in m.ALL_MESSAGES:
        schema = cls.model_json_schema()
        assert schema["title"] == cls.__name__


def test_decoded_arrays_are_read_only_views():
    out = codec.decode(codec.encode(rgbd()), m.RgbdFrame)
    assert not out.depth.flags.writeable
    with pytest.raises(ValueError):
        out.depth[0, 0] = 1


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_decode_error(data):
    with pytest.raises(DecodeError):
        codec.decode(data, m.RobotState)


def test_truncated_bytes():
    data = codec.encode(rgbd())
    for cut in (1, 10, len(data) // 2, len(data) - 1):
        with pytest.raises(DecodeError):
            codec.decode(data[:cut], m.RgbdFrame)


def _raw(msg) -> dict:
    return msgpack.unpackb(codec.encode(msg), raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def state() -> m.RobotState:
    return sample_messages()[9]


def test_unknown_schema_version():
    obj = _raw(state())
    obj["v"] = 99
    with pytest.raises(DecodeError, match="schema version 99"):
        codec.decode(_pack(obj), m.RobotState)


def test_an_older_version_a_message_still_reads_decodes_with_the_new_fields_defaults():
    """HandObjectClouds v3 added ``elbow`` (default None): a v2 recording still replays; a
    version it does not read is refused."""
    c = m.HandObjectClouds(header=m.Header(stamp_ns=1), hand_points=np.zeros((1, 3), np.float32),
                           object_points=np.zeros((2, 3), np.float32), palm=m.Pose(position=(0.5, 0.0, 0.3)),
                           crop_radius_m=0.2)
    obj = _raw(c)
    del obj["elbow"]
    obj["v"] = 2
    old = codec.decode(_pack(obj), m.HandObjectClouds)
    assert old.elbow is None and old.crop_radius_m == 0.2
    obj["v"] = 1
    with pytest.raises(DecodeError, match="schema version 1"):
        codec.decode(_pack(obj), m.HandObjectClouds)


def test_wrong_message_type():
    with pytest.raises(DecodeError, match="RobotState"):
        codec.decode(codec.encode(m.Estop(header=m.Header(stamp_ns=1))), m.RobotState)


def test_wrong_dtype_and_shape():
    s = state()
    good = codec.encode(s)
    bad_dtype = s.model_copy()
    object.__setattr__(bad_dtype, "q", np.zeros(7, np.float32))
    with pytest.raises(DecodeError, match="dtype"):
        codec.decode(codec.encode(bad_dtype), m.RobotState)
    bad_shape = s.model_copy()
    object.__setattr__(bad_shape, "q", np.zeros(6))
    with pytest.raises(DecodeError, match="shape"):
        codec.decode(codec.encode(bad_shape), m.RobotState)
    assert codec.decode(good, m.RobotState)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nan_or_inf_in_pose_and_arrays(value):
    s = state()
    obj = _raw(s)
    obj["ee_pose"]["position"] = [value, 0.0, 0.0]
    with pytest.raises(DecodeError):
        codec.decode(_pack(obj), m.RobotState)
    bad = s.model_copy()
    q = np.zeros(7)
    q[3] = value
    object.__setattr__(bad, "q", q)
    with pytest.raises(DecodeError, match="NaN or inf"):
        codec.decode(codec.encode(bad), m.RobotState)


def test_array_over_its_bound():
    big = m.HandObjectClouds.model_construct(
        header=m.Header(stamp_ns=1), hand_points=np.zeros((m.MAX_POINTS + 1, 3), np.float32),
        object_points=np.zeros((1, 3), np.float32), palm=m.Pose(position=(0, 0, 0)))
    with pytest.raises(DecodeError, match="bound"):
        codec.decode(codec.encode(big), m.HandObjectClouds)


def test_corrupt_array_payload():
    obj = _raw(state())
    ext = obj["q"]
    obj["q"] = msgpack.ExtType(ext.code, ext.data[:-3])
    with pytest.raises(DecodeError, match="bytes"):
        codec.decode(_pack(obj), m.RobotState)


def test_mismatched_lengths_and_registration():
    gs = sample_messages()[5]
    obj = _raw(gs)
    obj["scores"] = codec._pack_array(np.ones(2, np.float32))
    with pytest.raises(DecodeError, match="scores"):
        codec.decode(_pack(obj), m.GraspSet)
    frame = rgbd()
    obj = _raw(frame)
    obj["depth"] = codec._pack_array(np.zeros((3, 3), np.uint16))
    with pytest.raises(DecodeError, match="registered"):
        codec.decode(_pack(obj), m.RgbdFrame)
