"""Rays through a posed camera's pixels and ray casting against the reconstructed mesh (open3d
Embree): the geometry that the normals and nerf stages both need. A library module, not a stage."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.errors import StageInputError

from . import photometric as ps


def camera_rays(cam: dict, pixels: np.ndarray | None = None,
                offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins and unit directions through pixel centres (flat indices, row-major;
    default every pixel) of a camera in sfm's cameras.json format, through its lens distortion
    (OpenCV: pixel (i, j) centre at x = j, y = i). `offsets` (N, 2), in pixels, moves each ray
    off its pixel's centre (x, y)."""
    w, h = int(cam["width"]), int(cam["height"])
    if pixels is None:
        pixels = np.arange(w * h)
    px = (pixels % w).astype(np.float64)
    py = (pixels // w).astype(np.float64)
    if offsets is not None:
        px, py = px + offsets[:, 0], py + offsets[:, 1]
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], np.float64)
    dist = np.asarray(cam.get("distortion") or [0.0] * 5, np.float64)
    if np.any(dist != 0):
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        und = cv2.undistortPoints(np.stack([px, py], axis=1)[:, None, :], K, dist, R=None, P=None,
                                  criteria=criteria)[:, 0, :]
    else:
        und = np.stack([(px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1]], axis=1)
    d_cam = np.concatenate([und, np.ones((len(und), 1))], axis=1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    R = np.asarray(cam["R"], np.float64)
    centre = -R.T @ np.asarray(cam["t"], np.float64)
    d_world = d_cam @ R
    return np.broadcast_to(centre, d_world.shape).copy(), d_world


def silhouette_coverage(cam: dict, caster: "MeshCaster", hit: np.ndarray, supersample: int,
                        offset: tuple[float, float] = (0.0, 0.0), footprint: float = 1.0) -> dict:
    """The mesh's coverage of the pixels along its silhouette, for anti-aliased edges: a camera
    pixel integrates light over its area, so a pixel the silhouette crosses shows the garment
    in part. Pixels within one pixel of the hit/miss boundary of the centre rays (`hit`, flat
    bool) are cast again on a `supersample`² stratified grid; `coverage` is the share of those
    rays that hit (0 for a pixel none of them hits, even where its centre ray does: a sliver
    thinner than the grid). `origins`, `dirs` are each pixel's representative ray: the centre ray
    where it hits or nothing does, otherwise the hitting sub-ray nearest the centre. With
    `offset` (x, y, in pixels) and `footprint` (side, in pixels) the same is done for the
    sub-pixel square of that side centred `offset` off each pixel's centre (`hit` then holds the
    hits of the rays through those sub-pixel centres)."""
    w, h = int(cam["width"]), int(cam["height"])
    grid = hit.reshape(h, w).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    band = (cv2.dilate(grid, kernel) > 0) & ~(cv2.erode(grid, kernel) > 0)
    pix = np.nonzero(band.reshape(-1))[0]
    k = max(1, int(supersample))
    grid_off = ((np.arange(k) + 0.5) / k - 0.5) * footprint
    ox, oy = (a.reshape(-1) for a in np.meshgrid(grid_off + offset[0], grid_off + offset[1]))
    offsets = np.stack([np.tile(ox, len(pix)), np.tile(oy, len(pix))], axis=1)
    o, d = camera_rays(cam, np.repeat(pix, k * k), offsets)
    sub_hit = np.zeros(len(d), bool)
    sub_hit[caster.cast_hits(o, d, smooth=False)["pix"]] = True
    sub_hit = sub_hit.reshape(len(pix), k * k)
    coverage = sub_hit.mean(axis=1)
    # The nearest hitting sub-ray to the centre, for pixels whose centre ray misses.
    dist = np.where(sub_hit, ((ox - offset[0]) ** 2 + (oy - offset[1]) ** 2)[None, :], np.inf)
    nearest = np.argmin(dist, axis=1)
    use_centre = hit[pix] | (coverage == 0)
    rep_off = np.where(use_centre[:, None], np.asarray(offset, np.float64)[None, :],
                       np.stack([ox[nearest], oy[nearest]], axis=1))
    origins, dirs = camera_rays(cam, pix, rep_off)
    return {"pix": pix, "coverage": coverage.astype(np.float32), "origins": origins, "dirs": dirs}


def view_rays(cam: dict, caster: "MeshCaster", edge_supersample: int = 0,
              offset: tuple[float, float] = (0.0, 0.0), footprint: float = 1.0) -> dict:
    """The rays of a camera's pixels that see the mesh: `pix` (flat pixel indices), `origins`,
    `dirs`, `t`, smooth `normal`, the face `side` it sees (`MeshCaster.side`), and `coverage` (the
    share of the pixel the mesh covers: 1 inside the silhouette; along it, from
    `silhouette_coverage` when `edge_supersample` > 1). With
    `offset` and `footprint` (pixels) the rays go through the centres of the sub-pixel squares of
    that side `offset` off the pixel centres, and `coverage` is the share of that square."""
    n = int(cam["width"]) * int(cam["height"])
    offset = (float(offset[0]), float(offset[1]))
    shift = None if offset == (0.0, 0.0) else np.broadcast_to(np.asarray(offset, np.float64), (n, 2))
    origins, dirs = camera_rays(cam, None, shift)
    hit = caster.cast(origins, dirs)
    seen = hit["hit"]
    coverage = np.ones(len(dirs), np.float32)
    if edge_supersample > 1:
        edge = silhouette_coverage(cam, caster, seen, edge_supersample, offset, footprint)
        p = edge["pix"]
        sub = caster.cast(edge["origins"], edge["dirs"])
        origins[p], dirs[p] = edge["origins"], edge["dirs"]
        hit["t"][p], hit["normal"][p], hit["side"][p] = sub["t"], sub["normal"], sub["side"]
        seen = seen.copy()
        seen[p] = sub["hit"] & (edge["coverage"] > 0)
        coverage[p] = edge["coverage"]
    pix = np.nonzero(seen)[0]
    return {"pix": pix, "origins": origins[pix], "dirs": dirs[pix], "t": hit["t"][pix], "normal": hit["normal"][pix],
            "side": hit["side"][pix], "coverage": coverage[pix]}


class MeshCaster:
    """A triangle mesh for primary and shadow rays: smooth (optionally smoothed) vertex normals,
    face normals, bounding box."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, smoothing: int = 0):
        import open3d as o3d

        self._o3d = o3d
        self.smoothing = smoothing
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.vertex_normals = ps.smooth_vertex_normals(ps.vertex_normals(self.vertices, self.faces), self.faces,
                                                       smoothing)
        v0, v1, v2 = (self.vertices[self.faces[:, k]] for k in range(3))
        self.face_normals = ps.normalize(np.cross(v1 - v0, v2 - v0))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                 o3d.core.Tensor(self.faces.astype(np.uint32)))
        self.bbox_min = self.vertices.min(axis=0)
        self.bbox_max = self.vertices.max(axis=0)
        self.diagonal = float(np.linalg.norm(self.bbox_max - self.bbox_min))
        self._cell_boxes: dict = {}

    def cell_boxes(self, cells: int = 8) -> np.ndarray:
        """Boxes (K, 2, 3) (min, max corners) that together hold every triangle: the bounding
        box split into `cells`³ cells, each triangle given to the cell of its centroid, and each
        non-empty cell's box the bounds of its triangles. A ray that misses every box misses the
        mesh; a garment fills a few of the cells, so their image is much smaller than the whole
        box's."""
        if cells in self._cell_boxes:
            return self._cell_boxes[cells]
        boxes = np.zeros((0, 2, 3))
        if len(self.faces):
            tri = self.vertices[self.faces]  # (F, 3, 3)
            span = np.maximum(self.bbox_max - self.bbox_min, 1e-12)
            cell = np.clip(((tri.mean(axis=1) - self.bbox_min) / span * cells).astype(np.int64), 0, cells - 1)
            key = (cell[:, 0] * cells + cell[:, 1]) * cells + cell[:, 2]
            order = np.argsort(key, kind="stable")
            starts = np.r_[0, np.nonzero(np.diff(key[order]))[0] + 1]
            lo = np.minimum.reduceat(tri.min(axis=1)[order], starts, axis=0)
            hi = np.maximum.reduceat(tri.max(axis=1)[order], starts, axis=0)
            boxes = np.stack([lo, hi], axis=1)
        self._cell_boxes[cells] = boxes
        return boxes

    @classmethod
    def from_ply(cls, path, smoothing: int = 0) -> MeshCaster:
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles) == 0:
            raise StageInputError(f"{path}: the mesh has no triangles; re-run the mesh stage (--force mesh)")
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.triangles), smoothing)

    def cast_hits(self, origins: np.ndarray, dirs: np.ndarray, nthreads: int = 0, smooth: bool = True) -> dict:
        """The rays that hit: `pix` (their indices), `t`, the hit triangle `prim` and its
        barycentrics `uv`, the smooth `normal` and face normal `geom`, both turned towards the
        ray's origin (two-sided cloth). `nthreads` of Embree (0: all). `smooth=False` skips the
        smooth normal (`normal` is then `geom`) for callers that interpolate their own."""
        o3d = self._o3d
        rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], axis=1).astype(np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
        t = out["t_hit"].numpy().astype(np.float64)
        pix = np.nonzero(np.isfinite(t))[0]
        prim = out["primitive_ids"].numpy()[pix].astype(np.int64)
        uv = out["primitive_uvs"].numpy()[pix]
        g = self.face_normals[prim]
        facing = np.where(np.sum(g * dirs[pix], axis=1) > 0, -1.0, 1.0)[:, None]
        g = g * facing
        if smooth:
            n = ps.interpolate_vertex_normals(self.vertex_normals, self.faces, prim, uv.astype(np.float64)) * facing
            normal = np.where(np.sum(n * g, axis=1, keepdims=True) > 0, n, g)
        else:
            normal = g
        return {"pix": pix, "t": t[pix], "prim": prim, "uv": uv.astype(np.float32), "normal": normal, "geom": g}

    def side(self, prim: np.ndarray, geom: np.ndarray) -> np.ndarray:
        """Which side of the cloth a hit shows: 0 where `geom` (the face normal turned towards
        the camera, as `cast_hits` gives it) is the face's own normal, 1 where it is flipped."""
        return (np.sum(geom * self.face_normals[prim], axis=1) < 0).astype(np.int64)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        """Per ray: `hit`, `t` (0 on a miss), and at hits the smooth `normal` and face normal
        `geom` of `cast_hits` and the `side` of the face the ray sees (`side`); zeros on a miss."""
        h = self.cast_hits(origins, dirs)
        hit = np.zeros(len(dirs), bool)
        hit[h["pix"]] = True
        t = np.zeros(len(dirs))
        t[h["pix"]] = h["t"]
        normal = np.zeros_like(dirs, dtype=np.float64)
        geom = np.zeros_like(dirs, dtype=np.float64)
        normal[h["pix"]], geom[h["pix"]] = h["normal"], h["geom"]
        side = np.zeros(len(dirs), np.int64)
        side[h["pix"]] = self.side(h["prim"], h["geom"])
        return {"hit": hit, "t": t, "normal": normal, "geom": geom, "side": side}

    def visible(self, points: np.ndarray, normals: np.ndarray, dirs: np.ndarray, dist: np.ndarray,
                offset: float) -> np.ndarray:
        """(N, K): no part of the mesh lies between each point (lifted by `offset` along its
        normal) and each light (direction `dirs` (N, K, 3), distance `dist` (N, K), inf for
        distant lights)."""
        o3d = self._o3d
        n, k = dirs.shape[:2]
        start = np.repeat(points + offset * normals, k, axis=0)
        reach = np.where(np.isfinite(dist), np.maximum(dist - offset, 0.0), 10.0 * self.diagonal + 1e3).reshape(-1)
        rays = np.concatenate([start, dirs.reshape(-1, 3) * reach[:, None]], axis=1).astype(np.float32)
        blocked = self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy().astype(bool)
        return ~blocked.reshape(n, k)

    def visibility(self, points: np.ndarray, normals: np.ndarray, light_pos: np.ndarray, is_point: np.ndarray,
                   offset: float, chunk: int = 2_000_000, nthreads: int = 0) -> np.ndarray:
        """(N, L) float 1 where light l (a position, or a direction for a distant light) reaches
        the point on the side its normal faces, else 0. Shadow rays start `offset` off the
        surface along the normal; points facing away from a light cast none. Every light's rays
        go to Embree in one call per `chunk` points.

        Pass the smooth normal (`cast_hits`'s `normal`): a reconstructed mesh is bumpy at the
        scale of its triangles, and at grazing light its face normals turn away from the light on
        every other triangle, which cut jagged triangular shadows into lit cloth. On `small`
        (test views, against the ground-truth mesh's visibility) face normals agreed on 94.6 % of
        (pixel, light) pairs, smooth normals on 96.5 %."""
        n, nl = len(points), len(light_pos)
        is_point = np.asarray(is_point, bool)
        light_pos = np.asarray(light_pos, np.float64)
        vis = np.zeros((n, nl), np.float32)
        per = max(1, chunk // max(nl, 1))
        for a in range(0, n, per):
            p, g = points[a:a + per], normals[a:a + per]
            d = np.empty((len(p), nl, 3))
            dist = np.empty((len(p), nl))
            if is_point.any():
                to = light_pos[is_point][None] - p[:, None]
                dl = np.linalg.norm(to, axis=2)
                d[:, is_point] = to / np.maximum(dl, 1e-12)[..., None]
                dist[:, is_point] = dl
            for li in np.nonzero(~is_point)[0]:
                d[:, li] = light_pos[li] / np.linalg.norm(light_pos[li])
                dist[:, li] = np.inf
            r, li = np.nonzero(np.einsum("nc,nlc->nl", g, d) > 0)
            if len(r):
                start = p[r] + offset * g[r]
                dd = dist[r, li]
                reach = np.where(np.isfinite(dd), np.maximum(dd - offset, 0.0), 10.0 * self.diagonal + 1e3)
                rays = np.concatenate([start, d[r, li] * reach[:, None]], axis=1).astype(np.float32)
                blocked = self.scene.test_occlusions(self._o3d.core.Tensor(rays), tnear=0.0, tfar=1.0,
                                                     nthreads=nthreads).numpy().astype(bool)
                vis[a + r, li] = (~blocked).astype(np.float32)
        return vis

    def near_far(self, origins: np.ndarray, dirs: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit depths of rays through the mesh's bounding box grown by `margin`."""
        lo, hi = self.bbox_min - margin, self.bbox_max + margin
        inv = 1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
        t0, t1 = (lo - origins) * inv, (hi - origins) * inv
        near = np.maximum(np.minimum(t0, t1).max(1), 0.0)
        far = np.maximum(t0, t1).min(1)
        return near, np.maximum(far, near + 1e-6)
