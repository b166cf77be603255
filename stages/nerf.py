"""Stage nerf: the relightable garment radiance field (c, σ) = F(x, d, m, ℓ), trained on every
training shot with its light-stage label.

Design (in `stages/radiance/`: `field.py` the model, `train.py` the loop, `prepare.py` what a run is
assembled from, `evaluation.py` the test-view scores):
- samples: a few stratified samples per ray in a thin shell (± `shell_rel` of the bounding-box
  diagonal) around the mesh stage's surface, only on rays that hit it (ray cast with open3d's
  Embree scene), moved along the ray by a learned displacement field (`max_displacement_rel`);
  early ray termination at inference. `mesh_guided: false` samples the whole
  bounding-box interval instead (the ablation);
- encoding: a multiresolution hash grid in torch (or the sinusoidal positional encoding);
  density MLP with truncated-exp activation; log-space transmittance;
- lighting: a training ray is rendered once per light (BRDF from the predicted albedo, normal
  (a learned tilt of the normals stage's maps baked onto the surface, `normal_bake.py`),
  F0, anisotropic roughness and sheen, with shadow rays against the mesh, plus a neural indirect
  term scaled by a material-dependent γ) and every training pattern's colour is the weighted sum
  of those responses, so each ray is supervised by all its shots at once and any new pattern,
  light position or colour can be rendered;
- materials: one latent code per manifest material, initialised from its swatch photo's
  statistics; a learned softmax assignment mixes them, supervised by the capture's material
  regions (`regions.py`: each training pixel's white-light colour against the swatches' colour
  mixtures, or clusters without swatches); `model_io.swap_material` replaces a region's code;
- losses: MSE reconstruction, a texture-statistics term on 4×4 patches (gradient and per-patch
  standard-deviation matching: no pretrained weights), opacity/distortion density
  regularisation, normal agreement with the normals stage, temporal smoothness of the light
  response along the dynamic sequence's light path (its light labels only, never its images),
  the assignment's cross-entropy against the region labels and an assignment-entropy term;
- checkpoints: `model.pt` (`model_io.load_model` rebuilds it, `torch.load(weights_only=True)`); training
  state is saved every `checkpoint_every` steps in `ctx.resume_dir` (`WORK/resume/nerf-KEY/`) so that an
  interrupted run continues where it stopped; deterministic for a seed on the CPU.

Evaluation (ground truth = the capture's own shots of the test cameras under test patterns,
never trained on): `nerf.psnr`, `nerf.ssim` (on sRGB-encoded images clipped to [0, 1], over the
ground-truth garment mask; `nerf.psnr_linear` on linear light), `nerf.lpips` (ST-LPIPS, the
shift-tolerant AlexNet variant, weights from the stlpips-pytorch wheel, see `radiance/lpips.py`;
skipped with the reason when not installed), `nerf.relight_psnr` on the dynamic sequence,
`nerf.flicker`, per-material PSNR `nerf.psnr.KIND`, the training curve and how the learned
material assignment splits the garment (`train_log.json`); with ground-truth material maps,
`nerf.region_label_accuracy` (the region labels) and `nerf.region_accuracy` (the field's strongest
code at training rays) name the true material. The test renders integrate each pixel
as a camera does: the mean of `pixel_supersample`² sub-pixel rays, with the silhouette's
coverage from `edge_supersample`² rays per sub-pixel.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pipeline.config import config_to_dict, option, runtime_option
from pipeline.errors import StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .ground_truth import ground_truth_files

__all__ = ["Nerf", "NerfConfig"]


@dataclass(frozen=True)
class NerfConfig:
    steps: int = option(2500)
    """Training steps; fewer: faster"""
    batch_rays: int = option(4096)
    """Rays per step"""
    patch: int = option(4)
    """Patch side, px; 1: rays"""
    samples: int = option(4)
    """Samples per ray"""
    shell_rel: float = option(0.0005)
    """Shell half-width x diagonal"""
    mesh_guided: bool = option(True)
    """Sample near the mesh"""
    uniform_samples: int = option(48)
    """Samples if unguided"""
    encoding: Literal["hash", "frequency"] = option("hash")
    """Position encoding"""
    levels: int = option(12)
    """Hash levels"""
    features: int = option(2)
    """Features per level"""
    log2_table: int = option(16)
    """log2 hash rows per level"""
    base_resolution: int = option(16)
    """Coarsest hash cells"""
    max_resolution: int = option(1024)
    """Finest hash cells"""
    frequencies: int = option(10)
    """Sinusoid octaves"""
    hidden: int = option(64)
    """MLP width"""
    geo_features: int = option(15)
    """Density MLP features"""
    material_dim: int = option(8)
    """Material code length"""
    sh_degree: int = option(2)
    """View SH degree (0-3)"""
    use_lighting: bool = option(True)
    """Use light labels"""
    curve_points: int = option(0)
    """Test PSNR probes; 0 none"""
    appearance_codes: bool = option(False)
    """Per-pattern codes"""
    use_material: bool = option(True)
    """Per-material codes"""
    swatch_init: bool = option(True)
    """Codes from swatches"""
    lr: float = option(5e-3)
    """MLP learning rate"""
    lr_grid: float = option(2e-2)
    """Hash learning rate"""
    lr_final_ratio: float = option(0.1)
    """Final/initial rate"""
    loss_space: Literal["srgb", "linear"] = option("srgb")
    """Loss colour space"""
    w_opacity: float = option(0.01)
    """Opacity loss weight"""
    w_distortion: float = option(1e-3)
    """Distortion loss weight"""
    w_texture: float = option(0.1)
    """Texture loss weight"""
    w_normals: float = option(0.02)
    """Normals loss weight"""
    normal_bake_rel: float = option(0.0015)
    """Normal bake cell x diagonal; 0 off"""
    surface_grid_rel: float = option(0.0015)
    """Surface feature cell x diagonal; 0 off"""
    surface_features: int = option(8)
    """Features per surface cell"""
    w_temporal: float = option(0.01)
    """Temporal loss weight"""
    w_assign_entropy: float = option(1e-3)
    """Material entropy weight"""
    regions: Literal["auto", "swatches", "clusters", "off"] = option("auto")
    """Region labels' source"""
    w_regions: float = option(0.05)
    """Region label loss weight"""
    region_radius: int = option(2)
    """Region smoothing, px"""
    max_displacement_rel: float = option(0.004)
    """Max shift x diagonal; 0 off"""
    displacement_resolution: int = option(512)
    """Finest shift cells"""
    w_saturation: float = option(1e-3)
    """Saturation loss weight"""
    normal_smoothing: int = option(10)
    """Shading normal rounds"""
    edge_supersample: int = option(4)
    """Silhouette rays per side"""
    pixel_supersample: int = option(2)
    """Rays per pixel side"""
    shadow_offset_rel: float = option(0.002)
    """Shadow offset x diagonal"""
    seed: int = option(0)
    """Random seed"""
    render_previews: int = option(4)
    """Preview PNGs"""
    checkpoint_every: int = runtime_option(250)
    """Checkpoint period, steps"""
    device: Literal["auto", "cpu", "cuda"] = runtime_option("auto")
    """auto: CUDA if any"""
    mixed_precision: bool = runtime_option(True)
    """fp16 on CUDA"""


class Nerf(Stage):
    name = "nerf"
    version = "14"
    upstream = ("ingest", "sfm", "mesh", "normals")
    optional_upstream = ("normals",)
    config_class = NerfConfig
    resources = {"cpu": 1, "gpu": 1}

    def _gt_files(self, capture) -> list[str]:
        return ground_truth_files(capture, ("scene.json",), ("mask.png", "material.png"),
                                  cameras=capture.manifest.split.test_cameras) + \
            ground_truth_files(capture, (), ("material.png",))  # the region figures, on the training views

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = [mat.swatch for mat in m.materials if mat.swatch] + self._gt_files(capture)
        part = {"lights": [light.model_dump(mode="json") for light in m.lights],
                "patterns": [p.model_dump(mode="json") for p in m.patterns],
                "materials": [mat.model_dump(mode="json") for mat in m.materials],
                "split": m.split.model_dump(mode="json"),
                "shots": [{"camera": s.camera, "pattern": s.pattern, "time": s.time} for s in m.shots]}
        return StageInputs(files=tuple(dict.fromkeys(files)), manifest=part)

    def skip_reason(self, capture, config):
        if not capture.manifest.lights:
            return "the manifest lists no lights: a relightable field needs the light-stage labels"
        return None

    # ------------------------------------------------------------------------------------------

    def run(self, ctx: StageContext) -> StageResult:
        # torch and the radiance modules load when a nerf runs, not when the pipeline plans: a
        # cached run stays quick.
        import numpy as np
        import torch
        from .radiance import evaluation, prepare
        from .radiance.data import LightTable, pattern_lights, pattern_matrix
        from .radiance.field import GarmentField
        from .radiance.model_io import save_model
        from .radiance.train import build_training_set, strongest_material, train

        cfg: NerfConfig = ctx.config
        capture = ctx.capture
        self._check_config(cfg)
        torch.set_num_threads(max(1, ctx.threads))
        device = prepare.train_device(cfg.device)
        cams_doc, index, caster = self._load_inputs(ctx)
        frame = cams_doc.get("frame", {})
        half_width, shadow_offset, margin = prepare.shell_scales(cfg, caster.diagonal)
        _, train_cams, test_cams = prepare.camera_split(capture, cams_doc, index)
        train_patterns = prepare.training_patterns(capture)
        if cfg.appearance_codes and cfg.use_lighting:
            raise StageInputError("nerf.appearance_codes replaces the lighting model: set nerf.use_lighting=false "
                                  "with it, or turn it off")
        if not train_cams or not train_patterns:
            raise StageInputError("no training shots: every camera or every pattern is held out for testing")

        # 1. the training rays, their labels under every training pattern
        train_lights = LightTable.from_capture(capture, pattern_lights(capture, train_patterns))
        weights = pattern_matrix(capture, train_patterns, train_lights.ids)
        normals = self._normals(ctx, train_cams) if cfg.w_normals > 0 or cfg.normal_bake_rel > 0 else None
        t0 = time.perf_counter()
        data = build_training_set(cams_doc, index, ingest_dir(ctx), caster, train_cams, train_patterns, train_lights,
                                  shadow_offset, margin, weights=weights, normals=normals,
                                  is_training=prepare.training_shot_filter(capture), progress=ctx.progress)
        self._label_regions(ctx, cfg, index, train_cams, data)
        prep_s = time.perf_counter() - t0
        ctx.say(f"{data.n_rays} training rays from {len(train_cams)} cameras × {len(train_patterns)} patterns "
                f"({len(train_lights.ids)} lights) in {prep_s:.1f} s; device {device}")

        # 2. the field, its material codes and the training settings
        torch.manual_seed(cfg.seed)
        material_ids = [m.id for m in capture.manifest.materials] or ["default"]
        init = None
        if cfg.swatch_init and capture.manifest.materials:
            init = prepare.swatch_codes([ctx.input_path(m.swatch) if m.swatch else None
                                         for m in capture.manifest.materials], cfg.material_dim, cfg.seed)
        elif not capture.manifest.materials:
            ctx.skip_substep("material codes", "the manifest lists no materials: one code for the whole garment")
        spec = prepare.field_spec(cfg, caster, half_width, margin, material_ids, len(train_patterns))
        bake = self._normal_bake(ctx, cfg, data, spec, caster.diagonal)
        surface_keys = self._surface_cells(ctx, cfg, data, spec, caster.diagonal)
        model = GarmentField(spec, init)
        if bake is not None:
            model.set_normal_bake(*bake)
        if surface_keys is not None:
            model.set_surface_cells(surface_keys)
        s = prepare.settings_from_config(cfg, device)
        dyn = prepare.dynamic_lights(capture)
        if dyn is None:
            ctx.skip_substep("temporal smoothness", "the capture has no dynamic-lighting sequence")
        else:
            s.dynamic_lights = {k: v.to(device) for k, v in dyn.torch(device).items()}
        if normals is None:
            ctx.skip_substep("normal agreement", "normals stage output not available" if cfg.w_normals > 0 else "w_normals is 0")
        render = evaluation.ViewRender(caster, s, half_width, shadow_offset, margin, cfg.edge_supersample,
                                       cfg.pixel_supersample)

        # 3. training (resumable), with the time-to-quality probe
        resume = ctx.resume_dir  # the runner removes it once the output is published
        meta = {"config": config_to_dict(cfg, output_only=True), "rays": data.n_rays}
        probe = None
        if cfg.curve_points > 0:
            probe = evaluation.make_probe(capture, index, ingest_dir(ctx), cams_doc, test_cams,
                                          self._gt_reader(ctx), render)
            if probe is None:
                ctx.skip_substep("time-to-quality curve", "no test-camera shot under a static test pattern")
        result = train(model, data, s, half_width, resume=resume, progress=ctx.progress, meta=meta, probe=probe,
                       probe_every=max(1, cfg.steps // cfg.curve_points) if probe is not None else 0)
        if result["resumed_from"]:
            ctx.say(f"resumed training from step {result['resumed_from']}")
        train_s = result["seconds"]
        last = result["history"][-1] if result["history"] else {}
        ctx.say(f"trained {cfg.steps} steps in {train_s:.1f} s (train PSNR {last.get('train_psnr', float('nan')):.2f} dB)")

        # 4. the checkpoint and how the learned assignment splits the garment
        model.to("cpu")
        save_model(ctx.out_dir / "model.pt", model,
                   prepare.render_extra(cfg, half_width, shadow_offset, margin, material_ids, frame))
        s.device = "cpu" if device == "cpu" else device
        model.to(s.device)
        ray_ids, strongest = strongest_material(model, data, s, half_width)
        counts = np.bincount(strongest.numpy(), minlength=len(material_ids)) / max(1, len(strongest))
        usage = dict(zip(material_ids, counts.tolist()))
        if len(usage) > 1 and cfg.use_material:
            top = max(usage, key=usage.get)
            if usage[top] >= 0.95:
                ctx.say(f"material assignment: code {top!r} takes {usage[top]:.1%} of the garment, so swapping "
                        "one region's code re-dresses the whole garment or nothing")
        region_metrics = self._region_metrics(ctx, data, train_cams, ray_ids.numpy(), strongest.numpy(), material_ids)
        (ctx.out_dir / "train_log.json").write_text(json.dumps({"seconds": train_s, "prepare_seconds": prep_s,
                                                                "material_usage": usage, "curve": result["curve"],
                                                                "history": result["history"]}, indent=1))
        metrics = {"nerf.train_seconds": train_s, "nerf.prepare_seconds": prep_s, "nerf.train_rays": data.n_rays,
                   "nerf.steps": cfg.steps, "nerf.samples_per_ray": cfg.samples if cfg.mesh_guided else cfg.uniform_samples,
                   **region_metrics}
        del data

        # 5. the test views
        metrics.update(self._evaluate(ctx, model, render, cams_doc, index, test_cams))
        artifacts = {"checkpoint": "model.pt", "train_log": "train_log.json", "renders": "renders",
                     "evaluation": "evaluation.json"}
        return StageResult(artifacts=artifacts, metrics=metrics)

    # ------------------------------------------------------------------------------------------

    def _label_regions(self, ctx, cfg: NerfConfig, index: dict, train_cams: list, data) -> None:
        """Each training ray's material region (`stages.radiance.regions`) into `data`, or the
        reason there is none."""
        import cv2
        import numpy as np
        import torch
        from .radiance import regions as rg
        from .radiance.prepare import training_shot_filter, white_patterns

        materials = ctx.capture.manifest.materials
        if cfg.regions == "off" or cfg.w_regions <= 0 or not cfg.use_material:
            ctx.skip_substep("material regions", "nerf.regions is off" if cfg.regions == "off" else
                             "w_regions is 0" if cfg.w_regions <= 0 else "use_material is off")
            return
        if len(materials) < 2:
            ctx.skip_substep("material regions", "the manifest lists fewer than two materials")
            return
        swatches = [None] * len(materials)
        if cfg.regions in ("auto", "swatches"):
            for i, m in enumerate(materials):
                img = cv2.imread(str(ctx.input_path(m.swatch)), cv2.IMREAD_COLOR) if m.swatch else None
                swatches[i] = None if img is None else img[..., ::-1]
            missing = [m.id for m, sw in zip(materials, swatches) if sw is None]
            if missing and cfg.regions == "swatches":
                raise StageInputError(f"nerf.regions=swatches needs a swatch photo for every material; none for "
                                      f"{', '.join(missing)} (capture.yaml materials[].swatch), or set nerf.regions=auto")
            if missing:
                ctx.say(f"material regions from clusters, not named by fabric: no swatch for {', '.join(missing)}")
                swatches = [None] * len(materials)
        white = set(white_patterns(ctx.capture))
        keep = training_shot_filter(ctx.capture)
        views = {}
        for cam in train_cams:
            entry = index["cameras"][cam]
            shots = np.load(ingest_dir(ctx) / entry["array"], mmap_mode="r")
            colour = rg.view_colour(shots, entry["shots"], white, lambda e, c=cam: keep(c, e))
            if colour is None:
                continue
            mask = cv2.imread(str(ingest_dir(ctx) / entry["mask"]), cv2.IMREAD_GRAYSCALE) > 127
            views[cam] = (colour, mask)
        if not views:
            ctx.skip_substep("material regions", "no training shot under a white pattern")
            return
        result = rg.label_views(views, swatches, radius=cfg.region_radius, seed=cfg.seed)
        labels, conf = rg.ray_labels(result, train_cams, data.ray_cam.numpy(), data.ray_pix.numpy())
        data.regions, data.region_conf = torch.from_numpy(labels), torch.from_numpy(conf)
        share = np.bincount(labels[labels >= 0], minlength=len(materials)) / max(1, int((labels >= 0).sum()))
        ctx.say(f"material regions from {result.source} over {len(views)} views: " +
                ", ".join(f"{m.id} {f:.0%}" for m, f in zip(materials, share)))

    def _region_metrics(self, ctx, data, train_cams: list, ray_ids, strongest, material_ids: list) -> dict:
        """With ground-truth material maps: how often the region labels (`nerf.region_label_accuracy`)
        and the trained field's strongest code at a subsample of training rays
        (`nerf.region_accuracy`) name the true material."""
        import numpy as np

        gt_dir = ctx.capture.manifest.ground_truth
        if not gt_dir or f"{gt_dir}/scene.json" not in ctx.declared_inputs:
            return {}
        scene = json.loads(ctx.input_path(f"{gt_dir}/scene.json").read_text())
        by_name = {v.get("name"): int(k) for k, v in scene.get("materials", {}).items()}
        lut = np.array([by_name.get(m, -1) for m in material_ids])
        if (lut < 0).any():
            return {}
        read = self._gt_reader(ctx)
        truth = {}
        for cam in train_cams:
            img = read(cam, "material.png")
            if img is not None:
                truth[cam] = img.reshape(-1)
        if not truth:
            return {}
        out = {}
        cams = data.ray_cam.numpy()[ray_ids]
        pix = data.ray_pix.numpy()[ray_ids]
        true = np.array([truth[train_cams[c]][p] if train_cams[c] in truth else 0 for c, p in zip(cams, pix)])
        sel = true > 0
        if sel.any():
            out["nerf.region_accuracy"] = float(np.mean(lut[strongest[sel]] == true[sel]))
            if data.regions is not None:
                lab = data.regions.numpy()[ray_ids]
                known = sel & (lab >= 0)
                if known.any():
                    out["nerf.region_label_accuracy"] = float(np.mean(lut[lab[known]] == true[known]))
        return out

    @staticmethod
    def _normal_bake(ctx, cfg: NerfConfig, data, spec, diagonal: float):
        """The normals stage's maps of the training views baked onto the surface
        (`radiance.normal_bake`) as (keys, vectors) tensors with `spec` set for them, or None with
        the reason said."""
        import numpy as np
        import torch
        from .radiance import normal_bake

        if cfg.normal_bake_rel <= 0:
            ctx.skip_substep("normal bake", "normal_bake_rel is 0: shading starts from the mesh normals")
            return None
        if data.ps_normals is None:
            ctx.skip_substep("normal bake", "normals stage output not available: shading starts from the mesh normals")
            return None
        t0 = time.perf_counter()
        cell = cfg.normal_bake_rel * diagonal
        points = (data.origins + data.t_hit[:, None] * data.dirs).numpy()
        keys, vectors = normal_bake.bake(points, data.ps_normals.numpy(), data.ps_conf.numpy(), data.side.numpy(),
                                         cell, np.asarray(spec.bbox_min, np.float64))
        spec.shading_cell, spec.shading_cells = float(cell), int(len(keys))
        agree = float(np.linalg.norm(vectors, axis=1).mean()) if len(keys) else 0.0
        ctx.say(f"normal bake: {len(keys)} cells of {cell * 1000:.2f} mm from {len(points)} training pixels "
                f"(mean agreement {agree:.2f}) in {time.perf_counter() - t0:.1f} s")
        return torch.from_numpy(keys), torch.from_numpy(vectors)

    @staticmethod
    def _surface_cells(ctx, cfg: NerfConfig, data, spec, diagonal: float):
        """The sorted keys of the surface feature grid's cells (`radiance.surface_grid`: those the
        training pixels' mesh hits fall in) as a tensor with `spec` set for them, or None with the
        reason said."""
        import numpy as np
        import torch
        from .radiance import surface_grid

        if cfg.surface_grid_rel <= 0:
            ctx.skip_substep("surface grid", "surface_grid_rel is 0: the hash grid alone holds the texture")
            return None
        cell = cfg.surface_grid_rel * diagonal
        points = (data.origins + data.t_hit[:, None] * data.dirs).numpy()
        keys = surface_grid.occupied_cells(points, cell, np.asarray(spec.bbox_min, np.float64))
        spec.surface_cell, spec.surface_cells = float(cell), int(len(keys))
        spec.surface_features = int(cfg.surface_features)
        ctx.say(f"surface grid: {len(keys)} cells of {cell * 1000:.2f} mm x {cfg.surface_features} features")
        return torch.from_numpy(keys)

    @staticmethod
    def _check_config(cfg: NerfConfig) -> None:
        if not 0 <= cfg.edge_supersample <= 16:
            raise StageInputError(f"nerf config: edge_supersample={cfg.edge_supersample} (0 or 1: off, up to 16); "
                                  "fix it with --set nerf.edge_supersample=4")
        if not 1 <= cfg.pixel_supersample <= 8:
            raise StageInputError(f"nerf config: pixel_supersample={cfg.pixel_supersample} (1: one ray per pixel, up "
                                  "to 8); fix it with --set nerf.pixel_supersample=2")

    @staticmethod
    def _load_inputs(ctx):
        """(posed cameras in the stage frame, ingest's index, the mesh's caster), or the reason
        the field cannot be trained on them."""
        from .cameras import posed_cameras
        from .raycast import MeshCaster

        cams_doc = posed_cameras(ctx)
        frame = cams_doc.get("frame", {})
        if frame.get("kind") != "stage":
            raise StageInputError(
                f"the camera poses are in a {frame.get('kind', 'unknown')!r} frame, not the manifest's stage frame, so "
                "the lights cannot be placed; give sfm board poses (board.stage_poses) or camera extrinsics")
        index = json.loads(ctx.upstream["ingest"].artifact("index").read_text())
        unmasked = [c for c, e in index["cameras"].items() if e.get("mask_source", "").startswith("full frame")]
        if unmasked:
            raise StageInputError(
                f"no garment mask for {len(unmasked)} camera(s) ({', '.join(unmasked[:4])}{', ...' if len(unmasked) > 4 else ''}): "
                "ingest found a lit background, and the relightable field models the garment alone against it; "
                "give cameras[].mask in capture.yaml, or shoot against a dark stage")
        mesh_view = ctx.upstream.get("mesh")
        if mesh_view is None or not mesh_view.available:
            raise StageInputError("the nerf stage samples near the mesh and casts shadows against it, "
                                  f"but the mesh stage has no output ({getattr(mesh_view, 'reason', 'not run')})")
        return cams_doc, index, MeshCaster.from_ply(mesh_view.artifact("mesh"), ctx.config.normal_smoothing)

    @staticmethod
    def _normals(ctx, cams) -> dict | None:
        from .radiance.prepare import load_normal_maps

        view = ctx.upstream.get("normals")
        if view is None or not view.available:
            return None
        try:
            idx_path = view.artifact("index")
        except Exception:  # noqa: BLE001
            return None
        return load_normal_maps(idx_path, cams)

    def _evaluate(self, ctx, model, render, cams_doc, index, test_cams) -> dict:
        from .radiance.evaluation import evaluate_views, summary_line

        capture, cfg = ctx.capture, ctx.config
        renders = ctx.out_dir / "renders"
        renders.mkdir()
        if not test_cams:
            ctx.skip_substep("novel-view evaluation", "the manifest names no test cameras")
            (ctx.out_dir / "evaluation.json").write_text(json.dumps({"views": []}, indent=1))
            return {}
        gt_dir = capture.manifest.ground_truth
        kinds = {}
        if gt_dir and f"{gt_dir}/scene.json" in ctx.declared_inputs:
            scene = json.loads(ctx.input_path(f"{gt_dir}/scene.json").read_text())
            kinds = {int(k): v.get("kind", v.get("name", k)) for k, v in scene.get("materials", {}).items()}
        metrics, report = evaluate_views(model, capture, cfg, index, ingest_dir(ctx), cams_doc, test_cams,
                                         self._gt_reader(ctx), kinds, render, renders, ctx.skip_substep)
        (ctx.out_dir / "evaluation.json").write_text(json.dumps(report, indent=1))
        ctx.say(f"test views: {summary_line(metrics)}")
        return metrics

    @staticmethod
    def _gt_reader(ctx):
        """A function (camera, file name) → that ground-truth view image as stored, or None when
        the capture declares none."""
        import cv2

        gt_dir = ctx.capture.manifest.ground_truth

        def gt_image(cam_id, name):
            rel = f"{gt_dir}/views/{cam_id}/{name}" if gt_dir else None
            if rel is None or rel not in ctx.declared_inputs:
                return None
            return cv2.imread(str(ctx.input_path(rel)), cv2.IMREAD_UNCHANGED)

        return gt_image


def ingest_dir(ctx) -> Path:
    return ctx.upstream["ingest"].dir
