"""Five fabric appearances, physically based and linear in light.

Every fabric is a mix of three lobes evaluated per light: Lambertian diffuse, anisotropic GGX
specular (Smith height-correlated masking, Schlick Fresnel) and a Charlie sheen lobe
(Estevez & Kulla 2017). Textures are procedural in millimetres of cloth (s around, t down):
weave and twill, two-tone prints, seams with stitching, velvet pile crush and sequin facets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FABRIC_KINDS = ("cotton", "denim", "silk", "velvet", "sequins")


@dataclass(frozen=True)
class Fabric:
    name: str
    kind: str
    base: tuple[float, float, float]
    """Linear diffuse albedo of the main colour."""
    second: tuple[float, float, float]
    """Linear albedo of the print / twill weft / sequin metal colour."""
    roughness: tuple[float, float]
    """GGX alpha along the tangent (around the body) and the bitangent (down the warp)."""
    f0: float
    sheen: float
    """Sheen strength (0 for none)."""
    seed: int

    def to_json(self) -> dict:
        return {"name": self.name, "kind": self.kind, "base": list(self.base), "second": list(self.second),
                "roughness": list(self.roughness), "f0": self.f0, "sheen": self.sheen}


def _hsv_to_linear_rgb(h: float, s: float, v: float) -> tuple[float, float, float]:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return tuple(float(c ** 2.2) for c in rgb)  # sRGB-ish display colour to linear albedo


def random_fabric(kind: str, rng: np.random.Generator) -> Fabric:
    hue = float(rng.uniform(0, 1))
    seed = int(rng.integers(0, 2**31 - 1))
    if kind == "cotton":
        return Fabric("cotton", kind, _hsv_to_linear_rgb(hue, rng.uniform(0.2, 0.5), 0.85),
                      _hsv_to_linear_rgb((hue + 0.5) % 1, 0.6, 0.6), (0.8, 0.8), 0.04, 0.0, seed)
    if kind == "denim":
        return Fabric("denim", kind, _hsv_to_linear_rgb(rng.uniform(0.58, 0.64), 0.75, 0.55),
                      _hsv_to_linear_rgb(0.6, 0.08, 0.85), (0.6, 0.6), 0.04, 0.0, seed)
    if kind == "silk":
        return Fabric("silk", kind, _hsv_to_linear_rgb(hue, rng.uniform(0.4, 0.7), 0.8),
                      _hsv_to_linear_rgb(hue, 0.3, 0.95), (0.32, 0.07), 0.06, 0.0, seed)
    if kind == "velvet":
        return Fabric("velvet", kind, _hsv_to_linear_rgb(hue, 0.8, 0.45),
                      _hsv_to_linear_rgb(hue, 0.5, 0.9), (0.7, 0.7), 0.03, 1.0, seed)
    if kind == "sequins":
        gold = rng.uniform() < 0.5
        metal = (0.95, 0.75, 0.35) if gold else (0.9, 0.9, 0.92)
        return Fabric("sequins", kind, _hsv_to_linear_rgb(hue, 0.5, 0.25), metal, (0.05, 0.05), 0.9, 0.0, seed)
    raise ValueError(f"unknown fabric kind {kind!r}")


class ValueNoise:
    """Smooth lattice noise in [0, 1] from a seeded table (vectorised, deterministic)."""

    def __init__(self, seed: int, size: int = 256):
        self.table = np.random.default_rng(seed).random((size, size))
        self.size = size

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = x - x0
        fy = y - y0
        fx = fx * fx * (3 - 2 * fx)
        fy = fy * fy * (3 - 2 * fy)
        i = x0.astype(np.int64) % self.size
        j = y0.astype(np.int64) % self.size
        i1 = (i + 1) % self.size
        j1 = (j + 1) % self.size
        t = self.table
        top = t[i, j] * (1 - fx) + t[i1, j] * fx
        bottom = t[i, j1] * (1 - fx) + t[i1, j1] * fx
        return top * (1 - fy) + bottom * fy

    def fractal(self, x, y, octaves: int = 3) -> np.ndarray:
        total, norm, scale = 0.0, 0.0, 1.0
        for k in range(octaves):
            total = total + self(x * scale + 17.3 * k, y * scale - 9.1 * k) / scale
            norm += 1.0 / scale
            scale *= 2.0
        return total / norm


def _mix(a, b, w):
    return np.asarray(a)[None, :] * (1 - w)[:, None] + np.asarray(b)[None, :] * w[:, None]


@dataclass
class Appearance:
    """Per-sample BRDF parameters after textures."""

    albedo: np.ndarray  # (n, 3)
    f0: np.ndarray  # (n, 3)
    alpha_t: np.ndarray  # (n,)
    alpha_b: np.ndarray  # (n,)
    sheen: np.ndarray  # (n, 3)
    normal: np.ndarray  # (n, 3) shading normal
    tangent: np.ndarray  # (n, 3)
    bitangent: np.ndarray  # (n, 3)


def seam_distance(s_mm: np.ndarray, t_mm: np.ndarray, seams_s: list[np.ndarray], seams_t: list[float]):
    """Distance (mm) to the nearest seam line; seams_s are per-sample s positions of vertical seams."""
    d = np.full(s_mm.shape, np.inf)
    for seam in seams_s:
        d = np.minimum(d, np.abs(s_mm - seam))
    for seam in seams_t:
        d = np.minimum(d, np.abs(t_mm - seam))
    return d


def appearance(fabric: Fabric, s: np.ndarray, t: np.ndarray, seam_d: np.ndarray, normal: np.ndarray,
               tangent: np.ndarray, bitangent: np.ndarray) -> Appearance:
    """Textured BRDF parameters of `fabric` at cloth coordinates s, t (mm)."""
    n = len(s)
    noise = ValueNoise(fabric.seed)
    base = np.asarray(fabric.base)
    second = np.asarray(fabric.second)
    f0 = np.full((n, 3), fabric.f0)
    alpha_t = np.full(n, fabric.roughness[0])
    alpha_b = np.full(n, fabric.roughness[1])
    sheen = np.zeros((n, 3))
    dh_ds = np.zeros(n)
    dh_dt = np.zeros(n)
    # Two-tone print at two scales (blobs of 1–4 cm with crisp edges): the texture that feature
    # matchers lock on to, as on a printed fabric.
    coarse = noise.fractal(s / 35.0, t / 35.0)
    fine = noise.fractal(s / 14.0 + 91.0, t / 14.0 - 37.0)
    print_mask = np.clip(np.maximum((coarse - 0.56) * 14.0, (fine - 0.6) * 14.0), 0.0, 1.0)
    mottle = 0.85 + 0.3 * noise.fractal(s / 9.0 + 50, t / 9.0 + 50)
    if fabric.kind == "cotton":
        weave = 0.5 + 0.5 * np.sin(2 * np.pi * s / 1.1) * np.sin(2 * np.pi * t / 1.1)
        albedo = _mix(base, second, print_mask) * (mottle * (0.93 + 0.07 * weave))[:, None]
        slub = 12.0
        dh_ds = 0.08 * (noise(s / slub + 3.1, t / slub) - noise(s / slub + 3.0, t / slub)) * 10.0
        dh_dt = 0.08 * (noise(s / slub + 3.0, t / slub + 0.1) - noise(s / slub + 3.0, t / slub)) * 10.0
    elif fabric.kind == "denim":
        period = 9.0
        phase = 2 * np.pi * (s + t) / period
        wale = 0.5 + 0.5 * np.sin(phase)
        wash = noise.fractal(s / 60.0, t / 60.0)
        albedo = _mix(base, second, 0.15 + 0.25 * wale * wash + 0.35 * print_mask * wash) * mottle[:, None]
        slope = 0.12 * np.cos(phase)
        dh_ds = slope
        dh_dt = slope
    elif fabric.kind == "silk":
        sheen_band = noise.fractal(s / 30.0, t / 80.0)
        albedo = _mix(base, second, 0.25 * print_mask) * (0.92 + 0.16 * sheen_band)[:, None]
        f0 = f0 * (0.6 + 0.8 * base / base.max())[None, :]
    elif fabric.kind == "velvet":
        crush = 25.0
        albedo = _mix(base, base * 0.6, print_mask) * mottle[:, None]
        sheen = _mix(second, second * 0.5, print_mask) * 0.9
        dh_ds = 0.1 * (noise(s / crush + 0.1, t / crush) - noise(s / crush, t / crush)) * 10.0
        dh_dt = 0.1 * (noise(s / crush, t / crush + 0.1) - noise(s / crush, t / crush)) * 10.0
    elif fabric.kind == "sequins":
        albedo = np.tile(base, (n, 1)) * mottle[:, None]
        f0 = np.full((n, 3), 0.04)
        alpha_t[:] = 0.5
        alpha_b[:] = 0.5
        spacing, radius = 7.0, 3.0
        row = np.floor(t / (spacing * 0.866))
        shift = (row % 2) * spacing / 2
        col = np.floor((s + shift) / spacing)
        cs = col * spacing + spacing / 2 - shift
        ct = row * spacing * 0.866 + spacing * 0.433
        inside = (s - cs) ** 2 + (t - ct) ** 2 < radius ** 2
        cell = (np.abs(row.astype(np.int64)) * 7919 + np.abs(col.astype(np.int64)) * 104729) % 65536
        tilt_rng = ValueNoise(fabric.seed + 1, size=256)
        ang = 2 * np.pi * tilt_rng(cell % 256 + 0.5, cell // 256 + 0.5)
        tilt = 0.35 * tilt_rng(cell // 256 + 100.5, cell % 256 + 0.5)  # up to ~20°
        dh_ds = np.where(inside, np.tan(tilt) * np.cos(ang), 0.0)
        dh_dt = np.where(inside, np.tan(tilt) * np.sin(ang), 0.0)
        f0 = np.where(inside[:, None], second[None, :], f0)
        albedo = np.where(inside[:, None], 0.02, albedo)
        alpha_t = np.where(inside, fabric.roughness[0], alpha_t)
        alpha_b = np.where(inside, fabric.roughness[1], alpha_b)
    else:
        raise ValueError(fabric.kind)
    # Seams: the seam line itself is darker (shadowed fold of fabric) and a contrasting stitch
    # runs 4 mm beside it in dashes.
    albedo = albedo * np.where(seam_d < 1.5, 0.7, 1.0)[:, None]
    along = np.where(np.isfinite(seam_d), s + t, 0.0)
    stitch = (np.abs(seam_d - 4.0) < 0.7) & (np.mod(along, 4.0) < 2.4)
    albedo = np.where(stitch[:, None], np.asarray([0.75, 0.72, 0.6])[None, :], albedo)
    tilt_normal = normal - (dh_ds[:, None] * tangent) - (dh_dt[:, None] * bitangent)
    tilt_normal = tilt_normal / np.linalg.norm(tilt_normal, axis=1, keepdims=True)
    # Keep the anisotropy frame orthonormal around the perturbed normal.
    tangent = tangent - np.sum(tangent * tilt_normal, axis=1, keepdims=True) * tilt_normal
    tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    bitangent = np.cross(tilt_normal, tangent)
    return Appearance(albedo=np.clip(albedo, 0.0, 0.95), f0=np.clip(f0, 0.0, 1.0), alpha_t=alpha_t,
                      alpha_b=alpha_b, sheen=sheen, normal=tilt_normal, tangent=tangent, bitangent=bitangent)


def _smith_lambda(w_n, w_t, w_b, alpha_t, alpha_b):
    cos2 = np.maximum(w_n * w_n, 1e-12)
    return 0.5 * (-1.0 + np.sqrt(1.0 + (alpha_t ** 2 * w_t ** 2 + alpha_b ** 2 * w_b ** 2) / cos2))


def brdf_cos(app: Appearance, light_dir: np.ndarray, view_dir: np.ndarray) -> np.ndarray:
    """f(l, v) · max(n·l, 0) for every sample: (n, 3). Directions are unit, pointing away from the surface."""
    n, t, b = app.normal, app.tangent, app.bitangent
    n_l = np.sum(n * light_dir, axis=1)
    n_v = np.maximum(np.sum(n * view_dir, axis=1), 1e-4)
    lit = n_l > 0
    n_l_c = np.maximum(n_l, 1e-6)
    h = light_dir + view_dir
    h_len = np.linalg.norm(h, axis=1, keepdims=True)
    h = np.where(h_len > 1e-8, h / np.maximum(h_len, 1e-12), n)  # l = -v: no half vector; such light is unlit
    h_n = np.sum(h * n, axis=1)
    h_t = np.sum(h * t, axis=1)
    h_b = np.sum(h * b, axis=1)
    at, ab = app.alpha_t, app.alpha_b
    denom = np.maximum((h_t / at) ** 2 + (h_b / ab) ** 2 + h_n ** 2, 1e-30)
    d = 1.0 / (np.pi * at * ab * denom ** 2)
    lam_l = _smith_lambda(n_l_c, np.sum(light_dir * t, axis=1), np.sum(light_dir * b, axis=1), at, ab)
    lam_v = _smith_lambda(n_v, np.sum(view_dir * t, axis=1), np.sum(view_dir * b, axis=1), at, ab)
    g = 1.0 / (1.0 + lam_l + lam_v)
    v_h = np.clip(np.sum(view_dir * h, axis=1), 0.0, 1.0)
    fresnel = app.f0 + (1.0 - app.f0) * ((1.0 - v_h) ** 5)[:, None]
    spec = fresnel * (d * g / (4.0 * n_l_c * n_v))[:, None]
    diffuse = app.albedo / np.pi * (1.0 - app.f0.max(axis=1, keepdims=True))
    # Charlie sheen with Neubelt's visibility: the grazing-angle brightening of velvet pile.
    sin_h = np.sqrt(np.clip(1.0 - h_n ** 2, 0.0, 1.0))
    r = 0.35
    d_sheen = (2.0 + 1.0 / r) * sin_h ** (1.0 / r) / (2.0 * np.pi)
    v_sheen = 1.0 / (4.0 * (n_l_c + n_v - n_l_c * n_v))
    sheen = app.sheen * (d_sheen * v_sheen)[:, None]
    return np.where(lit[:, None], (diffuse + spec + sheen) * n_l_c[:, None], 0.0)
