"""Is the reactive approach to the standoff getting anywhere?

Where it sits: `planner.Planner.tick` feeds it the standoff error of every approach tick. Control
approaches a standoff with RMPflow, a local policy in task space: it does not follow the joint
path the checks found, and it can settle short of the target where its joint-limit and
collision terms balance the attractor (seen: the arm held 5-32 cm from a newspaper's, a
letter's and a pillow's standoffs for 20 s with a wrist joint within 0.1 rad of its limit, and
the episode timed out; the checks had found a straight joint path to an IK solution in another
branch). When the error has not fallen by ``min_progress_m`` over ``window_s``, the planner hands
control that checked joint path instead (``follow_path``) until the arm is at its end.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable


class ApproachProgress:
    """Stall detector over one grasp's approach: the error (m) must keep falling."""

    def __init__(self, window_s: float, min_progress_m: float) -> None:
        self.window_s = float(window_s)
        self.min_progress_m = float(min_progress_m)
        self._key: Hashable | None = None
        self._hist: deque[tuple[float, float]] = deque()

    def reset(self) -> None:
        self._key = None
        self._hist.clear()

    def update(self, t_s: float, key: Hashable, error_m: float) -> bool:
        """Add this tick's error for the grasp ``key``; True when the approach has stalled: the
        samples span ``window_s`` and the error now is within ``min_progress_m`` of the largest
        in that window. A new key starts a new window."""
        if self.window_s <= 0.0:
            return False
        if key != self._key:
            self.reset()
            self._key = key
        self._hist.append((float(t_s), float(error_m)))
        # keep one sample at or before the window's start, so the span can reach window_s
        while len(self._hist) > 1 and self._hist[1][0] <= t_s - self.window_s:
            self._hist.popleft()
        if t_s - self._hist[0][0] < self.window_s - 1e-9:
            return False
        worst = max(e for _, e in self._hist)
        return worst - float(error_m) < self.min_progress_m
