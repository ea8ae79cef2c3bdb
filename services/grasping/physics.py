"""Physics test of a grasp: a floating Franka Hand closes on a free object and shakes it (ACRONYM's
idea, in MuJoCo instead of FleX).

Where it sits: `dataset.py` labels the GraspNet training grasps with it, and `bench/grasping.py`
judges the top-10 grasps of every set with it (on the sim's objects). The hand is the `hand`
subtree of common/robot/panda.xml (palm box, finger pads, finger tendon, equality and gripper
actuator), cut out with ElementTree, given a free joint and welded to a mocap target, so its
geometry and contact parameters are exactly the robot's.

The test, in the object's frame (object free at the origin, fingers open):
  1. the open hand at the grasp pose must not penetrate the object (> 2 mm): else "collision";
  2. without gravity, close the gripper (the position servo drives the width to 0 under its
     70 N force limit) for CLOSE_S: both pads must touch the object, else "miss";
  3. with gravity (along -z of the world, the object's frame), lift 5 cm and shake the hand for
     SHAKE_S: 2 cm, 2 Hz translations along every axis and +-15 degree turns about the approach
     axis; the object must still touch both pads (HandoverSim's rule): else "dropped". How far
     it slid in the hand is reported (drift_m).
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import mujoco
import numpy as np

from common.geometry import matrix_to_quat, quat_to_matrix

PANDA_XML = Path(__file__).resolve().parents[2] / "common" / "robot" / "panda.xml"
TIMESTEP = 0.002
CLOSE_S = 0.3
SHAKE_S = 0.8


def hand_mjcf() -> str:
    """An MJCF string with only the Franka Hand of panda.xml: body `hand` (free joint) welded to
    the mocap body `hand_target`."""
    src = ET.parse(PANDA_XML).getroot()
    root = ET.Element("mujoco", model="floating_hand")
    for tag in ("compiler", "default"):
        el = src.find(tag)
        if el is not None:
            root.append(copy.deepcopy(el))
    ET.SubElement(root, "option", timestep=str(TIMESTEP), gravity="0 0 0", cone="elliptic",
                  impratio="10")
    wb = ET.SubElement(root, "worldbody")
    hand = copy.deepcopy(next(b for b in src.iter("body") if b.get("name") == "hand"))
    hand.set("pos", "0 0 0")
    hand.set("quat", "1 0 0 0")
    hand.set("childclass", "panda")
    # A mocap body has no velocity as far as contacts know, so pads moved by one would slide
    # past the object: the hand is a free body welded to a mocap target instead.
    ET.SubElement(hand, "freejoint", name="hand_free")
    wb.append(hand)
    ET.SubElement(wb, "body", name="hand_target", mocap="true")
    contact = ET.SubElement(root, "contact")
    ET.SubElement(contact, "exclude", body1="left_finger", body2="right_finger")
    root.append(copy.deepcopy(src.find("tendon")))
    eq = copy.deepcopy(src.find("equality"))
    ET.SubElement(eq, "weld", body1="hand", body2="hand_target", solref="0.004 1")
    root.append(eq)
    act = ET.SubElement(root, "actuator")
    for a in src.find("actuator"):
        if a.get("name") == "gripper":
            act.append(copy.deepcopy(a))
    return ET.tostring(root, encoding="unicode")


def new_spec() -> mujoco.MjSpec:
    """A spec holding the floating hand; add the object (a free body named `object`) to it."""
    return mujoco.MjSpec.from_string(hand_mjcf())


@dataclass(frozen=True)
class PhysicsResult:
    success: bool
    reason: str  # "held", "collision", "miss", "dropped"
    drift_m: float = 0.0  # how far the object moved in the hand while shaken


class GraspPhysics:
    """A compiled hand + object world; `test(pose)` runs one physics test."""

    def __init__(self, model: mujoco.MjModel, object_body: str = "object"):
        self.m = model
        self.d = mujoco.MjData(model)
        self.hand_mocap = model.body("hand_target").mocapid[0]
        self.hand_qpos = model.jnt_qposadr[model.joint("hand_free").id]
        self.obj_body = model.body(object_body).id
        self.obj_joint_qpos = model.jnt_qposadr[model.body(object_body).jntadr[0]]
        self.obj_joint_dof = model.jnt_dofadr[model.body(object_body).jntadr[0]]
        self.left_pad = model.geom("left_pad").id
        self.right_pad = model.geom("right_pad").id
        hand_bodies = {model.body(n).id for n in ("hand", "left_finger", "right_finger")}
        self.hand_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] in hand_bodies}
        root = self.obj_body
        self.obj_geoms = {g for g in range(model.ngeom)
                          if self._root_of(model.geom_bodyid[g]) == root}
        self.finger_qpos = [model.jnt_qposadr[model.joint(n).id] for n in ("finger_joint1", "finger_joint2")]
        self.gripper = model.actuator("gripper").id

    def _root_of(self, body: int) -> int:
        while self.m.body_parentid[body] != 0:
            body = self.m.body_parentid[body]
        return body

    def _contacts(self) -> tuple[float, bool, bool]:
        """(deepest hand-object penetration, left pad touches, right pad touches)."""
        deepest, left, right = 0.0, False, False
        for i in range(self.d.ncon):
            c = self.d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in self.obj_geoms:
                g1, g2 = g2, g1
            if g1 not in self.hand_geoms or g2 not in self.obj_geoms:
                continue
            deepest = min(deepest, float(c.dist))
            left |= g1 == self.left_pad
            right |= g1 == self.right_pad
        return deepest, left, right

    def _set_hand(self, T: np.ndarray) -> None:
        self.d.mocap_pos[self.hand_mocap] = T[:3, 3]
        self.d.mocap_quat[self.hand_mocap] = matrix_to_quat(T[:3, :3])

    def _obj_in_hand(self, T_hand: np.ndarray) -> np.ndarray:
        p = self.d.xpos[self.obj_body]
        return T_hand[:3, :3].T @ (p - T_hand[:3, 3])

    def test(self, pose: np.ndarray, shake: bool = True, object_pose: np.ndarray | None = None) -> PhysicsResult:
        """One physics test of the hand pose `pose` (4, 4) in the world; the object starts at
        `object_pose` (default: its rest frame = the world). Gravity is the world's -z."""
        m, d = self.m, self.d
        mujoco.mj_resetData(m, d)
        m.opt.gravity[:] = 0.0
        if object_pose is None:
            d.qpos[self.obj_joint_qpos:self.obj_joint_qpos + 7] = [0, 0, 0, 1, 0, 0, 0]
        else:
            d.qpos[self.obj_joint_qpos:self.obj_joint_qpos + 3] = object_pose[:3, 3]
            d.qpos[self.obj_joint_qpos + 3:self.obj_joint_qpos + 7] = matrix_to_quat(object_pose[:3, :3])
        for q in self.finger_qpos:
            d.qpos[q] = 0.04
        d.ctrl[self.gripper] = 0.08
        self._set_hand(pose)
        d.qpos[self.hand_qpos:self.hand_qpos + 3] = pose[:3, 3]
        d.qpos[self.hand_qpos + 3:self.hand_qpos + 7] = matrix_to_quat(pose[:3, :3])
        mujoco.mj_forward(m, d)
        deepest, _, _ = self._contacts()
        if deepest < -0.002:
            return PhysicsResult(False, "collision")
        d.ctrl[self.gripper] = 0.0
        for _ in range(int(CLOSE_S / TIMESTEP)):
            mujoco.mj_step(m, d)
        _, left, right = self._contacts()
        if not (left and right):
            return PhysicsResult(False, "miss")
        if not shake:
            return PhysicsResult(True, "held")
        m.opt.gravity[:] = (0.0, 0.0, -9.81)
        ref = self._obj_in_hand(pose)
        steps = int(SHAKE_S / TIMESTEP)
        for k in range(steps):
            t = k * TIMESTEP
            T = pose.copy()
            lift = min(t / 0.2, 1.0) * 0.05
            phase = 2 * np.pi * 2.0 * t
            amp = 0.02 * min(max(t - 0.2, 0.0) / 0.1, 1.0)
            T[:3, 3] += [amp * np.sin(phase), amp * np.sin(phase + 2.1), lift + amp * np.sin(phase + 4.2)]
            ang = np.radians(15.0) * np.sin(phase) * (amp / 0.02)
            c, s = np.cos(ang), np.sin(ang)
            T[:3, :3] = pose[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            self._set_hand(T)
            mujoco.mj_step(m, d)
        _, left, right = self._contacts()
        T_end = np.eye(4)
        T_end[:3, :3] = quat_to_matrix(d.mocap_quat[self.hand_mocap])
        T_end[:3, 3] = d.mocap_pos[self.hand_mocap]
        drift = float(np.linalg.norm(self._obj_in_hand(T_end) - ref))
        # HandoverSim's rule: held while both fingers touch the object. The drift of the object
        # in the hand is reported, not judged: a deformable's root panel swings while held.
        if not (left and right):
            return PhysicsResult(False, "dropped", drift)
        return PhysicsResult(True, "held", drift)

    def test_many(self, poses: np.ndarray, progress: Callable[[int], None] | None = None,
                  object_pose: np.ndarray | None = None) -> np.ndarray:
        out = np.zeros(len(poses), bool)
        for k, p in enumerate(poses):
            out[k] = self.test(p, object_pose=object_pose).success
            if progress is not None:
                progress(1)
        return out


def object_cloud(model: mujoco.MjModel, data: mujoco.MjData, object_geoms: set[int],
                 eye: np.ndarray, target: np.ndarray, width: int = 64, height: int = 64,
                 fov_deg: float = 30.0, max_dist: float = 3.0) -> np.ndarray:
    """Points (N, 3) where rays from a pinhole camera at `eye` looking at `target` hit the
    object's geoms (a depth render without a GL context: mujoco.mj_multiRay)."""
    fwd = target - eye
    fwd = fwd / np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    f = 0.5 / np.tan(np.radians(fov_deg) / 2)
    u = (np.arange(width) + 0.5) / width - 0.5
    v = (np.arange(height) + 0.5) / height - 0.5
    uu, vv = np.meshgrid(u, v)
    dirs = f * fwd[None, :] + uu.reshape(-1, 1) * right[None, :] - vv.reshape(-1, 1) * up[None, :]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    n = len(dirs)
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n, np.float64)
    mujoco.mj_multiRay(model, data, eye.astype(np.float64), dirs.ravel().astype(np.float64), None, True, -1,
                       geomid, dist, None, n, max_dist)
    hit = (dist >= 0) & np.isin(geomid, list(object_geoms))
    return (eye[None, :] + dirs[hit] * dist[hit, None]).astype(np.float32)
