"""Stage sfm: camera poses with pycolmap (SIFT, matching, incremental or global mapping, BA).

The cameras do not move between light patterns, so each camera contributes one image: its
best-lit shot (from ingest), downscaled to `max_image_size` with the intrinsics scaled to match,
masked to the garment. Calibrated or given intrinsics are held fixed. Where the poses come from:

- the manifest gives every camera's extrinsics: no mapping; the matches are triangulated at the
  given poses (held fixed) and a camera whose observations contradict its pose is named;
- it gives them for 3+ cameras: SfM registers every camera, a similarity puts the model on the
  given centres (leaving out given poses it contradicts, named with their residuals), and bundle
  adjustment holds the agreeing given poses fixed (`refine_given_poses` lets it move them);
- else 3+ cameras photographed the board at a known stage pose: those corners put the model in
  the metric stage frame and refine the poses as fixed control points;
- else an upright, centred, normalised frame;
- one camera: no SfM; its given pose, else its own axes as the stage frame.

`cameras.json` says which frame, and per camera `pose_source` and `intrinsics_source`.

Outputs: `sparse/0/` (COLMAP binary), `cameras.json` (ours; OpenCV conventions), a
nerfstudio-compatible `transforms.json`, and the feature images `images/CAM.png`.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from pipeline.config import option
from pipeline.stage import Peer, Stage, StageContext, StageInputs, StageResult

from . import frames, poses, reconstruction
from .ground_truth import ground_truth_files, pose_errors
from .reconstruction import PRINCIPAL_POINT


@dataclass(frozen=True)
class SfmConfig:
    max_image_size: int = option(2400)
    """SIFT image side, px; less: faster"""
    max_features: int = option(4096)
    """SIFT features per image"""
    first_octave: Literal["auto", -1, 0] = option("auto")
    """-1: image doubled first"""
    upsample_max_size: int = option(1600)
    """auto: -1 up to this side, px"""
    feature_image: Literal["best_lit", "median"] = option("best_lit")
    """Image given to SIFT"""
    matching: Literal["auto", "exhaustive", "retrieval", "sequential"] = option("auto")
    """Pairs; auto: by rig size"""
    guided_matching: Literal["never", "fallback", "always"] = option("fallback")
    """Re-match by 2-view geometry"""
    exhaustive_max_images: int = option(20)
    """auto: exhaustive up to N"""
    retrieval_neighbours: Annotated[int, Field(ge=1)] = option(15)
    """Per image; more: slower"""
    mapper: Literal["incremental", "global"] = option("incremental")
    """COLMAP mapper"""
    refine_intrinsics: bool = option(False)
    """Let BA move intrinsics"""
    principal_point_min_views: Annotated[int, Field(ge=0)] = option(8)
    """Refine shared centre from N; 0 off"""
    use_masks: bool = option(True)
    """Garment-only features"""
    peak_threshold: float = option(0.004)
    """SIFT contrast; lower: more"""
    min_inliers: int = option(15)
    """Matches to register"""
    use_board_frame: bool = option(True)
    """Posed board sets the frame"""
    control_weight: int = option(16)
    """Board corner weight in BA"""
    seed: int = option(0)
    """RANSAC and mapper seed"""
    num_threads: int = option(-1, affects_output=False)
    """Threads; -1: all cores"""
    refine_given_poses: bool = option(False)
    """Let BA move given poses"""
    given_max_deg: Annotated[float, Field(gt=0.0)] = option(3.0)
    """Given pose max misfit, deg"""
    given_max_rel: Annotated[float, Field(gt=0.0)] = option(0.03)
    """Given pose max misfit x rig"""



class Sfm(Stage):
    name = "sfm"
    version = "6"
    upstream = ("ingest", "calibrate")
    optional_upstream = ("calibrate",)
    config_class = SfmConfig
    peers = (Peer("COLMAP defaults", "stages.peers:sfm_colmap_defaults",
                  "pycolmap's defaults on each camera's best-lit photo at full resolution"),)

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = ground_truth_files(capture, ("cameras.json", "scene.json"))
        part = [{"id": c.id, "width": c.width, "height": c.height, "intrinsics_group": c.intrinsics_group,
                 "intrinsics": c.model_dump(mode="json")["intrinsics"],
                 "extrinsics": c.model_dump(mode="json")["extrinsics"]} for c in m.cameras]
        return StageInputs(files=tuple(files), manifest=part)

    def run(self, ctx: StageContext) -> StageResult:
        import pycolmap

        cfg = ctx.config
        capture = ctx.capture
        ingest = ctx.upstream["ingest"]
        index = json.loads(ingest.artifact("index").read_text())
        intrinsics, intr_source = self._intrinsics(ctx)
        given = {c.id: (np.array(c.extrinsics.rotation_matrix()), np.array(c.extrinsics.t, float))
                 for c in capture.manifest.cameras if c.extrinsics is not None and c.id in index["cameras"]}
        if len(index["cameras"]) == 1:
            return self._single_camera(ctx, index, intrinsics, intr_source, given)
        work = ctx.out_dir / "colmap"
        images_dir = ctx.out_dir / "images"
        masks_dir = work / "masks"
        for d in (work, images_dir, masks_dir):
            d.mkdir(parents=True, exist_ok=True)
        database = work / "database.db"
        names = [f"{cam_id}.png" for cam_id in index["cameras"]]

        scales, first_octave = reconstruction.write_feature_images(ingest.dir, index["cameras"], cfg, images_dir,
                                                                   masks_dir, ctx.threads)
        groups = {c.id: c.intrinsics_group for c in capture.manifest.cameras}
        units = reconstruction.extraction_units(index["cameras"], intrinsics, groups)
        octaves = sorted(set(first_octave.values()))
        how = {(-1,): "each image doubled first", (0,): "at each image's own resolution"}.get(
            tuple(octaves), f"doubled for images up to {cfg.upsample_max_size} px")
        longest = max(max(e["width"], e["height"]) * scales[c] for c, e in index["cameras"].items())
        ctx.say(f"SIFT on images of up to {longest:.0f} px, {how} (first_octave {cfg.first_octave})")
        reconstruction.extract_features(pycolmap, database, images_dir, masks_dir, units, intrinsics, scales,
                                        first_octave, cfg, progress=ctx.progress)
        shared_units = [u for u, cams in units.items() if len(cams) > 1]
        if shared_units:
            ctx.say(f"one lens estimated for {', '.join(f'{u} ({len(units[u])} cameras)' for u in shared_units)} "
                    "(cameras[].intrinsics_group)")
        largest = max((len(units[u]) for u in shared_units), default=0)
        refine = reconstruction.intrinsics_refinement(cfg, len(intrinsics), len(names), largest)
        if refine == PRINCIPAL_POINT:
            ctx.say(f"the principal point of the shared lens is refined too ({largest} photos; "
                    f"principal_point_min_views = {cfg.principal_point_min_views})")
        if refine and not cfg.refine_intrinsics:
            ctx.say("some cameras have no calibration: their intrinsics are estimated by bundle adjustment")
        model, frame, registered, pose_source = self._poses(ctx, pycolmap, database, images_dir, work, index, given,
                                                            scales, intrinsics, refine)

        sparse_out = ctx.out_dir / "sparse" / "0"
        sparse_out.mkdir(parents=True)
        model.write(str(sparse_out))
        cameras = reconstruction.camera_records(model, registered, index, scales, intrinsics)
        for cam_id, record in cameras.items():
            record["pose_source"] = pose_source.get(cam_id, "none")
            record["intrinsics_source"] = ("sfm (self-calibrated)" if cam_id not in intr_source
                                           else intr_source[cam_id] + (", refined by sfm" if cfg.refine_intrinsics else ""))
        (ctx.out_dir / "cameras.json").write_text(json.dumps({"frame": frame, "cameras": cameras}, indent=1))
        transforms = reconstruction.nerfstudio_transforms(cameras)
        (ctx.out_dir / "transforms.json").write_text(json.dumps(transforms, indent=1))
        for scratch in work.glob("sparse*"):
            shutil.rmtree(scratch, ignore_errors=True)
        shutil.rmtree(masks_dir, ignore_errors=True)
        model.update_point_3d_errors()
        metrics = {"sfm.registered": len(registered), "sfm.images": len(names),
                   "sfm.points3d": model.num_points3D(),
                   "sfm.reproj_err_px": float(model.compute_mean_reprojection_error()),
                   "sfm.poses_given": sum(1 for k in pose_source.values() if k.startswith("manifest"))}
        metrics.update(self._ground_truth_metrics(ctx, cameras, frame))
        return StageResult(artifacts={"cameras": "cameras.json", "transforms": "transforms.json",
                                      "model": "sparse/0", "images": "images", "database": "colmap/database.db"},
                           metrics=metrics)

    def _poses(self, ctx, pycolmap, database, images_dir, work, index, given, scales, intrinsics, refine):
        """The posed model, its frame record, its registered images (camera id → image) and each
        registered camera's pose source, by what the manifest and calibrate give (the cases of the
        module docstring)."""
        cfg: SfmConfig = ctx.config
        n_images = len(index["cameras"])
        if len(given) == n_images:
            ctx.skip_substep("mapping", "the manifest gives extrinsics for every camera; matches are only "
                                        "triangulated at those poses")
            model, frame = reconstruction.triangulate_given(pycolmap, cfg, database, images_dir, work, given, refine,
                                                            say=ctx.say)
            registered = reconstruction.registered_images(model)
            return model, frame, registered, {k: "manifest" for k in registered}
        model = reconstruction.reconstruct(pycolmap, cfg, database, images_dir, work, n_images, refine, say=ctx.say)
        registered = reconstruction.registered_images(model)
        missing = sorted(set(index["cameras"]) - set(registered))
        if missing:
            ctx.say(f"not registered: {', '.join(missing)}")
        pose_source = {k: "sfm" for k in registered}
        frame = None
        if len(given) >= 3:
            held, frame, sources = frames.given_frame(pycolmap, cfg, model, registered, given,
                                                      ctx.capture.manifest.length_unit, say=ctx.say,
                                                      skip=ctx.skip_substep)
            pose_source.update(sources)
            if frame is not None:  # the posed board's corners, if any, then refine the poses too
                board = self._board_frame(ctx, pycolmap, model, registered, scales, intrinsics, hold=held)
                if board is None:
                    poses.hold_poses(pycolmap, model, held, cfg.refine_intrinsics)
                else:
                    frame["board_control"] = {k: board[k] for k in ("cameras_seeing_board", "control_points",
                                                                   "control_reproj_px_before",
                                                                   "control_reproj_px_after")}
        elif given:
            ctx.skip_substep("frame from the given extrinsics",
                             f"the manifest gives extrinsics for {len(given)} camera(s) "
                             f"({', '.join(sorted(given))}); 3 or more fix the frame")
        if frame is None:
            frame = self._board_frame(ctx, pycolmap, model, registered, scales, intrinsics)
        if frame is None:
            frame = frames.normalise_frame(pycolmap, model, registered)
            ctx.say("no stage frame in the manifest: poses are in a normalised frame (" + frame["description"] + ")")
        return model, frame, registered, pose_source

    def _board_frame(self, ctx, pycolmap, model, registered, scales, intrinsics,
                     hold: list[int] | None = None) -> dict | None:
        """`frames.board_frame` on calibrate's detections when it found board shots at known stage
        poses and `use_board_frame` is on; else None."""
        cfg: SfmConfig = ctx.config
        calib = ctx.upstream.get("calibrate")
        if calib is None or not calib.available:
            return None
        detections = json.loads(calib.artifact("detections").read_text())
        if not (detections.get("stage_poses") or {}):
            return None
        if not cfg.use_board_frame:
            ctx.skip_substep("stage frame from the posed board", "use_board_frame is off")
            return None
        return frames.board_frame(pycolmap, cfg, model, registered, scales, intrinsics, detections, hold=hold,
                                  say=ctx.say, skip=ctx.skip_substep)

    def _single_camera(self, ctx, index, intrinsics, intr_source, given) -> StageResult:
        """One camera: nothing to match. Its pose is the given one, else the identity (its own
        axes are the stage frame); its intrinsics the calibrated or given ones, else a guess."""
        import cv2
        import pycolmap

        (cam_id, entry), = index["cameras"].items()
        ctx.skip_substep("structure from motion", f"one camera ({cam_id}): there is no second view to match")
        if cam_id in given:
            R, t = given[cam_id]
            frame = {"kind": "stage", "metric": True, "source": "manifest",
                     "description": "stage frame of the manifest (the camera's extrinsics given)"}
            pose_source = "manifest"
        else:
            R, t = np.eye(3), np.zeros(3)
            frame = {"kind": "stage", "metric": True, "source": "camera",
                     "description": ("the one camera's own axes (OpenCV: x right, y down, z forward; camera at the "
                                     "origin): light positions and directions are read in them")}
            pose_source = "identity (no extrinsics given)"
            ctx.say("one camera without extrinsics: its own axes are the stage frame")
        w, h = entry["width"], entry["height"]
        if cam_id in intrinsics:
            intr, source = intrinsics[cam_id], intr_source[cam_id]
        else:
            f = 1.2 * max(w, h)  # COLMAP's default prior
            intr = {"fx": f, "fy": f, "cx": (w - 1) / 2, "cy": (h - 1) / 2, "distortion": [0.0] * 5}
            source = "guessed (1.2 x the image's longer side; no calibration)"
            ctx.say(f"{cam_id} has no intrinsics: guessed f = {f:.0f} px; give cameras[].intrinsics or board "
                    "photos where point lights or the view direction matter")
        images_dir = ctx.out_dir / "images"
        images_dir.mkdir()
        gray, _, scale = reconstruction.feature_image(ctx.upstream["ingest"].dir, entry, ctx.config)
        cv2.imwrite(str(images_dir / f"{cam_id}.png"), gray)
        model = reconstruction.single_image_model(pycolmap, cam_id, intr, scale, gray.shape[1], gray.shape[0], R, t)
        sparse_out = ctx.out_dir / "sparse" / "0"
        sparse_out.mkdir(parents=True)
        model.write(str(sparse_out))
        record = {"registered": True, "width": w, "height": h, **intr, "R": R.tolist(), "t": t.tolist(),
                  "center": (-R.T @ t).tolist(), "pose_source": pose_source, "intrinsics_source": source}
        cameras = {cam_id: record}
        (ctx.out_dir / "cameras.json").write_text(json.dumps({"frame": frame, "cameras": cameras}, indent=1))
        transforms = reconstruction.nerfstudio_transforms(cameras)
        (ctx.out_dir / "transforms.json").write_text(json.dumps(transforms, indent=1))
        return StageResult(artifacts={"cameras": "cameras.json", "transforms": "transforms.json",
                                      "model": "sparse/0", "images": "images"},
                           metrics={"sfm.registered": 1, "sfm.images": 1,
                                    "sfm.poses_given": int(cam_id in given)})

    # -- pieces ------------------------------------------------------------------------------

    def _intrinsics(self, ctx: StageContext) -> tuple[dict[str, dict], dict[str, str]]:
        """Per camera: calibrated intrinsics, else the manifest's (cameras with neither are absent),
        and where each came from ("calibrate" or "manifest")."""
        out, source = {}, {}
        for cam in ctx.capture.manifest.cameras:
            if cam.intrinsics is not None:
                i = cam.intrinsics
                out[cam.id] = {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
                               "distortion": (list(i.distortion) + [0.0] * 5)[:5]}
                source[cam.id] = "manifest"
        calib = ctx.upstream.get("calibrate")
        if calib is not None and calib.available:
            data = json.loads(calib.artifact("intrinsics").read_text())
            for cam_id, c in data["cameras"].items():
                out[cam_id] = {k: c[k] for k in ("fx", "fy", "cx", "cy", "distortion")}
                source[cam_id] = "manifest" if c.get("source") == "manifest" else "calibrate"
        elif calib is not None:
            ctx.skip_substep("calibrated intrinsics", f"calibrate was {calib.status}: {calib.reason}")
        return out, source

    @staticmethod
    def _ground_truth_metrics(ctx, cameras, frame) -> dict:
        gt_dir = ctx.capture.manifest.ground_truth
        rel = f"{gt_dir}/cameras.json" if gt_dir else None
        if not rel or rel not in ctx.declared_inputs:
            ctx.skip_substep("pose accuracy", "the capture has no ground-truth cameras")
            return {}
        gt = json.loads(ctx.input_path(rel).read_text())
        scene_rel = f"{gt_dir}/scene.json"
        diag = json.loads(ctx.input_path(scene_rel).read_text())["bbox_diagonal"] if scene_rel in ctx.declared_inputs else None
        out, ids = pose_errors(cameras, gt, diag, stage_frame=frame.get("kind") == "stage")
        if not out:
            ctx.skip_substep("pose accuracy", f"only {len(ids)} cameras registered (3 needed to align)")
        return out

