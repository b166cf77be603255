"""LPIPS without torchvision and without a download: the shift-tolerant AlexNet LPIPS
(ST-LPIPS, Ghildyal & Liu, ECCV 2022) rebuilt here layer for layer, with the weights that the
`stlpips-pytorch` wheel ships (`weights/vST0.0/alex_shift_tolerant.pth`: backbone and linear
heads together). The package itself is never imported: it imports torchvision, which does not
work beside the CPU torch (see DESIGN.md), so only its weights file is read, with
`weights_only=True`.

Inputs are sRGB images in [0, 1]; 0 means identical, larger is more different.
"""

from __future__ import annotations

import importlib.util
from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

VARIANT = "ST-LPIPS v0.0 (shift-tolerant AlexNet), weights from the stlpips-pytorch 0.0.2 wheel"
CHANNELS = (64, 192, 384, 256, 256)


class LpipsWeightsMissing(RuntimeError):
    """The weights file is not installed."""


def weights_path() -> Path:
    """Where the installed stlpips-pytorch wheel keeps the AlexNet weights (without importing it)."""
    spec = importlib.util.find_spec("stlpips_pytorch")
    if spec is None or not spec.submodule_search_locations:
        raise LpipsWeightsMissing("stlpips-pytorch is not installed (pip install stlpips-pytorch==0.0.2)")
    path = Path(list(spec.submodule_search_locations)[0]) / "weights" / "vST0.0" / "alex_shift_tolerant.pth"
    if not path.is_file():
        raise LpipsWeightsMissing(f"{path} is missing from the stlpips-pytorch install")
    return path


class BlurPool(nn.Module):
    """Anti-aliased stride-2 downsampling: reflect-pad by 2, then the normalised [1 2 1]ᵀ[1 2 1]
    filter per channel (the wheel's `Downsample(filt_size=3, pad_more=True)`)."""

    def __init__(self, channels: int):
        super().__init__()
        a = torch.tensor([1.0, 2.0, 1.0])
        filt = a[:, None] * a[None, :]
        self.register_buffer("filt", (filt / filt.sum())[None, None].repeat(channels, 1, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.pad(x, (2, 2, 2, 2), mode="reflect"), self.filt, stride=2, groups=x.shape[1])


def _seq(**layers: nn.Module) -> nn.Sequential:
    # Module names are the layer indices of the original network, so the state dict loads strictly.
    return nn.Sequential(OrderedDict((k.lstrip("_"), v) for k, v in layers.items()))


class ShiftTolerantAlexNet(nn.Module):
    """The five feature taps of ST-LPIPS' AlexNet (after each ReLU)."""

    def __init__(self):
        super().__init__()
        self.slice1 = _seq(_0=nn.Conv2d(3, 64, 11, stride=1, padding=2), _1=BlurPool(64), _2=nn.ReLU())
        self.slice2 = _seq(_3=nn.MaxPool2d(3, stride=1), _4=BlurPool(64), _5=nn.Conv2d(64, 192, 5, padding=2),
                           _6=nn.ReLU())
        self.slice3 = _seq(_7=nn.MaxPool2d(3, stride=1), _8=BlurPool(192), _9=nn.Conv2d(192, 384, 3, padding=1),
                           _10=nn.ReLU())
        self.slice4 = _seq(_11=nn.Conv2d(384, 256, 3, padding=1), _12=nn.ReLU())
        self.slice5 = _seq(_13=nn.Conv2d(256, 256, 3, padding=1), _14=nn.ReLU())

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        taps = []
        for s in (self.slice1, self.slice2, self.slice3, self.slice4, self.slice5):
            x = s(x)
            taps.append(x)
        return taps


class _Linear(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.model = _seq(_0=nn.Identity(), _1=nn.Conv2d(channels, 1, 1, bias=False))  # 0 was dropout


class _Scaling(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188])[None, :, None, None])
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450])[None, :, None, None])


class StLpips(nn.Module):
    """ST-LPIPS distance; `StLpips.pretrained()` loads the wheel's weights."""

    def __init__(self):
        super().__init__()
        self.scaling_layer = _Scaling()
        self.net = ShiftTolerantAlexNet()
        for i, c in enumerate(CHANNELS):
            self.add_module(f"lin{i}", _Linear(c))

    @classmethod
    def pretrained(cls, path: Path | None = None) -> "StLpips":
        model = cls()
        state = torch.load(path or weights_path(), map_location="cpu", weights_only=True)
        model.load_state_dict(state, strict=True)
        for p in model.parameters():
            p.requires_grad_(False)
        return model.eval()

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Distance per image of two (N, 3, H, W) sRGB batches in [0, 1]: (N,)."""
        s = self.scaling_layer
        xa = ((a * 2 - 1) - s.shift) / s.scale
        xb = ((b * 2 - 1) - s.shift) / s.scale
        total = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
        for i, (fa, fb) in enumerate(zip(self.net(xa), self.net(xb))):
            fa = fa / (fa.square().sum(1, keepdim=True).sqrt() + 1e-10)
            fb = fb / (fb.square().sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + getattr(self, f"lin{i}").model((fa - fb).square()).mean((1, 2, 3))
        return total
