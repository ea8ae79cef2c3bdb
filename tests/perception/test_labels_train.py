"""The label-free pipeline on a bare-hand recording, training steps, evaluation metrics, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from services.perception import synthetic as syn
from services.perception.cli import main as cli_main
from services.perception.labels import load_dataset
from services.perception.net import HandSegNet, fold_batchnorm, load_checkpoint, save_checkpoint
from services.perception.train import seg_metrics, train


@pytest.fixture(scope="module")
def bare_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "bare_hand.mcap"
    syn.write_recording(path, n_frames=12, seed=3, width=320, height=180)
    return path


def test_label_free_masks_match_the_ground_truth(bare_recording, tmp_path, capsys):
    out = tmp_path / "ds"
    assert cli_main(["label", str(bare_recording), "-o", str(out), "--size", "96"]) == 0
    printed = json.loads(capsys.readouterr().out)
    ds = load_dataset(out)
    assert len(ds) == 12 and ds.images.shape == (12, 96, 96, 3) and ds.truth is not None
    ious = [((a > 0) & (b > 0)).sum() / ((a > 0) | (b > 0)).sum() for a, b in zip(ds.masks, ds.truth)]
    assert min(ious) >= 0.8
    assert printed["label_iou_vs_truth"] >= 0.8


def test_seg_metrics_on_known_masks():
    truth = np.zeros((1, 10, 10), bool)
    truth[0, :5] = True  # 50 hand pixels
    pred = truth.copy()
    pred[0, 5, :] = True  # 10 false positives
    met = seg_metrics(pred, truth)
    assert met.pixel_accuracy == pytest.approx(0.9)
    assert met.hand_iou == pytest.approx(50 / 60)
    assert met.mean_iou == pytest.approx((40 / 50 + 50 / 60) / 2)
    assert met.fw_iou == pytest.approx(0.5 * 40 / 50 + 0.5 * 50 / 60)


def test_a_few_training_steps_lower_the_loss_and_the_checkpoint_round_trips(bare_recording, tmp_path):
    out = tmp_path / "ds"
    assert cli_main(["label", str(bare_recording), "-o", str(out), "--size", "64"]) == 0
    data = load_dataset(out)
    torch.set_num_threads(1)
    res = train(data, tmp_path / "m.pt", steps=16, batch=4, lr=3e-3, progress=False)
    assert np.mean(res.losses[-4:]) < np.mean(res.losses[:4])
    model, meta = load_checkpoint(tmp_path / "m.pt")
    assert meta["arch"] == "light" and meta["input_size"] == 64 and meta["info"]["steps"] == 16
    assert cli_main(["eval", str(tmp_path / "m.pt"), str(out), "--device", "cpu"]) == 0


def test_both_architectures_give_full_resolution_logits_and_folding_keeps_them():
    x = torch.rand(1, 3, 64, 64) * 255
    for arch in ("light", "fpn_resnet50"):
        net = HandSegNet(arch)
        net.eval()
        with torch.inference_mode():
            y = net(x)
            assert y.shape == (1, 1, 64, 64)
            assert torch.allclose(fold_batchnorm(net)(x), y, atol=1e-4)


def test_checkpoint_errors_say_what_to_do(tmp_path):
    from common.errors import HandoverError

    with pytest.raises(HandoverError, match="train one"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(HandoverError, match="not a readable"):
        load_checkpoint(tmp_path / "junk.pt")
    save_checkpoint(tmp_path / "ok.pt", HandSegNet("light"), 160, {})
    assert load_checkpoint(tmp_path / "ok.pt")[1]["input_size"] == 160


def test_pasted_distractors_are_not_hand_and_shaded_like_a_solid():
    from services.perception.train import _paste_distractors

    rng = np.random.default_rng(3)
    ramps = 0
    for _ in range(20):
        img = np.full((160, 160, 3), 128, np.uint8)
        mask = np.ones((160, 160), np.uint8)
        _paste_distractors(rng, img, mask)
        changed = (img != 128).any(axis=-1)
        pasted = mask == 0
        assert pasted.any() and not (changed & ~pasted).any()  # only the pasted pixels change
        # and they are marked not-hand; a ramp of brightness across them, not one flat colour
        v = img[pasted].astype(float).mean(axis=1)
        ramps += np.percentile(v, 90) - np.percentile(v, 10) > 40
    assert ramps >= 8


def test_a_pasted_held_object_sits_on_the_hand_with_fingers_left_in_front():
    import cv2

    from services.perception.train import _paste_held

    rng = np.random.default_rng(4)
    hand = np.zeros((160, 160), np.uint8)
    hand[60:110, 55:105] = 1                      # the palm, at the ROI's centre
    hand[20:60, 70:90] = 1                        # a forearm above it
    skin = np.array((90, 60, 40), np.uint8)
    in_front = 0
    for _ in range(20):
        img = np.zeros((160, 160, 3), np.uint8)
        img[hand > 0] = skin
        mask = hand.copy()
        assert _paste_held(rng, img, mask)
        painted = (img != np.where(hand[..., None] > 0, skin, 0)).any(axis=-1)
        assert not (mask > hand).any()                       # nothing becomes hand
        assert not (painted & (mask > 0)).any()              # what is repainted is not-hand
        covered = (hand > 0) & (mask == 0)
        assert covered.any()                                 # it sits on the hand
        # hand pixels left on top of it: inside the object's outline, still hand
        hull = np.zeros_like(hand)
        cv2.fillPoly(hull, [cv2.convexHull(np.argwhere(painted)[:, ::-1].astype(np.int32))], 1)
        in_front += bool(((hull > 0) & (mask > 0)).sum() > 10)
    assert 8 <= in_front <= 19
    assert not _paste_held(rng, np.zeros((160, 160, 3), np.uint8), np.zeros((160, 160), np.uint8))


def test_a_held_object_in_the_hands_own_colour_takes_that_colour():
    """``skin=1``: the pasted object is lit like a solid but coloured like this image's hand,
    so colour alone cannot tell the two apart (a cream bottle in a light-skinned hand)."""
    from services.perception.train import _paste_held

    rng = np.random.default_rng(5)
    hand = np.zeros((160, 160), np.uint8)
    hand[60:110, 55:105] = 1
    skin = np.array((200, 150, 120), np.uint8)
    for _ in range(10):
        img = np.zeros((160, 160, 3), np.uint8)
        img[hand > 0] = skin
        mask = hand.copy()
        assert _paste_held(rng, img, mask, skin=1.0)
        painted = (img != np.where(hand[..., None] > 0, skin, 0)).any(axis=-1) | ((hand > 0) & (mask == 0))
        med = np.median(img[painted].astype(float), axis=0)
        # hue kept: the channels' ratios within the paste's 5 % jitter and its lighting
        ratio = (med / med.sum()) / (skin / skin.sum())
        assert np.all(np.abs(ratio - 1.0) < 0.15), (med, skin)
        assert not (painted & (mask > 0)).any()


def test_held_objects_drawn_smooth_lack_the_grain_of_the_others():
    """``smooth=1``: pastes are as grain-free as the sim's rendered objects, so grain is no cue;
    ``smooth=0`` keeps the grain (and draws nothing more: earlier trainings replay)."""
    from services.perception.train import _paste_held

    hand = np.zeros((160, 160), np.uint8)
    hand[60:110, 55:105] = 1
    skin = np.array((90, 60, 40), np.uint8)

    def grain(smooth: float, seed: int) -> float:
        rng = np.random.default_rng(seed)
        img = np.zeros((160, 160, 3), np.uint8)
        img[hand > 0] = skin
        mask = hand.copy()
        assert _paste_held(rng, img, mask, smooth=smooth)
        obj = (hand > 0) & (mask == 0)
        both = obj[:, 1:] & obj[:, :-1]  # horizontal neighbours inside the paste
        d = img[:, 1:].astype(float) - img[:, :-1].astype(float)
        return float(np.std(d[both]))

    rough = [grain(0.0, s) for s in range(8)]
    smooth = [grain(1.0, s) for s in range(8)]
    assert min(rough) > 10.0 and max(smooth) < 7.0, (rough, smooth)
