"""The time every service lives in: the wall clock, or the sim's clock (DESIGN "Clock and simulation").

With ``--sim-time`` a service takes its rates, deadlines and stamps from ``handover/<cell>/clock``
(ROS's use_sim_time idea): `SimClock.now_ns()` is the newest sim stamp received, and sleeping
waits for the sim to get there, so a sim running at half real time slows every loop with it.
With wall time, stamps are `time.time_ns()` (synchronised across machines by chrony, deploy/).
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod

from common import messages as m


class Clock(ABC):
    @abstractmethod
    def now_ns(self) -> int: ...

    @abstractmethod
    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        """Sleep until the clock reads t_ns; False if `stop` was set first."""

    def now_s(self) -> float:
        return self.now_ns() * 1e-9

    @property
    def epoch(self) -> int:
        """Counts the times this clock went backwards (a new sim world, a replay looping): what
        was stamped before belongs to another timeline. The wall clock never does."""
        return 0

    def header(self, seq: int = 0, frame_id: str = "base", source_stamp_ns: int | None = None) -> m.Header:
        return m.Header(stamp_ns=self.now_ns(), seq=seq, frame_id=frame_id, source_stamp_ns=source_stamp_ns)


class WallClock(Clock):
    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        while True:
            left = (t_ns - time.time_ns()) * 1e-9
            if stop is not None and stop.is_set():
                return False
            if left <= 0:
                return True
            if stop is not None:
                if stop.wait(min(left, 0.05)):
                    return False
            else:
                time.sleep(min(left, 0.05))


class SimClock(Clock):
    """Driven by Clock messages; `feed` is called from the bus callback."""

    def __init__(self) -> None:
        self._t = 0
        self._epoch = 0
        self._started = False
        self.rtf = 0.0
        self._cond = threading.Condition()

    @property
    def epoch(self) -> int:
        return self._epoch

    def feed(self, msg: m.Clock) -> None:
        with self._cond:
            if msg.header.stamp_ns < self._t:
                # The sim restarted (new episode world or replay loop): follow it back, and wake
                # every sleeper, whose deadline lies in the old timeline.
                self._t = msg.header.stamp_ns
                self._epoch += 1
            self._t = max(self._t, msg.header.stamp_ns)
            self._started = True
            self.rtf = msg.rtf
            self._cond.notify_all()

    @property
    def started(self) -> bool:
        return self._started

    def now_ns(self) -> int:
        with self._cond:
            return self._t

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        with self._cond:
            epoch = self._epoch
            while self._t < t_ns and self._epoch == epoch:
                if stop is not None and stop.is_set():
                    return False
                # Wake at least every 50 ms of wall time to see `stop` even when the sim stalls.
                self._cond.wait(0.05)
            return True


class Rate:
    """Fixed-rate loop on a clock; resynchronises instead of bursting after a long step."""

    def __init__(self, clock: Clock, hz: float):
        if hz <= 0:
            raise ValueError("rate must be positive")
        self.clock = clock
        self.period_ns = int(1e9 / hz)
        self._next = clock.now_ns() + self.period_ns
        self.overruns = 0

    def sleep(self, stop: threading.Event | None = None) -> bool:
        ok = self.clock.sleep_until(self._next, stop)
        now = self.clock.now_ns()
        self._next += self.period_ns
        if now > self._next:
            self.overruns += 1
            self._next = now + self.period_ns
        elif now < self._next - 2 * self.period_ns:
            # the clock went back (SimClock.epoch): restart the schedule on the new timeline
            # instead of sleeping until it reaches where the old one was
            self._next = now + self.period_ns
        return ok
