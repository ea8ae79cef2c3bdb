"""The occlusion memory: points the robot hides are carried over; what the camera sees wins."""

import numpy as np

from services.perception.cloud import CameraModel
from services.perception.memory import BEHIND, IN_FRONT, THERE, UNKNOWN, MemoryParams, OcclusionMemory, look

CAM = CameraModel(160, 120, 100.0, 100.0, 80.0, 60.0)
T = np.eye(4)  # camera = base: z is depth
PALM = np.eye(4)
MS = 1_000_000


def patch(z: float, n: int = 5) -> np.ndarray:
    """n x n points on a plane at depth z in front of the image centre, 1 cm apart."""
    g = (np.arange(n) - n // 2) * 0.01
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1).astype(np.float32)


def depth_image(z: float) -> np.ndarray:
    return np.full((CAM.height, CAM.width), int(round(z * 1000)), dtype=np.uint16)


def robot_nearer_than(z_max: float):
    """A stand-in for the robot model: everything nearer the camera than z_max is robot."""
    return lambda p: np.asarray(p)[:, 2] < z_max


def test_look_tells_in_front_there_behind_and_unknown():
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.5], [0.0, 0.0, 0.8], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    seen = look(pts, depth_image(0.8), CAM, T, 0.02)
    assert seen.state.tolist() == [IN_FRONT, BEHIND, THERE, UNKNOWN, UNKNOWN]
    np.testing.assert_allclose(seen.front_points, [[0.0, 0.0, 0.8]], atol=1e-3)
    holes = np.zeros((CAM.height, CAM.width), np.uint16)  # no depth reading
    assert look(pts[:1], holes, CAM, T, 0.02).state.tolist() == [UNKNOWN]


def test_points_the_robot_hides_are_kept_and_the_visible_ones_replace_the_rest():
    mem = OcclusionMemory(MemoryParams())
    obj = patch(1.0)
    out, added = mem.update(obj, 0, PALM, depth_image(1.0), CAM, T, robot_nearer_than(0.9))
    assert added == 0 and len(out) == len(obj)
    # the arm comes in front of the object: nothing of it is visible, all of it is remembered
    out, added = mem.update(np.zeros((0, 3)), 66 * MS, PALM, depth_image(0.6), CAM, T, robot_nearer_than(0.9))
    assert added == len(obj)
    np.testing.assert_allclose(np.sort(out, axis=0), np.sort(obj, axis=0))
    # the arm goes: the camera sees the object again, the remembered copies go
    out, added = mem.update(obj, 132 * MS, PALM, depth_image(1.0), CAM, T, robot_nearer_than(0.9))
    assert added == 0 and len(out) == len(obj)


def test_only_the_robot_in_front_counts():
    mem = OcclusionMemory(MemoryParams())
    mem.update(patch(1.0), 0, PALM, depth_image(1.0), CAM, T, robot_nearer_than(0.9))
    # something nearer that is not the robot (the giver's other hand, say): not remembered
    out, added = mem.update(np.zeros((0, 3)), 66 * MS, PALM, depth_image(0.6), CAM, T, robot_nearer_than(0.5))
    assert added == 0 and len(out) == 0


def test_a_moved_object_an_old_point_and_the_robot_in_its_place_drop_the_memory():
    obj = patch(1.0)
    robot = robot_nearer_than(0.9)
    # the camera sees past most of what it remembers: the object moved
    mem = OcclusionMemory(MemoryParams())
    mem.update(obj, 0, PALM, depth_image(1.0), CAM, T, robot)
    behind = depth_image(1.5)
    behind[:, : CAM.width // 2] = 600  # the robot in front of the left half
    assert mem.update(np.zeros((0, 3)), 66 * MS, PALM, behind, CAM, T, robot)[1] == 0
    # the palm moved far: the object with it
    mem = OcclusionMemory(MemoryParams(palm_still_m=0.08))
    mem.update(obj, 0, PALM, depth_image(1.0), CAM, T, robot)
    moved = PALM.copy()
    moved[:3, 3] = [0.1, 0.0, 0.0]
    assert mem.update(np.zeros((0, 3)), 66 * MS, moved, depth_image(0.6), CAM, T, robot)[1] == 0
    # hidden for longer than max_age_s since last seen
    mem = OcclusionMemory(MemoryParams(max_age_s=0.5))
    mem.update(obj, 0, PALM, depth_image(1.0), CAM, T, robot)
    assert mem.update(np.zeros((0, 3)), 300 * MS, PALM, depth_image(0.6), CAM, T, robot)[1] == len(obj)
    assert mem.update(np.zeros((0, 3)), 600 * MS, PALM, depth_image(0.6), CAM, T, robot)[1] == 0
    # the robot is where the points were (the gripper arrived): they go
    mem = OcclusionMemory(MemoryParams())
    mem.update(obj, 0, PALM, depth_image(1.0), CAM, T, robot)
    assert mem.update(np.zeros((0, 3)), 66 * MS, PALM, depth_image(0.6), CAM, T, robot_nearer_than(1.1))[1] == 0


def test_without_a_robot_model_nothing_is_remembered():
    mem = OcclusionMemory(MemoryParams())
    mem.update(patch(1.0), 0, PALM, depth_image(1.0), CAM, T, robot_nearer_than(0.9))
    out, added = mem.update(np.zeros((0, 3)), 66 * MS, PALM, depth_image(0.6), CAM, T, None)
    assert added == 0 and len(out) == 0
