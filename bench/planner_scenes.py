"""The sim scenes of bench/planner.py: extraction from recorded episodes and loading.

Where it sits: `bench/planner.py --extract-scenes` calls `extract_scenes` on recordings of sim
episodes in which the real perception and grasping services ran (`handover eval ... --record`,
`handover demo`) and writes the npz that `SimScenes` loads (bench/data/README.md says what the
shipped files hold); the benchmark and tests/planner/test_bench_scenes.py read them back as
planner inputs (grasp sets, clouds, the robot's q).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from common import messages as m
from common.geometry import make_transform, matrix_to_pose, matrix_to_quat
from services.planner.config import PlannerConfig

SIM_SCENES = Path(__file__).resolve().parent / "data" / "sim_scenes.npz"
EXTRACT_KEYS = ["perception/clouds", "grasping/grasps", "robot/state", "sim/episode"]


def _episodes_of(path: Path) -> list[dict]:
    """One pass over a recording: per sim episode (file order; sim stamps restart at 0 each
    episode), the (grasp set, the clouds it was computed from, nearest robot state) pairs while
    the hand is presented (sim/episode presented .. released or end)."""
    import bisect

    from common.recording import ReadResult, read_messages

    eps: list[dict] = []
    ep: dict | None = None
    res = ReadResult()
    for rec in read_messages(path, EXTRACT_KEYS, result=res):
        kind = rec.key.rsplit("/", 1)[-1]
        if kind == "episode":
            ev = rec.decode()
            if ev.event == "start":
                ep = {"file": path.name, "scenario": ev.scenario, "object": ev.object, "seed": ev.seed,
                      "presented": None, "until": None, "clouds": {}, "grasps": [], "state_t": [], "state": []}
                eps.append(ep)
            elif ep is not None and ev.event == "presented":
                ep["presented"] = ev.header.stamp_ns
            elif ep is not None and ev.event in ("released", "end") and ep["until"] is None:
                ep["until"] = ev.header.stamp_ns
            continue
        if ep is None:
            continue
        if kind == "clouds":
            ep["clouds"][rec.publish_time_ns] = rec  # decoded only when paired
        elif kind == "grasps":
            ep["grasps"].append(rec.decode())
        elif kind == "state":
            ep["state_t"].append(rec.publish_time_ns)
            ep["state"].append(rec)
    out = []
    for ep in eps:
        pairs = []
        t0, t1 = ep["presented"], ep["until"]
        for gs in ep["grasps"]:
            src = gs.header.source_stamp_ns
            if t0 is None or src is None or src < t0 or (t1 is not None and src >= t1) or not len(gs.poses):
                continue
            rec = ep["clouds"].get(src)
            if rec is None or not ep["state_t"]:
                continue
            t = gs.header.stamp_ns  # the planner would tick on this set from its arrival on
            i = bisect.bisect_left(ep["state_t"], t)
            i = min(range(max(i - 1, 0), min(i + 1, len(ep["state_t"]))), key=lambda j: abs(ep["state_t"][j] - t))
            pairs.append((t, rec, gs, i))
        ep["pairs"] = pairs
        if pairs:
            out.append(ep)
    if res.truncated:
        print(f"{path}: read up to a cut-off record ({res.error})", file=sys.stderr)
    return out


GRID = 2.0**-12  # m: stored grasp and palm positions are rounded to this (0.24 mm steps)
POINT_GRID = 2.0**-10  # m: cloud points to ~1 mm steps (0.5 mm at most), the depth image's own resolution


def _grid(x: np.ndarray, step: float = GRID) -> np.ndarray:
    """float32 on a binary grid: the low mantissa bits become zeros, so the npz compresses ~2x."""
    return (np.round(np.asarray(x, np.float64) / step) * step).astype(np.float32)


def extract_scenes(paths: list[Path], out: Path, n_scenes: int = 40, seq_s: float = 4.0, seqs_per_ep: int = 2,
                   max_hand: int | None = None, max_object: int = 64, settle_s: float = 0.5,
                   still_m: float = 0.04, gap_s: float = 0.3, min_seq_s: float = 2.0) -> dict:
    """Pick scenes and still-hand sequences from recordings and write them to a compact npz.

    - frames: one per picked (grasp set, the clouds it came from) pair: hand points (strided down
      to the planner's ``max_check_points``, exactly the points its checks use), object points
      (to ``max_object``: the planner uses them only for the push limit and the tracking pose),
      palm pose, grasps (position + wxyz quaternion, score, id, width), the robot's q and gripper
      width at the nearest robot/state, the tick stamp (the set's own stamp: the planner ticks on
      it from its arrival) and the episode. float32 throughout, rounded to binary grids so the
      npz compresses: cloud points to 1/1024 m (the depth image is in whole millimetres), grasp and
      palm positions to 1/4096 m, quaternions and q to 1/16384.
    - sequences: [start, end) frame ranges of consecutive frames of one episode while the hand
      holds still: from ``settle_s`` after the sim said presented until released/end, no gap over
      ``gap_s`` (the planner's vision deadline), the perceived palm within ``still_m`` of the
      episode's median palm (the giver holds still; perception's palm jitters by 1-3 cm), the
      gripper open; ``min_seq_s`` to ``seq_s`` long, at most ``seqs_per_ep`` per episode.
    - scenes: ``n_scenes`` frame indices spread evenly over episodes and, within each, over its
      presented pairs with at least ``min_hand_points`` hand points, the gripper open and the set's
      clouds younger than 0.8 of the vision deadline at the set's stamp.
    """
    from services.planner.obstacles import subsample

    cfg = PlannerConfig()
    max_hand = max_hand or cfg.max_check_points
    eps = []
    for p in paths:
        for ep in _episodes_of(Path(p)):
            ep["file"] = "/".join(Path(p).resolve().parts[-3:])
            eps.append(ep)
    if not eps:
        raise SystemExit("no presented (clouds, grasps) pairs in " + ", ".join(map(str, paths)))
    decoded: dict[int, m.Message] = {}

    def dec(rec) -> m.Message:  # each record decoded once
        if id(rec) not in decoded:
            decoded[id(rec)] = rec.decode()
        return decoded[id(rec)]

    def ok(ep, k, scene: bool = False) -> bool:
        t, rec, gs, i = ep["pairs"][k]
        # a scene is ticked at its set's stamp on the set's own clouds: those must not be stale then
        return (dec(ep["state"][i]).gripper_width >= 0.075 and len(dec(rec).hand_points) >= cfg.min_hand_points
                and (not scene or t - rec.publish_time_ns <= 0.8 * cfg.vision_deadline_s * 1e9))

    seq_ranges: list[tuple[int, int, int]] = []  # (episode, first pair, end pair)
    for e, ep in enumerate(eps):
        pairs = ep["pairs"]
        t_of = [pr[0] for pr in pairs]
        palms = np.array([dec(pr[1]).palm.position for pr in pairs])
        median = np.median(palms, axis=0)
        good = [ok(ep, k) and t_of[k] - ep["presented"] >= settle_s * 1e9
                and np.linalg.norm(palms[k] - median) <= still_m for k in range(len(pairs))]
        k = got = 0
        while k < len(pairs) and got < seqs_per_ep:
            if not good[k]:
                k += 1
                continue
            j = k + 1
            while (j < len(pairs) and good[j] and t_of[j] - t_of[j - 1] <= gap_s * 1e9
                   and t_of[j] - t_of[k] <= seq_s * 1e9):
                j += 1
            if t_of[j - 1] - t_of[k] >= min_seq_s * 1e9:
                seq_ranges.append((e, k, j))
                got += 1
            k = j
    usable = [[k for k in range(len(ep["pairs"])) if ok(ep, k, scene=True)] for ep in eps]
    share, left = [0] * len(eps), n_scenes
    while left > 0 and any(share[e] < len(usable[e]) for e in range(len(eps))):
        for e in range(len(eps)):
            if left and share[e] < len(usable[e]):
                share[e] += 1
                left -= 1
    scene_keys = []
    for e, n in enumerate(share):
        if n:
            idx = np.linspace(0, len(usable[e]) - 1, n).round().astype(int)
            scene_keys += [(e, usable[e][j]) for j in idx]
    picks = {(e, kk) for e, k, j in seq_ranges for kk in range(k, j)} | set(scene_keys)
    order = sorted(picks)  # episode, then time: each sequence stays contiguous
    where = {key: f for f, key in enumerate(order)}

    hand, obj, gpos, gquat, gscore, gid, gwidth = [], [], [], [], [], [], []
    hoff, ooff, goff = [0], [0], [0]
    palm, q, grip, stamp, cstamp, fep = [], [], [], [], [], []
    for e, k in order:
        ep = eps[e]
        t, rec, gs, i = ep["pairs"][k]
        cl, st = dec(rec), dec(ep["state"][i])
        h = subsample(np.asarray(cl.hand_points, np.float32), max_hand)
        o = subsample(np.asarray(cl.object_points, np.float32), max_object)
        hand.append(h), obj.append(o)
        hoff.append(hoff[-1] + len(h)), ooff.append(ooff[-1] + len(o))
        P = np.asarray(gs.poses, np.float64)
        gpos.append(P[:, :3, 3]), gquat.append(matrix_to_quat(P[:, :3, :3]))
        gscore.append(np.asarray(gs.scores)), gid.append(np.asarray(gs.ids, np.int64))
        gwidth.append(np.asarray(gs.widths))
        goff.append(goff[-1] + len(P))
        palm.append([*cl.palm.position, *cl.palm.quaternion])
        q.append(np.asarray(st.q)), grip.append(st.gripper_width)
        stamp.append(t), cstamp.append(cl.header.stamp_ns), fep.append(e)
    meta = {
        "sources": sorted({ep["file"] for ep in eps}), "max_hand_points": max_hand, "max_object_points": max_object,
        "grid_m": GRID, "point_grid_m": POINT_GRID, "seq_s": seq_s, "min_seq_s": min_seq_s, "settle_s": settle_s,
        "still_m": still_m, "gap_s": gap_s, "n_scenes": n_scenes, "seqs_per_ep": seqs_per_ep,
        "made_by": "bench/planner.py --extract-scenes " + " ".join(str(p) for p in paths),
    }
    arrays = dict(
        ep_scenario=np.array([ep["scenario"] for ep in eps]), ep_object=np.array([ep["object"] for ep in eps]),
        ep_file=np.array([ep["file"] for ep in eps]),
        frame_episode=np.array(fep, np.int16), frame_stamp_ns=np.array(stamp, np.int64),
        frame_cloud_stamp_ns=np.array(cstamp, np.int64),
        frame_palm=np.concatenate([_grid(np.array(palm)[:, :3]), _grid(np.array(palm)[:, 3:], 2.0**-14)], 1),
        frame_q=_grid(q, 2.0**-14), frame_gripper=_grid(grip),
        hand_points=_grid(np.concatenate(hand), POINT_GRID), hand_offsets=np.array(hoff, np.int32),
        object_points=_grid(np.concatenate(obj), POINT_GRID), object_offsets=np.array(ooff, np.int32),
        grasp_positions=_grid(np.concatenate(gpos)), grasp_quaternions=_grid(np.concatenate(gquat), 2.0**-14),
        grasp_scores=_grid(np.concatenate(gscore)), grasp_ids=np.concatenate(gid),
        grasp_widths=_grid(np.concatenate(gwidth)), grasp_offsets=np.array(goff, np.int32),
        scenes=np.array([where[key] for key in scene_keys], np.int32),
        sequences=np.array([(where[(e, k)], where[(e, j - 1)] + 1) for e, k, j in seq_ranges], np.int32).reshape(-1, 2),
        meta=np.array(json.dumps(meta)),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    st_ns = arrays["frame_stamp_ns"]
    return {"out": str(out), "bytes": out.stat().st_size, "episodes": len(eps), "frames": len(order),
            "scenes": len(scene_keys), "sequences": len(seq_ranges),
            "still_seconds": round(float(sum(st_ns[b - 1] - st_ns[a] for a, b in arrays["sequences"]) * 1e-9), 1),
            "per_episode": [f"{ep['file']} {ep['scenario']}: {len(ep['pairs'])} pairs, {share[e]} scenes, "
                            f"{sum(s_[0] == e for s_ in seq_ranges)} still sequences" for e, ep in enumerate(eps)]}


class SimScenes:
    """The shipped scenes (``extract_scenes``' npz) as the planner's input messages."""

    def __init__(self, path: Path = SIM_SCENES):
        if not Path(path).is_file():
            raise SystemExit(f"{path} does not exist: run bench/planner.py --extract-scenes REC.mcap ... first, "
                             "or --synthetic")
        d = np.load(path)
        self.d = {k: d[k] for k in d.files}
        self.meta = json.loads(str(self.d["meta"]))
        self.scenes = [int(f) for f in self.d["scenes"]]
        self.sequences = [(int(a), int(b)) for a, b in self.d["sequences"]]

    def __len__(self) -> int:
        return len(self.d["frame_stamp_ns"])

    def episode(self, f: int) -> str:
        e = int(self.d["frame_episode"][f])
        return f"{self.d['ep_file'][e]}:{self.d['ep_scenario'][e]}"

    def objects(self) -> list[str]:
        return sorted(set(str(o) for o in self.d["ep_object"]))

    def stamp(self, f: int) -> int:
        return int(self.d["frame_stamp_ns"][f])

    def q(self, f: int) -> np.ndarray:
        return self.d["frame_q"][f].astype(np.float64)

    def frame(self, f: int, turn: np.ndarray | None = None) -> tuple[m.GraspSet, m.HandObjectClouds]:
        """The recorded grasp set and its clouds; ``turn`` (4x4, base) moves both rigidly."""
        from common.geometry import quat_to_matrix

        d = self.d
        sl = lambda name: slice(int(d[name + "_offsets"][f]), int(d[name + "_offsets"][f + 1]))  # noqa: E731
        hand = d["hand_points"][sl("hand")].astype(np.float64)
        obj = d["object_points"][sl("object")].astype(np.float64)
        g = sl("grasp")
        poses = make_transform(quat_to_matrix(d["grasp_quaternions"][g]), d["grasp_positions"][g])
        palm = make_transform(quat_to_matrix(d["frame_palm"][f, 3:]), d["frame_palm"][f, :3])
        if turn is not None:
            hand, obj = hand @ turn[:3, :3].T + turn[:3, 3], obj @ turn[:3, :3].T + turn[:3, 3]
            poses, palm = turn[None] @ poses, turn @ palm
        t, tc = self.stamp(f), int(d["frame_cloud_stamp_ns"][f])
        cl = m.HandObjectClouds(header=m.Header(stamp_ns=tc), hand_points=hand.astype(np.float32),
                                object_points=obj.astype(np.float32), palm=matrix_to_pose(palm))
        gs = m.GraspSet(header=m.Header(stamp_ns=t, source_stamp_ns=tc), poses=np.ascontiguousarray(poses),
                        scores=d["grasp_scores"][g].astype(np.float32), ids=d["grasp_ids"][g].astype(np.int64),
                        widths=d["grasp_widths"][g].astype(np.float32))
        return gs, cl
