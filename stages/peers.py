"""Plain library baselines ("peers") that `pipeline bench` runs beside our stages: what a user
would otherwise run by hand on the same photos or detections, scored with the same metrics.

- sfm: pycolmap with its defaults (full-resolution SIFT, exhaustive matching, incremental mapping,
  self-calibration of one SIMPLE_RADIAL camera per image size), on each camera's best-lit photo;
- calibrate: OpenCV's plain `calibrateCamera` (k1, k2, p1, p2, k3) per camera on the board
  corners the calibrate stage detected, every photo with 6 or more corners, no rejection.

Each function takes a `pipeline.stage.PeerInputs` and returns the metrics it can score (the
stage's names) and `seconds`: the wall time of the library work alone (preparing its input files
is not counted).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .ground_truth import intrinsics_errors, pose_errors
from .imaging import to_display_u8

PHOTO_SUFFIXES = (".jpg", ".jpeg")
"""Shot files a user would hand to COLMAP as they are; other files (16-bit linear PNG, EXR, RAW)
are given as the 8-bit display image of the ingested shot."""


def _ground_truth(inp, name: str) -> dict | None:
    folder = inp.capture.manifest.ground_truth
    path = inp.capture.path(f"{folder}/{name}") if folder else None
    return json.loads(path.read_text()) if path is not None and path.is_file() else None


def _best_photos(inp, folder: Path) -> list[str]:
    """One image per camera, named CAM.EXT: its best-lit shot (the one the sfm stage uses)."""
    import cv2

    ingest = inp.upstream["ingest"]
    index = json.loads(ingest.artifact("index").read_text())
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for cam_id, entry in index["cameras"].items():
        record = next(r for r in entry["shots"] if r["index"] == entry["best_shot"])
        source = inp.capture.path(record["file"])
        if source.suffix.lower() in PHOTO_SUFFIXES:
            name = f"{cam_id}{source.suffix.lower()}"
            (folder / name).symlink_to(source.resolve())
        else:
            shots = np.load(ingest.dir / entry["array"], mmap_mode="r")
            rgb = np.asarray(shots[entry["best_shot"]]).astype(np.float32) / 65535.0
            name = f"{cam_id}.png"
            cv2.imwrite(str(folder / name), cv2.cvtColor(to_display_u8(rgb), cv2.COLOR_RGB2BGR))
        names.append(name)
    return names


def sfm_colmap_defaults(inp) -> dict:
    """Poses from pycolmap's defaults on the same photos; the largest model is scored."""
    import pycolmap

    images = inp.scratch / "images"
    names = _best_photos(inp, images)
    database = inp.scratch / "database.db"
    started = time.perf_counter()
    pycolmap.extract_features(database, images, image_names=names, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(database, images, inp.scratch / "sparse")
    seconds = time.perf_counter() - started
    metrics: dict = {"seconds": seconds, "sfm.images": len(names), "sfm.registered": 0}
    if not models:
        return metrics
    model = max(models.values(), key=lambda m: m.num_reg_images())
    cameras = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        pose = image.cam_from_world()
        R, t = np.array(pose.rotation.matrix()), np.array(pose.translation)
        cameras[image.name.rsplit(".", 1)[0]] = {"R": R, "t": t, "center": -R.T @ t, "registered": True}
    metrics.update({"sfm.registered": len(cameras), "sfm.points3d": model.num_points3D(),
                    "sfm.reproj_err_px": float(model.compute_mean_reprojection_error())})
    gt = _ground_truth(inp, "cameras.json")
    if gt is not None:
        scene = _ground_truth(inp, "scene.json") or {}
        errors, _ = pose_errors(cameras, gt, scene.get("bbox_diagonal"))
        metrics.update(errors)
    return metrics


def calibrate_opencv(inp) -> dict:
    """Intrinsics from `cv2.calibrateCamera` with its default model on every detected board photo
    (6+ corners) of each camera; scored like the stage (worst camera)."""
    import cv2

    detections = json.loads(inp.own.artifact("detections").read_text())
    intrinsics = json.loads(inp.own.artifact("intrinsics").read_text())["cameras"]
    by_camera: dict[str, list[dict]] = {}
    for shot in detections["shots"]:
        if len(shot.get("image_points", [])) >= 6:
            by_camera.setdefault(shot["camera"], []).append(shot)
    gt = _ground_truth(inp, "cameras.json") or {}
    seconds, focal, centre, rms = 0.0, [], [], []
    for cam_id, shots in by_camera.items():
        if len(shots) < 2 or cam_id not in intrinsics:
            continue
        size = (intrinsics[cam_id]["width"], intrinsics[cam_id]["height"])
        obj = [np.asarray(s["object_points"], np.float32).reshape(-1, 1, 3) for s in shots]
        img = [np.asarray(s["image_points"], np.float32).reshape(-1, 1, 2) for s in shots]
        started = time.perf_counter()
        err, K, D, _, _ = cv2.calibrateCamera(obj, img, size, None, None)
        seconds += time.perf_counter() - started
        rms.append(float(err))
        if cam_id in gt:
            cam = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": size[0], "height": size[1],
                   "distortion": [float(d) for d in np.ravel(D)[:5]]}
            errors = intrinsics_errors(cam, gt[cam_id])
            focal.append(errors["focal_rel_err"])
            centre.append(errors["principal_point_err_px"])
    metrics: dict = {"seconds": seconds, "calibrate.cameras": len(rms),
                     "calibrate.reproj_rms_px": max(rms) if rms else None}
    if focal and None not in focal:
        metrics["calibrate.focal_rel_err"] = max(focal)
        metrics["calibrate.principal_point_err_px"] = max(centre)
    return metrics
