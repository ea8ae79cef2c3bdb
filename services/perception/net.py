"""The hand segmentation network: an FCN on a Feature Pyramid Network, written here in torch.

The paper (section "Hand Segmentation Model"): a Feature Pyramid Network on ResNet-50, then four
convolutions with upsampling back to the input resolution, giving a binary hand mask. No
pretrained weights or torchvision are available here, so the backbone is ours and is trained
from scratch by `train.py` on the label-free masks of `labels.py`.

Two architectures, chosen by name (stored in the checkpoint):
- ``fpn_resnet50``: the paper's model (bottleneck ResNet-50 [3, 4, 6, 3], FPN with 256 channels);
- ``light``: a small ResNet (basic blocks, 24-128 channels, FPN with 32) for CPUs.

Both take a uint8-range float tensor (B, 3, H, W) (H, W divisible by 32; the service feeds the
ROI resized to 160x160) and return hand logits (B, 1, H, W).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from common.errors import HandoverError

ARCHS = ("light", "fpn_resnet50")


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.a = _conv_bn(cin, cout, 3, stride)
        self.b = _conv_bn(cout, cout, 3, 1, relu=False)
        self.skip = None if stride == 1 and cin == cout else _conv_bn(cin, cout, 1, stride, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x if self.skip is None else self.skip(x)
        return F.relu(self.b(self.a(x)) + s, inplace=True)


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (stride on the 3x3), expansion 4."""

    def __init__(self, cin: int, mid: int, stride: int = 1) -> None:
        super().__init__()
        cout = mid * 4
        self.a = _conv_bn(cin, mid, 1)
        self.b = _conv_bn(mid, mid, 3, stride)
        self.c = _conv_bn(mid, cout, 1, relu=False)
        self.skip = None if stride == 1 and cin == cout else _conv_bn(cin, cout, 1, stride, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x if self.skip is None else self.skip(x)
        return F.relu(self.c(self.b(self.a(x))) + s, inplace=True)


class ResNet50(nn.Module):
    """ResNet-50 trunk returning C2..C5 (strides 4, 8, 16, 32; 256..2048 channels)."""

    channels = (256, 512, 1024, 2048)

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(_conv_bn(3, 64, 7, 2), nn.MaxPool2d(3, 2, 1))
        stages, cin = [], 64
        for mid, n, stride in ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)):
            blocks = [Bottleneck(cin, mid, stride)] + [Bottleneck(mid * 4, mid) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = mid * 4
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = []
        for s in self.stages:
            x = s(x)
            feats.append(x)
        return feats


class LightResNet(nn.Module):
    """A small ResNet for CPUs: C2..C5 with 24, 48, 64, 128 channels."""

    channels = (24, 48, 64, 128)

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(_conv_bn(3, 16, 3, 2), _conv_bn(16, 24, 3, 2))
        c = self.channels
        self.stages = nn.ModuleList(
            [
                nn.Sequential(BasicBlock(24, c[0])),
                nn.Sequential(BasicBlock(c[0], c[1], 2)),
                nn.Sequential(BasicBlock(c[1], c[2], 2), BasicBlock(c[2], c[2])),
                nn.Sequential(BasicBlock(c[2], c[3], 2)),
            ]
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = []
        for s in self.stages:
            x = s(x)
            feats.append(x)
        return feats


class FPN(nn.Module):
    """Lin et al.'s top-down pathway: lateral 1x1 convs, nearest upsampling and add, 3x3 smoothing."""

    def __init__(self, in_channels: tuple[int, ...], ch: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList([nn.Conv2d(c, ch, 1) for c in in_channels])
        self.smooth = nn.ModuleList([nn.Conv2d(ch, ch, 3, padding=1) for _ in in_channels])

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        lat = [l(f) for l, f in zip(self.lateral, feats)]
        out = [lat[-1]]
        for x in reversed(lat[:-1]):
            out.insert(0, x + F.interpolate(out[0], size=x.shape[-2:], mode="nearest"))
        return [s(p) for s, p in zip(self.smooth, out)]


class HandSegNet(nn.Module):
    """Backbone -> FPN -> P2..P5 merged at stride 4 -> four convs with 2x upsamplings -> logits."""

    def __init__(self, arch: str = "light") -> None:
        super().__init__()
        if arch not in ARCHS:
            raise HandoverError(f"unknown segmentation architecture {arch!r}; choose one of {ARCHS}")
        self.arch = arch
        if arch == "fpn_resnet50":
            self.backbone: nn.Module = ResNet50()
            fpn_ch, head_ch = 256, 128
        else:
            self.backbone = LightResNet()
            fpn_ch, head_ch = 32, 32
        self.fpn = FPN(self.backbone.channels, fpn_ch)
        # The four convolutions: two at stride 4, one at stride 2 after the first upsampling, and
        # the 1x1 classifier; its logits are upsampled bilinearly to the input (a full-resolution
        # 3x3 layer cost as much as the whole light backbone for no measurable gain).
        self.head1 = _conv_bn(fpn_ch, head_ch)
        self.head2 = _conv_bn(head_ch, head_ch)
        self.head3 = _conv_bn(head_ch, head_ch // 2)
        self.head4 = nn.Conv2d(head_ch // 2, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        x = x * (1.0 / 127.5) - 1.0  # uint8 range in, [-1, 1] inside: no per-caller normalisation
        p = self.fpn(self.backbone(x))
        merged = p[0]
        for q in p[1:]:
            merged = merged + F.interpolate(q, size=merged.shape[-2:], mode="bilinear", align_corners=False)
        y = self.head2(self.head1(merged))
        y = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=False)
        y = self.head4(self.head3(y))
        return F.interpolate(y, size=size, mode="bilinear", align_corners=False)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> the first CUDA device when there is one, else the CPU; ``cuda[:N]`` must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise HandoverError(
            f"device {name!r} was asked for but torch sees no CUDA device "
            f"(torch {torch.__version__}); install a CUDA build of torch or set net.device = 'cpu'"
        )
    return torch.device(name)


def save_checkpoint(path: Path, model: HandSegNet, input_size: int, info: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Half precision on disk keeps the shipped model at a few MB; weights load back as float32.
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    torch.save({"format": "handover-handseg-1", "arch": model.arch, "input_size": input_size,
                "state_dict": state, "info": info}, path)


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> tuple[HandSegNet, dict[str, Any]]:
    """A checkpoint written by `save_checkpoint` -> (model in eval mode on ``device``, its metadata)."""
    path = Path(path)
    if not path.is_file():
        raise HandoverError(
            f"segmentation checkpoint {path} does not exist; train one with "
            "`handover perception train DATASET -o MODEL.pt` or choose segmenter = 'depth'"
        )
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not a checkpoint
        raise HandoverError(f"{path} is not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != "handover-handseg-1":
        raise HandoverError(f"{path} is not a hand segmentation checkpoint made by `handover perception train`")
    model = HandSegNet(ck["arch"])
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ck["state_dict"].items()})
    model.eval().to(device)
    meta = {"arch": ck["arch"], "input_size": int(ck["input_size"]), "info": ck.get("info", {})}
    return model, meta


def fold_batchnorm(model: HandSegNet) -> HandSegNet:
    """Fold every eval-mode BatchNorm into the convolution before it (inference only).

    The same function, a third fewer kernels per forward: on two CPU cores that is milliseconds.
    The model is changed in place and returned; do not train it afterwards.
    """
    for mod in model.modules():
        if isinstance(mod, nn.Sequential) and len(mod) >= 2 and isinstance(mod[0], nn.Conv2d) and isinstance(mod[1], nn.BatchNorm2d):
            conv, bn = mod[0], mod[1]
            scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                              conv.padding, bias=True).to(conv.weight.device)
            fused.weight.data = conv.weight.detach() * scale[:, None, None, None]
            bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
            fused.bias.data = (bias - bn.running_mean) * scale + bn.bias.detach()
            mod[0] = fused
            mod[1] = nn.Identity()
    return model.eval()
