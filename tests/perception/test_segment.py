"""The surface rule of the union segmenter: skeleton-only hand points that continue the object's
surface go back to the object; a finger proud of that surface stays hand."""

from __future__ import annotations

import numpy as np

from services.perception.cloud import CameraModel, Roi
from services.perception.config import NetConfig
from services.perception.segment import (ColourRule, SegInput, Segmenter, SurfaceRule, UnionSegmenter, colour_centres,
                                         off_colour, on_object_surface)


RULE = SurfaceRule.from_config(NetConfig())  # the service's parameters
COLOUR = ColourRule.from_config(NetConfig(hand_colours=3))  # opt-in in the service: its parameters, switched on


def _plane(half_x: float, half_y: float, step: float) -> np.ndarray:
    x, y = np.meshgrid(np.arange(-half_x, half_x + 1e-9, step), np.arange(-half_y, half_y + 1e-9, step))
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1).astype(np.float32)


def _finger(length: float, radius: float, step: float) -> np.ndarray:
    """The upper half of a cylinder along x lying on the plane z = 0 (what a camera above sees)."""
    x, a = np.meshgrid(np.arange(-length / 2, length / 2 + 1e-9, step), np.linspace(0.0, np.pi, 9))
    return np.stack([x.ravel(), radius * np.cos(a.ravel()), radius + radius * np.sin(a.ravel())],
                    axis=1).astype(np.float32)


def test_the_object_face_under_a_capsule_goes_back_and_the_finger_on_it_does_not():
    face = _plane(0.06, 0.06, 0.003)
    band = np.abs(face[:, 1]) < 0.03  # a capsule 6 cm wide took this much of the face
    finger = _finger(0.08, 0.008, 0.003)  # ... round a finger lying on the face
    cand = np.concatenate([face[band], finger])
    got = on_object_surface(cand, face[~band], radius_m=0.02, k=20, tol_m=0.003, max_rms_m=0.002, passes=3)
    on_face, on_finger = got[: band.sum()], got[band.sum():]
    assert on_face.mean() > 0.95
    assert on_finger.mean() < 0.15  # only its lowest rows, within 3 mm of the face
    # the finger's top half (more than 3 mm above the face) is never taken
    assert not on_finger[finger[:, 2] > 0.004].any()


def test_each_pass_grows_the_surface_further_into_the_capsule():
    face = _plane(0.06, 0.06, 0.003)
    band = np.abs(face[:, 1]) < 0.03
    counts = [on_object_surface(face[band], face[~band], 0.02, 20, 0.003, 0.002, passes=p).sum() for p in (1, 2, 3)]
    assert counts[0] < counts[1] <= counts[2]
    assert counts[0] < 0.9 * band.sum()


def test_a_curved_or_far_neighbourhood_gives_nothing_back():
    face = _plane(0.06, 0.06, 0.003)
    band = np.abs(face[:, 1]) < 0.03
    # the others bent into a cylinder of 1.5 cm radius: not a plane within 2 mm RMS over 20 points
    rng = np.random.default_rng(0)
    bumpy = face[~band].copy()
    bumpy[:, 2] = rng.normal(0.0, 0.004, len(bumpy))
    assert not on_object_surface(face[band], bumpy, 0.02, 20, 0.003, 0.002, passes=3).any()
    # others farther than the radius: nothing reaches the candidates
    far = face[~band] + np.float32([0.0, 0.0, 0.05])
    assert not on_object_surface(face[band], far, 0.02, 20, 0.003, 0.002, passes=3).any()
    # no candidates, too few others
    assert on_object_surface(np.zeros((0, 3)), face, 0.02, 20, 0.003, 0.002).shape == (0,)
    assert not on_object_surface(face[band], face[:5], 0.02, 20, 0.003, 0.002).any()


class _Fixed(Segmenter):
    def __init__(self, mask: np.ndarray, name: str) -> None:
        self._mask, self.name = mask, name

    def mask(self, inp: SegInput) -> np.ndarray:
        return self._mask.copy()


def test_the_union_hands_back_only_the_skeleton_only_cells_on_the_object_surface():
    h, w = 120, 160
    cam = CameraModel(w, h, 200.0, 200.0, w / 2, h / 2)
    depth = np.full((h, w), 0.6, np.float32)  # a wall-sized object face 60 cm away
    finger = (np.abs(np.arange(h) - 60) <= 3)[:, None] & (np.arange(w) >= 40)[None] & (np.arange(w) < 120)[None]
    depth[finger] = 0.585  # a finger 1.5 cm proud of the face
    capsule = (np.abs(np.arange(h) - 60) <= 14)[:, None] & (np.arange(w) >= 30)[None] & (np.arange(w) < 130)[None]
    net = np.zeros((h, w), bool)
    net[58:63, 60:100] = True  # the net sees part of the finger
    inp = SegInput(np.zeros((h, w, 3), np.uint8), depth, Roi(0, 0, w, h), cam, {"palm": np.zeros(3)})
    plain = UnionSegmenter(_Fixed(net, "net"), _Fixed(capsule, "caps"))
    ruled = UnionSegmenter(_Fixed(net, "net"), _Fixed(capsule, "caps"), surface=RULE)
    a, b = plain.mask(inp), ruled.mask(inp)
    assert a[capsule].all()
    face_in_capsule = capsule & ~finger
    assert b[face_in_capsule].mean() < 0.1  # the face under the capsule is object again
    assert b[finger].all() and b[net].all()  # the finger and everything the net said stay hand
    assert not b[~capsule & ~net].any()


def _face_input(depth: np.ndarray) -> SegInput:
    h, w = depth.shape
    cam = CameraModel(w, h, 200.0, 200.0, w / 2, h / 2)
    return SegInput(np.zeros((h, w, 3), np.uint8), depth, Roi(0, 0, w, h), cam, {"palm": np.float32([0.0, 0.0, 0.6])})


def test_the_dilation_takes_the_ring_of_hand_the_net_missed_and_gives_the_face_back():
    h, w = 120, 160
    depth = np.full((h, w), 0.6, np.float32)
    yy, xx = np.mgrid[:h, :w]
    blob = (np.abs(yy - 60) <= 8) & (np.abs(xx - 80) <= 12)
    ring = (np.abs(yy - 60) <= 9) & (np.abs(xx - 80) <= 13) & ~blob  # hand cells the net missed
    depth[blob | ring] = 0.585  # the hand, 1.5 cm proud of the face
    nothing = np.zeros((h, w), bool)
    inp = _face_input(depth)
    plain = UnionSegmenter(_Fixed(blob, "net"), _Fixed(nothing, "caps"), surface=RULE)
    grown = UnionSegmenter(_Fixed(blob, "net"), _Fixed(nothing, "caps"), surface=RULE, dilate_cells=1,
                           dilate_min_kept=0.8, crop_radius_m=0.2)
    a, b = plain.mask(inp), grown.mask(inp)
    assert not a[ring].any() and b[ring].all()  # the missed ring is hand once dilated
    assert not b[~(blob | ring)].any()  # the face stays object


def test_the_dilation_is_skipped_where_it_would_take_most_of_a_small_object():
    h, w = 120, 160
    depth = np.full((h, w), 0.585, np.float32)  # hand everywhere near the palm ...
    yy, xx = np.mgrid[:h, :w]
    obj = (yy == 60) & (np.abs(xx - 80) <= 6)  # ... round a sliver of object one cell wide
    depth[obj] = 0.57
    hand = ~obj
    inp = _face_input(depth)
    nothing = np.zeros((h, w), bool)
    greedy = UnionSegmenter(_Fixed(hand, "net"), _Fixed(nothing, "caps"), dilate_cells=1)
    guarded = UnionSegmenter(_Fixed(hand, "net"), _Fixed(nothing, "caps"), dilate_cells=1, dilate_min_kept=0.5,
                             crop_radius_m=0.2)
    assert greedy.mask(inp)[obj].all()  # the sliver is all boundary: dilation takes it
    assert not guarded.mask(inp)[obj].any()  # the guard keeps it


def _held_bottle_frame(bottle_rgb: tuple[int, int, int]):
    """A dark hand (two shades: lit and shaded) with a navy sleeve, the capsules over most of
    them, and a bottle beside the fist that the net calls hand too."""
    h, w = 120, 160
    yy, xx = np.mgrid[:h, :w]
    color = np.zeros((h, w, 3), np.uint8)
    arm = (xx >= 60) & (xx < 100) & (yy < 50)
    hand = (xx >= 55) & (xx < 105) & (yy >= 50) & (yy < 90)
    color[arm] = (30, 35, 80)
    color[hand] = (95, 70, 55)
    color[hand & (xx >= 90)] = (60, 45, 35)  # the shaded side of the hand
    bottle = (xx >= 105) & (xx < 130) & (yy >= 55) & (yy < 85)
    color[bottle] = bottle_rgb
    fingers_out = (xx >= 100) & (xx < 105) & (yy >= 50) & (yy < 90)  # hand beyond the capsules
    capsules = (arm | hand) & ~fingers_out
    net = arm | hand | bottle
    depth = np.full((h, w), 0.6, np.float32)
    inp = SegInput(color, depth, Roi(0, 0, w, h), CameraModel(w, h, 200.0, 200.0, w / 2, h / 2),
                   {"palm": np.float32([0.0, 0.0, 0.6])})
    return inp, net, capsules, bottle, fingers_out


def test_colour_centres_are_deterministic_and_find_the_shades():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal((40, 130, 140), 2, (600, 3)), rng.normal((25, 128, 135), 2, (300, 3)),
                        rng.normal((20, 140, 100), 2, (100, 3))]).astype(np.float32)
    c1, s1 = colour_centres(x, 3)
    c2, s2 = colour_centres(x, 3)
    assert np.array_equal(c1, c2) and np.array_equal(s1, s2)
    assert sorted(np.round(s1, 1).tolist()) == [0.1, 0.3, 0.6]
    for want in ((40, 130, 140), (25, 128, 135), (20, 140, 100)):
        assert np.min(np.linalg.norm(c1 - np.float32(want), axis=1)) < 2.0


def test_a_cream_bottle_in_a_dark_fist_goes_to_the_object_and_the_hand_stays():
    inp, net, capsules, bottle, fingers_out = _held_bottle_frame((225, 220, 200))
    off = off_colour(inp.color, net & capsules, net & ~capsules, COLOUR)
    assert off[bottle].all()
    assert not off[fingers_out].any()  # the hand's own colour beyond the capsules stays hand
    plain = UnionSegmenter(_Fixed(net, "net"), _Fixed(capsules, "caps"))
    ruled = UnionSegmenter(_Fixed(net, "net"), _Fixed(capsules, "caps"), colour=COLOUR)
    assert plain.mask(inp)[bottle].all()
    got = ruled.mask(inp)
    assert not got[bottle].any() and got[capsules | fingers_out].all()


def test_an_object_of_the_hands_own_colour_or_too_little_hand_changes_nothing():
    inp, net, capsules, bottle, _ = _held_bottle_frame((95, 70, 55))
    assert not off_colour(inp.color, net & capsules, net & ~capsules, COLOUR).any()
    inp, net, capsules, bottle, _ = _held_bottle_frame((225, 220, 200))
    few = np.zeros_like(capsules)
    few[60, 60:60 + COLOUR.min_reference - 1] = True
    assert not off_colour(inp.color, few, net & ~capsules, COLOUR).any()
    off = ColourRule(0, COLOUR.min_share, COLOUR.light_weight, COLOUR.spread, COLOUR.min_dist, COLOUR.min_reference)
    assert not off_colour(inp.color, net & capsules, net & ~capsules, off).any()


def test_the_wider_capsules_keep_the_object_surface_next_to_the_fingers_hand():
    inp, net, capsules, bottle, fingers_out = _held_bottle_frame((225, 220, 200))
    next_to_fingers = bottle & (np.mgrid[:120, :160][1] < 112)
    wide = _Fixed(capsules | fingers_out | next_to_fingers, "wide")
    got = UnionSegmenter(_Fixed(net, "net"), _Fixed(capsules, "caps"), colour=COLOUR, colour_near=wide).mask(inp)
    assert got[next_to_fingers].all()  # within the margin: hand as before
    assert not got[bottle & ~next_to_fingers].any()  # beyond it: the bottle's own
