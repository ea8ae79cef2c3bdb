"""The grasping pipeline of one object in hand, frame after frame: pure, no bus.

Where it sits: `service.py` feeds it every perception/clouds message; `bench/grasping.py` and the
tests drive it directly. Per cloud:
  1. reject bad clouds (`check_cloud`: too few points, non-finite, absurdly wide or far);
  2. prepare the frame once (subsampled object points, normals, hand points) for the hand filter
     and the analytic backend; a learned backend encodes its object cloud here too;
  3. carry the kept set along with the palm (see below), then one refinement step (`refine.py`):
     perturb, score old and new with the evaluator, accept by eq. 1, drop hand collisions and
     dead grasps, resample under the threshold;
  4. the caller publishes the best of the sorted set.

Frame of the kept set. The paper refines in the base frame: when the person moves the object, a
kept grasp stays where it was in space and only the +-2 cm perturbations can chase the object,
which is why it has to resample on fast motion. The object moves with the hand, so here the set
is carried by the palm's motion between the two frames (T_palm_now * T_palm_prev^-1) before the
Metropolis-Hastings step, which is then done in the base frame as in the paper. Palm motions
under a deadband (tracker noise: a few millimetres, a few degrees) are not applied, so a still
hand does not shake the grasps; `follow_palm = false` gives the paper's behaviour.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from common.geometry import invert, rotation_angle
from services.grasping import analytic
from services.grasping.refine import GraspState, RefineParams, RefineResult, refine_step


class GraspBackend(ABC):
    """A sampler and/or evaluator over prepared frames (analytic here, GraspNet in graspnet.py)."""

    name: str = "backend"

    @abstractmethod
    def prepare(self, frame: analytic.Frame) -> Any:
        """Per-cloud work done once (e.g. encode the object cloud); returns the backend's context."""

    @abstractmethod
    def sample(self, ctx: Any, frame: analytic.Frame, n: int, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Up to n new grasps (poses, scores, widths), free of the hand, best first."""

    @abstractmethod
    def score(self, ctx: Any, frame: analytic.Frame, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f(g) in [0, 1] and closing widths for poses (N, 4, 4) on this frame."""


class AnalyticBackend(GraspBackend):
    name = "analytic"

    def __init__(self, params: analytic.AnalyticParams | None = None):
        self.params = params or analytic.AnalyticParams()

    def prepare(self, frame: analytic.Frame) -> None:
        return None

    def sample(self, ctx, frame, n, rng):
        return analytic.sample(frame, n, rng, self.params)

    def score(self, ctx, frame, poses):
        return analytic.score(frame, poses, self.params)


@dataclass(frozen=True)
class PipelineParams:
    refine: RefineParams = RefineParams()
    analytic: analytic.AnalyticParams = analytic.AnalyticParams()
    follow_palm: bool = True
    follow_palm_deadband_m: float = 0.004
    follow_palm_deadband_deg: float = 3.0
    min_object_points: int = 30
    max_extent_m: float = 0.6
    max_range_m: float = 3.0
    resample_every_frame: bool = False  # the no-refinement baseline of the bench
    # The last frame's best grasp stays first while it scores within this fraction of the
    # best: near-equal grasps otherwise swap places on sensor noise and the "best" jumps.
    keep_best_margin: float = 0.15
    # Grasps are ranked (and published) by their score smoothed over frames, per id:
    # s <- a * f(g) + (1 - a) * s. A single noisy frame then cannot reorder the set.
    score_smoothing: float = 0.3


@dataclass(frozen=True)
class FrameResult:
    state: GraspState          # the kept set clear of the hand on this cloud, best first: what is published
    refine: RefineResult | None
    carried: bool              # the set was moved with the palm this frame


def check_cloud(object_points: np.ndarray, hand_points: np.ndarray, params: PipelineParams) -> str | None:
    """None for a usable cloud, else the reason it is rejected (a metrics counter name)."""
    obj = np.asarray(object_points)
    hand = np.asarray(hand_points)
    if obj.ndim != 2 or obj.shape[-1] != 3 or hand.ndim != 2 or hand.shape[-1] != 3:
        return "rejected_shape"
    if len(obj) < params.min_object_points:
        return "rejected_empty"
    if not (np.isfinite(obj).all() and np.isfinite(hand).all()):
        return "rejected_nonfinite"
    ext = obj.max(axis=0) - obj.min(axis=0)
    if float(np.max(ext)) > params.max_extent_m:
        return "rejected_huge"
    if float(np.linalg.norm(obj.mean(axis=0))) > params.max_range_m:
        return "rejected_far"
    return None


class GraspPipeline:
    """State across frames: the kept grasp set, the id counter, the last palm pose."""

    def __init__(self, sampler: GraspBackend, evaluator: GraspBackend, params: PipelineParams,
                 seed: int = 0):
        self.sampler = sampler
        self.evaluator = evaluator
        self.params = params
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.state = GraspState.empty()
        self.next_id = 0
        self.last_palm: np.ndarray | None = None
        self.best_id: int | None = None
        self._smoothed: dict[int, float] = {}
        self.frames_since_resample = 1 << 30

    def _carry(self, palm_T: np.ndarray | None) -> bool:
        p = self.params
        if palm_T is None or self.last_palm is None or not p.follow_palm or not len(self.state):
            return False
        delta = palm_T @ invert(self.last_palm)
        moved = float(np.linalg.norm(palm_T[:3, 3] - self.last_palm[:3, 3]))
        turned = float(np.degrees(rotation_angle(palm_T[:3, :3], self.last_palm[:3, :3])))
        if moved < p.follow_palm_deadband_m and turned < p.follow_palm_deadband_deg:
            return False
        self.state = self.state.transformed(delta)
        return True

    def _smooth(self, state: GraspState) -> GraspState:
        a = self.params.score_smoothing
        old = np.array([self._smoothed.get(int(i), np.nan) for i in state.ids])
        new = np.where(np.isnan(old), state.scores, a * state.scores + (1 - a) * np.nan_to_num(old))
        self._smoothed = {int(i): float(v) for i, v in zip(state.ids, new)}
        return replace(state, scores=new).sorted()

    def _keep_incumbent(self, state: GraspState) -> GraspState:
        if not len(state):
            self.best_id = None
            return state
        if self.best_id is not None:
            hit = np.nonzero(state.ids == self.best_id)[0]
            if len(hit) and state.scores[hit[0]] >= (1.0 - self.params.keep_best_margin) * state.scores[0]:
                k = int(hit[0])
                order = np.r_[k, np.delete(np.arange(len(state)), k)]
                state = state.take(order)
        self.best_id = int(state.ids[0])
        return state

    def process(self, object_points: np.ndarray, hand_points: np.ndarray,
                palm_T: np.ndarray | None = None, crop_radius_m: float | None = None) -> FrameResult:
        """One cloud in, the refined set out. Call `check_cloud` first; bad clouds raise nothing
        here but give garbage. ``crop_radius_m``: the cloud's crop sphere about the palm
        (HandObjectClouds), so grasps reaching where it cut the object are dropped."""
        frame = analytic.prepare_frame(object_points, hand_points, palm_T, self.params.analytic, self.rng,
                                       crop_radius_m)
        s_ctx = self.sampler.prepare(frame)
        e_ctx = s_ctx if self.evaluator is self.sampler else self.evaluator.prepare(frame)
        carried = self._carry(palm_T)
        # only move the palm reference when a motion was applied, so slow drifts under the
        # deadband add up until they are applied
        if carried or self.last_palm is None or not len(self.state):
            self.last_palm = palm_T
        if self.params.resample_every_frame:
            self.state = GraspState.empty()

        def score(poses):
            return self.evaluator.score(e_ctx, frame, poses)

        def hand(poses):
            return analytic.blocked(frame, poses, self.params.analytic)

        def sample(n, rng):
            p, s, w = self.sampler.sample(s_ctx, frame, n, rng)
            if len(p) and self.evaluator is not self.sampler:
                s, w = score(p)  # the set is ranked by one evaluator
            return p, s, w

        res = refine_step(self.state, score, hand, sample, self.rng, self.params.refine, self.next_id,
                          self.frames_since_resample)
        self.frames_since_resample = 0 if res.resampled else self.frames_since_resample + 1
        self.state, self.next_id = self._keep_incumbent(self._smooth(res.state)), res.next_id
        # the kept set may hold grasps that touched this cloud's hand (`hand_frames_to_drop`):
        # they stay in self.state, refined, but are not part of the result
        return FrameResult(self.state.hand_free(), res, carried)


def pipeline_from_config(cfg) -> GraspPipeline:
    """The pipeline a `GraspingConfig` asks for (sampler, evaluator, checkpoint, device)."""
    a_params = analytic.AnalyticParams(max_object_points=cfg.max_object_points, hand_margin=cfg.hand_margin,
                                       viewpoint=cfg.camera_position,
                                       object_core_tolerance=cfg.object_core_tolerance,
                                       narrow_preference=cfg.narrow_preference,
                                       draped_min_extent=cfg.draped_min_extent)
    params = PipelineParams(
        refine=RefineParams(n_grasps=cfg.n_grasps, perturb_m=cfg.perturb_m, min_score=cfg.min_score,
                            resample_below=cfg.resample_below, resample_min=cfg.resample_min,
                            resample_every=cfg.resample_every, acceptance_power=cfg.acceptance_power,
                            low_frames_to_drop=cfg.low_frames_to_drop,
                            hand_frames_to_drop=cfg.hand_frames_to_drop),
        keep_best_margin=cfg.keep_best_margin,
        analytic=a_params,
        follow_palm=cfg.follow_palm,
        follow_palm_deadband_m=cfg.follow_palm_deadband_m,
        follow_palm_deadband_deg=cfg.follow_palm_deadband_deg,
        min_object_points=cfg.min_object_points,
        max_extent_m=cfg.max_extent_m,
        max_range_m=cfg.max_range_m,
    )
    backends: dict[str, GraspBackend] = {}
    ana = AnalyticBackend(a_params)

    def get(kind: str) -> GraspBackend:
        if kind == "analytic":
            return ana
        if kind not in backends:
            from services.grasping.graspnet import GraspNetBackend, load_models

            models = backends.get("_models") or load_models(cfg.checkpoint, cfg.device, cfg.torch_threads)
            backends["_models"] = models  # type: ignore[assignment]
            backends[kind] = GraspNetBackend(models, per_grasp=(kind == "graspnet_full"),
                                              analytic_params=a_params)
        return backends[kind]

    sampler = get(cfg.sampler)
    evaluator = get(cfg.evaluator)
    if cfg.sampler == "graspnet" and cfg.evaluator == "graspnet":
        evaluator = sampler
    return GraspPipeline(sampler, evaluator, params, seed=cfg.seed)
