"""The Metropolis-Hastings step of paper eq. 1: acceptance rule, hand filter, resampling, ids."""

from __future__ import annotations

import numpy as np
import pytest

from services.grasping.refine import GraspState, RefineParams, mh_accept, perturb, refine_step


def _state(n: int, first_id: int = 0) -> GraspState:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.linspace(0.0, 0.1, n)
    return GraspState(poses, np.full(n, 0.5), np.full(n, 0.04), np.arange(first_id, first_id + n))


def _no_hand(poses):
    return np.zeros(len(poses), bool)


def _no_sample(n, rng):
    return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)


def test_acceptance_rule_is_eq1():
    f_old = np.array([0.5, 0.5, 0.5, 0.5, 0.0, 0.2])
    f_new = np.array([0.6, 0.25, 0.25, 0.5, 0.1, 0.0])
    u = np.array([0.999, 0.49, 0.51, 0.999, 0.5, 0.0])
    # better: kept whatever u; worse: kept when u <= ratio (0.5); equal: kept; f_old = 0 is
    # floored at eps so any positive f_new wins; f_new = 0 is accepted only for u = 0
    assert mh_accept(f_old, f_new, u).tolist() == [True, True, False, True, True, True]
    assert not mh_accept(np.array([0.2]), np.array([0.0]), np.array([1e-9]))[0]


def test_better_always_kept_worse_with_the_ratio():
    n = 4000
    state = _state(n)

    def score_better(poses):  # every perturbed grasp (second half) is better
        return np.r_[np.full(n, 0.4), np.full(n, 0.8)], np.full(2 * n, 0.03)

    res = refine_step(state, score_better, _no_hand, _no_sample, np.random.default_rng(1),
                      RefineParams(n_grasps=n, resample_below=0), next_id=n)
    assert res.accepted == n
    assert np.allclose(res.state.scores, 0.8)

    def score_worse(poses):
        return np.r_[np.full(n, 0.8), np.full(n, 0.2)], np.full(2 * n, 0.03)

    res = refine_step(state, score_worse, _no_hand, _no_sample, np.random.default_rng(2),
                      RefineParams(n_grasps=n, resample_below=0), next_id=n)
    assert abs(res.accepted / n - 0.25) < 0.03
    assert set(np.round(res.state.scores, 6)) == {0.8, 0.2}


def test_step_reproduces_the_rule_draw_by_draw():
    n = 50
    state = _state(n)
    params = RefineParams(n_grasps=n, perturb_m=0.02, resample_below=0, min_score=0.0)

    def score(poses):  # peaked at x = 0.05: some moves are better, some worse
        return np.exp(-((poses[:, 0, 3] - 0.05) / 0.02) ** 2), np.full(len(poses), 0.03)

    res = refine_step(state, score, _no_hand, _no_sample, np.random.default_rng(7), params, next_id=n)
    rng = np.random.default_rng(7)
    cand = perturb(state.poses, rng, params.perturb_m)
    u = rng.random(n)
    f_old, f_new = score(state.poses)[0], score(cand)[0]
    acc = u <= np.minimum(f_new / np.maximum(f_old, params.eps), 1.0)
    want = np.where(acc[:, None, None], cand, state.poses)
    by_id = {int(i): k for k, i in enumerate(res.state.ids)}
    got = np.stack([res.state.poses[by_id[i]] for i in range(n)])
    assert np.allclose(got, want)
    assert res.accepted == int(acc.sum())
    # rotation never changes, translation moves at most perturb_m per axis
    assert np.allclose(got[:, :3, :3], state.poses[:, :3, :3])
    assert np.all(np.abs(got[:, :3, 3] - state.poses[:, :3, 3]) <= params.perturb_m + 1e-12)


def test_hand_filter_drops_colliding_grasps():
    state = _state(10)

    def score(poses):
        return np.full(len(poses), 0.5), np.full(len(poses), 0.03)

    def hand(poses):  # the hand sits at x > 0.07
        return poses[:, 0, 3] > 0.07

    res = refine_step(state, score, hand, _no_sample, np.random.default_rng(0),
                      RefineParams(n_grasps=10, perturb_m=0.0, resample_below=0), next_id=10)
    assert res.dropped_hand == 3
    assert np.all(res.state.poses[:, 0, 3] <= 0.07)
    assert sorted(res.state.ids.tolist()) == list(range(7))


@pytest.mark.parametrize("survivors,expect_resample", [(6, False), (4, True)])
def test_resampling_triggers_under_the_threshold(survivors, expect_resample):
    state = _state(10)
    calls = []

    def score(poses):  # grasps with index >= survivors are dead on the new cloud
        s = np.where(np.arange(10) < survivors, 0.5, 0.0)
        return np.r_[s, s], np.full(len(poses), 0.03)

    def sample(n, rng):
        calls.append(n)
        p = np.tile(np.eye(4), (n, 1, 1))
        return p, np.full(n, 0.9), np.full(n, 0.02)

    res = refine_step(state, score, _no_hand, sample, np.random.default_rng(0),
                      RefineParams(n_grasps=10, perturb_m=0.0, resample_below=5), next_id=100)
    assert res.dropped_low == 10 - survivors
    if expect_resample:
        assert calls == [10 - survivors]
        assert len(res.state) == 10 and res.resampled == 10 - survivors
        assert set(res.state.ids.tolist()) == set(range(survivors)) | set(range(100, 100 + 10 - survivors))
        assert res.next_id == 100 + 10 - survivors
        assert res.state.scores[0] == pytest.approx(0.9)  # sorted best first
    else:
        assert calls == [] and len(res.state) == survivors and res.next_id == 100


def test_ids_are_stable_across_steps():
    state = _state(20)
    rng = np.random.default_rng(3)

    def score(poses):
        return np.full(len(poses), 0.5), np.full(len(poses), 0.03)

    for _ in range(5):
        res = refine_step(state, score, _no_hand, _no_sample, rng,
                          RefineParams(n_grasps=20, resample_below=0), next_id=20)
        assert sorted(res.state.ids.tolist()) == list(range(20))
        state = res.state


def test_resampling_is_rate_limited_between_min_and_threshold():
    from services.grasping.refine import GraspState, RefineParams, refine_step

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (20, 1, 1))
    state = GraspState(poses, np.full(20, 0.9), np.full(20, 0.9), np.arange(20, dtype=np.int64))
    calls = []

    def score(p):
        return np.full(len(p), 0.9), np.full(len(p), 0.9)

    def hand(p):
        return np.zeros(len(p), bool)

    def sample(n, rng):
        calls.append(n)
        return np.tile(np.eye(4), (n, 1, 1)), np.full(n, 0.5), np.full(n, 0.5)

    params = RefineParams(n_grasps=40, resample_below=30, resample_min=10, resample_every=5)
    refine_step(state, score, hand, sample, rng, params, 20, frames_since_resample=1)
    assert calls == []  # 20 survivors, under the threshold but above the minimum: not yet due
    refine_step(state, score, hand, sample, rng, params, 20, frames_since_resample=5)
    assert calls == [20]
    few = state.take(np.arange(5))
    refine_step(few, score, hand, sample, rng, params, 20, frames_since_resample=0)
    assert calls == [20, 35]  # under the minimum: resampled at once


def test_a_grasp_survives_one_low_frame_and_is_dropped_after_low_frames_to_drop():
    state = _state(4)

    def score(poses):  # grasps 1 and 2 (told by their x) score 0: a noise point in the gripper
        k = np.rint(poses[:, 0, 3] / 0.1 * 3).astype(int)
        return np.where(np.isin(k, [1, 2]), 0.0, 0.5), np.full(len(poses), 0.03)

    params = RefineParams(n_grasps=4, perturb_m=0.0, resample_below=0, low_frames_to_drop=2)
    res = refine_step(state, score, _no_hand, _no_sample, np.random.default_rng(0), params, next_id=4)
    assert len(res.state) == 4 and res.dropped_low == 0
    assert sorted(res.state.ids[res.state.lows == 1].tolist()) == [1, 2]
    # a second low cloud in a row drops them; a good cloud in between resets the count
    res2 = refine_step(res.state, score, _no_hand, _no_sample, np.random.default_rng(1), params, next_id=4)
    assert sorted(res2.state.ids.tolist()) == [0, 3] and res2.dropped_low == 2
    # the paper's rule (drop at once) is low_frames_to_drop = 1
    res1 = refine_step(state, score, _no_hand, _no_sample, np.random.default_rng(0),
                       RefineParams(n_grasps=4, perturb_m=0.0, resample_below=0), next_id=4)
    assert sorted(res1.state.ids.tolist()) == [0, 3]


def test_a_grasp_touching_the_hand_is_held_back_and_dropped_after_hand_frames_to_drop():
    state = _state(10)
    touching = {"on": True}

    def score(poses):
        return np.full(len(poses), 0.5), np.full(len(poses), 0.03)

    def hand(poses):  # the hand's edge reaches the grasps at x > 0.07 while it is "on"
        return (poses[:, 0, 3] > 0.07) & touching["on"]

    params = RefineParams(n_grasps=10, perturb_m=0.0, resample_below=0, hand_frames_to_drop=3)
    res = refine_step(state, score, hand, _no_sample, np.random.default_rng(0), params, next_id=10)
    # kept with their ids, but not clear of the hand: held back from publishing
    assert len(res.state) == 10 and res.dropped_hand == 0
    assert sorted(res.state.hand_free().ids.tolist()) == list(range(7))
    # the hand flickers away: the same grasps, same ids, clear again
    touching["on"] = False
    res2 = refine_step(res.state, score, hand, _no_sample, np.random.default_rng(1), params, next_id=10)
    assert sorted(res2.state.hand_free().ids.tolist()) == list(range(10))
    # a touch that lasts hand_frames_to_drop clouds drops them
    touching["on"] = True
    st = res2.state
    for k in range(3):
        r = refine_step(st, score, hand, _no_sample, np.random.default_rng(2 + k), params, next_id=10)
        st = r.state
        assert len(st) == (10 if k < 2 else 7)
    assert r.dropped_hand == 3 and sorted(st.ids.tolist()) == list(range(7))


def test_with_the_hold_back_a_perturbation_into_the_hand_is_refused_and_the_grasp_stays():
    n = 200
    state = _state(n)
    state.poses[:, 0, 3] = 0.069  # all just clear of the hand, which starts at x = 0.07

    def score(poses):  # every perturbation scores better: eq. 1 alone would take them all
        return np.r_[np.full(n, 0.4), np.full(n, 0.8)], np.full(2 * n, 0.03)

    def hand(poses):
        return poses[:, 0, 3] > 0.07

    params = RefineParams(n_grasps=n, perturb_m=0.02, resample_below=0, hand_frames_to_drop=3)
    res = refine_step(state, score, hand, _no_sample, np.random.default_rng(0), params, next_id=n)
    assert res.dropped_hand == 0 and len(res.state) == n  # nobody moved into the hand ...
    assert np.all(res.state.poses[:, 0, 3] <= 0.07)
    assert 0.3 * n < res.accepted < 0.7 * n  # ... the half that moved away from it moved
    assert np.all(res.state.hands == 0)


def test_the_papers_rule_drops_a_grasp_perturbed_into_the_hand():
    n = 200
    state = _state(n)
    state.poses[:, 0, 3] = 0.069

    def score(poses):
        return np.r_[np.full(n, 0.4), np.full(n, 0.8)], np.full(2 * n, 0.03)

    def hand(poses):
        return poses[:, 0, 3] > 0.07

    res = refine_step(state, score, hand, _no_sample, np.random.default_rng(0),
                      RefineParams(n_grasps=n, perturb_m=0.02, resample_below=0), next_id=n)
    # eq. 1 takes every (better) perturbation, then the hand filter drops those in the hand
    assert res.accepted == n and 0.3 * n < res.dropped_hand < 0.7 * n
    assert len(res.state) == n - res.dropped_hand and np.all(res.state.poses[:, 0, 3] <= 0.07)
