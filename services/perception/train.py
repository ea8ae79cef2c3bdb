"""Training and evaluation of the hand segmentation network on a `labels.py` dataset.

Training is from scratch (no pretrained weights are available here): BCE plus soft Dice on the
logits, Adam, flips and colour jitter (skin tone, lighting). Evaluation reports the paper's
numbers: pixel accuracy, frequency-weighted IoU, mean IoU over {background, hand}, and hand IoU.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common.errors import HandoverError
from services.perception.labels import Dataset


@dataclass(frozen=True)
class SegMetrics:
    pixel_accuracy: float
    fw_iou: float
    mean_iou: float
    hand_iou: float
    n_images: int

    def as_dict(self) -> dict:
        return {"pixel_accuracy": self.pixel_accuracy, "fw_iou": self.fw_iou, "mean_iou": self.mean_iou,
                "hand_iou": self.hand_iou, "n_images": self.n_images}


def seg_metrics(pred: np.ndarray, truth: np.ndarray) -> SegMetrics:
    """The paper's metrics over a set of binary masks (class 0 background, 1 hand)."""
    p = pred.astype(bool).ravel()
    t = truth.astype(bool).ravel()
    conf = np.array([[np.sum(~t & ~p), np.sum(~t & p)], [np.sum(t & ~p), np.sum(t & p)]], dtype=np.float64)
    total = conf.sum()
    tp = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), 1.0)
    freq = conf.sum(1) / total
    return SegMetrics(float(tp.sum() / total), float((freq * iou).sum()), float(iou.mean()), float(iou[1]),
                      int(pred.shape[0]) if pred.ndim == 3 else 1)


@dataclass
class TrainResult:
    losses: list[float] = field(default_factory=list)
    val: SegMetrics | None = None
    seconds: float = 0.0
    steps: int = 0


def _shade(rng: np.random.Generator, on: np.ndarray, c: tuple[int, int], size: int, colour: np.ndarray,
           noise: float = 12.0) -> np.ndarray:
    """Pixel colours of a solid of `colour` over the `on` pixels, lit by a brightness ramp from a
    random side (a held bottle is bright on one side, dark on the other) with per-pixel noise of
    std ``noise``, so flat colour is not the cue that tells it from a hand."""
    h, w = on.shape
    yy, xx = np.mgrid[0:h, 0:w]
    d = rng.normal(size=2)
    ramp = ((xx - c[0]) * d[0] + (yy - c[1]) * d[1]) / (np.hypot(*d) * max(size, 1))
    light = np.clip(1.0 + rng.uniform(0.2, 0.6) * ramp, 0.3, 1.5)[..., None]
    shade = rng.normal(0, noise, (h, w, 1))
    return np.clip(colour * light[on] + shade[on], 0, 255)


def _paste_distractors(rng: np.random.Generator, img: np.ndarray, mask: np.ndarray) -> None:
    """Draw 1-2 random shapes of random colour over the image and mark them not-hand (in place).

    Bare-hand recordings never show a held object, so a network trained on them alone learns
    "whatever is near the palm is hand". Pasted distractors near the centre (where the palm
    is) are annotation-free negatives: things that look unlike the hand are background.
    """
    h, w = mask.shape
    layer = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(1, 3))):
        c = (int(rng.normal(w / 2, w / 6)), int(rng.normal(h / 2, h / 6)))
        a, b = int(rng.integers(6, w // 4)), int(rng.integers(4, h // 5))
        if rng.random() < 0.5:
            cv2.ellipse(layer, c, (a, b), float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            pts = np.array(c) + rng.integers(-a, a + 1, (int(rng.integers(3, 6)), 2))
            cv2.fillPoly(layer, [pts.astype(np.int32)], 1)
    on = layer > 0
    img[on] = _shade(rng, on, c, a, rng.integers(0, 256, 3).astype(np.float64))
    mask[on] = 0


def _paste_held(rng: np.random.Generator, img: np.ndarray, mask: np.ndarray, skin: float = 0.0,
                smooth: float = 0.0) -> bool:
    """Paste an object as a hand holds it, in place: a box or a bottle (rotated rectangle or
    ellipse, about a palm's size) centred on a hand pixel near the hand's middle, with the hand
    in front of it on one side of a line through it (fingers curled over its near face) and
    the object in front on the other. Its pixels become not-hand; the hand pixels left on top
    stay hand. Half the objects are bright (white, cream, pale packaging): seen, a white bottle
    held in the fist was called hand almost whole, since nothing in a bare-hand recording is
    a bright solid inside the hand's outline. With probability ``skin`` the object takes this
    image's own hand colour instead (the median of its hand pixels, 15 % either way): a banana
    or a cream bottle in a hand of like colour was called hand (the mayo bottle's cream is the
    sim's lightest skin tones), and an object of the hand's own colour leaves the net only the
    shape and shading to go by; it is as smooth as the hand (no grain). With probability
    ``smooth`` an object of the other colours is as smooth too: the sim renders its objects
    without grain, so grain alone would tell a paste from the white bottle. False (nothing
    pasted) when the image shows no hand.
    """
    rows, cols = np.nonzero(mask)
    if len(rows) < 30:
        return False
    h, w = mask.shape
    # the ROI is the 20 cm crop sphere around the palm (40 cm across): the palm is at its
    # centre, and an object of 5 to 18 cm is a half-length of 6 to 23 % of the side
    near = int(np.argmin((rows - h / 2) ** 2 + (cols - w / 2) ** 2))
    c = (int(cols[near] + rng.normal(0, 0.05 * w)), int(rows[near] + rng.normal(0, 0.05 * h)))
    a = int(max(4, rng.uniform(0.06, 0.23) * w))
    b = int(max(3, a * rng.uniform(0.35, 0.9)))
    angle = float(rng.uniform(0, 180))
    layer = np.zeros((h, w), np.uint8)
    if rng.random() < 0.5:
        cv2.ellipse(layer, c, (a, b), angle, 0, 360, 1, -1)
    else:
        box = cv2.boxPoints(((float(c[0]), float(c[1])), (2.0 * a, 2.0 * b), angle))
        cv2.fillPoly(layer, [np.round(box).astype(np.int32)], 1)
    on = layer > 0
    if rng.random() < 0.75:
        # the hand in front on one side of a line through the object's centre
        yy, xx = np.mgrid[0:h, 0:w]
        t = rng.uniform(0, np.pi)
        side = (xx - c[0]) * np.cos(t) + (yy - c[1]) * np.sin(t) > rng.uniform(-0.5, 0.5) * a
        on &= ~(side & (mask > 0))
    # no draw for skin or smooth when off: the earlier trainings replay exactly
    skin_coloured = skin > 0 and rng.random() < skin
    if skin_coloured:
        colour = np.median(img[mask > 0], axis=0) * rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3)
    elif rng.random() < 0.5:
        colour = rng.uniform(190, 255) * np.array([1.0, *rng.uniform(0.85, 1.0, 2)])[rng.permutation(3)]
    else:
        colour = rng.integers(0, 256, 3).astype(np.float64)
    # a hand-coloured paste is as smooth as the rendered hand (a grain would tell it from the
    # hand by texture alone); the others are, with probability `smooth`, as the sim's objects
    smooth_now = skin_coloured or (smooth > 0 and rng.random() < smooth)
    noise = float(rng.uniform(0.0, 4.0)) if smooth_now else 12.0
    img[on] = _shade(rng, on, c, a, np.clip(colour, 0, 255), noise)
    mask[on] = 0
    return True


def _augment(rng: np.random.Generator, x, y, crop: int = 0, distractors: float = 0.0, held: float = 0.0,
             held_skin: float = 0.0, held_smooth: float = 0.0):
    import torch

    if distractors > 0 or held > 0:
        xs, ys = x.permute(0, 2, 3, 1).numpy().copy(), y[:, 0].numpy().copy()
        for i in range(len(xs)):
            if rng.random() < held:
                _paste_held(rng, xs[i], ys[i], held_skin, held_smooth)
            if rng.random() < distractors:
                _paste_distractors(rng, xs[i], ys[i])
        x, y = torch.from_numpy(xs).permute(0, 3, 1, 2).contiguous(), torch.from_numpy(ys)[:, None]

    if crop and crop < x.shape[-1]:
        # a random window (the net is fully convolutional): cheaper steps, and shifted hands
        oy, ox = rng.integers(0, x.shape[-2] - crop + 1), rng.integers(0, x.shape[-1] - crop + 1)
        x, y = x[..., oy : oy + crop, ox : ox + crop], y[..., oy : oy + crop, ox : ox + crop]
    if rng.random() < 0.5:
        x, y = x.flip(-1), y.flip(-1)
    b = x.shape[0]
    gain = torch.from_numpy(rng.uniform(0.7, 1.3, (b, 3, 1, 1)).astype(np.float32))  # per-channel: skin tones, white balance
    bright = torch.from_numpy(rng.uniform(-30, 30, (b, 1, 1, 1)).astype(np.float32))
    x = (x * gain + bright).clamp(0, 255)
    return x, y


def train(
    data: Dataset,
    out: Path | None,
    arch: str = "light",
    steps: int = 2000,
    batch: int = 16,
    lr: float = 2e-3,
    val_frac: float = 0.1,
    seed: int = 0,
    device: str = "cpu",
    threads: int = 1,
    progress: bool = True,
    log_every: int = 10,
    crop: int = 0,
    distractors: float = 0.0,
    init: Path | None = None,
    held: float = 0.0,
    held_skin: float = 0.0,
    held_smooth: float = 0.0,
) -> TrainResult:
    """Train a `HandSegNet` on ``data`` for ``steps`` batches; save to ``out`` (when given).

    ``crop`` > 0 trains on random square windows of that side (a multiple of 32); evaluation
    and the saved input size stay the dataset's full size. ``distractors`` is the share of
    images that get pasted not-hand shapes (`_paste_distractors`), ``held`` the share that get an
object pasted as if held in the hand (`_paste_held`), ``held_skin`` the share of those in the
hand's own colour, ``held_smooth`` the share of the others drawn without grain. ``init`` fine-tunes a
    checkpoint of the same architecture instead of starting from scratch.
    """
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from services.perception.net import HandSegNet, resolve_device, save_checkpoint

    if len(data) < 2:
        raise HandoverError(f"a dataset of {len(data)} images is too small to train on")
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    dev = resolve_device(device)
    n = len(data)
    order = rng.permutation(n)
    n_val = max(1, int(round(n * val_frac))) if n >= 10 else 0
    val_idx, train_idx = order[:n_val], order[n_val:]
    images = torch.from_numpy(data.images).permute(0, 3, 1, 2).contiguous()
    masks = torch.from_numpy(data.masks.astype(np.float32))[:, None]
    model = HandSegNet(arch).to(dev)
    if init is not None:
        from services.perception.net import load_checkpoint

        start, meta = load_checkpoint(Path(init), "cpu")
        if meta["arch"] != arch:
            raise HandoverError(f"--init {init} is a {meta['arch']} model, not {arch}")
        model.load_state_dict(start.state_dict())
        model.to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    res = TrainResult()
    t0 = time.perf_counter()
    bar = tqdm(range(steps), desc=f"train {arch}", unit="step", disable=not progress)
    running = None
    for step in bar:
        idx = rng.choice(train_idx, size=min(batch, len(train_idx)), replace=len(train_idx) < batch)
        x, y = _augment(rng, images[idx].float(), masks[idx], crop, distractors, held, held_skin,
                        held_smooth)
        x, y = x.to(dev), y.to(dev)
        model.train()
        logits = model(x)
        prob = torch.sigmoid(logits)
        inter = (prob * y).sum((1, 2, 3))
        dice = 1 - (2 * inter + 1) / (prob.sum((1, 2, 3)) + y.sum((1, 2, 3)) + 1)
        loss = F.binary_cross_entropy_with_logits(logits, y) + dice.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        v = float(loss.detach())
        res.losses.append(v)
        running = v if running is None else 0.9 * running + 0.1 * v
        if step % log_every == 0:
            bar.set_postfix(loss=f"{running:.3f}")
    res.steps = steps
    res.seconds = time.perf_counter() - t0
    if n_val:
        model.eval()
        pred = predict(model, data.images[val_idx], dev)
        res.val = seg_metrics(pred, data.masks[val_idx])
    if out is not None:
        info = {"steps": steps, "batch": batch, "lr": lr, "seed": seed, "crop": crop, "threads": threads, "distractors": distractors, "held": held,
                "held_skin": held_skin, "held_smooth": held_smooth,
                "init": str(init) if init else None, "train_images": int(len(train_idx)),
                "seconds": round(res.seconds, 1), "final_loss": float(np.mean(res.losses[-20:])),
                "dataset": data.meta, "val": res.val.as_dict() if res.val else None}
        save_checkpoint(Path(out), model, int(data.images.shape[1]), info)
    return res


def predict(model, images: np.ndarray, device="cpu", batch: int = 32, threshold: float = 0.5) -> np.ndarray:
    """(N, S, S, 3) uint8 -> (N, S, S) bool masks."""
    import torch

    out = []
    logit_thr = float(np.log(threshold / (1 - threshold)))
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            x = torch.from_numpy(np.ascontiguousarray(images[i : i + batch])).permute(0, 3, 1, 2).float().to(device)
            out.append((model(x)[:, 0] > logit_thr).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0,) + images.shape[1:3], bool)


def evaluate(checkpoint: Path, data: Dataset, device: str = "auto", use_truth: bool = True) -> SegMetrics:
    """The checkpoint on a dataset; against its ground truth when it has one, else its labels."""
    from services.perception.net import load_checkpoint, resolve_device

    dev = resolve_device(device)
    model, meta = load_checkpoint(checkpoint, dev)
    if meta["input_size"] != data.images.shape[1]:
        import cv2

        s = meta["input_size"]
        images = np.stack([cv2.resize(im, (s, s), interpolation=cv2.INTER_AREA) for im in data.images])
        pred = predict(model, images, dev)
        pred = np.stack([cv2.resize(p.astype(np.uint8), data.images.shape[1:3][::-1], interpolation=cv2.INTER_NEAREST) for p in pred])
    else:
        pred = predict(model, data.images, dev)
    truth = data.truth if (use_truth and data.truth is not None) else data.masks
    return seg_metrics(pred, truth)
