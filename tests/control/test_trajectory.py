"""The ruckig stage: every sample of every stream within the Panda's (and FR3's) limits."""

import numpy as np
import pytest

from common.robot.limits import FR3, PANDA
from services.control.config import InterpConfig
from services.control.trajectory import Interpolator, Setpoint, check_stream, plan_through

DT = 0.001


def _stream(ip: Interpolator, fn, n: int):
    out = [ip.setpoint]
    for _ in range(n):
        out.append(fn())
    return np.array([s.q for s in out]), np.array([s.dq for s in out]), np.array([s.ddq for s in out])


@pytest.mark.parametrize("robot", [PANDA, FR3], ids=["panda", "fr3"])
def test_random_velocity_targets_stay_within_limits(robot):
    rng = np.random.default_rng(1)
    ip = Interpolator(robot)
    ip.reset(robot.q_home)
    samples = []
    for _ in range(15):  # a new random target velocity every 150 ms, full range
        vt = rng.uniform(-1.2, 1.2, 7) * robot.v_max
        q, dq, ddq = _stream(ip, lambda: ip.track_velocity(vt, DT, 0.004), 150)
        samples.append((q[1:], dq[1:], ddq[1:]))
    q = np.concatenate([s[0] for s in samples])
    rep = check_stream(q, DT, robot, np.concatenate([s[1] for s in samples]), np.concatenate([s[2] for s in samples]))
    assert rep.ok, rep
    assert rep.velocity_ratio > 0.5  # it did move fast: the check is not vacuous


def test_velocity_tracking_keeps_clear_of_position_limits():
    ip = Interpolator(PANDA)
    q0 = PANDA.q_home.copy()
    q0[0] = PANDA.q_max[0] - 0.3
    ip.reset(q0)
    q, dq, ddq = _stream(ip, lambda: ip.track_velocity(np.full(7, 5.0), DT), 2000)  # drive into the limits
    rep = check_stream(q, DT, PANDA, dq, ddq)
    assert rep.ok, rep
    assert np.all(q <= PANDA.q_max) and np.all(q >= PANDA.q_min)


@pytest.mark.parametrize("robot", [PANDA, FR3], ids=["panda", "fr3"])
def test_brake_from_full_speed_is_jerk_limited_and_stops(robot):
    ip = Interpolator(robot)
    cfg = InterpConfig()
    ip.reset(robot.q_mid, dq=robot.v_max * cfg.velocity_scale * np.array([1, -1, 1, -1, 1, -1, 1]))
    t_brake = ip.braking_time()
    q, dq, ddq = _stream(ip, lambda: ip.brake(DT), int(t_brake / DT) + 5)
    assert ip.at_rest()
    assert np.allclose(dq[-1], 0) and np.allclose(ddq[-1], 0)
    # the stream starts moving at full speed: include the motion before the brake in the check
    pre = q[0] - dq[0] * DT * np.arange(3, 0, -1)[:, None]
    rep = check_stream(np.vstack([pre, q]), DT, robot)
    assert rep.position_ok and rep.acceleration_ratio <= 1.0 and rep.jerk_ratio <= 1.0, rep
    assert 0.05 < t_brake < 1.0


def test_chained_segments_pass_every_point_and_end_at_rest():
    rng = np.random.default_rng(2)
    ip = Interpolator(PANDA)
    pts = PANDA.q_home + np.cumsum(rng.uniform(-0.05, 0.05, (20, 7)), axis=0)
    chain = plan_through(pts, ip.lim, start=Setpoint(PANDA.q_home.copy(), np.zeros(7), np.zeros(7)))
    assert len(chain.segments) == 20
    for k, s in enumerate(chain.segments):  # each segment ends on its point
        p, _, _ = s.at_time(s.duration)
        assert np.allclose(p, pts[k], atol=1e-6)
    t, q, dq, ddq = chain.sample(DT)
    rep = check_stream(q, DT, PANDA, dq, ddq)
    assert rep.ok, rep
    assert np.allclose(dq[-1], 0) and np.allclose(q[-1], pts[-1], atol=1e-6)
    # passes through: intermediate points are crossed moving, not stopped at
    mid = chain.starts[10]
    _, v_mid, _ = chain.at_time(mid)
    assert np.linalg.norm(v_mid) > 1e-3
