"""`handover calibrate` in a MuJoCo world of the project's Panda (common/robot/panda.xml) holding a
ChArUco board in front of a fixed camera: it recovers the camera pose within 5 mm and 0.5 deg."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import json  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

mujoco = pytest.importorskip("mujoco")

from common import codec  # noqa: E402
from common import messages as m  # noqa: E402
from common.geometry import make_transform, matrix_to_pose  # noqa: E402
from services.perception.calibrate import BoardSpec, camera_matrix, detect_board, pose_error  # noqa: E402
from services.perception.cli import calibrate_main  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
W, H, FOVY = 640, 480, 55.0
CAM_POS = np.array([1.25, 0.25, 0.65])
CAM_TARGET = np.array([0.5, 0.0, 0.45])


def _scene(tmp: Path, spec: BoardSpec) -> Path:
    cv2.imwrite(str(tmp / "board.png"), spec.image(80))
    f = CAM_TARGET - CAM_POS
    f /= np.linalg.norm(f)
    x = np.cross(f, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    hx, hy = spec.squares_x * spec.square_m / 2, spec.squares_y * spec.square_m / 2
    xml = (ROOT / "common/robot/panda.xml").read_text()
    board = (f'<body name="calib_board" pos="0.01 -0.02 0.125" quat="0.998 0.05 0 0"><geom type="box" size="{hx} {hy} 0.002" '
             'material="board_mat" contype="0" conaffinity="0" mass="0.01"/></body>')
    xml = xml.replace('<site name="tcp"', board + '\n<site name="tcp"', 1)
    extra = (
        '<asset><texture name="board_tex" type="2d" file="board.png"/>'
        '<material name="board_mat" texture="board_tex" texrepeat="1 1" texuniform="false" emission="0.5"/></asset>'
        '<worldbody><light pos="1 0 2" dir="-0.3 0 -1" directional="true"/>'
        f'<camera name="calib_cam" pos="{CAM_POS[0]} {CAM_POS[1]} {CAM_POS[2]}" '
        f'xyaxes="{x[0]} {x[1]} {x[2]} {y[0]} {y[1]} {y[2]}" fovy="{FOVY}"/></worldbody>'
    )
    xml = xml.replace("</mujoco>", extra + "\n</mujoco>")
    path = tmp / "scene.xml"
    path.write_text(xml)
    return path


def _record(path: Path, scene: Path, spec: BoardSpec, n_views: int = 8) -> np.ndarray:
    """Render the board at arm poses that face the camera; write rgbd + robot/state to MCAP."""
    from mcap.writer import CompressionType, Writer

    model = mujoco.MjModel.from_xml_path(str(scene))
    data = mujoco.MjData(model)
    bid, cid, sid = model.body("calib_board").id, model.camera("calib_cam").id, model.site("tcp").id
    f = (H / 2) / np.tan(np.radians(FOVY) / 2)
    intr = m.Intrinsics(width=W, height=H, fx=f, fy=f, cx=(W - 1) / 2, cy=(H - 1) / 2)
    renderer = mujoco.Renderer(model, H, W)
    rng = np.random.default_rng(7)
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    T_true = None
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        ch = {k: w.register_channel(f"handover/cell0/{k}", "msgpack", w.register_schema(k, "jsonschema", b"{}"))
              for k in ("camera/rgbd", "robot/state")}
        views = 0
        t = 10**9
        while views < n_views:
            q = rng.uniform(lo, hi)
            data.qpos[:7] = q
            mujoco.mj_forward(model, data)
            p, n = data.xpos[bid], data.xmat[bid].reshape(3, 3)[:, 2]
            v = data.cam_xpos[cid] - p
            if not (n @ v / np.linalg.norm(v) > 0.8 and 0.5 < np.linalg.norm(v) < 0.95 and p[2] > 0.25):
                continue
            renderer.update_scene(data, camera="calib_cam")
            rgb = renderer.render()
            # the operator's part: keep poses where the camera sees most of the board
            if (d := detect_board(rgb, camera_matrix(f, f, (W - 1) / 2, (H - 1) / 2), spec)) is None or len(d.image_points) < 12:
                continue
            T_mj = make_transform(data.cam_xmat[cid].reshape(3, 3), data.cam_xpos[cid])
            T_true = T_mj @ np.diag([1.0, -1.0, -1.0, 1.0])  # MuJoCo camera -> optical frame
            T_tcp = make_transform(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])
            t += 10**9
            hdr = m.Header(stamp_ns=t, frame_id="camera")
            frame = m.RgbdFrame(header=hdr, color=m.Image(encoding="rgb8", width=W, height=H, data=np.ascontiguousarray(rgb)),
                                depth=np.zeros((H, W), np.uint16), intrinsics=intr,
                                camera_pose=m.Pose(position=(0.0, 0.0, 0.0)))
            state = m.RobotState(header=m.Header(stamp_ns=t + 2_000_000), q=q, dq=np.zeros(7), gripper_width=0.0,
                                 ee_pose=matrix_to_pose(T_tcp))
            w.add_message(ch["robot/state"], log_time=t, publish_time=t, data=codec.encode(state))
            w.add_message(ch["camera/rgbd"], log_time=t + 1, publish_time=t, data=codec.encode(frame))
            views += 1
        w.finish()
    renderer.close()
    return T_true


def test_calibrate_recovers_the_camera_pose(tmp_path, capsys):
    spec = BoardSpec()
    scene = _scene(tmp_path, spec)
    rec = tmp_path / "calib.mcap"
    T_true = _record(rec, scene, spec)
    out = tmp_path / "camera_pose.json"
    assert calibrate_main([str(rec), "-o", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["views"] >= 6
    from services.perception.drivers import load_camera_pose
    from common.geometry import pose_to_matrix

    dt, dang = pose_error(pose_to_matrix(load_camera_pose(out)), T_true)
    assert dt < 0.005 and dang < 0.5, (dt, dang, report)
