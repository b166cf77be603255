"""Stage render: the distilled student, the real-time renderer's benchmark, and (through the
`pipeline render` command) timelines of moving cameras and animated stage lighting.

Run: (1) distil the student (`student.py`) from the nerf stage's field on the training cameras;
(2) render the test split (test cameras × test patterns, full resolution) with the full field
and with the student: PSNR of each against the capture's shots (sRGB, over the garment mask,
pooled MSE) and their gap; (3) benchmark both (`bench.py`) at every resolution, with a static
test camera and an orbit, over the built-in 10 s timeline (a spot circling the garment, lights
sweeping through colours) through the real-time path of `realtime.py`.

Artifacts: `student.pt`, `render_bench.json` (`bench`), `distill_log.json`, `evaluation.json`,
`builtin_timeline.yaml` (a timeline file `pipeline render --lighting` accepts).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

from pipeline.config import option, runtime_option
from pipeline.errors import StageInputError, UsageError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from ..ground_truth import ground_truth_files

if TYPE_CHECKING:
    from ..radiance.data import LightTable
    from .student import DistilData
    from .timeline import FrameLights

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


def _frame_of_pattern(capture, pattern: str) -> FrameLights:
    from .timeline import FrameLights
    from ..radiance.data import LightTable, pattern_lights, pattern_matrix
    ids = pattern_lights(capture, [pattern])
    return FrameLights(LightTable.from_capture(capture, ids), pattern_matrix(capture, [pattern], ids)[0])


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

    # -- the stage ---------------------------------------------------------------------------

    def run(self, ctx: StageContext) -> StageResult:
        from .camera_path import parse_size
        from .realtime import pick_device
        from .student import Student, StudentSpec, distil, save_student
        from .timeline import builtin_timeline
        import torch
        from ..radiance.data import LightTable, pattern_lights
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
        split = capture.manifest.split
        index = json.loads(ctx.upstream["ingest"].artifact("index").read_text())
        registered = [c for c, v in cams_doc["cameras"].items() if v.get("registered", True) and c in index["cameras"]]
        train_cams = [c for c in registered if c not in split.test_cameras]
        test_cams = [c for c in split.test_cameras if c in registered]
        if not train_cams:
            raise StageInputError("no registered training camera to distil the student on")
        shot_patterns = {s.pattern for s in capture.manifest.shots if capture.is_training_shot(s)}
        train_patterns = [p for p in capture.patterns if p in shot_patterns]
        light_ids = pattern_lights(capture, train_patterns) or list(capture.lights)
        lights = LightTable.from_capture(capture, light_ids)

        # 1. distillation
        t0 = time.perf_counter()
        data = self._distil_set(model, extra, caster, cams_doc, train_cams, lights, cfg.distill_scale, device)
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
        evaluation = self._evaluate(ctx, model, extra, caster, student, cams_doc, index, test_cams, device)
        (ctx.out_dir / "evaluation.json").write_text(json.dumps(evaluation, indent=1))
        if evaluation.get("full_psnr") is not None:
            ctx.say(f"test split: full {evaluation['full_psnr']:.2f} dB, student {evaluation['student_psnr']:.2f} dB "
                    f"(gap {evaluation['student_psnr_gap_db']:.2f} dB; student vs full {evaluation['student_vs_full_psnr']:.2f} dB)")

        # 3. benchmark
        centre = (caster.bbox_min + caster.bbox_max) / 2
        timeline = builtin_timeline(capture, cfg.bench_seconds, cfg.bench_fps, centre)
        (ctx.out_dir / "builtin_timeline.yaml").write_text(timeline.to_yaml())
        runs = self._benchmark(ctx, model, extra, caster, student, cams_doc, test_cams or registered, timeline, sizes,
                               device, centre)
        bench = {"runs": runs, "student_psnr": evaluation.get("student_psnr"), "full_psnr": evaluation.get("full_psnr"),
                 "student_psnr_gap_db": evaluation.get("student_psnr_gap_db"),
                 "distill_seconds": result["seconds"], "device": device, "threads": ctx.threads,
                 "timeline": {"seconds": cfg.bench_seconds, "fps": cfg.bench_fps, "lights": timeline.light_ids},
                 "notes": ("frame_ms: interval between consecutive frames being ready as 8-bit sRGB on the host; "
                           "latency_ms: start of a frame's geometry pass to its image; fps = frames / total time; "
                           f"peak_mem_mb: {runs[0]['memory_method'] if runs else ''}; the full model renders "
                           f"{cfg.full_frames} evenly spread frames of the timeline, the student every frame")}
        (ctx.out_dir / "render_bench.json").write_text(json.dumps(bench, indent=1))
        metrics = self._metrics(runs, sizes, evaluation, result["seconds"])
        artifacts = {"student": "student.pt", "bench": "render_bench.json", "distill_log": "distill_log.json",
                     "evaluation": "evaluation.json", "timeline": "builtin_timeline.yaml"}
        return StageResult(artifacts=artifacts, metrics=metrics)

    # ------------------------------------------------------------------------------------------

    @staticmethod
    def _distil_set(model, extra, caster, cams_doc, cams, lights: LightTable, scale, device, chunk=16384) -> DistilData:
        from .camera_path import scaled_camera
        from .student import DistilData
        import torch

        from ..raycast import camera_rays
        cols = {k: [] for k in ("origins", "dirs", "t_hit", "normals", "prim", "uv", "near", "far", "h", "acc", "depth",
                                "vis", "resp")}
        samples = extra["samples"] if extra.get("mesh_guided", True) else extra["uniform_samples"]
        lt = lights.torch(device)
        for cam_id in cams:
            cam = cams_doc["cameras"][cam_id]
            cam = scaled_camera(cam, max(8, round(cam["width"] * scale)), max(8, round(cam["height"] * scale)))
            o, d = camera_rays(cam)
            hits = caster.cast_hits(o[:1], d)
            pix = hits["pix"]
            if len(pix) == 0:
                continue
            d = d[pix]
            o = o[pix]
            points = o + hits["t"][:, None] * d
            vis = caster.visibility(points, hits["normal"], lights.pos, lights.is_point, extra["shadow_offset"])
            near, far = caster.near_far(o, d, extra["bbox_margin"])
            cam_cols = {"origins": o, "dirs": d, "t_hit": hits["t"], "normals": hits["normal"], "near": near, "far": far}
            for k, v in cam_cols.items():
                cols[k].append(torch.from_numpy(np.asarray(v, np.float32)))
            cols["prim"].append(torch.from_numpy(hits["prim"]))
            cols["uv"].append(torch.from_numpy(hits["uv"]))
            cols["vis"].append(torch.from_numpy(vis.astype(np.float16)))
            with torch.no_grad():
                for a in range(0, len(pix), chunk):
                    sl = slice(a, a + chunk)
                    rays = {k: cols[k][-1][sl].to(device) for k in ("origins", "dirs", "t_hit", "normals", "near", "far")}
                    march = model.march(rays, samples, extra["half_width"], False, extra.get("mesh_guided", True), None,
                                        1e-4)
                    march = {k: march[k] for k in ("acc", "h", "depth")}
                    surf = model.surface(rays, march)
                    resp = model.responses(rays, march, surf, lt, torch.from_numpy(vis[sl]).to(device))["total"]
                    cols["h"].append(march["h"].float().cpu())
                    cols["acc"].append(march["acc"].float().cpu())
                    cols["depth"].append(march["depth"].float().cpu())
                    cols["resp"].append(resp.to(torch.float16).cpu())
        if not cols["h"]:
            raise StageInputError("no training camera sees the mesh: nothing to distil the student on")
        cat = {k: torch.cat(v) for k, v in cols.items()}
        rays = {k: cat[k] for k in ("origins", "dirs", "t_hit", "normals", "prim", "uv", "near", "far")}
        return DistilData(rays=rays, h=cat["h"], acc=cat["acc"], depth=cat["depth"], vis=cat["vis"],
                          responses=cat["resp"])

    def _evaluate(self, ctx, model, extra, caster, student, cams_doc, index, test_cams, device) -> dict:
        import cv2
        from .camera_path import StaticCamera
        from .realtime import GeometryPass, NeuralPass
        from ..radiance.metrics import mse, psnr, to_display
        capture = ctx.capture
        test_patterns = set(capture.manifest.split.test_patterns)
        gt_dir = capture.manifest.ground_truth
        acc = {"full": [0.0, 0], "student": [0.0, 0], "vs": [0.0, 0]}
        views = []
        timing = {"full": 0.0, "student": 0.0, "images": 0}
        # the student as it renders while the camera moves: baked texels and texel shadows (one
        # pass for every camera: a texel's visibility does not depend on the camera)
        student_geo = GeometryPass(caster, extra["shadow_offset"], extra["bbox_margin"],
                                   not extra.get("mesh_guided", True), texture=student.texture, texel_hold_frames=0,
                                   mesh_normals=False)
        for cam_id in test_cams:
            entry = index["cameras"][cam_id]
            shots = [sh for sh in entry["shots"] if sh["pattern"] in test_patterns]
            if not shots:
                continue
            cam = cams_doc["cameras"][cam_id]
            arr = np.load(ctx.upstream["ingest"].dir / entry["array"], mmap_mode="r")
            rel = f"{gt_dir}/views/{cam_id}/mask.png" if gt_dir else None
            if rel and rel in ctx.declared_inputs:
                mask = cv2.imread(str(ctx.input_path(rel)), cv2.IMREAD_GRAYSCALE) > 127
            else:
                mask = cv2.imread(str(ctx.upstream["ingest"].dir / entry["mask"]), cv2.IMREAD_GRAYSCALE) > 127
            geo_pass = GeometryPass(caster, extra["shadow_offset"], extra["bbox_margin"], not extra.get("mesh_guided", True))
            path = StaticCamera(cam)
            passes = {"full": NeuralPass(model, extra, None, device, False, "full"),
                      "student": NeuralPass(model, extra, student, device, False, "student", caster=caster)}
            for sh in shots:
                frame = _frame_of_pattern(capture, sh["pattern"])
                geos = {"full": geo_pass.run(cam, path.pose_key(0), frame),
                        "student": student_geo.run(cam, path.pose_key(0), frame)}
                gt = np.asarray(arr[sh["index"]]).astype(np.float32) / 65535.0
                gt_d = to_display(gt)
                preds = {}
                for name, npass in passes.items():
                    t0 = time.perf_counter()
                    img, _ = npass.run(geos[name], frame)
                    timing[name] += time.perf_counter() - t0
                    preds[name] = to_display(img.float().cpu().numpy())
                    e = mse(preds[name], gt_d, mask)
                    acc[name][0] += e[0]
                    acc[name][1] += e[1]
                e = mse(preds["student"], preds["full"], mask)
                acc["vs"][0] += e[0]
                acc["vs"][1] += e[1]
                timing["images"] += 1
                views.append({"camera": cam_id, "pattern": sh["pattern"], "full_psnr": psnr(preds["full"], gt_d, mask),
                              "student_psnr": psnr(preds["student"], gt_d, mask),
                              "student_vs_full_psnr": psnr(preds["student"], preds["full"], mask)})
        out: dict = {"views": views, "notes": "sRGB-encoded renders vs the capture's test shots over the garment mask "
                                              "(ground-truth mask when the capture has one, else ingest's), pooled MSE "
                                              "over every test camera × test pattern; caches reused across patterns"}
        if acc["full"][1]:
            p = {k: -10 * np.log10(max(v[0] / v[1], 1e-12)) for k, v in acc.items()}
            out.update(full_psnr=float(p["full"]), student_psnr=float(p["student"]),
                       student_psnr_gap_db=float(p["full"] - p["student"]), student_vs_full_psnr=float(p["vs"]),
                       full_ms_per_image=1000 * timing["full"] / timing["images"],
                       student_ms_per_image=1000 * timing["student"] / timing["images"])
        else:
            ctx.skip_substep("test-split PSNR", "no test camera with a test-pattern shot")
        return out

    def _benchmark(self, ctx, model, extra, caster, student, cams_doc, cams, timeline, sizes, device, centre) -> list:
        from .bench import run_one
        from .camera_path import StaticCamera, make_camera_path, scaled_camera
        from .realtime import Renderer
        from .timeline import capture_intensities
        cfg: RenderConfig = ctx.config
        times = timeline.frame_times()
        n = len(times)
        full_idx = np.unique(np.linspace(0, n - 1, max(1, min(cfg.full_frames, n))).round().astype(int))
        intens = capture_intensities(ctx.capture)
        first = cams[0]

        def renderer(mode):
            return lambda: Renderer(model, extra, caster, intens, student, device, mode, cfg.mixed_precision, cfg.overlap,
                                    cfg.refine_rays, cfg.neural_threads)

        # warm-up (one-time library initialisation, not a frame cost): 2 frames per model, small
        warm = StaticCamera(scaled_camera(cams_doc["cameras"][first], 64, 48))
        for mode in ("student", "full"):
            renderer(mode)().render(warm, timeline, times[:2])
        runs = []
        for w, h in sizes:
            paths = {"static": StaticCamera(scaled_camera(cams_doc["cameras"][first], w, h)),
                     "orbit": make_camera_path("orbit", cams_doc, cams, centre, (w, h), timeline.duration)}
            for mode in ("student", "full"):
                for cam_name, path in paths.items():
                    sel = times if mode == "student" else times[full_idx]
                    r = run_one(renderer(mode), path, timeline, sel, device)
                    r = {"model": mode, "width": w, "height": h, "device": device, "camera": cam_name, **r}
                    runs.append(r)
                    ctx.say(f"{mode} {w}x{h} {cam_name}: {r['fps']:.1f} FPS over {r['frames']} frames, latency p50 "
                            f"{r['latency_ms_p50']:.1f} ms / p95 {r['latency_ms_p95']:.1f} ms, peak +{r['peak_mem_mb']:.0f} MB "
                            f"(geometry {r['geometry_ms_mean']:.1f} ms, neural {r['neural_ms_mean']:.1f} ms per frame)")
        return runs

    @staticmethod
    def _metrics(runs, sizes, evaluation, distill_s) -> dict:
        m: dict = {"render.distill_seconds": distill_s, "render.student_psnr_gap_db": evaluation.get("student_psnr_gap_db"),
                   "render.student_psnr": evaluation.get("student_psnr"), "render.full_psnr": evaluation.get("full_psnr")}
        for r in runs:
            base = f"render.{r['model']}_{r['width']}x{r['height']}" + ("" if r["camera"] == "orbit" else "_static")
            for k in ("fps", "latency_ms_p50", "latency_ms_p95", "peak_mem_mb"):
                m[f"{base}_{k}"] = r[k]
        head = next((r for r in runs if r["model"] == "student" and r["camera"] == "orbit"
                     and (r["width"], r["height"]) == sizes[0]), None)
        if head is not None:
            for k in ("fps", "latency_ms_p50", "latency_ms_p95", "peak_mem_mb"):
                m[f"render.{k}"] = head[k]
        return m

    # -- `pipeline render` --------------------------------------------------------------------

    def render_timeline(self, capture, config: RenderConfig, upstream: dict, camera: str, lighting: Path, out: Path,
                        size: str | None = None, fps: float | None = None, duration: float | None = None,
                        mode: str = "full", linear: bool = False, say=print) -> dict:
        """Render a lighting timeline along a camera path into a video or numbered frames, and
        a frame-time log; `upstream` maps stage names (sfm, mesh, nerf, and render for the
        student) to their cached outputs. Returns a summary."""
        from .camera_path import make_camera_path, parse_size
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
        log = {"camera": camera, "lighting": str(lighting), "model": mode, "device": device, "fps_target": fps,
               "width": path.at(0)["width"], "height": path.at(0)["height"],
               "output": str(writer.target), "output_kind": writer.kind,
               **{k: summary[k] for k in ("frames", "fps", "latency_ms_p50", "latency_ms_p95", "frame_ms_p50", "frame_ms_p95")},
               "frames_log": [{"frame": r.index, "time": r.time, "frame_ms": round(r.frame_ms, 3),
                               "latency_ms": round(r.latency_ms, 3), "geometry_ms": round(r.geometry_ms, 3),
                               "neural_ms": round(r.neural_ms, 3), "refined": r.refined} for r in records]}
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
        import os

        import torch
        from . import export as ex
        from ..radiance.data import LightTable
        if fmt not in ("glb", "obj"):
            raise UsageError(f"--format {fmt}: one of glb, obj")
        try:
            size = ex.texture_size(texture_size)
        except ValueError as exc:
            raise UsageError(f"--texture-size {exc}") from None
        model, extra, caster, cams_doc = self._load(capture, upstream, "cpu")
        torch.set_num_threads(max(1, config.neural_threads if config.neural_threads > 0 else (os.cpu_count() or 1)))
        cameras = [dict(v, id=k) for k, v in cams_doc["cameras"].items() if v.get("registered", True)]
        lights = LightTable.from_capture(capture) if capture.lights else None
        asset = ex.make_asset(model, extra, caster, lights, cameras, size, variants, capture.manifest.name,
                              capture.manifest.length_unit, say)
        if fmt == "obj":
            asset.lights, asset.cameras, asset.variants = [], [], []
        written = ex.write_glb(out, asset) if fmt == "glb" else ex.write_obj(out, asset)
        summary = {**written, "format": fmt, **asset.meta, "lights": len(asset.lights), "cameras": len(asset.cameras)}
        Path(str(out) + ".export.json").write_text(json.dumps(summary, indent=1))
        say(f"wrote {out} ({written['bytes'] / 1e6:.1f} MB, textures {written['texture_bytes'] / 1e6:.1f} MB; "
            f"{asset.meta['faces']} faces, {len(asset.regions)} material region(s), {len(asset.variants)} variant(s), "
            f"{len(asset.lights)} lights, {len(asset.cameras)} cameras) in {asset.meta['seconds']['total']:.1f} s")
        return summary


    # -- `pipeline view` ----------------------------------------------------------------------------

    def build_viewer(self, capture, config: RenderConfig, upstream: dict, cache_root: Path, static: Path | None = None,
                     texture_size: str = "1k", lighting: Path | None = None, variants: bool = True,
                     say=print) -> Path:
        """The viewer's static site for this capture's trained field: built into `static`, or
        into `cache_root/KEY` (KEY: a hash of the upstream outputs, the options and the page's
        own files) and reused while that is complete. Returns the site's folder."""
        import hashlib
        import os
        import shutil

        import torch
        from . import export as ex
        from . import viewer_site
        from .timeline import builtin_timeline, load_timeline
        from ..radiance.data import LightTable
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
        h = hashlib.sha256()
        parts = {"format": 1, "size": size, "variants": bool(variants),
                 "upstream": {k: str(v.dir) for k, v in sorted(upstream.items()) if v.available},
                 "lighting": hashlib.sha256(Path(lighting).read_bytes()).hexdigest() if lighting else None}
        h.update(json.dumps(parts, sort_keys=True).encode())
        page = viewer_site.page_dir()
        for name in viewer_site.PAGE_FILES:
            h.update((page / name).read_bytes())
        key = h.hexdigest()[:16]
        folder = Path(static) if static is not None else Path(cache_root) / key
        done = folder / "viewer.json"
        if static is None and done.is_file():
            say(f"view: the site for these outputs is built ({folder})")
            return folder
        model, extra, caster, cams_doc = self._load(capture, upstream, "cpu")
        torch.set_num_threads(max(1, config.neural_threads if config.neural_threads > 0 else (os.cpu_count() or 1)))
        if timeline is None and capture.lights:
            timeline = builtin_timeline(capture, centre=(caster.bbox_min + caster.bbox_max) / 2)
        cameras = [dict(v, id=k) for k, v in cams_doc["cameras"].items() if v.get("registered", True)]
        lights = LightTable.from_capture(capture) if capture.lights else None
        asset = ex.make_asset(model, extra, caster, lights, cameras, size, variants, capture.manifest.name,
                              capture.manifest.length_unit, say)
        target = folder if static is not None else folder.with_name(folder.name + ".tmp")
        if static is None:
            shutil.rmtree(target, ignore_errors=True)
        viewer_site.build_site(target, asset, capture.manifest.name, timeline)
        if static is None:
            shutil.rmtree(folder, ignore_errors=True)
            target.rename(folder)
        say(f"view: wrote the site to {folder} ({sum(p.stat().st_size for p in folder.rglob('*') if p.is_file()) / 1e6:.1f} MB)")
        return folder


    def score_viewer(self, capture, config: RenderConfig, upstream: dict, site: Path, fps_size=(1280, 720),
                     say=print) -> dict:
        """Faithfulness of the viewer: the page's own WebGL renders (headless Chromium) of every
        test camera under every test pattern, the Python render of the same exported textures
        (`export.render_asset`) and the full field, each scored against the captured test shots
        over the garment mask as the render stage scores the student (sRGB, pooled MSE); with
        the student's figure from the render stage's output, and the page's frame rate at
        `fps_size`. Writes `site/faithfulness.json`."""
        import cv2

        from . import export as ex
        from .browser import BrowserPage
        from ..radiance.data import LightTable, pattern_matrix
        from ..radiance.metrics import mse, psnr, ssim, to_display
        from ..radiance.train import TrainSettings, render_view
        model, extra, caster, cams_doc = self._load(capture, upstream, "cpu")
        asset = ex.read_glb(Path(site) / "garment.glb")
        ids = [light["id"] for light in asset.lights]
        table = LightTable.from_capture(capture, ids)
        index = json.loads(upstream["ingest"].artifact("index").read_text())
        settings = TrainSettings(samples=extra["samples"], mesh_guided=extra["mesh_guided"],
                                 uniform_samples=extra["uniform_samples"])
        test_patterns = set(capture.manifest.split.test_patterns)
        gt_dir = capture.manifest.ground_truth
        acc = {k: [0.0, 0] for k in ("page", "asset", "full", "page_vs_asset")}
        views = []
        with BrowserPage(site, 64, 64) as page:
            for cam_id in capture.manifest.split.test_cameras:
                entry = index["cameras"].get(cam_id)
                cam = cams_doc["cameras"].get(cam_id)
                if entry is None or cam is None or not cam.get("registered", True):
                    continue
                arr = np.load(upstream["ingest"].dir / entry["array"], mmap_mode="r")
                gt_mask = capture.root / gt_dir / "views" / cam_id / "mask.png" if gt_dir else None
                mask_path = gt_mask if gt_mask is not None and gt_mask.is_file() else upstream["ingest"].dir / entry["mask"]
                mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127
                for sh in entry["shots"]:
                    if sh["pattern"] not in test_patterns:
                        continue
                    W = pattern_matrix(capture, [sh["pattern"]], ids)[0]
                    gt = to_display(np.asarray(arr[sh["index"]]).astype(np.float32) / 65535.0)
                    full = to_display(render_view(model, cam, caster, table, W[None], settings, extra["half_width"],
                                                  extra["shadow_offset"], extra["bbox_margin"])[0])
                    ref = to_display(ex.render_asset(asset, cam, W, extra["shadow_offset"]))
                    weights = {lid: W[k].tolist() for k, lid in enumerate(ids) if W[k].max() > 0}
                    img = to_display(page.render(cam_id, weights, cam["width"], cam["height"]))
                    for key, a, b in (("page", img, gt), ("asset", ref, gt), ("full", full, gt), ("page_vs_asset", img, ref)):
                        e = mse(a, b, mask)
                        acc[key][0] += e[0]
                        acc[key][1] += e[1]
                    views.append({"camera": cam_id, "pattern": sh["pattern"], "page_psnr": psnr(img, gt, mask),
                                  "page_ssim": ssim(img, gt, mask), "asset_psnr": psnr(ref, gt, mask),
                                  "full_psnr": psnr(full, gt, mask)})
                    say(f"view: {cam_id} {sh['pattern']}: page {views[-1]['page_psnr']:.2f} dB, textures "
                        f"{views[-1]['asset_psnr']:.2f} dB, full field {views[-1]['full_psnr']:.2f} dB")
            page.resize(*fps_size)
            page.call("window.viewer.setCamera('orbit'); window.viewer.setTime(0)")
            fps = page.frame_rate(5.0)
            errors = page.errors
        out = {"views": views, "fps": fps, "fps_size": list(fps_size), "console_errors": errors,
               "notes": "sRGB renders against the capture's test shots over the garment mask (ground truth's where "
                        "the capture has it, else ingest's), pooled MSE over every test camera × test pattern; "
                        "page: the viewer's three.js renderer in headless Chromium (software WebGL here)"}
        if acc["page"][1]:
            out.update({f"{k}_psnr": float(-10 * np.log10(max(v[0] / v[1], 1e-12))) for k, v in acc.items()})
            own = upstream.get("render")
            if own is not None and own.available:
                out["student_psnr"] = own.metrics.get("render.student_psnr")
                if out["student_psnr"] is not None:
                    out["page_gap_to_student_db"] = float(out["student_psnr"] - out["page_psnr"])
        (Path(site) / "faithfulness.json").write_text(json.dumps(out, indent=1))
        return out


class FrameWriter:
    """OUT.mp4 → an MPEG-4 video (OpenCV 'mp4v'), falling back to numbered PNG frames in a folder
    named OUT (without .mp4) if the codec cannot be opened; any other OUT → a folder of frames
    `frame_00000.png` (8-bit sRGB, or 16-bit linear with `linear`). The frame-time log is
    `frame_times.json` in the folder, or OUT with `.frame_times.json` for a video."""

    def __init__(self, out: Path, fps: float, linear: bool, say=print):
        self.out, self.fps, self.linear, self.say = out, fps, linear, say
        self.video = None
        self.kind = "frames"
        if out.suffix.lower() == ".mp4" and not linear:
            out.parent.mkdir(parents=True, exist_ok=True)
            self.target = out
            self.log_path = out.with_suffix(".frame_times.json")
            self.kind = "mp4"
        else:
            self.target = out.with_suffix("") if out.suffix.lower() == ".mp4" else out
            self.target.mkdir(parents=True, exist_ok=True)
            self.log_path = self.target / "frame_times.json"
            if out.suffix.lower() == ".mp4":
                say("--linear writes 16-bit PNG frames (a video is 8-bit): writing frames to " + str(self.target))

    def write(self, index: int, image) -> None:
        import cv2
        import torch
        if self.kind == "mp4" and self.video is None:
            h, w = image.shape[:2]
            self.video = cv2.VideoWriter(str(self.target), cv2.VideoWriter_fourcc(*"mp4v"), float(self.fps), (w, h))
            if not self.video.isOpened():
                self.video = None
                self.kind = "frames"
                folder = self.target.with_suffix("")
                folder.mkdir(parents=True, exist_ok=True)
                self.say(f"OpenCV cannot write mp4 here (codec 'mp4v' unavailable): writing PNG frames to {folder}")
                self.target, self.log_path = folder, folder / "frame_times.json"
        if self.kind == "mp4":
            self.video.write(np.ascontiguousarray(image[..., ::-1]))
            return
        if self.linear:
            arr = image.float().clamp(0, 1).cpu().numpy() if torch.is_tensor(image) else image
            data = np.round(arr * 65535.0).astype(np.uint16)[..., ::-1]
        else:
            data = np.ascontiguousarray(image[..., ::-1])
        cv2.imwrite(str(self.target / f"frame_{index:05d}.png"), data)

    def close(self) -> None:
        if self.video is not None:
            self.video.release()
            self.video = None
