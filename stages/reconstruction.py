"""COLMAP reconstruction steps of the sfm stage (a library module, not a stage).

- `feature_image`, `write_feature_images`: the 8-bit, downscaled, masked image each camera gives
  to SIFT, and the first octave SIFT starts from;
- `extraction_units`, `extract_features`: which cameras share one COLMAP camera, and SIFT
  extraction into the feature database;
- `intrinsics_refinement`: whether bundle adjustment moves the intrinsics (principal point
  included or not);
- `match`, `map_images`, `reconstruct`: pair selection (exhaustive, retrieval, sequential),
  matching, incremental or global mapping, and the retry with guided matching;
- `unmatched_images`, `rematch_unmatched`: images whose every pair came out of the matcher
  with no matches, matched again on one thread;
- `triangulate_given`: no mapping, the matches triangulated at given poses held fixed, and the
  given poses the matches contradict;
- `single_image_model`: the reconstruction of a one-camera rig;
- `colmap_camera`, `intrinsics_from_colmap`, `camera_records`, `nerfstudio_transforms`: our
  intrinsics and poses to and from COLMAP's, and the records of `cameras.json` and
  `transforms.json`.

Intrinsics are dicts of fx, fy, cx, cy (OpenCV pixel centres) and five distortion coefficients;
poses are world-to-camera (R, t) in OpenCV axes. `cfg` is the sfm stage's config.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import StageInputError

from . import poses
from .imaging import luminance, to_display_u8

PRINCIPAL_POINT = "with the principal point"
"""`refine` value: intrinsics refined by bundle adjustment, the principal point included."""


def colmap_camera(intr: dict, scale: float) -> tuple[str, list[float]]:
    """COLMAP camera model and parameters; COLMAP puts the first pixel's centre at (0.5, 0.5)."""
    fx, fy = intr["fx"] * scale, intr["fy"] * scale
    cx, cy = (intr["cx"] + 0.5) * scale, (intr["cy"] + 0.5) * scale
    k1, k2, p1, p2, k3 = (list(intr["distortion"]) + [0.0] * 5)[:5]
    if abs(k3) > 0:
        return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
    return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]


def intrinsics_from_colmap(camera, scale: float) -> dict:
    """Our intrinsics at the shot's size from a COLMAP camera of an image scaled by `scale`."""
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


def feature_image(ingest_dir: Path, entry: dict, cfg) -> tuple[np.ndarray, np.ndarray, float]:
    """The 8-bit image a camera gives to SIFT, its mask, and the scale from the shot's size
    (`entry`: the camera's record in ingest's index)."""
    import cv2
    shots = np.load(ingest_dir / entry["array"], mmap_mode="r")
    if cfg.feature_image == "median":
        image = np.median(shots, axis=0).astype(np.float32) / 65535.0
    else:
        image = shots[entry["best_shot"]].astype(np.float32) / 65535.0
    lum = luminance(image)
    del image
    mask = cv2.imread(str(ingest_dir / entry["mask"]), cv2.IMREAD_GRAYSCALE)
    scale = min(1.0, cfg.max_image_size / max(lum.shape))
    if scale < 1.0:  # averaged in linear light, then encoded
        size = (int(round(lum.shape[1] * scale)), int(round(lum.shape[0] * scale)))
        lum = cv2.resize(lum, size, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        scale = size[0] / entry["width"]
    return to_display_u8(lum), mask, scale


def write_feature_images(ingest_dir: Path, entries: dict[str, dict], cfg, images_dir: Path, masks_dir: Path,
                         threads: int) -> tuple[dict[str, float], dict[str, int]]:
    """Write every camera's feature image `images_dir/CAM.png` and its dilated mask
    `masks_dir/CAM.png.png` (COLMAP's mask naming); per camera, the scale from the shot's size
    and SIFT's first octave (`auto`: -1, the image doubled, up to `upsample_max_size`)."""
    import cv2
    from concurrent.futures import ThreadPoolExecutor

    def write(cam_id: str) -> tuple[float, int]:
        gray, mask, scale = feature_image(ingest_dir, entries[cam_id], cfg)
        cv2.imwrite(str(images_dir / f"{cam_id}.png"), gray)
        cv2.imwrite(str(masks_dir / f"{cam_id}.png.png"), cv2.dilate(mask, np.ones((9, 9), np.uint8)))
        octave = cfg.first_octave if cfg.first_octave != "auto" else \
            (-1 if max(gray.shape) <= cfg.upsample_max_size else 0)
        return scale, octave

    scales: dict[str, float] = {}
    first_octave: dict[str, int] = {}
    with ThreadPoolExecutor(max_workers=threads) as pool:  # OpenCV and NumPy release the GIL
        for cam_id, (scale, octave) in zip(entries, pool.map(write, entries)):
            scales[cam_id], first_octave[cam_id] = scale, octave
    return scales, first_octave


def extraction_units(camera_ids, intrinsics: dict[str, dict], groups: dict[str, str | None]) -> dict[str, list[str]]:
    """Extraction units, name → camera ids: a camera with intrinsics alone (its own COLMAP camera,
    OPENCV); cameras without that share a lens (`groups`, camera → intrinsics_group: one
    photographer's camera moved around) as one SIMPLE_RADIAL camera estimated from all their
    photos (unit `group NAME`); any other uncalibrated camera alone."""
    units: dict[str, list[str]] = {}
    for cam_id in camera_ids:
        shared = cam_id not in intrinsics and groups.get(cam_id) and \
            sum(1 for c, g in groups.items() if g == groups[cam_id] and c not in intrinsics) > 1
        units.setdefault(f"group {groups[cam_id]}" if shared else cam_id, []).append(cam_id)
    return units


def extract_features(pycolmap, database: Path, images_dir: Path, masks_dir: Path, units: dict[str, list[str]],
                     intrinsics: dict[str, dict], scales: dict[str, float], first_octave: dict[str, int], cfg,
                     progress=lambda it, **k: it) -> None:
    """SIFT features of every unit's images into `database`: given intrinsics held as the unit's
    camera, else one camera estimated per unit (SIMPLE_RADIAL when it has several images)."""
    for unit, cams in progress(units.items(), total=len(units), desc="features"):
        reader = pycolmap.ImageReaderOptions()
        cam_id = cams[0]
        if cam_id in intrinsics:
            reader.camera_model, params = colmap_camera(intrinsics[cam_id], scales[cam_id])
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


def intrinsics_refinement(cfg, n_calibrated: int, n_images: int, largest_shared: int) -> bool | str:
    """What bundle adjustment refines: False (intrinsics held), True (focal length and
    distortion: `refine_intrinsics`, or some camera has no calibration) or `PRINCIPAL_POINT`
    (also the principal point, when a shared lens has `principal_point_min_views` photos)."""
    refine = cfg.refine_intrinsics or n_calibrated < n_images
    if refine and cfg.principal_point_min_views and largest_shared >= cfg.principal_point_min_views:
        refine = PRINCIPAL_POINT
    return refine


def match(pycolmap, cfg, database: Path, n_images: int, guided: bool, say=print) -> None:
    """Match the database's images: exhaustive, retrieval (pairs by `retrieval.retrieval_pairs`,
    listed in `pairs.txt` beside the database) or sequential, by `cfg.matching` (`auto`:
    exhaustive up to `exhaustive_max_images`); `guided` clears earlier matches first."""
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
        say(f"matching {n_images} images (retrieval: {len(pairs)} of the {full} pairs, "
            f"{cfg.retrieval_neighbours} neighbours each{', guided' if guided else ''})")
        pycolmap.match_image_pairs(database, matching_options=matching,
                                   pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_list)),
                                   verification_options=verification, device=pycolmap.Device.cpu)
    else:
        say(f"matching {n_images} images ({mode}{', guided' if guided else ''})")
        if mode == "exhaustive":
            pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.loop_detection = False
            pairing.overlap = 10
            pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)
    rematch_unmatched(pycolmap, database, matching, verification, say)


def unmatched_images(pycolmap, database: Path) -> dict[str, list[str]]:
    """Images with keypoints whose every pair in the database holds no raw match: image name →
    the names of the images it was paired with (only images with at least one pair)."""
    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        matched = set()
        pair_ids, matches = db.read_all_matches()
        for pair_id, m in zip(pair_ids, matches):
            if len(m):
                matched.update(pycolmap.pair_id_to_image_pair(pair_id))
        out = {}
        for image_id in sorted(set(names) - matched):
            if db.num_keypoints_for_image(image_id) == 0:
                continue
            partners = [names[o] for o in sorted(names) if o != image_id and db.exists_matches(image_id, o)]
            if partners:
                out[names[image_id]] = partners
        return out
    finally:
        db.close()


def rematch_unmatched(pycolmap, database: Path, matching, verification, say=print) -> dict[str, int]:
    """Match again, on one thread, every pair of an image the matcher left with no match in any
    of its pairs (`unmatched_images`): COLMAP's multi-threaded CPU matcher once stored a rig
    camera's 15 pairs empty on a loaded machine, where a second pass matched 5 of them with 22-113
    matches. Image name → raw matches it has afterwards; empty when every image has matches."""
    lost = unmatched_images(pycolmap, database)
    if not lost:
        return {}
    pairs = sorted({tuple(sorted((name, other))) for name, others in lost.items() for other in others})
    say(f"{len(lost)} image(s) came out of matching with no match in any pair "
        f"({', '.join(Path(n).stem for n in lost)}); matching their "
        f"{len(pairs)} pairs again on one thread")
    db = pycolmap.Database.open(str(database))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for a, b in pairs:
            db.delete_matches(ids[a], ids[b])
            if db.exists_two_view_geometry(ids[a], ids[b]):
                db.delete_two_view_geometry(ids[a], ids[b])
    finally:
        db.close()
    pair_list = database.parent / "rematch_pairs.txt"
    pair_list.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    single = pycolmap.FeatureMatchingOptions(matching.todict())
    single.num_threads = 1
    pycolmap.match_image_pairs(database, matching_options=single,
                               pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_list)),
                               verification_options=verification, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(str(database))
    try:
        counts = {name: sum(len(db.read_matches(ids[name], ids[o])) for o in others if db.exists_matches(ids[name], ids[o]))
                  for name, others in lost.items()}
    finally:
        db.close()
    say("after matching again: " + ", ".join(f"{Path(n).stem} {c} matches" for n, c in counts.items()))
    return counts


def map_images(pycolmap, cfg, database: Path, images_dir: Path, out: Path, n_images: int, refine, say=print):
    """COLMAP's global or incremental mapper (`cfg.mapper`) into `out`, one thread; its models."""
    out.mkdir(parents=True, exist_ok=True)
    if cfg.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = 1  # deterministic, as for the incremental mapper
        options.random_seed = cfg.seed
        say("global mapping")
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
    say(f"incremental mapping ({'refining' if refine else 'holding'} intrinsics)")
    return pycolmap.incremental_mapping(database, images_dir, out, options)


def reconstruct(pycolmap, cfg, database: Path, images_dir: Path, work: Path, n_images: int, refine, say=print):
    """Match and map (again with guided matching if `guided_matching` asks for it, into
    `work/sparseN`); the model with the most registered images. Raises StageInputError when
    COLMAP registers no model."""
    model = None
    for guided in {"never": [False], "always": [True], "fallback": [False, True]}[cfg.guided_matching]:
        if model is not None:
            if model.num_reg_images() == n_images:
                break
            say(f"{n_images - model.num_reg_images()} cameras did not register; "
                "matching again with guided matching")
        match(pycolmap, cfg, database, n_images, guided, say)
        models = map_images(pycolmap, cfg, database, images_dir, work / f"sparse{int(guided)}", n_images, refine, say)
        best = max(models.values(), key=lambda r: r.num_reg_images()) if models else None
        if best is not None and (model is None or best.num_reg_images() > model.num_reg_images()):
            model = best
    if model is None:
        raise StageInputError("COLMAP registered no model: the views share too few features "
                              "(too little overlap or texture); add cameras or give extrinsics")
    return model


def triangulate_given(pycolmap, cfg, database: Path, images_dir: Path, work: Path,
                      given: dict[str, tuple[np.ndarray, np.ndarray]], refine, say=print):
    """Every camera's pose is given (camera id → (R, t)): the matches are triangulated at the
    given poses, held fixed (into `work/sparse_given`), and a camera whose observations
    contradict its pose is named. The model and the frame record."""
    match(pycolmap, cfg, database, len(given), False, say)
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
        say(f"WARNING: the given pose of {cam_id} disagrees with the matches ({why}); check "
            f"its extrinsics in capture.yaml")
    say(f"triangulated {model.num_points3D()} points at the given poses "
        f"(reprojection {model.compute_mean_reprojection_error():.2f} px)")
    frame = {"kind": "stage", "metric": True, "source": "manifest",
             "description": "stage frame of the manifest (every camera's extrinsics given, held fixed)",
             "given_checks": checks, "given_contradicted": bad}
    return model, frame


def registered_images(model) -> dict:
    """Camera id (the image name without `.png`) → registered pycolmap image."""
    return {model.images[i].name[:-4]: model.images[i] for i in model.reg_image_ids()}


def single_image_model(pycolmap, cam_id: str, intr: dict, scale: float, width: int, height: int,
                       R: np.ndarray, t: np.ndarray):
    """A reconstruction of one camera (`width` x `height` feature image at `scale` of the shot)
    at the world-to-camera pose (R, t); no points."""
    model = pycolmap.Reconstruction()
    model_name, params = colmap_camera(intr, scale)
    camera = pycolmap.Camera(model=model_name, width=width, height=height, params=params, camera_id=1)
    model.add_camera_with_trivial_rig(camera)
    image = pycolmap.Image(name=f"{cam_id}.png", camera_id=1, image_id=1)
    model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    return model


def camera_records(model, registered: dict, index: dict, scales: dict[str, float],
                   intrinsics: dict[str, dict]) -> dict:
    """`cameras.json`'s record of every camera in ingest's `index`: registered, size, and the
    model's intrinsics and pose (R, t, center) when registered, else the known intrinsics."""
    cameras = {}
    for cam_id, entry in index["cameras"].items():
        record = {"registered": cam_id in registered, "width": entry["width"], "height": entry["height"]}
        if cam_id in registered:
            image = registered[cam_id]
            pose = image.cam_from_world()
            R = pose.rotation.matrix()
            t = np.asarray(pose.translation)
            intr = intrinsics_from_colmap(model.cameras[image.camera_id], scales[cam_id])
            record.update(intr)
            record.update({"R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist()})
        elif cam_id in intrinsics:
            record.update(intrinsics[cam_id])
        cameras[cam_id] = record
    return cameras


def nerfstudio_transforms(cameras: dict) -> dict:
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
