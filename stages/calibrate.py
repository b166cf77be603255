"""calibrate: camera intrinsics and lens distortion from ChArUco board photos (OpenCV contrib).

Per camera, or per shared-lens group (`intrinsics_group`: the group's board photos are pooled into
one `cv2.calibrateCamera`, one K and distortion, each photo its own board pose):

1. decode each board photo to linear light (`stages.imaging`), detect the ChArUco board on an
   8-bit rendering of its luminance (`CharucoDetector.detectBoard`, corners next to a single
   marker included so that partial boards count), then refine every corner on the *linear*
   luminance, lightly blurred, with a window that stays inside the white margin around the
   markers and inside the image, and keep only corners that look like an X-junction (two
   bright and two dark sectors, point-symmetric: not a shadow or occluder edge). Measured on
   the synthetic captures: corner error 0.10 px (detector) → 0.027 px;
2. reject photos with too few corners, corners (nearly) on a line, or a board nearly edge-on;
3. calibrate, then repeatedly: reject photos whose fitted pose is edge-on or behind the camera,
   the worst photo whose median corner error is far above its camera's typical one, or else
   the worst corner of each photo far off the fit; refit after each step;
4. choose the distortion model (`distortion_model: auto`): k1k2p1p2 unless its fit folds back
   or photos left out of the fit are predicted clearly worse than by another model;
5. refuse (StageInputError naming the cameras and the fix) when too few photos remain or the
   result is not trustworthy: non-finite values, RMS above `max_rms_px`, fewer than 2 tilted
   photos (focal length undetermined), a focal length uncertain by more than
   `max_focal_sd_rel`, a principal point outside the image, a radial distortion that folds
   inside the image; warn, and keep the result with its standard deviations, when the focal
   length is uncertain by more than `warn_focal_sd_rel`.

When no photo shows a ChArUco corner of the board described but its markers are found, the other
legacy layout and the board turned by 90 degrees are tried, and one that fits is used with a warning.

Cameras whose intrinsics the manifest gives are passed through ("source": "manifest"); the
stage is skipped when every camera has them. Pixel convention: OpenCV (centre of the top-left
pixel at (0, 0)); distortion: OpenCV order k1 k2 p1 p2 k3, always written with 5 coefficients
(zeros where the model fixes them).
"""

from __future__ import annotations

import json
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import Field

from pipeline.config import option
from pipeline.errors import StageInputError
from pipeline.stage import Peer, Stage, StageContext, StageInputs, StageResult
from stages.ground_truth import intrinsics_errors
from stages.imaging import ImageDecodeError, decode_image, luminance, to_display_u8

if TYPE_CHECKING:
    import cv2

GT_CAMERAS = "cameras.json"
EDGE_ON_MARKER_TILT_DEG = 65.0
"""A photo whose markers are found but give no ChArUco corner is called edge-on (not a wrong board
spec) when its markers look tilted by this much. Measured on rendered 7x5 boards (480x360 and
960x720 cameras): OpenCV 5.1's marker check drops every corner from about 70-75 deg on, while
below 65 deg the corners are found; the markers' estimate is within about 3 deg of the true tilt."""
ASYMMETRY = 0.2
"""Largest mean difference between opposite points on the ring around a corner, as a fraction of
the ring's contrast, for it to count as a chessboard X-junction."""
DISTORTION_FLAGS = {
    "k1k2": ("CALIB_FIX_K3", "CALIB_ZERO_TANGENT_DIST"),
    "k1k2p1p2": ("CALIB_FIX_K3",),
    "k1k2p1p2k3": (),
}
"""The OpenCV calibration flags (names) that hold each model's other coefficients at 0."""


def distortion_flags(model: str) -> int:
    import cv2

    flags = 0
    for name in DISTORTION_FLAGS[model]:
        flags |= getattr(cv2, name)
    return flags


@dataclass(frozen=True)
class CalibrateConfig:
    """Settings of the calibrate stage."""

    distortion_model: Literal["auto", "k1k2", "k1k2p1p2", "k1k2p1p2k3"] = option("auto")
    """Lens model; auto: by held-out error"""
    model_tolerance: Annotated[float, Field(ge=0.0, le=1.0)] = option(0.25)
    """auto: k1k2p1p2's error slack"""
    min_corners: Annotated[int, Field(ge=4)] = option(8)
    """Min corners per photo"""
    min_views: Annotated[int, Field(ge=2)] = option(3)
    """Min photos per camera"""
    outlier_factor: Annotated[float, Field(gt=1.0)] = option(3.0)
    """Photo outlier: x median"""
    outlier_min_px: Annotated[float, Field(ge=0.0)] = option(0.5)
    """Photo outlier floor, px"""
    corner_outlier_factor: Annotated[float, Field(gt=1.0)] = option(6.0)
    """Corner outlier: x median"""
    corner_outlier_min_px: Annotated[float, Field(ge=0.0)] = option(0.1)
    """Corner outlier floor, px"""
    max_tilt_deg: Annotated[float, Field(gt=0.0, lt=90.0)] = option(80.0)
    """Max board tilt, deg"""
    min_tilt_deg: Annotated[float, Field(ge=0.0, lt=90.0)] = option(10.0)
    """Tilt two photos need, deg"""
    max_rms_px: Annotated[float, Field(gt=0.0)] = option(2.0)
    """Max final RMS, px"""
    warn_focal_sd_rel: Annotated[float, Field(gt=0.0)] = option(0.02)
    """Warn above this focal SD"""
    max_focal_sd_rel: Annotated[float, Field(gt=0.0)] = option(0.15)
    """Max focal SD"""
    refine_corners: bool = option(True)
    """Refine on linear light"""
    refine_blur_px: Annotated[float, Field(ge=0.0, le=5.0)] = option(1.0)
    """Blur sigma, px"""
    refine_window_frac: Annotated[float, Field(gt=0.0, le=1.0)] = option(0.5)
    """Window x marker distance"""
    adjacent_markers: Annotated[int, Field(ge=1, le=2)] = option(1)
    """Markers a corner needs"""
    try_refine_markers: bool = option(True)
    """Retry missed markers"""


@dataclass
class View:
    """One board photo: its detection and, once calibrated, its fit."""

    index: int
    file: str
    camera: str
    markers: int = 0
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    image_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    object_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    reason: str | None = None
    """Why the photo is not used (None: used)."""
    corners_dropped: int = 0
    """Corners removed as outliers after a fit."""
    rms_px: float | None = None
    tilt_deg: float | None = None
    rvec: np.ndarray | None = None
    tvec: np.ndarray | None = None


class Calibrate(Stage):
    name = "calibrate"
    version = "4"
    upstream = ()
    config_class = CalibrateConfig
    peers = (Peer("OpenCV calibrateCamera", "stages.peers:calibrate_opencv",
                  "cv2.calibrateCamera, default model, every photo with 6+ detected corners"),)

    def skip_reason(self, capture, config):
        m = capture.manifest
        if all(c.intrinsics is not None for c in m.cameras):
            return "intrinsics are given in the manifest for every camera"
        if not m.calibration:
            todo = [c.id for c in m.cameras if c.intrinsics is None]
            how = "guesses the focal length of" if len(m.cameras) == 1 else "estimates the intrinsics of"
            return (f"the manifest lists no board photos; sfm {how} {_cams(todo)} "
                    "(add board photos under 'calibration' for a calibrated rig)")
        return None

    def inputs(self, capture, config):
        m = capture.manifest
        files = [c.file for c in m.calibration]
        gt = _ground_truth_file(capture)
        if gt is not None:
            files.append(gt)
        part = {
            "board": m.board.model_dump(mode="json") if m.board else None,
            "calibration": [c.model_dump(mode="json") for c in m.calibration],
            "cameras": [{"id": c.id, "width": c.width, "height": c.height, "intrinsics_group": c.intrinsics_group,
                         "intrinsics": c.intrinsics.model_dump(mode="json") if c.intrinsics else None}
                        for c in m.cameras],
            "ground_truth": m.ground_truth,
        }
        return StageInputs(files=tuple(files), manifest=part)

    def run(self, ctx: StageContext) -> StageResult:
        cfg: CalibrateConfig = ctx.config
        capture = ctx.capture
        m = capture.manifest
        # Parallel over photos with Python threads (OpenCV and the PNG decoder release the GIL).
        # Stages run in spawned processes (pipeline.executor), where cv2.setNumThreads is safe;
        # detection is parallelised over photos with Python threads instead.
        threads = max(1, ctx.threads)

        todo = [c for c in m.cameras if c.intrinsics is None]
        shots_of = {c.id: [] for c in m.cameras}
        for i, shot in enumerate(m.calibration):
            shots_of[shot.camera].append(i)
        missing = [c.id for c in todo if not shots_of[c.id]]
        if missing:
            raise StageInputError(
                f"capture.yaml: {_cams(missing)} {'has' if len(missing) == 1 else 'have'} no intrinsics and no board "
                f"photos in 'calibration'; add ChArUco board photos of {'it' if len(missing) == 1 else 'them'} "
                "or give cameras[].intrinsics")
        if m.board is None:  # the manifest loader already requires a board with calibration shots
            raise StageInputError("capture.yaml: board: no ChArUco board is described; add the board spec")

        # Groups: cameras sharing a lens are calibrated together; the others alone.
        groups: dict[str, list[str]] = {}
        for cam in todo:
            groups.setdefault(cam.intrinsics_group or f"\0{cam.id}", []).append(cam.id)

        # 1. Detection.
        board = make_board(m.board)
        shot_indices = [i for cam in todo for i in shots_of[cam.id]]
        views = self._detect_all(ctx, board, shot_indices, threads, report=False)
        spec = m.board
        if not any(len(v.ids) for v in views.values()) and any(v.markers for v in views.values()):
            # Markers but no corner anywhere: the layout may be the other ChArUco variant (OpenCV's
            # legacy pattern) or the board turned by 90 degrees (squares_x and squares_y swapped).
            for variant in layout_variants(spec):
                trial = self._detect_all(ctx, make_board(variant), shot_indices, threads, report=False)
                if sum(len(v.ids) for v in trial.values()) > 0:
                    what = describe_layout(variant)
                    if spec.stage_poses:
                        raise StageInputError(
                            f"capture.yaml: board: the photos show {what}, not the board described "
                            f"({describe_layout(spec)}); the board's stage_poses are given in its frame, so "
                            "fix board in capture.yaml rather than have it guessed")
                    ctx.say(f"WARNING: no photo shows the board described in capture.yaml ({describe_layout(spec)}), "
                            f"but they show {what}: calibrating with that (write it in capture.yaml)")
                    board, views, spec = make_board(variant), trial, variant
                    break
        for i in shot_indices:
            if views[i].reason:
                ctx.say(f"rejected {views[i].file}: {views[i].reason}")

        hint = spec_hint(list(views.values()))

        # 2.-5. Calibration per group.
        cameras_out: dict[str, dict] = {}
        failures: list[tuple[list[str], str]] = []
        for key, cam_ids in ctx.progress(list(groups.items()), total=len(groups), desc="calibrating"):
            group_views = [views[i] for cid in cam_ids for i in shots_of[cid]]
            size = (capture.cameras[cam_ids[0]].width, capture.cameras[cam_ids[0]].height)
            try:
                result = calibrate_group(group_views, board, size, cfg, say=ctx.say, hint=hint)
            except GroupRefused as exc:
                failures.append((cam_ids, str(exc)))
                continue
            group_name = None if key.startswith("\0") else key
            for cid in cam_ids:
                cameras_out[cid] = _camera_entry(cid, group_name, size, result, [v for v in group_views
                                                                                 if v.camera == cid])
            sd = result["sd"]
            held = result["held_out_px"]
            ctx.say(f"{_cams(cam_ids)}: RMS {result['rms_px']:.3f} px from {len(result['used'])} board photos, "
                    f"fx {result['K'][0, 0]:.2f} ± {sd[0]:.2f} fy {result['K'][1, 1]:.2f} cx {result['K'][0, 2]:.2f} "
                    f"± {sd[2]:.2f} cy {result['K'][1, 2]:.2f} ± {sd[3]:.2f}, distortion {result['model']}"
                    + (" (held-out corner RMS " + ", ".join(f"{m} {e:.3f}" for m, e in held.items()) + " px)"
                       if held else ""))
        if failures:
            (first_ids, first), rest = failures[0], failures[1:]
            same = [ids for ids, why in rest if why == first]
            other = [(ids, why) for ids, why in rest if why != first]
            ids = first_ids + [c for group in same for c in group]
            text = f"cannot calibrate {_cams(ids)}: {first}"
            if other:  # one line: the other problems by camera, their reasons in the log above
                text += f" (also {', '.join(c for group, _ in other for c in group)}: " + "; ".join(
                    f"{_cams(group)}: {why.split(';')[0]}" for group, why in other[:3]) + \
                    ("; ..." if len(other) > 3 else "") + ")"
            raise StageInputError(text)

        for cam in m.cameras:
            if cam.intrinsics is not None:
                cameras_out[cam.id] = _manifest_entry(cam)
        cameras_out = {c.id: cameras_out[c.id] for c in m.cameras}

        metrics = self._metrics(ctx, cameras_out)
        (ctx.out_dir / "intrinsics.json").write_text(json.dumps({"cameras": cameras_out}, indent=2, allow_nan=False))
        # Shots of the board at a known stage pose (board.stage_poses) go to sfm as control
        # points: their corners' stage coordinates tie the cameras to the stage frame.
        shots_json = [{**_view_json(views[i]), "board_pose": m.calibration[i].board_pose} for i in shot_indices]
        detections = {"board": spec.model_dump(mode="json"), "shots": shots_json,
                      "stage_poses": {p.id: {"R": p.rotation_matrix(), "t": list(p.t)} for p in m.board.stage_poses}}
        (ctx.out_dir / "detections.json").write_text(json.dumps(detections, allow_nan=False))
        return StageResult(artifacts={"intrinsics": "intrinsics.json", "detections": "detections.json"},
                           metrics=metrics)

    # -----------------------------------------------------------------------------------------

    def _detect_all(self, ctx: StageContext, board, indices: list[int], threads: int,
                    report: bool = True) -> dict[int, View]:
        cfg: CalibrateConfig = ctx.config
        m = ctx.capture.manifest
        local = threading.local()

        def work(i: int) -> View:
            if not hasattr(local, "detector"):
                local.detector = make_detector(board, cfg)
            shot = m.calibration[i]
            cam = ctx.capture.cameras[shot.camera]
            try:
                rgb = decode_image(ctx.input_path(shot.file), shot.encoding)
            except ImageDecodeError as exc:
                raise StageInputError(f"{shot.file}: cannot decode the board photo ({exc}); replace the file or "
                                      f"remove calibration[{i}] from capture.yaml") from None
            h, w = rgb.shape[:2]
            if (w, h) != (cam.width, cam.height):
                raise StageInputError(f"{shot.file}: the board photo is {w}x{h} but camera {cam.id} is "
                                      f"{cam.width}x{cam.height} (cameras[].width/height); fix the camera size "
                                      "or the photo")
            view = View(index=i, file=shot.file, camera=shot.camera)
            detect_view(view, luminance(rgb), board, local.detector, cfg)
            return view

        views: dict[int, View] = {}
        with ThreadPoolExecutor(max_workers=threads) as pool:
            for view in ctx.progress(pool.map(work, indices), total=len(indices), desc="detecting"):
                views[view.index] = view
        if report:
            for i in indices:
                if views[i].reason:
                    ctx.say(f"rejected {views[i].file}: {views[i].reason}")
        return views

    def _metrics(self, ctx: StageContext, cameras: dict[str, dict]) -> dict[str, Any]:
        calibrated = {cid: c for cid, c in cameras.items() if c["source"] == "calibrated"}
        metrics: dict[str, Any] = {
            "calibrate.cameras": len(calibrated),
            "calibrate.reproj_rms_px": max((c["rms_px"] for c in calibrated.values()), default=None),
            "calibrate.views_used": sum(len(c["views_used"]) for c in calibrated.values()),
            "calibrate.views_rejected": sum(len(c["views_rejected"]) for c in calibrated.values()),
        }
        gt_rel = _ground_truth_file(ctx.capture)
        if gt_rel is None:
            return metrics
        try:
            gt = json.loads(ctx.input_path(gt_rel).read_text())
        except (OSError, ValueError) as exc:
            raise StageInputError(f"{gt_rel}: cannot read the ground-truth cameras ({exc}); fix or remove it") from None
        focal, centre, dist = [], [], []
        for cid, c in calibrated.items():
            g = gt.get(cid) if isinstance(gt, dict) else None
            if not isinstance(g, dict) or not all(k in g for k in ("fx", "fy", "cx", "cy")):
                continue
            errors = intrinsics_errors(c, g)
            c["ground_truth_errors"] = errors
            focal.append(errors["focal_rel_err"])
            centre.append(errors["principal_point_err_px"])
            if errors["distortion_err_px"] is not None:
                dist.append(errors["distortion_err_px"])
        if focal:
            metrics["calibrate.focal_rel_err"] = max(focal)
            metrics["calibrate.principal_point_err_px"] = max(centre)
            metrics["calibrate.distortion_err_px"] = max(dist) if dist else None
        return metrics


# ---------------------------------------------------------------------------------------------
# Detection


def make_board(spec) -> "cv2.aruco.CharucoBoard":
    """The OpenCV board of a manifest `Board` (board frame: x right, y down, z into the board)."""
    import cv2
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    board = cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_size, spec.marker_size, dictionary)
    if spec.legacy_pattern:
        board.setLegacyPattern(True)
    return board


def layout_variants(spec) -> list:
    """The other layouts a board spec may have meant: legacy pattern toggled, board turned (squares
    swapped), both."""
    out = [spec.model_copy(update={"legacy_pattern": not spec.legacy_pattern})]
    if spec.squares_x != spec.squares_y:
        turned = spec.model_copy(update={"squares_x": spec.squares_y, "squares_y": spec.squares_x})
        out += [turned, turned.model_copy(update={"legacy_pattern": not spec.legacy_pattern})]
    return out


def describe_layout(spec) -> str:
    return (f"a {spec.squares_x}x{spec.squares_y} board (squares_x x squares_y), "
            f"legacy_pattern {'true' if spec.legacy_pattern else 'false'}")


def make_detector(board, cfg: CalibrateConfig) -> "cv2.aruco.CharucoDetector":
    import cv2
    charuco = cv2.aruco.CharucoParameters()
    charuco.minMarkers = cfg.adjacent_markers
    charuco.tryRefineMarkers = cfg.try_refine_markers
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel marker corners seed the corner interpolation (no measurable change in the result
    # after refine_corners on the synthetic captures).
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.CharucoDetector(board, charuco, params, cv2.aruco.RefineParameters())


def detect_view(view: View, lum: np.ndarray, board, detector, cfg: CalibrateConfig) -> None:
    """Fill `view` with the board's corners in `lum` (linear luminance), or the reason it has none."""
    lum = np.nan_to_num(lum.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    gray = to_display_u8(lum)
    corners, ids, marker_corners, marker_ids = detector.detectBoard(gray)
    view.markers = 0 if marker_ids is None else len(marker_ids)
    if view.markers == 0:
        view.reason = "no board found (no ArUco marker of the board's dictionary detected)"
        return
    if ids is None or len(ids) == 0:
        tilt = marker_tilt_deg(marker_corners)
        if tilt is not None and tilt >= EDGE_ON_MARKER_TILT_DEG:
            view.reason = (f"the board is nearly edge-on (about {tilt:.0f} deg from facing the camera, judged from "
                           f"its {view.markers} markers): OpenCV interpolates no ChArUco corner at such angles")
        else:
            view.reason = (f"{view.markers} markers but no ChArUco corner: the markers do not fit the board "
                           "spec (board.squares_x/squares_y/legacy_pattern) or too few are visible")
        return
    points = corners.reshape(-1, 2).astype(np.float64)
    ids = ids.reshape(-1).astype(np.int32)
    if cfg.refine_corners:
        mk = np.concatenate([np.asarray(c).reshape(-1, 2) for c in marker_corners]).astype(np.float64)
        points, keep = refine_corners(lum, points, mk, cfg.refine_blur_px, cfg.refine_window_frac)
        ids = ids[keep]
    finite = np.isfinite(points).all(axis=1)
    points, ids = points[finite], ids[finite]
    view.ids = ids
    view.image_points = points
    if len(ids):
        obj, img = board.matchImagePoints(points.reshape(-1, 1, 2).astype(np.float32), ids.reshape(-1, 1))
        view.object_points = np.asarray(obj, np.float64).reshape(-1, 3)
        view.image_points = np.asarray(img, np.float64).reshape(-1, 2)
    view.reason = check_geometry(view, board, cfg)


def marker_tilt_deg(marker_corners) -> float | None:
    """The board's tilt (degrees from facing the camera) judged from its detected markers: the
    singular-value ratio of the best affine map from a square onto each marker's quad is the
    cosine of the tilt (weak perspective); the median over the markers, None without any."""
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    tilts = []
    for quad in marker_corners if marker_corners is not None else ():
        q = np.asarray(quad, np.float64).reshape(-1, 2)
        if q.shape != (4, 2) or not np.isfinite(q).all():
            continue
        A, *_ = np.linalg.lstsq(square, q - q.mean(axis=0), rcond=None)
        sv = np.linalg.svd(A, compute_uv=False)
        if sv[0] > 0:
            tilts.append(math.degrees(math.acos(min(1.0, sv[1] / sv[0]))))
    return float(np.median(tilts)) if tilts else None


def refine_corners(lum: np.ndarray, points: np.ndarray, marker_corners: np.ndarray, blur: float,
                   window_frac: float) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel corners on the linear luminance; returns (points, kept mask).

    Each corner's window (half-size `window_frac` × its distance to the nearest marker corner) sees
    only the chessboard X-junction. Corners whose window would cross the image border are
    dropped: the border padding biases them by tenths of a pixel. Corners too close to a marker
    for a 2-pixel window keep the detector's position."""
    import cv2
    h, w = lum.shape
    image = cv2.GaussianBlur(lum, (0, 0), blur) if blur > 0 else lum
    image = np.ascontiguousarray(image, dtype=np.float32)
    d_marker = np.linalg.norm(points[:, None, :] - marker_corners[None], axis=2).min(axis=1)
    d_border = np.minimum.reduce([points[:, 0], points[:, 1], w - 1 - points[:, 0], h - 1 - points[:, 1]])
    half_marker = np.floor(d_marker * window_frac)
    half_border = np.floor(d_border - 1 - 2 * blur)
    keep = half_border >= 2
    half = np.minimum(np.minimum(half_marker, half_border), 30).astype(int)
    out = points.copy()
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
    for size in np.unique(half[keep & (half >= 2)]):
        sel = keep & (half == size)
        start = points[sel].astype(np.float32).reshape(-1, 1, 2)
        refined = cv2.cornerSubPix(image, start, (int(size), int(size)), (-1, -1), criteria).reshape(-1, 2)
        moved = np.linalg.norm(refined - points[sel], axis=1)
        # A corner that wanders further than its window found something else: keep the detector's.
        out[sel] = np.where((moved <= size)[:, None], refined, points[sel])
    # Only real X-junctions count: a corner interpolated into a shadow, behind a hand or off the
    # paper has no two bright and two dark sectors around it.
    keep &= is_x_junction(image, out, np.maximum(half, 2) * 0.8)
    return out[keep], keep


def is_x_junction(image: np.ndarray, points: np.ndarray, radius: np.ndarray, samples: int = 32,
                  min_contrast: float = 0.15, max_asymmetry: float = ASYMMETRY) -> np.ndarray:
    """Whether the image around each point reads bright-dark-bright-dark on a circle of `radius`
    (a chessboard corner) with a Michelson contrast of at least `min_contrast`."""
    import cv2
    if len(points) == 0:
        return np.zeros(0, bool)
    angles = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    xs = (points[:, 0:1] + radius[:, None] * np.cos(angles)[None]).astype(np.float32)
    ys = (points[:, 1:2] + radius[:, None] * np.sin(angles)[None]).astype(np.float32)
    ring = cv2.remap(image, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    lo, hi = ring.min(axis=1, keepdims=True), ring.max(axis=1, keepdims=True)
    contrast = ((hi - lo) / np.maximum(hi + lo, 1e-12)).reshape(-1)
    bright = ring > (hi + lo) / 2
    changes = np.count_nonzero(bright != np.roll(bright, 1, axis=1), axis=1)
    # Two straight edges crossing: opposite sectors have one colour. An occluding edge, a shadow
    # border or the paper's edge next to the corner breaks that symmetry.
    asymmetry = (np.abs(ring - np.roll(ring, samples // 2, axis=1)).mean(axis=1)
                 / np.maximum((hi - lo).reshape(-1), 1e-12))
    return (changes == 4) & (contrast >= min_contrast) & (asymmetry <= max_asymmetry) & np.isfinite(contrast)


def check_geometry(view: View, board, cfg: CalibrateConfig) -> str | None:
    """Why a view's corners cannot constrain a calibration (None when they can)."""
    n = len(view.ids)
    if n < cfg.min_corners:
        return f"only {n} ChArUco corners (min_corners = {cfg.min_corners})"
    if board.checkCharucoCornersCollinear(view.ids.reshape(-1, 1)):
        return "the corners lie on one line of the board (degenerate)"
    obj = view.object_points[:, :2] - view.object_points[:, :2].mean(axis=0)
    img = view.image_points - view.image_points.mean(axis=0)
    s_obj = np.linalg.svd(obj, compute_uv=False) / math.sqrt(n)
    square = board.getSquareLength()
    if not np.isfinite(s_obj).all() or s_obj[1] < 0.25 * square:
        return "the corners are nearly on one line of the board (degenerate)"
    # Foreshortening from the best affine map board → image: its singular-value ratio is the cosine
    # of the board's tilt (weak perspective). An edge-on board squeezes the corners into a line.
    A, *_ = np.linalg.lstsq(np.c_[obj, np.ones(n)], img, rcond=None)
    s = np.linalg.svd(A[:2], compute_uv=False)
    if not np.isfinite(s).all() or s[0] <= 0:
        return "the corners are degenerate in the image"
    s_img = np.linalg.svd(img, compute_uv=False) / math.sqrt(n)
    if s_img[1] < 1.0:
        return f"the corners are nearly on one line in the image (spread {s_img[1]:.2f} px across)"
    ratio = s[1] / s[0]
    if ratio < math.cos(math.radians(cfg.max_tilt_deg)):
        tilt = math.degrees(math.acos(min(1.0, ratio)))
        return (f"the board is nearly edge-on (about {tilt:.0f} deg from facing the camera; "
                f"max_tilt_deg = {cfg.max_tilt_deg:g})")
    return None


# ---------------------------------------------------------------------------------------------
# Calibration


class GroupRefused(Exception):
    """A camera (group) cannot be calibrated; the message says why and how to fix it."""


def calibrate_group(views: list[View], board, size: tuple[int, int], cfg: CalibrateConfig, say=print,
                    hint: str = "") -> dict:
    """Calibrate one camera or shared-lens group from its views (rejecting outliers on the way).

    Marks rejected views' `reason`; returns {K, D, rms_px, used, sd}. Raises GroupRefused."""
    import cv2
    total = len(views)
    usable = [v for v in views if v.reason is None]
    fix = ("add board photos that show at least {mc} ChArUco corners at varied tilts (or give the intrinsics in "
           "capture.yaml)").format(mc=cfg.min_corners)
    if len(usable) < cfg.min_views:
        raise GroupRefused(f"only {_photos(len(usable))} of {total} (min_views = {cfg.min_views}; "
                           f"{_reject_summary(views)}); {fix}{hint}")
    auto = cfg.distortion_model == "auto"
    # Outliers are judged under the tangential model (the richest that does not over-fit the frame
    # corners of a well-covered camera); `auto` picks the final model afterwards.
    model = "k1k2p1p2" if auto else cfg.distortion_model
    flags = distortion_flags(model)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    guess = None
    while True:
        fit = _fit(usable, size, flags, criteria, guess)
        if fit is None:
            raise GroupRefused(f"OpenCV could not fit the {len(usable)} usable board photos (degenerate "
                               f"geometry); {fix}")
        K, D, rvecs, tvecs, sd = fit
        guess = (K, D)
        residuals = []
        for v, rv, tv in zip(usable, rvecs, tvecs):
            v.rvec, v.tvec = np.asarray(rv, np.float64).reshape(3), np.asarray(tv, np.float64).reshape(3)
            proj, _ = cv2.projectPoints(v.object_points, v.rvec, v.tvec, K, D)
            err = np.linalg.norm(proj.reshape(-1, 2) - v.image_points, axis=1)
            err = np.where(np.isfinite(err), err, np.inf)
            residuals.append(err)
            v.rms_px = float(np.sqrt(np.mean(err ** 2)))
            v.tilt_deg = _tilt_deg(v)
        bad: list[tuple[View, str]] = []
        # (a) poses that make no sense: behind the camera or edge-on.
        for v in usable:
            if not np.isfinite(v.tvec).all() or v.tvec[2] <= 0:
                bad.append((v, "the fitted board pose is behind the camera"))
            elif v.tilt_deg is not None and v.tilt_deg > cfg.max_tilt_deg:
                bad.append((v, f"the board is nearly edge-on ({v.tilt_deg:.0f} deg in the fitted pose; "
                               f"max_tilt_deg = {cfg.max_tilt_deg:g})"))
        # (b) whole photos far off the fit (a wrong detection, a moving board), judged by their
        # median corner error so that one bad corner does not condemn its photo; worst first,
        # as a bad photo inflates every other's error.
        if not bad:
            medians = np.array([float(np.median(err)) for err in residuals])
            typical = float(np.median(medians))
            threshold = max(cfg.outlier_factor * typical, cfg.outlier_min_px)
            # Large pooled groups drop every outlier at once: each refit costs O(photos^3).
            order = np.argsort(-medians)[:1 if len(usable) <= 30 else len(usable)]
            for k in order:
                if medians[k] > threshold:
                    bad.append((usable[k], f"outlier: median corner error {medians[k]:.3f} px, typical "
                                           f"{typical:.3f} px (threshold {threshold:.3f} px)"))
        # (c) single corners far off the fit (glare, an occluder's edge): the worst of each photo
        # is dropped, and the camera refitted, until none is left.
        if not bad:
            limit = max(cfg.corner_outlier_factor * float(np.median(np.concatenate(residuals))),
                        cfg.corner_outlier_min_px)
            dropped = False
            for v, err in zip(usable, residuals):
                j = int(np.argmax(err))
                if err[j] > limit:
                    dropped = True
                    v.corners_dropped += 1
                    keep = np.arange(len(err)) != j
                    v.ids, v.image_points, v.object_points = v.ids[keep], v.image_points[keep], v.object_points[keep]
                    reason = check_geometry(v, board, cfg)
                    if reason:
                        bad.append((v, f"{reason} after dropping {v.corners_dropped} corners off the fit by more "
                                       f"than {limit:.2f} px"))
            if dropped and not bad:
                continue
        if not bad:
            break
        for v, reason in bad:
            v.reason = reason
            v.rms_px = v.rms_px if v.rms_px is not None and math.isfinite(v.rms_px) else None
            say(f"rejected {v.file}: {reason}")
        usable = [v for v in usable if v.reason is None]
        if len(usable) < cfg.min_views:
            raise GroupRefused(f"only {_photos(len(usable))} of {total} after rejecting outliers "
                               f"(min_views = {cfg.min_views}; {_reject_summary(views)}); {fix}")
    held_out: dict[str, float] = {}
    if auto:
        model, K, D, sd, held_out = choose_model(usable, size, cfg, criteria, fit)
    points = np.concatenate([(cv2.projectPoints(v.object_points, v.rvec, v.tvec, K, D)[0].reshape(-1, 2)
                              - v.image_points) for v in usable])
    rms = float(np.sqrt(np.mean(np.sum(points ** 2, axis=1))))
    tilted = sum(1 for v in usable if v.tilt_deg is not None and v.tilt_deg >= cfg.min_tilt_deg)
    if tilted < 2:
        most = max((v.tilt_deg or 0.0 for v in usable), default=0.0)
        raise GroupRefused(f"the board faces the camera in nearly every photo ({tilted} of {len(usable)} tilted by "
                           f"min_tilt_deg = {cfg.min_tilt_deg:g} deg or more, the most {most:.0f} deg), so the "
                           "focal length is not determined; add board photos tilted 20-45 deg in different directions")
    warning = _check_result(K, D, rms, sd, size, cfg, fix)
    if warning:
        say(f"WARNING: {warning}")
    return {"K": K, "D": D, "rms_px": rms, "used": usable, "sd": sd, "model": model, "held_out_px": held_out,
            "warning": warning}


PREFERRED_MODEL = "k1k2p1p2"
"""`auto` keeps this model unless the photos speak against it. Measured on the synthetic captures
(worst of 24 cameras): without p1 p2 the principal point absorbs the tangential part (4.1 px off
instead of 0.44 px); with k3 the frame corners are over-fitted (lens error 0.67 px instead of
0.55 px). The held-out corner error alone picks worse models there (principal point worst 0.98
px instead of 0.47 px on `small`; on `tiny` k1k2 was 10 % better held out and 2.9 px off instead
of 1.6 px), as each held-out photo's own pose absorbs part of a principal-point error."""


def choose_model(usable: list[View], size, cfg: CalibrateConfig, criteria, preferred_fit=None):
    """The distortion model the photos support: each model's corner error on photos left out of
    its fit (up to 5 folds; each left-out photo's pose from its own corners by PnP); then
    PREFERRED_MODEL unless it folds back or is `model_tolerance` worse than the best, else the best
    model whose fit does not fold back. Updates the views' poses to the chosen fit; returns
    (model, K, D, sd, held-out RMS per model)."""
    import cv2
    n = len(usable)
    folds = min(n, 5)
    held: dict[str, float] = {}
    fits: dict[str, tuple] = {}
    for name in DISTORTION_FLAGS:
        flags = distortion_flags(name)
        # The preferred model keeps the fit the outlier rejection ended with; the others start as
        # OpenCV does (from the tangential fit, a weak set can fall into another minimum: fx 403 ±
        # 46 px instead of 472 ± 13 on four real photos).
        full = preferred_fit if name == PREFERRED_MODEL and preferred_fit is not None else \
            _fit(usable, size, flags, criteria)
        if full is None:
            continue
        sq, count = 0.0, 0
        for f in range(folds):
            train = [v for i, v in enumerate(usable) if i % folds != f]
            fit = _fit(train, size, flags, criteria, full[:2]) if len(train) >= 2 else None
            if fit is None:
                sq = math.inf
                break
            for v in (v for i, v in enumerate(usable) if i % folds == f):
                err = _pnp_residuals(v, fit[0], fit[1])
                sq += float(np.sum(err ** 2))
                count += len(err)
        if count and math.isfinite(sq):
            held[name] = math.sqrt(sq / count)
            fits[name] = full
    if not held:
        raise GroupRefused("OpenCV could not fit the board photos with any distortion model (degenerate geometry)")
    best = min(held.values())
    folding = {m for m in held if _distortion_folds(fits[m][0], fits[m][1], size)}
    preferred = PREFERRED_MODEL
    if preferred in held and preferred not in folding and held[preferred] <= best * (1 + cfg.model_tolerance):
        chosen = preferred
    else:
        chosen = min((m for m in held if m not in folding), key=held.get, default=preferred if preferred in held
                     else min(held, key=held.get))
    for m in folding:
        held[m + " (folds back)"] = held.pop(m)
    K, D, rvecs, tvecs, sd = fits[chosen]
    for v, rv, tv in zip(usable, rvecs, tvecs):
        v.rvec, v.tvec = np.asarray(rv, np.float64).reshape(3), np.asarray(tv, np.float64).reshape(3)
        proj, _ = cv2.projectPoints(v.object_points, v.rvec, v.tvec, K, D)
        v.rms_px = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - v.image_points) ** 2, axis=1))))
        v.tilt_deg = _tilt_deg(v)
    return chosen, K, D, sd, held


def _pnp_residuals(v: View, K, D) -> np.ndarray:
    """Corner errors of a photo under intrinsics (K, D) at its best pose for them."""
    import cv2
    obj, img = v.object_points.astype(np.float64), v.image_points.astype(np.float64)
    try:
        ok, rv, tv = cv2.solvePnP(obj, img, K, D, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            rv, tv = cv2.solvePnPRefineLM(obj, img, K, D, rv, tv)
    except cv2.error:
        ok = False
    if not ok:
        return np.full(len(obj), 1e6)
    proj, _ = cv2.projectPoints(obj, rv, tv, K, D)
    err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    return np.where(np.isfinite(err), err, 1e6)


def _fit(views: list[View], size, flags, criteria, guess=None):
    """calibrateCameraExtended on the views; `guess` (K, D) of a previous fit starts a refit."""
    import cv2
    obj = [v.object_points.astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    K0, D0 = (guess[0].copy(), guess[1].copy()) if guess is not None else (None, None)
    if guess is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    try:
        _, K, D, rvecs, tvecs, sd_int, _, _ = cv2.calibrateCameraExtended(obj, img, size, K0, D0, flags=flags,
                                                                           criteria=criteria)
    except cv2.error:
        return None
    D = np.asarray(D, np.float64).reshape(-1)
    D5 = np.zeros(5)
    D5[:min(5, len(D))] = D[:5]
    if not (np.isfinite(K).all() and np.isfinite(D5).all()):
        return None
    return np.asarray(K, np.float64), D5, rvecs, tvecs, np.asarray(sd_int, np.float64).reshape(-1)


def _tilt_deg(v: View) -> float | None:
    import cv2
    if v.rvec is None or not np.isfinite(v.rvec).all():
        return None
    R, _ = cv2.Rodrigues(v.rvec)
    centre = R @ v.object_points.mean(axis=0) + v.tvec
    norm = np.linalg.norm(centre)
    if not math.isfinite(norm) or norm <= 0:
        return None
    cos = abs(float(R[:, 2] @ centre)) / norm
    return math.degrees(math.acos(min(1.0, cos)))


def _check_result(K, D, rms, sd, size, cfg: CalibrateConfig, fix: str) -> str:
    """Refuse an untrustworthy fit (GroupRefused); return a warning for a weak one ('' if none)."""
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (np.isfinite(K).all() and np.isfinite(D).all() and math.isfinite(rms)):
        raise GroupRefused(f"the fit is not finite; {fix}")
    if not (fx > 0 and fy > 0 and 0.5 < fx / fy < 2.0):
        raise GroupRefused(f"the fit is implausible (fx {fx:.4g}, fy {fy:.4g}); {fix}")
    if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1):
        raise GroupRefused(f"the fitted principal point ({cx:.1f}, {cy:.1f}) lies outside the {w}x{h} image; {fix}")
    if rms > cfg.max_rms_px:
        raise GroupRefused(f"reprojection RMS {rms:.2f} px exceeds max_rms_px = {cfg.max_rms_px:g} (wrong board "
                           f"spec, a moving board or rolling shutter?); check board in capture.yaml or {fix}")
    sd_f = max(sd[0] / fx, sd[1] / fy) if len(sd) >= 2 else math.inf
    if not math.isfinite(sd_f) or sd_f > cfg.max_focal_sd_rel:
        raise GroupRefused(f"the board photos do not pin down the focal length (±{100 * sd_f:.1f} %, "
                           f"max_focal_sd_rel = {cfg.max_focal_sd_rel:g}); {fix}")
    folds = _distortion_folds(K, D, size)
    if folds:
        raise GroupRefused(f"the fitted distortion folds back inside the image ({folds}); {fix}")
    if sd_f > cfg.warn_focal_sd_rel:
        return (f"the board photos leave the focal length uncertain: fx {fx:.1f} ± {sd[0]:.1f} px "
                f"(±{100 * sd_f:.1f} %, warn_focal_sd_rel = {cfg.warn_focal_sd_rel:g}), principal point "
                f"± {max(sd[2], sd[3]):.1f} px; the result is used; for a firmer one add board photos tilted "
                "20-45 deg in different directions")
    return ""


def _distortion_folds(K, D, size) -> str:
    """Where the radial distortion stops being monotonic before reaching the image corners ('' if never)."""
    w, h = size
    k1, k2, k3 = D[0], D[1], D[4]
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
    rd_max = float(np.max(np.hypot((corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1])))
    r = np.linspace(0.0, 3.0 * rd_max + 1e-9, 3000)
    rd = r * (1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6)
    reach = np.nonzero(rd >= rd_max)[0]
    if len(reach) == 0:
        return f"the image corners at radius {rd_max:.2f} are never reached"
    slope = np.diff(rd[:reach[0] + 1])
    if np.any(slope <= 0):
        return f"at normalised radius {r[int(np.argmax(slope <= 0))]:.2f}, image corners at {rd_max:.2f}"
    return ""


# ---------------------------------------------------------------------------------------------
# Output


def _camera_entry(cid: str, group: str | None, size, result: dict, views: list[View]) -> dict:
    import cv2
    K, D = result["K"], result["D"]
    used = [v for v in views if v.reason is None]
    res = [cv2.projectPoints(v.object_points, v.rvec, v.tvec, K, D)[0].reshape(-1, 2) - v.image_points for v in used]
    rms = float(np.sqrt(np.mean(np.sum(np.concatenate(res) ** 2, axis=1)))) if res else None
    sd = result["sd"]
    return {
        "source": "calibrated", "group": group, "width": int(size[0]), "height": int(size[1]),
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "distortion": [float(x) for x in D[:5]],
        "rms_px": _finite(rms),
        "group_rms_px": _finite(result["rms_px"]) if group is not None else None,
        "std_dev": {"fx": _finite(sd[0]), "fy": _finite(sd[1]), "cx": _finite(sd[2]), "cy": _finite(sd[3])},
        "distortion_model": result["model"],
        "held_out_rms_px": {k: _finite(v) for k, v in result["held_out_px"].items()},
        "warning": result["warning"] or None,
        "views_used": [v.file for v in used],
        "views_rejected": [{"file": v.file, "reason": v.reason} for v in views if v.reason is not None],
    }


def _manifest_entry(cam) -> dict:
    intr = cam.intrinsics
    dist = list(intr.distortion) + [0.0] * max(0, 5 - len(intr.distortion))
    return {"source": "manifest", "group": cam.intrinsics_group, "width": cam.width, "height": cam.height,
            "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "distortion": [float(x) for x in dist],
            "rms_px": None, "views_used": [], "views_rejected": []}


def _view_json(v: View) -> dict:
    import cv2
    out = {"file": v.file, "camera": v.camera, "markers": v.markers, "corners": int(len(v.ids)),
           "corners_dropped": v.corners_dropped,
           "used": v.reason is None, "reason": v.reason, "rms_px": _finite(v.rms_px),
           "tilt_deg": _finite(v.tilt_deg), "ids": [int(i) for i in v.ids],
           "image_points": [[round(float(x), 4), round(float(y), 4)] for x, y in v.image_points],
           "object_points": [[float(c) for c in p] for p in v.object_points]}
    if v.reason is None and v.rvec is not None:
        R, _ = cv2.Rodrigues(v.rvec)
        out["board_to_camera"] = {"R": R.tolist(), "t": v.tvec.tolist()}
    return out


def _ground_truth_file(capture) -> str | None:
    gt = capture.manifest.ground_truth
    if not gt:
        return None
    rel = f"{gt.rstrip('/')}/{GT_CAMERAS}"
    return rel if capture.path(rel).is_file() else None


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def _cams(ids: list[str]) -> str:
    return f"camera {ids[0]}" if len(ids) == 1 else f"cameras {', '.join(ids)}"


_KINDS = (("no board found", "no board found"), ("markers but no ChArUco corner", "markers not fitting the board"),
          ("ChArUco corners (min_corners", "too few corners"), ("line", "corners on a line"),
          ("edge-on", "board edge-on"), ("outlier", "outliers"), ("behind the camera", "pose behind the camera"))


def _reject_summary(views: list[View]) -> str:
    counts: dict[str, int] = {}
    for v in views:
        if v.reason:
            kind = next((name for key, name in _KINDS if key in v.reason), v.reason.split("(")[0].strip())
            counts[kind] = counts.get(kind, 0) + 1
    if not counts:
        return "none rejected"
    return "rejected: " + ", ".join(f"{k} x{n}" for k, n in counts.items())


def spec_hint(views: list[View]) -> str:
    """A hint at the manifest's board spec when no photo of the whole capture fits it."""
    if views and all(v.markers == 0 for v in views):
        return "; no ArUco marker was found in any photo: check board.dictionary in capture.yaml"
    if views and all(v.reason and "markers but no ChArUco corner" in v.reason for v in views if v.markers):
        return ("; markers were found but never fit the board: check board.squares_x/squares_y/legacy_pattern "
                "in capture.yaml")
    return ""


def _photos(n: int) -> str:
    return f"{n} usable board photo{'' if n == 1 else 's'}"
