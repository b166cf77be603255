"""Stage evaluate: the figures and per-view numbers of the report, from every upstream stage's
artifacts, and the targets each metric is judged against.

It reads what the stages wrote (and the capture's ground truth where there is one), never
re-running their work except one thing: the image grid re-renders a few test views with the
trained field (`stages.radiance`, a library). Per section (`stages.evaluation.sections`):
calibration reprojection per camera and per board photo, focal error per camera; SfM
reprojection and pose error per camera; the mesh's distance heat-map (ray cast with open3d);
normal angular-error maps per view and per material, and the fused normals' agreement with the
mesh's; PSNR/SSIM per test view × light, the dynamic-lighting PSNR over time, ground truth |
render | error; the render benchmark's frame-time timeline and latency distribution; each stage's
time and memory. Figures that need ground truth are listed as unavailable, with the reason, on a
capture without it.

Outputs: `figures/*.png`, `sections.json` (what the report shows, in order) and `evaluation.json`
(the numbers behind the figures). The targets are runtime settings (not in the cache key):
`pipeline report --set evaluate.nerf_psnr_min=28` re-judges without re-running anything.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from pipeline.config import option, runtime_option
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .ground_truth import NORMAL_FILES, REFERENCE_FILE, ground_truth_files

OPTIONAL_UPSTREAM = ("render",)
"""Stages read when present; `upstream` names only the installed ones."""


@dataclass(frozen=True)
class EvaluateConfig:
    mesh_views: int = option(4)
    """Heat-map views"""
    mesh_image_size: int = option(320)
    """Heat-map size, px"""
    mesh_heatmap_max_rel: float = option(0.01)
    """Scale x diagonal"""
    normal_views: int = option(4)
    """Normal-map views"""
    render_test_views: bool = option(True)
    """Re-render test views"""
    grid_images: int = option(6)
    """Grid rows"""
    calibrate_reproj_rms_px_max: float = runtime_option(0.3)
    """Max RMS, px"""
    calibrate_focal_rel_err_max: float = runtime_option(0.002)
    """Max focal error"""
    sfm_all_registered: bool = runtime_option(True)
    """All cameras registered"""
    sfm_rot_err_deg_median_max: float = runtime_option(0.1)
    """Max rotation error, deg"""
    sfm_center_err_rel_median_max: float = runtime_option(0.002)
    """Max centre error"""
    mesh_chamfer_rel_max: float = runtime_option(0.005)
    """Max Chamfer"""
    mesh_fscore_min: float = runtime_option(0.9)
    """Min F-score"""
    normals_mae_deg_max: float = runtime_option(6.0)
    """Max normal error, deg"""
    normals_material_mae_deg_max: float = runtime_option(3.0)
    """Max per-material error"""
    normals_target_materials: tuple[str, ...] = runtime_option(("cotton", "denim"))
    """Materials held to it"""
    nerf_psnr_min: float = runtime_option(30.0)
    """Min PSNR, dB"""
    nerf_ssim_min: float = runtime_option(0.95)
    """Min SSIM"""
    nerf_relight_psnr_min: float = runtime_option(28.0)
    """Min relight PSNR, dB"""
    render_fps_min: float = runtime_option(24.0)
    """Min FPS"""
    render_student_psnr_gap_db_max: float = runtime_option(1.5)
    """Max student gap, dB"""
    targets_as_reference: bool = runtime_option(False)
    """Targets shown, not judged"""


def metric_targets(cfg: EvaluateConfig) -> list[dict]:
    """The targets as `{"metric", "op", "value", "source"}` rows (op: '<=' or '>=' or '=='), for
    `pipeline report`; `value` may name another metric (`{"metric": ...}`)."""
    rows = [
        ("calibrate.reproj_rms_px", "<=", cfg.calibrate_reproj_rms_px_max, "calibrate_reproj_rms_px_max"),
        ("calibrate.focal_rel_err", "<=", cfg.calibrate_focal_rel_err_max, "calibrate_focal_rel_err_max"),
        ("sfm.rot_err_deg_median", "<=", cfg.sfm_rot_err_deg_median_max, "sfm_rot_err_deg_median_max"),
        ("sfm.center_err_rel_median", "<=", cfg.sfm_center_err_rel_median_max, "sfm_center_err_rel_median_max"),
        ("mesh.chamfer_rel", "<=", cfg.mesh_chamfer_rel_max, "mesh_chamfer_rel_max"),
        ("mesh.fscore", ">=", cfg.mesh_fscore_min, "mesh_fscore_min"),
        ("normals.mae_deg", "<=", cfg.normals_mae_deg_max, "normals_mae_deg_max"),
        *((f"normals.fused.{m}.mae_deg", "<=", cfg.normals_material_mae_deg_max, "normals_material_mae_deg_max")
          for m in cfg.normals_target_materials),
        ("nerf.psnr", ">=", cfg.nerf_psnr_min, "nerf_psnr_min"),
        ("nerf.ssim", ">=", cfg.nerf_ssim_min, "nerf_ssim_min"),
        ("nerf.relight_psnr", ">=", cfg.nerf_relight_psnr_min, "nerf_relight_psnr_min"),
        ("render.fps", ">=", cfg.render_fps_min, "render_fps_min"),
        ("render.student_psnr_gap_db", "<=", cfg.render_student_psnr_gap_db_max, "render_student_psnr_gap_db_max"),
    ]
    out = [{"metric": m, "op": op, "value": v, "source": f"evaluate.{s}"} for m, op, v, s in rows]
    if cfg.sfm_all_registered:
        out.insert(2, {"metric": "sfm.registered", "op": "==", "value": {"metric": "sfm.images"},
                       "source": "evaluate.sfm_all_registered"})
    if cfg.targets_as_reference:  # the targets are set for `small` with the default preset
        out = [{**row, "reference": True} for row in out]
    return out


def _installed_upstream() -> tuple[str, ...]:
    from importlib import metadata

    names = {e.name for e in metadata.entry_points(group="pipeline.stages")}
    return ("ingest", "calibrate", "sfm", "mesh", "normals", "nerf") + tuple(n for n in OPTIONAL_UPSTREAM if n in names)


class Evaluate(Stage):
    name = "evaluate"
    version = "2"
    upstream = _installed_upstream()
    config_class = EvaluateConfig

    @property
    def optional_upstream(self) -> tuple[str, ...]:
        """Every upstream stage: the report shows what there is and says what is missing."""
        return self.upstream

    def metric_targets(self, cfg: EvaluateConfig) -> list[dict]:
        return metric_targets(cfg)

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = ground_truth_files(capture, ("cameras.json", "scene.json", "mesh.ply", REFERENCE_FILE),
                                   (*NORMAL_FILES, "mask.png", "material.png"))
        part = {"lights": [light.model_dump(mode="json") for light in m.lights],
                "patterns": [p.model_dump(mode="json") for p in m.patterns],
                "split": m.split.model_dump(mode="json"),
                "cameras": [c.model_dump(mode="json") for c in m.cameras]}
        return StageInputs(files=tuple(files), manifest=part)

    def run(self, ctx: StageContext) -> StageResult:
        from .evaluation import sections as S

        ev = S.Evaluation(ctx, ctx.out_dir)
        if not ev.gt.available:
            ctx.skip_substep("ground-truth figures", S.NO_GT + ": only self-consistency figures (reprojection, "
                                                             "photometric residuals, estimator agreement)")
        out = []
        builders = [S.calibrate_section, S.sfm_section, S.mesh_section, S.normals_section, S.nerf_section]
        if "render" in self.upstream:
            builders.append(S.render_section)
        builders.append(S.cost_section)
        for build in builders:
            section = build(ev)
            if section.status == "skipped":
                ctx.skip_substep(f"{section.title} figures", section.reason)
            for item in section.unavailable:
                ctx.skip_substep(f"{section.title}: {item['title']}", item["reason"])
            ctx.say(f"{section.title}: {len(section.figures)} figures")
            out.append(section.to_json())
        if "render" not in self.upstream:
            out.insert(-1, S.Section("render", "Real-time rendering", "skipped",
                                     "the render stage is not installed").to_json())
        (ctx.out_dir / "sections.json").write_text(json.dumps({"ground_truth": ev.gt.available, "sections": out},
                                                              indent=1, default=float))
        (ctx.out_dir / "evaluation.json").write_text(json.dumps(ev.numbers, indent=1, default=float))
        figures = sum(len(s["figures"]) for s in out)
        return StageResult(artifacts={"sections": "sections.json", "numbers": "evaluation.json",
                                      "figures": "figures"},
                           metrics={"evaluate.figures": figures})
