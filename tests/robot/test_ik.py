"""ik: batched DLS solves reachable targets near the seed, respects limits, fails gracefully."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.robot.ik import IKResult, pose_error, solve_ik, solve_ik_one
from common.robot.kinematics import PandaKinematics
from common.robot.limits import PANDA, Q_HOME


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return PandaKinematics()


def _problem(kin, n, noise, seed):
    rng = np.random.default_rng(seed)
    q_true = kin.random_configurations(n, rng)
    targets = kin.fk_batch(q_true, "hand")
    seeds = PANDA.clip(q_true + rng.uniform(-noise, noise, q_true.shape))
    return q_true, targets, seeds, rng


def test_solves_reachable_targets_from_nearby_seeds(kin):
    _, targets, seeds, rng = _problem(kin, 1000, 0.25, 0)
    result = solve_ik(kin, targets, seeds, rng=rng)
    assert isinstance(result, IKResult)
    assert result.q.shape == (1000, 7) and result.success.shape == (1000,)
    assert result.solve_rate >= 0.995
    # Reported errors are the true errors of the returned configurations.
    pos, rot = pose_error(kin, result.q, targets)
    np.testing.assert_allclose(pos, result.pos_err, atol=1e-12)
    np.testing.assert_allclose(rot, result.rot_err, atol=1e-9)
    assert np.all(pos[result.success] < 1e-4) and np.all(rot[result.success] < 1e-3)
    assert np.all(PANDA.within(result.q))
    T = kin.fk_batch(result.q[result.success], "hand")
    np.testing.assert_allclose(T[:, :3, 3], targets[result.success, :3, 3], atol=1e-4)


def test_solutions_stay_near_the_seed(kin):
    q_true, targets, seeds, rng = _problem(kin, 200, 0.1, 1)
    result = solve_ik(kin, targets, seeds, rng=rng)
    ok = result.success
    # A redundant arm has a continuum of solutions; the null-space pull keeps ours close to the
    # seed rather than wandering off along it.
    assert np.median(np.abs(result.q[ok] - seeds[ok]).max(axis=1)) < 0.2


def test_other_frames_and_single_seed(kin):
    _, targets, _, rng = _problem(kin, 50, 0.0, 2)
    tcp_targets = kin.fk_batch(kin.random_configurations(50, rng), "tcp")
    result = solve_ik(kin, tcp_targets, Q_HOME, frame="tcp", rng=rng, restarts=4)
    assert result.solve_rate >= 0.9
    T = kin.fk_batch(result.q[result.success], "tcp")
    np.testing.assert_allclose(T[:, :3, 3], tcp_targets[result.success, :3, 3], atol=1e-4)


def test_unreachable_targets_fail_without_raising(kin):
    far = np.tile(np.eye(4), (3, 1, 1))
    far[:, :3, 3] = [[2.0, 0.0, 0.5], [0.0, 0.0, -1.5], [0.0, 3.0, 0.0]]
    reachable = kin.fk(Q_HOME, "hand")
    nan = np.full((1, 4, 4), np.nan)
    targets = np.concatenate([far, reachable[None], nan])
    result = solve_ik(kin, targets, Q_HOME, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(result.success, [False, False, False, True, False])
    assert np.all(result.pos_err[:3] > 0.5) and result.pos_err[4] == np.inf
    assert np.all(np.isfinite(result.q)) and np.all(PANDA.within(result.q))


def test_input_validation(kin):
    with pytest.raises(ValueError):
        solve_ik(kin, np.eye(3), Q_HOME)
    with pytest.raises(ValueError):
        solve_ik(kin, np.tile(np.eye(4), (2, 1, 1)), np.zeros((3, 7)))
    single = solve_ik(kin, kin.fk(Q_HOME, "hand"), Q_HOME)  # one (4, 4) target is a batch of 1
    assert single.q.shape == (1, 7) and single.success[0]


def test_solve_ik_one(kin):
    rng = np.random.default_rng(4)
    q_true = kin.random_configurations(20, rng)
    solved = 0
    for q in q_true:
        target = kin.fk(q, "hand")
        result = solve_ik_one(kin, target, Q_HOME, time_limit=0.2, rng=rng)
        assert result.q.shape == (1, 7)
        solved += bool(result.success[0])
        if result.success[0]:
            assert result.pos_err[0] < 1e-5 and result.rot_err[0] < 1e-4
    assert solved >= 18
    impossible = np.eye(4)
    impossible[:3, 3] = [3.0, 0.0, 0.0]
    start = time.perf_counter()
    result = solve_ik_one(kin, impossible, Q_HOME, time_limit=0.02, rng=rng)
    # The deadline is checked every iteration: one iteration (well under 10 ms) past it at most.
    assert not result.success[0] and time.perf_counter() - start < 0.02 + 0.03
