"""ChArUco calibration shots rendered through each camera's lens model.

The board is OpenCV's own ChArUco image (so real detectors apply), mapped onto a plane posed
in front of the camera, supersampled, lit unevenly, and exposed through the same sensor model
as the garment shots. Board frame: x right, y down along the printed image, z into the board.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .rig import Camera, project, supersample_rays

BACKGROUND = 0.015
"""Radiance of the dark stage behind the board."""
PAPER = 0.82
INK = 0.035


@dataclass(frozen=True)
class BoardSpec:
    squares_x: int = 7
    squares_y: int = 5
    square_size: float = 0.08
    marker_size: float = 0.056
    dictionary: str = "DICT_4X4_50"

    def opencv_board(self) -> "cv2.aruco.CharucoBoard":
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_size, self.marker_size,
                                      dictionary)

    @property
    def size(self) -> tuple[float, float]:
        return self.squares_x * self.square_size, self.squares_y * self.square_size

    def to_manifest(self) -> dict:
        return {"type": "charuco", "squares_x": self.squares_x, "squares_y": self.squares_y,
                "square_size": self.square_size, "marker_size": self.marker_size, "dictionary": self.dictionary}


class BoardTexture:
    """The printed board as a high-resolution reflectance image with a white paper margin."""

    PIXELS_PER_M = 4000.0
    MARGIN = 0.02
    """White paper around the pattern (m)."""

    def __init__(self, spec: BoardSpec):
        self.spec = spec
        w, h = spec.size
        image = spec.opencv_board().generateImage((int(round(w * self.PIXELS_PER_M)), int(round(h * self.PIXELS_PER_M))),
                                                 marginSize=0, borderBits=1)
        self.reflectance = np.where(image > 127, PAPER, INK).astype(np.float32)

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Reflectance at board coordinates (m), bilinear; paper outside the pattern, NaN off the sheet."""
        w, h = self.spec.size
        ppm = self.PIXELS_PER_M
        n = len(x)
        cols = 1024  # cv2.remap wants maps under 32767 per side
        rows = -(-n // cols)
        map_x = np.full(rows * cols, -1.0, dtype=np.float32)
        map_y = np.full(rows * cols, -1.0, dtype=np.float32)
        map_x[:n] = x * ppm - 0.5
        map_y[:n] = y * ppm - 0.5
        value = cv2.remap(self.reflectance, map_x.reshape(rows, cols), map_y.reshape(rows, cols), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=PAPER).reshape(-1)[:n].astype(np.float64)
        on_sheet = (x > -self.MARGIN) & (x < w + self.MARGIN) & (y > -self.MARGIN) & (y < h + self.MARGIN)
        return np.where(on_sheet, value, np.nan)


def random_board_pose(rng: np.random.Generator, cam: Camera, spec: BoardSpec, k: int, count: int):
    """Board-to-camera (R, t): 0.8–1.4 m away, tilted up to ±40°, spread over the image so that
    the corners of the frame (where distortion is strongest) are covered."""
    w, h = spec.size
    distance = rng.uniform(0.7, 1.1)
    ax, ay = np.radians(rng.uniform(-35, 35)), np.radians(rng.uniform(-35, 35))
    az = np.radians(rng.uniform(-20, 20))
    rx, _ = cv2.Rodrigues(np.array([ax, 0.0, 0.0]))
    ry, _ = cv2.Rodrigues(np.array([0.0, ay, 0.0]))
    rz, _ = cv2.Rodrigues(np.array([0.0, 0.0, az]))
    R = rz @ ry @ rx
    # Aim the board centre at a point spread over the frame (cycling through the image regions).
    grid = [(0.5, 0.5), (0.3, 0.3), (0.7, 0.3), (0.3, 0.7), (0.7, 0.7), (0.5, 0.35), (0.5, 0.65), (0.35, 0.5),
            (0.65, 0.5), (0.5, 0.5), (0.4, 0.4), (0.6, 0.6)]
    gx, gy = grid[k % len(grid)]
    gx += rng.normal(0, 0.03)
    gy += rng.normal(0, 0.03)
    ray = np.array([(gx * cam.width - cam.K[0, 2]) / cam.K[0, 0], (gy * cam.height - cam.K[1, 2]) / cam.K[1, 1], 1.0])
    centre = ray / np.linalg.norm(ray) * distance
    t = centre - R @ np.array([w / 2, h / 2, 0.0])
    return R, t


def render_board(cam: Camera, texture: BoardTexture, R_bc: np.ndarray, t_bc: np.ndarray, ss: int,
                 rng: np.random.Generator) -> np.ndarray:
    """Linear radiance image (H, W, 3) of the board seen by `cam` (pose board→camera).

    Adaptive supersampling: one sample per pixel first; the pixels where the print changes
    within a pixel's reach (edges of squares and markers, the sheet's border) get ss x ss
    samples. Elsewhere the image is smooth (paper or ink under soft light), so one sample is exact
    to the light's curvature."""
    h, w = cam.height, cam.width
    gx, gy = rng.uniform(-0.25, 0.25, size=2)
    pixels = _board_pixels(cam, texture, R_bc, t_bc)
    image = np.full(h * w, BACKGROUND)
    centre = _board_radiance(cam, texture, R_bc, t_bc, 1, pixels, gx, gy)
    image[pixels] = centre
    grid = image.reshape(h, w).astype(np.float32)
    spread = cv2.dilate(grid, np.ones((3, 3), np.uint8)) - cv2.erode(grid, np.ones((3, 3), np.uint8))
    edges = np.flatnonzero(spread.reshape(-1) > 0.02)
    if ss > 1 and len(edges):
        image[edges] = _board_radiance(cam, texture, R_bc, t_bc, ss, edges, gx, gy)
    return np.repeat(image.reshape(h, w)[..., None], 3, axis=2)


def _board_radiance(cam: Camera, texture: BoardTexture, R_bc: np.ndarray, t_bc: np.ndarray, ss: int,
                    pixels: np.ndarray, gx: float, gy: float) -> np.ndarray:
    """Mean radiance of ss x ss samples in each of `pixels` (flat indices)."""
    _, origins, dirs = supersample_rays(cam, ss, pixels)
    # Rays in the board frame: board point X_b maps to camera R_bc X_b + t_bc, world via cam.
    R_wb = cam.R.T @ R_bc
    t_wb = cam.R.T @ (t_bc - cam.t)
    o_b = (cam.center - t_wb) @ R_wb  # every ray starts at the camera centre
    d_b = dirs @ R_wb
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o_b[2] / d_b[:, 2]
    s = np.where(np.isfinite(s) & (s > 0), s, np.nan)
    xb = np.nan_to_num(o_b[0] + s * d_b[:, 0], nan=-10.0)
    yb = np.nan_to_num(o_b[1] + s * d_b[:, 1], nan=-10.0)
    refl = texture.lookup(xb, yb)
    # Uneven light: a soft gradient across the board and a cosine falloff with the view angle.
    bw, bh = texture.spec.size
    light = 1.0 + gx * (xb / bw - 0.5) + gy * (yb / bh - 0.5)
    cos_view = np.abs(d_b[:, 2])
    radiance = np.where(np.isnan(refl), BACKGROUND, refl * light * (0.55 + 0.45 * cos_view))
    return radiance.reshape(len(pixels), ss * ss).mean(axis=1)


def _board_pixels(cam: Camera, texture: BoardTexture, R_bc: np.ndarray, t_bc: np.ndarray) -> np.ndarray:
    """Flat indices of the pixels the paper sheet can cover (its projected outline's box + 2 px);
    only these are supersampled."""
    w, h = texture.spec.size
    m = texture.MARGIN
    edge = np.linspace(0.0, 1.0, 64)
    xs = np.concatenate([-m + edge * (w + 2 * m), np.full(64, w + m), w + m - edge * (w + 2 * m), np.full(64, -m)])
    ys = np.concatenate([np.full(64, -m), -m + edge * (h + 2 * m), np.full(64, h + m), h + m - edge * (h + 2 * m)])
    outline = np.stack([xs, ys, np.zeros_like(xs)], axis=1) @ R_bc.T + t_bc
    outline_world = (outline - cam.t) @ cam.R
    uv, z = project(cam, outline_world)
    if np.any(z <= 0.05):
        x0, y0, x1, y1 = 0, 0, cam.width - 1, cam.height - 1
    else:
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, cam.width - 1), min(y1, cam.height - 1)
    if x1 < x0 or y1 < y0:
        return np.zeros(0, dtype=np.int64)
    jj, ii = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    return (ii * cam.width + jj).reshape(-1)


def board_corners_in_image(cam: Camera, spec: BoardSpec, R_bc: np.ndarray, t_bc: np.ndarray):
    """Ground-truth chessboard corners projected through the lens (OpenCV's own projection)."""
    corners = spec.opencv_board().getChessboardCorners().astype(np.float64)
    rvec, _ = cv2.Rodrigues(R_bc)
    uv, _ = cv2.projectPoints(corners, rvec, t_bc, cam.K, cam.dist)
    return uv.reshape(-1, 2)


def stage_board_pose(spec: BoardSpec, azimuth: float, tilt: float, centre=(0.0, 0.0, 0.0)):
    """Board-to-stage (R, t) of a board standing at `centre` and facing the horizontal direction
    `azimuth` (radians), leaned back by `tilt` (radians) so the ring above sees it too; the
    printed image reads upright to a camera in front of it."""
    normal = np.array([np.cos(tilt) * np.cos(azimuth), np.cos(tilt) * np.sin(azimuth), np.sin(tilt)])
    z = -normal  # board z points into the board, away from the cameras in front of it
    up = np.array([0.0, 0.0, 1.0])
    y = -(up - up.dot(z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)  # columns: board axes in stage coordinates
    w, h = spec.size
    t = np.asarray(centre, dtype=np.float64) - R @ np.array([w / 2, h / 2, 0.0])
    return R, t


def sees_board(cam: Camera, spec: BoardSpec, R_bs: np.ndarray, t_bs: np.ndarray, max_angle_deg: float = 55.0,
               min_inside: float = 0.9) -> bool:
    """Whether `cam` sees the posed board well enough for corner detection: front side within
    `max_angle_deg` of head-on and most corners inside the frame."""
    w, h = spec.size
    centre = R_bs @ np.array([w / 2, h / 2, 0.0]) + t_bs
    towards = cam.center - centre
    towards /= np.linalg.norm(towards)
    if -R_bs[:, 2].dot(towards) < np.cos(np.radians(max_angle_deg)):
        return False
    R_bc, t_bc = cam.R @ R_bs, cam.R @ t_bs + cam.t
    uv = board_corners_in_image(cam, spec, R_bc, t_bc)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
    return bool(inside.mean() >= min_inside)
