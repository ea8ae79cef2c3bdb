"""6-DOF GraspNet in torch: PointNet++ primitives, a training step lowers the loss, the backend
scores and samples in our grasp convention, the shipped checkpoint loads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.robot import gripper as gr
from services.grasping import analytic, graspnet as gn
from tests.grasping.clouds import blob, cylinder_cloud

torch.set_num_threads(1)


def test_farthest_point_sampling_spreads_points():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 500, 3, generator=g)
    idx = gn.farthest_point_sample(xyz, 16)
    assert idx.shape == (2, 16) and idx[:, 0].eq(0).all()
    assert all(len(set(row.tolist())) == 16 for row in idx)
    chosen = xyz[0, idx[0]]
    d = torch.cdist(chosen, chosen) + torch.eye(16) * 10
    rand = xyz[0, :16]
    d_rand = torch.cdist(rand, rand) + torch.eye(16) * 10
    assert d.min() > d_rand.min()


def test_ball_query_returns_points_inside_the_radius_in_index_order():
    xyz = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [1.0, 0, 0], [0.0, 0.015, 0], [0.5, 0, 0]]])
    centres = xyz[:, :1]
    idx = gn.ball_query(xyz, centres, 0.02, 4)
    assert idx[0, 0].tolist() == [0, 1, 3, 0]  # padded with the first one found


def _tiny_dataset(path, rng):
    """Shapes whose label is learnable: grasps centred on the cloud succeed, far ones fail."""
    S, V, P, Gn = 6, 2, 256, 24
    clouds = rng.normal(0, 0.02, (S, V, P, 3)).astype(np.float32)
    grasps = np.tile(np.eye(4), (S, Gn, 1, 1)).astype(np.float32)
    labels = np.zeros((S, Gn), np.uint8)
    labels[:, : Gn // 2] = 1
    grasps[:, :, :3, 3] = -0.0854 * grasps[:, :, :3, 2]
    grasps[:, Gn // 2:, 0, 3] += 0.1
    np.savez(path, clouds=clouds, grasps=grasps, labels=labels, kinds=np.array(["box"] * S), meta="{}")


def test_a_training_step_lowers_the_loss(tmp_path):
    rng = np.random.default_rng(0)
    _tiny_dataset(tmp_path / "d.npz", rng)
    torch.manual_seed(0)
    sampler, fast = gn.GraspSampler("small"), gn.FastEvaluator("small")
    opt = torch.optim.Adam(list(sampler.parameters()) + list(fast.parameters()), lr=1e-3)
    losses = []
    for _ in range(8):  # the same batch every step: the loss on it must go down
        batches = gn.Batches(str(tmp_path / "d.npz"), np.random.default_rng(5))
        losses.append(gn.train_step_shared(sampler, fast, opt, batches, 2, 8, "cpu")["loss"])
    assert losses[-1] < losses[0]
    full = gn.FullEvaluator("small")
    opt_f = torch.optim.Adam(full.parameters(), lr=1e-3)
    fl = [gn.train_step_full(full, opt_f, gn.Batches(str(tmp_path / "d.npz"), np.random.default_rng(5)), 1, 8,
                             "cpu")["full_bce"] for _ in range(6)]
    assert fl[-1] < fl[0]


def test_control_points_match_the_gripper_module():
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = gn._random_rotations(rng, 5)
    poses[:, :3, 3] = rng.normal(size=(5, 3))
    R = torch.as_tensor(poses[:, :3, :3])
    t = torch.as_tensor(poses[:, :3, 3])
    assert np.allclose(gn._control_points_t(R, t).numpy(), gr.control_points(poses), atol=1e-9)


@pytest.fixture(scope="module")
def models():
    if not gn.DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint")
    return gn.load_models(None, "cpu", 1)


@pytest.mark.parametrize("per_grasp", [False, True])
def test_backend_scores_and_samples_on_a_cloud(models, per_grasp):
    rng = np.random.default_rng(3)
    obj = cylinder_cloud([0.6, 0.0, 0.4], 0.03, 0.16, 900, [1.0, 0.0, -0.3], rng)
    hand = blob([0.65, 0.0, 0.31], 0.015, 200, rng)
    params = analytic.AnalyticParams()
    frame = analytic.prepare_frame(obj, hand, None, params, rng)
    backend = gn.GraspNetBackend(models, per_grasp=per_grasp, analytic_params=params)
    ctx = backend.prepare(frame)
    good, _, _ = analytic.sample(frame, 8, rng, params)
    far = good.copy()
    far[:, :3, 3] += 0.3
    s, w = backend.score(ctx, frame, np.concatenate([good, far]))
    assert s.shape == (16,) and np.all((s >= 0) & (s <= 1))
    assert np.all(s[8:] == 0)  # nothing between the fingers: gated to 0
    if not per_grasp:
        p, sc, _ = backend.sample(ctx, frame, 20, rng)
        assert np.allclose(np.einsum("nji,njk->nik", p[:, :3, :3], p[:, :3, :3]), np.eye(3), atol=1e-5)
        assert np.all(sc > 0) and not analytic.hand_collision(frame, p, params).any()
