"""Stage render: the distilled student, the real-time renderer's benchmark, and (through the
`pipeline render` command) timelines of moving cameras and animated stage lighting.

Run: (1) distil the student (`student.py`) from the nerf stage's field on the training cameras;
(2) render the test split (test cameras × test patterns, full resolution) with the full field
and with the student (`evaluation.py`): PSNR of each against the capture's shots (sRGB, over the
garment mask, pooled MSE) and their gap; (3) benchmark both (`bench.py`) at every resolution, with
a static test camera and an orbit, over the built-in 10 s timeline (a spot circling the garment,
lights sweeping through colours) through the real-time path of `realtime.py`.

The commands reach the stage through the registry: `pipeline render` (`render_timeline`, frames
by `frames.py`), `pipeline export` (`export_asset`, `export.py`) and `pipeline view`
(`build_viewer` with `viewer_site.py`, `score_viewer` with `evaluation.py`).

Artifacts: `student.pt`, `render_bench.json` (`bench`), `distill_log.json`, `evaluation.json`,
`builtin_timeline.yaml` (a timeline file `pipeline render --lighting` accepts).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

from pipeline.config import option, runtime_option
from pipeline.errors import StageInputError, UsageError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from ..ground_truth import ground_truth_files

__all__ = ["Render", "RenderConfig"]


@dataclass(frozen=True)
class RenderConfig:
    texels_per_edge: int = option(3)
    """Texels per edge; more: finer"""
    features: int = option(16)
    """Features per texel"""
    hidden: int = option(32)
    """Student MLP width"""
    distill_steps: int = option(2000)
    """Distillation steps"""
    distill_batch: int = option(8192)
    """Rays per step"""
    output_batch: int = option(1024)
    """Rays matched per light"""
    distill_scale: float = option(0.5)
    """Camera scale for distilling"""
    lr: float = option(0.02)
    """Texture learning rate"""
    w_output: float = option(1.0)
    """Response loss weight"""
    seed: int = option(0)
    """Student seed"""
    resolutions: tuple[str, ...] = option(("256x192", "640x480"))
    """Bench sizes, WxH"""
    bench_seconds: float = option(10.0)
    """Bench length, s"""
    bench_fps: float = option(30.0)
    """Bench frame rate"""
    full_frames: int = option(30)
    """Full-model bench frames"""
    refine_rays: int = runtime_option(8192)
    """Progressive pixels per frame"""
    overlap: bool = runtime_option(True)
    """Overlap geometry, neural"""
    neural_threads: int = runtime_option(1)
    """Torch threads; 0: run.threads"""
    device: Literal["auto", "cpu", "cuda"] = runtime_option("auto")
    """auto: CUDA if any"""
    mixed_precision: bool = runtime_option(True)
    """fp16 on CUDA"""


class _Ctx:
    """What `posed_cameras` reads, outside a stage run."""

    def __init__(self, capture, upstream):
        self.capture, self.upstream = capture, upstream


class Render(Stage):
    name = "render"
    version = "3"
    upstream = ("ingest", "sfm", "mesh", "nerf")
    config_class = RenderConfig
    resources: ClassVar[dict[str, float]] = {"cpu": 1, "gpu": 1}

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = ground_truth_files(capture, (), ("mask.png",), cameras=m.split.test_cameras)
        part = {"lights": [light.model_dump(mode="json") for light in m.lights],
                "patterns": [p.model_dump(mode="json") for p in m.patterns],
                "split": m.split.model_dump(mode="json"),
                "shots": [{"camera": s.camera, "pattern": s.pattern, "time": s.time} for s in m.shots]}
        return StageInputs(files=tuple(files), manifest=part)

    def skip_reason(self, capture, config):
        if not capture.manifest.lights:
            return "the manifest lists no lights: there is no relightable field to render"
        return None

    # -- loading -----------------------------------------------------------------------------

    @staticmethod
    def _load(capture, upstream, device):
        from ..radiance.model_io import load_model
        from ..raycast import MeshCaster
        from stages.cameras import posed_cameras

        nerf = upstream.get("nerf")
        if nerf is None or not nerf.available:
            raise StageInputError(f"the nerf stage has no output ({getattr(nerf, 'reason', 'not run')})")
        mesh = upstream.get("mesh")
        if mesh is None or not mesh.available:
            raise StageInputError(f"the mesh stage has no output ({getattr(mesh, 'reason', 'not run')})")
        model, extra = load_model(nerf.artifact("checkpoint"), device)
        caster = MeshCaster.from_ply(mesh.artifact("mesh"), extra.get("normal_smoothing", 0))
        cams_doc = posed_cameras(_Ctx(capture, upstream))
        return model, extra, caster, cams_doc

    @staticmethod
    def _test_mask(ctx):
        """A function (camera, ingest entry) → the path of that test view's garment mask: the
        ground truth's when the capture declares one, else ingest's."""
        gt_dir = ctx.capture.manifest.ground_truth

        def mask_path(cam_id, entry):
            rel = f"{gt_dir}/views/{cam_id}/mask.png" if gt_dir else None
            if rel and rel in ctx.declared_inputs:
                return ctx.input_path(rel)
            return ctx.upstream["ingest"].dir / entry["mask"]

        return mask_path

    # -- the stage ---------------------------------------------------------------------------

    def run(self, ctx: StageContext) -> StageResult:
        from .bench import bench_metrics, bench_report, benchmark
        from .camera_path import parse_size
        from .evaluation import evaluate_split
        from .realtime import pick_device
        from .student import Student, StudentSpec, distil, distillation_set, save_student
        from .timeline import builtin_timeline
        import torch
        from ..radiance.data import LightTable, pattern_lights
        from ..radiance.prepare import camera_split, training_patterns
        cfg: RenderConfig = ctx.config
        capture = ctx.capture
        torch.set_num_threads(cfg.neural_threads if cfg.neural_threads > 0 else max(1, ctx.threads))
        device = pick_device(cfg.device)
        sizes = []
        for text in cfg.resolutions:
            try:
                sizes.append(parse_size(text))
            except ValueError as exc:
                raise StageInputError(f"render.resolutions: {exc}") from None
        model, extra, caster, cams_doc = self._load(capture, ctx.upstream, device)
        index = json.loads(ctx.upstream["ingest"].artifact("index").read_text())
        registered, train_cams, test_cams = camera_split(capture, cams_doc, index)
        if not train_cams:
            raise StageInputError("no registered training camera to distil the student on")
        light_ids = pattern_lights(capture, training_patterns(capture)) or list(capture.lights)
        lights = LightTable.from_capture(capture, light_ids)

        # 1. distillation
        t0 = time.perf_counter()
        data = distillation_set(model, extra, caster, cams_doc, train_cams, lights, cfg.distill_scale, device)
        prep_s = time.perf_counter() - t0
        ctx.say(f"distillation set: {data.h.shape[0]} rays from {len(train_cams)} cameras at "
                f"{cfg.distill_scale:g}× resolution, {len(light_ids)} lights, in {prep_s:.1f} s")
        torch.manual_seed(cfg.seed)
        spec = StudentSpec(n_faces=len(caster.faces), n_vertices=len(caster.vertices),
                           texels_per_edge=cfg.texels_per_edge, features=cfg.features, hidden=cfg.hidden,
                           geo_features=model.spec.geo_features, half_width=float(extra["half_width"]))
        student = Student(spec, caster.faces)
        result = distil(student, model, data, lights.torch("cpu"), cfg.distill_steps, cfg.distill_batch, cfg.lr,
                        cfg.w_output, cfg.output_batch, cfg.seed, device, float(extra["half_width"]),
                        progress=ctx.progress, log=ctx.log.info)
        del data
        n_params = sum(p.numel() for p in student.parameters())
        ctx.say(f"student: {student.texture.n_texels} texels × {cfg.features} + MLP ({n_params} parameters), "
                f"distilled in {result['seconds']:.1f} s ({cfg.distill_steps} steps)")
        student.to("cpu")
        save_student(ctx.out_dir / "student.pt", student, {"distill_seconds": result["seconds"]})
        student.to(device)
        (ctx.out_dir / "distill_log.json").write_text(json.dumps({"seconds": result["seconds"], "prepare_seconds": prep_s,
                                                                  "history": result["history"]}, indent=1))

        # 2. test split: full vs student
        evaluation = evaluate_split(model, extra, caster, student, capture, cams_doc, index, test_cams, device,
                                    ctx.upstream["ingest"].dir, self._test_mask(ctx), ctx.skip_substep)
        (ctx.out_dir / "evaluation.json").write_text(json.dumps(evaluation, indent=1))
        if evaluation.get("full_psnr") is not None:
            ctx.say(f"test split: full {evaluation['full_psnr']:.2f} dB, student {evaluation['student_psnr']:.2f} dB "
                    f"(gap {evaluation['student_psnr_gap_db']:.2f} dB; student vs full {evaluation['student_vs_full_psnr']:.2f} dB)")

        # 3. benchmark
        centre = (caster.bbox_min + caster.bbox_max) / 2
        timeline = builtin_timeline(capture, cfg.bench_seconds, cfg.bench_fps, centre)
        (ctx.out_dir / "builtin_timeline.yaml").write_text(timeline.to_yaml())
        runs = benchmark(model, extra, caster, student, capture, cams_doc, test_cams or registered, timeline, sizes,
                         device, centre, cfg, say=ctx.say)
        bench = bench_report(runs, evaluation, result["seconds"], device, ctx.threads, timeline, cfg)
        (ctx.out_dir / "render_bench.json").write_text(json.dumps(bench, indent=1))
        metrics = bench_metrics(runs, sizes, evaluation, result["seconds"])
        artifacts = {"student": "student.pt", "bench": "render_bench.json", "distill_log": "distill_log.json",
                     "evaluation": "evaluation.json", "timeline": "builtin_timeline.yaml"}
        return StageResult(artifacts=artifacts, metrics=metrics)

    # -- `pipeline render` --------------------------------------------------------------------

    def render_timeline(self, capture, config: RenderConfig, upstream: dict, camera: str, lighting: Path, out: Path,
                        size: str | None = None, fps: float | None = None, duration: float | None = None,
                        mode: str = "full", linear: bool = False, say=print) -> dict:
        """Render a lighting timeline along a camera path into a video or numbered frames, and
        a frame-time log; `upstream` maps stage names (sfm, mesh, nerf, and render for the
        student) to their cached outputs. Returns a summary."""
        from .camera_path import make_camera_path, parse_size
        from .frames import FrameWriter, timeline_log
        from .realtime import MODES, Renderer, pick_device, summarise
        from .student import load_student
        from .timeline import capture_intensities, load_timeline
        if mode not in MODES:
            raise UsageError(f"--model {mode}: one of {', '.join(MODES)}")
        wh = None
        if size:
            try:
                wh = parse_size(size)
            except ValueError as exc:
                raise UsageError(f"--size: {exc}") from None
        device = pick_device(config.device)
        timeline = load_timeline(lighting, capture)  # checked before anything heavy is loaded
        model, extra, caster, cams_doc = self._load(capture, upstream, device)
        fps = fps or timeline.fps
        duration = timeline.duration if duration is None else duration
        times = timeline.frame_times(fps, duration)
        centre = (caster.bbox_min + caster.bbox_max) / 2
        path = make_camera_path(camera, cams_doc, list(capture.manifest.split.test_cameras), centre, wh, duration)
        student = None
        if mode != "full":
            own = upstream.get("render")
            if own is None or not own.available:
                raise UsageError(f"--model {mode} needs the distilled student, but the render stage has no output "
                                 f"({getattr(own, 'reason', '') or 'never run'}); or use --model full")
            student, _ = load_student(own.artifact("student"), caster.faces, device)
        writer = FrameWriter(Path(out), fps, linear, say)
        renderer = Renderer(model, extra, caster, capture_intensities(capture), student, device, mode,
                            config.mixed_precision, config.overlap, config.refine_rays, config.neural_threads)
        say(f"rendering {len(times)} frames ({duration:g} s at {fps:g} fps), {path.description or camera}, "
            f"model {mode}, device {device}")
        try:
            records = renderer.render(path, timeline, times, on_frame=writer.write, display=not linear)
        finally:
            writer.close()
        summary = summarise(records)
        log = timeline_log(camera, lighting, mode, device, fps, path.at(0), writer, summary, records)
        writer.log_path.write_text(json.dumps(log, indent=1))
        say(f"wrote {writer.target} ({writer.kind}) and {writer.log_path}: {summary['fps']:.1f} FPS, latency p50 "
            f"{summary['latency_ms_p50']:.1f} ms, p95 {summary['latency_ms_p95']:.1f} ms")
        return log

    # -- `pipeline export` ------------------------------------------------------------------------

    def export_asset(self, capture, config: RenderConfig, upstream: dict, fmt: str, out: Path,
                     texture_size: str = "1k", variants: bool = False, say=print) -> dict:
        """Write the garment as `fmt` (glb or obj) to `out`: the mesh unwrapped, textures baked
        from the trained field, the lights and cameras (glb), and with `variants` one look per
        material code (glb, `KHR_materials_variants`). Returns the summary it also writes beside
        the file (`OUT.export.json`)."""
        from . import export as ex
        if fmt not in ("glb", "obj"):
            raise UsageError(f"--format {fmt}: one of glb, obj")
        try:
            size = ex.texture_size(texture_size)
        except ValueError as exc:
            raise UsageError(f"--texture-size {exc}") from None
        asset = self._asset(capture, config, self._load(capture, upstream, "cpu"), size, variants, say)
        if fmt == "obj":
            asset.lights, asset.cameras, asset.variants = [], [], []
        written = ex.write_glb(out, asset) if fmt == "glb" else ex.write_obj(out, asset)
        summary = {**written, "format": fmt, **asset.meta, "lights": len(asset.lights), "cameras": len(asset.cameras)}
        Path(str(out) + ".export.json").write_text(json.dumps(summary, indent=1))
        say(f"wrote {out} ({written['bytes'] / 1e6:.1f} MB, textures {written['texture_bytes'] / 1e6:.1f} MB; "
            f"{asset.meta['faces']} faces, {len(asset.regions)} material region(s), {len(asset.variants)} variant(s), "
            f"{len(asset.lights)} lights, {len(asset.cameras)} cameras) in {asset.meta['seconds']['total']:.1f} s")
        return summary

    @staticmethod
    def _asset(capture, config: RenderConfig, loaded: tuple, size: int, variants: bool, say):
        """The exported garment (`export.make_asset`) of the trained field (`loaded`: what
        `_load` returns) with its registered cameras and the capture's lights."""
        import os

        import torch
        from . import export as ex
        from ..radiance.data import LightTable
        model, extra, caster, cams_doc = loaded
        torch.set_num_threads(max(1, config.neural_threads if config.neural_threads > 0 else (os.cpu_count() or 1)))
        cameras = [dict(v, id=k) for k, v in cams_doc["cameras"].items() if v.get("registered", True)]
        lights = LightTable.from_capture(capture) if capture.lights else None
        return ex.make_asset(model, extra, caster, lights, cameras, size, variants, capture.manifest.name,
                             capture.manifest.length_unit, say)

    # -- `pipeline view` ----------------------------------------------------------------------------

    def build_viewer(self, capture, config: RenderConfig, upstream: dict, cache_root: Path, static: Path | None = None,
                     texture_size: str = "1k", lighting: Path | None = None, variants: bool = True,
                     say=print) -> Path:
        """The viewer's static site for this capture's trained field, built into `cache_root/KEY`
        (KEY: a hash of the upstream outputs, the options and the page's own files) and reused
        while that is complete; with `static`, copied there. Returns the site's folder."""
        from . import export as ex
        from . import viewer_site
        from .timeline import builtin_timeline, load_timeline
        try:
            size = ex.texture_size(texture_size)
        except ValueError as exc:
            raise UsageError(f"--texture-size {exc}") from None
        timeline = None
        if lighting is not None:
            timeline = load_timeline(lighting, capture)  # checked before anything heavy is loaded
        for name in ("nerf", "mesh"):
            view = upstream.get(name)
            if view is None or not view.available:
                raise UsageError(f"pipeline view needs the trained field: the {name} stage has no output "
                                 f"({getattr(view, 'reason', '') or 'never run'})")
        key = viewer_site.site_key(size, variants, upstream, lighting)
        folder = Path(cache_root) / key
        if (folder / "viewer.json").is_file():
            say(f"view: the site for these outputs is built ({folder})")
        else:
            loaded = self._load(capture, upstream, "cpu")
            asset = self._asset(capture, config, loaded, size, variants, say)
            if timeline is None and capture.lights:
                caster = loaded[2]
                timeline = builtin_timeline(capture, centre=(caster.bbox_min + caster.bbox_max) / 2)
            viewer_site.write_site(folder, asset, capture.manifest.name, timeline, staged=True)
            say(f"view: wrote the site to {folder} ({viewer_site.site_megabytes(folder):.1f} MB)")
        if static is None:
            return folder
        viewer_site.copy_site(folder, Path(static))
        return Path(static)

    def score_viewer(self, capture, config: RenderConfig, upstream: dict, site: Path, fps_size=(1280, 720),
                     say=print) -> dict:
        """Faithfulness of the viewer: the page's own WebGL renders (headless Chromium) of every
        test camera under every test pattern, the Python render of the same exported textures
        (`export.render_asset`) and the full field, each scored against the captured test shots
        over the garment mask as the render stage scores the student (sRGB, pooled MSE); with
        the student's figure from the render stage's output, and the page's frame rate at
        `fps_size`. Writes `site/faithfulness.json`."""
        from . import export as ex
        from .evaluation import score_site
        model, extra, caster, cams_doc = self._load(capture, upstream, "cpu")
        asset = ex.read_glb(Path(site) / "garment.glb")
        index = json.loads(upstream["ingest"].artifact("index").read_text())
        own = upstream.get("render")
        student_metrics = own.metrics if own is not None and own.available else None
        out = score_site(model, extra, caster, capture, cams_doc, index, upstream["ingest"].dir, site, asset,
                         student_metrics, fps_size, say)
        (Path(site) / "faithfulness.json").write_text(json.dumps(out, indent=1))
        return out
