"""Photometric stereo with specular and sheen lobes (a library module, not a stage).

Sequins, metallic threads, satin and velvet break the Lambertian model that `photometric.ps_robust`
fits: a mirror-like facet is dark under every light but the few whose half vector lies near its
normal, and a pile fabric brightens at grazing half angles. This estimator fits, per pixel, the
irradiance-normalised observations s_k (`photometric.reduce_observations`) with three lobes whose
shapes follow from the normal n, the light directions l_k and the view v:

    s_k ≈ ρ · max(n·l_k, 0) + σ · D_GGX(n·h_k; α) / (4 n·v) + η · D_sheen(n·h_k) · V(n·l_k, n·v) · n·l_k

(h_k the half vector of l_k and v; isotropic GGX; the Charlie sheen distribution with Neubelt's
visibility), with ρ, σ, η ≥ 0. For a candidate normal and roughness the three weights are a
non-negative least-squares problem in closed form; the normal and the roughness are searched on
a grid (coarse, around the half vector of the brightest light and around the prior normal, then
fine around the best), so there is no local minimum to fall into. The residuals are relative
(weights 1 / (rel_noise · s_k + abs_noise / E_k)²): a glint's faint tail under the neighbouring
lights, not only its peak, says where the facet points. Saturated observations are left out of
the fit (their light still seeds the search).

The angular standard deviation comes from the residual surface: candidates are weighted by
exp(−Δχ² / 2), the residual scaled by its own reduced value when the model does not fit to the
noise. Every output is finite for any finite input. The model has six unknowns (two angles, the
roughness, three weights): a pixel needs `min_dof` usable observations more than that, or one
fewer for the fit without the sheen lobe; one with fewer (or fewer than `min_lights`) keeps its
fallback normal with confidence 0.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from . import photometric as ps

SHEEN_EPS = 1e-6


@dataclass
class SpecularResult:
    """Per-pixel output of `ps_specular`."""

    normal: np.ndarray
    """(N, 3) unit normals (the fallback where the pixel has too few observations)."""
    albedo: np.ndarray
    """(N, 3) relative RGB diffuse albedo, in the units of `photometric.PSResult.albedo`."""
    specular: np.ndarray
    """(N, 3) RGB weight of the GGX lobe (relative, like the albedo)."""
    sheen: np.ndarray
    """(N, 3) RGB weight of the sheen lobe."""
    roughness: np.ndarray
    """(N,) GGX alpha of the best fit."""
    confidence: np.ndarray
    """(N,) in [0, 1]: 1 / (1 + (std_deg / ref_std_deg)²); 0 where no estimate."""
    std_deg: np.ndarray
    """(N,) angular standard deviation of the normal from the residual surface (degrees)."""
    used: np.ndarray
    """(N,) observations in the fit."""


def tangent_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to each unit vector of `n` (..., 3)."""
    helper = np.where(np.abs(n[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    t1 = ps.normalize(np.cross(n, helper))
    return t1, np.cross(n, t1)


def disc_offsets(radius: float, step: float) -> np.ndarray:
    """(M, 2) points of a square grid of spacing `step` inside a disc of `radius` (tangent-plane
    units: tan of the angle), the centre included."""
    count = int(np.floor(radius / step + 1e-9))
    r = np.arange(-count, count + 1) * step
    a, b = np.meshgrid(r, r)
    keep = a * a + b * b <= radius * radius + 1e-12
    return np.stack([a[keep], b[keep]], axis=1)


def candidates(centres: list[np.ndarray], offsets: np.ndarray) -> np.ndarray:
    """(P, M·len(centres), 3) unit normals: each centre (P, 3) moved by every tangent offset."""
    out = []
    for centre in centres:
        t1, t2 = tangent_frame(centre)
        out.append(centre[:, None, :] + offsets[None, :, 0:1] * t1[:, None, :] + offsets[None, :, 1:2] * t2[:, None, :])
    return ps.normalize(np.concatenate(out, axis=1))


def ggx(cos_h: np.ndarray, alpha) -> np.ndarray:
    """Isotropic GGX normal distribution D(θ_h) = α² / (π ((α² − 1) cos²θ_h + 1)²); `alpha` a
    number or an array that broadcasts against `cos_h`."""
    return ggx_cos2(cos_h * cos_h, alpha)


def ggx_cos2(cos2: np.ndarray, alpha, out: np.ndarray | None = None) -> np.ndarray:
    """`ggx` from cos²θ_h, written into `out` (an array of cos2's shape) if given: the candidate
    search evaluates it for every roughness over (pixels × normals × lights)."""
    a2 = alpha * alpha
    if out is None:
        out = np.array((a2 - 1.0) * cos2)
    else:
        np.multiply(a2 - 1.0, cos2, out=out)
    out += 1.0
    np.square(out, out=out)
    return np.divide(a2 / np.pi, out, out=out)


def charlie(cos_h: np.ndarray, r: float) -> np.ndarray:
    """Charlie sheen distribution (Estevez & Kulla 2017): (2 + 1/r) sin^(1/r) θ_h / (2π)."""
    sin_h = np.sqrt(np.clip(1.0 - cos_h * cos_h, 0.0, 1.0))
    return (2.0 + 1.0 / r) * sin_h ** (1.0 / r) / (2.0 * np.pi)


def nnls(A: dict, b: list, sss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """min_x xᵀAx − 2bᵀx + sss subject to x ≥ 0, for n ≤ 3 unknowns on arrays of any shape:
    `A[(i, j)]` (i ≤ j) and `b[i]` are arrays, `sss` the data's weighted sum of squares. Every
    subset of free unknowns is solved in closed form (Cramer); the optimum is the feasible subset
    solution of least residual (x = 0 when none is). Returns (residual, x of shape (..., n))."""
    n = len(b)

    def a(i, j):
        return A[(min(i, j), max(i, j))]

    best_res = np.array(np.broadcast_arrays(sss, b[0])[0], dtype=float, copy=True)
    best_x = np.zeros(best_res.shape + (n,))
    for size in range(1, n + 1):
        for subset in itertools.combinations(range(n), size):
            if size == 1:
                (i,) = subset
                den = a(i, i)
                ok = den > 1e-30
                xs = [np.where(ok, b[i] / np.where(ok, den, 1.0), 0.0)]
            elif size == 2:
                i, j = subset
                det = a(i, i) * a(j, j) - a(i, j) ** 2
                ok = det > 1e-12 * a(i, i) * a(j, j) + 1e-300
                inv = 1.0 / np.where(ok, det, 1.0)
                xs = [(b[i] * a(j, j) - b[j] * a(i, j)) * inv, (b[j] * a(i, i) - b[i] * a(i, j)) * inv]
            else:
                m = [[a(i, j) for j in range(3)] for i in range(3)]
                c00 = m[1][1] * m[2][2] - m[1][2] * m[2][1]
                c01 = m[1][2] * m[2][0] - m[1][0] * m[2][2]
                c02 = m[1][0] * m[2][1] - m[1][1] * m[2][0]
                det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02
                ok = det > 1e-12 * m[0][0] * m[1][1] * m[2][2] + 1e-300
                inv = 1.0 / np.where(ok, det, 1.0)
                c11 = m[0][0] * m[2][2] - m[0][2] * m[2][0]
                c12 = m[0][2] * m[1][0] - m[0][0] * m[1][2]
                c22 = m[0][0] * m[1][1] - m[0][1] * m[1][0]
                xs = [(c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv,
                      (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv,
                      (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv]
            feasible = ok
            for x in xs:
                feasible = feasible & (x >= 0.0)
            res = sss - sum(x * b[i] for x, i in zip(xs, subset))
            better = feasible & (res < best_res)
            best_res = np.where(better, res, best_res)
            for x, i in zip(xs, subset):
                best_x[..., i] = np.where(better, x, best_x[..., i])
    return best_res, best_x


def lobe_bases(n: np.ndarray, l: np.ndarray, h: np.ndarray, v: np.ndarray, sheen_roughness: float | None,
               nv_floor: float = 0.05):
    """For candidate normals n (P, M, 3), lights l and half vectors h (P, K, 3), view v (P, 3):
    the Lambertian basis max(n·l, 0), cos θ_h = n·h, the lit mask, 1 / (4 n·v) and the sheen
    basis (None without sheen), each (P, M, K) (1 / (4 n·v) is (P, M, 1))."""
    cos_l = np.matmul(n, np.swapaxes(l, 1, 2))
    cos_h = np.clip(np.matmul(n, np.swapaxes(h, 1, 2)), 0.0, 1.0)
    nv = np.maximum(np.einsum("pmc,pc->pm", n, v), nv_floor)[..., None]
    lit = cos_l > 0.0
    diffuse = np.maximum(cos_l, 0.0)
    sheen = None
    if sheen_roughness:
        nl = np.maximum(cos_l, SHEEN_EPS)
        sheen = np.where(lit, charlie(cos_h, sheen_roughness) * nl / (4.0 * (nl + nv - nl * nv)), 0.0)
    return diffuse, cos_h, lit, 0.25 / nv, sheen


def _wsum(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Σ_k x[p, m, k] · w[p, k] as a batched matrix-vector product (P, M)."""
    return np.matmul(x, w[:, :, None])[..., 0]


def fit_candidates(n, s, w, l, h, v, alphas, sheen_roughness):
    """Best weighted residual over `alphas` for every candidate normal: (residual (P, M), lobe
    weights (P, M, 3) as ρ, σ, η, index of the best alpha (P, M))."""
    diffuse, cos_h, lit, inv4nv, sheen = lobe_bases(n, l, h, v, sheen_roughness)
    ws = w * s
    sss = (ws * s).sum(axis=-1)[:, None]
    A = {(0, 0): _wsum(diffuse * diffuse, w)}
    b = [_wsum(diffuse, ws), None]
    if sheen is not None:
        A[(2, 2)] = _wsum(sheen * sheen, w)
        A[(0, 2)] = _wsum(diffuse * sheen, w)
        b.append(_wsum(sheen, ws))
    cos2 = cos_h * cos_h
    scale = inv4nv * lit
    best = None
    g = np.empty_like(cos2)
    for index, alpha in enumerate(alphas):
        ggx_cos2(cos2, alpha, out=g)
        g *= scale
        A[(1, 1)] = _wsum(g * g, w)
        A[(0, 1)] = _wsum(g * diffuse, w)
        if sheen is not None:
            A[(1, 2)] = _wsum(g * sheen, w)
        b[1] = _wsum(g, ws)
        res, x = nnls(A, b, sss)
        if best is None:
            best = [res, x, np.zeros(res.shape, np.int64)]
        else:
            better = res < best[0]
            best = [np.where(better, res, best[0]), np.where(better[..., None], x, best[1]),
                    np.where(better, index, best[2])]
    res, x, a = best
    if x.shape[-1] == 2:
        x = np.concatenate([x, np.zeros(x.shape[:-1] + (1,))], axis=-1)
    return np.maximum(res, 0.0), x, a


def ps_specular(obs, light_dirs, irradiance, valid=None, *, view, prior, saturation: float = 0.995,
                alphas=(0.02, 0.05, 0.1, 0.2, 0.35), coarse_alphas=(0.05, 0.25),
                sheen_roughness: float | None = 0.5, search_deg: float = 20.0, step_deg: float = 5.0,
                rel_noise: float = 0.05, abs_noise: float = 0.002, ref_std_deg: float = 3.0, min_lights: int = 4,
                min_dof: int = 2, fallback=None, chunk: int = 512, threads: int = 1) -> SpecularResult:
    """Per-pixel normal from a Lambertian + GGX + sheen fit (module docstring). `obs` (N, K, 3)
    linear RGB, `light_dirs` and `irradiance` (N, K, 3) as for `photometric.ps_robust`, `valid`
    (N, K) False for shadowed lights, `view` (N, 3) unit vectors towards the camera, `prior`
    (N, 3) a normal to search around (e.g. the mesh's). The search covers `search_deg` around the
    brightest light's half vector and around the prior at `step_deg` with `coarse_alphas`, then
    ± `step_deg` around the best at half the step and ± half the step at a quarter, with
    `alphas`; `threads` chunks of `chunk` pixels are fitted at once (numpy releases the GIL in its
    array operations)."""
    obs, l, irr = ps._sanitize(obs, light_dirs, irradiance)
    n_pix, k = obs.shape[:2]
    lit_light = (np.abs(l).sum(axis=-1) > 0) & (irr.max(axis=-1) > ps.EPS)
    usable = lit_light if valid is None else lit_light & np.asarray(valid, bool)
    saturated = (obs >= saturation).any(axis=-1)
    ok = usable & ~saturated
    s = ps.reduce_observations(obs, irr)
    e_min = np.where(irr > ps.EPS, irr, np.inf).min(axis=-1)
    noise = abs_noise / np.where(np.isfinite(e_min), e_min, 1.0)
    v = ps._fallback(view, n_pix)
    pr = ps._fallback(prior, n_pix)
    fb = pr if fallback is None else ps._fallback(fallback, n_pix)
    if k == 0 or n_pix == 0:
        zeros = np.zeros((n_pix, 3))
        return SpecularResult(normal=fb.copy(), albedo=zeros, specular=zeros.copy(), sheen=zeros.copy(),
                              roughness=np.zeros(n_pix), confidence=np.zeros(n_pix), std_deg=np.full(n_pix, 180.0),
                              used=np.zeros(n_pix, np.int32))
    h = ps.normalize(l + v[:, None, :])
    brightest = np.where(usable, s, -np.inf).argmax(axis=1)
    peak = h[np.arange(n_pix), brightest]
    coarse = disc_offsets(np.tan(np.radians(search_deg)), np.tan(np.radians(step_deg)))
    step = np.tan(np.radians(step_deg))
    mid = disc_offsets(step, step / 2.0)
    fine = disc_offsets(step / 2.0, step / 4.0)
    normal = fb.copy()
    roughness = np.zeros(n_pix)
    std_deg = np.full(n_pix, 180.0)
    used = ok.sum(axis=1)
    # Two angles, the roughness and the three lobe weights: `min_dof` observations more than that
    # at least, so that the residual says something; with one fewer, the fit leaves the sheen out.
    full = used >= max(min_lights, 6 + min_dof) if sheen_roughness else np.zeros(n_pix, bool)
    no_sheen = ~full & (used >= max(min_lights, 5 + min_dof))
    enough = full | no_sheen
    f32 = np.float32

    def fit_chunk(task: tuple[np.ndarray, bool]) -> None:
        sel, with_sheen = task
        sheen_r = sheen_roughness if with_sheen else None
        n_params = 6 if with_sheen else 5
        w = (ok[sel] / (rel_noise * np.abs(s[sel]) + noise[sel]) ** 2).astype(f32)
        args = (s[sel].astype(f32), w, l[sel].astype(f32), h[sel].astype(f32), v[sel].astype(f32))
        cand1 = candidates([peak[sel], pr[sel]], coarse).astype(f32)
        res1, _, _ = fit_candidates(cand1, *args, coarse_alphas, sheen_r)
        rows = np.arange(len(sel))
        start_n = cand1[rows, res1.argmin(axis=1)].astype(float)
        cand_mid = candidates([start_n], mid).astype(f32)
        res_mid, _, _ = fit_candidates(cand_mid, *args, alphas, sheen_r)
        mid_n = cand_mid[rows, res_mid.argmin(axis=1)].astype(float)
        cand2 = candidates([mid_n], fine).astype(f32)
        res2, x2, a2 = fit_candidates(cand2, *args, alphas, sheen_r)
        j = res2.argmin(axis=1)
        best = cand2[rows, j].astype(float)
        normal[sel] = ps.normalize(best)
        roughness[sel] = np.asarray(alphas)[a2[rows, j]]
        # Angular spread from the residual surface over both grids.
        res_min = res2[rows, j].astype(float)
        dof = np.maximum(used[sel] - float(n_params), 1.0)
        scale = np.maximum(res_min / dof, 1.0)[:, None]
        cand = np.concatenate([cand1, cand_mid, cand2], axis=1)
        res = np.concatenate([res1, res_mid, res2], axis=1).astype(float)
        p = np.exp(-np.clip(res - res_min[:, None], 0.0, None) / (2.0 * scale))
        theta = np.radians(ps.angular_error_deg(cand, best[:, None, :].astype(f32)))
        var = (p * theta * theta).sum(axis=1) / np.maximum(p.sum(axis=1), ps.EPS)
        var += (np.radians(step_deg / 4.0) ** 2) / 12.0
        std_deg[sel] = np.degrees(np.sqrt(var))

    tasks = []
    for subset, with_sheen in ((full, True), (no_sheen, False)):
        idx = np.flatnonzero(subset)
        tasks += [(idx[start:start + chunk], with_sheen) for start in range(0, len(idx), chunk)]
    if threads > 1 and len(tasks) > 1:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(fit_chunk, tasks))
    else:
        for task in tasks:
            fit_chunk(task)
    std_deg = np.nan_to_num(np.where(enough, std_deg, 180.0), nan=180.0, posinf=180.0)
    confidence = np.where(enough, 1.0 / (1.0 + (std_deg / ref_std_deg) ** 2), 0.0)
    albedo, specular, sheen = (np.zeros((n_pix, 3)) for _ in range(3))
    for subset, sheen_r in ((full, sheen_roughness), (no_sheen, None)):
        idx = np.flatnonzero(subset)
        if len(idx):
            albedo[idx], specular[idx], sheen[idx] = _colours(obs[idx], irr[idx], l[idx], h[idx], v[idx], normal[idx],
                                                              roughness[idx], ok[idx], s[idx], noise[idx], rel_noise,
                                                              sheen_r)
    return SpecularResult(normal=normal, albedo=albedo, specular=specular, sheen=sheen, roughness=roughness,
                          confidence=confidence, std_deg=std_deg, used=used.astype(np.int32))


def _colours(obs, irr, l, h, v, normal, roughness, ok, s, noise, rel_noise, sheen_roughness):
    """Per-channel lobe weights at the chosen normal and roughness (the same non-negative fit on
    each channel's obs / E)."""
    n_pix = len(obs)
    out = np.zeros((3, n_pix, 3))
    if n_pix == 0:
        return out[0], out[1], out[2]
    diffuse, cos_h, lit, inv4nv, sheen = lobe_bases(normal[:, None, :], l, h, v, sheen_roughness)
    g = np.where(lit, ggx(cos_h, np.maximum(roughness, 1e-3)[:, None, None]) * inv4nv, 0.0)
    ratio, lit_c = ps.channel_ratio(obs, irr)
    w = ok / (rel_noise * np.abs(s) + noise) ** 2
    bases = [diffuse[:, 0], g[:, 0]] + ([sheen[:, 0]] if sheen is not None else [])
    for c in range(3):
        wc = w * lit_c[..., c]
        A_c = {(i, j): (wc * bases[i] * bases[j]).sum(-1) for i in range(len(bases)) for j in range(i, len(bases))}
        b = [(wc * ratio[..., c] * base).sum(-1) for base in bases]
        _, x = nnls(A_c, b, (wc * ratio[..., c] ** 2).sum(-1))
        for i in range(x.shape[-1]):
            out[i, :, c] = x[:, i]
    out = np.clip(np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None)
    return out[0], out[1], out[2]
