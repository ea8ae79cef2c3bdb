"""collision: the spheres enclose panda.xml's collision geometry; distance queries are right."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.robot.collision import Box, PointIndex, SphereModel
from common.robot.kinematics import PANDA_XML
from common.robot.limits import Q_HOME


@pytest.fixture(scope="module")
def model() -> SphereModel:
    return SphereModel()


def _surface_samples(m: mujoco.MjModel, d: mujoco.MjData, geom: int, rng, n: int) -> np.ndarray:
    """Points on the surface of a capsule or box geom, in world coordinates."""
    size = m.geom_size[geom]
    if m.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        r, h = size[0], size[1]
        # Uniform on the cylinder part and both caps (local z is the capsule axis).
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        z = rng.uniform(-h, h, n)
        side = np.c_[r * u[:, :2] / np.linalg.norm(u[:, :2], axis=1, keepdims=True), z]
        caps = r * u + np.c_[np.zeros((n, 2)), np.sign(u[:, 2]) * h]
        local = np.where((rng.random(n) < 0.5)[:, None], side, caps)
    else:
        local = rng.uniform(-size, size, (n, 3))
        axis = rng.integers(0, 3, n)
        local[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * size[axis]
    R = d.geom_xmat[geom].reshape(3, 3)
    return local @ R.T + d.geom_xpos[geom]


def test_sphere_count_and_sizes(model):
    assert 40 <= model.num_spheres <= 70
    assert 0.01 <= model.radii.min() and model.radii.max() <= 0.1
    assert set(model.sphere_links) == {f"link{i}" for i in range(8)} | {"hand", "left_finger", "right_finger"}


def test_spheres_enclose_the_mjcf_collision_geometry(model):
    m = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    collision_geoms = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    assert len(collision_geoms) >= 15
    for q in [Q_HOME] + list(model.kin.random_configurations(5, rng)):
        d.qpos[:7] = q
        d.qpos[7:] = model.kin.finger_width / 2
        mujoco.mj_kinematics(m, d)
        centers, radii = model.spheres(q)
        for g in collision_geoms:
            body = m.body(m.geom_bodyid[g]).name
            own = np.array([link == body for link in model.sphere_links])
            pts = _surface_samples(m, d, g, rng, 400)
            gap = np.linalg.norm(pts[:, None] - centers[None, own], axis=2) - radii[own]
            assert np.all(gap.min(axis=1) <= 1e-9), f"{m.geom(g).name} sticks out of its spheres"


def test_batch_equals_single(model):
    Q = model.kin.random_configurations(10, np.random.default_rng(1))
    single = np.array([model.spheres(q)[0] for q in Q])
    np.testing.assert_allclose(model.spheres_batch(Q), single, atol=1e-12)


def test_signed_distance_against_brute_force(model):
    rng = np.random.default_rng(2)
    Q = model.kin.random_configurations(30, rng)
    pts = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2], (2000, 3))
    index = PointIndex(pts)
    centers = model.spheres_batch(Q)
    brute = (np.linalg.norm(centers[:, :, None] - pts[None, None], axis=3) - model.radii[None, :, None]).min(axis=(1, 2))
    np.testing.assert_allclose(model.signed_distance_batch(Q, index), brute, atol=1e-12)
    np.testing.assert_allclose(model.signed_distance_batch(Q, pts, workers=2), brute, atol=1e-12)
    assert model.signed_distance(Q[0], index) == pytest.approx(brute[0], abs=1e-12)
    assert model.signed_distance(Q[0], np.zeros((0, 3))) == np.inf


def test_clear_batch_agrees_with_the_distances(model):
    rng = np.random.default_rng(3)
    Q = model.kin.random_configurations(40, rng)
    pts = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2], (300, 3))
    index = PointIndex(pts)
    d = model.signed_distance_batch(Q, index)
    for clearance in (0.0, 0.03, 0.1, float(np.median(d))):
        np.testing.assert_array_equal(model.clear_batch(Q, index, clearance), d >= clearance)
    per_q = rng.uniform(0.0, 0.1, len(Q))
    np.testing.assert_array_equal(model.clear_batch(Q, index, per_q), d >= per_q)
    assert model.clear_batch(Q, np.zeros((0, 3)), 0.05).all()


def test_per_sphere_distance(model):
    centers, radii = model.spheres(Q_HOME)
    point = centers[10] + np.array([0.0, 0.0, radii[10] + 0.05])  # 5 cm above sphere 10
    result = model.per_sphere_distance(Q_HOME, point[None])
    assert result.distance.shape == (model.num_spheres,)
    assert result.distance[10] == pytest.approx(0.05, abs=1e-12)
    np.testing.assert_allclose(result.direction[10], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(result.point[10], point)
    assert np.all(result.index == 0)
    np.testing.assert_allclose(np.linalg.norm(result.direction, axis=1), 1.0)
    empty = model.per_sphere_distance(Q_HOME, np.zeros((0, 3)))
    assert np.all(np.isinf(empty.distance))


def test_sphere_jacobians_match_finite_differences(model):
    q = model.kin.random_configurations(1, np.random.default_rng(3))[0]
    J = model.sphere_jacobians(q)
    h = 1e-6
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = h
        fd = (model.spheres(q + dq)[0] - model.spheres(q - dq)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-6)


def test_self_collision_is_conservative_against_mujoco(model):
    m = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(4)
    Q = model.kin.random_configurations(400, rng)
    flagged = model.self_collision_batch(Q)
    assert not model.self_collision(Q_HOME)
    for q, flag in zip(Q, flagged):
        d.qpos[:7] = q
        d.qpos[7:] = model.kin.finger_width / 2
        mujoco.mj_forward(m, d)
        if d.ncon:  # MuJoCo sees geoms touching: the enclosing spheres must overlap too
            assert flag
        assert flag == model.self_collision(q)
    assert 0.0 < flagged.mean() < 0.3


def test_table_distance(model):
    table = Box(center=np.array([0.5, 0.0, -0.05]), half_extents=np.array([0.3, 0.5, 0.05]))
    home = model.table_distance(Q_HOME, table)
    centers, radii = model.spheres(Q_HOME)
    moving = np.array([link != "link0" for link in model.sphere_links])
    # Every sphere is outside the box at home: distance to an axis-aligned box, minus the radius.
    outside = np.linalg.norm(np.maximum(np.abs(centers - table.center) - table.half_extents, 0.0), axis=1)
    assert home == pytest.approx(np.min(outside[moving] - radii[moving]), abs=1e-12)
    assert home > 0.1
    reach_down = np.array([0.0, 1.2, 0.0, -1.0, 0.0, 2.2, 0.8])  # tcp at x 0.77, z 0.0
    assert model.table_distance(reach_down, table) < 0.0
    batch = model.table_distance_batch(np.stack([Q_HOME, reach_down]), table)
    np.testing.assert_allclose(batch, [home, model.table_distance(reach_down, table)])
    # Rotated box: a point at its centre is half the smallest extent inside.
    rotated = Box(np.zeros(3), np.array([0.1, 0.2, 0.3]), np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]))
    assert rotated.signed_distance(np.zeros(3)) == pytest.approx(-0.1)
    assert rotated.signed_distance(np.array([0.0, 0.15, 0.0])) == pytest.approx(0.05)
