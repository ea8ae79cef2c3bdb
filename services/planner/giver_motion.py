"""Motion of the giver's hand from noisy body tracking: is the palm still, is the forearm turning.

Where it sits: `task.TaskModel` feeds both detectors every fresh palm observation; the world
predicates ``presented`` (the approach may start) and ``turning`` (the approach holds off) come
from them. Pure numpy over stamped samples; nothing here knows about messages or the bus.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class StillnessDetector:
    """The palm is still when its speed stayed under ``speed_mps`` for ``hold_s``.

    The speed is the least-squares velocity of the palm positions over the last ``window_s``
    (a straight line fitted through every sample, not the displacement between two of them):
    body tracking is noisy (about 1 cm per frame at 15 Hz), and a two-sample displacement over
    0.2 s read such jitter as 5-10 cm/s, so a hand held still for 10 s was never "still". The
    fit's noise falls with the window's length to the power 1.5; with a window of at least
    ``hold_s`` a speed under the threshold is a mean speed under it over at least ``hold_s``,
    which is the rule (the still time counts from the window's first sample).
    """

    def __init__(self, speed_mps: float = 0.02, hold_s: float = 0.5, window_s: float = 1.0):
        self.speed_mps, self.hold_ns, self.window_ns = speed_mps, int(hold_s * 1e9), int(window_s * 1e9)
        self._hist: deque[tuple[int, np.ndarray]] = deque()
        self._still_since: int | None = None
        self.speed: float | None = None

    def reset(self) -> None:
        self._hist.clear()
        self._still_since = None
        self.speed = None

    def update(self, stamp_ns: int, position) -> bool:
        p = np.asarray(position, dtype=float)
        if self._hist and stamp_ns <= self._hist[-1][0]:
            return self.still(stamp_ns)
        self._hist.append((stamp_ns, p))
        while len(self._hist) > 2 and self._hist[0][0] < stamp_ns - self.window_ns:
            self._hist.popleft()
        t0 = self._hist[0][0]
        # enough history: the window (or hold_s, if shorter) spanned, less a frame's slack
        need_ns = min(self.window_ns, self.hold_ns) * 9 // 10
        if len(self._hist) < 3 or stamp_ns - t0 < need_ns:
            self.speed = None  # not enough history to say
            self._still_since = None
            return False
        t = np.array([h[0] for h in self._hist], dtype=np.float64) * 1e-9
        x = np.array([h[1] for h in self._hist])
        t -= t.mean()
        v = (t[:, None] * (x - x.mean(axis=0))).sum(axis=0) / float((t * t).sum())
        self.speed = float(np.linalg.norm(v))
        if self.speed < self.speed_mps:
            if self._still_since is None:
                self._still_since = t0
        else:
            self._still_since = None
        return self.still(stamp_ns)

    def still(self, now_ns: int) -> bool:
        return self._still_since is not None and now_ns - self._still_since >= self.hold_ns


class TurnDetector:
    """The forearm is turning when its direction (the palm frame's x), averaged over the last
    ``recent_s``, is more than ``angle_deg`` away from its average over the ``reference_s``
    before that; it counts as turning for ``hold_s`` after the last such frame.

    Averages, because the direction comes from two tracked keypoints 8 cm apart, each with
    about 1.5 cm of noise: it swings by 15-20 degrees from frame to frame on a still hand. A
    mean of 4 frames (0.25 s at 15 Hz) against one of 15 differs by 7 degrees (median) and
    25 at most in 2000 frames of a still hand with 19 degrees of noise per frame; a 90-degree
    turn in 0.8 s passes 30 degrees 0.3-0.45 s in (tests/planner/test_task.py). The palm's position does not tell: it stays put while the arm turns about it.
    """

    def __init__(self, angle_deg: float = 30.0, recent_s: float = 0.25, reference_s: float = 1.0,
                 hold_s: float = 0.5):
        self.recent_ns, self.reference_ns = int(recent_s * 1e9), int(reference_s * 1e9)
        self.hold_ns = int(hold_s * 1e9)
        self.max_rad = np.radians(angle_deg) if angle_deg > 0 else None
        self._hist: deque[tuple[int, np.ndarray]] = deque()
        self._turned_ns: int | None = None
        self.angle_rad: float | None = None

    def reset(self) -> None:
        self._hist.clear()
        self._turned_ns = None
        self.angle_rad = None

    def update(self, stamp_ns: int, axis) -> bool:
        if self.max_rad is None:
            return False
        a = np.asarray(axis, dtype=float)
        n = float(np.linalg.norm(a))
        if n < 1e-9 or (self._hist and stamp_ns <= self._hist[-1][0]):
            return self.turning(stamp_ns)
        self._hist.append((stamp_ns, a / n))
        split = stamp_ns - self.recent_ns
        while self._hist and self._hist[0][0] <= split - self.reference_ns:
            self._hist.popleft()
        recent = [v for t, v in self._hist if t > split]
        before = [v for t, v in self._hist if t <= split]
        self.angle_rad = None
        if len(recent) >= 3 and len(before) >= 5:
            m1, m0 = np.mean(recent, axis=0), np.mean(before, axis=0)
            cos = float(m1 @ m0) / max(float(np.linalg.norm(m1) * np.linalg.norm(m0)), 1e-12)
            self.angle_rad = float(np.arccos(np.clip(cos, -1.0, 1.0)))
            if self.angle_rad > self.max_rad:
                self._turned_ns = stamp_ns
                # the reference starts over from here: a turn that goes on is seen again
                # against it, and once the arm stops the old direction no longer counts
                while self._hist and self._hist[0][0] <= split:
                    self._hist.popleft()
        return self.turning(stamp_ns)

    def turning(self, now_ns: int) -> bool:
        return self._turned_ns is not None and now_ns - self._turned_ns <= self.hold_ns


def hand_cloud_axis(points: np.ndarray, previous: np.ndarray | None = None, min_points: int = 50,
                    max_points: int = 600) -> np.ndarray | None:
    """The principal axis (unit, (3,)) of the hand cloud, or None with fewer than ``min_points``.

    The hand and the forearm stub inside the crop are longer than they are wide, so the axis
    follows the forearm's direction as the giver turns the object, from the camera's frames
    rather than the body tracker's keypoints. An axis has no sign: it is turned to agree with
    ``previous`` (else its largest component is made positive), so that averages over frames
    in `TurnDetector` mean something. A fixed stride thins large clouds (no randomness).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < min_points:
        return None
    pts = pts[:: max(1, len(pts) // max_points)]
    centred = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axis = vt[0]
    if previous is not None:
        if float(axis @ np.asarray(previous, dtype=np.float64)) < 0.0:
            axis = -axis
    elif axis[int(np.argmax(np.abs(axis)))] < 0.0:
        axis = -axis
    return axis
