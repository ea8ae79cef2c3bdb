"""Simulated body tracking of the giver's hand, after the Azure Kinect body tracker.

Sits between the world (ground-truth keypoints of services/sim/human.py) and the camera/body
publisher of the sim service. The paper used the Kinect body tracker's wrist, hand, hand-tip and
thumb joints to find the hand (it crops 20 cm around the palm); we add the elbow (the same
tracker gives it) for the forearm's direction. What matters downstream is
that the tracker is late, noisy and sometimes loses the hand:

- frames at `rate_hz` (15 Hz), each stamped with its capture time but delivered `latency_s`
  later (users report about 0.2 s);
- Gaussian noise per keypoint, larger on the hand tip, thumb and elbow; one shared offset per frame
  on top (the tracker fits a skeleton, so joints err together);
- dropouts as a two-state Markov chain (lose the hand with `dropout_start` per frame, find it
  again with `dropout_end`), and no tracking when the palm is outside the camera's view.

Pure: no zenoh, no MuJoCo; positions in, observations out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from common.messages import BODY_JOINTS, Intrinsics
from services.sim.config import BodyTrackingConfig

_CONFIDENCE = {"wrist": 0.9, "palm": 0.9, "hand_tip": 0.6, "thumb": 0.6, "elbow": 0.8}


@dataclass(frozen=True)
class BodyObservation:
    capture_s: float  # when the camera saw it (the message stamp)
    deliver_s: float  # when the tracker hands it out (capture + latency)
    tracked: bool
    keypoints: dict[str, tuple[np.ndarray, float]]  # joint -> (position in camera frame, confidence)


class BodyTrackerSim:
    def __init__(self, cfg: BodyTrackingConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        # the elbow draws its noise from its own stream (spawning does not advance ``rng``), so
        # the other joints' noise, and every run's giver, is the same as before it was tracked
        self.elbow_rng = rng.spawn(1)[0]
        self.period = 1.0 / cfg.rate_hz
        self.next_capture = 0.0
        self.lost = False
        self._pending: deque[BodyObservation] = deque()

    def due(self, t_s: float) -> bool:
        return t_s + 1e-9 >= self.next_capture

    def capture(self, t_s: float, keypoints_base: dict[str, np.ndarray], T_base_cam: np.ndarray,
                intrinsics: Intrinsics) -> None:
        """Observe the true keypoints (base frame) at capture time t_s; delivered later."""
        self.next_capture += self.period
        if self.next_capture <= t_s:  # fell behind (e.g. a long pause): resynchronise
            self.next_capture = t_s + self.period
        cfg, rng = self.cfg, self.rng
        R, p = T_base_cam[:3, :3], T_base_cam[:3, 3]
        cam = {k: R.T @ (np.asarray(v, float) - p) for k, v in keypoints_base.items() if k in BODY_JOINTS}
        palm = cam.get("palm")
        visible = palm is not None and palm[2] > 0.25
        if visible:
            u = intrinsics.fx * palm[0] / palm[2] + intrinsics.cx
            v = intrinsics.fy * palm[1] / palm[2] + intrinsics.cy
            visible = 0 <= u < intrinsics.width and 0 <= v < intrinsics.height
        self.lost = (rng.random() >= cfg.dropout_end) if self.lost else (rng.random() < cfg.dropout_start)
        tracked = bool(visible and not self.lost)
        kps: dict[str, tuple[np.ndarray, float]] = {}
        if tracked:
            shared = rng.normal(0.0, cfg.noise_m * 0.5, 3)
            for name in BODY_JOINTS:
                if name not in cam:
                    continue
                std = {"hand_tip": cfg.tip_noise_m, "thumb": cfg.tip_noise_m, "elbow": cfg.elbow_noise_m}.get(name, cfg.noise_m)
                r = self.elbow_rng if name == "elbow" else rng
                pos = cam[name] + shared + r.normal(0.0, std, 3)
                conf = float(np.clip(_CONFIDENCE[name] + r.normal(0.0, 0.05), 0.05, 1.0))
                kps[name] = (pos, conf)
        self._pending.append(BodyObservation(t_s, t_s + cfg.latency_s, tracked, kps))

    def ready(self, t_s: float) -> list[BodyObservation]:
        """Observations whose delivery time has come, oldest first."""
        out = []
        while self._pending and self._pending[0].deliver_s <= t_s + 1e-9:
            out.append(self._pending.popleft())
        return out
