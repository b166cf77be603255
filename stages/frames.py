"""The world frame of an sfm model (a library module, not a stage): which similarity puts a
pycolmap reconstruction into the stage frame, or into a normalised one when there is none.

- `given_frame`: onto 3+ given camera poses, leaving out given poses the model contradicts;
- `board_frame`: onto the stage frame of board shots at known stage poses, the board corners
  then held as control points in a bundle adjustment that refines every pose;
- `normalise_frame`, `normalised_frame`: upright, centred where the optical axes meet, unit mean
  camera distance (not metric).

Each transforms the model in place and returns the frame record that `cameras.json` keeps (kind,
metric, description, the similarity and how well it fits). `registered` maps camera ids to the
model's registered images; `cfg` is the sfm stage's config.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import StageInputError

from . import poses
from .geometry import closest_point_to_lines, umeyama


def given_frame(pycolmap, cfg, model, registered: dict, given: dict[str, tuple[np.ndarray, np.ndarray]],
                length_unit: str, say=print, skip=lambda substep, reason: None):
    """Some cameras' poses are given (camera id → (R, t)): the model goes onto them by a
    similarity that leaves out given poses it contradicts, and the agreeing given poses replace
    the fitted ones. Returns the ids of the images to hold fixed in the adjustment that follows,
    the frame record and the `pose_source` of the cameras whose given pose was taken;
    (None, None, {}) when fewer than 3 cameras with given poses registered or agree."""
    shared = {k: v for k, v in given.items() if k in registered}
    if len(shared) < 3:
        skip("frame from the given extrinsics",
             f"only {len(shared)} of the {len(given)} cameras with given extrinsics registered")
        return None, None, {}
    centres = {k: registered[k].projection_center() for k in shared}
    rotations = {k: registered[k].cam_from_world().rotation.matrix() for k in shared}
    fit = poses.fit_to_given(centres, rotations, shared, cfg.given_max_deg, cfg.given_max_rel)
    model.transform(pycolmap.Sim3d(fit.scale, pycolmap.Rotation3d(fit.rotation), fit.translation))
    for k in fit.rejected:
        r = fit.residuals[k]
        say(f"WARNING: the given pose of {k} disagrees with the SfM fit by {r['rot_deg']:.2f}° and "
            f"{r['center']:.4g} {length_unit} ({r['center_rel']:.1%} of the rig); "
            "it is not used: check its extrinsics in capture.yaml")
    kept = [k for k in sorted(shared) if k not in fit.rejected]
    if len(kept) < 3:
        skip("frame from the given extrinsics",
             f"only {len(kept)} of the {len(shared)} registered cameras' given poses agree with the "
             "SfM fit (3 needed)")
        return None, None, {}
    sources = {}
    for k in kept:
        poses.set_pose(pycolmap, model, registered[k].image_id, *shared[k])
        sources[k] = "manifest, refined by sfm" if cfg.refine_given_poses else "manifest"
    held = [] if cfg.refine_given_poses else [registered[k].image_id for k in kept]
    worst = max(fit.residuals.values(), key=lambda r: r["rot_deg"])
    say(f"stage frame from {len(kept)} given poses ({'refined' if cfg.refine_given_poses else 'held fixed'}); "
        f"given against fitted: median {np.median([r['rot_deg'] for r in fit.residuals.values()]):.3f}°, "
        f"worst {worst['rot_deg']:.3f}°, centres median "
        f"{np.median([r['center_rel'] for r in fit.residuals.values()]):.2%} of the rig")
    frame = {"kind": "stage", "metric": True, "source": "manifest",
             "description": (f"stage frame of the manifest: SfM fitted to {len(fit.used)} given poses, "
                             f"{len(kept)} held {'as starting values' if cfg.refine_given_poses else 'fixed'}"),
             "given_residuals": fit.residuals, "given_rejected": fit.rejected,
             "scale": fit.scale, "rotation": fit.rotation.tolist(), "translation": fit.translation.tolist()}
    return held, frame, sources


def board_views(detections: dict, registered: dict) -> dict[str, list[tuple[np.ndarray, np.ndarray, list[str]]]]:
    """Per registered camera, its used board shots at a known stage pose (4+ corners) from
    calibrate's detections: (pixels, stage coordinates, corner keys `POSE/ID`) per shot."""
    board_poses = detections.get("stage_poses") or {}
    views: dict[str, list[tuple[np.ndarray, np.ndarray, list[str]]]] = {}
    for shot in detections["shots"]:
        pose_id = shot.get("board_pose")
        if pose_id is None or not shot["used"] or shot["camera"] not in registered or len(shot["ids"]) < 4:
            continue
        R, t = np.array(board_poses[pose_id]["R"]), np.array(board_poses[pose_id]["t"])
        stage_xyz = np.array(shot["object_points"]) @ R.T + t
        keys = [f"{pose_id}/{i}" for i in shot["ids"]]
        views.setdefault(shot["camera"], []).append((np.array(shot["image_points"]), stage_xyz, keys))
    return views


def pnp_centres(views: dict, intrinsics: dict[str, dict]) -> dict[str, np.ndarray]:
    """Stage-frame centre of every camera with intrinsics and 6+ board corners, by PnP."""
    import cv2
    out = {}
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
            out[cam_id] = -R_cw.T @ tvec.ravel()
    return out


def board_frame(pycolmap, cfg, model, registered: dict, scales: dict[str, float], intrinsics: dict[str, dict],
                detections: dict, hold: list[int] | None = None, say=print,
                skip=lambda substep, reason: None) -> dict | None:
    """Put the model in the stage frame, metric, from board shots at known stage poses
    (calibrate's `detections`; with `hold`, the model is in the stage frame already and those
    images' poses stay fixed).

    Each posed board corner is a control point with known stage coordinates. A Sim3 from the
    cameras' SfM centres to their PnP centres against those points gives the frame; a bundle
    adjustment with the control points held constant then refines every pose: the corners span
    the image, which the garment's features do not, and that pins the rotation-translation
    trade-off a narrow field of view leaves loose. None when fewer than 3 registered cameras
    see a posed board."""
    views = board_views(detections, registered)
    centres = pnp_centres(views, intrinsics)
    if len(centres) < 3:
        skip("stage frame from the posed board",
             f"only {len(centres)} registered cameras see a board at a known stage pose (3 needed)")
        return None
    ids = sorted(centres)
    src = np.array([registered[k].projection_center() for k in ids])
    dst = np.array([centres[k] for k in ids])
    if hold is None:
        s, R, t = umeyama(src, dst)
        model.transform(pycolmap.Sim3d(float(s), pycolmap.Rotation3d(R), t))
    else:  # already in the stage frame (given poses): no similarity
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    fit_residual = np.linalg.norm((s * (R @ src.T)).T + t - dst, axis=1)

    # Control points: one per (stage pose, corner id), observed by every camera that saw it.
    tracks: dict[str, list[tuple[int, int]]] = {}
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
    before = control_rms(model, control)
    poses.hold_poses(pycolmap, model, hold or (), cfg.refine_intrinsics, control + replicas, max_iterations=200)
    after = control_rms(model, control)
    for pid in control + replicas:  # the board is not part of the scene: keep it out of the sparse model
        model.delete_point3D(pid)
    say(f"stage frame from the posed board: {len(views)} cameras, {len(control)} corners "
        f"({n_obs} observations); PnP fit {np.median(fit_residual) * 1000:.1f} mm median; "
        f"corner reprojection {before:.3f} px → {after:.3f} px after adjustment")
    return {"kind": "stage", "metric": True,
            "description": (f"stage frame of the manifest from {len(views)} cameras' shots of the board at "
                            f"known stage poses ({len(control)} control corners), metric"),
            "cameras_seeing_board": len(views), "control_points": len(control),
            "control_reproj_px_before": before, "control_reproj_px_after": after,
            "pnp_fit_median": float(np.median(fit_residual)),
            "scale": float(s), "rotation": R.tolist(), "translation": list(map(float, t))}


def control_rms(model, point_ids) -> float:
    """RMS reprojection error, px, of the observations of the 3D points `point_ids`."""
    errors = [e for _, e in poses.reprojection_errors(model, point_ids)]
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan")


NORMALISED_DESCRIPTION = ("upright (+z = mean camera up), centred where the optical axes meet, "
                          "unit = mean camera distance; not metric")
"""What the normalised frame is, as `cameras.json` and the stage's log say it."""


def normalise_frame(pycolmap, model, registered: dict) -> dict:
    """Move the model into an upright frame centred where the optical axes meet, scaled to unit
    mean camera distance (no stage frame: neither 3+ given poses nor a posed board); the frame
    record."""
    ids = list(registered)
    centres = np.array([registered[k].projection_center() for k in ids])
    rotations = np.array([registered[k].cam_from_world().rotation.matrix() for k in ids])
    s, R, t = normalised_frame(centres, rotations)
    model.transform(pycolmap.Sim3d(float(s), pycolmap.Rotation3d(R), t))
    return {"kind": "normalised", "metric": False, "description": NORMALISED_DESCRIPTION, "scale": float(s),
            "rotation": R.tolist(), "translation": list(map(float, t))}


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
