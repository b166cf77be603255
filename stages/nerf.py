"""Stage nerf: the relightable garment radiance field (c, σ) = F(x, d, m, ℓ), trained on every
training shot with its light-stage label.

Design (see `field.py` for the model and `train.py` for the loop):
- samples: a few stratified samples per ray in a thin shell (± `shell_rel` of the bounding-box
  diagonal) around the mesh stage's surface, only on rays that hit it (ray cast with open3d's
  Embree scene), moved along the ray by a learned displacement field (`max_displacement_rel`);
  early ray termination at inference. `mesh_guided: false` samples the whole
  bounding-box interval instead (the ablation);
- encoding: a multiresolution hash grid in torch (or the sinusoidal positional encoding);
  density MLP with truncated-exp activation; log-space transmittance;
- lighting: a training ray is rendered once per light (BRDF from the predicted albedo, normal,
  F0, anisotropic roughness and sheen, with shadow rays against the mesh, plus a neural indirect
  term scaled by a material-dependent γ) and every training pattern's colour is the weighted sum
  of those responses, so each ray is supervised by all its shots at once and any new pattern,
  light position or colour can be rendered;
- materials: one latent code per manifest material, initialised from its swatch photo's
  statistics; a learned softmax assignment mixes them; `swap_material` replaces a region's code;
- losses: MSE reconstruction, a texture-statistics term on 4×4 patches (gradient and per-patch
  standard-deviation matching: no pretrained weights), opacity/distortion density
  regularisation, normal agreement with the normals stage, temporal smoothness of the light
  response along the dynamic sequence's light path (its light labels only, never its images),
  and an assignment-entropy term;
- checkpoints: `model.pt` (`load_model` rebuilds it, `torch.load(weights_only=True)`); training
  state is saved every `checkpoint_every` steps in `ctx.resume_dir` (`WORK/resume/nerf-KEY/`) so that an
  interrupted run continues where it stopped; deterministic for a seed on the CPU.

Evaluation (ground truth = the capture's own shots of the test cameras under test patterns,
never trained on): `nerf.psnr`, `nerf.ssim` (on sRGB-encoded images clipped to [0, 1], over the
ground-truth garment mask; `nerf.psnr_linear` on linear light), `nerf.lpips` (ST-LPIPS, the
shift-tolerant AlexNet variant, weights from the stlpips-pytorch wheel, see `radiance/lpips.py`;
skipped with the reason when not installed), `nerf.relight_psnr` on the dynamic sequence,
`nerf.flicker`, per-material PSNR `nerf.psnr.KIND`, the training curve and how the learned
material assignment splits the garment (`train_log.json`). The test renders integrate each pixel
as a camera does: the mean of `pixel_supersample`² sub-pixel rays, with the silhouette's
coverage from `edge_supersample`² rays per sub-pixel.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.config import config_to_dict, option, runtime_option
from pipeline.errors import StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .ground_truth import ground_truth_files

if TYPE_CHECKING:
    import torch

    from .radiance.data import LightTable
    from .radiance.train import TrainSettings

# torch and the radiance modules load when a nerf runs, not when the pipeline plans: a cached
# run stays quick. Their public names are still reachable from here.
_REEXPORTS = {"load_model": "model_io", "save_model": "model_io", "swap_material": "model_io",
              "render_view": "train", "GarmentField": "field"}
__all__ = ["Nerf", "NerfConfig", *_REEXPORTS]


def __getattr__(name: str):
    if name in _REEXPORTS:
        import importlib

        return getattr(importlib.import_module(f"stages.radiance.{_REEXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    w_temporal: float = option(0.01)
    """Temporal loss weight"""
    w_assign_entropy: float = option(1e-3)
    """Material entropy weight"""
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


def _device(cfg) -> str:
    import torch
    if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()):
        return "cuda"
    return "cpu"


def settings_from_config(cfg: NerfConfig, device: str) -> TrainSettings:
    from .radiance.train import TrainSettings
    keys = ("steps", "batch_rays", "patch", "samples", "shell_rel", "mesh_guided", "uniform_samples", "lr", "lr_grid",
            "lr_final_ratio", "loss_space", "w_opacity", "w_distortion", "w_texture", "w_normals", "w_temporal",
            "w_assign_entropy", "w_saturation", "seed", "checkpoint_every", "mixed_precision")
    return TrainSettings(**{k: getattr(cfg, k) for k in keys}, device=device)


def swatch_codes(paths: list, dim: int, seed: int = 0) -> torch.Tensor:
    """The small fixed swatch encoder: per swatch photo, linear colour mean and spread, texture
    energy (gradient magnitude) at two scales and chroma, whitened across the materials and
    projected to `dim` by a seeded random matrix. Missing swatches get zeros."""
    import cv2
    import torch
    stats = []
    for p in paths:
        if p is None:
            stats.append(None)
            continue
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            stats.append(None)
            continue
        x = (img[..., ::-1].astype(np.float32) / 255.0) ** 2.2
        lum = x.mean(2)
        g1 = np.abs(np.diff(lum, axis=0)).mean() + np.abs(np.diff(lum, axis=1)).mean()
        small = cv2.resize(lum, (max(1, lum.shape[1] // 4), max(1, lum.shape[0] // 4)), interpolation=cv2.INTER_AREA)
        g4 = np.abs(np.diff(small, axis=0)).mean() + np.abs(np.diff(small, axis=1)).mean()
        stats.append(np.concatenate([x.reshape(-1, 3).mean(0), x.reshape(-1, 3).std(0), [g1, g4, x.std(2).mean()]]))
    have = [s for s in stats if s is not None]
    out = np.zeros((len(paths), dim), np.float32)
    if have:
        a = np.array(have)
        a = (a - a.mean(0)) / (a.std(0) + 1e-6)
        proj = np.random.default_rng(seed).normal(0, 1 / np.sqrt(a.shape[1]), (a.shape[1], dim))
        k = 0
        for i, s in enumerate(stats):
            if s is not None:
                out[i] = 0.3 * a[k] @ proj
                k += 1
    return torch.from_numpy(out)


class Nerf(Stage):
    name = "nerf"
    version = "11"
    upstream = ("ingest", "sfm", "mesh", "normals")
    optional_upstream = ("normals",)
    config_class = NerfConfig
    resources = {"cpu": 1, "gpu": 1}

    def _gt_files(self, capture) -> list[str]:
        return ground_truth_files(capture, ("scene.json",), ("mask.png", "material.png"),
                                  cameras=capture.manifest.split.test_cameras)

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
        import torch
        from .radiance.data import LightTable, pattern_lights, pattern_matrix
        from .radiance.field import FieldSpec, GarmentField
        from .radiance.model_io import save_model
        from .radiance.train import build_training_set, material_usage, train
        from .raycast import MeshCaster
        from stages.cameras import posed_cameras

        cfg: NerfConfig = ctx.config
        capture = ctx.capture
        if not 0 <= cfg.edge_supersample <= 16:
            raise StageInputError(f"nerf config: edge_supersample={cfg.edge_supersample} (0 or 1: off, up to 16); "
                                  "fix it with --set nerf.edge_supersample=4")
        if not 1 <= cfg.pixel_supersample <= 8:
            raise StageInputError(f"nerf config: pixel_supersample={cfg.pixel_supersample} (1: one ray per pixel, up "
                                  "to 8); fix it with --set nerf.pixel_supersample=2")
        torch.set_num_threads(max(1, ctx.threads))
        device = _device(cfg)
        cams_doc = posed_cameras(ctx)
        frame = cams_doc.get("frame", {})
        if frame.get("kind") != "stage":
            raise StageInputError(
                f"the camera poses are in a {frame.get('kind', 'unknown')!r} frame, not the manifest's stage frame, so "
                "the lights cannot be placed; give sfm board poses (board.stage_poses) or camera extrinsics")
        ingest = ctx.upstream["ingest"]
        index = json.loads(ingest.artifact("index").read_text())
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
        caster = MeshCaster.from_ply(mesh_view.artifact("mesh"), cfg.normal_smoothing)
        diag = caster.diagonal
        half_width = cfg.shell_rel * diag
        shadow_offset = cfg.shadow_offset_rel * diag
        margin = 0.02 * diag
        split = capture.manifest.split
        registered = [c for c, v in cams_doc["cameras"].items() if v.get("registered", True) and c in index["cameras"]]
        train_cams = [c for c in registered if c not in split.test_cameras]
        test_cams = [c for c in split.test_cameras if c in registered]
        shot_patterns = {s.pattern for s in capture.manifest.shots if capture.is_training_shot(s)}
        train_patterns = [p for p in capture.patterns if p in shot_patterns]
        if cfg.appearance_codes and cfg.use_lighting:
            raise StageInputError("nerf.appearance_codes replaces the lighting model: set nerf.use_lighting=false "
                                  "with it, or turn it off")
        if not train_cams or not train_patterns:
            raise StageInputError("no training shots: every camera or every pattern is held out for testing")
        train_lights = LightTable.from_capture(capture, pattern_lights(capture, train_patterns))
        weights = pattern_matrix(capture, train_patterns, train_lights.ids)
        normals = self._normals(ctx, train_cams) if cfg.w_normals > 0 else None
        shots = {(s.camera, s.pattern): s for s in capture.manifest.shots}

        def is_training(cam_id, shot):
            return capture.is_training_shot(shots.get((cam_id, shot["pattern"]))) if (cam_id, shot["pattern"]) in shots else False

        t0 = time.perf_counter()
        data = build_training_set(cams_doc, index, ingest.dir, caster, train_cams, train_patterns, train_lights,
                                  shadow_offset, margin, weights=weights, normals=normals, is_training=is_training,
                                  progress=ctx.progress)
        prep_s = time.perf_counter() - t0
        ctx.say(f"{data.n_rays} training rays from {len(train_cams)} cameras × {len(train_patterns)} patterns "
                f"({len(train_lights.ids)} lights) in {prep_s:.1f} s; device {device}")

        torch.manual_seed(cfg.seed)
        material_ids = [m.id for m in capture.manifest.materials] or ["default"]
        init = None
        if cfg.swatch_init and capture.manifest.materials:
            init = swatch_codes([ctx.input_path(m.swatch) if m.swatch else None for m in capture.manifest.materials],
                                cfg.material_dim, cfg.seed)
        elif not capture.manifest.materials:
            ctx.skip_substep("material codes", "the manifest lists no materials: one code for the whole garment")
        spec = FieldSpec(bbox_min=(caster.bbox_min - margin).tolist(), bbox_max=(caster.bbox_max + margin).tolist(),
                         n_materials=len(material_ids), encoding=cfg.encoding, levels=cfg.levels, features=cfg.features,
                         log2_table=cfg.log2_table, base_resolution=cfg.base_resolution,
                         max_resolution=cfg.max_resolution, frequencies=cfg.frequencies, hidden=cfg.hidden,
                         geo_features=cfg.geo_features, material_dim=cfg.material_dim, sh_degree=cfg.sh_degree,
                         density_bias=float(np.log(4.0 / (2.0 * half_width))),
                         max_displacement=float(cfg.max_displacement_rel * caster.diagonal),
                         displacement_resolution=cfg.displacement_resolution,
                         use_lighting=cfg.use_lighting, use_material=cfg.use_material, material_names=material_ids,
                         appearance_codes=len(train_patterns) if cfg.appearance_codes else 0)
        model = GarmentField(spec, init)
        s = settings_from_config(cfg, device)
        dyn = self._dynamic_lights(capture)
        if dyn is None:
            ctx.skip_substep("temporal smoothness", "the capture has no dynamic-lighting sequence")
        else:
            s.dynamic_lights = {k: v.to(device) for k, v in dyn.torch(device).items()}
        if normals is None:
            ctx.skip_substep("normal agreement", "normals stage output not available" if cfg.w_normals > 0 else "w_normals is 0")
        resume = ctx.resume_dir  # the runner removes it once the output is published
        meta = {"config": config_to_dict(cfg, output_only=True), "rays": data.n_rays}
        probe = None
        if cfg.curve_points > 0:
            probe = self._probe(ctx, s, caster, cams_doc, index, test_cams, half_width, shadow_offset, margin)
            if probe is None:
                ctx.skip_substep("time-to-quality curve", "no test-camera shot under a static test pattern")
        result = train(model, data, s, half_width, resume=resume, progress=ctx.progress, meta=meta, probe=probe,
                       probe_every=max(1, cfg.steps // cfg.curve_points) if probe is not None else 0)
        if result["resumed_from"]:
            ctx.say(f"resumed training from step {result['resumed_from']}")
        train_s = result["seconds"]
        last = result["history"][-1] if result["history"] else {}
        ctx.say(f"trained {cfg.steps} steps in {train_s:.1f} s (train PSNR {last.get('train_psnr', float('nan')):.2f} dB)")
        extra = {"half_width": half_width, "samples": cfg.samples, "mesh_guided": cfg.mesh_guided,
                 "uniform_samples": cfg.uniform_samples, "shadow_offset": shadow_offset, "bbox_margin": margin,
                 "materials": material_ids, "frame": frame, "normal_smoothing": cfg.normal_smoothing,
                 "edge_supersample": cfg.edge_supersample, "pixel_supersample": cfg.pixel_supersample}
        model.to("cpu")
        save_model(ctx.out_dir / "model.pt", model, extra)
        s.device = "cpu" if device == "cpu" else device
        model.to(s.device)
        usage = dict(zip(material_ids, material_usage(model, data, s, half_width)))
        if len(usage) > 1 and cfg.use_material:
            top = max(usage, key=usage.get)
            if usage[top] >= 0.95:
                # Nothing in a capture labels regions: the assignment is free and can settle on one code.
                ctx.say(f"material assignment: code {top!r} takes {usage[top]:.1%} of the garment, so swapping "
                        "one region's code re-dresses the whole garment or nothing")
        (ctx.out_dir / "train_log.json").write_text(json.dumps({"seconds": train_s, "prepare_seconds": prep_s,
                                                                "material_usage": usage, "curve": result["curve"],
                                                                "history": result["history"]}, indent=1))
        metrics = {"nerf.train_seconds": train_s, "nerf.prepare_seconds": prep_s, "nerf.train_rays": data.n_rays,
                   "nerf.steps": cfg.steps, "nerf.samples_per_ray": cfg.samples if cfg.mesh_guided else cfg.uniform_samples}
        del data
        metrics.update(self._evaluate(ctx, model, s, caster, cams_doc, index, test_cams, train_cams, half_width,
                                      shadow_offset, margin))
        artifacts = {"checkpoint": "model.pt", "train_log": "train_log.json", "renders": "renders",
                     "evaluation": "evaluation.json"}
        return StageResult(artifacts=artifacts, metrics=metrics)

    # ------------------------------------------------------------------------------------------

    @staticmethod
    def _dynamic_lights(capture) -> LightTable | None:
        from .radiance.data import LightTable
        dyn = sorted((s.time, s.pattern) for s in capture.manifest.shots if s.time is not None)
        ids = []
        for _, p in dyn:
            moving = [lid for lid in capture.patterns[p].weights if lid.startswith("spot")] or \
                     list(capture.patterns[p].weights)[:1]
            if moving and moving[0] not in ids:
                ids.append(moving[0])
        return LightTable.from_capture(capture, ids) if len(ids) >= 2 else None

    @staticmethod
    def _normals(ctx, cams) -> dict | None:
        view = ctx.upstream.get("normals")
        if view is None or not view.available:
            return None
        try:
            idx_path = view.artifact("index")
        except Exception:  # noqa: BLE001
            return None
        listing = json.loads(idx_path.read_text()).get("cameras", {})
        out = {}
        for cam in cams:
            files = listing.get(cam)
            if not files:
                continue
            folder = idx_path.parent
            n = np.load(folder / files["world"]).astype(np.float32)
            c = np.load(folder / files["confidence"]).astype(np.float32) if "confidence" in files else \
                np.ones(n.shape[:2], np.float32)
            out[cam] = (n, c)
        return out or None

    def _probe(self, ctx, s, caster, cams_doc, index, test_cams, half_width, shadow_offset, margin,
               max_cameras: int = 2):
        """A function model → {"test_psnr"}: the display-space PSNR over the garment of up to
        `max_cameras` test cameras under the static test patterns, rendered as the final evaluation
        renders them (its sub-pixel and silhouette supersampling); None without such shots."""
        import cv2
        from .radiance.data import LightTable, pattern_lights, pattern_matrix
        from .radiance.metrics import mse, to_display
        from .radiance.train import render_view
        capture = ctx.capture
        test_patterns = set(capture.manifest.split.test_patterns)
        views = []
        for cam_id in test_cams:
            entry = index["cameras"][cam_id]
            shots = [sh for sh in entry["shots"] if sh["pattern"] in test_patterns and sh.get("time") is None]
            if not shots:
                continue
            array = np.load(ingest_dir(ctx) / entry["array"], mmap_mode="r")
            mask = self._gt_image(ctx, capture.manifest.ground_truth, cam_id, "mask.png")
            mask = (mask > 127) if mask is not None else \
                cv2.imread(str(ingest_dir(ctx) / entry["mask"]), cv2.IMREAD_GRAYSCALE) > 127
            pats = [sh["pattern"] for sh in shots]
            light_ids = pattern_lights(capture, pats)
            gts = [to_display(np.asarray(array[sh["index"]]).astype(np.float32) / 65535.0) for sh in shots]
            views.append((cams_doc["cameras"][cam_id], LightTable.from_capture(capture, light_ids),
                          pattern_matrix(capture, pats, light_ids), gts, mask))
            if len(views) == max_cameras:
                break
        if not views:
            return None

        def probe(model) -> dict:
            err, n = 0.0, 0
            for cam, lights, W, gts, mask in views:
                preds = render_view(model, cam, caster, lights, W, s, half_width, shadow_offset, margin,
                                    edge_supersample=ctx.config.edge_supersample,
                                    pixel_supersample=ctx.config.pixel_supersample)
                for pred, gt in zip(preds, gts):
                    e = mse(to_display(pred), gt, mask)
                    err, n = err + e[0], n + e[1]
            return {"test_psnr": float(-10 * np.log10(max(err / max(n, 1), 1e-12)))}

        return probe

    def _evaluate(self, ctx, model, s, caster, cams_doc, index, test_cams, train_cams, half_width, shadow_offset,
                  margin) -> dict:
        import cv2
        from .radiance.data import LightTable, pattern_lights, pattern_matrix
        from .radiance.metrics import Lpips, flicker, mse, psnr, ssim, to_display
        from .radiance.train import render_view
        capture, cfg = ctx.capture, ctx.config
        renders = ctx.out_dir / "renders"
        renders.mkdir()
        metrics: dict = {}
        report: dict = {"views": []}
        split = capture.manifest.split
        test_patterns = set(split.test_patterns)
        if not test_cams:
            ctx.skip_substep("novel-view evaluation", "the manifest names no test cameras")
            (ctx.out_dir / "evaluation.json").write_text(json.dumps(report, indent=1))
            return metrics
        gt_dir = capture.manifest.ground_truth
        kinds = {}
        if gt_dir and f"{gt_dir}/scene.json" in ctx.declared_inputs:
            scene = json.loads(ctx.input_path(f"{gt_dir}/scene.json").read_text())
            kinds = {int(k): v.get("kind", v.get("name", k)) for k, v in scene.get("materials", {}).items()}
        lp = Lpips()
        if not lp.available:
            ctx.skip_substep("nerf.lpips", lp.reason)
        # Headline metrics on display-referred (sRGB-encoded) images, as nerfstudio and
        # instant-ngp report them; linear-light PSNR (`*_linear`) flatters a dark garment.
        static_err, dyn_err = [0.0, 0], [0.0, 0]
        static_lin, dyn_lin = [0.0, 0], [0.0, 0]
        ssims, lpipss, per_mat = [], [], {}
        previews = 0
        seq = {}
        t_render, n_rendered = 0.0, 0
        for cam_id in test_cams:
            entry = index["cameras"][cam_id]
            cam = cams_doc["cameras"][cam_id]
            shots = np.load(ingest_dir(ctx) / entry["array"], mmap_mode="r")
            eval_shots = [sh for sh in entry["shots"] if sh["pattern"] in test_patterns]
            if not eval_shots:
                continue
            mask = self._gt_image(ctx, gt_dir, cam_id, "mask.png")
            mask = (mask > 127) if mask is not None else \
                cv2.imread(str(ingest_dir(ctx) / entry["mask"]), cv2.IMREAD_GRAYSCALE) > 127
            material = self._gt_image(ctx, gt_dir, cam_id, "material.png")
            pats = [sh["pattern"] for sh in eval_shots]
            light_ids = pattern_lights(capture, pats)
            lights = LightTable.from_capture(capture, light_ids)
            W = pattern_matrix(capture, pats, light_ids)
            t0 = time.perf_counter()
            images = render_view(model, cam, caster, lights, W, s, half_width, shadow_offset, margin,
                                 edge_supersample=cfg.edge_supersample, pixel_supersample=cfg.pixel_supersample)
            t_render += time.perf_counter() - t0
            n_rendered += len(pats)
            for sh, pred in zip(eval_shots, images):
                gt = np.asarray(shots[sh["index"]]).astype(np.float32) / 65535.0
                pred_d, gt_d = to_display(pred), to_display(gt)
                dynamic = sh.get("time") is not None
                for acc, err in ((dyn_err if dynamic else static_err, mse(pred_d, gt_d, mask)),
                                 (dyn_lin if dynamic else static_lin, mse(pred, gt, mask))):
                    acc[0] += err[0]
                    acc[1] += err[1]
                rec = {"camera": cam_id, "pattern": sh["pattern"], "time": sh.get("time"),
                       "psnr": psnr(pred_d, gt_d, mask), "psnr_linear": psnr(pred, gt, mask)}
                if not dynamic:
                    rec["ssim"] = ssim(pred_d, gt_d, mask)
                    ssims.append(rec["ssim"])
                    if lp.available:
                        rec["lpips"] = lp(pred, gt, mask)
                        lpipss.append(rec["lpips"])
                    if material is not None:
                        for mid in np.unique(material[mask]):
                            if mid == 0:
                                continue
                            sel = mask & (material == mid)
                            e = mse(pred_d, gt_d, sel)
                            acc_m = per_mat.setdefault(kinds.get(int(mid), str(int(mid))), [0.0, 0])
                            acc_m[0] += e[0]
                            acc_m[1] += e[1]
                else:
                    seq.setdefault(cam_id, []).append((sh["time"], pred_d, gt_d, mask))
                report["views"].append(rec)
                if previews < cfg.render_previews and (not dynamic or previews == cfg.render_previews - 1):
                    side = np.concatenate([pred_d, gt_d], axis=1)
                    cv2.imwrite(str(renders / f"{cam_id}_{sh['pattern']}.png"),
                                np.round(side[..., ::-1] * 255).astype(np.uint8))
                    previews += 1
        if static_err[1]:
            metrics["nerf.psnr"] = -10 * np.log10(max(static_err[0] / static_err[1], 1e-12))
            metrics["nerf.psnr_linear"] = -10 * np.log10(max(static_lin[0] / static_lin[1], 1e-12))
            metrics["nerf.ssim"] = float(np.mean(ssims))
            metrics["nerf.lpips"] = float(np.mean(lpipss)) if lpipss else None
            for kind, (se, n) in per_mat.items():
                metrics[f"nerf.psnr.{kind}"] = -10 * np.log10(max(se / max(n, 1), 1e-12))
        else:
            ctx.skip_substep("novel-view evaluation", "no test-camera shot under a static test pattern")
        if dyn_err[1]:
            metrics["nerf.relight_psnr"] = -10 * np.log10(max(dyn_err[0] / dyn_err[1], 1e-12))
            metrics["nerf.relight_psnr_linear"] = -10 * np.log10(max(dyn_lin[0] / dyn_lin[1], 1e-12))
            flick, ratio = [], []
            for frames in seq.values():
                frames.sort(key=lambda f: f[0])
                f, r = flicker([f[1] for f in frames], [f[2] for f in frames], frames[0][3])
                flick.append(f)
                ratio.append(r)
            metrics["nerf.flicker"] = float(np.nanmean(flick))
            metrics["nerf.flicker_ratio"] = float(np.nanmean(ratio))
        else:
            ctx.skip_substep("nerf.relight_psnr", "the capture has no dynamic-lighting sequence on a test camera")
        if n_rendered:
            metrics["nerf.eval_render_ms_per_image"] = 1000 * t_render / n_rendered
        report["lpips_variant"] = lp.variant or None
        report["metric_notes"] = ("PSNR, SSIM, LPIPS and flicker on sRGB-encoded images of the linear renders "
                                  "clipped to [0, 1] (peak 1), over ground-truth garment pixels; *_linear: on the "
                                  "linear images; SSIM: Gaussian σ=1.5 window, mean over the mask dilated by 5 px"
                                  + (f"; each pixel the mean of {cfg.pixel_supersample}² sub-pixel rays"
                                     if cfg.pixel_supersample > 1 else "")
                                  + (f"; silhouette (sub-)pixels anti-aliased with {cfg.edge_supersample}² rays"
                                     if cfg.edge_supersample > 1 else ""))
        (ctx.out_dir / "evaluation.json").write_text(json.dumps(report, indent=1))
        summary = ", ".join(f"{k.split('.', 1)[1]} {v:.3f}" for k, v in metrics.items()
                            if k in ("nerf.psnr", "nerf.ssim", "nerf.lpips", "nerf.relight_psnr") and v is not None)
        ctx.say(f"test views: {summary}")
        return metrics

    @staticmethod
    def _gt_image(ctx, gt_dir, cam_id, name):
        import cv2
        rel = f"{gt_dir}/views/{cam_id}/{name}" if gt_dir else None
        if rel is None or rel not in ctx.declared_inputs:
            return None
        return cv2.imread(str(ctx.input_path(rel)), cv2.IMREAD_UNCHANGED)


def ingest_dir(ctx) -> Path:
    return ctx.upstream["ingest"].dir
