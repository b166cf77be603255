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

The board, the detection and its checks are in `stages.charuco`; the fits, the model choice, the
result checks and the JSON entries in `stages.calibration`.
"""

from __future__ import annotations

import json
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import Field

from pipeline.config import option
from pipeline.errors import StageInputError
from pipeline.stage import Peer, Stage, StageContext, StageInputs, StageResult
from stages.calibration import (GroupRefused, calibrate_group, camera_entry, compare_to_ground_truth, manifest_entry,
                                view_json)
from stages.charuco import View, describe_layout, detect_view, layout_variants, make_board, make_detector, spec_hint
from stages.imaging import ImageDecodeError, decode_image, luminance

GT_CAMERAS = "cameras.json"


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
        shot_indices = [i for cam in todo for i in shots_of[cam.id]]
        board, views, spec = self._detect_board(ctx, m.board, shot_indices, threads)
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
                cameras_out[cid] = camera_entry(cid, group_name, size, result, [v for v in group_views
                                                                                if v.camera == cid])
            ctx.say(_group_summary(cam_ids, result))
        if failures:
            raise StageInputError(_refusal(failures))

        for cam in m.cameras:
            if cam.intrinsics is not None:
                cameras_out[cam.id] = manifest_entry(cam)
        cameras_out = {c.id: cameras_out[c.id] for c in m.cameras}

        metrics = self._metrics(ctx, cameras_out)
        (ctx.out_dir / "intrinsics.json").write_text(json.dumps({"cameras": cameras_out}, indent=2, allow_nan=False))
        # Shots of the board at a known stage pose (board.stage_poses) go to sfm as control
        # points: their corners' stage coordinates tie the cameras to the stage frame.
        shots_json = [{**view_json(views[i]), "board_pose": m.calibration[i].board_pose} for i in shot_indices]
        detections = {"board": spec.model_dump(mode="json"), "shots": shots_json,
                      "stage_poses": {p.id: {"R": p.rotation_matrix(), "t": list(p.t)} for p in m.board.stage_poses}}
        (ctx.out_dir / "detections.json").write_text(json.dumps(detections, allow_nan=False))
        return StageResult(artifacts={"intrinsics": "intrinsics.json", "detections": "detections.json"},
                           metrics=metrics)

    # -----------------------------------------------------------------------------------------

    def _detect_board(self, ctx: StageContext, spec, indices: list[int], threads: int):
        """The board of `spec` and its detection in the photos `indices`: (board, views, spec).
        When no photo shows a ChArUco corner but markers are found, the first other layout that
        shows corners is used instead, with a warning."""
        board = make_board(spec)
        views = self._detect_all(ctx, board, indices, threads)
        if not any(len(v.ids) for v in views.values()) and any(v.markers for v in views.values()):
            # Markers but no corner anywhere: the layout may be the other ChArUco variant (OpenCV's
            # legacy pattern) or the board turned by 90 degrees (squares_x and squares_y swapped).
            for variant in layout_variants(spec):
                trial = self._detect_all(ctx, make_board(variant), indices, threads)
                if sum(len(v.ids) for v in trial.values()) > 0:
                    what = describe_layout(variant)
                    if spec.stage_poses:
                        raise StageInputError(
                            f"capture.yaml: board: the photos show {what}, not the board described "
                            f"({describe_layout(spec)}); the board's stage_poses are given in its frame, so "
                            "fix board in capture.yaml rather than have it guessed")
                    ctx.say(f"WARNING: no photo shows the board described in capture.yaml ({describe_layout(spec)}), "
                            f"but they show {what}: calibrating with that (write it in capture.yaml)")
                    return make_board(variant), trial, variant
        return board, views, spec

    def _detect_all(self, ctx: StageContext, board, indices: list[int], threads: int) -> dict[int, View]:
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
        worst = compare_to_ground_truth(calibrated, gt)
        if worst is not None:
            metrics.update({f"calibrate.{k}": v for k, v in worst.items()})
        return metrics


def _group_summary(cam_ids: list[str], result: dict) -> str:
    """The progress line of a calibrated camera (group)."""
    sd = result["sd"]
    held = result["held_out_px"]
    return (f"{_cams(cam_ids)}: RMS {result['rms_px']:.3f} px from {len(result['used'])} board photos, "
            f"fx {result['K'][0, 0]:.2f} ± {sd[0]:.2f} fy {result['K'][1, 1]:.2f} cx {result['K'][0, 2]:.2f} "
            f"± {sd[2]:.2f} cy {result['K'][1, 2]:.2f} ± {sd[3]:.2f}, distortion {result['model']}"
            + (" (held-out corner RMS " + ", ".join(f"{m} {e:.3f}" for m, e in held.items()) + " px)"
               if held else ""))


def _refusal(failures: list[tuple[list[str], str]]) -> str:
    """The error of a run in which camera groups were refused: the first reason with every group
    refused for it, then the others' first clauses (their full reasons are in the log)."""
    (first_ids, first), rest = failures[0], failures[1:]
    same = [ids for ids, why in rest if why == first]
    other = [(ids, why) for ids, why in rest if why != first]
    ids = first_ids + [c for group in same for c in group]
    text = f"cannot calibrate {_cams(ids)}: {first}"
    if other:  # one line: the other problems by camera, their reasons in the log above
        text += f" (also {', '.join(c for group, _ in other for c in group)}: " + "; ".join(
            f"{_cams(group)}: {why.split(';')[0]}" for group, why in other[:3]) + \
            ("; ..." if len(other) > 3 else "") + ")"
    return text


def _ground_truth_file(capture) -> str | None:
    gt = capture.manifest.ground_truth
    if not gt:
        return None
    rel = f"{gt.rstrip('/')}/{GT_CAMERAS}"
    return rel if capture.path(rel).is_file() else None


def _cams(ids: list[str]) -> str:
    return f"camera {ids[0]}" if len(ids) == 1 else f"cameras {', '.join(ids)}"

