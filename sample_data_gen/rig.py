"""The light stage: cameras with their own lenses (OpenCV model), lights on a dome, patterns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    id: str
    width: int
    height: int
    K: np.ndarray
    """3x3 intrinsics."""
    dist: np.ndarray
    """OpenCV distortion k1 k2 p1 p2 k3."""
    R: np.ndarray
    """World-to-camera rotation (OpenCV axes: x right, y down, z forward)."""
    t: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def to_json(self) -> dict:
        return {"id": self.id, "width": self.width, "height": self.height,
                "fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]), "cx": float(self.K[0, 2]),
                "cy": float(self.K[1, 2]), "distortion": [float(x) for x in self.dist],
                "R": self.R.tolist(), "t": self.t.tolist(), "center": self.center.tolist()}


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera R, t for a camera at `eye` looking at `target`, image y pointing down."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ eye


def distort_normalized(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential model on normalised image coordinates."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist: np.ndarray, iterations: int = 4,
                         jacobian: bool = False):
    """Invert `distort_normalized` by Newton's method: 3 steps reach 1e-13 px on our lenses.

    With `jacobian`, also return the inverse Jacobian d(x, y)/d(xd, yd) (entries a, b, c, d),
    used to place supersamples inside a pixel to second order."""
    x, y = xd.copy(), yd.copy()
    k1, k2, p1, p2, k3 = dist
    for _ in range(iterations):
        fx, fy = distort_normalized(x, y, dist)
        ex, ey = fx - xd, fy - yd
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
        dradial = 2 * k1 + 4 * k2 * r2 + 6 * k3 * r2 * r2  # d(radial)/d(r2) * 2
        j11 = radial + x * dradial * x + 2 * p1 * y + 6 * p2 * x
        j12 = x * dradial * y + 2 * p1 * x + 2 * p2 * y
        j21 = y * dradial * x + 2 * p1 * x + 2 * p2 * y
        j22 = radial + y * dradial * y + 6 * p1 * y + 2 * p2 * x
        det = j11 * j22 - j12 * j21
        x = x - (j22 * ex - j12 * ey) / det
        y = y - (-j21 * ex + j11 * ey) / det
    if jacobian:
        return x, y, (j22 / det, -j12 / det, -j21 / det, j11 / det)
    return x, y


def pixel_rays(cam: Camera, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and unit directions through pixel coordinates (OpenCV: centre of pixel
    (i, j) at x = j, y = i), through the lens distortion."""
    xd = (px - cam.K[0, 2]) / cam.K[0, 0]
    yd = (py - cam.K[1, 2]) / cam.K[1, 1]
    x, y = undistort_normalized(xd, yd, cam.dist)
    d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
    d_cam = d_cam / np.linalg.norm(d_cam, axis=-1, keepdims=True)
    d_world = d_cam @ cam.R  # R^T d for row vectors
    origins = np.broadcast_to(cam.center, d_world.shape)
    return origins, d_world


_LENS_GRIDS: dict = {}


def _lens_grid(cam: Camera):
    """Undistorted normalised coordinates and inverse lens Jacobian at every pixel centre of a
    camera, computed once per camera (every render of that camera reuses them)."""
    key = (cam.id, cam.width, cam.height, cam.K.tobytes(), cam.dist.tobytes())
    grid = _LENS_GRIDS.get(key)
    if grid is None:
        pixels = np.arange(cam.width * cam.height)
        xd = ((pixels % cam.width) - cam.K[0, 2]) / cam.K[0, 0]
        yd = ((pixels // cam.width) - cam.K[1, 2]) / cam.K[1, 1]
        x, y, jac = undistort_normalized(xd, yd, cam.dist, jacobian=True)
        grid = (x, y, *jac)
        if len(_LENS_GRIDS) > 64:
            _LENS_GRIDS.clear()
        _LENS_GRIDS[key] = grid
    return grid


def supersample_rays(cam: Camera, ss: int, pixels: np.ndarray | None = None):
    """Rays of an ss x ss stratified grid in each pixel (all pixels, or the flat indices given).

    The lens is inverted exactly at pixel centres; samples inside the pixel use the local
    inverse Jacobian (error ~1e-8 px, the distortion's curvature over half a pixel)."""
    if pixels is None:
        pixels = np.arange(cam.width * cam.height)
    gx, gy, ga, gb, gc, gd = _lens_grid(cam)
    x, y, a, b, c, d = gx[pixels], gy[pixels], ga[pixels], gb[pixels], gc[pixels], gd[pixels]
    if ss == 1:
        xs, ys = x, y
    else:
        offsets = (np.arange(ss) + 0.5) / ss - 0.5
        ox, oy = np.meshgrid(offsets, offsets)
        dxd = ox.reshape(1, -1) / cam.K[0, 0]
        dyd = oy.reshape(1, -1) / cam.K[1, 1]
        xs = (x[:, None] + a[:, None] * dxd + b[:, None] * dyd).reshape(-1)
        ys = (y[:, None] + c[:, None] * dxd + d[:, None] * dyd).reshape(-1)
    d_cam = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    return np.repeat(pixels, ss * ss), np.broadcast_to(cam.center, d_cam.shape), d_cam @ cam.R


def project(cam: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates and camera depth of world points (our own model; tests cross-check OpenCV)."""
    pc = points @ cam.R.T + cam.t
    z = pc[:, 2]
    xd, yd = distort_normalized(pc[:, 0] / z, pc[:, 1] / z, cam.dist)
    return np.stack([cam.K[0, 0] * xd + cam.K[0, 2], cam.K[1, 1] * yd + cam.K[1, 2]], axis=1), z


def make_cameras(rng: np.random.Generator, count: int, rings: int, width: int, height: int) -> list[Camera]:
    """Cameras around the garment on `rings` elevation levels, each with its own focal length,
    principal point and distortion."""
    cams = []
    elevations = np.linspace(0.0, 30.0, rings) if rings > 1 else np.array([15.0])
    for index in range(count):
        # A zigzag around the garment: even azimuth steps, elevation cycling through the rings,
        # so that neighbours overlap (SfM) and the rig still sees from above and below.
        azimuth = np.radians(360.0 * index / count + rng.normal(0, 2.0))
        elevation = np.radians(elevations[index % rings] + rng.normal(0, 2.0))
        distance = rng.uniform(2.3, 2.6)
        eye = distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                   np.sin(elevation)])
        target = rng.normal(0, 0.03, size=3)
        R, t = look_at(eye, target)
        f = 1.95 * height * rng.uniform(0.95, 1.05)
        K = np.array([[f, 0, (width - 1) / 2 + rng.normal(0, width * 0.01)],
                      [0, f * rng.uniform(0.998, 1.002), (height - 1) / 2 + rng.normal(0, height * 0.01)],
                      [0, 0, 1.0]])
        dist = np.array([rng.uniform(-0.15, 0.08), rng.uniform(-0.05, 0.05), rng.normal(0, 5e-4),
                         rng.normal(0, 5e-4), 0.0])
        cams.append(Camera(f"cam{index:02d}", width, height, K, dist, R, t))
    return cams


@dataclass(frozen=True)
class Light:
    id: str
    position: np.ndarray
    intensity: np.ndarray
    """Linear RGB radiant intensity (W/sr-like units: irradiance = intensity / distance²)."""

    def to_json(self) -> dict:
        return {"id": self.id, "position": self.position.tolist(), "intensity": self.intensity.tolist()}


def make_lights(rng: np.random.Generator, count: int, radius: float = 2.5) -> list[Light]:
    """Lights on a dome (Fibonacci spiral above -20° elevation), randomly turned per seed."""
    lights = []
    z_min = np.sin(np.radians(-20.0))
    spin = rng.uniform(0, 2 * np.pi)
    golden = np.pi * (3 - np.sqrt(5))
    for k in range(count):
        z = 1 - (k + 0.5) / count * (1 - z_min)
        r = np.sqrt(1 - z * z)
        theta = spin + golden * k
        pos = radius * np.array([r * np.cos(theta), r * np.sin(theta), z]) + rng.normal(0, 0.03, 3)
        tint = np.array([1.0, 1.0, 1.0]) + rng.normal(0, 0.04, 3)
        lights.append(Light(f"L{k:02d}", pos, radius ** 2 * np.clip(tint, 0.8, 1.2)))
    return lights
