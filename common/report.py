"""Pictures of a recorded handover, made offline from its MCAP file (used by `handover demo`).

- ``grasp_choice.png``: the camera image at the moment the planner first committed to a grasp
  (TaskStatus leaves waiting), with the hand cloud (red), object cloud (green) and the chosen
  grasp's gripper (yellow: palm, fingers, approach axis) projected into it.
- ``timeline.png``: task state, best grasp score and TCP distance to the object cloud over time.

Everything comes from what the services said on the bus, never from the sim's ground truth, so
the same pictures can be made from a recording of a real robot.
"""

from __future__ import annotations

import bisect
from pathlib import Path

import numpy as np

from common import messages as m
from common.geometry import invert, pose_to_matrix
from common.recording import read_messages

# States in which no grasp is chosen yet (planner/task.py names them).
WAITING_STATES = {"", "wait", "waiting", "home", "wait_home", "idle", "track_object", "hold_stale", "pause"}


def _load(path: Path) -> dict[str, list[tuple[int, m.Message]]]:
    keys = ["camera/rgbd", "perception/clouds", "grasping/grasps", "planner/status", "robot/state", "clock"]
    out: dict[str, list[tuple[int, m.Message]]] = {k: [] for k in keys}
    state_every = 0
    for rec in read_messages(path, keys):
        suffix = next(k for k in keys if rec.key.endswith(k))
        if suffix == "robot/state":
            state_every += 1
            if state_every % 10:  # 25-100 Hz is plenty for a plot
                continue
        try:
            msg = rec.decode()
        except Exception:
            continue
        out[suffix].append((msg.header.stamp_ns, msg))
    return out


def _nearest(items: list[tuple[int, m.Message]], t: int) -> m.Message | None:
    if not items:
        return None
    stamps = [s for s, _ in items]
    i = bisect.bisect_left(stamps, t)
    cands = [j for j in (i - 1, i) if 0 <= j < len(items)]
    return items[min(cands, key=lambda j: abs(stamps[j] - t))][1]


def _project(points: np.ndarray, frame: m.RgbdFrame) -> np.ndarray:
    T_cam_base = invert(pose_to_matrix(frame.camera_pose))
    pc = points @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    k = frame.intrinsics
    z = np.clip(pc[:, 2], 1e-6, None)
    uv = np.stack([k.fx * pc[:, 0] / z + k.cx, k.fy * pc[:, 1] / z + k.cy], axis=1)
    uv[pc[:, 2] <= 0] = -1
    return uv


def _color_image(frame: m.RgbdFrame) -> np.ndarray:
    import cv2

    if frame.color.encoding == "jpeg":
        return cv2.imdecode(np.asarray(frame.color.data), cv2.IMREAD_COLOR)
    return cv2.cvtColor(np.asarray(frame.color.data), cv2.COLOR_RGB2BGR)


def gripper_lines(T_hand: np.ndarray, width: float = 0.08) -> list[np.ndarray]:
    """Line segments (base frame) sketching the Franka hand at a grasp pose (DESIGN convention)."""
    w = width / 2
    pts = {
        "palm_l": (0, -w, 0.0584), "palm_r": (0, w, 0.0584),
        "tip_l": (0, -w, 0.1034), "tip_r": (0, w, 0.1034),
        "base": (0, 0, 0.0), "neck": (0, 0, 0.0584), "appr": (0, 0, 0.16),
    }
    P = {k: T_hand[:3, :3] @ np.array(v) + T_hand[:3, 3] for k, v in pts.items()}
    return [np.stack([P[a], P[b]]) for a, b in
            (("palm_l", "palm_r"), ("palm_l", "tip_l"), ("palm_r", "tip_r"), ("base", "neck"), ("neck", "appr"))]


def grasp_choice_picture(data: dict, out: Path) -> Path | None:
    import cv2

    statuses = data["planner/status"]
    chosen = next(((t, s) for t, s in statuses if s.state not in WAITING_STATES and s.grasp_id is not None), None)
    if chosen is None:
        chosen = next(((t, s) for t, s in statuses if s.state not in WAITING_STATES), None)
    t = chosen[0] if chosen else (data["camera/rgbd"][len(data["camera/rgbd"]) // 2][0] if data["camera/rgbd"] else None)
    if t is None:
        return None
    frame = _nearest(data["camera/rgbd"], t)
    if frame is None:
        return None
    img = _color_image(frame)
    clouds = _nearest(data["perception/clouds"], t)
    if clouds is not None:
        for pts, color in ((clouds.object_points, (0, 200, 0)), (clouds.hand_points, (0, 0, 230))):
            for u, v in _project(np.asarray(pts, np.float64), frame).astype(int):
                if 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
                    cv2.circle(img, (int(u), int(v)), 1, color, -1)
    grasps = _nearest(data["grasping/grasps"], t)
    status = chosen[1] if chosen else None
    if grasps is not None and len(grasps.ids):
        idx = 0
        if status is not None and status.grasp_id is not None:
            hits = np.nonzero(np.asarray(grasps.ids) == status.grasp_id)[0]
            idx = int(hits[0]) if len(hits) else 0
        for seg in gripper_lines(np.asarray(grasps.poses[idx])):
            a, b = _project(seg, frame).astype(int)
            cv2.line(img, tuple(int(x) for x in a), tuple(int(x) for x in b), (0, 230, 255), 2)
    label = f"grasp choice: {status.state if status else '?'}  id={status.grasp_id if status else '-'}"
    cv2.putText(img, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    path = out / "grasp_choice.png"
    cv2.imwrite(str(path), img)
    return path


def timeline_picture(data: dict, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stamps = [t for k in data for t, _ in data[k]]
    if not stamps:
        return None
    t0 = min(stamps)
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    st = data["planner/status"]
    names = list(dict.fromkeys(s.state for _, s in st))
    if st:
        ts = [(t - t0) * 1e-9 for t, _ in st] + [(max(stamps) - t0) * 1e-9]
        ys = [names.index(s.state) for _, s in st]
        axes[0].step(ts, ys + ys[-1:], where="post")
        axes[0].set_yticks(range(len(names)), names)
    axes[0].set_ylabel("task state")
    gs = data["grasping/grasps"]
    if gs:
        axes[1].plot([(t - t0) * 1e-9 for t, _ in gs], [float(g.scores[0]) if len(g.scores) else np.nan for _, g in gs])
    axes[1].set_ylabel("best grasp score")
    clouds = data["perception/clouds"]
    states = data["robot/state"]
    if clouds and states:
        cs = [t for t, _ in clouds]
        xs, ds = [], []
        for t, s in states:
            i = bisect.bisect_right(cs, t) - 1
            if i < 0 or len(clouds[i][1].object_points) == 0 or t - cs[i] > 5e8:
                continue
            c = np.asarray(clouds[i][1].object_points).mean(axis=0)
            xs.append((t - t0) * 1e-9)
            ds.append(float(np.linalg.norm(np.asarray(s.ee_pose.position) - c)))
        axes[2].plot(xs, ds)
    axes[2].set_ylabel("TCP to object (m)")
    axes[2].set_xlabel("time (s, clock in use)")
    fig.tight_layout()
    path = out / "timeline.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_report(mcap: Path, out: Path) -> list[Path]:
    data = _load(Path(mcap))
    paths = [grasp_choice_picture(data, Path(out)), timeline_picture(data, Path(out))]
    return [p for p in paths if p is not None]
