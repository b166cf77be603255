"""Stage normals: per-view normal maps from photometric stereo (PS) on the one-light-at-a-time
(OLAT) shots and from the mesh, fused with a confidence.

Per registered camera the mesh (from the mesh stage, in the sfm frame) is ray cast through every
pixel centre (through the lens distortion): that gives each garment pixel its 3D point (light
directions and the 1/r² fall-off of point lights), a smooth mesh normal, and the cast shadow of
every light (a shadow ray per light). Two estimators run on the OLAT observations
(`stages.photometric`; a view's pass is `stages.normal_fusion.process_view`): classic least
squares (Woodham; every light) as the baseline, and a robust one that drops shadowed, dark and
saturated observations and lights near the mirror direction, then reweights by residual (Tukey)
against highlights, glints and sheen. Where that Lambertian fit is unsure, a third estimator fits
specular (GGX) and sheen lobes beside the Lambertian term (`stages.specular_ps`): the glints of
sequins and the sheen of velvet then say where the surface points instead of misleading the
fit. The fused normal is the confidence-weighted mean of the PS normal and the mesh normal.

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
`normals.EST.` and `normals.EST.MATERIAL.` for EST in ls, robust, lobes (robust with the lobe
fits), mesh, fused (robust and ls fall back to the mesh normal where robust PS abstains),
`normals.lobes[.MATERIAL].fraction` of the pixels the lobe fit replaced,
`normals.ps_pixels.{ls,robust}[.MATERIAL]` on only the pixels where robust PS made its own
estimate (`normals.ps_pixels[.MATERIAL].fraction` of them), `normals.coverage`, and the seconds
spent in each estimator.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from pipeline.config import option
from pipeline.errors import StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .cameras import posed_cameras
from .ground_truth import NORMAL_FILES, REFERENCE_FILE, ground_truth_files, material_kinds, normal_references
from .normal_fusion import (ESTIMATORS, MIN_LOBE_LIGHTS, NormalErrors, depth_without_mesh, manifest_lights,
                            olat_shots, process_view, write_view_maps)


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
    specular: bool = option(True)
    """Fit glint and sheen lobes"""
    specular_conf: float = option(0.7)
    """Lobe fit below this PS conf."""
    specular_highlights: int = option(2)
    """Lobe fit from N highlights"""
    specular_ref_std_deg: float = option(10.0)
    """Lobe-fit confidence scale, deg"""
    sheen_roughness: float = option(0.5)
    """Sheen lobe roughness; 0 off"""
    grazing_cos: float = option(0.2)
    """Mesh confidence ramp (cos)"""
    self_prior: bool = option(True)
    """No mesh: two PS passes"""
    chunk_pixels: int = option(40000, affects_output=False)
    """Pixels per chunk (memory)"""


class Normals(Stage):
    name = "normals"
    version = "6"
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
        if cfg.specular and ps_reason is None:
            most = max((len(olat_shots(capture, e["shots"])) for e in index["cameras"].values()), default=0)
            if most < MIN_LOBE_LIGHTS:
                ctx.skip_substep("specular and sheen lobes", f"the cameras have at most {most} one-light shots; the "
                                 f"lobe fit needs {MIN_LOBE_LIGHTS} or more (five unknowns and two to spare)")
                cfg = dataclasses.replace(cfg, specular=False)
        estimators = ESTIMATORS if caster is not None else tuple(e for e in ESTIMATORS if e != "mesh")
        out_dir = ctx.out_dir / "normals"
        out_dir.mkdir()
        gt = self._ground_truth(ctx, cameras, frame_kind)
        tally = NormalErrors()
        seconds = {"ls": 0.0, "robust": 0.0, "shadows": 0.0, "lobes": 0.0}
        listing = {}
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
                                depth=depth_without_mesh(cam, lights), threads=max(1, ctx.threads))
            ps_views += lights is not None
            for k in seconds:
                seconds[k] += view.seconds[k]
            listing[cam_id] = write_view_maps(out_dir, cam_id, cam, view, with_mesh=caster is not None)
            if gt is not None and cam_id in gt["views"]:
                tally.add(view, gt["views"][cam_id], gt["kinds"], estimators, with_ps=lights is not None)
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
            metrics["normals.lobes.seconds"] = seconds["lobes"]
        if gt is None and not capture.manifest.ground_truth:
            ctx.skip_substep("normal accuracy", "the capture has no ground truth")
        elif gt is not None and tally.gt_pixels:
            metrics.update(tally.metrics())
            m = metrics
            summary = ", ".join(f"{e} {m[f'normals.{e}.mae_deg']:.2f}°" for e in estimators
                                if f"normals.{e}.mae_deg" in m)
            ctx.say(f"mean angular error: {summary}")
        return StageResult(artifacts={"normals": "normals", "index": "normals/index.json"}, metrics=metrics)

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
