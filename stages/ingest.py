"""Stage ingest: decode every shot once into memory-mappable linear arrays, label it, and build
foreground masks.

Outputs (in the stage folder):
- `shots/CAM.npy`: (n_shots, H, W, 3) uint16, linear sRGB primaries, value / 65535 = linear
  (memory-map it with `np.load(path, mmap_mode="r")`; 16-bit like the best input formats);
- `masks/CAM.png`: 8-bit foreground mask (255 = garment): the manifest's; else, on a dark stage,
  estimated from the lit shots; on a lit background (a backdrop, a room) the full frame, since
  the garment cannot be told from what is behind it by brightness;
- `index.json`: per camera its shots in array order with labels (file, pattern, time, encoding,
  saturated fraction, mean garment level), the best-lit shot, the mask's source and the measured
  background (`kind` dark/lit, `level` and `spread` as fractions of the bright level).

Shots are decoded in parallel threads straight to 16-bit linear (a table for 8-bit files) and
written into the memory-mapped arrays, so memory holds a few shots at a time whatever their number.
The background classification, the mask estimate and the luminance summaries are in
`stages.backgrounds`.
"""

from __future__ import annotations

import json
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np

from pydantic import Field

from pipeline.config import option
from pipeline.errors import StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .backgrounds import (ARRAY_SCALE, classify_background, estimate_mask, garment_levels, luminance_u16, mask_iou,
                          summary_image)
from .imaging import ImageDecodeError, decode_image_u16


@dataclass(frozen=True)
class IngestConfig:
    mask_threshold: float = option(0.005)
    """Mask level x bright garment"""
    mask_min_component: float = option(0.02)
    """Mask: min part x largest"""
    mask_max_hole: float = option(0.001)
    """Mask: max hole x image"""
    saturation_level: float = option(0.995)
    """Linear clip level"""
    background: Literal["auto", "dark", "lit"] = option("auto")
    """auto: per camera"""
    dark_background_max: Annotated[float, Field(gt=0.0, lt=1.0)] = option(0.05)
    """auto: dark border max x bright"""
    background_border: Annotated[float, Field(gt=0.0, le=0.25)] = option(0.04)
    """Border band x shorter side"""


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


@dataclass
class _Camera:
    """One camera's ingest in progress: its array, the running per-pixel maximum, its records;
    finished (index entry, mask IoU) as soon as its last shot is in, its buffers then freed."""

    cam: object
    shots: list
    array: np.ndarray | None
    lum_max: np.ndarray | None
    lock: threading.Lock
    records: list
    remaining: int
    entry: dict | None = None
    iou: float | None = None


class Ingest(Stage):
    name = "ingest"
    version = "2"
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
        saturation = int(round(cfg.saturation_level * ARRAY_SCALE))
        jobs: dict[str, _Camera] = {}
        for cam in capture.manifest.cameras:
            shots = capture.shots_for_camera(cam.id)
            if not shots:
                ctx.say(f"camera {cam.id} has no shots; it is left out")
                continue
            array = np.lib.format.open_memmap(ctx.out_dir / f"shots/{cam.id}.npy", mode="w+", dtype=np.uint16,
                                              shape=(len(shots), cam.height, cam.width, 3))
            jobs[cam.id] = _Camera(cam, shots, array, None, threading.Lock(), [None] * len(shots), len(shots))

        def shot_work(job: _Camera, i: int) -> None:
            # Decode, convert, store and summarise one shot; nothing of its size outlives the call.
            shot = job.shots[i]
            image = self._decode(ctx, shot.file, shot.encoding, job.cam)
            job.array[i] = image
            lum = luminance_u16(image)
            saturated = float((image >= saturation).any(axis=2).mean())
            del image
            job.records[i] = {"index": i, "file": shot.file, "pattern": shot.pattern, "time": shot.time,
                              "encoding": shot.encoding, "saturated": round(saturated, 6),
                              "_lum": summary_image(lum)}
            with job.lock:
                if job.lum_max is None:
                    job.lum_max = lum
                else:
                    np.maximum(job.lum_max, lum, out=job.lum_max)
                job.remaining -= 1
                last = job.remaining == 0
            if last:  # the camera's full-resolution buffers go now, not when every camera is in
                job.array.flush()
                job.array = None
                job.entry, job.iou = self._finish_camera(ctx, job, cfg, gt_masks.get(job.cam.id))
                job.lum_max = None

        # Cameras in order, so that only a few are in flight (memory: their per-pixel maxima).
        tasks = [(job, i) for job in jobs.values() for i in range(len(job.shots))]
        # Threads: the decoders, table look-ups and numpy reductions release the GIL.
        with ThreadPoolExecutor(max_workers=max(1, ctx.threads)) as pool:
            futures = [pool.submit(shot_work, job, i) for job, i in tasks]
            for future in ctx.progress(as_completed(futures), total=len(futures), desc="decoding"):
                future.result()

        ious, saturated_max, total = [], 0.0, 0
        backgrounds: dict[str, list[str]] = {}
        for job in jobs.values():
            entry = job.entry
            index["cameras"][job.cam.id] = entry
            total += len(entry["shots"])
            saturated_max = max([saturated_max] + [r["saturated"] for r in entry["shots"]])
            backgrounds.setdefault(entry["background"]["kind"], []).append(job.cam.id)
            if job.iou is not None:
                ious.append(job.iou)
        del jobs
        self._say_backgrounds(ctx, index["cameras"], backgrounds)
        (ctx.out_dir / "index.json").write_text(json.dumps(index, indent=1))
        metrics = {"ingest.shots": total, "ingest.cameras": len(index["cameras"]),
                   "ingest.saturated_frac_max": saturated_max,
                   "ingest.lit_background_cameras": len(backgrounds.get("lit", []))}
        if ious:
            metrics["ingest.mask_iou_mean"] = float(np.mean(ious))
            metrics["ingest.mask_iou_min"] = float(np.min(ious))
        elif gt_masks:
            ctx.skip_substep("mask accuracy", "no camera has an estimated or given mask (lit background)")
        else:
            ctx.skip_substep("mask accuracy", "the capture has no ground-truth masks")
        return StageResult(artifacts={"index": "index.json", "shots": "shots", "masks": "masks"}, metrics=metrics)

    def _finish_camera(self, ctx: StageContext, job: _Camera, cfg: IngestConfig,
                       gt_mask: str | None) -> tuple[dict, float | None]:
        """Background, mask, per-shot garment levels, the best-lit shot and the mask's IoU against
        `gt_mask` (a ground-truth mask file, if any) of one decoded camera."""
        import cv2
        cam, records = job.cam, job.records
        background = classify_background(job.lum_max, cfg)
        if cam.mask:
            mask = self._decode(ctx, cam.mask, "linear", cam).mean(axis=2) > ARRAY_SCALE / 2
            source = "manifest"
        elif background["kind"] == "lit":
            mask = np.ones(job.lum_max.shape, bool)
            source = FULL_FRAME
        else:
            mask = estimate_mask(job.lum_max, cfg)
            source = "estimated from the lit shots"
        cv2.imwrite(str(ctx.out_dir / "masks" / f"{cam.id}.png"), mask.astype(np.uint8) * 255)
        summaries = [r.pop("_lum") for r in records]
        for r, level in zip(records, garment_levels(summaries, mask)):
            r["garment_level"] = level
        best = max(records, key=lambda r: (r["saturated"] < 0.02, ctx.capture.is_training_shot(job.shots[r["index"]]),
                                           r["garment_level"]))
        entry = {"width": cam.width, "height": cam.height, "array": f"shots/{cam.id}.npy",
                 "mask": f"masks/{cam.id}.png", "mask_source": source, "background": background,
                 "best_shot": best["index"], "shots": records}
        iou = None
        if gt_mask is not None and source != FULL_FRAME:
            gt = cv2.imread(str(ctx.input_path(gt_mask)), cv2.IMREAD_GRAYSCALE) > 127
            iou = mask_iou(gt, mask)
        return entry, iou

    @staticmethod
    def _say_backgrounds(ctx: StageContext, cameras: dict, kinds: dict[str, list[str]]) -> None:
        for kind, ids in kinds.items():
            levels = [cameras[c]["background"]["level"] for c in ids]
            spreads = [cameras[c]["background"]["spread"] for c in ids]
            what = "a dark stage" if kind == "dark" else "a lit background"
            if ctx.config.background != "auto":
                what += f" (set: ingest.background = {ctx.config.background})"
            where = f"camera {ids[0]}" if len(ids) == 1 else f"{len(ids)} cameras ({_id_range(ids)})"
            line = (f"{where}: {what} (background at {100 * np.median(levels):.1f} % of the bright level, spread "
                    f"{100 * np.median(spreads):.1f} %)")
            own = [c for c in ids if cameras[c]["mask_source"] == "manifest"]
            if kind == "lit":
                line += ("; garment masks are not estimated on it: sfm uses the full frame, mesh bounds its search "
                         "by the sparse points (give cameras[].mask in capture.yaml for garment masks)")
                if own:
                    line += f"; the manifest's masks are used for {_id_range(own)}"
            ctx.say(line)

    @staticmethod
    def _decode(ctx: StageContext, rel: str, encoding: str, cam) -> np.ndarray:
        try:
            image = decode_image_u16(ctx.input_path(rel), encoding)
        except ImageDecodeError as exc:
            raise StageInputError(f"{rel}: {exc}; re-export or replace the file, or remove it from capture.yaml") from None
        h, w = image.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise StageInputError(f"{rel} is {w}x{h}, but camera {cam.id} is {cam.width}x{cam.height} in "
                                  "capture.yaml; every image of a camera must have its resolution")
        return image


FULL_FRAME = "full frame (lit background: no garment mask estimated)"


def _id_range(ids: list[str]) -> str:
    return ", ".join(ids) if len(ids) <= 4 else f"{ids[0]} ... {ids[-1]}"
