"""Stage ingest: decode every shot once into memory-mappable linear arrays, label it, and build
foreground masks.

Outputs (in the stage folder):
- `shots/CAM.npy`: (n_shots, H, W, 3) uint16, linear sRGB primaries, value / 65535 = linear
  (memory-map it with `np.load(path, mmap_mode="r")`; 16-bit like the best input formats);
- `masks/CAM.png`: 8-bit foreground mask (255 = garment), the manifest's or estimated;
- `index.json`: per camera its shots in array order with labels (file, pattern, time, encoding,
  saturated fraction, mean garment level) and the best-lit shot.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.config import option
from pipeline.errors import StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .imaging import ImageDecodeError, decode_image, luminance

ARRAY_SCALE = 65535.0


@dataclass(frozen=True)
class IngestConfig:
    mask_threshold: float = option(0.005)
    """Estimated masks: a pixel is garment where its brightest shot exceeds this fraction of the
    bright garment level (99.5th percentile of the per-pixel maximum), and the dark stage's noise
    floor (median + 10 sigma of the darkest quarter of pixels)."""
    mask_min_component: float = option(0.02)
    """Estimated masks: drop connected parts smaller than this fraction of the largest."""
    mask_max_hole: float = option(0.001)
    """Estimated masks: fill holes smaller than this fraction of the image."""
    saturation_level: float = option(0.995)
    """Linear value from which a sample counts as clipped."""


def _ground_truth_masks(capture) -> dict[str, str]:
    gt = capture.manifest.ground_truth
    if not gt:
        return {}
    found = {}
    for cam in capture.manifest.cameras:
        rel = f"{gt}/views/{cam.id}/mask.png"
        if capture.path(rel).is_file():
            found[cam.id] = rel
    return found


class Ingest(Stage):
    name = "ingest"
    version = "1"
    config_class = IngestConfig

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = [s.file for s in m.shots] + [c.mask for c in m.cameras if c.mask]
        files += list(_ground_truth_masks(capture).values())
        part = {"cameras": [{"id": c.id, "width": c.width, "height": c.height, "mask": c.mask} for c in m.cameras],
                "shots": [s.model_dump(mode="json") for s in m.shots]}
        return StageInputs(files=tuple(dict.fromkeys(files)), manifest=part)

    def run(self, ctx: StageContext) -> StageResult:
        capture, cfg = ctx.capture, ctx.config
        (ctx.out_dir / "shots").mkdir()
        (ctx.out_dir / "masks").mkdir()
        index: dict = {"dtype": "uint16", "scale": 1.0 / ARRAY_SCALE, "colour_space": "linear sRGB (Rec. 709)",
                       "cameras": {}}
        gt_masks = _ground_truth_masks(capture)
        ious, saturated_max, total = [], 0.0, 0
        shots_by_camera = {c.id: capture.shots_for_camera(c.id) for c in capture.manifest.cameras}
        n_all = sum(len(v) for v in shots_by_camera.values())
        bar = iter(ctx.progress(range(n_all), total=n_all, desc="decoding"))
        with ThreadPoolExecutor(max_workers=ctx.threads) as pool:
            for cam in capture.manifest.cameras:
                shots = shots_by_camera[cam.id]
                if not shots:
                    ctx.say(f"camera {cam.id} has no shots; it is left out")
                    continue
                array_rel = f"shots/{cam.id}.npy"
                array = np.lib.format.open_memmap(ctx.out_dir / array_rel, mode="w+", dtype=np.uint16,
                                                  shape=(len(shots), cam.height, cam.width, 3))
                lum_max = np.zeros((cam.height, cam.width), np.float32)
                records = []
                decoded = pool.map(lambda s, cam=cam: (s, self._decode(ctx, s.file, s.encoding, cam)), shots)
                for i, (shot, image) in enumerate(decoded):
                    array[i] = np.round(np.clip(image, 0.0, 1.0) * ARRAY_SCALE).astype(np.uint16)
                    lum = luminance(image)
                    np.maximum(lum_max, lum, out=lum_max)
                    saturated = float((image >= cfg.saturation_level).any(axis=2).mean())
                    saturated_max = max(saturated_max, saturated)
                    records.append({"index": i, "file": shot.file, "pattern": shot.pattern, "time": shot.time,
                                    "encoding": shot.encoding, "saturated": round(saturated, 6), "_lum": lum})
                    next(bar, None)
                array.flush()
                del array
                if cam.mask:
                    mask = self._decode(ctx, cam.mask, "linear", cam).mean(axis=2) > 0.5
                    mask_source = "manifest"
                else:
                    mask = estimate_mask(lum_max, cfg)
                    mask_source = "estimated from the lit shots"
                cv2.imwrite(str(ctx.out_dir / "masks" / f"{cam.id}.png"), mask.astype(np.uint8) * 255)
                for r in records:
                    lum = r.pop("_lum")
                    r["garment_level"] = float(lum[mask].mean()) if mask.any() else 0.0
                best = max(records, key=lambda r: (r["saturated"] < 0.02, capture.is_training_shot(shots[r["index"]]),
                                                   r["garment_level"]))
                index["cameras"][cam.id] = {"width": cam.width, "height": cam.height, "array": array_rel,
                                            "mask": f"masks/{cam.id}.png", "mask_source": mask_source,
                                            "best_shot": best["index"], "shots": records}
                total += len(records)
                if cam.id in gt_masks:
                    gt = cv2.imread(str(ctx.input_path(gt_masks[cam.id])), cv2.IMREAD_GRAYSCALE) > 127
                    union = np.logical_or(gt, mask).sum()
                    ious.append(float(np.logical_and(gt, mask).sum() / union) if union else 1.0)
        (ctx.out_dir / "index.json").write_text(json.dumps(index, indent=1))
        metrics = {"ingest.shots": total, "ingest.cameras": len(index["cameras"]),
                   "ingest.saturated_frac_max": saturated_max}
        if ious:
            metrics["ingest.mask_iou_mean"] = float(np.mean(ious))
            metrics["ingest.mask_iou_min"] = float(np.min(ious))
        else:
            ctx.skip_substep("mask accuracy", "the capture has no ground-truth masks")
        return StageResult(artifacts={"index": "index.json", "shots": "shots", "masks": "masks"}, metrics=metrics)

    @staticmethod
    def _decode(ctx: StageContext, rel: str, encoding: str, cam) -> np.ndarray:
        try:
            image = decode_image(ctx.input_path(rel), encoding)
        except ImageDecodeError as exc:
            raise StageInputError(f"{rel}: {exc}; re-export or replace the file, or remove it from capture.yaml") from None
        h, w = image.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise StageInputError(f"{rel} is {w}x{h}, but camera {cam.id} is {cam.width}x{cam.height} in "
                                  "capture.yaml; every image of a camera must have its resolution")
        return image


def estimate_mask(lum_max: np.ndarray, cfg: IngestConfig) -> np.ndarray:
    """Garment = brighter than the dark stage in at least one shot, cleaned up morphologically."""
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
    inverse = 1 - mask
    count, labels, stats, _ = cv2.connectedComponentsWithStats(inverse, connectivity=4)
    limit = cfg.mask_max_hole * mask.size
    for label in range(1, count):
        x, y, w, h, area = stats[label]
        touches_border = x == 0 or y == 0 or x + w == mask.shape[1] or y + h == mask.shape[0]
        if not touches_border and area <= limit:
            mask[labels == label] = 1
    return mask.astype(bool)
