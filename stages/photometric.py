"""Photometric stereo, mesh-normal helpers and normal fusion (a library module, not a stage).

Pure numpy, vectorised over pixels; importable without the pipeline. Conventions:

- A pixel's observations are `obs` (N, K, 3): linear RGB under each of K one-light shots.
- `light_dirs` (N, K, 3) are unit vectors from the surface point towards each light and
  `irradiance` (N, K, 3) the RGB irradiance each light delivers there (`light_geometry` builds
  both for point lights, with the 1/r² fall-off, and for distant lights given as directions).
- The Lambertian model is obs_kc = ρ_c · max(n · l_k, 0) · E_kc. Dividing by E_kc and averaging
  the channels gives one scalar per light, s_k = ρ̄ · (n · l_k), solved for m = ρ̄ n; the per-channel
  albedo follows from the normal. Albedo is in the units of the images (exposure · BRDF·π factor
  is not removed): it is relative, not absolute reflectance.
- Every function returns finite numbers for any finite input (dark, saturated, shadowed or
  ill-conditioned pixels get a fallback normal and confidence 0), never NaN or Inf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS = 1e-12


@dataclass(frozen=True)
class LightSet:
    """K lights: point lights (position) and/or distant lights (direction), RGB intensities.

    For a point light `intensity` is radiant intensity (irradiance = intensity / r²); for a
    distant light it is the irradiance on a surface facing it."""

    position: np.ndarray
    """(K, 3) point-light positions; rows of distant lights are ignored (zeros)."""
    direction: np.ndarray
    """(K, 3) unit directions towards distant lights; rows of point lights are zeros."""
    is_point: np.ndarray
    """(K,) bool."""
    intensity: np.ndarray
    """(K, 3) linear RGB."""

    @classmethod
    def from_lists(cls, positions=None, directions=None, intensities=None) -> LightSet:
        """Build from per-light entries: `positions[k]` or `directions[k]` (the other None), and
        `intensities[k]` as a scalar or an RGB triple (default 1)."""
        positions = list(positions) if positions is not None else None
        directions = list(directions) if directions is not None else None
        k = len(positions if positions is not None else directions)
        positions = positions or [None] * k
        directions = directions or [None] * k
        intensities = list(intensities) if intensities is not None else [1.0] * k
        if not (len(positions) == len(directions) == len(intensities) == k):
            raise ValueError("positions, directions and intensities must list the same lights")
        pos = np.zeros((k, 3))
        dirs = np.zeros((k, 3))
        point = np.zeros(k, bool)
        inten = np.zeros((k, 3))
        for i, (p, d, e) in enumerate(zip(positions, directions, intensities)):
            if (p is None) == (d is None):
                raise ValueError(f"light {i}: give exactly one of a position and a direction")
            if p is not None:
                pos[i] = np.asarray(p, float)
                point[i] = True
            else:
                d = np.asarray(d, float)
                norm = np.linalg.norm(d)
                if not np.isfinite(norm) or norm < 1e-9:
                    raise ValueError(f"light {i}: the direction must be a finite non-zero vector")
                dirs[i] = d / norm
            inten[i] = np.broadcast_to(np.asarray(e, float), 3)
        if not (np.isfinite(pos).all() and np.isfinite(inten).all()) or (inten < 0).any():
            raise ValueError("light positions and intensities must be finite, intensities >= 0")
        return cls(position=pos, direction=dirs, is_point=point, intensity=inten)

    def __len__(self) -> int:
        return len(self.is_point)

    def transformed(self, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> LightSet:
        """The same lights in another frame: x' = scale · R x + t (directions only rotate)."""
        R = np.asarray(R, float)
        pos = np.where(self.is_point[:, None], scale * self.position @ R.T + np.asarray(t, float), 0.0)
        dirs = np.where(self.is_point[:, None], 0.0, self.direction @ R.T)
        return LightSet(position=pos, direction=dirs, is_point=self.is_point.copy(), intensity=self.intensity.copy())


def light_geometry(lights: LightSet, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions towards each light (N, K, 3), RGB irradiance (N, K, 3) and the distance to
    each light (N, K; inf for distant lights) at `points` (N, 3)."""
    points = np.asarray(points, float)
    to_light = lights.position[None, :, :] - points[:, None, :]
    dist = np.linalg.norm(to_light, axis=2)
    dist_safe = np.maximum(dist, 1e-9)
    point = lights.is_point[None, :]
    dirs = np.where(point[..., None], to_light / dist_safe[..., None], lights.direction[None, :, :])
    falloff = np.where(point, 1.0 / dist_safe ** 2, 1.0)
    irradiance = lights.intensity[None, :, :] * falloff[..., None]
    return dirs, irradiance, np.where(point, dist, np.inf)


def channel_ratio(obs: np.ndarray, irradiance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """obs_c / E_c per light and channel (0 where the channel gets no light) and that lit mask."""
    lit = irradiance > EPS
    return np.where(lit, obs / np.where(lit, irradiance, 1.0), 0.0), lit


def reduce_observations(obs: np.ndarray, irradiance: np.ndarray) -> np.ndarray:
    """Per light one scalar s_k = mean over lit channels of obs_c / E_c (= ρ̄ · n·l for Lambertian)."""
    ratio, lit = channel_ratio(obs, irradiance)
    count = lit.sum(axis=-1)
    return np.where(count > 0, ratio.sum(axis=-1) / np.maximum(count, 1), 0.0)


@dataclass
class PSResult:
    """Per-pixel output of a photometric-stereo estimator."""

    normal: np.ndarray
    """(N, 3) unit normals (in the frame of the light directions)."""
    albedo: np.ndarray
    """(N, 3) relative RGB albedo (0 where unknown)."""
    confidence: np.ndarray
    """(N,) in [0, 1]: 1 / (1 + (predicted angular std / `ref_std_deg`)²); 0 where no estimate."""
    std_deg: np.ndarray
    """(N,) predicted angular standard deviation of the normal (degrees; capped at 180)."""
    used: np.ndarray
    """(N,) number of observations that carried weight."""


def _normal_matrix(l: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A = Σ_k w_k l_k l_kᵀ per pixel (N, 3, 3)."""
    return np.matmul((w[..., None] * l).transpose(0, 2, 1), l)


def _solve_weighted(s: np.ndarray, l: np.ndarray, w: np.ndarray, ridge: float, with_eig: bool = True):
    """Weighted least squares m = argmin Σ w_k (s_k − l_k·m)² per pixel, with a tiny ridge that
    keeps singular systems finite (their unobservable component goes to 0). Also the smallest
    eigenvalue of the (unregularised) normal matrix, the conditioning of the used lights."""
    A = _normal_matrix(l, w)
    b = np.matmul((w * s)[:, None, :], l)[:, 0, :]
    wsum = w.sum(axis=1)
    reg = ridge * np.maximum(wsum, 1.0)
    A_reg = A + reg[:, None, None] * np.eye(3)[None]
    m = np.linalg.solve(A_reg, b[..., None])[..., 0]
    m = np.nan_to_num(m, nan=0.0, posinf=0.0, neginf=0.0)
    lam_min = np.maximum(np.linalg.eigvalsh(A)[:, 0], 0.0) if with_eig else None
    return m, lam_min, wsum


def _project(l: np.ndarray, m: np.ndarray) -> np.ndarray:
    """l_k · m per pixel and light (N, K)."""
    return np.matmul(l, m[:, :, None])[..., 0]


def masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median along axis 1 of the entries where `mask` is True (0 where there are none)."""
    n, k = values.shape
    x = np.sort(np.where(mask, values, np.inf), axis=1)
    count = mask.sum(axis=1)
    lo = np.clip((count - 1) // 2, 0, max(k - 1, 0))
    hi = np.clip(count // 2, 0, max(k - 1, 0))
    rows = np.arange(n)
    med = 0.5 * (x[rows, lo] + x[rows, hi]) if k else np.zeros(n)
    return np.where(count > 0, med, 0.0)


def _finish(m, s, l, w, lam_min, used, obs, irradiance, fallback, noise_floor, ref_std_deg, min_lights,
            valid_pixel=None) -> PSResult:
    n = len(m)
    rho = np.linalg.norm(m, axis=1)
    ok = np.isfinite(rho) & (rho > EPS) & (used >= min_lights)
    if valid_pixel is not None:
        ok &= valid_pixel
    normal = np.where(ok[:, None], m / np.where(ok, rho, 1.0)[:, None], fallback)
    # Predicted angular noise: residual scale over the albedo and the light matrix's weakest
    # direction; the residual variance is blended with a floor (noise_floor · ρ̄) worth 2 extra
    # degrees of freedom so that 3 lights (zero residual) do not claim perfection.
    r = s - _project(l, m)
    dof = np.maximum(w.sum(axis=1) - 3.0, 0.0)
    var = (np.einsum("nk,nk->n", w, r * r) + 2.0 * (noise_floor * rho) ** 2) / (dof + 2.0)
    std = np.sqrt(var) / np.maximum(rho * np.sqrt(lam_min), EPS)
    std_deg = np.where(ok, np.degrees(np.minimum(std, np.pi)), 180.0)
    std_deg = np.nan_to_num(std_deg, nan=180.0, posinf=180.0)
    confidence = np.where(ok, 1.0 / (1.0 + (std_deg / ref_std_deg) ** 2), 0.0)
    # Per-channel albedo from the normal: ρ_c = Σ w (n·l) obs_c/E_c / Σ w (n·l)².
    shade = np.clip(_project(l, normal), 0.0, None)
    ratio, lit = channel_ratio(obs, irradiance)
    wc = w[..., None] * lit
    num = np.einsum("nkc,nk->nc", wc * ratio, shade)
    den = np.einsum("nkc,nk->nc", wc, shade * shade)
    # Where the fit failed this is the albedo under the fallback normal (e.g. the mesh's).
    albedo = np.where(den > EPS, num / np.maximum(den, EPS), 0.0)
    albedo = np.clip(np.nan_to_num(albedo, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None)
    del n
    return PSResult(normal=normal, albedo=albedo, confidence=confidence, std_deg=std_deg,
                    used=np.where(np.isfinite(used), used, 0).astype(np.int32))


def _fallback(fallback, n: int) -> np.ndarray:
    if fallback is None:
        out = np.zeros((n, 3))
        out[:, 2] = -1.0  # facing a camera looking down +z (OpenCV camera frame)
        return out
    fb = np.asarray(fallback, float)
    fb = np.broadcast_to(fb, (n, 3))
    norm = np.linalg.norm(fb, axis=1, keepdims=True)
    good = np.isfinite(norm) & (norm > EPS)
    return np.where(good, fb / np.where(good, norm, 1.0), np.array([0.0, 0.0, -1.0]))


def _sanitize(obs, light_dirs, irradiance):
    obs = np.nan_to_num(np.asarray(obs, float), nan=0.0, posinf=0.0, neginf=0.0)
    l = np.nan_to_num(np.asarray(light_dirs, float))
    norm = np.linalg.norm(l, axis=-1, keepdims=True)
    l = np.where(norm > EPS, l / np.maximum(norm, EPS), 0.0)
    irr = np.clip(np.nan_to_num(np.asarray(irradiance, float), nan=0.0, posinf=0.0), 0.0, None)
    return obs, l, irr


def ps_least_squares(obs, light_dirs, irradiance, valid=None, *, fallback=None, noise_floor: float = 0.01,
                     ref_std_deg: float = 3.0, ridge: float = 1e-9) -> PSResult:
    """Classic (Woodham) least-squares photometric stereo over every observation (or those in
    `valid`, (N, K) bool). No shadow or highlight handling: the baseline."""
    obs, l, irr = _sanitize(obs, light_dirs, irradiance)
    n, k = obs.shape[:2]
    w = np.ones((n, k)) if valid is None else np.asarray(valid, float)
    w = w * (np.abs(l).sum(axis=-1) > 0) * (irr.max(axis=-1) > EPS)
    s = reduce_observations(obs, irr)
    m, lam_min, _ = _solve_weighted(s, l, w, ridge)
    used = (w > 0).sum(axis=1)
    return _finish(m, s, l, w, lam_min, used, obs, irr, _fallback(fallback, n), noise_floor, ref_std_deg, 3)


def ps_robust(obs, light_dirs, irradiance, valid=None, *, saturation: float = 0.995, dark_level: float = 0.002,
              dark_frac: float = 0.05, min_cos: float = 0.05, prior=None, prior_cos: float = 0.0,
              view=None, specular_cos: float = 1.0, iterations: int = 6, tukey_c: float = 3.0,
              noise_floor: float = 0.01, ref_std_deg: float = 3.0, min_lights: int = 3, fallback=None,
              ridge: float = 1e-9) -> PSResult:
    """Robust photometric stereo for cloth: drops observations that the Lambertian model cannot
    explain, then iteratively reweighted least squares.

    Dropped up front: `valid` False (e.g. cast shadow from ray-cast visibility), any channel at or
    above `saturation`, darker than `dark_level` (absolute, all channels) or than `dark_frac` of the
    pixel's brightest normalised observation (attached shadow, unlit sequin metal), lights more
    than `prior_cos` below the horizon of the `prior` normal, and — with `view` (N, 3) unit vectors
    towards the camera — lights whose mirror direction about the prior normal lies within
    acos(`specular_cos`) of the view (where glints and silk highlights sit; 1.0 disables).
    Then `iterations` rounds of IRLS: observations below the current normal's horizon
    (n·l < `min_cos`) get weight 0, the others Tukey's biweight of their residual over `tukey_c`
    robust scales (MAD, floored at `noise_floor` · albedo): highlights, glints and sheen lie far
    above the Lambertian fit. Pixels left with fewer than `min_lights` observations get the
    fallback normal (default: the prior) and confidence 0."""
    obs, l, irr = _sanitize(obs, light_dirs, irradiance)
    n, k = obs.shape[:2]
    w0 = np.ones((n, k), bool) if valid is None else np.asarray(valid, bool).copy()
    w0 &= (np.abs(l).sum(axis=-1) > 0) & (irr.max(axis=-1) > EPS)
    w0 &= ~(obs >= saturation).any(axis=-1)
    w0 &= obs.max(axis=-1) > dark_level
    s = reduce_observations(obs, irr)
    smax = np.where(w0, s, 0.0).max(axis=1, keepdims=True, initial=0.0)
    w0 &= s > dark_frac * smax
    if prior is not None:
        pr = _fallback(prior, n)
        w0 &= _project(l, pr) > prior_cos
        if view is not None and specular_cos < 1.0:
            v = _fallback(view, n)
            mirror = 2.0 * np.einsum("ni,ni->n", pr, v)[:, None] * pr - v  # view reflected about n
            near_mirror = _project(l, mirror) > specular_cos
            # Keep them where dropping them would leave too few lights.
            keep_all = (w0 & ~near_mirror).sum(axis=1) < min_lights
            w0 &= ~near_mirror | keep_all[:, None]
        fb = pr if fallback is None else _fallback(fallback, n)
    else:
        fb = _fallback(fallback, n)
    w = w0.astype(float)
    m, _, _ = _solve_weighted(s, l, w, ridge, with_eig=False)
    for _ in range(max(iterations, 0)):
        rho = np.linalg.norm(m, axis=1)
        pred = _project(l, m)
        cos = pred / np.maximum(rho, EPS)[:, None]
        r = s - pred
        active = w0 & (cos > min_cos)
        mad = masked_median(np.abs(r), active)
        scale = np.maximum(1.4826 * mad, noise_floor * rho) * tukey_c
        u = r / np.maximum(scale, EPS)[:, None]
        tukey = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        w_new = active * tukey
        # Never let reweighting starve a pixel below min_lights: keep its previous weights then.
        starving = (w_new > 0.05).sum(axis=1) < min_lights
        w = np.where(starving[:, None], w, w_new)
        m, _, _ = _solve_weighted(s, l, w, ridge, with_eig=False)
    lam_min = np.maximum(np.linalg.eigvalsh(_normal_matrix(l, w))[:, 0], 0.0)
    used = (w > 0.05).sum(axis=1)
    return _finish(m, s, l, w, lam_min, used, obs, irr, fb, noise_floor, ref_std_deg, min_lights)


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (degrees) between unit vectors, robust near 0 and 180 (atan2 of cross and dot)."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def normalize(v: np.ndarray, fallback=(0.0, 0.0, 1.0)) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    good = np.isfinite(norm) & (norm > EPS)
    return np.where(good, v / np.where(good, norm, 1.0), np.asarray(fallback, float))


def fuse_normals(ps_normal: np.ndarray, ps_conf: np.ndarray, mesh_normal: np.ndarray, mesh_conf: np.ndarray,
                 mesh_weight: float = 0.2, deviation_deg: float = 0.0,
                 trust_ps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Confidence-weighted fusion of photometric and mesh normals (any shape (..., 3)):
    n = normalise(c_ps · n_ps + mesh_weight · c_mesh · n_mesh). Confident photometric normals carry
    the fine folds and weave; where photometric stereo is unsure (shadowed, dark, glinting,
    ill-conditioned) the mesh takes over. With `deviation_deg` > 0 the PS confidence is also
    divided by 1 + (θ / deviation_deg)², θ the angle between the two normals (weighted by the
    mesh's confidence): PS normals far from the surface's shape are more likely biased (sheen,
    glints) than detail. Where `trust_ps` (bool, the shape of `ps_conf`) is True the fall-off
    divides the mesh's weight instead: normals from a fit that models the glints and sheen
    (`specular_ps`) are kept where they leave a mesh that is wrong there (sequins defeat the
    multi-view matching behind it).
    Confidence: 1 − (1 − c_ps)(1 − mesh_weight · c_mesh)."""
    a = np.clip(np.nan_to_num(ps_conf), 0.0, 1.0)[..., None]
    mc = np.clip(np.nan_to_num(mesh_conf), 0.0, 1.0)[..., None]
    b = mesh_weight * mc
    if deviation_deg > 0:
        theta = angular_error_deg(np.nan_to_num(ps_normal), np.nan_to_num(mesh_normal))[..., None]
        gate = 1.0 / (1.0 + (theta / deviation_deg) ** 2)
        gated_ps = a * (mc * gate + (1.0 - mc))
        if trust_ps is None:
            a = gated_ps
        else:
            trust = np.asarray(trust_ps, bool)[..., None]
            a = np.where(trust, a, gated_ps)
            b = np.where(trust, b * gate, b)
    fused = a * np.nan_to_num(ps_normal) + b * np.nan_to_num(mesh_normal)
    fallback_dir = np.where(b > 0, mesh_normal, ps_normal)
    out = np.where(np.linalg.norm(fused, axis=-1, keepdims=True) > 1e-6, fused, fallback_dir)
    out = normalize(out)
    conf = 1.0 - (1.0 - a[..., 0]) * (1.0 - b[..., 0])
    return out, conf


def interpolate_vertex_normals(vertex_normals: np.ndarray, faces: np.ndarray, prim: np.ndarray,
                               uv: np.ndarray) -> np.ndarray:
    """Smooth normals at ray hits from per-vertex normals, barycentric (u, v) as open3d returns."""
    tri = faces[prim]
    wts = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return normalize(np.einsum("nk,nkc->nc", wts, vertex_normals[tri]))


def smooth_vertex_normals(normals: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """`iterations` rounds of averaging each vertex normal with its mesh neighbours' (renormalised):
    a reconstructed (TSDF) mesh is bumpy at the voxel scale, and its raw normals carry that noise."""
    from scipy import sparse

    if iterations <= 0 or len(faces) == 0:
        return normals
    n = len(normals)
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adjacency = sparse.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    adjacency.data[:] = 1.0  # an edge shared by two faces counts once
    adjacency = adjacency + sparse.identity(n, format="csr")
    out = normals
    for _ in range(iterations):
        out = normalize(adjacency @ out)
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    fn = np.cross(v1 - v0, v2 - v0)
    out = np.zeros_like(vertices, dtype=float)
    for i in range(3):
        np.add.at(out, faces[:, i], fn)
    return normalize(out)
