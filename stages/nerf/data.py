"""Rays, the mesh and the light-stage labels as tensors.

Per camera: one ray per pixel centre (through the lens distortion, OpenCV conventions), cast
against the mesh (open3d RaycastingScene, Embree): the hit depth places the samples, the
interpolated vertex normal (turned to face the camera) is the shading frame's base, and a shadow
ray from the hit towards every light gives its visibility.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch


class MeshCaster:
    """A triangle mesh with smooth vertex normals for primary and shadow rays."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                 o3d.core.Tensor(self.faces.astype(np.uint32)))
        v0, v1, v2 = (self.vertices[self.faces[:, k]] for k in range(3))
        fn = np.cross(v1 - v0, v2 - v0)  # area-weighted face normals
        vn = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], fn)
        self.vertex_normals = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        self.face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        self.bbox_min = self.vertices.min(0)
        self.bbox_max = self.vertices.max(0)
        self.diagonal = float(np.linalg.norm(self.bbox_max - self.bbox_min))

    @classmethod
    def from_ply(cls, path) -> "MeshCaster":
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles) == 0:
            raise ValueError(f"{path} holds no triangles")
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.triangles))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        import open3d as o3d

        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        prim = out["primitive_ids"].numpy().astype(np.int64)
        uv = out["primitive_uvs"].numpy().astype(np.float64)
        normal = np.zeros_like(dirs)
        geom = np.zeros_like(dirs)
        if hit.any():
            tri = self.faces[prim[hit]]
            w = np.stack([1 - uv[hit, 0] - uv[hit, 1], uv[hit, 0], uv[hit, 1]], axis=1)
            n = np.einsum("nk,nkc->nc", w, self.vertex_normals[tri])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            g = self.face_normals[prim[hit]]
            facing = np.where(np.sum(g * dirs[hit], axis=1) > 0, -1.0, 1.0)[:, None]  # two-sided cloth
            g, n = g * facing, n * facing
            n = np.where(np.sum(n * g, axis=1, keepdims=True) > 0, n, g)
            normal[hit], geom[hit] = n, g
        return {"hit": hit, "t": np.where(hit, t, 0.0), "normal": normal, "geom": geom}

    def visibility(self, points: np.ndarray, geom: np.ndarray, light_pos: np.ndarray, is_point: np.ndarray,
                   offset: float, chunk: int = 2_000_000) -> np.ndarray:
        """(n, L) 1 where light l reaches the point on the side the camera sees, else 0."""
        import open3d as o3d

        n, nl = len(points), len(light_pos)
        vis = np.zeros((n, nl), np.float32)
        for l in range(nl):
            if is_point[l]:
                to = light_pos[l][None] - points
                dist = np.linalg.norm(to, axis=1)
                d = to / np.maximum(dist, 1e-12)[:, None]
            else:
                d = np.broadcast_to(light_pos[l] / np.linalg.norm(light_pos[l]), points.shape)
                dist = np.full(n, 1e3)
            front = np.sum(geom * d, axis=1) > 0
            start = points + offset * geom
            for s in range(0, n, chunk):
                sl = slice(s, s + chunk)
                seg = (dist[sl] - offset).clip(min=0.0)[:, None]
                rays = np.concatenate([start[sl], d[sl] * seg], axis=1).astype(np.float32)
                blocked = self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy().astype(bool)
                vis[sl, l] = (front[sl] & ~blocked).astype(np.float32)
        return vis

    def near_far(self, origins: np.ndarray, dirs: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit depths of rays through the mesh's bounding box grown by `margin`."""
        lo, hi = self.bbox_min - margin, self.bbox_max + margin
        inv = 1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
        t0, t1 = (lo - origins) * inv, (hi - origins) * inv
        near = np.maximum(np.minimum(t0, t1).max(1), 0.0)
        far = np.maximum(t0, t1).min(1)
        return near, np.maximum(far, near + 1e-6)


def camera_rays(cam: dict, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and unit directions through pixel centres (flat indices, row-major) of a
    camera in sfm's cameras.json format (OpenCV: pixel (i, j) centre at x = j, y = i)."""
    w, h = int(cam["width"]), int(cam["height"])
    if pixels is None:
        pixels = np.arange(w * h)
    px = (pixels % w).astype(np.float64)
    py = (pixels // w).astype(np.float64)
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], np.float64)
    dist = np.asarray(cam.get("distortion") or [0.0] * 5, np.float64)
    pts = np.stack([px, py], axis=1)[:, None, :]
    if np.any(dist != 0):
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        und = cv2.undistortPoints(pts, K, dist, R=None, P=None, criteria=crit)[:, 0, :]
    else:
        und = np.stack([(px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1]], axis=1)
    d_cam = np.concatenate([und, np.ones((len(und), 1))], axis=1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    R = np.asarray(cam["R"], np.float64)
    d_world = d_cam @ R
    origins = np.broadcast_to(np.asarray(cam["center"], np.float64), d_world.shape).copy()
    return origins, d_world


@dataclass
class LightTable:
    ids: list
    pos: np.ndarray
    """(L, 3) position of point lights, direction towards distant ones."""
    is_point: np.ndarray
    intensity: np.ndarray

    @classmethod
    def from_capture(cls, capture, ids=None) -> "LightTable":
        lights = capture.lights
        ids = list(ids) if ids is not None else list(lights)
        pos = np.array([lights[i].position if lights[i].position is not None else lights[i].direction for i in ids],
                       np.float64).reshape(-1, 3)
        is_point = np.array([lights[i].position is not None for i in ids], bool)
        intensity = np.array([lights[i].intensity for i in ids], np.float64).reshape(-1, 3)
        return cls(ids, pos, is_point, intensity)

    def torch(self, device="cpu") -> dict:
        return {"pos": torch.tensor(self.pos, dtype=torch.float32, device=device),
                "is_point": torch.tensor(self.is_point, device=device),
                "intensity": torch.tensor(self.intensity, dtype=torch.float32, device=device)}


def pattern_matrix(capture, pattern_ids, light_ids) -> np.ndarray:
    """(P, L, 3) RGB weight of every light in every pattern."""
    col = {lid: k for k, lid in enumerate(light_ids)}
    W = np.zeros((len(pattern_ids), len(light_ids), 3), np.float32)
    for p, pid in enumerate(pattern_ids):
        for lid, w in capture.patterns[pid].weights.items():
            W[p, col[lid]] = w if isinstance(w, (tuple, list)) else (w, w, w)
    return W


def pattern_lights(capture, pattern_ids) -> list:
    """Ids of the lights any of the patterns switches on, in manifest order."""
    used = {lid for pid in pattern_ids for lid in capture.patterns[pid].weights}
    return [lid for lid in capture.lights if lid in used]
