"""The Panda and its hand as spheres: distances to point clouds, the table and itself.

Used by the planner (collision-free IK, path checks against the hand and object clouds, the
safety clearance of DESIGN.md invariant 3), by control (RMPflow's collision RMP needs, per
sphere, the distance and direction to the nearest obstacle point, and the sphere's Jacobian) and
by tests. Like RMP2's and cuRobo's robot models, the arm is a set of spheres fixed to link frames.

The spheres are generated, not hand-placed: every collision capsule of panda.xml becomes a row of
spheres along its axis, spaced at most SPACING_PER_RADIUS x its radius apart and grown just
enough (sqrt(r^2 + (spacing / 2)^2)) that the row contains the capsule; every collision box
becomes a row along its longest axis that contains the box. So the spheres always enclose the
MJCF collision geometry (tests/robot/test_collision.py samples it), a little generously. The
fingers are placed at the opening PandaKinematics was built with (fully open by default), which
is the conservative choice for planning.

Point clouds: pass a PointIndex (a cKDTree over the points, built once per cloud) when you query
the same cloud more than once, which is the planner's and control's case: building the tree
costs more than a query. A plain (P, 3) array works too and builds the index on the spot.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from common.robot.kinematics import LINK_FRAMES, PANDA_XML, PandaKinematics

__all__ = ["SPACING_PER_RADIUS", "Box", "PointIndex", "SphereDistances", "SphereModel"]

SPACING_PER_RADIUS = 1.2  # sphere spacing along a capsule, in capsule radii (spheres +17% radius)


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box in base: centre (3,), half extents (3,), rotation (3, 3) box -> base."""

    center: np.ndarray
    half_extents: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (...,) of points (..., 3) to the box surface, negative inside."""
        local = (np.asarray(points, dtype=np.float64) - self.center) @ self.rotation
        q = np.abs(local) - self.half_extents
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)


class PointIndex:
    """A point cloud (P, 3) in base with its k-d tree, built once and queried many times."""

    def __init__(self, points: np.ndarray) -> None:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"expected points of shape (P, 3), got {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ValueError("point cloud contains NaN or infinite coordinates")
        self.points = points
        self.tree = cKDTree(points) if len(points) else None

    def __len__(self) -> int:
        return len(self.points)

    def nearest(self, queries: np.ndarray, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Distance and index of the nearest cloud point for each query (M, 3); inf, -1 if empty."""
        if self.tree is None:
            return np.full(len(queries), np.inf), np.full(len(queries), -1)
        d, i = self.tree.query(queries, k=1, workers=workers)
        return d, i


def _as_index(points: np.ndarray | PointIndex) -> PointIndex:
    return points if isinstance(points, PointIndex) else PointIndex(points)


@dataclass(frozen=True, eq=False)
class SphereDistances:
    """Per sphere (S,): signed distance to the nearest point (|c - p| - r, inf if no points),
    that point (S, 3) and its index in the cloud (-1 if none), and the unit direction (S, 3) from
    the point to the sphere centre: the gradient of the distance with respect to the centre,
    i.e. the way to move the sphere to gain clearance."""

    distance: np.ndarray
    point: np.ndarray
    index: np.ndarray
    direction: np.ndarray


def _capsule_spheres(a: np.ndarray, b: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    length = float(np.linalg.norm(b - a))
    n = max(2, int(np.ceil(length / (SPACING_PER_RADIUS * r))) + 1)
    spacing = length / (n - 1)
    centers = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    return centers, np.full(n, np.hypot(r, spacing / 2))


def _box_spheres(center: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    axis = int(np.argmax(half))
    cross = float(np.linalg.norm(np.delete(half, axis)))  # half diagonal of the cross-section
    n = max(1, int(np.ceil(2 * half[axis] / cross)))
    cell = 2 * half[axis] / n
    offsets = -half[axis] + cell * (np.arange(n) + 0.5)
    centers = np.tile(center, (n, 1))
    centers[:, axis] += offsets
    return centers, np.full(n, np.hypot(cross, cell / 2))


def _floats(text: str | None) -> np.ndarray:
    return np.array([float(v) for v in (text or "").split()])


def _collision_geoms(path: Path) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """Collision capsules and boxes of each body of panda.xml, in the body frame.

    Capsules come as ("capsule", fromto (6,), radius), boxes as ("box", pos (3,), half sizes).
    Collision geoms are the ones with class "collision" or "pad" (panda.xml's convention).
    """
    geoms: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    for body in ET.parse(path).getroot().iter("body"):
        found = []
        for geom in body.findall("geom"):
            cls = geom.get("class")
            if cls not in ("collision", "pad"):
                continue
            kind = geom.get("type", "box" if cls == "pad" else "capsule")
            size = _floats(geom.get("size"))
            if kind == "capsule":
                found.append(("capsule", _floats(geom.get("fromto")), size[:1]))
            elif kind == "box":
                pos = _floats(geom.get("pos")) if geom.get("pos") else np.zeros(3)
                found.append(("box", pos, size))
            else:
                raise ValueError(f"{path}: collision geom type {kind!r} has no sphere model")
        geoms[body.get("name")] = found
    return geoms


def _excluded_pairs(path: Path) -> set[frozenset[str]]:
    """Body pairs that never count as self-collision: parent/child and panda.xml's <exclude>s."""
    root = ET.parse(path).getroot()
    pairs: set[frozenset[str]] = set()

    def walk(body: ET.Element) -> None:
        for child in body.findall("body"):
            pairs.add(frozenset((body.get("name"), child.get("name"))))
            walk(child)

    for top in root.find("worldbody").findall("body"):
        walk(top)
    for ex in root.iter("exclude"):
        pairs.add(frozenset((ex.get("body1"), ex.get("body2"))))
    return pairs


class SphereModel:
    """The arm and hand as spheres on the link frames of a PandaKinematics."""

    def __init__(self, kin: PandaKinematics | None = None, mjcf_path: str | Path = PANDA_XML,
                 padding: float = 0.0) -> None:
        """padding (m) grows every sphere, for a safety margin on top of the enclosing model."""
        self.kin = PandaKinematics(mjcf_path) if kin is None else kin
        path = Path(mjcf_path)
        centers, radii, links = [], [], []
        for link, geoms in _collision_geoms(path).items():
            if link not in LINK_FRAMES:
                continue
            for kind, a, b in geoms:
                if kind == "capsule":
                    c, r = _capsule_spheres(a[:3], a[3:], float(b[0]))
                else:
                    c, r = _box_spheres(a, b)
                centers.append(c)
                radii.append(r)
                links += [link] * len(r)
        self.frames: tuple[str, ...] = tuple(f for f in LINK_FRAMES if f in links)
        self.sphere_links: tuple[str, ...] = tuple(links)
        self.local_centers = np.concatenate(centers)  # (S, 3) in the sphere's link frame
        self.radii = np.concatenate(radii) + float(padding)  # (S,)
        self.frame_of_sphere = np.array([self.frames.index(l) for l in links])
        s_count, f_count = len(self.radii), len(self.frames)
        # One bounding sphere per link (centre in the link frame, radius enclosing its spheres):
        # the coarse level that lets batched queries skip links far from everything.
        self._link_center_local = np.empty((f_count, 3))
        self.link_radii = np.empty(f_count)
        for f in range(f_count):
            members = self.frame_of_sphere == f
            lo = (self.local_centers[members] - self.radii[members, None]).min(axis=0)
            hi = (self.local_centers[members] + self.radii[members, None]).max(axis=0)
            self._link_center_local[f] = (lo + hi) / 2
            self.link_radii[f] = np.max(np.linalg.norm(self.local_centers[members] - (lo + hi) / 2, axis=1)
                                        + self.radii[members])
        # Spheres and link centres grouped by frame, for the batched transform.
        local = np.concatenate([self.local_centers, self._link_center_local])
        frame_of_point = np.concatenate([self.frame_of_sphere, np.arange(f_count)])
        self._groups = [(f, np.flatnonzero(frame_of_point == f), local[frame_of_point == f])
                        for f in range(f_count)]
        self._num_points = s_count + f_count
        excluded = _excluded_pairs(path)
        i, j = np.triu_indices(s_count, k=1)
        keep = [frozenset((links[a], links[b])) not in excluded and links[a] != links[b]
                for a, b in zip(i, j)]
        self.self_pairs = np.stack([i[keep], j[keep]], axis=1)  # (K, 2) sphere index pairs
        self._pair_radius = self.radii[self.self_pairs[:, 0]] + self.radii[self.self_pairs[:, 1]]
        # The same pairs grouped by link pair, for the link-level prefilter.
        pair_links = np.stack([self.frame_of_sphere[self.self_pairs[:, 0]],
                               self.frame_of_sphere[self.self_pairs[:, 1]]], axis=1)
        link_pairs = np.unique(np.sort(pair_links, axis=1), axis=0)
        self._link_pairs = link_pairs
        self._link_pair_members = [np.flatnonzero(np.all(np.sort(pair_links, axis=1) == lp, axis=1))
                                   for lp in link_pairs]

    @property
    def num_spheres(self) -> int:
        return len(self.radii)

    # ----------------------------------------------------------------------------- spheres

    def spheres(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sphere centres (S, 3) in base at q (7,), and radii (S,)."""
        poses = self.kin.fk_all(q)
        R = np.array([poses[f][:3, :3] for f in self.frames])[self.frame_of_sphere]
        p = np.array([poses[f][:3, 3] for f in self.frames])[self.frame_of_sphere]
        return np.einsum("sij,sj->si", R, self.local_centers) + p, self.radii

    def points_batch(self, Q: np.ndarray) -> np.ndarray:
        """Sphere centres then link-sphere centres, (N, S + F, 3), in base: the forward kinematics
        the batch checks below share. Compute it once and pass it as ``pts=`` to each of them
        when one configuration set gets several checks (the planner's validity test runs all
        three; the FK is most of each one's cost)."""
        return self._points_batch(Q)

    def _points_batch(self, Q: np.ndarray) -> np.ndarray:
        """Sphere centres then link-sphere centres, (N, S + F, 3), in base."""
        kin = self.kin
        chain = kin.chain_soa(Q, max(kin.frame_joint(f) for f in self.frames))
        out = np.empty((3, self._num_points, chain.P.shape[-1]))
        for frame_index, members, local in self._groups:
            R, p = kin.frame_soa(chain, self.frames[frame_index])  # R[column, component, n]
            out[:, members] = np.einsum("kcn,sk->csn", R, local) + p[:, None, :]
        return out.transpose(2, 1, 0)

    def spheres_batch(self, Q: np.ndarray) -> np.ndarray:
        """Sphere centres (N, S, 3) in base for configurations Q (N, 7)."""
        return self._points_batch(Q)[:, : self.num_spheres]

    def sphere_jacobians(self, q: np.ndarray) -> np.ndarray:
        """Linear Jacobians (S, 3, 7) of the sphere centres at q (7,), in base axes."""
        centers, _ = self.spheres(q)
        out = np.empty((self.num_spheres, 3, 7))
        for frame_index in range(len(self.frames)):
            frame = self.frames[frame_index]
            members = np.flatnonzero(self.frame_of_sphere == frame_index)
            J = self.kin.jacobian(q, frame)  # LOCAL_WORLD_ALIGNED at the frame origin
            r = centers[members] - self.kin.fk(q, frame)[:3, 3]
            # v_point = v_origin + w x r = Jv qd - r x (Jw qd)
            out[members] = J[None, :3, :] - np.cross(r[:, :, None], J[None, 3:, :], axis=1)
        return out

    # ----------------------------------------------------------------------------- clouds

    def signed_distance(self, q: np.ndarray, points: np.ndarray | PointIndex) -> float:
        """Clearance of the robot at q (7,) from a cloud: min over spheres and points of |c - p| - r.

        Negative means penetration; inf for an empty cloud.
        """
        centers, radii = self.spheres(q)
        d, _ = _as_index(points).nearest(centers)
        return float(np.min(d - radii))

    def signed_distance_batch(self, Q: np.ndarray, points: np.ndarray | PointIndex,
                              workers: int = 1, pts: np.ndarray | None = None) -> np.ndarray:
        """Clearance (N,) for each configuration of Q (N, 7); see signed_distance.

        Exact, but computed coarse to fine: one nearest-point query per link bounding sphere
        gives every sphere an upper bound (its distance to that point) and every link a lower
        bound; only the spheres of links whose lower bound beats the best upper bound of their
        configuration get a query of their own (typically a third of them).
        """
        index = _as_index(points)
        both = self._points_batch(Q) if pts is None else pts
        n, s = both.shape[0], self.num_spheres
        if len(index) == 0:
            return np.full(n, np.inf)
        centers, link_centers = both[:, :s], both[:, s:]
        d_link, i_link = index.nearest(link_centers.reshape(-1, 3), workers=workers)
        d_link = d_link.reshape(n, -1)
        near = index.points[i_link.reshape(n, -1)][:, self.frame_of_sphere]  # (N, S, 3)
        upper = np.sqrt(((centers - near) ** 2).sum(axis=2)) - self.radii  # (N, S)
        best = upper.min(axis=1)
        refine = (d_link - self.link_radii < best[:, None])[:, self.frame_of_sphere]  # (N, S)
        if refine.any():
            d, _ = index.nearest(centers[refine], workers=workers)
            upper[refine] = np.minimum(upper[refine], d - np.broadcast_to(self.radii, (n, s))[refine])
        return upper.min(axis=1)

    def clear_batch(self, Q: np.ndarray, points: np.ndarray | PointIndex, clearance: float,
                    pts: np.ndarray | None = None) -> np.ndarray:
        """(N,) True where configuration Q[i] keeps at least ``clearance`` (a float, or one per
        configuration) from every point:
        ``signed_distance_batch(Q, points) >= clearance``, without the distances. Each sphere's
        nearest-point search stops at the largest radius plus the clearance, so the spheres far
        from the cloud (most of the arm) cost little: ~2x faster than the exact distances on a
        hand cloud, and what the path checks need."""
        index = _as_index(points)
        both = self._points_batch(Q) if pts is None else pts
        n, s = both.shape[0], self.num_spheres
        if len(index) == 0:
            return np.ones(n, dtype=bool)
        c = np.broadcast_to(np.asarray(clearance, dtype=np.float64), (n,))
        bound = float(self.radii.max()) + max(float(c.max()), 0.0) if n else 0.0
        d, _ = index.tree.query(both[:, :s].reshape(-1, 3), k=1, distance_upper_bound=bound)
        return (d.reshape(n, s) - self.radii >= c[:, None]).all(axis=1)

    def per_sphere_distance(self, q: np.ndarray, points: np.ndarray | PointIndex) -> SphereDistances:
        """For each sphere at q: signed distance, nearest point and push-away direction."""
        centers, radii = self.spheres(q)
        index = _as_index(points)
        d, i = index.nearest(centers)
        if len(index) == 0:
            nan3 = np.full((len(radii), 3), np.nan)
            return SphereDistances(d - radii, nan3, i, nan3.copy())
        nearest = index.points[i]
        delta = centers - nearest
        norm = np.linalg.norm(delta, axis=1, keepdims=True)
        # A centre exactly on a point has no direction; any unit vector is as good as another.
        direction = np.where(norm > 1e-12, delta / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0])
        return SphereDistances(d - radii, nearest, i, direction)

    # ----------------------------------------------------------------------------- self, table

    def self_collision(self, q: np.ndarray, margin: float = 0.0) -> bool:
        """True if spheres of two links that may collide (not neighbours) overlap at q (7,)."""
        centers, _ = self.spheres(q)
        a, b = self.self_pairs[:, 0], self.self_pairs[:, 1]
        gap = np.linalg.norm(centers[a] - centers[b], axis=1) - self._pair_radius
        return bool(np.any(gap < margin))

    def self_collision_batch(self, Q: np.ndarray, margin: float = 0.0, pts: np.ndarray | None = None) -> np.ndarray:
        """(N,) self_collision for each configuration of Q (N, 7)."""
        both = self._points_batch(Q) if pts is None else pts
        centers, links = both[:, : self.num_spheres], both[:, self.num_spheres:]
        a, b = self._link_pairs[:, 0], self._link_pairs[:, 1]
        # Link bounding spheres first: only overlapping link pairs get their sphere pairs checked.
        link_gap = np.linalg.norm(links[:, a] - links[:, b], axis=2) - self.link_radii[a] - self.link_radii[b]
        hit = np.zeros(len(centers), dtype=bool)
        for k in np.flatnonzero((link_gap < margin).any(axis=0)):
            rows = np.flatnonzero((link_gap[:, k] < margin) & ~hit)
            if rows.size == 0:
                continue
            pairs = self.self_pairs[self._link_pair_members[k]]
            diff = centers[rows[:, None], pairs[:, 0]] - centers[rows[:, None], pairs[:, 1]]
            gap = np.sqrt(np.einsum("nkc,nkc->nk", diff, diff)) - self._pair_radius[self._link_pair_members[k]]
            hit[rows[np.any(gap < margin, axis=1)]] = True
        return hit

    def _moving(self, skip_links: tuple[str, ...]) -> np.ndarray:
        return np.array([link not in skip_links for link in self.sphere_links])

    def table_distance(self, q: np.ndarray, table: Box, skip_links: tuple[str, ...] = ("link0",)) -> float:
        """Clearance of the robot at q (7,) from a box (the table): min over spheres, < 0 inside.

        The spheres of `skip_links` are left out: by default the base, which stands on or beside
        the table whatever q is.
        """
        keep = self._moving(skip_links)
        centers, radii = self.spheres(q)
        return float(np.min(table.signed_distance(centers[keep]) - radii[keep]))

    def table_distance_batch(self, Q: np.ndarray, table: Box,
                             skip_links: tuple[str, ...] = ("link0",), pts: np.ndarray | None = None) -> np.ndarray:
        """(N,) table_distance for each configuration of Q (N, 7)."""
        keep = self._moving(skip_links)
        both = self._points_batch(Q) if pts is None else pts
        centers = both[:, : self.num_spheres][:, keep]
        return (table.signed_distance(centers) - self.radii[keep]).min(axis=1)
