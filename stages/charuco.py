"""ChArUco board detection for calibration (a library module, not a stage).

It holds the OpenCV board and detector of a manifest `Board` and the other layouts a spec may
have meant; the detection of one board photo (`detect_view`: OpenCV's `detectBoard` on an 8-bit
rendering of the linear luminance, then sub-pixel refinement on the linear luminance itself and an
X-junction check of every corner); the tilt of a board judged from its markers; the geometry
checks that decide whether a photo's corners can constrain a calibration; and `View`, one photo's
detection and, once calibrated, its fit. `cfg` is the calibrate stage's `CalibrateConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from stages.imaging import to_display_u8

if TYPE_CHECKING:
    import cv2

EDGE_ON_MARKER_TILT_DEG = 65.0
"""A photo whose markers are found but give no ChArUco corner is called edge-on (not a wrong board
spec) when its markers look tilted by this much. Measured on rendered 7x5 boards (480x360 and
960x720 cameras): OpenCV 5.1's marker check drops every corner from about 70-75 deg on, while
below 65 deg the corners are found; the markers' estimate is within about 3 deg of the true tilt."""
ASYMMETRY = 0.2
"""Largest mean difference between opposite points on the ring around a corner, as a fraction of
the ring's contrast, for it to count as a chessboard X-junction."""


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


def make_detector(board, cfg) -> "cv2.aruco.CharucoDetector":
    import cv2
    charuco = cv2.aruco.CharucoParameters()
    charuco.minMarkers = cfg.adjacent_markers
    charuco.tryRefineMarkers = cfg.try_refine_markers
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel marker corners seed the corner interpolation (no measurable change in the result
    # after refine_corners on the synthetic captures).
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.CharucoDetector(board, charuco, params, cv2.aruco.RefineParameters())


def detect_view(view: View, lum: np.ndarray, board, detector, cfg) -> None:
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


def check_geometry(view: View, board, cfg) -> str | None:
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


def spec_hint(views: list[View]) -> str:
    """A hint at the manifest's board spec when no photo of the whole capture fits it."""
    if views and all(v.markers == 0 for v in views):
        return "; no ArUco marker was found in any photo: check board.dictionary in capture.yaml"
    if views and all(v.reason and "markers but no ChArUco corner" in v.reason for v in views if v.markers):
        return ("; markers were found but never fit the board: check board.squares_x/squares_y/legacy_pattern "
                "in capture.yaml")
    return ""

