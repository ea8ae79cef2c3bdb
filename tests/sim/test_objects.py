"""The object catalogue: every object builds, compiles, rests on a table, has its declared mass
and size, and a scripted oracle grasp with the Franka Hand of common/robot/panda.xml holds it
while it is lifted and shaken; the towel and the T-shirt hang when held by one end."""

from __future__ import annotations

import struct
from pathlib import Path

import mujoco
import numpy as np
import pytest

from common.errors import HandoverError
from common.geometry import make_transform, matrix_to_quat
from services.sim.objects import (
    CLUTTER, HOUSEHOLD_A, HOUSEHOLD_B, OBJECTS, PAPER_OBJECTS, SYSTEMATIC, ObjectLoadError,
    add_object, mesh_object_spec, oracle_grasp_pose,
)

PANDA = Path(__file__).resolve().parents[2] / "common" / "robot" / "panda.xml"
WELD_IDENTITY = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0]   # anchor, relpos, relquat, torquescale
TABLE_TOP = 0.75


def _pose(d, body_id):
    return make_transform(d.xmat[body_id].reshape(3, 3), d.xpos[body_id])


def _geom_world_aabb(m, d, g):
    """Exact world-aligned half extents of a compiled geom (independent of the builder)."""
    R, s, t = d.geom_xmat[g].reshape(3, 3), m.geom_size[g], m.geom_type[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        h = np.abs(R) @ s
    elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
        h = np.full(3, s[0])
    elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        h = np.sqrt(((R * s) ** 2).sum(1))
    elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        a = np.abs(R[:, 2])
        h = a * s[1] + s[0] * np.sqrt(np.clip(1 - a * a, 0, 1))
    elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        h = np.abs(R[:, 2]) * s[1] + s[0]
    else:
        h = np.abs(R) @ m.geom_aabb[g, 3:]
        return d.geom_xpos[g] + R @ m.geom_aabb[g, :3], h
    return d.geom_xpos[g], h


def _object_aabb(m, d, handle):
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for name in handle.geoms:
        c, h = _geom_world_aabb(m, d, m.geom(name).id)
        lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
    return lo, hi


def _table_world(obj):
    s = mujoco.MjSpec()
    s.option.timestep = 0.001
    s.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5, 0.5, 0.02],
                         pos=[0, 0, TABLE_TOP - 0.02])
    h = add_object(s, s.worldbody, obj, pos=(0, 0, TABLE_TOP + obj.extents[2] / 2 + 0.001))
    return s.compile(), h


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_object_compiles_matches_spec_and_rests_on_a_table(name):
    obj = OBJECTS[name]
    m, h = _table_world(obj)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    # Every geom and body carries the prefix; dark and shiny geoms are among them.
    assert all(g.startswith("object/") for g in h.geoms) and h.geoms
    assert h.root_body == "object" and all(b.startswith("object") for b in h.bodies)
    assert set(h.dark_geoms) <= set(h.geoms) and set(h.shiny_geoms) <= set(h.geoms)
    assert bool(h.dark_geoms) == obj.dark or not obj.dark
    ids = [m.body(b).id for b in h.bodies]
    assert sum(m.body_mass[i] for i in ids) == pytest.approx(obj.mass, rel=0.01)
    lo, hi = _object_aabb(m, d, h)
    ext = hi - lo
    assert np.allclose(ext, obj.extents, atol=max(0.003, 0.02 * max(obj.extents))), (ext, obj.extents)
    # The origin is the bounding-box centre.
    assert np.allclose((lo + hi) / 2, d.xpos[ids[0]], atol=0.002)
    root = m.body(h.root_body).id
    z0 = d.xpos[root][2]
    for _ in range(700):
        mujoco.mj_step(m, d)
    speeds = [np.linalg.norm(d.cvel[i][3:]) for i in ids]
    assert max(speeds) < 0.02, f"{name} still moving at {max(speeds):.3f} m/s"
    lo, _ = _object_aabb(m, d, h)
    assert lo[2] > TABLE_TOP - 0.004, f"{name} sank into the table"
    assert abs(d.xpos[root][2] - z0) < 0.02


def _grasp_world(obj):
    """The object held in the air by a weld (the giver), a floating Franka Hand at its oracle grasp."""
    s = mujoco.MjSpec()
    s.option.timestep = 0.001
    T_wo = make_transform(np.eye(3), [0, 0, 0.6])
    h = add_object(s, s.worldbody, obj, pos=T_wo[:3, 3])
    G = oracle_grasp_pose(obj)
    T_wb = T_wo @ G @ np.linalg.inv(h.oracle_in_body)        # the grasped body at rest
    s.worldbody.add_body(name="holder", mocap=True, pos=T_wb[:3, 3].tolist(),
                         quat=matrix_to_quat(T_wb[:3, :3]).tolist())
    s.add_equality(name="hold", type=mujoco.mjtEq.mjEQ_WELD, name1="holder", name2=h.oracle_body,
                   objtype=mujoco.mjtObj.mjOBJ_BODY, data=WELD_IDENTITY)
    T_wh = T_wo @ G
    q = matrix_to_quat(T_wh[:3, :3]).tolist()
    s.worldbody.add_body(name="target", mocap=True, pos=T_wh[:3, 3].tolist(), quat=q)
    base = s.worldbody.add_body(name="gripper", pos=T_wh[:3, 3].tolist(), quat=q)
    base.add_freejoint(name="gripper/free")
    hand = base.add_frame().attach_body(mujoco.MjSpec.from_file(str(PANDA)).body("hand"), "g/", "")
    hand.pos, hand.quat = [0, 0, 0], [1, 0, 0, 0]
    s.add_equality(name="drive", type=mujoco.mjtEq.mjEQ_WELD, name1="target", name2="gripper",
                   objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[0.01, 1], data=WELD_IDENTITY)
    for a in s.actuators:
        # A width target below zero turns the position servo into a force-limited grasp
        # (force = kp * (width - target), capped at 70 N) like Franka's grasp(width, speed, force).
        if a.name == "g/gripper":
            a.ctrlrange = [-0.08, 0.08]
    return s.compile(), h


def _run_oracle_grasp(obj):
    m, h = _grasp_world(obj)
    d = mujoco.MjData(m)
    act = m.actuator("g/gripper").id
    for j in ("g/finger_joint1", "g/finger_joint2"):
        d.qpos[m.joint(j).qposadr[0]] = 0.04
    d.ctrl[act] = 0.08
    mujoco.mj_forward(m, d)
    tgt = m.body("target").mocapid[0]
    held = m.body(h.oracle_body).id
    hand = m.body("g/hand").id
    p0 = d.mocap_pos[tgt].copy()
    # Close at 0.2 m/s, then squeeze with ~40 N (target 4 cm below the width).
    for i in range(470):
        d.ctrl[act] = 0.08 - 0.2 * i * 0.001 if i < 400 else -0.04
        mujoco.mj_step(m, d)
    d.eq_active[m.equality("hold").id] = 0                 # the giver lets go
    point_in_body = h.oracle_in_body[:3, 3] + h.oracle_in_body[:3, 2] * 0.095
    def grasp_point_in_hand():
        return (np.linalg.inv(_pose(d, hand)) @ _pose(d, held) @ np.r_[point_in_body, 1])[:3]
    def grasp_point_z():
        return (_pose(d, held) @ np.r_[point_in_body, 1])[2]
    start, z_start = grasp_point_in_hand(), grasp_point_z()
    for i in range(300):                                     # lift 10 cm
        d.mocap_pos[tgt] = p0 + [0, 0, 0.1 * min(1.0, i / 250)]
        mujoco.mj_step(m, d)
    p1 = d.mocap_pos[tgt].copy()
    for i in range(500):                                     # shake: +-2 cm at 2 Hz
        w = 2 * np.pi * 2 * i * 0.001
        d.mocap_pos[tgt] = p1 + [0.02 * np.sin(w), 0.015 * np.sin(w + 1), 0]
        mujoco.mj_step(m, d)
    pads = {m.geom("g/left_pad").id: "left", m.geom("g/right_pad").id: "right"}
    obj_geoms = {m.geom(g).id for g in h.geoms}
    touching = set()
    for c in d.contact[: d.ncon]:
        for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
            if a in pads and b in obj_geoms:
                touching.add(pads[a])
    return m, d, h, touching, np.linalg.norm(grasp_point_in_hand() - start), grasp_point_z() - z_start


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_oracle_grasp_holds_the_object_while_lifted_and_shaken(name):
    m, d, h, touching, slip, lift = _run_oracle_grasp(OBJECTS[name])
    assert touching == {"left", "right"}, f"{name}: pads touching {touching}"
    assert slip < 0.015, f"{name} slipped {slip * 1000:.1f} mm in the fingers"
    assert lift > 0.08


@pytest.mark.parametrize("name", ["hand_towel", "t_shirt"])
def test_towel_and_t_shirt_hang_when_held_by_one_end(name):
    m, d, h, touching, slip, lift = _run_oracle_grasp(OBJECTS[name])
    assert touching == {"left", "right"}
    held = m.body(h.oracle_body).id
    others = [m.body(b).id for b in h.bodies if b != h.oracle_body]
    # Laid out flat every panel is at one height; held by one end the rest hangs well below it.
    drop = d.xpos[held][2] - min(d.xpos[i][2] for i in others)
    assert drop > 0.15, f"{name}: far end only {drop:.3f} m below the held end"
    hinge_angles = [abs(d.qpos[m.jnt_qposadr[j]]) for j in range(m.njnt)
                    if m.joint(j).name.startswith("object/")
                    and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert max(hinge_angles) > 0.5


def test_catalogue_is_the_papers_objects():
    assert len(HOUSEHOLD_A) == 10 and len(HOUSEHOLD_B) == 15 and len(SYSTEMATIC) == 3
    assert len(PAPER_OBJECTS) == 28 and len(set(PAPER_OBJECTS)) == 28
    for name in ("newspaper", "mug", "scissors", "hand_towel", "credit_card", "t_shirt", "banana",
                 "mayo_bottle", "cereal_box"):
        assert name in OBJECTS
    deformable = {n for n in PAPER_OBJECTS if OBJECTS[n].deformable}
    assert deformable == {"hand_towel", "t_shirt", "small_pillow", "newspaper", "magazine"}
    assert any(OBJECTS[n].dark for n in PAPER_OBJECTS) and any(OBJECTS[n].shiny for n in PAPER_OBJECTS)
    assert OBJECTS["credit_card"].extents[2] == pytest.approx(0.00076)
    assert all(OBJECTS[n].modelled_as for n in OBJECTS) and all(n in OBJECTS for n in CLUTTER)
    assert all(OBJECTS[n].oracle_grasp is not None for n in OBJECTS)


def test_hard_parts_exist():
    """The parts that make the objects hard are real geometry, not a bounding box."""
    s = mujoco.MjSpec()
    handles = {n: add_object(s, s.worldbody, OBJECTS[n], name=n) for n in ("mug", "scissors", "spoon")}
    m = s.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert any("handle" in g for g in handles["mug"].geoms)
    assert sum("ring" in g for g in handles["scissors"].geoms) >= 16
    assert any("bowl" in g for g in handles["spoon"].geoms)
    # The mug is hollow: its centre axis (inside the wall, above the base) is free space.
    centre = d.xpos[m.body("mug").id] + [-0.018, 0, 0.02]   # the cup's axis is off the bbox centre
    inside = [g for g in handles["mug"].geoms if m.geom_type[m.geom(g).id] == mujoco.mjtGeom.mjGEOM_BOX
              and np.all(np.abs(d.geom_xmat[m.geom(g).id].reshape(3, 3).T
                                @ (centre - d.geom_xpos[m.geom(g).id])) <= m.geom_size[m.geom(g).id])]
    assert not inside


def _write_obj_box(path: Path, half=(0.04, 0.03, 0.05)):
    hx, hy, hz = half
    v = [(sx * hx, sy * hy, sz * hz + 0.2) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    path.write_text("\n".join([f"v {x} {y} {z}" for x, y, z in v] + ["f " + " ".join(map(str, f)) for f in faces]))


def test_user_mesh_object_from_obj_and_stl(tmp_path):
    p = tmp_path / "box.obj"
    _write_obj_box(p)
    obj = mesh_object_spec(p, mass=0.3)
    assert obj.group == "user" and np.allclose(obj.extents, (0.08, 0.06, 0.1))
    m, h = _table_world(obj)
    d = mujoco.MjData(m)
    assert sum(m.body_mass[m.body(b).id] for b in h.bodies) == pytest.approx(0.3, rel=0.01)
    for _ in range(300):
        mujoco.mj_step(m, d)
    # Centred: it rests with its centre half its height above the table.
    assert d.xpos[m.body("object").id][2] == pytest.approx(TABLE_TOP + 0.05, abs=0.003)
    # The same box as a binary STL.
    verts, faces = [], []
    text = p.read_text().splitlines()
    verts = [tuple(map(float, ln.split()[1:])) for ln in text if ln.startswith("v ")]
    for ln in text:
        if ln.startswith("f "):
            idx = [int(i) - 1 for i in ln.split()[1:]]
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    stl = tmp_path / "box.stl"
    with stl.open("wb") as f:
        f.write(b"\0" * 80 + struct.pack("<I", len(faces)))
        for tri in faces:
            f.write(struct.pack("<3f", 0, 0, 0))
            for i in tri:
                f.write(struct.pack("<3f", *verts[i]))
            f.write(b"\0\0")
    assert np.allclose(mesh_object_spec(stl, 0.3).extents, (0.08, 0.06, 0.1), atol=1e-6)
    _, _, _, touching, slip, lift = _run_oracle_grasp(mesh_object_spec(stl, 0.3))
    assert touching == {"left", "right"} and slip < 0.015 and lift > 0.08


def test_user_mesh_errors_say_what_to_do(tmp_path):
    with pytest.raises(ObjectLoadError, match="does not exist"):
        mesh_object_spec(tmp_path / "nope.obj", 0.2)
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\nv 1 2\n")
    with pytest.raises(HandoverError):
        mesh_object_spec(bad, 0.2)
    huge = tmp_path / "mm.obj"
    _write_obj_box(huge, half=(40, 30, 50))                 # millimetres, not metres
    with pytest.raises(ObjectLoadError, match="metres"):
        mesh_object_spec(huge, 0.2)
    with pytest.raises(ObjectLoadError, match="unsupported|only .obj and .stl"):
        (tmp_path / "x.ply").write_text("ply")
        mesh_object_spec(tmp_path / "x.ply", 0.2)
