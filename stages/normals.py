"""Stage normals: per-view normal maps from photometric stereo (PS) on the one-light-at-a-time
(OLAT) shots and from the mesh, fused with a confidence.

Per registered camera the mesh (from the mesh stage, in the sfm frame) is ray cast through every
pixel centre (through the lens distortion): that gives each garment pixel its 3D point (light
directions and the 1/r² fall-off of point lights), a smooth mesh normal, and the cast shadow of
every light (a shadow ray per light). Two estimators run on the OLAT observations
(`stages.photometric`): classic least squares (Woodham; every light) as the baseline, and a robust
one that drops shadowed, dark and saturated observations and lights near the mirror direction,
then reweights by residual (Tukey) against highlights, glints and sheen. The fused normal is the
confidence-weighted mean of the robust PS normal and the mesh normal.

Photometric stereo needs the lights in the cameras' frame, so it runs only when sfm put the poses
in the manifest's stage frame (`frame.kind == "stage"`); otherwise, and for captures with a single
lighting condition or a camera with fewer than 3 OLAT lights, it is skipped with the reason and
the mesh normals are the output.

Outputs, per camera (float16, H x W): `normals/CAM_world.npy` (unit normals in the sfm frame, facing
the camera; 0 outside the garment), `normals/CAM_camera.npy` (the same in OpenCV camera axes),
`normals/CAM_confidence.npy` ([0, 1]), `normals/CAM_albedo.npy` (relative RGB albedo from PS, in
image units: exposure and the 1/π of the BRDF are not removed; 0 where PS did not run),
`normals/CAM_mesh.npy` (mesh normals, world); `normals/index.json` lists them.

Metrics with ground truth (normals rotated into the ground-truth frame by the Sim3 that maps the
sfm camera centres onto the true ones), over the garment mask: `normals.{mae_deg, median_deg,
pct_below_11_25, pct_below_22_5, pct_below_30}` for the fused map, the same under
`normals.EST.` and `normals.EST.MATERIAL.` for EST in ls, robust, mesh, fused (robust and ls
fall back to the mesh normal where robust PS abstains), `normals.ps_pixels.{ls,robust}[.MATERIAL]`
on only the pixels where robust PS made its own estimate (`normals.ps_pixels[.MATERIAL].fraction`
of them), `normals.coverage`, and the seconds spent in each estimator.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pipeline.config import option
from pipeline.errors import StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from . import photometric as ps
from .cameras import posed_cameras
from .ground_truth import NORMAL_FILES, REFERENCE_FILE, ground_truth_files, material_kinds, normal_references

if TYPE_CHECKING:
    from .raycast import MeshCaster

ESTIMATORS = ("ls", "robust", "mesh", "fused")
THRESHOLDS = (11.25, 22.5, 30.0)


@dataclass(frozen=True)
class NormalsConfig:
    mesh_normal_smoothing: int = option(10)
    """Smoothing rounds"""
    saturation: float = option(0.995)
    """Clip level (linear)"""
    dark_level: float = option(0.002)
    """Drop darker (linear)"""
    dark_frac: float = option(0.05)
    """Drop darker x pixel max"""
    min_cos: float = option(0.05)
    """Min light elevation (cos)"""
    specular_angle_deg: float = option(20.0)
    """Drop mirror lights, deg; 0 off"""
    min_lights: int = option(4)
    """Lights needed per pixel"""
    shadow_rays: bool = option(True)
    """Drop mesh-shadowed lights"""
    shadow_offset: float = option(0.003)
    """Shadow offset x diagonal"""
    iterations: int = option(6)
    """Reweighting rounds"""
    tukey_c: float = option(3.0)
    """Tukey cutoff, robust scales"""
    noise_floor: float = option(0.01)
    """Min residual x albedo"""
    ref_std_deg: float = option(3.0)
    """Confidence scale, deg"""
    mesh_weight: float = option(0.2)
    """Mesh weight in fusion"""
    deviation_deg: float = option(15.0)
    """Fusion falloff, deg; 0 off"""
    grazing_cos: float = option(0.2)
    """Mesh confidence ramp (cos)"""
    self_prior: bool = option(True)
    """No mesh: two PS passes"""
    chunk_pixels: int = option(40000, affects_output=False)
    """Pixels per chunk (memory)"""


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
                 lights: ps.LightSet | None, olat_index: list[int], cfg: NormalsConfig,
                 depth: float = 1.0) -> ViewResult:
    """Mesh normals, LS and robust PS (when `lights` is given) and the fused map of one camera.
    `shots` is the camera's (n_shots, H, W, 3) uint16 array (/65535), `olat_index` the rows of
    its OLAT shots in the order of `lights`.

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
    seconds = {"ls": 0.0, "robust": 0.0, "shadows": 0.0}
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
                normal[part], rconf[part], ralb[part] = rob.normal, rob.confidence, rob.albedo
            t3 = time.perf_counter()
            seconds["ls"] += t1 - t0
            seconds["shadows"] += t2 - t1
            seconds["robust"] += t3 - t2
            out["ls"][sl] = ls.normal
            out["robust"][sl] = normal
            fused, fconf = ps.fuse_normals(normal, rconf, mesh_n[sl], mesh_conf[sl], cfg.mesh_weight,
                                           cfg.deviation_deg)
            out["fused"][sl] = fused
            conf[sl] = fconf
            albedo[sl] = ralb
            own[sl] = rconf > 0
    else:
        out["fused"] = mesh_n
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
    return ViewResult(fg=fg, normals=maps, fused_conf=conf_map.reshape(h, w), albedo=alb_map.reshape(h, w, 3),
                      seconds=seconds, ps_mask=own_map.reshape(h, w))


class Normals(Stage):
    name = "normals"
    version = "4"
    upstream = ("ingest", "sfm", "mesh")
    optional_upstream = ("mesh",)
    config_class = NormalsConfig

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = ground_truth_files(capture, ("cameras.json", "scene.json", REFERENCE_FILE),
                                   (*NORMAL_FILES, "material.png", "mask.png"))
        part = {"length_unit": m.length_unit,
                "lights": [light.model_dump(mode="json") for light in m.lights],
                "patterns": [p.model_dump(mode="json") for p in m.patterns]}
        return StageInputs(files=tuple(files), manifest=part)

    def run(self, ctx: StageContext) -> StageResult:
        import cv2
        from .raycast import MeshCaster
        cfg: NormalsConfig = ctx.config
        capture = ctx.capture
        ingest = ctx.upstream["ingest"]
        index = json.loads(ingest.artifact("index").read_text())
        sfm_data = posed_cameras(ctx)
        cameras = sfm_data["cameras"]
        frame_kind = sfm_data.get("frame", {}).get("kind", "normalised")
        mesh_view = ctx.upstream.get("mesh")
        caster = None
        if mesh_view is not None and mesh_view.available:
            caster = MeshCaster.from_ply(mesh_view.artifact("mesh"), cfg.mesh_normal_smoothing)
        ps_reason = None
        if capture.lighting_conditions <= 1:
            ps_reason = "the capture has a single lighting condition"
        elif frame_kind != "stage":
            ps_reason = ("the sfm poses are in a normalised frame, not the stage frame the lights are given in "
                         "(give camera extrinsics, or board photos at known stage poses: board.stage_poses)")
        if caster is None:
            why = f"mesh was {mesh_view.status}: {mesh_view.reason}" if mesh_view is not None else "no mesh stage"
            if ps_reason:
                raise StageInputError(f"normals: no mesh ({why}) and no photometric stereo ({ps_reason}); "
                                      "give one-light-at-a-time shots in the stage frame, or two or more views")
            ctx.skip_substep("mesh normals and shadow rays", f"{why}; photometric stereo runs alone")
        elif ps_reason:
            ctx.skip_substep("photometric stereo", ps_reason + "; the output is the mesh normals")
        estimators = ESTIMATORS if caster is not None else tuple(e for e in ESTIMATORS if e != "mesh")
        out_dir = ctx.out_dir / "normals"
        out_dir.mkdir()
        gt = self._ground_truth(ctx, cameras, frame_kind)
        errors: dict[str, dict[str, list[np.ndarray]]] = {e: {} for e in ESTIMATORS}
        errors.update({"ps_pixels.ls": {}, "ps_pixels.robust": {}})
        own_counts: dict[str, list[int]] = {}
        seconds = {"ls": 0.0, "robust": 0.0, "shadows": 0.0}
        listing, gt_pixels, covered = {}, 0, 0
        ps_views = 0
        for cam_id, entry in ctx.progress(index["cameras"].items(), total=len(index["cameras"]), desc="views"):
            cam = cameras.get(cam_id)
            if cam is None or not cam.get("registered"):
                ctx.say(f"camera {cam_id} is not registered by sfm; no normals for it")
                continue
            mask = cv2.imread(str(ingest.dir / entry["mask"]), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise StageInputError(f"ingest mask {entry['mask']} cannot be read; re-run ingest (--force ingest)")
            mask = mask > 127
            olat = olat_shots(capture, entry["shots"])
            lights = None
            shots = None
            if ps_reason is None:
                if len(olat) < 3:
                    ctx.skip_substep(f"photometric stereo of {cam_id}",
                                     f"it has {len(olat)} one-light shots; 3 or more are needed")
                else:
                    lights = manifest_lights(capture, olat)
                    shots = np.load(ingest.dir / entry["array"], mmap_mode="r")
            if caster is None and lights is None:
                continue  # neither a mesh nor photometric stereo: nothing to write for this camera
            view = process_view(cam, mask, shots, caster, lights, [o[0] for o in olat], cfg,
                                depth=self._depth_without_mesh(cam, lights))
            ps_views += lights is not None
            for k in seconds:
                seconds[k] += view.seconds[k]
            self._save(out_dir, cam_id, cam, view, listing, with_mesh=caster is not None)
            if gt is not None and cam_id in gt["views"]:
                g = gt["views"][cam_id]
                inside = g["mask"] & view.fg
                gt_pixels += int(g["mask"].sum())
                covered += int(inside.sum())
                mats = g["material"][inside] if g["material"] is not None else np.zeros(int(inside.sum()), int)
                own = view.ps_mask[inside]
                for name in estimators:
                    if name in ("ls", "robust") and lights is None:
                        continue
                    est = ps.normalize(view.normals[name][inside] @ g["to_gt"].T)
                    err = ps.angular_error_deg(est, g["normal"][inside])
                    groups = {"all": np.ones(len(err), bool)}
                    groups.update({kind: mats == mat_id for mat_id, kind in gt["kinds"].items()})
                    for group, sel in groups.items():
                        errors[name].setdefault(group, []).append(err[sel])
                        if name in ("ls", "robust"):
                            # The same pixels for both: where robust PS made its own estimate.
                            errors[f"ps_pixels.{name}"].setdefault(group, []).append(err[sel & own])
                            if name == "robust":
                                own_counts.setdefault(group, [0, 0])
                                own_counts[group][0] += int((sel & own).sum())
                                own_counts[group][1] += int(sel.sum())
        if not listing:
            raise StageInputError("normals: no camera has a mesh or 3 or more one-light shots; give one-light-at-a-time "
                                  "shots (patterns with one light on) or two or more views")
        (out_dir / "index.json").write_text(json.dumps({"frame": "sfm world frame (see sfm cameras.json)",
                                                        "dtype": "float16", "cameras": listing}, indent=1))
        metrics: dict[str, float | int | None] = {"normals.views": len(listing), "normals.ps_views": ps_views}
        if ps_views:
            metrics["normals.ls.seconds"] = seconds["ls"]
            metrics["normals.robust.seconds"] = seconds["robust"]
            metrics["normals.shadow_rays.seconds"] = seconds["shadows"]
        if gt is None and not capture.manifest.ground_truth:
            ctx.skip_substep("normal accuracy", "the capture has no ground truth")
        elif gt is not None and gt_pixels:
            metrics["normals.coverage"] = covered / gt_pixels
            for group, (n_own, n_all) in own_counts.items():
                key = "normals.ps_pixels.fraction" if group == "all" else f"normals.ps_pixels.{group}.fraction"
                metrics[key] = n_own / n_all if n_all else None
            for name, groups in errors.items():
                for group, parts in groups.items():
                    stats = error_stats(np.concatenate(parts)) if parts else {}
                    for key, value in stats.items():
                        prefix = f"normals.{name}" if group == "all" else f"normals.{name}.{group}"
                        metrics[f"{prefix}.{key}"] = value
                        if name == "fused" and group == "all":
                            metrics[f"normals.{key}"] = value
            m = metrics
            summary = ", ".join(f"{e} {m[f'normals.{e}.mae_deg']:.2f}°" for e in estimators
                                if f"normals.{e}.mae_deg" in m)
            ctx.say(f"mean angular error: {summary}")
        return StageResult(artifacts={"normals": "normals", "index": "normals/index.json"}, metrics=metrics)

    @staticmethod
    def _save(out_dir, cam_id, cam, view: ViewResult, listing: dict, with_mesh: bool = True) -> None:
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
        listing[cam_id] = files

    @staticmethod
    def _depth_without_mesh(cam: dict, lights) -> float:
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

    @staticmethod
    def _ground_truth(ctx: StageContext, cameras: dict, frame_kind: str):
        """The ground-truth normal maps of the posed views (`normal_references`) and the material
        kinds; None (with the reason printed) when there are none to score against."""
        if not ctx.capture.manifest.ground_truth:
            return None
        try:
            views, reason = normal_references(ctx.capture, ctx.declared_inputs, cameras, frame_kind)
        except ValueError as exc:
            raise StageInputError(f"ground truth: {exc}") from None
        if views is None:
            ctx.skip_substep("normal accuracy", reason)
            return None
        return {"kinds": material_kinds(ctx.capture, ctx.declared_inputs), "views": views}
