"""Camera: intrinsics and optical-frame pose agree with what MuJoCo renders; Kinect-like depth errors."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from services.sim.camera import (  # noqa: E402
    CameraRenderer, DepthBias, camera_optical_pose, intrinsics_from_fovy, kinect_depth, look_at_mj_rotation, project,
)
from services.sim.config import DepthNoiseConfig  # noqa: E402

W, H = 320, 180


def scene_with_marker(marker, cam_pos=(0.3, -0.85, 0.5), look_at=(0.62, 0.0, 0.3), fovy=59.0):
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth, spec.visual.global_.offheight = W, H
    spec.visual.quality.offsamples = 0
    spec.worldbody.add_light(pos=[0, 0, 3], dir=[0, 0, -1])
    R = look_at_mj_rotation(np.array(cam_pos), np.array(look_at))
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, R.reshape(9))
    spec.worldbody.add_camera(name="kinect", pos=list(cam_pos), quat=q.tolist(), fovy=fovy)
    # a small cube facing the camera and a far wall behind it
    spec.worldbody.add_geom(name="marker", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.01, 0.01],
                            pos=list(marker), quat=q.tolist(), rgba=[1, 0, 0, 1])
    spec.worldbody.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=[3, 0.01, 3], pos=[0, 2.0, 0],
                            rgba=[0.8, 0.8, 0.8, 1])
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def rendered():
    points = [np.array([0.62, 0.0, 0.30]), np.array([0.75, 0.15, 0.45]), np.array([0.45, -0.10, 0.20])]
    out = []
    for p in points:
        model, data = scene_with_marker(p)
        labels = np.zeros(model.ngeom, np.uint8)
        labels[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "marker")] = 2
        r = CameraRenderer(model, "kinect", W, H, labels, np.zeros(model.ngeom, np.uint8))
        r.update_scene(data, r.scenes[0])
        T = camera_optical_pose(model, data, r.cam_id)
        frame = r.render_scene(r.scenes[0], 0, T, segmentation=True)
        r.close()
        out.append((p, T, frame))
    return out


def test_known_world_point_projects_onto_its_depth(rendered):
    K = intrinsics_from_fovy(W, H, 59.0)
    for p, T, frame in rendered:
        pc = T[:3, :3].T @ (p - T[:3, 3])
        assert pc[2] > 0  # optical z looks forward
        u, v = project(pc[None], K)[0]
        mask = frame.labels == 2
        assert mask.any()
        vs, us = np.nonzero(mask)
        # the marker's pixels are centred where the intrinsics and pose put its centre
        assert abs(us.mean() - u) < 1.0 and abs(vs.mean() - v) < 1.0
        # its front face is 1 cm nearer than its centre; the depth there is the true z-depth
        assert abs(frame.depth_m[int(round(v)), int(round(u))] - (pc[2] - 0.01)) < 0.002
        assert frame.color[int(round(v)), int(round(u)), 0] > 100  # red marker


def test_optical_frame_axes(rendered):
    _, T, _ = rendered[0]
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    # looking from the -y side towards +y (and down a little); image y points down, so the
    # optical y axis has a negative world z component
    assert R[1, 2] > 0.8 and R[2, 1] < 0


def test_depth_noise_within_the_kinect_spec():
    cfg = DepthNoiseConfig()
    rng = np.random.default_rng(0)
    for z0 in (0.5, 1.0, 2.0):
        depth = np.full((200, 200), z0, np.float32)
        color = np.full((200, 200, 3), 180, np.uint8)
        bias = DepthBias.sample(cfg, rng)
        d = kinect_depth(depth, color, cfg, bias, rng).astype(float) / 1000.0
        valid = d > 0
        assert valid.mean() > 0.99
        err = d[valid] - z0
        assert err.std() <= 0.017
        assert abs(err.mean()) < 0.011 + 0.001 * z0


def test_flagged_surfaces_lose_depth_and_dark_colour_alone_does_not():
    rng = np.random.default_rng(1)
    depth = np.full((100, 100), 1.0, np.float32)
    color = np.full((100, 100, 3), 200, np.uint8)
    color[:, :50] = 10  # a black half (dark skin, a black sleeve: fine for time-of-flight)
    flagged = np.zeros((100, 100), bool)
    flagged[:50, 50:] = True  # a bright quarter the object table flags dark (IR-absorbing)
    shiny = np.zeros((100, 100), bool)
    shiny[50:, :50] = True
    d = kinect_depth(depth, color, DepthNoiseConfig(), DepthBias(0.0, 0.0), rng, invalid_mask=flagged)
    assert (d[:50, 50:] == 0).mean() > 0.7
    assert (d[:, :50] == 0).mean() < 0.02 and (d[50:, 50:] == 0).mean() < 0.02
    d = kinect_depth(depth, color, DepthNoiseConfig(), DepthBias(0.0, 0.0), rng, shiny_mask=shiny)
    assert 0.2 < (d[50:, :50] == 0).mean() < 0.9  # in patches
    # the optional luminance rule blanks the black half too
    d = kinect_depth(depth, color, DepthNoiseConfig(dark_luminance=0.12), DepthBias(0.0, 0.0), rng)
    assert (d[:, :50] == 0).mean() > 0.7


def test_flying_pixels_and_gaps_at_depth_edges():
    cfg = DepthNoiseConfig(random_std_m=0.0, random_dropout=0.0)
    rng = np.random.default_rng(2)
    depth = np.full((60, 60), 2.0, np.float32)
    depth[:, :30] = 0.8  # a near surface on the left
    color = np.full((60, 60, 3), 200, np.uint8)
    d = kinect_depth(depth, color, cfg, DepthBias(0.0, 0.0), rng).astype(float) / 1000.0
    edge = d[:, 29:31]
    between = (edge > 0.82) & (edge < 1.98)
    assert between.mean() > 0.2  # mixed returns across the silhouette
    assert (edge == 0).any()  # and some missing ones
    interior = d[:, 5:25]
    assert np.allclose(interior, 0.8, atol=1e-3)


def test_out_of_range_is_missing():
    cfg = DepthNoiseConfig(enabled=False)
    depth = np.array([[0.1, 1.0, 3.0]], np.float32)
    d = kinect_depth(depth, np.full((1, 3, 3), 200, np.uint8), cfg, DepthBias(0, 0), np.random.default_rng(0))
    assert d.tolist() == [[0, 1000, 0]]
