"""6-DOF GraspNet (Mousavian et al. 2019) in plain torch: PointNet++, the VAE grasp sampler and
two grasp evaluators; training, evaluation and the backend the grasping pipeline uses.

Where it sits: `pipeline.pipeline_from_config` builds a `GraspNetBackend` when the config asks for
the GraspNet sampler or evaluator; `handover grasping train|eval` (cli.py) call `train` and
`evaluate_checkpoint` on data from dataset.py. Poses are our hand frame (DESIGN: approach +z,
fingers along y); the networks are trained in that convention from scratch, so the only place
GraspNet's own convention appears is `common/robot/gripper.py`'s control points, already
converted.

Networks (REFERENCES.md's sizes with size="paper"; "small" keeps the structure at a quarter of
the widths so that training fits a 2-core CPU):
- PointNet++ set abstraction with farthest point sampling and ball query written in torch:
  SA1 128 centres, r 0.02 m, 64 samples, MLP [64, 64, 128]; SA2 32 centres, r 0.04 m, 128
  samples, MLP [128, 128, 256]; SA3 global MLP [256, 256, 512]; FC 512 -> 1024 -> 1024.
- VAE sampler (latent 2, 1024 points): q(z | X, g) and p(g | X, z) share one PointNet++
  encoding of the cloud per frame (the original runs one PointNet++ for each, with g or z
  appended to every point; sharing is what makes sampling cheap on a CPU); output unit
  quaternion + translation + confidence; loss L1 on the gripper control points (the smaller
  of the grasp and its 180-degree flip, the hand being symmetric) weighted by the confidence,
  - log(confidence) (weight 1.0), KL weight 0.01.
- Evaluator "full" (the paper's): PointNet++ over the object points plus the six control points
  of one grasp, with a binary feature telling which is which; one whole pass per grasp.
- Evaluator "fast": the cloud is encoded once per frame (global PointNet++ feature); each grasp
  is scored by a small head over the 64 object points nearest its closing region, expressed
  in the grasp's frame (a tiny PointNet), with the global feature and the grasp's pose relative
  to the cloud. Both evaluators output P(success) of the physics test.
Clouds are centred on their mean; training rotates cloud and grasps together at random.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from common.errors import ConfigError
from common.robot import gripper as gr
from services.grasping import analytic

MODELS_DIR = Path(__file__).resolve().parent / "models"
DEFAULT_CHECKPOINT = MODELS_DIR / "graspnet_small.pt"
N_POINTS = 1024
LATENT = 2
LOCAL_K = 64
CONTACT_Z = 0.0854  # middle of the pads along the hand's z: the closing region's centre

SIZES = {
    "paper": dict(sa1=(64, 64, 128), sa2=(128, 128, 256), sa3=(256, 256, 512), fc=(1024, 1024), local=(64, 128), head=256),
    "small": dict(sa1=(16, 16, 32), sa2=(32, 32, 64), sa3=(64, 64, 128), fc=(256, 256), local=(32, 64), head=128),
}


# --- PointNet++ primitives ----------------------------------------------------------------------


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """(B, N, 3) -> (B, m) indices, iterative farthest point sampling (first point: index 0)."""
    B, N, _ = xyz.shape
    idx = torch.zeros(B, m, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device)
    far = torch.zeros(B, dtype=torch.long, device=xyz.device)
    ar = torch.arange(B, device=xyz.device)
    for i in range(m):
        idx[:, i] = far
        c = xyz[ar, far].unsqueeze(1)
        dist = torch.minimum(dist, ((xyz - c) ** 2).sum(-1))
        far = dist.argmax(-1)
    return idx


def ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """(B, N, 3), (B, m, 3) -> (B, m, k): the first k points within radius of each centre (in
    index order, as PointNet++'s CUDA op), padded with the first one found."""
    N = xyz.shape[1]
    d2 = torch.cdist(centres, xyz) ** 2                                 # (B, m, N)
    inside = d2 <= radius * radius
    # largest keys = smallest indices inside the ball
    key = torch.where(inside, (N - torch.arange(N, device=xyz.device)).float(), torch.zeros((), device=xyz.device))
    val, idx = key.topk(min(k, N), dim=-1)
    first = idx[..., :1].expand_as(idx)
    idx = torch.where(val > 0, idx, first)
    if idx.shape[-1] < k:
        idx = torch.cat([idx, idx[..., :1].expand(*idx.shape[:-1], k - idx.shape[-1])], -1)
    return idx


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def mlp(sizes: list[int], last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """PointNet++ SA layer: FPS centres, ball-query groups, shared MLP on (relative xyz, features), max."""

    def __init__(self, n_centres: int, radius: float, k: int, in_ch: int, widths: tuple[int, ...]):
        super().__init__()
        self.n_centres, self.radius, self.k = n_centres, radius, k
        self.mlp = mlp([in_ch + 3, *widths])

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None):
        centres = _gather(xyz, farthest_point_sample(xyz, self.n_centres))
        group = ball_query(xyz, centres, self.radius, self.k)
        g_xyz = _gather(xyz, group) - centres.unsqueeze(2)
        x = g_xyz if feat is None else torch.cat([g_xyz, _gather(feat, group)], -1)
        return centres, self.mlp(x).max(dim=2).values


class PointNet2(nn.Module):
    """SA1, SA2, global SA3 and the FC layers of 6-DOF GraspNet's encoders -> (B, fc[-1])."""

    def __init__(self, in_ch: int, size: str = "paper"):
        super().__init__()
        s = SIZES[size]
        self.sa1 = SetAbstraction(128, 0.02, 64, in_ch, s["sa1"])
        self.sa2 = SetAbstraction(32, 0.04, 128, s["sa1"][-1], s["sa2"])
        self.sa3 = mlp([s["sa2"][-1] + 3, *s["sa3"]])
        self.fc = mlp([s["sa3"][-1], *s["fc"]])
        self.out_ch = s["fc"][-1]

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None = None) -> torch.Tensor:
        c1, f1 = self.sa1(xyz, feat)
        c2, f2 = self.sa2(c1, f1)
        g = self.sa3(torch.cat([c2, f2], -1)).max(dim=1).values
        return self.fc(g)


# --- grasp representations ------------------------------------------------------------------------


def _control_points_t(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(G, 3, 3), (G, 3) -> (G, 6, 3) control points of our hand frame (gripper.CONTROL_POINTS)."""
    cp = torch.tensor(np.array(gr.CONTROL_POINTS), dtype=R.dtype, device=R.device)
    return torch.einsum("pj,gij->gpi", cp, R) + t.unsqueeze(1)


def _quat_to_rot_t(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)


def _pose_features(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(G, 12): rotation matrix (9) and translation (3, relative to the cloud's centre)."""
    return torch.cat([R.reshape(-1, 9), t], -1)


_FLIP = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))


class GraspSampler(nn.Module):
    """The VAE: encode(cloud) once; q(z | X, g); decode(X, z) -> quaternion, translation, confidence."""

    def __init__(self, size: str = "paper"):
        super().__init__()
        self.backbone = PointNet2(0, size)
        h = SIZES[size]["head"]
        c = self.backbone.out_ch
        self.enc = mlp([c + 12, h, h])
        self.mu = nn.Linear(h, LATENT)
        self.logvar = nn.Linear(h, LATENT)
        self.dec = mlp([c + LATENT, h, h])
        self.q = nn.Linear(h, 4)
        self.t = nn.Linear(h, 3)
        self.conf = nn.Linear(h, 1)

    def decode(self, glob: torch.Tensor, z: torch.Tensor):
        h = self.dec(torch.cat([glob, z], -1))
        q = self.q(h)
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        return q, self.t(h), torch.sigmoid(self.conf(h)).squeeze(-1)

    def loss(self, glob: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """glob (G, C) the cloud feature repeated per grasp; R, t the positive grasps."""
        h = self.enc(torch.cat([glob, _pose_features(R, t)], -1))
        mu, logvar = self.mu(h), self.logvar(h).clamp(-8, 8)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        q, tp, conf = self.decode(glob, z)
        cp_pred = _control_points_t(_quat_to_rot_t(q), tp)
        cp_a = _control_points_t(R, t)
        cp_b = _control_points_t(R @ _FLIP.to(R), t)
        l1 = torch.minimum((cp_pred - cp_a).abs().sum(-1).mean(-1), (cp_pred - cp_b).abs().sum(-1).mean(-1))
        kl = -0.5 * (1 + logvar - mu ** 2 - logvar.exp()).sum(-1)
        total = (conf * l1).mean() - 1.0 * torch.log(conf.clamp_min(1e-6)).mean() * 0.1 + 0.01 * kl.mean()
        return total, {"vae_l1": l1.mean().item(), "kl": kl.mean().item()}


class FastEvaluator(nn.Module):
    """Cloud encoded once per frame; per grasp a small head over its local points."""

    def __init__(self, size: str = "paper"):
        super().__init__()
        s = SIZES[size]
        self.backbone = PointNet2(0, size)
        self.local = mlp([3, *s["local"]])
        self.head = mlp([self.backbone.out_ch + s["local"][-1] + 12, s["head"], s["head"] // 2, 1], last_act=False)

    def score_logits(self, glob: torch.Tensor, cloud: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """glob (C,), cloud (N, 3) centred, R (G, 3, 3), t (G, 3) -> logits (G,)."""
        # nearest points to the closing region's centre (distances do not need the grasp frame),
        # then only those K points are turned into the grasp frame
        centre_w = t + R[:, :, 2] * CONTACT_Z                                   # (G, 3)
        idx = torch.cdist(centre_w, cloud).topk(min(LOCAL_K, cloud.shape[0]), dim=-1, largest=False).indices
        near = cloud[idx]                                                        # (G, K, 3)
        pts = torch.einsum("gnj,gjk->gnk", near - centre_w.unsqueeze(1), R)
        f = self.local(pts * 10.0).max(dim=1).values  # decimetres: O(1) inputs
        g = glob.unsqueeze(0).expand(len(R), -1)
        return self.head(torch.cat([g, f, _pose_features(R, t)], -1)).squeeze(-1)


class FullEvaluator(nn.Module):
    """The paper's evaluator: PointNet++ over object points + one grasp's control points."""

    def __init__(self, size: str = "paper"):
        super().__init__()
        self.backbone = PointNet2(1, size)
        self.head = nn.Linear(self.backbone.out_ch, 1)

    def score_logits(self, cloud: torch.Tensor, R: torch.Tensor, t: torch.Tensor, chunk: int = 64) -> torch.Tensor:
        """cloud (N, 3) centred, R (G, 3, 3), t (G, 3) -> logits (G,), one PointNet++ pass per grasp."""
        out = []
        for a in range(0, len(R), chunk):
            cp = _control_points_t(R[a:a + chunk], t[a:a + chunk])            # (g, 6, 3)
            g = len(cp)
            xyz = torch.cat([cp, cloud.unsqueeze(0).expand(g, -1, -1)], 1)    # control points first
            flag = torch.zeros(g, xyz.shape[1], 1, device=cloud.device, dtype=cloud.dtype)
            flag[:, :cp.shape[1]] = 1.0
            out.append(self.head(self.backbone(xyz, flag)).squeeze(-1))
        return torch.cat(out) if out else torch.zeros(0, device=cloud.device)


# --- models bundle, checkpoints, device ---------------------------------------------------------


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} asked for, but torch sees no CUDA device; use device=cpu or auto")
    try:
        return torch.device(device)
    except RuntimeError:
        raise ConfigError(f"device {device!r} is not auto, cpu or cuda[:N]") from None


@dataclass
class GraspNetModels:
    sampler: GraspSampler
    fast: FastEvaluator
    full: FullEvaluator | None
    device: torch.device
    size: str
    info: dict


def load_models(checkpoint: str | None, device: str = "auto", threads: int = 1) -> GraspNetModels:
    """The networks of a checkpoint written by `train` (None: the shipped one), in eval mode."""
    torch.set_num_threads(max(1, threads))
    path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise ConfigError(f"GraspNet checkpoint {path} does not exist; train one with "
                          "`handover grasping train` or use sampler=analytic evaluator=analytic")
    dev = resolve_device(device)
    ck = torch.load(path, map_location=dev, weights_only=False)
    size = ck["size"]
    sampler, fast = GraspSampler(size), FastEvaluator(size)
    sampler.load_state_dict(ck["sampler"])
    fast.load_state_dict(ck["fast"])
    full = None
    if ck.get("full") is not None:
        full = FullEvaluator(size)
        full.load_state_dict(ck["full"])
    models = GraspNetModels(sampler.to(dev).eval(), fast.to(dev).eval(),
                            None if full is None else full.to(dev).eval(), dev, size, ck.get("info", {}))
    return models


# --- the backend the pipeline uses -------------------------------------------------------------------


@dataclass
class _Ctx:
    cloud: torch.Tensor       # (N, 3) centred
    centre: np.ndarray        # (3,)
    glob_eval: torch.Tensor | None = None
    glob_sampler: torch.Tensor | None = None


def _cloud_tensor(points: np.ndarray, rng: np.random.Generator, device) -> tuple[torch.Tensor, np.ndarray]:
    if not len(points):
        points = np.zeros((1, 3))
    idx = rng.choice(len(points), N_POINTS, replace=len(points) < N_POINTS)
    pts = points[idx]
    c = pts.mean(axis=0)
    return torch.as_tensor((pts - c).astype(np.float32), device=device), c


class GraspNetBackend:
    """Sampler (VAE) and evaluator (fast head or the paper's per-grasp pass) for pipeline.py.

    Scores are P(success) times the analytic object-collision gate (0 when the open gripper
    meets object points): a learned evaluator is trained on collisions too, but a cheap exact
    check keeps a misjudged one from ever ranking a colliding grasp first.
    """

    def __init__(self, models: GraspNetModels, per_grasp: bool = False,
                 analytic_params: analytic.AnalyticParams | None = None):
        self.models = models
        self.per_grasp = per_grasp
        self.name = "graspnet_full" if per_grasp else "graspnet"
        self.analytic = analytic_params or analytic.AnalyticParams()
        self._rng = np.random.default_rng(0)
        if per_grasp and models.full is None:
            raise ConfigError("this checkpoint has no per-grasp (full) evaluator; train with --full-steps > 0")

    def prepare(self, frame: analytic.Frame) -> _Ctx:
        cloud, c = _cloud_tensor(frame.raw, self._rng, self.models.device)
        return _Ctx(cloud, c)

    @torch.no_grad()
    def score(self, ctx: _Ctx, frame: analytic.Frame, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not len(poses):
            return np.zeros(0), np.zeros(0)
        dev = self.models.device
        R = torch.as_tensor(poses[:, :3, :3], dtype=torch.float32, device=dev)
        t = torch.as_tensor(poses[:, :3, 3] - ctx.centre, dtype=torch.float32, device=dev)
        if self.per_grasp:
            logits = self.models.full.score_logits(ctx.cloud, R, t)
        else:
            if ctx.glob_eval is None:
                ctx.glob_eval = self.models.fast.backbone(ctx.cloud.unsqueeze(0))[0]
            logits = self.models.fast.score_logits(ctx.glob_eval, ctx.cloud, R, t)
        p = torch.sigmoid(logits).cpu().numpy().astype(np.float64)
        gate, width = analytic.object_gate(frame, poses, self.analytic)
        return p * gate, width

    @torch.no_grad()
    def sample(self, ctx: _Ctx, frame: analytic.Frame, n: int, rng: np.random.Generator):
        if n <= 0 or not len(frame.raw):
            return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)
        dev = self.models.device
        if ctx.glob_sampler is None:
            ctx.glob_sampler = self.models.sampler.backbone(ctx.cloud.unsqueeze(0))[0]
        m = 3 * n
        z = torch.as_tensor(rng.normal(size=(m, LATENT)).astype(np.float32), device=dev)
        q, t, conf = self.models.sampler.decode(ctx.glob_sampler.unsqueeze(0).expand(m, -1), z)
        R = _quat_to_rot_t(q).cpu().numpy().astype(np.float64)
        poses = np.tile(np.eye(4), (m, 1, 1))
        poses[:, :3, :3] = R
        poses[:, :3, 3] = t.cpu().numpy() + ctx.centre
        s, w = self.score(ctx, frame, poses)
        keep = s > 0
        keep[keep] &= ~analytic.blocked(frame, poses[keep], self.analytic)
        order = np.nonzero(keep)[0][np.argsort(-s[keep])][:n]
        return poses[order], s[order], w[order]


# --- training ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainArgs:
    data: str
    out: str
    steps: int = 1500
    batch_clouds: int = 8
    grasps_per_cloud: int = 32
    lr: float = 1e-3
    seed: int = 0
    threads: int = 2
    full_steps: int = 300
    size: str = "small"
    device: str = "cpu"


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], 1).reshape(n, 3, 3)


class Batches:
    """Random (cloud, grasps, labels) batches: a view of a shape, centred, rotated at random."""

    def __init__(self, path: str, rng: np.random.Generator, shapes: np.ndarray | None = None):
        with np.load(path) as f:
            self.clouds, self.grasps, self.labels = f["clouds"], f["grasps"].astype(np.float64), f["labels"].astype(bool)
        self.shapes = np.arange(len(self.clouds)) if shapes is None else shapes
        self.rng = rng

    def sample(self, n_clouds: int, k: int, positives_only: bool = False, rotate: bool = True):
        out = []
        for _ in range(n_clouds):
            s = int(self.rng.choice(self.shapes))
            v = int(self.rng.integers(self.clouds.shape[1]))
            cloud = self.clouds[s, v].astype(np.float64)
            lab = self.labels[s]
            pos, neg = np.nonzero(lab)[0], np.nonzero(~lab)[0]
            if positives_only:
                if not len(pos):
                    continue
                idx = self.rng.choice(pos, k)
            else:
                kp = k // 2 if len(pos) and len(neg) else (k if len(pos) else 0)
                idx = np.concatenate([self.rng.choice(pos, kp) if kp else np.zeros(0, int),
                                      self.rng.choice(neg, k - kp) if k - kp else np.zeros(0, int)])
            T = self.grasps[s, idx]
            c = cloud.mean(axis=0)
            R0 = _random_rotations(self.rng, 1)[0] if rotate else np.eye(3)
            cl = (cloud - c) @ R0.T
            Rg = R0 @ T[:, :3, :3]
            tg = (T[:, :3, 3] - c) @ R0.T
            out.append((cl.astype(np.float32), Rg.astype(np.float32), tg.astype(np.float32), lab[idx]))
        return out


def _bce(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return nn.functional.binary_cross_entropy_with_logits(logits, y)


def train_step_shared(sampler: GraspSampler, fast: FastEvaluator, opt: torch.optim.Optimizer,
                      batches: Batches, n_clouds: int, k: int, device) -> dict:
    """One optimiser step of the VAE and the fast evaluator; returns the losses."""
    sampler.train(); fast.train()
    ev = batches.sample(n_clouds, k)
    pos = batches.sample(n_clouds, k, positives_only=True)
    clouds = torch.as_tensor(np.stack([b[0] for b in ev]), device=device)
    glob = fast.backbone(clouds)
    logits = torch.cat([fast.score_logits(glob[i], clouds[i], torch.as_tensor(b[1], device=device),
                                          torch.as_tensor(b[2], device=device)) for i, b in enumerate(ev)])
    y = torch.as_tensor(np.concatenate([b[3] for b in ev]).astype(np.float32), device=device)
    l_eval = _bce(logits, y)
    loss = l_eval
    info = {"eval_bce": l_eval.item(), "eval_acc": ((logits > 0).float() == y).float().mean().item()}
    if pos:
        pc = torch.as_tensor(np.stack([b[0] for b in pos]), device=device)
        pg = sampler.backbone(pc)
        R = torch.as_tensor(np.concatenate([b[1] for b in pos]), device=device)
        t = torch.as_tensor(np.concatenate([b[2] for b in pos]), device=device)
        glob_rep = pg.repeat_interleave(torch.tensor([len(b[1]) for b in pos], device=device), dim=0)
        l_vae, vinfo = sampler.loss(glob_rep, R, t)
        loss = loss + l_vae
        info.update(vinfo)
        info["vae_loss"] = l_vae.item()
    opt.zero_grad()
    loss.backward()
    opt.step()
    info["loss"] = loss.item()
    return info


def train_step_full(full: FullEvaluator, opt: torch.optim.Optimizer, batches: Batches,
                    n_clouds: int, k: int, device) -> dict:
    full.train()
    ev = batches.sample(n_clouds, k)
    logits = torch.cat([full.score_logits(torch.as_tensor(b[0], device=device), torch.as_tensor(b[1], device=device),
                                          torch.as_tensor(b[2], device=device)) for b in ev])
    y = torch.as_tensor(np.concatenate([b[3] for b in ev]).astype(np.float32), device=device)
    loss = _bce(logits, y)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return {"full_bce": loss.item(), "full_acc": ((logits > 0).float() == y).float().mean().item()}


def train(args: TrainArgs, progress: bool = True) -> dict:
    """Train the VAE + fast evaluator (`steps`), then the per-grasp evaluator (`full_steps`)."""
    from tqdm import tqdm

    torch.manual_seed(args.seed)
    torch.set_num_threads(max(1, args.threads))
    rng = np.random.default_rng(args.seed)
    dev = resolve_device(args.device)
    with np.load(args.data) as f:
        n_shapes = len(f["labels"])
    perm = rng.permutation(n_shapes)
    n_val = max(1, n_shapes // 8)
    val_shapes, train_shapes = perm[:n_val], perm[n_val:]
    batches = Batches(args.data, rng, train_shapes)
    sampler, fast = GraspSampler(args.size).to(dev), FastEvaluator(args.size).to(dev)
    opt = torch.optim.Adam(list(sampler.parameters()) + list(fast.parameters()), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, args.steps))
    t0 = time.time()
    hist: list[dict] = []
    bar = tqdm(range(args.steps), desc="train sampler+fast evaluator", disable=not progress)
    for _ in bar:
        info = train_step_shared(sampler, fast, opt, batches, args.batch_clouds, args.grasps_per_cloud, dev)
        sched.step()
        hist.append(info)
        if len(hist) % 10 == 0:
            recent = hist[-50:]
            bar.set_postfix(bce=f"{np.mean([h['eval_bce'] for h in recent]):.3f}",
                            acc=f"{np.mean([h['eval_acc'] for h in recent]):.3f}",
                            l1=f"{np.mean([h.get('vae_l1', np.nan) for h in recent]):.3f}")
    t_shared = time.time() - t0
    full = None
    t1 = time.time()
    if args.full_steps > 0:
        full = FullEvaluator(args.size).to(dev)
        opt_f = torch.optim.Adam(full.parameters(), lr=args.lr)
        sched_f = torch.optim.lr_scheduler.CosineAnnealingLR(opt_f, args.full_steps)
        bar = tqdm(range(args.full_steps), desc="train per-grasp evaluator", disable=not progress)
        fh: list[dict] = []
        for _ in bar:
            fh.append(train_step_full(full, opt_f, batches, max(1, args.batch_clouds // 2), 16, dev))
            sched_f.step()
            if len(fh) % 10 == 0:
                bar.set_postfix(bce=f"{np.mean([h['full_bce'] for h in fh[-50:]]):.3f}")
    t_full = time.time() - t1
    info = {
        "args": asdict(args),
        "train_seconds_shared": round(t_shared, 1),
        "train_seconds_full": round(t_full, 1),
        "final_eval_bce": float(np.mean([h["eval_bce"] for h in hist[-100:]])),
        "final_eval_acc": float(np.mean([h["eval_acc"] for h in hist[-100:]])),
        "final_vae_l1": float(np.nanmean([h.get("vae_l1", np.nan) for h in hist[-100:]])),
        "val_shapes": val_shapes.tolist(),
    }
    ck = {"size": args.size, "sampler": sampler.state_dict(), "fast": fast.state_dict(),
          "full": None if full is None else full.state_dict(), "info": info}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, args.out)
    val = _evaluate(sampler, fast, full, Batches(args.data, np.random.default_rng(1), val_shapes), 48, dev)
    info["val"] = val
    ck["info"] = info
    torch.save(ck, args.out)
    return {k: v for k, v in info.items() if k != "val_shapes"}


def _average_precision(scores: np.ndarray, y: np.ndarray) -> float:
    order = np.argsort(-scores)
    y = y[order].astype(float)
    if y.sum() == 0:
        return float("nan")
    prec = np.cumsum(y) / np.arange(1, len(y) + 1)
    return float((prec * y).sum() / y.sum())


@torch.no_grad()
def _evaluate(sampler, fast, full, batches: Batches, n_clouds: int, device) -> dict:
    fast.eval()
    ys, sf, sfull, sana = [], [], [], []
    params = analytic.AnalyticParams(prefer_robot_side=0.0, prefer_away_from_hand=0.0, viewpoint=None)
    for b in batches.sample(n_clouds, 32, rotate=True):
        cl = torch.as_tensor(b[0], device=device)
        R, t = torch.as_tensor(b[1], device=device), torch.as_tensor(b[2], device=device)
        sf.append(torch.sigmoid(fast.score_logits(fast.backbone(cl.unsqueeze(0))[0], cl, R, t)).cpu().numpy())
        if full is not None:
            full.eval()
            sfull.append(torch.sigmoid(full.score_logits(cl, R, t)).cpu().numpy())
        poses = np.tile(np.eye(4), (len(b[1]), 1, 1))
        poses[:, :3, :3], poses[:, :3, 3] = b[1], b[2]
        frame = analytic.prepare_frame(b[0], np.zeros((0, 3)), None, params, np.random.default_rng(0))
        sana.append(analytic.score(frame, poses, params)[0])
        ys.append(b[3])
    y = np.concatenate(ys)
    out = {"n": int(len(y)), "positives": float(y.mean())}
    for name, s in (("fast", sf), ("full", sfull), ("analytic", sana)):
        if s:
            s = np.concatenate(s)
            thr = 0.5 if name != "analytic" else 1e-9
            out[f"{name}_acc"] = float(((s > thr) == y).mean())
            out[f"{name}_ap"] = _average_precision(s, y)
    return out


def evaluate_checkpoint(data: str, checkpoint: str | None, device: str = "cpu", max_clouds: int = 64,
                        threads: int = 2) -> dict:
    """Accuracy and average precision of the checkpoint's evaluators (and the analytic score)."""
    models = load_models(checkpoint, device, threads)
    val = models.info.get("val_shapes")
    with np.load(data) as f:
        n = len(f["labels"])
    # on the training file, only the held-out shapes; on any other file, every shape
    shapes = np.asarray(val) if val and Path(data).resolve() == Path(models.info["args"]["data"]).resolve() else np.arange(n)
    return _evaluate(models.sampler, models.fast, models.full, Batches(data, np.random.default_rng(2), shapes),
                     max_clouds, models.device)
