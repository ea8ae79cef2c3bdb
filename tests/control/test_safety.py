"""Command validation and the latching stop logic, without a controller."""

import numpy as np

from common import messages as m
from common.robot.limits import PANDA
from services.control.config import SafetyConfig
from services.control.safety import SafetyMonitor, validate_command

CFG = SafetyConfig()
NOW = 5 * 10**9


def _cmd(mode="track_pose", **kw):
    kw.setdefault("target", m.Pose(position=(0.5, 0.0, 0.4), quaternion=(0.0, 1.0, 0.0, 0.0)))
    return m.MotionCommand(header=m.Header(stamp_ns=NOW), mode=mode, deadline_ns=NOW + 200_000_000, **kw)


def test_good_command_is_accepted():
    assert validate_command(_cmd(), PANDA, CFG, NOW) is None


def test_nan_built_in_process_is_rejected():
    bad = _cmd().model_copy(update={"target": m.Pose.model_construct(position=(np.nan, 0.0, 0.4),
                                                                      quaternion=(1.0, 0.0, 0.0, 0.0))})
    assert validate_command(bad, PANDA, CFG, NOW).code == "nan"
    path = np.tile(PANDA.q_home, (3, 1))
    path[1, 2] = np.inf
    bad = m.MotionCommand.model_construct(header=m.Header(stamp_ns=NOW), mode="follow_path", path=path,
                                          target=None, retreat=None, obstacles=None, gripper="keep",
                                          deadline_ns=NOW + 10**8, grasp_id=None)
    assert validate_command(bad, PANDA, CFG, NOW).code == "nan"


def test_limits_workspace_and_missing_fields_are_rejected():
    path = np.tile(PANDA.q_home, (3, 1))
    path[2, 3] = PANDA.q_max[3] + 0.1
    assert validate_command(_cmd("follow_path", path=path), PANDA, CFG, NOW).code == "path_limits"
    jump = np.tile(PANDA.q_home, (2, 1))
    jump[1, 0] += 1.0
    assert validate_command(_cmd("follow_path", path=jump), PANDA, CFG, NOW).code == "path_jump"
    far = m.Pose(position=(2.0, 0.0, 0.4))
    assert validate_command(_cmd(target=far), PANDA, CFG, NOW).code == "workspace"
    assert validate_command(_cmd(target=None), PANDA, CFG, NOW).code == "missing_target"
    assert validate_command(_cmd("grasp_line"), PANDA, CFG, NOW).code == "missing_retreat"
    assert validate_command(_cmd(), PANDA, CFG, NOW + 300_000_000).code == "stale"
    assert validate_command(_cmd(), PANDA, CFG, NOW - 50_000_000).code == "future"


def test_watchdog_fires_after_200_ms_and_resumes_only_on_a_newer_command():
    s = SafetyMonitor(CFG)
    assert s.check(NOW).code == "no_command"
    s.command(NOW)
    s.state(NOW)
    assert s.check(NOW + 10**6) is None
    s.state(NOW + 199_000_000)
    assert s.check(NOW + 199_000_000) is None
    s.state(NOW + 201_000_000)
    stop = s.check(NOW + 201_000_000)
    assert stop.code == "command_timeout" and not s.watchdog_ok
    s.command(NOW + 150_000_000)  # older than the stop: does not resume
    assert s.check(NOW + 202_000_000) is not None
    s.command(NOW + 203_000_000)
    s.state(NOW + 203_000_000)
    assert s.check(NOW + 203_000_000) is None


def test_estop_latches_until_release_and_a_fresh_command():
    s = SafetyMonitor(CFG)
    s.command(NOW); s.state(NOW)
    s.estop(True, NOW + 1, "test")
    s.command(NOW + 2)
    assert s.check(NOW + 3).code == "estop"
    s.estop(False, NOW + 4)
    assert s.check(NOW + 5) is not None  # released, still waiting for a fresh command
    s.command(NOW + 6); s.state(NOW + 6)
    assert s.check(NOW + 7) is None


def test_stale_state_and_workspace_exit_stop():
    s = SafetyMonitor(CFG)
    s.command(NOW); s.state(NOW)
    assert s.check(NOW + 21_000_000).code == "state_stale"
    s = SafetyMonitor(CFG)
    s.command(NOW); s.state(NOW)
    assert s.check(NOW, tcp=np.array([0.5, 0.0, 0.4])) is None
    assert s.check(NOW, tcp=np.array([0.5, 0.0, 2.0])).code == "workspace"
    s.command(NOW + 1)  # a fresh command may bring it back in: not re-triggered while outside
    assert s.check(NOW + 1, tcp=np.array([0.5, 0.0, 1.9])) is None
