"""Per-view normal maps from photometric stereo on the one-light-at-a-time (OLAT) shots fused
with the mesh's normals, and their scores against ground truth. `process_view` ray casts the
mesh through every pixel of a camera (3D points, smooth normals, cast shadows), runs the least
squares and robust estimators of `stages.photometric` on the OLAT observations in chunks of
pixels and fuses the robust normal with the mesh normal by confidence; `olat_shots` and
`manifest_lights` pick a camera's OLAT shots and their lights, `write_view_maps` stores a
view's maps as float16 arrays, and `NormalErrors` pools the angular errors of every estimator
per material into the stage's metrics."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import photometric as ps
from . import specular_ps

if TYPE_CHECKING:
    from .raycast import MeshCaster

ESTIMATORS = ("ls", "robust", "lobes", "mesh", "fused")
THRESHOLDS = (11.25, 22.5, 30.0)
MIN_LOBE_LIGHTS = 7
"""One-light shots a pixel needs for the lobe fit without sheen (`specular_ps`: five unknowns and
two to spare)."""
MIRROR_RATIO = 50.0
"""A lobe fit whose specular weight is this many times its diffuse albedo is mirror-like (sequins,
metal threads): there, the multi-view matching behind the mesh fails and its shadow rays are
not trusted."""
GLINT_PEAK = 10.0
"""`fit_lobes` refits a pixel with every light only where its brightest observation is at least
this many times `dark_level`: a glint stands out of the noise, while a pixel the mesh rightly
shadows from most lights (the inside of a neck opening) is dim under all of them, and a lobe
fitted to noise there would overrule a sound mesh normal."""


def olat_shots(capture, shots: list[dict]) -> list[tuple[int, str, np.ndarray]]:
    """(array index, light id, RGB weight) of the shots whose pattern has exactly one light on."""
    out = []
    for shot in shots:
        pattern = capture.patterns.get(shot["pattern"])
        if pattern is None:
            continue
        on = {lid: np.broadcast_to(np.asarray(w, float), 3) for lid, w in pattern.weights.items()
              if np.max(np.asarray(w, float)) > 0}
        if len(on) == 1:
            (lid, weight), = on.items()
            out.append((shot["index"], lid, weight.copy()))
    # One shot per light (the first); duplicates would only weight a light twice.
    seen, unique = set(), []
    for item in out:
        if item[1] not in seen:
            seen.add(item[1])
            unique.append(item)
    return unique


def manifest_lights(capture, olat: list[tuple[int, str, np.ndarray]]) -> ps.LightSet:
    """The OLAT lights (stage frame) with intensity × the pattern's RGB weight."""
    positions, directions, intensities = [], [], []
    for _, lid, weight in olat:
        light = capture.lights[lid]
        positions.append(None if light.position is None else list(light.position))
        directions.append(None if light.direction is None else list(light.direction))
        intensities.append(np.asarray(light.intensity, float) * weight)
    return ps.LightSet.from_lists(positions, directions, intensities)


def error_stats(err: np.ndarray) -> dict[str, float]:
    """Mean and median angular error (degrees) and the percentage of pixels below each threshold."""
    if err.size == 0:
        return {}
    out = {"mae_deg": float(err.mean()), "median_deg": float(np.median(err))}
    for th in THRESHOLDS:
        out[f"pct_below_{str(th).replace('.', '_').removesuffix('_0')}"] = float((err < th).mean() * 100.0)
    return out


@dataclass
class ViewResult:
    """One camera's maps (H, W, ...) and the pixels they cover."""

    fg: np.ndarray
    normals: dict[str, np.ndarray]
    """Estimator → (H, W, 3) world normals (zeros outside `fg`)."""
    fused_conf: np.ndarray
    albedo: np.ndarray
    seconds: dict[str, float]
    ps_mask: np.ndarray
    """(H, W) bool: robust PS made its own estimate (confidence > 0) rather than falling back."""
    lobe_mask: np.ndarray | None = None
    """(H, W) bool: the normal comes from the specular and sheen fit (`specular_ps`)."""


def _fill_range(t_map: np.ndarray, have: np.ndarray, fallback: float) -> np.ndarray:
    """Ray lengths where the mesh was missed, from the nearest pixel where it was hit."""
    import cv2
    if not have.any():
        return np.full(t_map.shape, fallback)
    _, labels = cv2.distanceTransformWithLabels((~have).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(have)
    lookup = np.zeros(labels.max() + 1)
    lookup[labels[ys, xs]] = t_map[ys, xs]
    return lookup[labels]


def process_view(cam: dict, mask: np.ndarray, shots: np.ndarray | None, caster: MeshCaster | None,
                 lights: ps.LightSet | None, olat_index: list[int], cfg,
                 depth: float = 1.0, threads: int = 1) -> ViewResult:
    """Mesh normals, LS and robust PS (when `lights` is given) and the fused map of one camera.
    `shots` is the camera's (n_shots, H, W, 3) uint16 array (/65535), `olat_index` the rows of
    its OLAT shots in the order of `lights`; `cfg` the normals stage's config (its thresholds,
    weights and chunk size).

    Garment pixels (the ingest mask) that the mesh misses get the ray length of the nearest hit
    pixel (for the light directions), no shadow test, no mesh prior, and the view direction as
    their mesh normal with mesh confidence 0. Without a mesh (`caster` None) every pixel is such
    a pixel, its point at camera depth `depth`, and robust PS takes its own first pass as the prior
    of a second (lights near that normal's mirror direction of the view are dropped)."""
    from .raycast import camera_rays
    h, w = mask.shape
    origins, dirs = camera_rays({**cam, "width": w, "height": h})
    origin = origins[0]
    if caster is not None:
        cast = caster.cast(origins, dirs)
    else:  # no mesh: nothing is hit; points at the given depth along the optical axis
        axis = np.asarray(cam["R"], float)[2]
        cast = {"hit": np.zeros(len(dirs), bool), "t": depth / np.maximum(dirs @ axis, 1e-6),
                "normal": np.zeros_like(dirs), "geom": np.zeros_like(dirs)}
    hit = cast["hit"]
    points_hit = origin[None, :] + cast["t"][hit, None] * dirs[hit]
    normal_hit, geom_hit = cast["normal"][hit], cast["geom"][hit]
    fg = mask.copy()
    flat = np.flatnonzero(fg.reshape(-1))
    n_pix = len(flat)
    hit_flat = np.flatnonzero(hit)
    pos_in_hit = np.full(h * w, -1)
    pos_in_hit[hit_flat] = np.arange(len(hit_flat))
    k_hit = pos_in_hit[flat]
    on_mesh = k_hit >= 0
    t_map = np.zeros(h * w)
    t_map[hit_flat] = np.linalg.norm(points_hit - origin[None, :], axis=1)
    if caster is not None:
        centre_dist = float(np.linalg.norm(caster.vertices.mean(axis=0) - origin))
        t_fill = _fill_range(t_map.reshape(h, w), hit.reshape(h, w), centre_dist).reshape(-1)
    else:
        t_fill = cast["t"]
    d = dirs[flat]
    view = -d
    points = origin[None, :] + t_fill[flat, None] * d
    points[on_mesh] = points_hit[k_hit[on_mesh]]
    mesh_n = view.copy()
    mesh_n[on_mesh] = normal_hit[k_hit[on_mesh]]
    geom_n = view.copy()
    geom_n[on_mesh] = geom_hit[k_hit[on_mesh]]
    mesh_conf = np.where(on_mesh, np.clip(np.sum(mesh_n * view, axis=1) / max(cfg.grazing_cos, 1e-6), 0.0, 1.0), 0.0)
    out = {name: np.zeros((n_pix, 3)) for name in ESTIMATORS}
    out["mesh"] = mesh_n
    conf = cfg.mesh_weight * mesh_conf
    albedo = np.zeros((n_pix, 3))
    own = np.zeros(n_pix, bool)
    seconds = {"ls": 0.0, "robust": 0.0, "shadows": 0.0, "lobes": 0.0}
    lobes = np.zeros(n_pix, bool)
    if lights is not None:
        offset = cfg.shadow_offset * caster.diagonal if caster is not None else 0.0
        rows = np.asarray(olat_index)
        ii, jj = np.divmod(flat, w)
        spec_cos = float(np.cos(np.radians(cfg.specular_angle_deg))) if cfg.specular_angle_deg > 0 else 1.0
        robust_kw = {"saturation": cfg.saturation, "dark_level": cfg.dark_level, "dark_frac": cfg.dark_frac,
                     "min_cos": cfg.min_cos, "iterations": cfg.iterations, "tukey_c": cfg.tukey_c,
                     "noise_floor": cfg.noise_floor, "ref_std_deg": cfg.ref_std_deg, "min_lights": cfg.min_lights}
        for start in range(0, n_pix, cfg.chunk_pixels):
            sl = slice(start, min(start + cfg.chunk_pixels, n_pix))
            obs = np.stack([shots[r][ii[sl], jj[sl]] for r in rows], axis=1).astype(np.float64) / 65535.0
            l, irr, dist = ps.light_geometry(lights, points[sl])
            t0 = time.perf_counter()
            ls = ps.ps_least_squares(obs, l, irr, fallback=mesh_n[sl], noise_floor=cfg.noise_floor,
                                     ref_std_deg=cfg.ref_std_deg)
            t1 = time.perf_counter()
            mesh_sl = on_mesh[sl]
            valid = np.ones(l.shape[:2], bool)
            if cfg.shadow_rays and mesh_sl.any():
                idx = np.flatnonzero(mesh_sl)
                valid[idx] = caster.visible(points[sl][idx], geom_n[sl][idx], l[idx], dist[idx], offset)
            t2 = time.perf_counter()
            normal = np.zeros((len(obs), 3))
            rconf = np.zeros(len(obs))
            rused = np.zeros(len(obs), np.int32)
            ralb = np.zeros((len(obs), 3))
            for part, prior in ((mesh_sl, True), (~mesh_sl, False)):
                if not part.any():
                    continue
                # Without a mesh, a pixel robust PS abstains on keeps the least-squares normal.
                fallback = mesh_n[sl][part] if caster is not None else ls.normal[part]
                rob = ps.ps_robust(obs[part], l[part], irr[part], valid[part],
                                   prior=mesh_n[sl][part] if prior else None, view=view[sl][part],
                                   specular_cos=spec_cos if prior else 1.0, fallback=fallback, **robust_kw)
                if caster is None and cfg.self_prior:
                    first = np.where(rob.confidence[:, None] > 0, rob.normal, fallback)
                    rob = ps.ps_robust(obs[part], l[part], irr[part], valid[part], prior=first,
                                       view=view[sl][part], specular_cos=spec_cos, fallback=fallback, **robust_kw)
                normal[part], rconf[part], ralb[part], rused[part] = rob.normal, rob.confidence, rob.albedo, rob.used
            t3 = time.perf_counter()
            out["ls"][sl] = ls.normal
            out["robust"][sl] = normal
            lobe = np.zeros(len(obs), bool)
            own[sl] = rconf > 0
            if cfg.specular:
                normal, rconf, ralb, lobe = fit_lobes(obs, l, irr, valid, view[sl], mesh_n[sl], mesh_sl, normal,
                                                      rconf, ralb, rused, cfg, threads)
            t4 = time.perf_counter()
            seconds["ls"] += t1 - t0
            seconds["shadows"] += t2 - t1
            seconds["robust"] += t3 - t2
            seconds["lobes"] += t4 - t3
            out["lobes"][sl] = normal
            lobes[sl] = lobe
            fused, fconf = ps.fuse_normals(normal, rconf, mesh_n[sl], mesh_conf[sl], cfg.mesh_weight,
                                           cfg.deviation_deg, trust_ps=lobe)
            out["fused"][sl] = fused
            conf[sl] = fconf
            albedo[sl] = ralb
    else:
        out["fused"] = mesh_n
        out["lobes"] = mesh_n
    maps = {}
    for name, values in out.items():
        full = np.zeros((h * w, 3))
        full[flat] = values
        maps[name] = full.reshape(h, w, 3)
    conf_map = np.zeros(h * w)
    conf_map[flat] = conf
    alb_map = np.zeros((h * w, 3))
    alb_map[flat] = albedo
    own_map = np.zeros(h * w, bool)
    own_map[flat] = own
    lobe_map = np.zeros(h * w, bool)
    lobe_map[flat] = lobes
    return ViewResult(fg=fg, normals=maps, fused_conf=conf_map.reshape(h, w), albedo=alb_map.reshape(h, w, 3),
                      seconds=seconds, ps_mask=own_map.reshape(h, w), lobe_mask=lobe_map.reshape(h, w))


def lobe_candidates(obs: np.ndarray, l: np.ndarray, irr: np.ndarray, valid: np.ndarray, normal: np.ndarray,
                    albedo: np.ndarray, conf: np.ndarray, used: np.ndarray, cfg) -> np.ndarray:
    """(N,) bool: pixels the Lambertian fit does not explain, for the specular and sheen fit: robust
    PS's confidence under `cfg.specular_conf`, its fit resting on no more than `cfg.min_lights`
    observations (`used`), or `cfg.specular_highlights` or more unshadowed observations (saturated
    ones included) more than three noise scales (`noise_floor` · albedo, at least `dark_level`)
    above what its normal and albedo predict."""
    s = ps.reduce_observations(obs, irr)
    rho = albedo.mean(axis=1)
    pred = rho[:, None] * np.maximum(np.einsum("nkc,nc->nk", l, normal), 0.0)
    e_min = np.where(irr > ps.EPS, irr, np.inf).min(axis=-1)
    floor = np.maximum(cfg.noise_floor * rho[:, None], cfg.dark_level / np.where(np.isfinite(e_min), e_min, 1.0))
    saturated = (obs >= cfg.saturation).any(axis=-1)
    high = valid & (saturated | (s - pred > 3.0 * floor))
    return (conf < cfg.specular_conf) | (used <= cfg.min_lights) | (high.sum(axis=1) >= cfg.specular_highlights)


def fit_lobes(obs, l, irr, valid, view, mesh_n, on_mesh, normal, conf, albedo, used, cfg, threads: int = 1):
    """Replace robust PS's normal, confidence and albedo by the specular and sheen fit
    (`specular_ps.ps_specular`) on the `lobe_candidates` pixels, searched around the mesh normal
    (robust PS's where the mesh is missed); pixels the shadow rays leave with too few lights are
    fitted with every light and keep that fit where it is mirror-like (`MIRROR_RATIO`) and bright
    enough to show a glint (`GLINT_PEAK`). Returns (normal, confidence, albedo, fitted mask)."""
    pick = np.flatnonzero(lobe_candidates(obs, l, irr, valid, normal, albedo, conf, used, cfg))
    fitted = np.zeros(len(obs), bool)
    if len(pick) == 0:
        return normal, conf, albedo, fitted
    prior = np.where(on_mesh[pick, None], mesh_n[pick], normal[pick])
    kw = {"saturation": cfg.saturation, "sheen_roughness": cfg.sheen_roughness or None, "abs_noise": cfg.dark_level,
          "ref_std_deg": cfg.specular_ref_std_deg, "min_lights": cfg.min_lights, "threads": threads}
    fit = specular_ps.ps_specular(obs[pick], l[pick], irr[pick], valid[pick], view=view[pick], prior=prior,
                                  fallback=normal[pick], **kw)
    # Where the mesh's shadow rays leave too few lights for the fit, fit bright pixels with every
    # light, and keep that fit where it is mirror-like: glinting sequins defeat the multi-view
    # matching, so there the mesh (and the shadows it casts) is what is wrong, not the lights that
    # visibly reach them.
    bright = obs[pick].max(axis=(1, 2)) >= GLINT_PEAK * cfg.dark_level
    again = np.flatnonzero((fit.confidence == 0) & ~valid[pick].all(axis=1) & bright)
    if len(again):
        sub = pick[again]
        refit = specular_ps.ps_specular(obs[sub], l[sub], irr[sub], None, view=view[sub], prior=prior[again],
                                        fallback=normal[sub], **kw)
        mirror = refit.specular.mean(axis=1) >= MIRROR_RATIO * refit.albedo.mean(axis=1)
        keep = again[mirror]
        for name in ("normal", "confidence", "albedo"):
            getattr(fit, name)[keep] = getattr(refit, name)[mirror]
    take = fit.confidence > 0
    idx = pick[take]
    normal, conf, albedo = normal.copy(), conf.copy(), albedo.copy()
    normal[idx], conf[idx], albedo[idx] = fit.normal[take], fit.confidence[take], fit.albedo[take]
    fitted[idx] = True
    return normal, conf, albedo, fitted


def depth_without_mesh(cam: dict, lights: ps.LightSet | None) -> float:
    """Camera depth of the garment when there is no mesh: the stage origin's (lights sit around
    it), else the mean camera distance of the point lights, else 1 (distant lights only: the
    depth does not matter)."""
    z = float(np.asarray(cam["t"], float)[2])
    if z > 0:
        return z
    if lights is not None and lights.is_point.any():
        centre = np.asarray(cam["center"], float)
        return float(np.mean(np.linalg.norm(lights.position[lights.is_point] - centre, axis=1)))
    return 1.0


def write_view_maps(out_dir: Path, cam_id: str, cam: dict, view: ViewResult, with_mesh: bool = True) -> dict:
    """Write a view's fused normals (world and camera axes), confidence, albedo and (`with_mesh`)
    mesh normals as float16 `.npy` files in `out_dir`; returns their names by kind."""
    R = np.asarray(cam["R"], float)
    world = view.normals["fused"]
    camera = world @ R.T * view.fg[..., None]
    files = {"world": f"{cam_id}_world.npy", "camera": f"{cam_id}_camera.npy",
             "confidence": f"{cam_id}_confidence.npy", "albedo": f"{cam_id}_albedo.npy",
             "mesh": f"{cam_id}_mesh.npy"}
    np.save(out_dir / files["world"], world.astype(np.float16))
    np.save(out_dir / files["camera"], camera.astype(np.float16))
    np.save(out_dir / files["confidence"], view.fused_conf.astype(np.float16))
    np.save(out_dir / files["albedo"], np.minimum(view.albedo, 65000.0).astype(np.float16))
    if with_mesh:
        np.save(out_dir / files["mesh"], view.normals["mesh"].astype(np.float16))
    else:
        del files["mesh"]
    return files


class NormalErrors:
    """Angular errors of each estimator's normals against the ground-truth normal maps, pooled
    over the views, for the whole garment and per material; `ps_pixels.ls` and
    `ps_pixels.robust` on only the pixels where robust PS made its own estimate."""

    def __init__(self):
        self.errors: dict[str, dict[str, list[np.ndarray]]] = {e: {} for e in ESTIMATORS}
        self.errors.update({"ps_pixels.ls": {}, "ps_pixels.robust": {}})
        self.own_counts: dict[str, list[int]] = {}
        self.lobe_counts: dict[str, list[int]] = {}
        self.gt_pixels = 0
        self.covered = 0

    def add(self, view: ViewResult, g: dict, kinds: dict, estimators: tuple, with_ps: bool) -> None:
        """Score one view against its ground truth `g` (mask, normal, material, to_gt rotation);
        `kinds` maps material ids to names; LS and robust only `with_ps`."""
        inside = g["mask"] & view.fg
        self.gt_pixels += int(g["mask"].sum())
        self.covered += int(inside.sum())
        mats = g["material"][inside] if g["material"] is not None else np.zeros(int(inside.sum()), int)
        own = view.ps_mask[inside]
        lobe = view.lobe_mask[inside] if view.lobe_mask is not None else np.zeros(len(own), bool)
        for name in estimators:
            if name in ("ls", "robust", "lobes") and not with_ps:
                continue
            est = ps.normalize(view.normals[name][inside] @ g["to_gt"].T)
            err = ps.angular_error_deg(est, g["normal"][inside])
            groups = {"all": np.ones(len(err), bool)}
            groups.update({kind: mats == mat_id for mat_id, kind in kinds.items()})
            for group, sel in groups.items():
                self.errors[name].setdefault(group, []).append(err[sel])
                if name in ("ls", "robust"):
                    # The same pixels for both: where robust PS made its own estimate.
                    self.errors[f"ps_pixels.{name}"].setdefault(group, []).append(err[sel & own])
                    if name == "robust":
                        self.own_counts.setdefault(group, [0, 0])
                        self.own_counts[group][0] += int((sel & own).sum())
                        self.own_counts[group][1] += int(sel.sum())
                        self.lobe_counts.setdefault(group, [0, 0])
                        self.lobe_counts[group][0] += int((sel & lobe).sum())
                        self.lobe_counts[group][1] += int(sel.sum())

    def metrics(self) -> dict[str, float | None]:
        """`normals.coverage`, the PS-pixel fractions and every error statistic (the fused map's
        over the whole garment also as `normals.STAT`); call when `gt_pixels` is non-zero."""
        metrics: dict[str, float | None] = {"normals.coverage": self.covered / self.gt_pixels}
        for group, (n_own, n_all) in self.own_counts.items():
            key = "normals.ps_pixels.fraction" if group == "all" else f"normals.ps_pixels.{group}.fraction"
            metrics[key] = n_own / n_all if n_all else None
        for group, (n_lobe, n_all) in self.lobe_counts.items():
            key = "normals.lobes.fraction" if group == "all" else f"normals.lobes.{group}.fraction"
            metrics[key] = n_lobe / n_all if n_all else None
        for name, groups in self.errors.items():
            for group, parts in groups.items():
                stats = error_stats(np.concatenate(parts)) if parts else {}
                for key, value in stats.items():
                    prefix = f"normals.{name}" if group == "all" else f"normals.{name}.{group}"
                    metrics[f"{prefix}.{key}"] = value
                    if name == "fused" and group == "all":
                        metrics[f"normals.{key}"] = value
        return metrics
