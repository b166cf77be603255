"""Material regions from the capture: which manifest material each garment pixel shows.

A pixel's colour is the sum of its one-light-at-a-time (OLAT) shots, in linear light; its features
are the log-chromaticity (3 values: log of each channel over the channel sum) and the log
brightness (log of the channel mean). Each manifest material's swatch photo (sRGB, decoded to
linear light) is summarised by the same features as a mixture of three clusters (k-means, with the
clusters' weights and per-feature spreads), so a two-tone print or sequins on a base are two
clusters of one material. A pixel's posterior over the materials is its likelihood under each
mixture. The first pass uses the chromaticity only; the brightness offset between the capture and
the swatches (exposure, light power and distance) is then the median over the pixels that pass is
sure of (posterior > 0.9), and the second pass adds the brightness with a spread of at least
`BRIGHTNESS_SPREAD` (shading varies across the garment). Posteriors are averaged over a
(2r+1)² window inside the garment mask (materials come in panels) before the label is taken.

Without a swatch for every material the regions come from k-means over the pixels' features
(one cluster per material, in the order k-means gives, so the names do not follow the fabrics).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..imaging import srgb_to_linear

BRIGHTNESS_SPREAD = 0.5
"""Least spread of the log brightness within one material's cluster (shading, ≈ ×1.6)."""
MIN_SPREAD = 0.03
"""Least spread of a cluster's log-chromaticity (a flat swatch has none)."""
CLUSTERS = 3


def pixel_features(rgb: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """(N, 3) linear RGB → (N, 4): log(c / Σc) per channel, then log(mean c)."""
    x = np.asarray(rgb, np.float32) + np.float32(eps)
    return np.concatenate([np.log(x / x.sum(-1, keepdims=True)), np.log(x.mean(-1, keepdims=True))], -1)


def _kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 30) -> np.ndarray:
    """Seeded k-means++ labels of the rows of `x` (k clipped to the distinct rows)."""
    rng = np.random.default_rng(seed)
    uniq = np.unique(x, axis=0)
    k = max(1, min(k, len(uniq)))
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d = np.min(((x[:, None, :] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        if d.sum() <= 0:
            break
        centres.append(x[rng.choice(len(x), p=d / d.sum())])
    c = np.array(centres)
    for _ in range(iters):
        lab = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        new = np.array([x[lab == j].mean(0) if np.any(lab == j) else c[j] for j in range(len(c))])
        if np.allclose(new, c):
            break
        c = new
    return np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)


@dataclass
class Mixture:
    """One material's swatch as clusters in feature space."""

    centres: np.ndarray  # (C, 4)
    weights: np.ndarray  # (C,)
    spreads: np.ndarray  # (C, 4)

    @classmethod
    def fit(cls, features: np.ndarray, clusters: int = CLUSTERS, seed: int = 0) -> "Mixture":
        f = features[np.isfinite(features).all(1)]
        if len(f) > 4096:
            f = f[np.random.default_rng(seed).choice(len(f), 4096, replace=False)]
        lab = _kmeans(f, clusters, seed)
        ids = np.unique(lab)
        centres = np.array([f[lab == j].mean(0) for j in ids])
        spreads = np.array([f[lab == j].std(0) if np.sum(lab == j) > 1 else np.zeros(4) for j in ids])
        weights = np.array([np.mean(lab == j) for j in ids])
        return cls(centres, weights, np.maximum(spreads, MIN_SPREAD))

    def log_likelihood(self, f: np.ndarray, brightness_weight: float, offset: float) -> np.ndarray:
        """(N,) log-density of features `f` (brightness shifted by −offset), the brightness term
        scaled by `brightness_weight` (0: chromaticity only)."""
        sd = self.spreads.copy()
        sd[:, 3] = np.maximum(sd[:, 3], BRIGHTNESS_SPREAD)
        terms = []
        for c, w, s in zip(self.centres, self.weights, sd):
            d = brightness_weight * (f[:, 3] - (offset + c[3])) ** 2 / (2 * s[3] ** 2)
            for j in range(3):  # column by column: numpy reduces a short last axis slowly
                d += (f[:, j] - c[j]) ** 2 / (2 * s[j] ** 2)
            log_norm = np.log(s[:3]).sum() + brightness_weight * np.log(s[3])
            terms.append(np.log(w) - log_norm - d)
        top = np.maximum.reduce(terms)
        return top + np.log(sum(np.exp(t - top) for t in terms))


def posteriors(features: np.ndarray, mixtures: list[Mixture], brightness_weight: float = 0.0,
               offset: float = 0.0) -> np.ndarray:
    """(N, K) posterior of each material (equal priors)."""
    ll = [m.log_likelihood(features, brightness_weight, offset) for m in mixtures]
    top = np.maximum.reduce(ll)
    p = [np.exp(np.maximum(x - top, -60.0)) for x in ll]
    total = sum(p)
    return np.stack([x / total for x in p], 1)


def smooth_in_mask(values: np.ndarray, mask: np.ndarray, radius: int) -> np.ndarray:
    """(N, K) values of the mask's pixels averaged over the (2r+1)² window's mask pixels."""
    import cv2

    if radius <= 0:
        return values
    img = np.zeros(mask.shape + (values.shape[1],), np.float32)
    img[mask] = values
    k = (2 * radius + 1, 2 * radius + 1)
    num = np.stack([cv2.blur(img[..., j], k, borderType=cv2.BORDER_CONSTANT) for j in range(values.shape[1])], -1)
    den = cv2.blur(mask.astype(np.float32), k, borderType=cv2.BORDER_CONSTANT)
    return num[mask] / np.maximum(den[mask], 1e-6)[:, None]


@dataclass
class Regions:
    """Per view: the material index of each pixel (−1 outside the mask) and its confidence."""

    labels: dict  # view id → (H, W) int16
    confidence: dict  # view id → (H, W) float32 in [0, 1]
    source: str  # "swatches" or "clusters"
    offset: float  # log-brightness offset of the capture over the swatches (swatches only)


def label_views(views: dict, swatches: list, radius: int = 2, brightness_weight: float = 1.0,
                seed: int = 0) -> Regions:
    """Material regions of `views` ({id: (linear RGB image (H, W, 3), garment mask (H, W) bool)})
    for the materials whose swatch images (8-bit sRGB RGB arrays, or None) are `swatches`."""
    feats = {v: pixel_features(img[mask]) for v, (img, mask) in views.items()}
    k = len(swatches)
    if k and all(s is not None for s in swatches):
        mixtures = [Mixture.fit(pixel_features(srgb_to_linear(np.asarray(s) / 255.0).reshape(-1, 3)), seed=seed) for s in swatches]
        first = {v: smooth_in_mask(posteriors(f, mixtures), views[v][1], radius) for v, f in feats.items()}
        centre_b = np.array([np.average(m.centres[:, 3], weights=m.weights) for m in mixtures])
        diffs = [feats[v][:, 3][p.max(1) > 0.9] - centre_b[p.argmax(1)[p.max(1) > 0.9]] for v, p in first.items()]
        diffs = np.concatenate(diffs) if diffs else np.zeros(0)
        if len(diffs) == 0:
            post, offset = first, 0.0
        else:
            offset = float(np.median(diffs))
            post = {v: smooth_in_mask(posteriors(f, mixtures, brightness_weight, offset), views[v][1], radius)
                    for v, f in feats.items()}
        source = "swatches"
    else:
        allf = np.concatenate(list(feats.values())) if feats else np.zeros((0, 4))
        mu, sd = allf.mean(0), allf.std(0) + 1e-6
        rng = np.random.default_rng(seed)
        sub = allf[rng.choice(len(allf), min(len(allf), 20000), replace=False)] if len(allf) else allf
        z = (sub - mu) / sd
        lab = _kmeans(z, max(k, 1), seed)
        centres = np.array([z[lab == j].mean(0) for j in np.unique(lab)])
        post = {}
        for v, f in feats.items():
            d = (((f - mu) / sd)[:, None, :] - centres[None]) ** 2
            p = np.zeros((len(f), max(k, 1)))
            p[np.arange(len(f)), d.sum(-1).argmin(1)] = 1.0
            post[v] = smooth_in_mask(p, views[v][1], radius)
        offset, source = 0.0, "clusters"
    labels, conf = {}, {}
    for v, (img, mask) in views.items():
        lab = np.full(mask.shape, -1, np.int16)
        c = np.zeros(mask.shape, np.float32)
        lab[mask] = post[v].argmax(1)
        c[mask] = post[v].max(1)
        labels[v], conf[v] = lab, c
    return Regions(labels, conf, source, offset)


def agreement(labels: np.ndarray, truth: np.ndarray, lut: np.ndarray) -> tuple[int, int]:
    """(pixels where `lut[labels]` equals `truth`, pixels with a label and a true id > 0)."""
    sel = (labels >= 0) & (truth > 0)
    return int(np.sum(lut[labels[sel]] == truth[sel])), int(sel.sum())


def view_colour(shots: np.ndarray, entries: list, patterns: set, keep=lambda shot: True) -> np.ndarray | None:
    """(H, W, 3) linear sum of a camera's shots (ingest's uint16 array and its shot entries)
    under `patterns` for which `keep(entry)`, or None without any."""
    idx = [e["index"] for e in entries if e["pattern"] in patterns and keep(e)]
    if not idx:
        return None
    total = np.zeros(shots.shape[1:], np.float32)
    for i in idx:
        total += np.asarray(shots[i], np.float32)
    return total / 65535.0


def ray_labels(regions: Regions, cams: list, ray_cam: np.ndarray, ray_pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (camera index into `cams`, flat pixel index): (material index, −1 unknown; confidence)."""
    labels = np.full(len(ray_cam), -1, np.int64)
    conf = np.zeros(len(ray_cam), np.float32)
    for ci, cam in enumerate(cams):
        if cam not in regions.labels:
            continue
        sel = ray_cam == ci
        labels[sel] = regions.labels[cam].reshape(-1)[ray_pix[sel]]
        conf[sel] = regions.confidence[cam].reshape(-1)[ray_pix[sel]]
    return labels, conf
