"""The daemon skeleton as a real process: health, metrics at 1 Hz, clean exit on SIGINT/SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from common import messages as m
from tests.support import wait_for

DAEMON = """
import sys
from common.service import Service, run_service
from common import messages as m

class Echo(Service):
    name = "echo"
    def setup(self):
        self.inp = self.bus.subscribe("robot/state", m.RobotState)
        self.out = self.bus.publisher("control/status", m.ControlStatus)
    def step(self):
        s = self.inp.take()
        if s is not None:
            self.metrics.count("states")
            self.out.put(m.ControlStatus(header=self.header("status"), mode="echo", state="idle",
                                         reason=str(s.header.seq)))

sys.exit(run_service(Echo, sys.argv[1:]))
"""


def _state(i: int) -> m.RobotState:
    import numpy as np

    return m.RobotState(header=m.Header(stamp_ns=i, seq=i), q=np.zeros(7), dq=np.zeros(7),
                        gripper_width=0.0, ee_pose=m.Pose(position=(0, 0, 0)))


def test_daemon_runs_reports_metrics_and_exits_on_signals(bus, zenoh_config_file, cell):
    status = bus.subscribe("control/status", m.ControlStatus)
    metrics = bus.subscribe("metrics/echo", m.ServiceMetrics)
    pub = bus.publisher("robot/state", m.RobotState)
    for sig in (signal.SIGINT, signal.SIGTERM):
        proc = subprocess.Popen([sys.executable, "-c", DAEMON, "--zenoh-config", str(zenoh_config_file),
                                 "--cell", cell, "--set", "rate_hz=50"])
        try:
            assert wait_for(lambda: "echo" in bus.live_services(timeout=0.3), 15)
            pub.put(_state(7))
            got = wait_for(lambda: status.take(), 5)
            while got is None or got.reason != "7":
                pub.put(_state(7))
                got = status.wait(1.0) or got
            met = metrics.wait(3.0)
            assert met is not None and met.service == "echo" and met.loop_hz > 10
            proc.send_signal(sig)
            t0 = time.monotonic()
            assert proc.wait(5) == 0
            assert time.monotonic() - t0 < 1.5
        finally:
            proc.kill()
            proc.wait()


def test_sigusr1_prints_every_threads_stack_and_the_daemon_goes_on(bus, zenoh_config_file, cell, tmp_path):
    log = open(tmp_path / "echo.log", "wb")
    proc = subprocess.Popen([sys.executable, "-c", DAEMON, "--zenoh-config", str(zenoh_config_file),
                             "--cell", cell, "--set", "rate_hz=50"], stderr=log)
    try:
        assert wait_for(lambda: "echo" in bus.live_services(timeout=0.3), 15)
        proc.send_signal(signal.SIGUSR1)
        text = lambda: (tmp_path / "echo.log").read_text(errors="replace")  # noqa: E731
        assert wait_for(lambda: "Current thread" in text() or "Thread 0x" in text(), 10), text()
        assert "metrics" in text() or "_metrics_loop" in text()  # the other threads are there too
        assert proc.poll() is None  # still running
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
    finally:
        proc.kill()
        proc.wait()
        log.close()


def test_bad_config_is_a_clear_error(zenoh_config_file, cell):
    out = subprocess.run([sys.executable, "-c", DAEMON, "--set", "rate_hz=-3"], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 2 and "rate_hz" in out.stderr


def test_a_bus_close_that_hangs_does_not_hold_a_stopping_daemon(caplog):
    """zenoh's session close can block for seconds; the daemon waits a bounded time and says so."""
    import threading

    from common.service import _close_bus

    release, finished = threading.Event(), threading.Event()

    class StuckBus:
        def close(self):
            release.wait(30.0)
            finished.set()

    with caplog.at_level("WARNING"):
        _close_bus(StuckBus(), 0.3)
    closed_before_return = finished.is_set()
    release.set()
    assert not closed_before_return  # it returned while the close still hung
    assert "did not close" in caplog.text
