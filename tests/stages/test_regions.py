"""Material regions from swatches and OLAT colour (stages/radiance/regions.py), on hand-made views."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.imaging import srgb_to_linear
from stages.radiance import regions as rg


def test_pixel_features_by_hand():
    f = rg.pixel_features(np.array([[0.5, 0.5, 0.5], [0.6, 0.3, 0.1]]), eps=0.0)
    assert np.allclose(f[0], [math.log(1 / 3)] * 3 + [math.log(0.5)])
    assert np.allclose(f[1], [math.log(0.6), math.log(0.3), math.log(0.1), math.log(1 / 3)])


def _swatch(colours, rng, size=48):
    """An 8-bit sRGB swatch of blotches of the given sRGB colours (a print), with a little noise."""
    img = np.zeros((size, size, 3))
    pick = (rng.random((size // 8, size // 8)) * len(colours)).astype(int).repeat(8, 0).repeat(8, 1)
    for j, c in enumerate(colours):
        img[pick == j] = c
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def _panels(h=60, w=90):
    """Three vertical panels (materials 0, 1, 2) inside a mask with a border."""
    truth = np.full((h, w), -1)
    truth[5:-5, 5:30], truth[5:-5, 30:60], truth[5:-5, 60:-5] = 0, 1, 2
    return truth


def test_swatches_name_the_regions_through_shading_and_exposure():
    rng = np.random.default_rng(0)
    green = np.array([0.05, 0.45, 0.08])  # linear; materials 1 and 2: the same green, 4x apart in brightness
    srgb = [tuple(255 * (1.055 * c ** (1 / 2.4) - 0.055)) for c in (green, green / 4)]
    cols = [[(200, 40, 40), (40, 40, 200)], [srgb[0]], [srgb[1]]]  # a two-tone print; the two greens
    sw = [_swatch(c, rng) for c in cols]
    truth = _panels()
    mask = truth >= 0
    img = np.zeros(truth.shape + (3,))
    for k in range(3):
        pix = srgb_to_linear(sw[k] / 255.0).reshape(-1, 3)
        img[truth == k] = pix[rng.integers(len(pix), size=int((truth == k).sum()))]
    shading = 0.3 * (0.7 + 0.6 * rng.random(truth.shape))[..., None]  # exposure 0.3, shading ×0.7-1.3
    r = rg.label_views({"v": (img * shading, mask)}, sw, radius=2)
    assert r.source == "swatches"
    assert r.offset == pytest.approx(math.log(0.3), abs=0.15)
    hit, total = rg.agreement(r.labels["v"], truth + 1, np.array([1, 2, 3]))
    assert total == mask.sum() and hit / total > 0.98
    assert np.all(r.labels["v"][~mask] == -1) and np.all(r.confidence["v"][~mask] == 0)


def test_smoothing_outvotes_a_lone_pixel():
    mask = np.ones((9, 9), bool)
    p = np.tile([0.9, 0.1], (81, 1))
    p[40] = [0.0, 1.0]  # the centre pixel alone says material 1
    out = rg.smooth_in_mask(p, mask, 1)
    assert out.argmax(1)[40] == 0 and out[40, 1] == pytest.approx((1.0 + 8 * 0.1) / 9)
    assert np.array_equal(rg.smooth_in_mask(p, mask, 0), p)


def test_without_every_swatch_the_regions_are_clusters():
    truth = _panels()
    mask = truth >= 0
    img = np.zeros(truth.shape + (3,))
    for k, c in enumerate([(0.6, 0.1, 0.1), (0.1, 0.6, 0.1), (0.1, 0.1, 0.6)]):
        img[truth == k] = c
    r = rg.label_views({"v": (img, mask)}, [None, None, None])
    assert r.source == "clusters"
    lab = r.labels["v"]
    # three clusters, each one panel (in k-means' order)
    assert len({int(lab[truth == k][0]) for k in range(3)}) == 3
    assert all(np.all(lab[truth == k] == lab[truth == k][0]) for k in range(3))
