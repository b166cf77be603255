"""Image metrics: PSNR, SSIM, optional LPIPS, temporal flicker.

All on images clipped to [0, 1] (peak 1), over the garment pixels of the ground-truth mask: the
black stage background would otherwise inflate every figure. The nerf stage scores sRGB-encoded
images (`to_display`), and linear light for `nerf.psnr_linear`.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_dilation, gaussian_filter


def psnr(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    err = (np.clip(pred, 0, 1) - np.clip(target, 0, 1)) ** 2
    if mask is not None:
        err = err[mask]
    return float(-10.0 * np.log10(max(float(err.mean()), 1e-12)))


def mse(pred, target, mask=None) -> tuple[float, int]:
    err = (np.clip(pred, 0, 1) - np.clip(target, 0, 1)) ** 2
    if mask is not None:
        err = err[mask]
    return float(err.sum()), int(err.size)


def ssim(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None, sigma: float = 1.5) -> float:
    """Mean SSIM (Wang et al. 2004; Gaussian window σ = 1.5, K1 = 0.01, K2 = 0.03, data range 1)
    over the channels, averaged over the mask dilated by the window radius."""
    x = np.clip(pred, 0, 1).astype(np.float64)
    y = np.clip(target, 0, 1).astype(np.float64)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    maps = []
    for c in range(x.shape[2]):
        a, b = x[..., c], y[..., c]
        mu_a, mu_b = gaussian_filter(a, sigma, truncate=3.5), gaussian_filter(b, sigma, truncate=3.5)
        saa = gaussian_filter(a * a, sigma, truncate=3.5) - mu_a ** 2
        sbb = gaussian_filter(b * b, sigma, truncate=3.5) - mu_b ** 2
        sab = gaussian_filter(a * b, sigma, truncate=3.5) - mu_a * mu_b
        maps.append(((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2)))
    m = np.mean(maps, axis=0)
    if mask is not None:
        region = binary_dilation(mask, iterations=5)
        return float(m[region].mean())
    return float(m.mean())


def to_display(linear: np.ndarray) -> np.ndarray:
    """Linear → sRGB-encoded floats in [0, 1] (what perceptual metrics and previews expect)."""
    x = np.clip(linear, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


class Lpips:
    """ST-LPIPS (shift-tolerant AlexNet, `lpips.StLpips`) on sRGB-encoded images, cropped to the
    garment's bounding box plus a margin (the dark stage around it adds only identical pixels).
    `available` is False, with the reason, when the weights are not installed."""

    def __init__(self):
        from .lpips import VARIANT, LpipsWeightsMissing, StLpips

        self.reason = ""
        self.model = None
        self.variant = ""
        try:
            self.model = StLpips.pretrained()
            self.variant = VARIANT
        except (LpipsWeightsMissing, OSError, RuntimeError) as exc:
            self.reason = f"no LPIPS weights: {exc}"

    @property
    def available(self) -> bool:
        return self.model is not None

    def __call__(self, pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None, margin: int = 16) -> float:
        import torch

        if mask is not None and mask.any():
            ys, xs = np.nonzero(mask)
            y0, y1 = max(ys.min() - margin, 0), min(ys.max() + margin + 1, mask.shape[0])
            x0, x1 = max(xs.min() - margin, 0), min(xs.max() + margin + 1, mask.shape[1])
            pred, target = pred[y0:y1, x0:x1], target[y0:y1, x0:x1]

        def t(img):
            return torch.from_numpy(np.ascontiguousarray(to_display(img), dtype=np.float32)).permute(2, 0, 1)[None]

        with torch.no_grad():
            return float(self.model(t(pred), t(target))[0])


def flicker(pred_frames: list, gt_frames: list, mask: np.ndarray) -> tuple[float, float]:
    """Temporal flicker of a sequence: mean |Δpred − Δgt| of consecutive frames over the garment
    (linear units; 0 = the model changes exactly as the real sequence does), and the ratio of
    mean |Δpred| to mean |Δgt| (1 = as much frame-to-frame change as the truth)."""
    if len(pred_frames) < 2:
        return float("nan"), float("nan")
    errs, dp, dg = [], [], []
    for k in range(len(pred_frames) - 1):
        a = np.clip(pred_frames[k + 1], 0, 1) - np.clip(pred_frames[k], 0, 1)
        b = np.clip(gt_frames[k + 1], 0, 1) - np.clip(gt_frames[k], 0, 1)
        errs.append(np.abs(a - b)[mask].mean())
        dp.append(np.abs(a)[mask].mean())
        dg.append(np.abs(b)[mask].mean())
    return float(np.mean(errs)), float(np.mean(dp) / max(np.mean(dg), 1e-12))
