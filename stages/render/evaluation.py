"""Scores of the render stage's renderers against the capture's test shots (test cameras × test
patterns, sRGB-encoded, over the garment mask, pooled MSE): `evaluate_split` renders each shot
with the full field and with the distilled student through the real-time passes of
`realtime.py` (the student's texel shadows shared by every camera) and reports both PSNRs, their
gap, the student against the full field and the milliseconds per image; `score_site` scores the
browser viewer: the page's own WebGL renders in headless Chromium, the Python render of the same
exported textures (`export.render_asset`) and the full field, and measures the page's frame
rate."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..radiance.data import LightTable, pattern_matrix
from ..radiance.metrics import mse, psnr, ssim, to_display
from ..radiance.train import TrainSettings, render_view
from . import export as ex
from .browser import BrowserPage
from .camera_path import StaticCamera
from .realtime import GeometryPass, NeuralPass
from .timeline import pattern_frame


def _pooled(acc: dict) -> dict:
    return {k: -10 * np.log10(max(v[0] / v[1], 1e-12)) for k, v in acc.items()}


def evaluate_split(model, extra: dict, caster, student, capture, cams_doc: dict, index: dict, test_cams: list,
                   device: str, ingest_dir: Path, mask_path: Callable[[str, dict], Path],
                   skip: Callable[[str, str], None]) -> dict:
    """The test split rendered by the full field and by the student, each against the capture;
    `mask_path(camera, ingest entry)` names a view's garment mask, `skip(what, why)` reports the
    PSNRs left out. Returns the `evaluation.json` document."""
    test_patterns = set(capture.manifest.split.test_patterns)
    acc = {"full": [0.0, 0], "student": [0.0, 0], "vs": [0.0, 0]}
    views = []
    timing = {"full": 0.0, "student": 0.0, "images": 0}
    # the student as it renders while the camera moves: baked texels and texel shadows (one
    # pass for every camera: a texel's visibility does not depend on the camera)
    student_geo = GeometryPass(caster, extra["shadow_offset"], extra["bbox_margin"],
                               not extra.get("mesh_guided", True), texture=student.texture, texel_hold_frames=0,
                               mesh_normals=False)
    for cam_id in test_cams:
        entry = index["cameras"][cam_id]
        shots = [sh for sh in entry["shots"] if sh["pattern"] in test_patterns]
        if not shots:
            continue
        cam = cams_doc["cameras"][cam_id]
        arr = np.load(ingest_dir / entry["array"], mmap_mode="r")
        mask = cv2.imread(str(mask_path(cam_id, entry)), cv2.IMREAD_GRAYSCALE) > 127
        geo_pass = GeometryPass(caster, extra["shadow_offset"], extra["bbox_margin"], not extra.get("mesh_guided", True))
        path = StaticCamera(cam)
        passes = {"full": NeuralPass(model, extra, None, device, False, "full"),
                  "student": NeuralPass(model, extra, student, device, False, "student", caster=caster)}
        for sh in shots:
            frame = pattern_frame(capture, sh["pattern"])
            geos = {"full": geo_pass.run(cam, path.pose_key(0), frame),
                    "student": student_geo.run(cam, path.pose_key(0), frame)}
            gt = np.asarray(arr[sh["index"]]).astype(np.float32) / 65535.0
            gt_d = to_display(gt)
            preds = {}
            for name, npass in passes.items():
                t0 = time.perf_counter()
                img, _ = npass.run(geos[name], frame)
                timing[name] += time.perf_counter() - t0
                preds[name] = to_display(img.float().cpu().numpy())
                e = mse(preds[name], gt_d, mask)
                acc[name][0] += e[0]
                acc[name][1] += e[1]
            e = mse(preds["student"], preds["full"], mask)
            acc["vs"][0] += e[0]
            acc["vs"][1] += e[1]
            timing["images"] += 1
            views.append({"camera": cam_id, "pattern": sh["pattern"], "full_psnr": psnr(preds["full"], gt_d, mask),
                          "student_psnr": psnr(preds["student"], gt_d, mask),
                          "student_vs_full_psnr": psnr(preds["student"], preds["full"], mask)})
    out: dict = {"views": views, "notes": "sRGB-encoded renders vs the capture's test shots over the garment mask "
                                          "(ground-truth mask when the capture has one, else ingest's), pooled MSE "
                                          "over every test camera × test pattern; caches reused across patterns"}
    if acc["full"][1]:
        p = _pooled(acc)
        out.update(full_psnr=float(p["full"]), student_psnr=float(p["student"]),
                   student_psnr_gap_db=float(p["full"] - p["student"]), student_vs_full_psnr=float(p["vs"]),
                   full_ms_per_image=1000 * timing["full"] / timing["images"],
                   student_ms_per_image=1000 * timing["student"] / timing["images"])
    else:
        skip("test-split PSNR", "no test camera with a test-pattern shot")
    return out


def score_site(model, extra: dict, caster, capture, cams_doc: dict, index: dict, ingest_dir: Path, site: Path,
               asset: ex.Asset, student_metrics: dict | None, fps_size=(1280, 720), say=print) -> dict:
    """Faithfulness of the viewer site in `site` (its garment read back as `asset`): per test
    camera × test pattern the PSNR of the page's render, of the exported textures' and of the
    full field's against the capture (over the ground truth's garment mask where the capture has
    one, else ingest's), pooled over the views; the student's figure from the render stage's
    `student_metrics` (None: no render output) beside them, and the page's frame rate at
    `fps_size`. Returns the `faithfulness.json` document."""
    ids = [light["id"] for light in asset.lights]
    table = LightTable.from_capture(capture, ids)
    settings = TrainSettings(samples=extra["samples"], mesh_guided=extra["mesh_guided"],
                             uniform_samples=extra["uniform_samples"])
    test_patterns = set(capture.manifest.split.test_patterns)
    gt_dir = capture.manifest.ground_truth
    acc = {k: [0.0, 0] for k in ("page", "asset", "full", "page_vs_asset")}
    views = []
    with BrowserPage(site, 64, 64) as page:
        for cam_id in capture.manifest.split.test_cameras:
            entry = index["cameras"].get(cam_id)
            cam = cams_doc["cameras"].get(cam_id)
            if entry is None or cam is None or not cam.get("registered", True):
                continue
            arr = np.load(ingest_dir / entry["array"], mmap_mode="r")
            gt_mask = capture.root / gt_dir / "views" / cam_id / "mask.png" if gt_dir else None
            mask_path = gt_mask if gt_mask is not None and gt_mask.is_file() else ingest_dir / entry["mask"]
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127
            for sh in entry["shots"]:
                if sh["pattern"] not in test_patterns:
                    continue
                W = pattern_matrix(capture, [sh["pattern"]], ids)[0]
                gt = to_display(np.asarray(arr[sh["index"]]).astype(np.float32) / 65535.0)
                full = to_display(render_view(model, cam, caster, table, W[None], settings, extra["half_width"],
                                              extra["shadow_offset"], extra["bbox_margin"])[0])
                ref = to_display(ex.render_asset(asset, cam, W, extra["shadow_offset"]))
                weights = {lid: W[k].tolist() for k, lid in enumerate(ids) if W[k].max() > 0}
                img = to_display(page.render(cam_id, weights, cam["width"], cam["height"]))
                for key, a, b in (("page", img, gt), ("asset", ref, gt), ("full", full, gt), ("page_vs_asset", img, ref)):
                    e = mse(a, b, mask)
                    acc[key][0] += e[0]
                    acc[key][1] += e[1]
                views.append({"camera": cam_id, "pattern": sh["pattern"], "page_psnr": psnr(img, gt, mask),
                              "page_ssim": ssim(img, gt, mask), "asset_psnr": psnr(ref, gt, mask),
                              "full_psnr": psnr(full, gt, mask)})
                say(f"view: {cam_id} {sh['pattern']}: page {views[-1]['page_psnr']:.2f} dB, textures "
                    f"{views[-1]['asset_psnr']:.2f} dB, full field {views[-1]['full_psnr']:.2f} dB")
        page.resize(*fps_size)
        page.call("window.viewer.setCamera('orbit'); window.viewer.setTime(0)")
        fps = page.frame_rate(5.0)
        errors = page.errors
    out = {"views": views, "fps": fps, "fps_size": list(fps_size), "console_errors": errors,
           "notes": "sRGB renders against the capture's test shots over the garment mask (ground truth's where "
                    "the capture has it, else ingest's), pooled MSE over every test camera × test pattern; "
                    "page: the viewer's three.js renderer in headless Chromium (software WebGL here)"}
    if acc["page"][1]:
        out.update({f"{k}_psnr": float(v) for k, v in _pooled(acc).items()})
        if student_metrics is not None:
            out["student_psnr"] = student_metrics.get("render.student_psnr")
            if out["student_psnr"] is not None:
                out["page_gap_to_student_db"] = float(out["student_psnr"] - out["page_psnr"])
    return out
