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
from pipeline.errors import StageInputError
from pipeline.stage import Peer, Stage, StageContext, StageInputs, StageResult

from . import poses
from .geometry import closest_point_to_lines, umeyama
from .ground_truth import ground_truth_files, pose_errors
from .imaging import luminance, to_display_u8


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


def _colmap_camera(intr: dict, scale: float) -> tuple[str, list[float]]:
    """COLMAP camera model and parameters; COLMAP puts the first pixel's centre at (0.5, 0.5)."""
    fx, fy = intr["fx"] * scale, intr["fy"] * scale
    cx, cy = (intr["cx"] + 0.5) * scale, (intr["cy"] + 0.5) * scale
    k1, k2, p1, p2, k3 = (list(intr["distortion"]) + [0.0] * 5)[:5]
    if abs(k3) > 0:
        return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
    return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]


def _intrinsics_from_colmap(camera, scale: float) -> dict:
    p = list(camera.params)
    if camera.model_name in ("OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        dist = (p[4:8] + ([p[8]] if camera.model_name == "FULL_OPENCV" else [0.0]))
    else:  # SIMPLE_RADIAL etc.: f, cx, cy, k
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = [p[3] if len(p) > 3 else 0.0, 0.0, 0.0, 0.0, 0.0]
    return {"fx": fx / scale, "fy": fy / scale, "cx": cx / scale - 0.5, "cy": cy / scale - 0.5,
            "distortion": [float(d) for d in dist]}


PRINCIPAL_POINT = "with the principal point"
"""`refine` value: intrinsics refined by bundle adjustment, the principal point included."""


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
        import cv2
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
        scales: dict[str, float] = {}
        first_octave: dict[str, int] = {}
        names = [f"{cam_id}.png" for cam_id in index["cameras"]]

        def write_feature_image(cam_id: str) -> tuple[float, int]:
            gray, mask, scale = self._feature_image(ingest, index["cameras"][cam_id], cfg)
            cv2.imwrite(str(images_dir / f"{cam_id}.png"), gray)
            cv2.imwrite(str(masks_dir / f"{cam_id}.png.png"), cv2.dilate(mask, np.ones((9, 9), np.uint8)))
            octave = cfg.first_octave if cfg.first_octave != "auto" else \
                (-1 if max(gray.shape) <= cfg.upsample_max_size else 0)
            return scale, octave

        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=ctx.threads) as pool:  # OpenCV and NumPy release the GIL
            for cam_id, (scale, octave) in zip(index["cameras"], pool.map(write_feature_image, index["cameras"])):
                scales[cam_id], first_octave[cam_id] = scale, octave
        # Extraction units: a camera with intrinsics alone (its own COLMAP camera, OPENCV); cameras
        # without that share a lens (intrinsics_group: one photographer's camera moved around) as one
        # SIMPLE_RADIAL camera estimated from all their photos; any other uncalibrated camera alone.
        groups = {c.id: c.intrinsics_group for c in capture.manifest.cameras}
        units: dict[str, list[str]] = {}
        for cam_id in index["cameras"]:
            shared = cam_id not in intrinsics and groups.get(cam_id) and \
                sum(1 for c, g in groups.items() if g == groups[cam_id] and c not in intrinsics) > 1
            units.setdefault(f"group {groups[cam_id]}" if shared else cam_id, []).append(cam_id)
        octaves = sorted(set(first_octave.values()))
        how = {(-1,): "each image doubled first", (0,): "at each image's own resolution"}.get(
            tuple(octaves), f"doubled for images up to {cfg.upsample_max_size} px")
        longest = max(max(e["width"], e["height"]) * scales[c] for c, e in index["cameras"].items())
        ctx.say(f"SIFT on images of up to {longest:.0f} px, {how} (first_octave {cfg.first_octave})")
        for unit, cams in ctx.progress(units.items(), total=len(units), desc="features"):
            reader = pycolmap.ImageReaderOptions()
            cam_id = cams[0]
            if cam_id in intrinsics:
                reader.camera_model, params = _colmap_camera(intrinsics[cam_id], scales[cam_id])
                reader.camera_params = ",".join(f"{p:.12g}" for p in params)
            else:
                reader.camera_model = "SIMPLE_RADIAL" if len(cams) > 1 else "OPENCV"
            if cfg.use_masks:
                reader.mask_path = str(masks_dir)
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = cfg.num_threads
            extraction.sift.max_num_features = cfg.max_features
            extraction.sift.peak_threshold = cfg.peak_threshold
            extraction.sift.first_octave = first_octave[cam_id]
            mode = pycolmap.CameraMode.SINGLE if len(cams) > 1 else pycolmap.CameraMode.PER_IMAGE
            pycolmap.extract_features(database, images_dir, image_names=[f"{c}.png" for c in cams],
                                      camera_mode=mode, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
        shared_units = [u for u, cams in units.items() if len(cams) > 1]
        if shared_units:
            ctx.say(f"one lens estimated for {', '.join(f'{u} ({len(units[u])} cameras)' for u in shared_units)} "
                    "(cameras[].intrinsics_group)")
        refine = cfg.refine_intrinsics or len(intrinsics) < len(names)
        largest = max((len(units[u]) for u in shared_units), default=0)
        if refine and cfg.principal_point_min_views and largest >= cfg.principal_point_min_views:
            refine = PRINCIPAL_POINT
            ctx.say(f"the principal point of the shared lens is refined too ({largest} photos; "
                    f"principal_point_min_views = {cfg.principal_point_min_views})")
        if refine and not cfg.refine_intrinsics:
            ctx.say("some cameras have no calibration: their intrinsics are estimated by bundle adjustment")
        pose_source: dict[str, str] = {}
        if len(given) == len(names):
            model, frame = self._known_poses(pycolmap, cfg, ctx, database, images_dir, work, given, refine)
            registered = {model.images[i].name[:-4]: model.images[i] for i in model.reg_image_ids()}
            pose_source = {k: "manifest" for k in registered}
        else:
            model = self._reconstruct(pycolmap, cfg, ctx, database, images_dir, work, len(names), refine)
            registered = {model.images[i].name[:-4]: model.images[i] for i in model.reg_image_ids()}
            missing = sorted(set(index["cameras"]) - set(registered))
            if missing:
                ctx.say(f"not registered: {', '.join(missing)}")
            pose_source = {k: "sfm" for k in registered}
            frame = None
            if len(given) >= 3:
                held, frame = self._given_frame(pycolmap, cfg, ctx, model, registered, given, pose_source)
                if frame is not None:  # the posed board's corners, if any, then refine the poses too
                    board = self._board_frame(pycolmap, model, registered, scales, intrinsics, ctx, hold=held)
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
                frame = self._board_frame(pycolmap, model, registered, scales, intrinsics, ctx)
            if frame is None:
                frame = self._normalise_frame(pycolmap, model, registered, ctx)
        sparse_out = ctx.out_dir / "sparse" / "0"
        sparse_out.mkdir(parents=True)
        model.write(str(sparse_out))
        cameras = self._cameras_json(model, registered, index, scales, intrinsics)
        for cam_id, record in cameras.items():
            record["pose_source"] = pose_source.get(cam_id, "none")
            record["intrinsics_source"] = ("sfm (self-calibrated)" if cam_id not in intr_source
                                           else intr_source[cam_id] + (", refined by sfm" if cfg.refine_intrinsics else ""))
        (ctx.out_dir / "cameras.json").write_text(json.dumps({"frame": frame, "cameras": cameras}, indent=1))
        (ctx.out_dir / "transforms.json").write_text(json.dumps(_nerfstudio(cameras), indent=1))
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

    @staticmethod
    def _feature_image(ingest, entry: dict, cfg: SfmConfig) -> tuple[np.ndarray, np.ndarray, float]:
        """The 8-bit image a camera gives to SIFT, its mask, and the scale from the shot's size."""
        import cv2
        shots = np.load(ingest.dir / entry["array"], mmap_mode="r")
        if cfg.feature_image == "median":
            image = np.median(shots, axis=0).astype(np.float32) / 65535.0
        else:
            image = shots[entry["best_shot"]].astype(np.float32) / 65535.0
        lum = luminance(image)
        del image
        mask = cv2.imread(str(ingest.dir / entry["mask"]), cv2.IMREAD_GRAYSCALE)
        scale = min(1.0, cfg.max_image_size / max(lum.shape))
        if scale < 1.0:  # averaged in linear light, then encoded
            size = (int(round(lum.shape[1] * scale)), int(round(lum.shape[0] * scale)))
            lum = cv2.resize(lum, size, interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
            scale = size[0] / entry["width"]
        return to_display_u8(lum), mask, scale

    def _reconstruct(self, pycolmap, cfg, ctx, database, images_dir, work, n_images: int, refine: bool):
        """Match and map (again with guided matching if `guided_matching` asks for it); the model
        with the most registered images."""
        model = None
        for guided in {"never": [False], "always": [True], "fallback": [False, True]}[cfg.guided_matching]:
            if model is not None:
                if model.num_reg_images() == n_images:
                    break
                ctx.say(f"{n_images - model.num_reg_images()} cameras did not register; "
                        "matching again with guided matching")
            self._match(pycolmap, cfg, ctx, database, n_images, guided)
            models = self._map(pycolmap, cfg, ctx, database, images_dir, work / f"sparse{int(guided)}", n_images, refine)
            best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
            if best is not None and (model is None or best.num_reg_images() > model.num_reg_images()):
                model = best
        if model is None:
            raise StageInputError("COLMAP registered no model: the views share too few features "
                                  "(too little overlap or texture); add cameras or give extrinsics")
        return model

    def _known_poses(self, pycolmap, cfg, ctx, database, images_dir, work, given, refine):
        """Every camera's pose is given: no mapping; the matches are triangulated at the given
        poses (held fixed), and a camera whose observations contradict its pose is named."""
        ctx.skip_substep("mapping", "the manifest gives extrinsics for every camera; matches are only "
                                    "triangulated at those poses")
        self._match(pycolmap, cfg, ctx, database, len(given), False)
        model = poses.model_from_poses(pycolmap, database, {f"{k}.png": v for k, v in given.items()})
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = 1
        options.random_seed = cfg.seed
        out = work / "sparse_given"
        out.mkdir(parents=True, exist_ok=True)
        model = pycolmap.triangulate_points(model, database, images_dir, out, options=options,
                                            refine_intrinsics=bool(refine))
        checks = {model.images[i].name[:-4]: c for i, c in poses.image_residuals(model).items()}
        bad = poses.contradicted(checks)
        for cam_id, why in sorted(bad.items()):
            ctx.say(f"WARNING: the given pose of {cam_id} disagrees with the matches ({why}); check "
                    f"its extrinsics in capture.yaml")
        ctx.say(f"triangulated {model.num_points3D()} points at the given poses "
                f"(reprojection {model.compute_mean_reprojection_error():.2f} px)")
        frame = {"kind": "stage", "metric": True, "source": "manifest",
                 "description": "stage frame of the manifest (every camera's extrinsics given, held fixed)",
                 "given_checks": checks, "given_contradicted": bad}
        return model, frame

    def _given_frame(self, pycolmap, cfg, ctx, model, registered, given, pose_source):
        """Some cameras' poses are given: the model goes onto them by a similarity that leaves out
        given poses it contradicts, and the agreeing given poses replace the fitted ones. Returns
        the ids of the images to hold fixed in the adjustment that follows, and the frame record;
        (None, None) when fewer than 3 cameras with given poses registered."""
        shared = {k: v for k, v in given.items() if k in registered}
        if len(shared) < 3:
            ctx.skip_substep("frame from the given extrinsics",
                             f"only {len(shared)} of the {len(given)} cameras with given extrinsics registered")
            return None, None
        centres = {k: registered[k].projection_center() for k in shared}
        rotations = {k: registered[k].cam_from_world().rotation.matrix() for k in shared}
        fit = poses.fit_to_given(centres, rotations, shared, cfg.given_max_deg, cfg.given_max_rel)
        model.transform(pycolmap.Sim3d(fit.scale, pycolmap.Rotation3d(fit.rotation), fit.translation))
        for k in fit.rejected:
            r = fit.residuals[k]
            ctx.say(f"WARNING: the given pose of {k} disagrees with the SfM fit by {r['rot_deg']:.2f}° and "
                    f"{r['center']:.4g} {ctx.capture.manifest.length_unit} ({r['center_rel']:.1%} of the rig); "
                    "it is not used: check its extrinsics in capture.yaml")
        kept = [k for k in sorted(shared) if k not in fit.rejected]
        if len(kept) < 3:
            ctx.skip_substep("frame from the given extrinsics",
                             f"only {len(kept)} of the {len(shared)} registered cameras' given poses agree with the "
                             "SfM fit (3 needed)")
            return None, None
        for k in kept:
            poses.set_pose(pycolmap, model, registered[k].image_id, *shared[k])
            pose_source[k] = "manifest, refined by sfm" if cfg.refine_given_poses else "manifest"
        held = [] if cfg.refine_given_poses else [registered[k].image_id for k in kept]
        worst = max(fit.residuals.values(), key=lambda r: r["rot_deg"])
        ctx.say(f"stage frame from {len(kept)} given poses ({'refined' if cfg.refine_given_poses else 'held fixed'}); "
                f"given against fitted: median {np.median([r['rot_deg'] for r in fit.residuals.values()]):.3f}°, "
                f"worst {worst['rot_deg']:.3f}°, centres median "
                f"{np.median([r['center_rel'] for r in fit.residuals.values()]):.2%} of the rig")
        return held, {"kind": "stage", "metric": True, "source": "manifest",
                "description": (f"stage frame of the manifest: SfM fitted to {len(fit.used)} given poses, "
                                f"{len(kept)} held {'as starting values' if cfg.refine_given_poses else 'fixed'}"),
                "given_residuals": fit.residuals, "given_rejected": fit.rejected,
                "scale": fit.scale, "rotation": fit.rotation.tolist(), "translation": fit.translation.tolist()}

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
        gray, _, scale = self._feature_image(ctx.upstream["ingest"], entry, ctx.config)
        cv2.imwrite(str(images_dir / f"{cam_id}.png"), gray)
        model = pycolmap.Reconstruction()
        model_name, params = _colmap_camera(intr, scale)
        camera = pycolmap.Camera(model=model_name, width=gray.shape[1], height=gray.shape[0], params=params,
                                 camera_id=1)
        model.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=f"{cam_id}.png", camera_id=1, image_id=1)
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        sparse_out = ctx.out_dir / "sparse" / "0"
        sparse_out.mkdir(parents=True)
        model.write(str(sparse_out))
        record = {"registered": True, "width": w, "height": h, **intr, "R": R.tolist(), "t": t.tolist(),
                  "center": (-R.T @ t).tolist(), "pose_source": pose_source, "intrinsics_source": source}
        cameras = {cam_id: record}
        (ctx.out_dir / "cameras.json").write_text(json.dumps({"frame": frame, "cameras": cameras}, indent=1))
        (ctx.out_dir / "transforms.json").write_text(json.dumps(_nerfstudio(cameras), indent=1))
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
    def _match(pycolmap, cfg, ctx, database, n_images: int, guided: bool) -> None:
        if guided:  # start from a clean slate: guided matching re-verifies every pair
            db = pycolmap.Database.open(str(database))
            db.clear_matches()
            db.clear_two_view_geometries()
            db.close()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = cfg.num_threads
        matching.guided_matching = guided
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = cfg.seed  # fixed: the same answer for any number of threads
        mode = cfg.matching
        if mode == "auto":
            mode = "exhaustive" if n_images <= cfg.exhaustive_max_images else "retrieval"
        if mode == "retrieval":
            from .retrieval import retrieval_pairs

            db = pycolmap.Database.open(str(database))
            images = sorted(db.read_all_images(), key=lambda im: im.image_id)
            descriptors = [np.asarray(db.read_descriptors(im.image_id).data) for im in images]
            db.close()
            pairs = retrieval_pairs(descriptors, cfg.retrieval_neighbours, seed=cfg.seed)
            pair_list = database.parent / "pairs.txt"
            pair_list.write_text("".join(f"{images[i].name} {images[j].name}\n" for i, j in pairs))
            full = n_images * (n_images - 1) // 2
            ctx.say(f"matching {n_images} images (retrieval: {len(pairs)} of the {full} pairs, "
                    f"{cfg.retrieval_neighbours} neighbours each{', guided' if guided else ''})")
            pycolmap.match_image_pairs(database, matching_options=matching,
                                       pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_list)),
                                       verification_options=verification, device=pycolmap.Device.cpu)
            return
        ctx.say(f"matching {n_images} images ({mode}{', guided' if guided else ''})")
        if mode == "exhaustive":
            pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.loop_detection = False
            pairing.overlap = 10
            pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)

    @staticmethod
    def _map(pycolmap, cfg, ctx, database, images_dir, out, n_images, refine):
        out.mkdir(parents=True, exist_ok=True)
        if cfg.mapper == "global":
            options = pycolmap.GlobalPipelineOptions()
            options.num_threads = 1  # deterministic, as for the incremental mapper
            options.random_seed = cfg.seed
            ctx.say("global mapping")
            return pycolmap.global_mapping(database, images_dir, out, options)
        options = pycolmap.IncrementalPipelineOptions()
        # One thread: a second one made mapping no faster on 11 real 6 MP photos, and a cache
        # needs one answer per key. COLMAP's bundle-adjustment schedule is kept: fewer local
        # iterations and global adjustments mapped 6 MP photos 40 % faster but broke tiny seed 4
        # (16 of 16 registered, 10.6° median error).
        options.num_threads = 1
        options.random_seed = cfg.seed
        options.min_model_size = min(3, n_images)
        options.mapper.abs_pose_min_num_inliers = cfg.min_inliers
        options.mapper.init_min_num_inliers = max(2 * cfg.min_inliers, 30)
        options.ba_refine_focal_length = bool(refine)
        options.ba_refine_extra_params = bool(refine)
        options.ba_refine_principal_point = refine == PRINCIPAL_POINT
        options.mapper.abs_pose_refine_focal_length = bool(refine)
        options.mapper.abs_pose_refine_extra_params = bool(refine)
        ctx.say(f"incremental mapping ({'refining' if refine else 'holding'} intrinsics)")
        return pycolmap.incremental_mapping(database, images_dir, out, options)

    def _board_frame(self, pycolmap, model, registered, scales, intrinsics, ctx,
                     hold: list[int] | None = None) -> dict | None:
        """Put the model in the stage frame, metric, from board shots at known stage poses (with
        `hold`, the model is in the stage frame already and those images' poses stay fixed).

        Each posed board corner is a control point with known stage coordinates. A Sim3 from the
        cameras' SfM centres to their PnP centres against those points gives the frame; a bundle
        adjustment with the control points held constant then refines every pose: the corners span
        the image, which the garment's features do not, and that pins the rotation-translation
        trade-off a narrow field of view leaves loose. None when fewer than 3 registered cameras
        see a posed board."""
        import cv2
        cfg: SfmConfig = ctx.config
        calib = ctx.upstream.get("calibrate")
        if calib is None or not calib.available:
            return None
        detections = json.loads(calib.artifact("detections").read_text())
        board_poses = detections.get("stage_poses") or {}
        if not board_poses:
            return None
        if not cfg.use_board_frame:
            ctx.skip_substep("stage frame from the posed board", "use_board_frame is off")
            return None
        views: dict[str, list[tuple[np.ndarray, np.ndarray, list[str]]]] = {}
        for shot in detections["shots"]:
            pose_id = shot.get("board_pose")
            if pose_id is None or not shot["used"] or shot["camera"] not in registered or len(shot["ids"]) < 4:
                continue
            R, t = np.array(board_poses[pose_id]["R"]), np.array(board_poses[pose_id]["t"])
            stage_xyz = np.array(shot["object_points"]) @ R.T + t
            keys = [f"{pose_id}/{i}" for i in shot["ids"]]
            views.setdefault(shot["camera"], []).append((np.array(shot["image_points"]), stage_xyz, keys))
        pnp_centres = {}
        for cam_id, obs in views.items():
            pixels = np.concatenate([o[0] for o in obs])
            xyz = np.concatenate([o[1] for o in obs])
            if len(pixels) < 6 or cam_id not in intrinsics:
                continue
            c = intrinsics[cam_id]
            K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
            ok, rvec, tvec = cv2.solvePnP(xyz, pixels, K, np.array(c["distortion"], np.float64),
                                          flags=cv2.SOLVEPNP_ITERATIVE)
            if ok:
                R_cw, _ = cv2.Rodrigues(rvec)
                pnp_centres[cam_id] = -R_cw.T @ tvec.ravel()
        if len(pnp_centres) < 3:
            ctx.skip_substep("stage frame from the posed board",
                             f"only {len(pnp_centres)} registered cameras see a board at a known stage pose (3 needed)")
            return None
        ids = sorted(pnp_centres)
        src = np.array([registered[k].projection_center() for k in ids])
        dst = np.array([pnp_centres[k] for k in ids])
        if hold is None:
            s, R, t = umeyama(src, dst)
            model.transform(pycolmap.Sim3d(float(s), pycolmap.Rotation3d(R), t))
        else:  # already in the stage frame (given poses): no similarity
            s, R, t = 1.0, np.eye(3), np.zeros(3)
        fit_residual = np.linalg.norm((s * (R @ src.T)).T + t - dst, axis=1)

        # Control points: one per (stage pose, corner id), observed by every camera that saw it.
        tracks: dict[str, list[tuple[int, np.ndarray]]] = {}
        xyz_of: dict[str, np.ndarray] = {}
        for cam_id, obs in views.items():
            image = registered[cam_id]
            scale = scales[cam_id]
            for pixels, xyz, keys in obs:
                for uv, X, key in zip(pixels, xyz, keys):
                    image.points2D.append(pycolmap.Point2D(np.asarray((uv + 0.5) * scale, np.float64)))
                    tracks.setdefault(key, []).append((image.image_id, image.num_points2D() - 1))
                    xyz_of[key] = X
        def duplicate(image_id: int, idx: int) -> tuple[int, int]:
            image = model.images[image_id]
            image.points2D.append(pycolmap.Point2D(np.asarray(image.points2D[idx].xy, np.float64)))
            return image_id, image.num_points2D() - 1

        n_obs = sum(len(e) for e in tracks.values())
        for key, elements in tracks.items():
            if len(elements) == 1:  # COLMAP's adjustment needs tracks of 2+: a corner one camera saw
                elements.append(duplicate(*elements[0]))  # counts twice (for that camera only)
        control = []
        for key, elements in tracks.items():
            track = pycolmap.Track()
            for image_id, idx in elements:
                track.add_element(image_id, idx)
            control.append(model.add_point3D(xyz_of[key], track))
        # COLMAP's adjustment weighs every observation alike; a corner is located ~5x more
        # precisely than a SIFT keypoint, so each control observation enters `control_weight`
        # times (as copies: weighted least squares through replication).
        replicas = []
        for _ in range(cfg.control_weight - 1):
            for key, elements in tracks.items():
                track = pycolmap.Track()
                for image_id, idx in elements:
                    track.add_element(*duplicate(image_id, idx))
                replicas.append(model.add_point3D(xyz_of[key], track))
        before = self._control_rms(model, control)
        poses.hold_poses(pycolmap, model, hold or (), cfg.refine_intrinsics, control + replicas, max_iterations=200)
        after = self._control_rms(model, control)
        for pid in control + replicas:  # the board is not part of the scene: keep it out of the sparse model
            model.delete_point3D(pid)
        ctx.say(f"stage frame from the posed board: {len(views)} cameras, {len(control)} corners "
                f"({n_obs} observations); PnP fit {np.median(fit_residual) * 1000:.1f} mm median; "
                f"corner reprojection {before:.3f} px → {after:.3f} px after adjustment")
        return {"kind": "stage", "metric": True,
                "description": (f"stage frame of the manifest from {len(views)} cameras' shots of the board at "
                                f"known stage poses ({len(control)} control corners), metric"),
                "cameras_seeing_board": len(views), "control_points": len(control),
                "control_reproj_px_before": before, "control_reproj_px_after": after,
                "pnp_fit_median": float(np.median(fit_residual)),
                "scale": float(s), "rotation": R.tolist(), "translation": list(map(float, t))}

    @staticmethod
    def _control_rms(model, point_ids) -> float:
        errors = [e for _, e in poses.reprojection_errors(model, point_ids)]
        return float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan")

    @staticmethod
    def _normalise_frame(pycolmap, model, registered, ctx) -> dict:
        """Move the model into an upright frame centred where the optical axes meet, scaled to unit
        mean camera distance (no stage frame: neither 3+ given poses nor a posed board)."""
        ids = list(registered)
        centres = np.array([registered[k].projection_center() for k in ids])
        rotations = np.array([registered[k].cam_from_world().rotation.matrix() for k in ids])
        s, R, t = normalised_frame(centres, rotations)
        description = ("upright (+z = mean camera up), centred where the optical axes meet, "
                       "unit = mean camera distance; not metric")
        ctx.say("no stage frame in the manifest: poses are in a normalised frame (" + description + ")")
        model.transform(pycolmap.Sim3d(float(s), pycolmap.Rotation3d(R), t))
        return {"kind": "normalised", "metric": False, "description": description, "scale": float(s),
                "rotation": R.tolist(), "translation": list(map(float, t))}

    @staticmethod
    def _cameras_json(model, registered, index, scales, intrinsics) -> dict:
        cameras = {}
        for cam_id, entry in index["cameras"].items():
            record = {"registered": cam_id in registered, "width": entry["width"], "height": entry["height"]}
            if cam_id in registered:
                image = registered[cam_id]
                pose = image.cam_from_world()
                R = pose.rotation.matrix()
                t = np.asarray(pose.translation)
                intr = _intrinsics_from_colmap(model.cameras[image.camera_id], scales[cam_id])
                record.update(intr)
                record.update({"R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist()})
            elif cam_id in intrinsics:
                record.update(intrinsics[cam_id])
            cameras[cam_id] = record
        return cameras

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


def normalised_frame(centres: np.ndarray, rotations: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t), X' = s R X + t, into the upright frame of a rig without a stage frame:
    +z = the cameras' mean up (−R[1]), origin where the optical axes (R[2]) meet, x towards the
    first camera's horizontal offset from there (towards the camera with the largest one when the
    first sits at the centre or straight above or below it, e.g. an overhead camera), unit = mean
    camera distance. Raises StageInputError when the rig fixes no such frame (every camera at one
    centre, or ups that cancel)."""
    centres = np.asarray(centres, np.float64)
    rotations = np.asarray(rotations, np.float64)
    centre = closest_point_to_lines(centres, rotations[:, 2]) if len(centres) >= 2 else centres.mean(axis=0)
    spread = float(np.mean(np.linalg.norm(centres - centre, axis=1)))
    up = -rotations[:, 1].mean(axis=0)
    up_norm = float(np.linalg.norm(up))
    if not (np.isfinite(spread) and spread > 1e-9 * max(1.0, float(np.abs(centres).max()))):
        raise StageInputError("sfm: the registered cameras share one centre (no baseline), so the model has no "
                              "scale or frame; photograph from several positions or give extrinsics")
    if not (np.isfinite(up_norm) and up_norm > 1e-6):
        raise StageInputError("sfm: the registered cameras' up directions cancel out, so no upright frame "
                              "exists; give extrinsics for 3+ cameras or a posed board")
    up /= up_norm
    offsets = centres - centre
    offsets -= np.outer(offsets @ up, up)
    lengths = np.linalg.norm(offsets, axis=1)
    # The first camera's direction unless it (nearly) sits on the vertical through the centre.
    k = 0 if lengths[0] > 1e-6 * spread else int(np.argmax(lengths))
    if lengths[k] > 1e-6 * spread:
        x = offsets[k] / lengths[k]
    else:  # every camera on the vertical line: any horizontal axis will do
        x = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
        x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(up, x), up])  # rows: new axes in old coordinates
    s = 1.0 / spread
    return s, R, -s * R @ centre


def _nerfstudio(cameras: dict) -> dict:
    """transforms.json as nerfstudio reads it: camera-to-world in OpenGL axes, per-frame intrinsics."""
    frames = []
    for cam_id, c in cameras.items():
        if not c["registered"]:
            continue
        w2c = np.eye(4)
        w2c[:3, :3] = np.array(c["R"])
        w2c[:3, 3] = np.array(c["t"])
        c2w = np.linalg.inv(w2c)
        c2w[:3, 1:3] *= -1  # OpenCV (y down, z forward) → OpenGL (y up, z back)
        k1, k2, p1, p2 = c["distortion"][:4]
        frames.append({"file_path": f"images/{cam_id}.png", "transform_matrix": c2w.tolist(),
                       "fl_x": c["fx"], "fl_y": c["fy"], "cx": c["cx"] + 0.5, "cy": c["cy"] + 0.5,
                       "w": c["width"], "h": c["height"], "k1": k1, "k2": k2, "p1": p1, "p2": p2})
    return {"camera_model": "OPENCV", "frames": frames}
