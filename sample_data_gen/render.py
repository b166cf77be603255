"""Ray-traced light-stage renders of the garment, linear in light, with ground-truth buffers.

Per camera the garment is traced once (supersampled); each light's response is then shaded
with shadow rays against the garment. A pattern's image is the weighted sum of responses, so
the renders obey light linearity exactly; `render_pattern` shades a whole pattern in one pass,
which is what the linearity test compares against the sum of the one-light renders.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .fabrics import Appearance, Fabric, appearance, brdf_cos
from .garment import HEIGHT, REGION_BOUNDS, SKIRT_PANELS, TOP_Z, Drape, GarmentMesh, _profile
from .rig import Camera, pixel_rays, supersample_rays

SHADOW_OFFSET = 2e-4
"""Shadow rays start this far (m) off the surface, against self-intersection."""


def make_raycaster(mesh: GarmentMesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def cast(raycaster, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    out = raycaster.cast_rays(o3d.core.Tensor(rays))
    return {k: out[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs", "primitive_normals")}


def occluded(raycaster, origins: np.ndarray, dirs: np.ndarray, tfar: np.ndarray) -> np.ndarray:
    """True where the segment origin → origin + tfar·dir hits the garment (tfar per ray)."""
    # test_occlusions takes one tfar; scale directions so each ray's segment is [0, 1].
    rays = np.concatenate([origins, dirs * tfar[:, None]], axis=1).astype(np.float32)
    return raycaster.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy().astype(bool)


@dataclass
class Samples:
    """The garment as seen by one camera's (super)samples that hit it."""

    width: int
    height: int
    ss: int
    pixel: np.ndarray
    """(n,) flat pixel index of each hitting sample."""
    points: np.ndarray
    geom_normal: np.ndarray
    """Geometric normal turned towards the camera (two-sided cloth)."""
    view: np.ndarray
    """Unit vector from the point towards the camera."""
    material: np.ndarray
    app: Appearance


def _fold_frame(drape: Drape, u: np.ndarray, v: np.ndarray, normal: np.ndarray):
    eps = 1e-5
    tangent = drape.surface(u + eps, v) - drape.surface(u - eps, v)
    tangent = tangent - np.sum(tangent * normal, axis=1, keepdims=True) * normal
    tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return tangent, np.cross(normal, tangent)


def cloth_coordinates(drape: Drape, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface parameters (u, v) of points on the sheet (the folds are radial, so this is exact
    up to the triangulation)."""
    v = np.clip((TOP_Z - points[:, 2]) / HEIGHT, 0.0, 1.0)
    s = np.clip((v - 0.3) / 0.7, 0.0, 1.0)
    s = s * s * (3 - 2 * s)  # the sway profile of Drape.surface
    x = points[:, 0] - s * drape.sway[0]
    y = points[:, 1] - s * drape.sway[1]
    u = np.mod(np.arctan2(y, x) / (2 * np.pi), 1.0)
    return u, v


def trace_view(scene: "SceneModel", cam: Camera, ss: int) -> Samples:
    w, h = cam.width, cam.height
    pixel, origins, dirs = supersample_rays(cam, ss)
    hit = cast(scene.raycaster, origins, dirs)
    ok = np.isfinite(hit["t_hit"])
    pixel, origins, dirs = pixel[ok], origins[ok], dirs[ok]
    t = hit["t_hit"][ok].astype(np.float64)
    prim = hit["primitive_ids"][ok].astype(np.int64)
    bary = hit["primitive_uvs"][ok].astype(np.float64)
    points = origins + t[:, None] * dirs
    mesh = scene.mesh
    tri = mesh.faces[prim]
    wts = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
    normal = np.einsum("nk,nkc->nc", wts, mesh.vertex_normals[tri])
    normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    v0, v1, v2 = (mesh.vertices[tri[:, k]] for k in range(3))
    geom = np.cross(v1 - v0, v2 - v0)
    geom = geom / np.linalg.norm(geom, axis=1, keepdims=True)
    facing = np.where(np.sum(geom * dirs, axis=1) > 0, -1.0, 1.0)  # two-sided: face the camera
    geom = geom * facing[:, None]
    normal = normal * facing[:, None]
    normal = np.where(np.sum(normal * geom, axis=1, keepdims=True) > 0, normal, geom)
    u, v = cloth_coordinates(scene.drape, points)
    tangent, bitangent = _fold_frame(scene.drape, u, v, normal)
    circumference = 2 * np.pi * _profile(v) * 1000.0
    s_mm = u * circumference
    t_mm = v * HEIGHT * 1000.0
    # Seams: the back seam at u = 0, panel seams in the skirt, and the two waistband seams.
    back = np.minimum(u, 1 - u) * circumference
    panel = np.abs(u * SKIRT_PANELS - np.round(u * SKIRT_PANELS)) / SKIRT_PANELS * circumference
    seam_d = np.minimum(back, np.where(v > REGION_BOUNDS[1], panel, np.inf))
    for bound in REGION_BOUNDS:
        seam_d = np.minimum(seam_d, np.abs(t_mm - bound * HEIGHT * 1000.0))
    material = scene.face_material[prim]
    n = len(points)
    app = Appearance(albedo=np.zeros((n, 3)), f0=np.zeros((n, 3)), alpha_t=np.ones(n), alpha_b=np.ones(n),
                     sheen=np.zeros((n, 3)), normal=normal.copy(), tangent=tangent, bitangent=bitangent)
    for index, fabric in enumerate(scene.fabrics):
        sel = material == index
        if not sel.any():
            continue
        part = appearance(fabric, s_mm[sel], t_mm[sel], seam_d[sel], normal[sel], tangent[sel], bitangent[sel])
        for name in ("albedo", "f0", "alpha_t", "alpha_b", "sheen", "normal", "tangent", "bitangent"):
            getattr(app, name)[sel] = getattr(part, name)
    return Samples(width=w, height=h, ss=ss, pixel=pixel, points=points, geom_normal=geom, view=-dirs,
                   material=material, app=app)


def _to_pixels(samples: Samples, values: np.ndarray) -> np.ndarray:
    """Average per-sample values (n, 3) into the image (H, W, 3); misses count as black."""
    total = samples.width * samples.height
    out = np.stack([np.bincount(samples.pixel, weights=values[:, c], minlength=total) for c in range(3)], axis=1)
    return (out / (samples.ss * samples.ss)).reshape(samples.height, samples.width, 3)


def shade_light(scene: "SceneModel", samples: Samples, position: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """Linear radiance image (H, W, 3) of the garment under one point light (with shadows)."""
    to_light = position[None, :] - samples.points
    dist = np.linalg.norm(to_light, axis=1)
    l = to_light / dist[:, None]
    facing = np.sum(samples.geom_normal * l, axis=1) > 0  # light on the side we see
    radiance = np.zeros((len(dist), 3))
    idx = np.nonzero(facing)[0]
    if len(idx):
        start = samples.points[idx] + SHADOW_OFFSET * samples.geom_normal[idx]
        blocked = occluded(scene.raycaster, start, l[idx], dist[idx] - SHADOW_OFFSET)
        idx = idx[~blocked]
    if len(idx):
        sub = Appearance(**{k: getattr(samples.app, k)[idx] for k in
                            ("albedo", "f0", "alpha_t", "alpha_b", "sheen", "normal", "tangent", "bitangent")})
        irradiance = intensity[None, :] / (dist[idx] ** 2)[:, None]
        radiance[idx] = brdf_cos(sub, l[idx], samples.view[idx]) * irradiance
    return _to_pixels(samples, radiance)


def pattern_weight(weight) -> np.ndarray:
    return np.asarray(weight if isinstance(weight, (list, tuple, np.ndarray)) else [weight] * 3, dtype=np.float64)


def render_pattern(scene: "SceneModel", samples: Samples, weights: dict, lights: dict) -> np.ndarray:
    """One pattern shaded directly: Σ over its lights of weight · response."""
    image = np.zeros((samples.height, samples.width, 3))
    for light_id, weight in weights.items():
        light = lights[light_id]
        image += pattern_weight(weight)[None, None, :] * shade_light(scene, samples, light.position, light.intensity)
    return image


@dataclass
class GroundTruthView:
    mask: np.ndarray
    """(H, W) bool: the pixel centre's ray hits the garment."""
    depth: np.ndarray
    """(H, W) float32 camera z (m) at the pixel centre; 0 outside the mask."""
    normal: np.ndarray
    """(H, W, 3) float32 world-space unit normal (pixel average of shading normals, facing the camera)."""
    albedo: np.ndarray
    material: np.ndarray
    """(H, W) uint8: 1 + material index, 0 = background."""


def ground_truth_view(scene: "SceneModel", cam: Camera, samples: Samples) -> GroundTruthView:
    h, w = cam.height, cam.width
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    origins, dirs = pixel_rays(cam, jj.reshape(-1), ii.reshape(-1))
    hit = cast(scene.raycaster, origins, dirs)
    mask = np.isfinite(hit["t_hit"])
    points = origins[mask] + hit["t_hit"][mask, None].astype(np.float64) * dirs[mask]
    depth = np.zeros(h * w)
    depth[mask] = (points @ cam.R.T + cam.t)[:, 2]
    material = np.zeros(h * w, dtype=np.uint8)
    material[mask] = scene.face_material[hit["primitive_ids"][mask].astype(np.int64)] + 1
    count = np.bincount(samples.pixel, minlength=h * w).astype(np.float64)
    normal = _to_pixels(samples, samples.app.normal).reshape(-1, 3)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.where(length > 1e-12, normal / np.maximum(length, 1e-12), 0.0)
    normal[~mask] = 0.0
    albedo = _to_pixels(samples, samples.app.albedo).reshape(-1, 3)
    albedo = np.where(count[:, None] > 0, albedo * (samples.ss ** 2) / np.maximum(count, 1)[:, None], 0.0)
    albedo[~mask] = 0.0
    return GroundTruthView(mask=mask.reshape(h, w), depth=depth.reshape(h, w).astype(np.float32),
                           normal=normal.reshape(h, w, 3).astype(np.float32),
                           albedo=albedo.reshape(h, w, 3).astype(np.float32), material=material.reshape(h, w))


@dataclass
class SceneModel:
    drape: Drape
    mesh: GarmentMesh
    fabrics: list[Fabric]
    face_material: np.ndarray
    raycaster: o3d.t.geometry.RaycastingScene
