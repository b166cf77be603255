"""Backgrounds and garment masks of ingested shots (a library module, not a stage).

It holds the luminance of the 16-bit linear shot arrays and its reduced per-shot summary; the
classification of a camera's background as a dark stage or a lit background from the border of
its per-pixel brightest shot; the garment mask estimated on a dark stage; the garment level of
each shot under a mask; and a mask's agreement (IoU) with a reference mask. `cfg` is the ingest
stage's `IngestConfig`.
"""

from __future__ import annotations

import numpy as np

ARRAY_SCALE = 65535.0
"""The uint16 value of linear 1.0 in the ingested shot arrays."""
SUMMARY_PIXELS = 16384
"""Pixels of the reduced luminance kept per shot for its garment level (memory stays bounded)."""


def luminance_u16(image: np.ndarray) -> np.ndarray:
    """Linear luminance in [0, 1] (float32) of a uint16 linear RGB image."""
    import cv2
    weights = np.array([[0.2126, 0.7152, 0.0722]], np.float32) / np.float32(ARRAY_SCALE)
    return cv2.transform(image.astype(np.float32), weights)


def summary_image(lum: np.ndarray) -> np.ndarray:
    """The luminance reduced to about SUMMARY_PIXELS pixels (float16) by area averaging."""
    import cv2
    h, w = lum.shape
    s = max(1.0, float(np.sqrt(h * w / SUMMARY_PIXELS)))
    if s <= 1.0:
        return lum.astype(np.float16)
    size = (max(1, int(round(w / s))), max(1, int(round(h / s))))
    return cv2.resize(lum, size, interpolation=cv2.INTER_AREA).astype(np.float16)


def classify_background(lum_max: np.ndarray, cfg) -> dict:
    """Dark stage or lit background, from the image border of the per-pixel brightest shot.

    The level is the border band's median, the spread its 10-90 % range, both as fractions of the
    bright level (99.5th percentile of the whole image). A garment on a dark stage leaves the
    border near black even where it reaches the border in places."""
    h, w = lum_max.shape
    level = float(np.percentile(lum_max, 99.5))
    b = max(1, int(round(cfg.background_border * min(h, w))))
    band = np.concatenate([lum_max[:b].ravel(), lum_max[-b:].ravel(), lum_max[b:-b, :b].ravel(),
                           lum_max[b:-b, -b:].ravel()])
    if level <= 0 or band.size == 0:
        return {"kind": "dark", "level": 0.0, "spread": 0.0}
    p10, p50, p90 = np.percentile(band, [10, 50, 90])
    rel, spread = float(p50 / level), float((p90 - p10) / level)
    if cfg.background == "auto":
        kind = "dark" if rel <= cfg.dark_background_max else "lit"
    else:
        kind = cfg.background
    return {"kind": kind, "level": round(rel, 5), "spread": round(spread, 5)}


def estimate_mask(lum_max: np.ndarray, cfg) -> np.ndarray:
    """Garment = brighter than the dark stage in at least one shot, cleaned up morphologically."""
    import cv2
    level = float(np.percentile(lum_max, 99.5))
    if level <= 0:
        return np.zeros(lum_max.shape, bool)
    dark = lum_max[lum_max <= np.percentile(lum_max, 25)]
    noise_floor = float(np.median(dark) + 10 * 1.4826 * np.median(np.abs(dark - np.median(dark))))
    mask = (lum_max > max(cfg.mask_threshold * level, noise_floor)).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count > 1:
        areas = stats[1:, cv2.CC_STAT_AREA]
        keep = np.zeros(count, bool)
        keep[1:] = areas >= cfg.mask_min_component * areas.max()
        mask = keep[labels].astype(np.uint8)
    # Fill small holes (noise, dark thread) but keep large ones (real gaps in the garment).
    inverse = (1 - mask).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(inverse, connectivity=4)
    if count > 1:
        x, y, w, h, area = (stats[:, k] for k in range(5))
        touches_border = (x == 0) | (y == 0) | (x + w == mask.shape[1]) | (y + h == mask.shape[0])
        fill = (~touches_border) & (area <= cfg.mask_max_hole * mask.size)
        fill[0] = False
        mask = mask | fill[labels]
    return mask.astype(bool)


def garment_levels(summaries: list[np.ndarray], mask: np.ndarray) -> list[float]:
    """The mean luminance under `mask` (reduced to their size) of each shot's summary image (0
    where the mask is empty)."""
    import cv2
    levels, small_mask = [], None
    for summary in summaries:
        lum = summary.astype(np.float32)
        if small_mask is None:
            small_mask = cv2.resize(mask.astype(np.float32), lum.shape[::-1], interpolation=cv2.INTER_AREA) > 0.5
        levels.append(float(lum[small_mask].mean()) if small_mask.any() else 0.0)
    return levels


def mask_iou(reference: np.ndarray, mask: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1 when both are empty)."""
    union = np.logical_or(reference, mask).sum()
    return float(np.logical_and(reference, mask).sum() / union) if union else 1.0
