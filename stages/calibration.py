"""Camera calibration from detected ChArUco corners (a library module, not a stage).

It holds the fit of one camera or shared-lens group (`calibrate_group`: `cv2.calibrateCamera`
on the group's photos, rejecting poses that make no sense, outlier photos and outlier corners,
refitting after each step); the choice of the distortion model by the corner error on photos left
out of the fit; the checks that refuse an untrustworthy result or warn about a weak one; the
comparison with ground-truth intrinsics; and the entries of `intrinsics.json` and
`detections.json`. `cfg` is the calibrate stage's `CalibrateConfig`.
"""

from __future__ import annotations

import math
import numpy as np

from stages.charuco import View, check_geometry
from stages.ground_truth import intrinsics_errors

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


class GroupRefused(Exception):
    """A camera (group) cannot be calibrated; the message says why and how to fix it."""


def calibrate_group(views: list[View], board, size: tuple[int, int], cfg, say=print,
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


def choose_model(usable: list[View], size, cfg, criteria, preferred_fit=None):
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


def _check_result(K, D, rms, sd, size, cfg, fix: str) -> str:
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
# Ground truth and output


def compare_to_ground_truth(calibrated: dict[str, dict], gt) -> dict | None:
    """The errors of the calibrated cameras' entries against the ground-truth cameras `gt` (id ->
    fx, fy, cx, cy, distortion): each camera's go into its entry as `ground_truth_errors`; returns
    the worst (focal_rel_err, principal_point_err_px, distortion_err_px), None when no calibrated
    camera has ground truth."""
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
    if not focal:
        return None
    return {"focal_rel_err": max(focal), "principal_point_err_px": max(centre),
            "distortion_err_px": max(dist) if dist else None}


def camera_entry(cid: str, group: str | None, size, result: dict, views: list[View]) -> dict:
    """A calibrated camera's entry of intrinsics.json from its group's `calibrate_group` result."""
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


def manifest_entry(cam) -> dict:
    """The intrinsics.json entry of a camera whose intrinsics the manifest gives."""
    intr = cam.intrinsics
    dist = list(intr.distortion) + [0.0] * max(0, 5 - len(intr.distortion))
    return {"source": "manifest", "group": cam.intrinsics_group, "width": cam.width, "height": cam.height,
            "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "distortion": [float(x) for x in dist],
            "rms_px": None, "views_used": [], "views_rejected": []}


def view_json(v: View) -> dict:
    """A board photo's entry of detections.json: its corners and, when used, its fitted pose."""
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


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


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


def _photos(n: int) -> str:
    return f"{n} usable board photo{'' if n == 1 else 's'}"
