"""The MuJoCo physics test (floating Franka Hand from panda.xml) and the procedural shapes."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.robot import gripper as gr
from services.grasping import dataset, physics


def _box_world():
    spec = physics.new_spec()
    body = spec.worldbody.add_body(name="object")
    body.add_freejoint(name="object/free")
    g = body.add_geom(name="object/g0", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.04, 0.06])
    g.mass = 0.2
    return physics.GraspPhysics(spec.compile())


def _pose(approach, closing, contact, depth=0.0854):
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(closing, float)
    y = y - z * (y @ z)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = np.asarray(contact, float) - depth * z
    return T


def test_the_hand_is_panda_xml_hand():
    ph = _box_world()
    m = ph.m
    half = m.geom_size[m.geom("left_pad").id]
    assert np.allclose(half, [gr.FINGER_WIDTH / 2, gr.FINGER_THICKNESS / 2, gr.FINGER_LENGTH / 2])
    assert m.actuator("gripper").ctrlrange.tolist() == [0.0, gr.MAX_WIDTH]


def test_physics_labels_hold_collision_and_miss():
    ph = _box_world()
    # from above, closing across the 5 cm side, pads over the top 4.7 cm
    assert ph.test(_pose([0, 0, -1], [1, 0, 0], [0, 0, 0.04])).reason == "held"
    # the same grasp 4 cm lower: the palm is inside the box
    assert ph.test(_pose([0, 0, -1], [1, 0, 0], [0, 0, 0.0])).reason == "collision"
    # 10 cm beside the box: the fingers close on nothing
    assert ph.test(_pose([0, 0, -1], [1, 0, 0], [0.1, 0, 0.04])).reason == "miss"
    # the object may start anywhere: the test follows it
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.1, 0.3]
    assert ph.test(T @ _pose([0, 0, -1], [1, 0, 0], [0, 0, 0.04]), object_pose=T).success


@pytest.mark.parametrize("kind", dataset.KINDS)
def test_every_shape_kind_builds_and_is_seen(kind):
    rng = np.random.default_rng(4)
    parts = dataset.random_shape(kind, rng)
    ph = physics.GraspPhysics(dataset.build_world(parts, 0.2, 0.8))
    views = dataset.render_views(ph, 2, 256, rng, rays=48)
    assert views.shape == (2, 256, 3)
    assert np.all(np.abs(views) < 0.3)  # on the shape, around its origin
