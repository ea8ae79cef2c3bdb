"""Temporal grasp refinement: the paper's Metropolis-Hastings step over consecutive frames (eq. 1).

Where it sits: `services/grasping/pipeline.py` calls `refine_step` once per object cloud with the
grasp set kept from the previous frame; the service publishes the result. Pure numpy: the
evaluator, the hand-collision test and the sampler come in as callables, so the same step runs
with the analytic evaluator, 6-DOF GraspNet's evaluator or a test's stub.

One step, for every grasp g of the last set:
  1. g' = g + dT, dT uniform in [-perturb_m, perturb_m]^3 (base frame), rotation unchanged;
  2. f(g) and f(g') on the NEW cloud; keep g' with probability min(f(g') / f(g), 1)
     (f(g) floored at `eps`, as the original 6-DOF GraspNet code does), else keep g; an
     `acceptance_power` above 1 tempers the ratio (see RefineParams); (ours) with
     `hand_frames_to_drop` above 1, a g' that touches the hand cloud is never kept;
  3. drop grasps that collided with the hand cloud on `hand_frames_to_drop` consecutive clouds
     (1: at once, the paper) and grasps whose score stayed below `min_score` for
     `low_frames_to_drop` consecutive clouds (they no longer grasp anything: the object moved
     away from them). One low frame is usually a noise point in the gripper or a hole in the
     cloud: dropping the best grasp on it was the main cause of the best grasp jumping on a still
     object (bench/grasping.py jitter). Likewise one frame's hand cloud flickers at its edges
     (segmentation): a grasp that touches it is held back from publishing on that frame
     (`GraspState.hand_free`) but keeps its id, unless the touch lasts;
  4. when fewer than `resample_below` survive, top the set up to `n_grasps` from the sampler
     (fast hand motion), giving the new grasps fresh ids.
Ids are stable: a grasp keeps its id through accepted perturbations for as long as it survives.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

# score(poses (N,4,4)) -> (scores (N,), widths (N,)) on the current frame's clouds
ScoreFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
# hand_collision(poses (N,4,4)) -> (N,) bool, True where the gripper touches the hand cloud
HandFn = Callable[[np.ndarray], np.ndarray]
# sample(n, rng) -> (poses (M,4,4), scores (M,), widths (M,)), M <= n, already hand-free
SampleFn = Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class GraspState:
    """A grasp set: hand-frame poses in base, evaluator scores, opening widths, stable ids, and
    per grasp how many consecutive clouds it has scored below `min_score` and how many its
    gripper has touched the hand cloud on (None: zero for all)."""

    poses: np.ndarray
    scores: np.ndarray
    widths: np.ndarray
    ids: np.ndarray
    low_frames: np.ndarray | None = None
    hand_frames: np.ndarray | None = None

    @property
    def lows(self) -> np.ndarray:
        return np.zeros(len(self.ids), np.int64) if self.low_frames is None else self.low_frames

    @property
    def hands(self) -> np.ndarray:
        return np.zeros(len(self.ids), np.int64) if self.hand_frames is None else self.hand_frames

    def hand_free(self) -> "GraspState":
        """The grasps clear of the hand on the last cloud, order kept: what may be published."""
        return self if self.hand_frames is None else self.take(self.hand_frames == 0)

    @staticmethod
    def empty() -> "GraspState":
        return GraspState(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, idx: np.ndarray) -> "GraspState":
        return GraspState(self.poses[idx], self.scores[idx], self.widths[idx], self.ids[idx], self.lows[idx],
                          self.hands[idx])

    def concat(self, other: "GraspState") -> "GraspState":
        return GraspState(
            np.concatenate([self.poses, other.poses]), np.concatenate([self.scores, other.scores]),
            np.concatenate([self.widths, other.widths]), np.concatenate([self.ids, other.ids]),
            np.concatenate([self.lows, other.lows]), np.concatenate([self.hands, other.hands]),
        )

    def sorted(self) -> "GraspState":
        """Best first; equal scores keep the older (smaller) id first, so ties do not flicker."""
        return self.take(np.lexsort((self.ids, -self.scores)))

    def transformed(self, T: np.ndarray) -> "GraspState":
        """The set moved rigidly by T (4x4, applied on the left: poses in the same frame)."""
        return replace(self, poses=np.einsum("ij,njk->nik", T, self.poses))


@dataclass(frozen=True)
class RefineParams:
    n_grasps: int = 200
    perturb_m: float = 0.02
    min_score: float = 0.05
    resample_below: int = 100
    # Sampling costs several times a refinement step, and a set that stays small (a small or
    # half-hidden object gives few valid grasps) would otherwise resample on every frame. Below
    # resample_min survivors it resamples at once (fast hand motion wiped the set); between
    # resample_min and resample_below at most every resample_every frames.
    resample_min: int = 10
    resample_every: int = 1
    eps: float = 1e-4
    # 1.0 is eq. 1 exactly. Above 1 the chain targets f^power instead of f (tempered MH): it
    # stays nearer the evaluator's maxima, so a still object gives a still best grasp.
    acceptance_power: float = 1.0
    # consecutive clouds below min_score before a grasp is dropped (1: on the first low cloud)
    low_frames_to_drop: int = 1
    # consecutive clouds touching the hand before a grasp is dropped (1: at once, the paper);
    # until then it is kept, refined and not published (GraspState.hand_free)
    hand_frames_to_drop: int = 1


@dataclass(frozen=True)
class RefineResult:
    state: GraspState
    next_id: int
    accepted: int
    dropped_hand: int
    dropped_low: int
    resampled: int


def mh_accept(f_old: np.ndarray, f_new: np.ndarray, u: np.ndarray, eps: float = 1e-4,
              power: float = 1.0) -> np.ndarray:
    """Eq. 1: accept g' when u <= min(f(g') / f(g), 1), u ~ U[0, 1); f(g) floored at eps.

    A better (or equal) grasp is always accepted, a worse one with probability f(g') / f(g)
    (with power != 1: (f(g') / f(g)) ** power).
    """
    ratio = np.asarray(f_new, np.float64) / np.maximum(np.asarray(f_old, np.float64), eps)
    if power != 1.0:
        ratio = ratio ** power
    return np.asarray(u) <= np.minimum(ratio, 1.0)


def perturb(poses: np.ndarray, rng: np.random.Generator, perturb_m: float) -> np.ndarray:
    """Translation uniform in [-perturb_m, perturb_m] per axis of the base frame; rotation kept."""
    out = poses.copy()
    out[:, :3, 3] += rng.uniform(-perturb_m, perturb_m, size=(len(poses), 3))
    return out


def refine_step(
    state: GraspState,
    score: ScoreFn,
    hand_collision: HandFn,
    sample: SampleFn,
    rng: np.random.Generator,
    params: RefineParams,
    next_id: int,
    frames_since_resample: int = 1 << 30,
) -> RefineResult:
    """One Metropolis-Hastings step of the whole set on a new frame (see the module docstring)."""
    accepted = 0
    if len(state):
        cand = perturb(state.poses, rng, params.perturb_m)
        # One evaluator call for old and new grasps: learned evaluators batch them together.
        s, w = score(np.concatenate([state.poses, cand]))
        n = len(state)
        f_old, f_new, w_old, w_new = s[:n], s[n:], w[:n], w[n:]
        acc = mh_accept(f_old, f_new, rng.random(n), params.eps, params.acceptance_power)
        if params.hand_frames_to_drop > 1 and acc.any():
            # (ours, with the hold-back) a perturbation into the hand is refused: the grasp stays
            # where it was, so it touches the hand only when the hand came to it, and a grasp
            # beside a still hand does not blink in and out of the published set. Only the
            # perturbations eq. 1 would take are tested.
            acc[acc] &= ~np.asarray(hand_collision(cand[acc]), bool)
        accepted = int(acc.sum())
        state = GraspState(
            np.where(acc[:, None, None], cand, state.poses),
            np.where(acc, f_new, f_old),
            np.where(acc, w_new, w_old),
            state.ids.copy(),
            state.lows,
            state.hands,
        )
    dropped_hand = dropped_low = 0
    if len(state):
        hit = np.asarray(hand_collision(state.poses), bool)
        lows = np.where(state.scores < params.min_score, state.lows + 1, 0)
        hands = np.where(hit, state.hands + 1, 0)
        state = replace(state, low_frames=lows, hand_frames=hands)
        gone_hand = hands >= max(params.hand_frames_to_drop, 1)
        low = ~gone_hand & (lows >= max(params.low_frames_to_drop, 1))
        dropped_hand, dropped_low = int(gone_hand.sum()), int(low.sum())
        state = state.take(~(gone_hand | low))
    resampled = 0
    due = frames_since_resample >= params.resample_every or len(state) < params.resample_min
    if len(state) < params.resample_below and due:
        p, s, w = sample(params.n_grasps - len(state), rng)
        if len(p):
            ids = np.arange(next_id, next_id + len(p), dtype=np.int64)
            next_id += len(p)
            state = state.concat(GraspState(np.asarray(p, np.float64), np.asarray(s, np.float64),
                                            np.asarray(w, np.float64), ids))
            resampled = len(p)
    return RefineResult(state.sorted(), next_id, accepted, dropped_hand, dropped_low, resampled)
