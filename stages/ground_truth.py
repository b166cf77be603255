"""Ground truth: which reference files a stage reads (they enter its cache key), and the error
measures of poses and intrinsics against it."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from pipeline.manifest import Capture


def ground_truth_files(capture: Capture, names: Iterable[str] = (), view_names: Iterable[str] = (),
                       cameras: Iterable[str] | None = None) -> list[str]:
    """Capture-relative paths of the ground-truth files that exist: `names` in the ground-truth
    folder and `view_names` under `views/CAM/` for each of `cameras` (default: all); empty when
    the capture has no ground truth."""
    folder = capture.manifest.ground_truth
    if not folder:
        return []
    rels = [f"{folder}/{name}" for name in names]
    view_names = list(view_names)
    for cam in (cameras if cameras is not None else [c.id for c in capture.manifest.cameras]):
        rels += [f"{folder}/views/{cam}/{name}" for name in view_names]
    return [rel for rel in rels if capture.path(rel).is_file()]


def align_to_ground_truth(cameras: dict, gt_cameras: dict, ids: Iterable[str] | None = None, min_cameras: int = 3):
    """The Sim3 (s, R, t), X_gt ≈ s·R·X + t, that maps the reconstructed camera centres onto the
    true ones, over `ids` (default: every registered camera) that the ground truth also has.
    Returns ((s, R, t) or None when fewer than `min_cameras` are shared, the ids used)."""
    from .geometry import umeyama

    if ids is None:
        ids = [k for k, c in cameras.items() if c.get("registered", True)]
    common = [k for k in ids if k in gt_cameras]
    if len(common) < min_cameras:
        return None, common
    return umeyama(np.array([cameras[k]["center"] for k in common]),
                   np.array([gt_cameras[k]["center"] for k in common])), common


def pose_errors(cameras: dict, gt_cameras: dict, diagonal: float | None = None,
                stage_frame: bool = False) -> tuple[dict, list[str]]:
    """Pose accuracy against the ground truth (the `sfm.*_err_*` metrics of DESIGN.md): each
    registered camera's rotation error (degrees) and centre error (fraction of `diagonal`, default
    the reference rig's extent) after the similarity onto the true centres; with `stage_frame`,
    also the errors without alignment and the scale error. ({} when fewer than 3 cameras are
    shared, the ids used)."""
    from .geometry import rotation_angle_deg

    sim3, ids = align_to_ground_truth(cameras, gt_cameras)
    if sim3 is None:
        return {}, ids
    s, Ra, ta = sim3
    est_c = np.array([cameras[k]["center"] for k in ids])
    gt_c = np.array([gt_cameras[k]["center"] for k in ids])
    rot_err = [rotation_angle_deg(np.array(cameras[k]["R"]) @ Ra.T @ np.array(gt_cameras[k]["R"]).T) for k in ids]
    aligned = (s * (Ra @ est_c.T)).T + ta
    norm = diagonal or float(np.linalg.norm(gt_c.max(axis=0) - gt_c.min(axis=0)))
    centre_err = np.linalg.norm(aligned - gt_c, axis=1) / norm
    out = {"sfm.rot_err_deg_median": float(np.median(rot_err)), "sfm.rot_err_deg_max": float(np.max(rot_err)),
           "sfm.center_err_rel_median": float(np.median(centre_err)),
           "sfm.center_err_rel_max": float(np.max(centre_err))}
    if stage_frame:  # the synthetic world frame is the stage frame: no alignment
        raw = np.linalg.norm(est_c - gt_c, axis=1) / norm
        raw_rot = [rotation_angle_deg(np.array(cameras[k]["R"]) @ np.array(gt_cameras[k]["R"]).T) for k in ids]
        out.update({"sfm.stage_center_err_rel_median": float(np.median(raw)),
                    "sfm.stage_rot_err_deg_median": float(np.median(raw_rot)),
                    "sfm.stage_scale_err": float(abs(1.0 / s - 1.0))})
    return out, ids


def intrinsics_errors(cam: dict, gt: dict) -> dict:
    """Errors of a calibrated camera against ground truth: focal (relative), principal point and the
    lens model (largest displacement difference over the image, pixels)."""
    import cv2
    focal = max(abs(cam["fx"] - gt["fx"]) / gt["fx"], abs(cam["fy"] - gt["fy"]) / gt["fy"])
    centre = math.hypot(cam["cx"] - gt["cx"], cam["cy"] - gt["cy"])
    dist_err = None
    gd = list(gt.get("distortion") or [])
    if len(gd) in (0, 4, 5, 8):
        w, h = cam["width"], cam["height"]
        xs, ys = np.meshgrid(np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13))
        pixels = np.stack([xs.ravel(), ys.ravel()], axis=1)
        K_gt = np.array([[gt["fx"], 0, gt["cx"]], [0, gt["fy"], gt["cy"]], [0, 0, 1]], np.float64)
        K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], np.float64)
        rays = cv2.undistortPoints(pixels.reshape(-1, 1, 2), K_gt, np.array(gd, np.float64) if gd else None,
                                   criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12))
        rays = np.c_[rays.reshape(-1, 2), np.ones(len(pixels))]
        proj, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.array(cam["distortion"], np.float64))
        dist_err = _finite_or_none(float(np.max(np.linalg.norm(proj.reshape(-1, 2) - pixels, axis=1))))
    return {"focal_rel_err": _finite_or_none(focal), "principal_point_err_px": _finite_or_none(centre), "distortion_err_px": dist_err}


def _finite_or_none(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


# ---------------------------------------------------------------------------------------------
# Reference layout: what a real benchmark brings (docs/ground-truth.md)

REFERENCE_FILE = "reference.yaml"
NORMAL_FILES = ("normal.npy", "normal.png", "normal.mat")
"""Per-view normal maps, first found wins: float (H, W, 3) .npy; 16-bit RGB PNG with n = 2 v / 65535 − 1;
MATLAB .mat holding an (H, W, 3) array."""


def reference(capture: Capture) -> dict:
    """The ground truth's `reference.yaml` with defaults filled in: `normals.frame` (`world`: the
    stage frame, or `camera`: each view's camera axes), `normals.axes` (`opencv`: x right, y down,
    z forward, or `opengl`: x right, y up, z towards the viewer) and `normals.mat_key`."""
    import yaml

    out = {"normals": {"frame": "world", "axes": "opencv", "mat_key": None}, "published": {}}
    folder = capture.manifest.ground_truth
    path = capture.path(f"{folder}/{REFERENCE_FILE}") if folder else None
    if path is not None and path.is_file():
        from pipeline.errors import ManifestError

        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ManifestError(str(path), "", f"invalid YAML ({exc})", "fix the syntax") from None
        normals = data.get("normals") or {}
        for key, allowed in (("frame", ("world", "camera")), ("axes", ("opencv", "opengl"))):
            if key in normals and normals[key] not in allowed:
                raise ManifestError(str(path), f"normals.{key}", f"unknown value {normals[key]!r}",
                                    f"use one of {', '.join(allowed)}")
        out["normals"].update({k: v for k, v in normals.items() if k in out["normals"]})
        out["published"] = data.get("published") or {}
        out["source"] = data.get("source")
    return out


def normal_file(capture: Capture, camera: str) -> str | None:
    """Capture-relative path of a view's ground-truth normal map, or None."""
    found = ground_truth_files(capture, (), NORMAL_FILES, [camera])
    return found[0] if found else None


def read_normals(path, axes: str = "opencv", mat_key: str | None = None) -> np.ndarray:
    """A ground-truth normal map as float64 (H, W, 3) unit vectors in OpenCV axes; zeros where the
    map holds no normal (norm below 0.5, or non-finite)."""
    from pathlib import Path

    path = Path(path)
    if path.suffix == ".npy":
        n = np.load(path).astype(np.float64)
    elif path.suffix == ".png":
        import cv2

        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 3:
            raise ValueError(f"{path}: not an RGB PNG")
        scale = 65535.0 if raw.dtype == np.uint16 else 255.0
        n = raw[..., 2::-1].astype(np.float64) / scale * 2.0 - 1.0
        n[raw[..., :3].max(axis=2) == 0] = 0.0
    elif path.suffix == ".mat":
        from scipy.io import loadmat

        data = {k: v for k, v in loadmat(path).items() if not k.startswith("__")}
        key = mat_key or (next(iter(data)) if len(data) == 1 else None)
        if key not in data:
            raise ValueError(f"{path}: name the normal array with normals.mat_key in {REFERENCE_FILE} "
                             f"(it holds {', '.join(data) or 'nothing'})")
        n = np.asarray(data[key], np.float64)
    else:
        raise ValueError(f"{path}: unknown normal-map format (use {', '.join(NORMAL_FILES)})")
    if n.ndim != 3 or n.shape[2] != 3:
        raise ValueError(f"{path}: expected an (H, W, 3) normal map, got shape {n.shape}")
    n = np.nan_to_num(n, nan=0.0, posinf=0.0, neginf=0.0)
    if axes == "opengl":
        n = n * np.array([1.0, -1.0, -1.0])
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    return np.where(norm > 0.5, n / np.maximum(norm, 1e-12), 0.0)


def material_kinds(capture: Capture, declared) -> dict[int, str]:
    """Material id of `views/CAM/material.png` → fabric kind, from the ground truth's scene.json."""
    import json

    rel = f"{capture.manifest.ground_truth}/scene.json"
    if rel not in declared:
        return {}
    scene = json.loads(capture.path(rel).read_text())
    return {int(k): v.get("kind", v.get("name", k)) for k, v in scene.get("materials", {}).items()}


def normal_references(capture: Capture, declared, cameras: dict, frame_kind: str):
    """Per posed view with a ground-truth normal map: {"normal" (OpenCV axes), "mask", "material"
    (or None), "to_gt"}, where `to_gt` rotates our world normals into the ground truth's frame:
    the camera's rotation when the reference gives camera-frame normals; else the Sim3 rotation of
    our camera centres onto the ground truth's cameras (3+ cameras), or the identity when our poses
    are in the stage frame and there is nothing to align with. Returns (views, "") or (None, why).
    Only files in `declared` are read (a stage's declared inputs)."""
    import json

    import cv2

    gt_dir = capture.manifest.ground_truth
    if not gt_dir:
        return None, "the capture has no ground truth"
    ref = reference(capture)["normals"]
    registered = [k for k, c in cameras.items() if c.get("registered")]
    if ref["frame"] == "camera":
        to_gt = {k: np.asarray(cameras[k]["R"], float) for k in registered}
    elif f"{gt_dir}/cameras.json" in declared and len(registered) >= 3:
        gt_cams = json.loads(capture.path(f"{gt_dir}/cameras.json").read_text())
        sim3, ids = align_to_ground_truth(cameras, gt_cams)
        if sim3 is None:
            return None, f"only {len(ids)} cameras registered (3 needed to align)"
        to_gt = {k: sim3[1] for k in ids}
    elif frame_kind == "stage":
        to_gt = {k: np.eye(3) for k in registered}
    else:
        return None, "fewer than 3 cameras and no stage frame to compare world normals in"
    views = {}
    for cam_id, R in to_gt.items():
        rel = normal_file(capture, cam_id)
        if rel is None or rel not in declared:
            continue
        normal = read_normals(capture.path(rel), ref["axes"], ref["mat_key"])
        mask = np.linalg.norm(normal, axis=2) > 0.5
        mask_rel = f"{gt_dir}/views/{cam_id}/mask.png"
        if mask_rel in declared:
            gt_mask = cv2.imread(str(capture.path(mask_rel)), cv2.IMREAD_GRAYSCALE)
            if gt_mask is not None and gt_mask.shape == mask.shape:
                mask &= gt_mask > 127
        mat_rel = f"{gt_dir}/views/{cam_id}/material.png"
        material = cv2.imread(str(capture.path(mat_rel)), cv2.IMREAD_GRAYSCALE) if mat_rel in declared else None
        views[cam_id] = {"normal": normal, "mask": mask, "material": material, "to_gt": R}
    if not views:
        return None, "the ground truth has no normal maps for the posed cameras"
    return views, ""
