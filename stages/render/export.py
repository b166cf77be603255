"""The trained field baked into a portable asset: a UV-unwrapped mesh with PBR textures (glTF 2.0
binary or OBJ/MTL), the stage lights and the capture's cameras.

- UV atlas: xatlas charts and packs the mesh at the texture's resolution, with a gutter of
  `padding` texels between charts.
- Texels: the atlas is rasterised by casting one ray per texel centre at the flat UV mesh (open3d
  Embree), which gives each texel its triangle and barycentrics, hence its world point, smooth
  normal and UV tangent frame.
- Baking: at every texel the field is marched along the surface normal through its sampling
  shell (as a camera ray that meets the mesh head-on) and its heads give the BRDF parameters:
  albedo, F0, anisotropic GGX roughness (α_t, α_b), sheen colour, and the shading normal (the
  mesh normal tilted by the learned tilt).
- glTF mapping (metallic-roughness core plus extensions, texture values are the field's):
  base colour = albedo; metallic = 0 and F0 through `KHR_materials_specular`
  (specularColor = F0 / 0.04); roughness = √min(α_t, α_b); the larger roughness as
  `KHR_materials_anisotropy` (strength s with α_max = mix(α_min, 1, s²), direction in the UV
  tangent frame); sheen colour through `KHR_materials_sheen` (sheen roughness √0.35, the field's
  Charlie lobe); the shading normal as a tangent-space normal map against the exported tangents.
- Material regions: each face goes to the material its centroid's assignment favours; a region
  is a primitive with its own glTF material (all share the one atlas).
- Lights (`KHR_lights_punctual`): point lights at their stage positions, distant lights as
  directional ones; intensities are the manifest's times the field's exposure, in the field's
  units (radiance = BRDF · cos · I / r², as glTF and three.js define a point light).
- The stage frame is z-up; glTF is y-up: a root node turns one into the other, and every
  camera and light hangs below it.

What glTF cannot hold is left out and said: the field's learned indirect term, its per-side
texture (the atlas is baked from the side the vertex normals face; the material is
double-sided) and its soft silhouette.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..imaging import linear_to_srgb, srgb_to_linear
from ..radiance.shading import SHEEN_R

SIZES = {"1k": 1024, "2k": 2048, "4k": 4096}
SHEEN_ROUGHNESS = math.sqrt(SHEEN_R)
"""glTF's Charlie sheen uses α = sheenRoughness²; the field's lobe has α = SHEEN_R."""
SPECULAR_FACTOR = 25.0
"""specularColorFactor: glTF's dielectric F0 is 0.04 · specularColor, so 25 makes the texture F0."""


def texture_size(text: str | int) -> int:
    """1k / 2k / 4k, or a power of two from 64 to 8192 texels."""
    if isinstance(text, int) or str(text).isdigit():
        n = int(text)
    else:
        key = str(text).strip().lower()
        if key not in SIZES:
            raise ValueError(f"{text!r}: give 1k, 2k, 4k or a power of two (64-8192)")
        n = SIZES[key]
    if n < 64 or n > 8192 or n & (n - 1):
        raise ValueError(f"{text!r}: the texture size must be a power of two from 64 to 8192")
    return n


# -- geometry -----------------------------------------------------------------------------------


@dataclass
class UVMesh:
    """A mesh split along its UV seams: every vertex has one position, normal, tangent and UV."""

    positions: np.ndarray  # (V, 3) float64
    normals: np.ndarray  # (V, 3)
    uvs: np.ndarray  # (V, 2) in [0, 1], v down (glTF: the first image row is v = 0)
    faces: np.ndarray  # (F, 3) int64
    source: np.ndarray  # (V,) index of each vertex in the input mesh
    tangents: np.ndarray = field(default=None)  # (V, 4): xyz and handedness w


def unwrap(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, size: int, padding: int = 4) -> UVMesh:
    """xatlas charts packed into a `size`² atlas with `padding` texels between them."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32),
                   np.ascontiguousarray(normals, np.float32))
    pack = xatlas.PackOptions()
    pack.resolution = int(size)
    pack.padding = int(padding)
    pack.bilinear = True
    pack.blockAlign = False
    atlas.generate(xatlas.ChartOptions(), pack)
    vmap, indices, uvs = atlas.get_mesh(0)
    vmap = vmap.astype(np.int64)
    out = UVMesh(positions=np.asarray(vertices, np.float64)[vmap], normals=np.asarray(normals, np.float64)[vmap],
                 uvs=np.asarray(uvs, np.float64), faces=indices.astype(np.int64).reshape(-1, 3), source=vmap)
    out.tangents = vertex_tangents(out.positions, out.normals, out.uvs, out.faces)
    return out


def vertex_tangents(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-vertex tangents (V, 4) along +u, orthogonal to the normal, with handedness w = ±1 such
    that the bitangent cross(n, t)·w points along +v (area-weighted over the faces around a
    vertex). Vertices whose faces have degenerate UVs get any unit vector orthogonal to n."""
    p0, p1, p2 = (positions[faces[:, k]] for k in range(3))
    t0, t1, t2 = (uvs[faces[:, k]] for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    d1, d2 = t1 - t0, t2 - t0
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-14
    r = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    sdir = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r  # dP/du
    tdir = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r  # dP/dv
    tan = np.zeros_like(positions)
    bit = np.zeros_like(positions)
    for k in range(3):
        np.add.at(tan, faces[:, k], sdir)
        np.add.at(bit, faces[:, k], tdir)
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    t = tan - n * np.sum(n * tan, axis=1, keepdims=True)
    length = np.linalg.norm(t, axis=1, keepdims=True)
    # A fallback orthogonal to n where the UVs gave nothing.
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    alt = np.cross(helper, n)
    alt /= np.maximum(np.linalg.norm(alt, axis=1, keepdims=True), 1e-12)
    t = np.where(length > 1e-12, t / np.maximum(length, 1e-12), alt)
    w = np.where(np.sum(np.cross(n, t) * bit, axis=1) < 0.0, -1.0, 1.0)
    return np.concatenate([t, w[:, None]], axis=1)


@dataclass
class Texels:
    """The texels the atlas covers: their (row, col), triangle and barycentrics (w0, w1, w2)."""

    size: int
    rows: np.ndarray
    cols: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        m = np.zeros((self.size, self.size), bool)
        m[self.rows, self.cols] = True
        return m


def rasterize(mesh: UVMesh, size: int, supersample: int = 1) -> Texels:
    """Which triangle covers each texel centre of a `size`² atlas (open3d ray casting at the flat
    UV mesh; a texel centre on no triangle is left out)."""
    import open3d as o3d

    flat = np.concatenate([mesh.uvs * size, np.zeros((len(mesh.uvs), 1))], axis=1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(flat), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    rows, cols = np.mgrid[0:size, 0:size]
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    rays = np.zeros((len(rows), 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2] = cols + 0.5, rows + 0.5, 1.0
    rays[:, 5] = -1.0
    out = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(out["t_hit"].numpy())
    uv = out["primitive_uvs"].numpy()[hit].astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return Texels(size, rows[hit], cols[hit], out["primitive_ids"].numpy()[hit].astype(np.int64), bary)


def texel_frames(mesh: UVMesh, texels: Texels) -> dict:
    """World point, unit normal, tangent and bitangent (as glTF rebuilds them: cross(n, t)·w) of
    every texel, interpolated from its triangle's vertices."""
    f = mesh.faces[texels.face]
    w = texels.bary[:, :, None]
    point = np.sum(mesh.positions[f] * w, axis=1)
    n = np.sum(mesh.normals[f] * w, axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    t = np.sum(mesh.tangents[f, :3] * w, axis=1)
    t = t - n * np.sum(n * t, axis=1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    sign = np.where(np.sum(mesh.tangents[f, 3:4] * w, axis=1) < 0, -1.0, 1.0)
    b = np.cross(n, t) * sign
    return {"point": point, "normal": n, "tangent": t, "bitangent": b}


# -- baking ------------------------------------------------------------------------------------


def surface_rays(points: np.ndarray, normals: np.ndarray, offset: float) -> dict:
    """Rays that meet the mesh head-on at `points`: from `offset` along the normal, looking back."""
    import torch

    o = points + offset * normals
    d = -normals
    n = len(points)
    t = np.full(n, offset)
    return {"origins": torch.from_numpy(o.astype(np.float32)), "dirs": torch.from_numpy(d.astype(np.float32)),
            "t_hit": torch.from_numpy(t.astype(np.float32)), "normals": torch.from_numpy(normals.astype(np.float32)),
            "near": torch.from_numpy(np.maximum(t - 4.0 * offset, 0.0).astype(np.float32)),
            "far": torch.from_numpy((t + 4.0 * offset).astype(np.float32))}


def bake_surface(model, extra: dict, points: np.ndarray, normals: np.ndarray, code_override=None,
                 chunk: int = 65536, progress=None) -> dict:
    """The field's BRDF parameters at surface points (N, 3) with unit normals (N, 3): numpy
    arrays `albedo`, `f0`, `sheen` (N, 3), `alpha_t`, `alpha_b` (N,), the shading `normal`,
    `tangent` (the α_t direction), and the material `assign` (N, K)."""
    import torch

    half_width = float(extra["half_width"])
    samples = extra["samples"] if extra.get("mesh_guided", True) else extra["uniform_samples"]
    offset = max(4.0 * half_width, 1e-6)
    keys = ("albedo", "f0", "sheen", "alpha_t", "alpha_b", "normal", "tangent", "assign")
    out = {k: [] for k in keys}
    device = next(model.parameters()).device
    with torch.no_grad():
        for a in range(0, len(points), chunk):
            rays = {k: v.to(device) for k, v in surface_rays(points[a:a + chunk], normals[a:a + chunk], offset).items()}
            march = model.march(rays, samples, half_width, False, extra.get("mesh_guided", True), None, 0.0)
            surf = model.surface(rays, march, code_override)
            for k in keys:
                v = surf[k].float().cpu().numpy()
                out[k].append(v[:, 0] if k in ("alpha_t", "alpha_b") else v)
            if progress is not None:
                progress(min(a + chunk, len(points)), len(points))
    return {k: np.concatenate(v) for k, v in out.items()}


def pbr_maps(params: dict, frames: dict) -> dict:
    """glTF texture values (float, per texel) from the field's parameters and the UV frames:
    `base_color`, `specular_color` (F0 / 0.04 / 25), `roughness`, `normal` (tangent space, unit),
    `sheen_color`, `anisotropy` (direction x, y in the UV frame; strength)."""
    a_t = np.clip(params["alpha_t"], 1e-4, 1.0)
    a_b = np.clip(params["alpha_b"], 1e-4, 1.0)
    a_min, a_max = np.minimum(a_t, a_b), np.maximum(a_t, a_b)
    strength = np.sqrt(np.clip((a_max - a_min) / np.maximum(1.0 - a_min, 1e-6), 0.0, 1.0))
    t_s = params["tangent"]
    b_s = np.cross(params["normal"], t_s)
    direction = np.where((a_t >= a_b)[:, None], t_s, b_s)  # glTF's anisotropy direction has the larger α
    T, B, N = frames["tangent"], frames["bitangent"], frames["normal"]
    dx, dy = np.sum(direction * T, axis=1), np.sum(direction * B, axis=1)
    dlen = np.hypot(dx, dy)
    dx = np.where(dlen > 1e-8, dx / np.maximum(dlen, 1e-8), 1.0)
    dy = np.where(dlen > 1e-8, dy / np.maximum(dlen, 1e-8), 0.0)
    n = params["normal"]
    nt = np.stack([np.sum(n * T, axis=1), np.sum(n * B, axis=1), np.sum(n * N, axis=1)], axis=1)
    nt[:, 2] = np.maximum(nt[:, 2], 1e-3)  # a tangent-space normal points out of the surface
    nt /= np.linalg.norm(nt, axis=1, keepdims=True)
    return {"base_color": np.clip(params["albedo"], 0.0, 1.0),
            "specular_color": np.clip(params["f0"] / (0.04 * SPECULAR_FACTOR), 0.0, 1.0),
            "roughness": np.sqrt(a_min), "normal": nt, "sheen_color": np.clip(params["sheen"], 0.0, 1.0),
            "anisotropy": np.stack([dx, dy, strength], axis=1)}


def fill_gutter(image: np.ndarray, mask: np.ndarray, passes: int = 16) -> np.ndarray:
    """Texels outside the charts take the mean of their covered neighbours, `passes` rings out
    (so that bilinear filtering and mip-maps do not bleed the background into a chart's edge);
    texels still uncovered after that keep the mean of the covered ones."""
    import cv2

    img = image.astype(np.float32).copy()
    m = mask.astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    chans = img.shape[2] if img.ndim == 3 else 1
    img = img.reshape(mask.shape + (chans,))
    for _ in range(passes):
        if m.min() >= 1.0:
            break
        weight = cv2.filter2D(m, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        acc = np.stack([cv2.filter2D(img[..., c] * m, -1, kernel, borderType=cv2.BORDER_CONSTANT)
                        for c in range(chans)], axis=-1)
        grow = (m == 0) & (weight > 0)
        img[grow] = acc[grow] / weight[grow][:, None]
        m = np.where(grow, 1.0, m)
    if m.min() < 1.0 and mask.any():
        img[m == 0] = img[mask].mean(axis=0)
    return img if image.ndim == 3 else img[..., 0]


def to_image(values: np.ndarray, texels: Texels, fill: float = 0.0) -> np.ndarray:
    """(size, size, C) float image with the texel values at their places, gutters filled."""
    chans = values.shape[1] if values.ndim == 2 else 1
    img = np.full((texels.size, texels.size, chans), fill, np.float32)
    img[texels.rows, texels.cols] = values.reshape(len(texels.rows), chans)
    return fill_gutter(img, texels.mask)


JPEG_QUALITY = 92
"""Colour maps (base, specular, sheen) are JPEG at this quality; data maps (normal, roughness,
anisotropy) stay lossless PNG."""


def encode_image(image: np.ndarray, kind: str = "png") -> bytes:
    """8-bit PNG or JPEG bytes of a float image in [0, 1] (1 or 3 channels, RGB order)."""
    import cv2

    data = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    if data.ndim == 3 and data.shape[2] == 3:
        data = data[..., ::-1]
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if kind == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if kind == "jpeg" else ".png", np.ascontiguousarray(data), params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {kind.upper()} image")
    return buf.tobytes()


MIME = {"png": "image/png", "jpeg": "image/jpeg"}
TEXTURE_KINDS = {"base_color": "jpeg", "specular_color": "jpeg", "sheen_color": "jpeg", "metallic_roughness": "png",
                 "normal": "png", "anisotropy": "png"}


def texture_images(maps: dict, texels: Texels) -> dict:
    """Encoded bytes of each glTF texture (`TEXTURE_KINDS` says which format): `base_color`,
    `specular_color` and `sheen_color` (sRGB), `metallic_roughness` (G roughness, B metallic
    0), `normal` and `anisotropy` (linear, [-1, 1] → [0, 1])."""
    rough = maps["roughness"][:, None]
    mr = np.concatenate([np.zeros_like(rough), rough, np.zeros_like(rough)], axis=1)
    aniso = maps["anisotropy"].copy()
    aniso[:, :2] = aniso[:, :2] * 0.5 + 0.5
    out = {"base_color": to_image(linear_to_srgb(maps["base_color"]), texels),
           "specular_color": to_image(linear_to_srgb(maps["specular_color"]), texels),
           "sheen_color": to_image(linear_to_srgb(maps["sheen_color"]), texels),
           "metallic_roughness": to_image(mr, texels),
           "normal": to_image(maps["normal"] * 0.5 + 0.5, texels),
           "anisotropy": to_image(aniso, texels)}
    # Unit vectors again after the gutter's averaging (the viewer normalises, the validator does not care).
    for key in ("normal",):
        v = out[key] * 2.0 - 1.0
        v /= np.maximum(np.linalg.norm(v, axis=2, keepdims=True), 1e-6)
        out[key] = v * 0.5 + 0.5
    return {k: encode_image(v, TEXTURE_KINDS[k]) for k, v in out.items()}


# -- the asset -----------------------------------------------------------------------------------


@dataclass
class Asset:
    """Everything an export writes: geometry, per-region face lists, the captured look's
    textures, one look per material code (variants), lights and cameras."""

    mesh: UVMesh
    regions: list  # [(material name, face indices)]
    textures: dict  # name -> encoded image bytes (TEXTURE_KINDS), the field as trained
    lights: list  # [{"id", "type": "point"|"directional", "position" or "direction", "color", "intensity"}]
    cameras: list  # [{"id", "R" (world-to-camera), "t", "fx", "fy", "cx", "cy", "width", "height"}]
    variants: list = field(default_factory=list)  # [(material name, textures)]: every region in that code
    meta: dict = field(default_factory=dict)


ROOT_NODE = "stage (z up)"
Z_UP_TO_Y_UP = [-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]
"""Rotation (x, y, z, w) of −90° about x: the stage's +z becomes glTF's +y."""


def _quaternion(R: np.ndarray) -> list:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()
    return [float(v) for v in q / np.linalg.norm(q)]


def _look_rotation(direction: np.ndarray) -> np.ndarray:
    """A rotation whose −z axis (glTF's light and camera forward) points along `direction`."""
    f = np.asarray(direction, np.float64)
    f = f / max(np.linalg.norm(f), 1e-12)
    z = -f
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def write_glb(path: Path, asset: Asset) -> dict:
    """A glTF 2.0 binary: one mesh (a primitive per region), the textures, lights and cameras.
    Returns the file's size and parts."""
    import pygltflib as g

    m = asset.mesh
    blob = bytearray()
    views: list = []
    accessors: list = []

    def add_view(data: bytes, target=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        return len(views) - 1

    def add_accessor(arr: np.ndarray, kind: str, component: int, target, minmax: bool = False) -> int:
        view = add_view(arr.tobytes(), target)
        acc = g.Accessor(bufferView=view, componentType=component, count=int(arr.shape[0]), type=kind)
        if minmax:
            acc.min = [float(v) for v in arr.min(axis=0)]
            acc.max = [float(v) for v in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    pos = add_accessor(m.positions.astype(np.float32), "VEC3", g.FLOAT, g.ARRAY_BUFFER, minmax=True)
    nrm = m.normals / np.maximum(np.linalg.norm(m.normals, axis=1, keepdims=True), 1e-12)
    nor = add_accessor(nrm.astype(np.float32), "VEC3", g.FLOAT, g.ARRAY_BUFFER)
    tan = add_accessor(m.tangents.astype(np.float32), "VEC4", g.FLOAT, g.ARRAY_BUFFER)
    tex = add_accessor(m.uvs.astype(np.float32), "VEC2", g.FLOAT, g.ARRAY_BUFFER)

    images, textures = [], []

    def add_textures(look: dict, prefix: str) -> dict:
        index = {}
        for name, data in look.items():
            kind = TEXTURE_KINDS[name]
            images.append(g.Image(bufferView=add_view(data), mimeType=MIME[kind], name=f"{prefix}{name}"))
            textures.append(g.Texture(sampler=0, source=len(images) - 1, name=f"{prefix}{name}"))
            index[name] = len(textures) - 1
        return index

    def material(name: str, tex: dict):
        return g.Material(
            name=str(name), doubleSided=True,
            pbrMetallicRoughness=g.PbrMetallicRoughness(baseColorTexture=g.TextureInfo(index=tex["base_color"]),
                                                        metallicFactor=0.0, roughnessFactor=1.0,
                                                        metallicRoughnessTexture=g.TextureInfo(
                                                            index=tex["metallic_roughness"])),
            normalTexture=g.NormalMaterialTexture(index=tex["normal"]),
            extensions={
                "KHR_materials_specular": {"specularFactor": 1.0,
                                           "specularColorFactor": [SPECULAR_FACTOR] * 3,
                                           "specularColorTexture": {"index": tex["specular_color"]}},
                "KHR_materials_sheen": {"sheenColorFactor": [1.0, 1.0, 1.0],
                                        "sheenColorTexture": {"index": tex["sheen_color"]},
                                        "sheenRoughnessFactor": SHEEN_ROUGHNESS},
                "KHR_materials_anisotropy": {"anisotropyStrength": 1.0, "anisotropyRotation": 0.0,
                                             "anisotropyTexture": {"index": tex["anisotropy"]}},
            })

    captured = add_textures(asset.textures, "")
    materials = [material(name, captured) for name, _ in asset.regions]
    variant_materials = []
    for name, look in asset.variants:
        materials.append(material(f"as {name}", add_textures(look, f"{name}/")))
        variant_materials.append(len(materials) - 1)
    primitives = []
    big = len(m.positions) > 65535
    for r, (name, faces) in enumerate(asset.regions):
        idx = m.faces[faces].reshape(-1)
        ind = add_accessor(idx.astype(np.uint32 if big else np.uint16), "SCALAR",
                           g.UNSIGNED_INT if big else g.UNSIGNED_SHORT, g.ELEMENT_ARRAY_BUFFER)
        prim = g.Primitive(attributes=g.Attributes(POSITION=pos, NORMAL=nor, TANGENT=tan, TEXCOORD_0=tex),
                           indices=ind, material=r, mode=g.TRIANGLES)
        if variant_materials:
            prim.extensions = {"KHR_materials_variants": {"mappings": [
                {"material": mat, "variants": [v]} for v, mat in enumerate(variant_materials)]}}
        primitives.append(prim)

    nodes = [g.Node(name=ROOT_NODE, rotation=Z_UP_TO_Y_UP, children=[]), g.Node(name="garment", mesh=0)]
    nodes[0].children.append(1)
    lights_ext = []
    for light in asset.lights:
        entry = {"name": str(light["id"]), "type": light["type"], "color": [float(c) for c in light["color"]],
                 "intensity": float(light["intensity"])}
        lights_ext.append(entry)
        if light["type"] == "point":
            node = g.Node(name=f"light {light['id']}", translation=[float(v) for v in light["position"]])
        else:  # directional: glTF lights shine along −z of their node
            node = g.Node(name=f"light {light['id']}",
                          rotation=_quaternion(_look_rotation(-np.asarray(light["direction"], np.float64))))
        node.extensions = {"KHR_lights_punctual": {"light": len(lights_ext) - 1}}
        node.extras = {"light": str(light["id"])}  # three.js renames nodes; the id survives in userData
        nodes.append(node)
        nodes[0].children.append(len(nodes) - 1)
    cameras = []
    flip = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes (x right, y down, z forward) → glTF's
    for cam in asset.cameras:
        R = np.asarray(cam["R"], np.float64)
        centre = -R.T @ np.asarray(cam["t"], np.float64)
        w, h = float(cam["width"]), float(cam["height"])
        cameras.append(g.Camera(name=str(cam["id"]), type="perspective",
                                perspective=g.Perspective(yfov=float(2.0 * math.atan(h / (2.0 * cam["fy"]))),
                                                          aspectRatio=w / h, znear=float(cam.get("znear", 0.01)),
                                                          zfar=float(cam.get("zfar", 1000.0)))))
        nodes.append(g.Node(name=f"camera {cam['id']}", camera=len(cameras) - 1, translation=[float(v) for v in centre],
                            rotation=_quaternion(R.T @ flip)))
        nodes[0].children.append(len(nodes) - 1)

    used = ["KHR_materials_specular", "KHR_materials_sheen", "KHR_materials_anisotropy"]
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="garment-pipeline export"),
                   scene=0, scenes=[g.Scene(name=asset.meta.get("name", "garment"), nodes=[0])], nodes=nodes,
                   meshes=[g.Mesh(name="garment", primitives=primitives)], materials=materials,
                   textures=textures, images=images,
                   samplers=[g.Sampler(magFilter=g.LINEAR, minFilter=g.LINEAR_MIPMAP_LINEAR, wrapS=g.CLAMP_TO_EDGE,
                                       wrapT=g.CLAMP_TO_EDGE)],
                   accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=0)], cameras=cameras or [])
    gltf.extensions = {}
    if lights_ext:
        gltf.extensions["KHR_lights_punctual"] = {"lights": lights_ext}
        used.append("KHR_lights_punctual")
    if asset.variants:
        gltf.extensions["KHR_materials_variants"] = {"variants": [{"name": f"as {n}"} for n, _ in asset.variants]}
        used.append("KHR_materials_variants")
    gltf.extensionsUsed = used
    while len(blob) % 4:
        blob.append(0)
    gltf.buffers[0].byteLength = len(blob)
    gltf.set_binary_blob(bytes(blob))
    if asset.meta:
        gltf.asset.extras = asset.meta
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    gltf.save_binary(str(tmp))
    tmp.replace(path)
    return {"path": str(path), "bytes": path.stat().st_size,
            "texture_bytes": sum(len(v) for v in asset.textures.values())
            + sum(len(v) for _, look in asset.variants for v in look.values())}


def write_obj(path: Path, asset: Asset) -> dict:
    """Wavefront OBJ + MTL + PNG textures beside it (OBJ holds no lights, cameras or sheen
    colour maps beyond the MTL PBR extension's `Ps`; the stage frame is kept z-up)."""
    path = Path(path)
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    files = {}
    for key, data in asset.textures.items():
        files[key] = f"{stem}_{key}.{'jpg' if TEXTURE_KINDS[key] == 'jpeg' else 'png'}"
        (folder / files[key]).write_bytes(data)
    # roughness as its own grey map (map_Pr reads one channel)
    import cv2

    mr = cv2.imdecode(np.frombuffer(asset.textures["metallic_roughness"], np.uint8), cv2.IMREAD_COLOR)
    ok, buf = cv2.imencode(".png", mr[..., 1])
    files["roughness"] = f"{stem}_roughness.png"
    (folder / files["roughness"]).write_bytes(buf.tobytes())
    mtl_lines = []
    for name, _ in asset.regions:
        mtl_lines += [f"newmtl {name}", "Ka 0 0 0", "Kd 1 1 1", "Ks 1 1 1", "Pm 0", "Pr 1",
                      f"map_Kd {files['base_color']}", f"map_Ks {files['specular_color']}",
                      f"map_Pr {files['roughness']}", f"norm {files['normal']}", f"map_Ps {files['sheen_color']}", ""]
    (folder / f"{stem}.mtl").write_text("\n".join(mtl_lines))
    m = asset.mesh
    lines = [f"# garment-pipeline export: {len(m.positions)} vertices, {len(m.faces)} faces", f"mtllib {stem}.mtl"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in m.positions]
    # OBJ's v runs up the image; glTF's (and our atlas's) runs down.
    lines += [f"vt {u:.6f} {1.0 - v:.6f}" for u, v in m.uvs]
    lines += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in m.normals]
    for name, faces in asset.regions:
        lines.append(f"usemtl {name}")
        lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in (m.faces[faces] + 1)]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    size = path.stat().st_size + (folder / f"{stem}.mtl").stat().st_size + sum(
        (folder / f).stat().st_size for f in files.values())
    return {"path": str(path), "bytes": size, "texture_bytes": sum((folder / f).stat().st_size for f in files.values())}


def region_faces(assign: np.ndarray, names: list) -> list:
    """[(name, face indices)] from each face's assignment (F, K), regions in material order,
    empty ones dropped."""
    best = np.argmax(assign, axis=1) if assign.size else np.zeros(0, np.int64)
    out = []
    for k, name in enumerate(names or ["garment"]):
        faces = np.nonzero(best == k)[0]
        if len(faces):
            out.append((str(name), faces))
    if not out:
        out.append((str((names or ["garment"])[0]), np.arange(len(assign))))
    return out


def gltf_lights(light_table, exposure: float) -> list:
    """KHR_lights_punctual entries for a `LightTable`: colour = intensity / its largest channel."""
    out = []
    for k, lid in enumerate(light_table.ids):
        rgb = np.asarray(light_table.intensity[k], np.float64) * exposure
        peak = float(rgb.max())
        colour = (rgb / peak).tolist() if peak > 0 else [1.0, 1.0, 1.0]
        entry = {"id": lid, "color": colour, "intensity": max(peak, 0.0)}
        if light_table.is_point[k]:
            entry.update(type="point", position=light_table.pos[k].tolist())
        else:
            entry.update(type="directional", direction=light_table.pos[k].tolist())
        out.append(entry)
    return out


def make_asset(model, extra: dict, caster, light_table, cameras: list, size: int, variants: bool = False,
               name: str = "garment", length_unit: str = "m", say=print) -> Asset:
    """Unwrap `caster`'s mesh, bake the field into a `size`² atlas (and, with `variants`, one more
    atlas per material code with every region in that code), split the faces into material
    regions and gather the lights (a `LightTable`, or None) and cameras (sfm's cameras.json
    entries with their `id`)."""
    import time

    import torch

    t0 = time.perf_counter()
    say(f"export: unwrapping the mesh ({len(caster.faces)} faces) into a {size}² atlas (xatlas)")
    uvm = unwrap(caster.vertices, caster.faces, caster.vertex_normals, size)
    texels = rasterize(uvm, size)
    frames = texel_frames(uvm, texels)
    t_unwrap = time.perf_counter() - t0
    names = list(model.spec.material_names) or [f"material {k}" for k in range(model.spec.n_materials)]
    looks = [("captured", None)]
    if variants and model.spec.use_material and model.spec.n_materials > 1:
        codes = model.codes.detach()
        looks += [(names[k], codes[k:k + 1].expand_as(codes).clone()) for k in range(len(names))]
    elif variants:
        say("export: skipped material variants: the field has one material code")
    baked = []
    for look, override in looks:
        say(f"export: baking {len(texels.rows)} texels ({100.0 * len(texels.rows) / size ** 2:.0f} % of the atlas), "
            f"{'the field as trained' if override is None else 'every region as ' + look}")
        last = [0.0]

        def progress(done, total):
            if done == total or done / total - last[0] >= 0.25:
                last[0] = done / total
                say(f"export: baked {done}/{total} texels")

        params = bake_surface(model, extra, frames["point"], frames["normal"], code_override=override,
                              progress=progress)
        baked.append((look, texture_images(pbr_maps(params, frames), texels)))
    t_bake = time.perf_counter() - t0 - t_unwrap
    centroids = caster.vertices[caster.faces].mean(axis=1)
    cn = caster.vertex_normals[caster.faces].mean(axis=1)
    cn /= np.maximum(np.linalg.norm(cn, axis=1, keepdims=True), 1e-12)
    regions = region_faces(bake_surface(model, extra, centroids, cn)["assign"], names)
    exposure = float(torch.exp(model.log_exposure).item())
    lights = gltf_lights(light_table, exposure) if light_table is not None else []
    usage = {n: round(100.0 * len(f) / max(len(caster.faces), 1), 1) for n, f in regions}
    meta = {"name": name, "texture_size": size, "length_unit": length_unit, "exposure": exposure,
            "vertices": len(uvm.positions), "faces": len(uvm.faces), "texels": int(len(texels.rows)),
            "regions": usage, "variants": [n for n, _ in baked[1:]],
            "seconds": {"unwrap": round(t_unwrap, 2), "bake": round(t_bake, 2),
                        "total": round(time.perf_counter() - t0, 2)},
            "not_exported": ["the field's learned indirect term", "its per-side texture (baked from the side "
                             "the vertex normals face; the material is double-sided)", "its soft silhouette"]}
    return Asset(mesh=uvm, regions=regions, textures=baked[0][1], lights=lights, cameras=cameras,
                 variants=baked[1:], meta=meta)


# -- rendering an exported asset (the reference the browser's image is checked against) ----------


def decode_textures(textures: dict) -> dict:
    """Float images (RGB order, [0, 1]) of encoded texture bytes."""
    import cv2

    out = {}
    for name, data in textures.items():
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        out[name] = img[..., ::-1].astype(np.float32) / 255.0
    return out


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Texture lookups (N, C) at UVs (N, 2) (v down, texel centres at (i + 0.5) / size), clamped
    at the edges, as a glTF viewer's LINEAR filter does at the base mip level."""
    import cv2

    h, w = image.shape[:2]
    n = len(uv)
    cols = 1024  # OpenCV's remap takes maps under 32767 rows: lay the lookups out as a grid
    pad = (-n) % cols
    x = np.pad(uv[:, 0] * w - 0.5, (0, pad)).astype(np.float32).reshape(-1, cols)
    y = np.pad(uv[:, 1] * h - 0.5, (0, pad)).astype(np.float32).reshape(-1, cols)
    out = cv2.remap(image, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(x.size, -1)[:n]


def render_asset(asset: Asset, cam: dict, weights: np.ndarray, shadow_offset: float, look: dict | None = None,
                 caster=None) -> np.ndarray:
    """Linear RGB image (H, W, 3) of the exported asset at a camera (sfm's cameras.json form)
    with light k at RGB weight `weights[k]` (asset.lights order), shaded by the field's own BRDF
    (`brdf_cos_local`) from the textures alone, with ray-traced shadows: what the glTF holds,
    rendered without a browser's approximations."""
    import torch

    from ..radiance.shading import brdf_cos_local
    from ..raycast import MeshCaster, camera_rays

    m = asset.mesh
    caster = caster or MeshCaster(m.positions, m.faces)
    maps = decode_textures(look or asset.textures)
    w, h = int(cam["width"]), int(cam["height"])
    o, d = camera_rays(cam)
    hits = caster.cast_hits(o[:1], d, smooth=False)
    image = np.zeros((h * w, 3), np.float32)
    if len(hits["pix"]) == 0 or not asset.lights:
        return image.reshape(h, w, 3)
    f = m.faces[hits["prim"]]
    uvb = hits["uv"].astype(np.float64)
    bary = np.stack([1.0 - uvb[:, 0] - uvb[:, 1], uvb[:, 0], uvb[:, 1]], axis=1)[:, :, None]
    uv = np.sum(m.uvs[f] * bary, axis=1)
    N = np.sum(m.normals[f] * bary, axis=1)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    dirs = d[hits["pix"]]
    T = np.sum(m.tangents[f, :3] * bary, axis=1)
    T = T - N * np.sum(N * T, axis=1, keepdims=True)
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
    B = np.cross(N, T) * np.where(np.sum(m.tangents[f, 3:4] * bary, axis=1) < 0, -1.0, 1.0)
    # Double-sided, as glTF viewers do it: on a face seen from behind the whole frame turns over.
    facing = np.where(np.sum(N * dirs, axis=1) > 0, -1.0, 1.0)[:, None]
    N, T, B = N * facing, T * facing, B * facing
    s = {k: sample_bilinear(v, uv) for k, v in maps.items()}
    nt = s["normal"] * 2.0 - 1.0
    n = nt[:, 0:1] * T + nt[:, 1:2] * B + nt[:, 2:3] * N
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    a_min = np.clip(s["metallic_roughness"][:, 1], 0.0, 1.0) ** 2
    strength = np.clip(s["anisotropy"][:, 2], 0.0, 1.0)
    a_max = a_min + (1.0 - a_min) * strength ** 2
    adir = (s["anisotropy"][:, 0:1] * 2.0 - 1.0) * T + (s["anisotropy"][:, 1:2] * 2.0 - 1.0) * B
    t = adir - n * np.sum(n * adir, axis=1, keepdims=True)
    tl = np.linalg.norm(t, axis=1, keepdims=True)
    t = np.where(tl > 1e-8, t / np.maximum(tl, 1e-8), T)
    b = np.cross(n, t)
    points = o[0][None] + hits["t"][:, None] * dirs
    pos = np.array([l["position"] if l["type"] == "point" else l["direction"] for l in asset.lights], np.float64)
    is_point = np.array([l["type"] == "point" for l in asset.lights])
    inten = np.array([np.asarray(l["color"], np.float64) * l["intensity"] for l in asset.lights]) * np.asarray(weights)
    vis = caster.visibility(points, N, pos, is_point, shadow_offset)
    to = np.where(is_point[None, :, None], pos[None] - points[:, None], pos[None])
    dist = np.linalg.norm(to, axis=2)
    ldir = to / np.maximum(dist, 1e-12)[..., None]
    fall = np.where(is_point[None], 1.0 / np.maximum(dist, 1e-6) ** 2, 1.0)
    frame = np.stack([n, t, b], axis=-1)  # (R, 3, 3) columns n, t, b
    ll = np.einsum("rlc,rck->rlk", ldir, frame)
    vl = np.einsum("rc,rck->rk", -dirs, frame)[:, None, :]
    tt = lambda x: torch.from_numpy(np.ascontiguousarray(x, np.float32))  # noqa: E731
    f0 = srgb_to_linear(s["specular_color"]) * 0.04 * SPECULAR_FACTOR
    with torch.no_grad():
        rgb = brdf_cos_local(tt(srgb_to_linear(s["base_color"])), tt(f0), tt(a_max[:, None]), tt(a_min[:, None]),
                             tt(srgb_to_linear(s["sheen_color"])), tt(ll), tt(vl)).numpy()
    colour = np.sum(rgb * (fall * vis)[..., None] * inten[None], axis=1)
    image[hits["pix"]] = colour
    return image.reshape(h, w, 3)


def read_glb(path: Path) -> Asset:
    """An exported .glb read back (pygltflib): geometry, regions, the captured look's and the
    variants' textures, lights in the stage frame. Cameras are not read back."""
    import pygltflib as g

    gltf = g.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    dtypes = {g.FLOAT: np.float32, g.UNSIGNED_INT: np.uint32, g.UNSIGNED_SHORT: np.uint16}
    widths = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}

    def view_bytes(index: int) -> bytes:
        v = gltf.bufferViews[index]
        return blob[(v.byteOffset or 0):(v.byteOffset or 0) + v.byteLength]

    def accessor(index: int) -> np.ndarray:
        a = gltf.accessors[index]
        v = gltf.bufferViews[a.bufferView]
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        arr = np.frombuffer(blob, dtypes[a.componentType], count=a.count * widths[a.type], offset=start)
        return arr.reshape(a.count, widths[a.type]) if widths[a.type] > 1 else arr

    prims = gltf.meshes[0].primitives
    at = prims[0].attributes
    mesh = UVMesh(positions=accessor(at.POSITION).astype(np.float64), normals=accessor(at.NORMAL).astype(np.float64),
                  uvs=accessor(at.TEXCOORD_0).astype(np.float64), faces=np.zeros((0, 3), np.int64),
                  source=np.arange(gltf.accessors[at.POSITION].count), tangents=accessor(at.TANGENT).astype(np.float64))
    faces, regions = [], []
    start = 0
    for p in prims:
        f = accessor(p.indices).astype(np.int64).reshape(-1, 3)
        faces.append(f)
        regions.append((gltf.materials[p.material].name, np.arange(start, start + len(f))))
        start += len(f)
    mesh.faces = np.concatenate(faces)
    images = {im.name: view_bytes(im.bufferView) for im in gltf.images}
    captured = {k: v for k, v in images.items() if "/" not in k}
    variant_names = [v["name"][3:] for v in (gltf.extensions or {}).get("KHR_materials_variants", {}).get("variants", [])]
    variants = [(n, {k.split("/", 1)[1]: v for k, v in images.items() if k.startswith(n + "/")}) for n in variant_names]
    lights = []
    defs = (gltf.extensions or {}).get("KHR_lights_punctual", {}).get("lights", [])
    for node in gltf.nodes:
        ext = (node.extensions or {}).get("KHR_lights_punctual")
        if ext is None:
            continue
        d = defs[ext["light"]]
        entry = {"id": (node.extras or {}).get("light", d.get("name")), "type": d["type"], "color": d["color"],
                 "intensity": d["intensity"]}
        if d["type"] == "point":
            entry["position"] = list(node.translation)
        else:
            from scipy.spatial.transform import Rotation

            # the node's −z (where a glTF light shines) is minus the direction towards the light
            entry["direction"] = Rotation.from_quat(node.rotation).as_matrix()[:, 2].tolist()
        lights.append(entry)
    return Asset(mesh=mesh, regions=regions, textures=captured, lights=lights, cameras=[], variants=variants,
                 meta=dict(gltf.asset.extras or {}))
