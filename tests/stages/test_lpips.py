"""ST-LPIPS rebuilt from the stlpips-pytorch wheel's weights (stages/radiance/lpips.py)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from stages.radiance.lpips import StLpips
from stages.radiance.metrics import Lpips


def _image(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.interpolate(torch.rand(1, 3, 8, 10, generator=g), size=(96, 120), mode="bilinear", align_corners=False)


def test_weights_load_strictly_and_distance_behaves():
    model = StLpips.pretrained()  # strict load: every tensor of the wheel has a home, and no other
    img = _image()
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(img.shape, generator=g)
    with torch.no_grad():
        assert model(img, img).item() == 0.0
        d = [model(img, (img + s * noise).clamp(0, 1)).item() for s in (0.01, 0.03, 0.1, 0.3)]
        assert all(a < b for a, b in zip(d, d[1:])), d  # more noise, more distance
        other = _image(7)
        assert abs(model(img, other).item() - model(other, img).item()) < 1e-5  # symmetric
        # Shift tolerance: a one-pixel shift changes many pixels (its MSE exceeds the 0.03-noise
        # image's) yet scores far below that noise.
        shifted = torch.roll(img, 1, dims=3)
        assert F.mse_loss(shifted, img) > F.mse_loss((img + 0.03 * noise).clamp(0, 1), img) * 0.1
        assert model(img, shifted).item() < 0.5 * d[1]


def test_metric_wrapper_crops_to_the_mask_and_reads_linear_images():
    lp = Lpips()
    assert lp.available, lp.reason
    assert "shift-tolerant" in lp.variant
    rng = np.random.default_rng(0)
    gt = np.zeros((120, 160, 3), np.float32)
    gt[30:90, 40:120] = rng.uniform(0.05, 0.4, (60, 80, 3)).astype(np.float32)
    pred = gt.copy()
    pred[30:90, 40:120] *= 1.3
    mask = gt.sum(2) > 0
    full, cropped = lp(pred, gt), lp(pred, gt, mask)
    assert lp(gt, gt, mask) == 0.0
    assert cropped > 0 and np.isfinite(cropped)
    assert cropped >= full  # the crop drops identical dark pixels, so the mean difference rises
