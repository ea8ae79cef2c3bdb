"""The simulated cell: one MuJoCo world per episode (table, Panda, camera, giver, object, bin).

Built with mujoco.MjSpec from parts owned elsewhere: the Panda of common/robot/panda.xml
(attached with the prefix ``panda/``), the giver's hand and arm of services/sim/human.py and the
objects of services/sim/objects.py. The sim service (services/sim/service.py) owns a `World`,
advances it with `step_to(t)` at the requested real-time factor and publishes what it sees;
tests, benches and dataset tools use it directly.

Layout (all in the robot ``base`` frame, which is MuJoCo's world frame):
- the robot base stands on the table top, which is the plane z = 0 (`TABLE_TOP_Z`); the table
  spans x in [-0.35, 0.80], y in [-0.70, 0.70]; the floor is 0.75 m below;
- the giver stands at the table's far edge (+x) and presents objects in the handover zone,
  about 0.5-0.7 m in front of the robot and 0.3-0.5 m above the table; at rest the giver's hand
  hangs beyond the table edge (`GIVER_REST_BACK_M` plus the object's size), so what it holds
  starts clear of the table;
- the camera (the paper's Azure Kinect) stands beside the robot on the -y side, about 0.9 m
  from the handover zone, looking at it (config: camera.position / camera.look_at);
- clutter scenarios put a bin on a stand at `BIN_CENTER` (floor at `BIN_FLOOR_Z`), beside the
  handover zone on the camera's far side, filled with objects 10-20 cm from the presented hand,
  so their points fall inside the perception's 20 cm crop around the palm.

Physics: 1 ms steps (implicitfast integrator, elliptic friction cones: the pads must hold thin
objects), control ticks of `control_dt` (4 ms, 250 Hz) between which the giver's mocap pose, the weld
and the driver's setpoints are updated and the judge looks at the contacts. The giver holds the
object with a weld equality between ``human_palm`` and the object, switched off at release.

Labels (GroundTruth segmentation): geoms of the giver (bodies named ``human*``) are 1, of the
handed object 2, of the robot 3, everything else (table, bin, clutter) 0.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.errors import ConfigError  # noqa: E402
from common.robot.limits import Q_HOME  # noqa: E402
from services.sim import human as human_mod  # noqa: E402
from services.sim import objects as objects_mod  # noqa: E402
from services.sim.camera import camera_optical_pose, look_at_mj_rotation  # noqa: E402
from services.sim.config import CameraConfig, DriverConfig, JudgeConfig  # noqa: E402
from services.sim.judge import ContactSummary, Judge, JudgeEvent  # noqa: E402
from services.sim.robot import PANDA_XML, SimRobot  # noqa: E402
from services.sim.scenario import Scenario  # noqa: E402

TABLE_TOP_Z = 0.0
TABLE_X = (-0.35, 0.80)
TABLE_Y = (-0.70, 0.70)
FLOOR_Z = -0.75
BIN_CENTER = (0.55, 0.24)
BIN_SIZE = (0.32, 0.26, 0.12)  # outer x, y, height
BIN_FLOOR_Z = 0.22  # on a stand, so its contents sit 10-20 cm from the presented hand
CAMERA_NAME = "kinect"
# GiverParams the world sets unless a scenario's [giver] table says otherwise: the rest pose
# 0.45 m behind the handover pose puts the hanging hand 0.2 m beyond the table edge, plus the
# object's largest size, so that whatever it holds (a towel laid out flat at the start) starts
# clear of the table instead of inside it.
GIVER_REST_BACK_M = 0.45
OFFER_MIN_X = 0.45  # the robot's hand at home reaches x = 0.4
OFFER_MIN_Z = 0.08
OFFER_MAX_SHIFT = 0.2
LABEL_BG, LABEL_HAND, LABEL_OBJECT, LABEL_ROBOT = 0, 1, 2, 3
FLAG_DARK, FLAG_SHINY = 1, 2


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """One rotation matrix -> wxyz quaternion (MuJoCo's routine: ~50x faster than the batched one)."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def _quat_of(R: np.ndarray) -> list[float]:
    return [float(v) for v in mat_to_quat(R)]


@dataclass(frozen=True)
class TruthSample:
    object_pose: np.ndarray | None  # (4, 4) in base
    palm_pose: np.ndarray  # (4, 4) in base


class World:
    """One episode of the cell: build from a scenario and a seed, then `step_to` times."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        *,
        object_override: str | None = None,
        object_mass: float = 0.2,
        timestep: float = 0.001,
        control_dt: float = 0.004,
        camera: CameraConfig | None = None,
        driver: DriverConfig | None = None,
        judge: JudgeConfig | None = None,
    ):
        self.scenario = scenario if object_override is None else scenario.with_object(object_override)
        self.seed = int(seed)
        self.camera_cfg = camera or CameraConfig()
        self.timestep = float(timestep)
        self.substeps = max(1, int(round(control_dt / timestep)))
        self.control_dt = self.substeps * self.timestep
        # Separate streams so that adding, say, clutter does not change the giver's motion.
        root = np.random.SeedSequence([self.seed, 4])
        s_hand, s_obj, s_clutter, s_script, s_misc = root.spawn(5)
        self.rng_misc = np.random.default_rng(s_misc)

        self.object_spec = self._resolve_object(self.scenario.object, object_mass)
        spec = self._build_spec()
        wb = spec.worldbody

        # The giver (a bare open hand wandering the handover zone when there is no object).
        self.hand_params = human_mod.HandParams.sample(np.random.default_rng(s_hand))
        self.grip = self._choose_grip(np.random.default_rng(s_hand.spawn(1)[0]))
        self.human = human_mod.add_human(spec, wb, self.hand_params, self.grip, obj=self.object_spec)
        script_seed = int(np.random.default_rng(s_script).integers(1 << 31))
        self.script = self._make_script(script_seed)

        # The handed object, welded to the palm at the grip's pose (released by the judge).
        self.object_handle = None
        self.grip_pose = np.eye(4)
        if self.object_spec is not None:
            self.object_handle = objects_mod.add_object(spec, wb, self.object_spec, name="object",
                                                        rng=np.random.default_rng(s_obj))
            self.grip_pose = np.asarray(human_mod.object_grip_pose(self.grip, self.object_spec, self.hand_params), float)
            weld = spec.add_equality()
            weld.type = mujoco.mjtEq.mjEQ_WELD
            weld.objtype = mujoco.mjtObj.mjOBJ_BODY
            weld.name = "giver_grip"
            weld.name1 = self.human.palm_body
            weld.name2 = self.object_handle.root_body
            data = np.zeros(len(weld.data))
            data[3:6] = self.grip_pose[:3, 3]  # relpose: the object's root body in the palm frame
            data[6:10] = mat_to_quat(self.grip_pose[:3, :3])
            data[10] = 1.0  # torquescale
            weld.data = data
            weld.solref = [0.01, 1.0]

        self.clutter_handles: list = []
        if self.scenario.clutter > 0:
            self._add_bin(wb)
            self._add_clutter(spec, wb, np.random.default_rng(s_clutter))

        try:
            self.model = spec.compile()
        except Exception as exc:
            raise ConfigError(f"the world of scenario {self.scenario.name!r} does not compile: {exc}") from None
        self.spec = spec
        self.data = mujoco.MjData(self.model)
        self._index()
        self.robot = SimRobot(self.model, self.data, driver)
        self._reset_state()
        judge_cfg = judge or JudgeConfig()
        self.goal = self._home_tcp() if judge_cfg.goal is None else np.asarray(judge_cfg.goal, float)
        self.judge = Judge(judge_cfg, self.goal, timeout_s=self.scenario.timeout_s,
                           bare_hand=self.object_spec is None)
        self.events: list[JudgeEvent] = []
        self.last_contacts: ContactSummary | None = None
        self.released = False

    # --- building ----------------------------------------------------------------------------
    def _resolve_object(self, name: str | None, mass: float):
        if name is None:
            return None
        if Path(name).suffix.lower() in (".obj", ".stl"):
            return objects_mod.mesh_object_spec(name, mass)
        return objects_mod.get_object(name)

    def _choose_grip(self, rng: np.random.Generator) -> str:
        if self.object_spec is None:
            return human_mod.BARE_GRIP
        if self.scenario.grip != "auto":
            if self.scenario.grip not in human_mod.GRIPS:
                raise ConfigError(f"scenario {self.scenario.name}: grip {self.scenario.grip!r} is not one of "
                                  f"{human_mod.GRIPS} (or auto)")
            return self.scenario.grip
        grips = self.object_spec.grips or ("side",)
        return str(grips[int(rng.integers(len(grips)))])

    def _make_script(self, seed: int):
        """The giver's scripted motion from the scenario (its [giver] table passes through)."""
        sc = self.scenario
        defaults = {}
        if self.object_spec is not None:
            defaults["rest_back_m"] = GIVER_REST_BACK_M + float(max(self.object_spec.extents))
        extra = dict(defaults, **sc.giver)
        try:
            if self.object_spec is None:
                return human_mod.BareHandScript(human_mod.BareHandParams(seed=seed, **extra))

            def make(**more):
                return human_mod.GiverScript(human_mod.GiverParams(
                    grip=self.grip, hand_angle_deg=sc.hand_angle_deg,
                    rotate_on_robot_motion_deg=sc.rotate_deg or None, pull_back_and_reoffer=sc.pullback,
                    seed=seed, **dict(extra, **more)))

            script = make()
            if "handover_position" in sc.giver:
                return script
            # Keep what is offered clear of the robot waiting at home and above the table: a
            # newspaper held by one end must not start the episode touching the robot's wrist
            # (HandoverSim would count that as the robot taking it).
            shift = self._offer_clearance(script)
            if np.any(shift != 0):
                base = np.asarray(human_mod.GiverParams().handover_position if "handover_position" not in extra
                                  else extra["handover_position"], float)
                script = make(handover_position=tuple(float(v) for v in base + shift))
            return script
        except TypeError as exc:
            raise ConfigError(f"scenario {sc.name}: bad [giver] parameter ({exc})") from None

    def _offer_clearance(self, script) -> np.ndarray:
        """How far to move the handover pose so the object's box stays beyond OFFER_MIN_X and above
        the table by OFFER_MIN_Z (capped at OFFER_MAX_SHIFT so the robot can still reach it)."""
        half = np.asarray(self.object_spec.extents, float) / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        T = np.eye(4)
        T[:3, :3] = script.R_handover
        T[:3, 3] = script.handover_position
        T = T @ self.grip_pose_for_script()
        pts = corners @ T[:3, :3].T + T[:3, 3]
        shift = np.zeros(3)
        shift[0] = min(max(0.0, OFFER_MIN_X - pts[:, 0].min()), OFFER_MAX_SHIFT)
        shift[2] = min(max(0.0, TABLE_TOP_Z + OFFER_MIN_Z - pts[:, 2].min()), OFFER_MAX_SHIFT)
        return shift

    def grip_pose_for_script(self) -> np.ndarray:
        return np.asarray(human_mod.object_grip_pose(self.grip, self.object_spec, self.hand_params), float)

    def _build_spec(self) -> mujoco.MjSpec:
        spec = mujoco.MjSpec()
        spec.modelname = f"cell_{self.scenario.name}"
        spec.option.timestep = self.timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 5.0
        # Islands at rest (clutter settled in the bin) sleep until something touches them:
        # a bin of four objects costs 180 us per step awake, 60 us asleep.
        spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
        # Rendering cost on llvmpipe (CPU): an offscreen buffer of exactly the camera's size, and
        # coarser tessellation of capsules and cylinders (12 slices: at most 3.4% of a radius off,
        # 2 mm on the arm's links) take a 640x360 frame from ~25 to ~12 ms.
        w, h = self.camera_cfg.size
        spec.visual.global_.offwidth = w
        spec.visual.global_.offheight = h
        spec.visual.quality.numslices = 12
        spec.visual.quality.numstacks = 6
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0  # no multisampling: 3x cheaper on llvmpipe, and depth has none
        spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
        spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
        spec.visual.headlight.specular = [0.0, 0.0, 0.0]
        spec.visual.map.znear = 0.01
        wb = spec.worldbody

        cx, cy = (TABLE_X[0] + TABLE_X[1]) / 2, (TABLE_Y[0] + TABLE_Y[1]) / 2
        hx, hy = (TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2
        wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, 0.02],
                    pos=[cx, cy, TABLE_TOP_Z - 0.02], rgba=[0.62, 0.52, 0.40, 1.0], friction=[0.8, 0.01, 0.001])
        wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4.0, 4.0, 0.1],
                    pos=[0, 0, FLOOR_Z], rgba=[0.45, 0.45, 0.48, 1.0])
        # A back wall behind the giver keeps the depth image's background finite, like a lab.
        wb.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 3.0, 1.5],
                    pos=[2.2, 0, FLOOR_Z + 1.5], rgba=[0.80, 0.80, 0.78, 1.0], contype=0, conaffinity=0)
        wb.add_light(name="key", pos=[0.6, -0.6, 2.0], dir=[0, 0.3, -1], diffuse=[0.6, 0.6, 0.6],
                     specular=[0.1, 0.1, 0.1], castshadow=False)
        wb.add_light(name="fill", pos=[1.5, 0.8, 1.5], dir=[-0.6, -0.4, -0.7], diffuse=[0.3, 0.3, 0.3],
                     specular=[0, 0, 0], castshadow=False)

        panda = mujoco.MjSpec.from_file(str(PANDA_XML))
        spec.attach(panda, prefix="panda/", frame=wb.add_frame(pos=[0, 0, TABLE_TOP_Z]))

        pos = np.asarray(self.camera_cfg.position, float)
        R = look_at_mj_rotation(pos, np.asarray(self.camera_cfg.look_at, float))
        wb.add_camera(name=CAMERA_NAME, pos=pos.tolist(), quat=_quat_of(R), fovy=self.camera_cfg.fovy_deg)
        return spec

    def _add_bin(self, wb) -> None:
        bx, by = BIN_CENTER
        sx, sy, sz = BIN_SIZE
        t = 0.006
        color = [0.20, 0.35, 0.60, 1.0]
        wb.add_geom(name="bin_stand", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2 - 0.03, sy / 2 - 0.03, BIN_FLOOR_Z / 2],
                    pos=[bx, by, TABLE_TOP_Z + BIN_FLOOR_Z / 2], rgba=[0.55, 0.55, 0.58, 1.0])
        body = wb.add_body(name="bin", pos=[bx, by, TABLE_TOP_Z + BIN_FLOOR_Z])
        body.add_geom(name="bin_floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, t / 2],
                      pos=[0, 0, t / 2], rgba=color)
        for i, (px, py, hx, hy) in enumerate([
            (sx / 2 - t / 2, 0, t / 2, sy / 2), (-sx / 2 + t / 2, 0, t / 2, sy / 2),
            (0, sy / 2 - t / 2, sx / 2, t / 2), (0, -sy / 2 + t / 2, sx / 2, t / 2),
        ]):
            body.add_geom(name=f"bin_wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, sz / 2],
                          pos=[px, py, sz / 2], rgba=color)

    def _add_clutter(self, spec, wb, rng: np.random.Generator) -> None:
        pool = [k for k in objects_mod.CLUTTER if self.object_spec is None or k != self.object_spec.name]
        picks = rng.choice(len(pool), size=self.scenario.clutter, replace=len(pool) < self.scenario.clutter)
        for i, k in enumerate(picks):
            h = objects_mod.add_object(spec, wb, objects_mod.get_object(pool[int(k)]), name=f"clutter{i}", rng=rng)
            self.clutter_handles.append(h)

    def _object_body_name(self) -> str:
        return self.object_handle.root_body

    def _index(self) -> None:
        m = self.model
        ngeom = m.ngeom
        body_names = [m.body(i).name for i in range(m.nbody)]

        def root_named(b: int) -> str:
            # name of the child of the world that body b hangs under
            while m.body_parentid[b] != 0:
                b = m.body_parentid[b]
            return body_names[b]

        roots = [root_named(b) if b else "world" for b in range(m.nbody)]
        self.body_is_robot = np.array([r.startswith("panda/") for r in roots])
        self.body_is_human = np.array([body_names[b].startswith("human") or roots[b].startswith("human")
                                       for b in range(m.nbody)])
        self.object_body = -1
        if self.object_spec is not None:
            self.object_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, self._object_body_name())
            if self.object_body < 0:
                raise ConfigError(f"the object body {self._object_body_name()!r} is not in the world")
        obj_root = body_names[self.object_body] if self.object_body >= 0 else None
        self.body_is_object = np.array([obj_root is not None and roots[b] == obj_root for b in range(m.nbody)])
        gb = m.geom_bodyid
        self.geom_robot = self.body_is_robot[gb]
        self.geom_human = self.body_is_human[gb] & ~self.geom_robot
        self.geom_object = self.body_is_object[gb]
        support = {"table", "floor", "bin_stand", "bin_floor", "bin_wall0", "bin_wall1", "bin_wall2", "bin_wall3"}
        self.geom_support = np.array([m.geom(i).name in support for i in range(ngeom)])
        self.left_pad = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "panda/left_pad")
        self.right_pad = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "panda/right_pad")
        if self.left_pad < 0 or self.right_pad < 0:
            raise ConfigError("panda.xml must name its finger pad geoms left_pad and right_pad")
        labels = np.zeros(ngeom, np.uint8)
        labels[self.geom_human] = LABEL_HAND
        labels[self.geom_object] = LABEL_OBJECT
        labels[self.geom_robot] = LABEL_ROBOT
        self.label_of_geom = labels
        # Surfaces the depth camera loses (the object table says which parts are dark or shiny).
        flags = np.zeros(ngeom, np.uint8)
        handles = ([self.object_handle] if self.object_handle is not None else []) + self.clutter_handles
        for h in handles:
            for gname in h.dark_geoms:
                flags[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, gname)] |= FLAG_DARK
            for gname in h.shiny_geoms:
                flags[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, gname)] |= FLAG_SHINY
        self.flags_of_geom = flags
        self.palm_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, self.human.palm_body)
        self.palm_mocap = m.body_mocapid[self.palm_body]
        # Kinect body-tracker joints from human.py's sites (its thumb_tip is the tracker's THUMB).
        self._keypoint_sites = [
            ("thumb" if key == "thumb_tip" else key, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site))
            for key, site in self.human.sites.items()]
        self.weld_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "giver_grip")
        self.cam_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        self.obj_qadr = -1
        if self.object_body >= 0:
            jnt = m.body_jntadr[self.object_body]
            if jnt >= 0 and m.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_FREE:
                self.obj_qadr = m.jnt_qposadr[jnt]

    def _reset_state(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        # The arm starts at home with the gripper open (panda.xml's keyframe "home").
        self.set_arm(Q_HOME)
        palm = self.script.palm_pose(0.0, False)
        self.set_palm(palm)
        if self.obj_qadr >= 0:
            T = palm @ self.grip_pose
            d.qpos[self.obj_qadr:self.obj_qadr + 3] = T[:3, 3]
            d.qpos[self.obj_qadr + 3:self.obj_qadr + 7] = mat_to_quat(T[:3, :3])
        self.robot.reset()
        if self.clutter_handles:
            qpos_arm = d.qpos[self.robot.qadr].copy()
            self._drop_clutter()
            d.qpos[self.robot.qadr] = qpos_arm
        mujoco.mj_forward(m, d)
        self.robot.reset()

    def _home_tcp(self) -> np.ndarray:
        """The tcp at the home configuration: the default centre of the drop region."""
        d = mujoco.MjData(self.model)
        qadr = self.robot.qadr
        d.qpos[qadr] = Q_HOME
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.robot.tcp_site].copy()

    def _drop_clutter(self) -> None:
        """Lay the clutter flat in the bin, one above the other, and let it settle."""
        m, d = self.model, self.data
        bx, by = BIN_CENTER
        sx, sy, _ = BIN_SIZE
        z = TABLE_TOP_Z + BIN_FLOOR_Z + 0.008
        for h in self.clutter_handles:
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, h.root_body)
            jnt = m.body_jntadr[b]
            if jnt < 0:
                continue
            ex, ey, ez = h.spec.extents
            yaw = self.rng_misc.uniform(-0.4, 0.4) + (np.pi / 2 if ey > ex and sy < sx else 0.0)
            ex, ey = (ey, ex) if abs(yaw) > 0.8 else (ex, ey)
            mx, my = max(0.0, (sx - 0.02 - ex) / 2), max(0.0, (sy - 0.02 - ey) / 2)
            a = m.jnt_qposadr[jnt]
            d.qpos[a:a + 3] = [bx + self.rng_misc.uniform(-mx, mx), by + self.rng_misc.uniform(-my, my), z + ez / 2]
            d.qpos[a + 3:a + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            z += ez + 0.01
        # Let the clutter settle before the episode starts; the robot and the giver wait.
        mujoco.mj_step(m, d, nstep=int(0.8 / self.timestep))
        d.time = 0.0
        d.qvel[:] = 0.0

    # --- running -----------------------------------------------------------------------------
    def set_palm(self, T: np.ndarray, data: mujoco.MjData | None = None) -> None:
        """Put the giver's palm (its mocap body) at T; the weld carries the object in dynamics."""
        d = self.data if data is None else data
        d.mocap_pos[self.palm_mocap] = T[:3, 3]
        d.mocap_quat[self.palm_mocap] = mat_to_quat(T[:3, :3])

    def set_arm(self, q: np.ndarray, finger_width: float = 0.08, data: mujoco.MjData | None = None) -> None:
        """Put the arm at joint angles q and the fingers at finger_width (m between the pads),
        without dynamics: for resets and kinematic replays (`mujoco.mj_kinematics` after)."""
        d = self.data if data is None else data
        d.qpos[self.robot.qadr] = q
        d.qpos[self.robot.finger_qadr] = finger_width / 2

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step_to(self, t_s: float) -> None:
        """Run control ticks until sim time reaches t_s (never beyond by more than one tick)."""
        while self.data.time < t_s - 1e-9:
            self.tick()

    def tick(self) -> None:
        m, d = self.model, self.data
        t = float(d.time)
        self.set_palm(self.script.palm_pose(t + self.control_dt, self.robot.moving()))
        self.robot.update(t, self.control_dt)
        mujoco.mj_step(m, d, nstep=self.substeps)
        c = self.contacts()
        self.last_contacts = c
        evs = self.judge.update(float(d.time), c, presented=self.presented,
                                human_holds=not self.released, attempts=self.robot.gripper_closings)
        if self.judge.release_due and not self.released:
            self.release()
        self.events.extend(evs)

    @property
    def presented(self) -> bool:
        """The giver holds the object out in the handover pose (a bare hand: from the start)."""
        if self.object_spec is None:
            return True
        return self.script.presented_at is not None

    @property
    def giver_state(self) -> str:
        return self.script.state_at(self.time)

    def release(self) -> None:
        """The giver lets go: the weld holding the object switches off, the hand opens and withdraws."""
        self.released = True
        if self.weld_id >= 0:
            self.data.eq_active[self.weld_id] = 0
        if hasattr(self.script, "release"):
            self.script.release(float(self.data.time))

    @property
    def done(self) -> bool:
        return self.judge.ended

    def take_events(self) -> list[JudgeEvent]:
        out, self.events = self.events, []
        return out

    # --- observation -------------------------------------------------------------------------
    def contacts(self) -> ContactSummary:
        d = self.data
        n = d.ncon
        left = right = other = support = False
        force, pair, part = 0.0, "", ""
        if n:
            g = d.contact.geom[:n]
            g1, g2 = g[:, 0], g[:, 1]
            valid = (g1 >= 0) & (g2 >= 0)
            g1c, g2c = np.where(valid, g1, 0), np.where(valid, g2, 0)
            obj1, obj2 = self.geom_object[g1c] & valid, self.geom_object[g2c] & valid
            rob1, rob2 = self.geom_robot[g1c] & valid, self.geom_robot[g2c] & valid
            hum1, hum2 = self.geom_human[g1c] & valid, self.geom_human[g2c] & valid
            sup1, sup2 = self.geom_support[g1c] & valid, self.geom_support[g2c] & valid
            with_obj = (obj1 & ~obj2) | (obj2 & ~obj1)
            other_geom = np.where(obj1, g2c, g1c)
            left = bool(np.any(with_obj & (other_geom == self.left_pad)))
            right = bool(np.any(with_obj & (other_geom == self.right_pad)))
            touching = with_obj & self.geom_robot[other_geom] & (other_geom != self.left_pad) & (other_geom != self.right_pad)
            other = bool(np.any(touching))
            if other:
                g = int(other_geom[np.flatnonzero(touching)[0]])
                part = self.model.geom(g).name or f"geom {g}"
            support = bool(np.any((obj1 & sup2) | (obj2 & sup1)))
            rh = np.nonzero((rob1 & hum2) | (rob2 & hum1))[0]
            if len(rh):
                f6 = np.zeros(6)
                for i in rh:
                    mujoco.mj_contactForce(self.model, d, int(i), f6)
                    if float(f6[0]) > force:
                        force = float(f6[0])
                        r, h = (g1[i], g2[i]) if rob1[i] else (g2[i], g1[i])
                        pair = f"{self.model.geom(int(r)).name or r} / {self.model.geom(int(h)).name or h}"
        oz = float(d.xpos[self.object_body][2]) if self.object_body >= 0 else 1.0
        return ContactSummary(left, right, other, force, support, oz, tuple(self.robot.tcp_pose()[:3, 3]), pair, part)

    def camera_pose(self) -> np.ndarray:
        return camera_optical_pose(self.model, self.data, self.cam_id)

    def palm_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self.palm_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self.palm_body]
        return T

    def object_pose(self) -> np.ndarray | None:
        if self.object_body < 0:
            return None
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self.object_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self.object_body]
        return T

    def truth(self) -> TruthSample:
        return TruthSample(self.object_pose(), self.palm_pose())

    def keypoints(self) -> dict[str, np.ndarray]:
        """Ground-truth wrist, palm, hand tip, thumb and elbow positions in base (body tracker input)."""
        return {name: self.data.site_xpos[sid].copy() for name, sid in self._keypoint_sites}


def check_scenarios(names: list[str] | None = None, seeds: tuple[int, ...] = (0, 1), seconds: float = 4.0) -> list[str]:
    """Run each scenario's world to `seconds` (past the presentation) with nothing commanding the
    robot; returns what went wrong (physics blow-ups, objects fallen or taken, failure flags)."""
    from services.sim.scenario import list_scenarios, load_scenario

    problems = []
    for name in names or list_scenarios():
        for seed in seeds:
            w = World(load_scenario(name), seed)
            w.step_to(seconds)
            why = []
            if w.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
                why.append("physics unstable")
            if w.judge.flags:
                why.append(f"flags {w.judge.flags}")
            if w.released:
                why.append("released with nothing grasping")
            if w.object_spec is not None and w.object_pose()[2, 3] < 0.1:
                why.append("object below 0.1 m")
            if why:
                problems.append(f"{name} seed {seed}: {', '.join(why)}")
    return problems


if __name__ == "__main__":
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m services.sim.world",
                                description="Check that scenario worlds build and present their object cleanly.")
    p.add_argument("--check", nargs="*", metavar="SCENARIO", help="scenarios to check (default: all)")
    p.add_argument("--seeds", type=int, default=2, help="seeds 0..N-1 (default 2)")
    args = p.parse_args()
    found = check_scenarios(args.check or None, tuple(range(args.seeds)))
    print("\n".join(found) if found else "all scenarios present their object cleanly")
    sys.exit(1 if found else 0)
