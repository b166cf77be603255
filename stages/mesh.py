"""Stage mesh: dense geometry by multi-view stereo on the CPU (torch, CUDA when present),
TSDF fusion (open3d) and clean-up (pymeshlab).

Per registered camera: the shots of the best-lit lighting pattern(s) shared by every camera
are undistorted (OpenCV) and resized to `depth_scale`; a visual hull carved from the masks (a
voxel outside the masks of up to `hull_reject_rel` of the views stays, or in holes the masks
enclose that do not look like the stage, of up to `hull_hole_reject_rel`) bounds each pixel's depth
search; a sweep of `num_depths` hypotheses behind the hull's front
surface is scored by ZNCC against `num_sources` neighbouring views; depths that neighbouring
depth maps confirm are fused into a TSDF whose zero surface is meshed. Only observed voxels are
meshed, so the thin two-sided cloth stays an open sheet (no Poisson closing into a blob).
Without garment masks (ingest found a lit background) the sparse points' box, grown by a tenth,
stands in for the hull: each ray searches all its depth inside the box, and there is no hull fill.
A second sweep at `refine_scale` (full resolution by default) searches a narrow range around
that first mesh, and what it confirms is fused again at a finer voxel, the first mesh standing
in where the second leaves pixels unseen (with `refine_hole_fill`, also where it lets a ray
through a hole in a side wall to the inside of the far wall, beyond the search window); where the
result still leaves garment pixels unseen, the hull's walls stand in (behind a cap, for dark
pixels, the hull's far wall: the inside of a collar seen from above).

Outputs: `mesh.ply` (cleaned, decimated to `target_faces`, in the sfm frame: metric when sfm
used the manifest's stage frame), `mesh_preview.ply` (`preview_faces`), `depth/CAM.npy`
(float32 camera-z depth in sfm units at every pixel of the original, distorted image; 0 =
invalid; the refined depths when the refinement ran) and `mesh.json` (frame, units, sizes, what
the refinement kept and what the fills added). With ground truth: `mesh.chamfer_rel`,
`mesh.fscore` (at 1 % of the ground-truth bounding-box diagonal), precision and recall, after a
Sim3 that maps the sfm camera centres onto the true ones.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.config import option, runtime_option
from pipeline.errors import StageFailed, StageInputError
from pipeline.stage import Stage, StageContext, StageInputs, StageResult

from .ground_truth import align_to_ground_truth, ground_truth_files


@dataclass(frozen=True)
class MeshConfig:
    depth_scale: float = option(0.35)
    """Depth-map size x image"""
    num_depths: int = option(32)
    """Depths; more: finer, slower"""
    depth_range_rel: float = option(0.12)
    """Depth behind hull x diagonal"""
    num_sources: int = option(4)
    """Views matched per view"""
    top_k: int = option(2)
    """Best sources averaged"""
    window: int = option(7)
    """ZNCC window, px (odd)"""
    match_median: bool = option(True)
    """Match median over lights"""
    patterns: int = option(0)
    """Extra one-light channels"""
    dark_rel: float = option(0.13)
    """Skip darker x garment median"""
    hull_fill: bool = option(True)
    """Hull walls fill unseen parts"""
    refine_scale: float = option(1.0)
    """Refine sweep x image; 0 off"""
    refine_ahead_rel: float = option(0.0081)
    """Depth ahead x diagonal"""
    refine_behind_rel: float = option(0.0135)
    """Depth behind x diagonal"""
    refine_hole_fill: bool = option(True)
    """Fill holes in the front"""
    refine_smooth_px: float = option(5.0)
    """Prior smoothing, px; 0 off"""
    refine_smooth_depth_rel: float = option(0.015)
    """Prior smoothing edge x diag"""
    refine_depths: int = option(49)
    """Refine: depths"""
    refine_window: int = option(11)
    """ZNCC window, px"""
    refine_max_cost: float = option(0.9)
    """Max cost (0..2)"""
    refine_min_consistent: int = option(2)
    """Agreeing maps"""
    refine_consistency_px: float = option(1.7)
    """Agreement, px"""
    refine_voxel_rel: float = option(0.003)
    """TSDF voxel x diagonal"""
    max_cost: float = option(0.6)
    """Max cost (0..2)"""
    min_consistent: int = option(2)
    """Agreeing maps needed"""
    consistency_px: float = option(1.0)
    """Agreement, px"""
    consistency_depth_rel: float = option(0.005)
    """Agreement, rel. depth"""
    hull_resolution: int = option(160)
    """Hull voxels, long side"""
    hull_reject_rel: float = option(0.05)
    """Kept if carved by ≤ x views"""
    hull_hole_reject_rel: float = option(0.25)
    """Kept if in a mask's holes in ≤ x views"""
    mask_dilate_px: int = option(3)
    """Mask dilation, px"""
    voxel_rel: float = option(0.005)
    """TSDF voxel x diagonal"""
    trunc_voxels: float = option(4.0)
    """TSDF truncation, voxels"""
    min_component_rel: float = option(0.05)
    """Drop parts under x mesh"""
    max_hole_rel: float = option(0.3)
    """Close holes up to x diagonal"""
    target_faces: int = option(50_000)
    """Faces kept; 0: all"""
    preview_faces: int = option(20_000)
    """Preview faces"""
    eval_points: int = option(100_000)
    """Points for Chamfer, F-score"""
    eval_seed: int = option(0)
    """Sampling seed"""
    device: Literal["auto", "cpu", "cuda"] = runtime_option("auto")
    """auto: CUDA if any"""


class Mesh(Stage):
    name = "mesh"
    version = "12"
    upstream = ("ingest", "sfm")
    config_class = MeshConfig

    def skip_reason(self, capture, config):
        cams = {s.camera for s in capture.manifest.shots}
        if len(cams) < 2:
            return f"one camera ({', '.join(sorted(cams))}): a mesh needs two or more views"
        return None

    def inputs(self, capture, config) -> StageInputs:
        m = capture.manifest
        files = ground_truth_files(capture, ("cameras.json", "scene.json", "mesh.ply"))
        return StageInputs(files=tuple(files), manifest={"ground_truth": m.ground_truth,
                                                          "test_patterns": sorted(m.split.test_patterns),
                                                          "region": m.region.model_dump(mode="json") if m.region
                                                          else None})

    def run(self, ctx: StageContext) -> StageResult:
        import open3d as o3d
        import torch

        from . import meshing, mvs

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

        cfg: MeshConfig = ctx.config
        self._check_config(cfg)
        torch.set_num_threads(max(1, ctx.threads))
        device = mvs.default_device(cfg.device)
        ingest, sfm = ctx.upstream["ingest"], ctx.upstream["sfm"]
        index = json.loads(ingest.artifact("index").read_text())
        cams_doc = json.loads(sfm.artifact("cameras").read_text())
        cameras = cams_doc["cameras"]
        ids = [k for k, c in cameras.items() if c.get("registered") and k in index["cameras"]]
        if len(ids) < 2:
            raise StageInputError(f"mesh needs at least 2 registered cameras with shots; sfm registered "
                                  f"{len(ids)} ({', '.join(ids) or 'none'}); add overlapping views or give poses")
        t_start = time.perf_counter()
        held_out = set(ctx.capture.manifest.split.test_patterns)
        patterns = self._patterns(index, ids, held_out)
        channels = (["median"] if cfg.match_median else []) + patterns[:cfg.patterns]
        ctx.say(f"{len(ids)} views, matching on {', '.join(channels)}, device {device.type}")
        views, colours, originals = meshing.load_views(ingest.dir, index, cameras, ids, patterns, cfg,
                                                       progress=ctx.progress)

        unmasked = [c for c in ids if index["cameras"][c].get("mask_source", "").startswith("full frame")]
        if unmasked:
            # No garment masks (a lit background): the search is bounded by the sparse points' box
            # instead of a visual hull, and each ray searches all of its depth inside that box.
            region = ctx.capture.manifest.region
            in_stage = cams_doc.get("frame", {}).get("kind") == "stage"
            if region is not None and not in_stage:
                ctx.skip_substep("the manifest's region", "it is given in the stage frame, and sfm's poses are in "
                                 "a normalised frame (give board stage poses or extrinsics)")
            use_region = region is not None and in_stage
            hull = meshing.region_hull(cfg, (region.lo, region.hi) if use_region else None,
                                       None if use_region else meshing.sparse_points(sfm.artifact("model")))
            what = "the manifest's region" if use_region else "the sparse points' box"
            ctx.say(f"no garment masks for {len(unmasked)} of {len(ids)} cameras (lit background): depths searched "
                    f"inside {what} ({' x '.join(f'{x:.3g}' for x in hull.hi - hull.lo)}) instead of a visual hull")
        else:
            hull = meshing.carve_hull(views, cfg, device, self._sparse_points(ctx, sfm))
        lo, hi = hull.occupied_bounds()
        diag = float(np.linalg.norm(hi - lo))
        centre = 0.5 * (lo + hi)
        search = cfg.depth_range_rel * diag if not unmasked else np.inf
        if not unmasked:
            ctx.say(f"visual hull: {int(hull.occupancy.sum())} voxels of {hull.voxel:.4g}, diagonal {diag:.4g}")

        neighbours = [mvs.select_sources(views, i, cfg.num_sources, target=centre) for i in range(len(views))]
        t0 = time.perf_counter()
        raw, hull_fronts = meshing.hull_sweep(views, hull, neighbours, search, cfg, device, progress=ctx.progress)
        t_sweep = time.perf_counter() - t0
        filtered = mvs.consistency_filter(views, raw, neighbours, max_px=cfg.consistency_px,
                                          max_depth_rel=cfg.consistency_depth_rel, min_views=cfg.min_consistent,
                                          device=device)
        masked = sum(int(v.mask.sum()) for v in views)
        kept = sum(int((d > 0).sum()) for d in filtered)
        raw_n = sum(int((d > 0).sum()) for d in raw)
        ctx.say(f"depth: {raw_n / max(masked, 1):.1%} of garment pixels matched, {kept / max(masked, 1):.1%} "
                f"kept by the consistency filter ({t_sweep:.1f} s sweep)")
        if kept == 0:
            raise StageInputError("mesh: no depth survived matching and the consistency filter; the views "
                                  "share too little texture or the poses are wrong (check sfm's reprojection error)")

        voxel = cfg.voxel_rel * diag
        t0 = time.perf_counter()

        def fuse_and_clean(depths):
            return meshing.fuse_and_clean(views, depths, colours, cfg, cfg.voxel_rel, diag)

        V, Fc, C, n_fused = fuse_and_clean(filtered)
        if len(Fc) == 0:
            raise StageInputError("mesh: the fused surface is empty; too few consistent depths")
        if unmasked:
            ctx.skip_substep("hull fill", "without garment masks the box's walls are not a surface")
        elif cfg.hull_fill:
            fills = meshing.hull_fill(views, hull_fronts, V, Fc)
            n_fill = sum(int((f > 0).sum()) for f in fills)
            if n_fill:
                ctx.say(f"hull fill: {n_fill / max(masked, 1):.1%} of garment pixels saw no fused surface; "
                        "the hull's side walls stand in there")
                V, Fc, C, n_fused = fuse_and_clean([np.where(f > 0, f, d).astype(np.float32)
                                                    for f, d in zip(fills, filtered)])
            else:
                ctx.skip_substep("hull fill", "every garment pixel of every view sees the fused surface")
        else:
            ctx.skip_substep("hull fill", "mesh.hull_fill is off")
        depth_views, depth_maps = views, filtered
        refinement: dict = {"scale": cfg.refine_scale, "applied": False}
        if cfg.refine_scale > 0:
            refined = meshing.refine_mesh(ingest.dir, index, cameras, ids, patterns, cfg, V, Fc, diag, centre, device,
                                          say=ctx.say, progress=ctx.progress,
                                          hull=None if unmasked or not cfg.hull_fill else hull)
            if refined is not None:
                V, Fc, C, n_fused, depth_views, depth_maps, stats = refined
                refinement.update(applied=True, **stats)
        else:
            ctx.skip_substep("refinement sweep", "mesh.refine_scale is 0")
        Vp, Fp, Cp = mvs.decimate(V, Fc, cfg.preview_faces, C)
        final_voxel = cfg.refine_voxel_rel * diag if refinement["applied"] else voxel
        ctx.say(f"TSDF voxel {final_voxel:.4g}: {n_fused} faces fused, {len(Fc)} after clean-up, preview {len(Fp)} "
                f"({time.perf_counter() - t0:.1f} s with fills{' and refinement' if refinement['applied'] else ''})")
        meshing.write_ply(ctx.out_dir / "mesh.ply", V, Fc, C)
        meshing.write_ply(ctx.out_dir / "mesh_preview.ply", Vp, Fp, Cp)

        depth_dir = ctx.out_dir / "depth"
        depth_dir.mkdir()
        for cam_id, v, d, orig in zip(ids, depth_views, depth_maps, originals):
            np.save(depth_dir / f"{cam_id}.npy", meshing.to_original_grid(d, v, orig))
        frame = cams_doc.get("frame", {})
        metric = bool(frame.get("metric", False))
        info = {"frame": frame.get("description", "sfm frame"), "metric": metric,
                "units": "metres" if metric else "sfm units (not metric: see sfm cameras.json frame)",
                "cameras": ids, "matching_channels": channels, "depth": "camera z in sfm units on the original image grid; 0 = invalid",
                "hull": {"lo": lo.tolist(), "hi": hi.tolist(), "voxel": hull.voxel},
                "tsdf_voxel": final_voxel,
                "refinement": refinement, "faces": len(Fc), "preview_faces": len(Fp), "fused_faces": n_fused}
        (ctx.out_dir / "mesh.json").write_text(json.dumps(info, indent=1))
        metrics: dict[str, float | int | None] = {
            "mesh.faces": len(Fc), "mesh.vertices": len(V),
            "mesh.depth_coverage": kept / max(masked, 1),
        }
        metrics.update(self._ground_truth_metrics(ctx, cfg, ids, cameras, V, Fc))
        ctx.say(f"done in {time.perf_counter() - t_start:.1f} s")
        return StageResult(artifacts={"mesh": "mesh.ply", "preview": "mesh_preview.ply", "depth": "depth",
                                      "info": "mesh.json"}, metrics=metrics)

    # -- pieces ------------------------------------------------------------------------------

    @staticmethod
    def _check_config(cfg: MeshConfig) -> None:
        problems = []
        if not 0.05 <= cfg.depth_scale <= 1.0:
            problems.append(f"depth_scale={cfg.depth_scale} (0.05..1)")
        if cfg.num_depths < 3:
            problems.append(f"num_depths={cfg.num_depths} (at least 3)")
        if cfg.window < 3 or cfg.window % 2 == 0:
            problems.append(f"window={cfg.window} (an odd number, at least 3)")
        if cfg.num_sources < 1 or cfg.top_k < 1:
            problems.append("num_sources and top_k must be at least 1")
        if not 0 <= cfg.dark_rel < 1:
            problems.append(f"dark_rel={cfg.dark_rel} (0 ≤ dark_rel < 1)")
        if not 0 <= cfg.hull_reject_rel < 0.5:
            problems.append(f"hull_reject_rel={cfg.hull_reject_rel} (0 ≤ hull_reject_rel < 0.5)")
        if not 0 <= cfg.hull_hole_reject_rel < 1:
            problems.append(f"hull_hole_reject_rel={cfg.hull_hole_reject_rel} (0 ≤ hull_hole_reject_rel < 1)")
        if cfg.max_hole_rel < 0:
            problems.append(f"max_hole_rel={cfg.max_hole_rel} (at least 0)")
        if cfg.voxel_rel <= 0 or cfg.depth_range_rel <= 0:
            problems.append("voxel_rel and depth_range_rel must be positive")
        if not 0 <= cfg.refine_scale <= 1.0:
            problems.append(f"refine_scale={cfg.refine_scale} (0 turns it off, else up to 1)")
        if cfg.refine_scale > 0:
            if cfg.refine_depths < 3:
                problems.append(f"refine_depths={cfg.refine_depths} (at least 3)")
            if cfg.refine_window < 3 or cfg.refine_window % 2 == 0:
                problems.append(f"refine_window={cfg.refine_window} (an odd number, at least 3)")
            if cfg.refine_ahead_rel < 0 or cfg.refine_behind_rel < 0 or cfg.refine_ahead_rel + cfg.refine_behind_rel <= 0:
                problems.append("refine_ahead_rel and refine_behind_rel must be at least 0, and not both 0")
            if cfg.refine_voxel_rel <= 0:
                problems.append(f"refine_voxel_rel={cfg.refine_voxel_rel} (positive)")
            if cfg.refine_smooth_px < 0 or cfg.refine_smooth_depth_rel <= 0:
                problems.append(f"refine_smooth_px={cfg.refine_smooth_px} (0 or more) and refine_smooth_depth_rel="
                                f"{cfg.refine_smooth_depth_rel} (positive)")
        if cfg.patterns < 0 or (cfg.patterns == 0 and not cfg.match_median):
            problems.append("match on something: match_median true or patterns at least 1")
        if problems:
            raise StageInputError("mesh config: " + "; ".join(problems) + "; fix them with --set mesh.FIELD=VALUE")

    @staticmethod
    def _patterns(index: dict, ids: list[str], held_out: set[str] = frozenset()) -> list[str]:
        """The training lighting patterns shot by every camera, brightest mean garment level first.
        Test patterns (`split.test_patterns`) are left out: the radiance field is scored on them,
        so no stage may learn anything from those images, geometry included."""
        levels: dict[str, list[float]] = {}
        for cam_id in ids:
            for s in index["cameras"][cam_id]["shots"]:
                if s["pattern"] not in held_out:
                    levels.setdefault(s["pattern"], []).append(s.get("garment_level", 0.0))
        shared = [p for p, v in levels.items() if len(v) >= len(ids)]
        if not shared:
            raise StageInputError("mesh: no training lighting pattern (outside split.test_patterns) was shot by "
                                  "every registered camera; the views cannot be matched photometrically "
                                  "(shoot one shared pattern)")
        shared.sort(key=lambda p: -float(np.mean(levels[p])))
        return shared

    @staticmethod
    def _sparse_points(ctx, sfm) -> np.ndarray | None:
        """sfm's sparse points, to start the hull's box from; None (said why) when its model is unusable."""
        from .meshing import sparse_points

        try:
            return sparse_points(sfm.artifact("model"))
        except (StageFailed, OSError, ValueError, RuntimeError) as exc:  # only loses the starting box
            ctx.say(f"sparse model unusable for the hull's box ({exc}); starting from the cameras")
            return None

    @staticmethod
    def _ground_truth_metrics(ctx, cfg, ids, cameras, V, Fc) -> dict:
        from .meshing import surface_accuracy

        gt_dir = ctx.capture.manifest.ground_truth
        rels = {n: f"{gt_dir}/{n}" for n in ("cameras.json", "scene.json", "mesh.ply")} if gt_dir else {}
        if not rels or any(r not in ctx.declared_inputs for r in rels.values()):
            ctx.skip_substep("mesh accuracy", "the capture has no ground-truth cameras, scene and mesh")
            return {}
        import open3d as o3d

        gt_cams = json.loads(ctx.input_path(rels["cameras.json"]).read_text())
        diag = float(json.loads(ctx.input_path(rels["scene.json"]).read_text())["bbox_diagonal"])
        sim3, common = align_to_ground_truth(cameras, gt_cams, ids)
        if sim3 is None:
            ctx.skip_substep("mesh accuracy", f"only {len(common)} registered cameras have ground truth (3 needed)")
            return {}
        gt_mesh = o3d.io.read_triangle_mesh(str(ctx.input_path(rels["mesh.ply"])))
        gv, gf = np.asarray(gt_mesh.vertices), np.asarray(gt_mesh.triangles)
        d = surface_accuracy(V, Fc, gv, gf, sim3, 0.01 * diag, cfg.eval_points, seed=cfg.eval_seed,
                             workers=max(1, ctx.threads))
        ctx.say(f"vs ground truth: chamfer {d['chamfer'] / diag:.4f} of the diagonal, F-score {d['fscore']:.3f} "
                f"(precision {d['precision']:.3f}, recall {d['recall']:.3f})")
        return {"mesh.chamfer_rel": d["chamfer"] / diag, "mesh.fscore": d["fscore"],
                "mesh.precision": d["precision"], "mesh.recall": d["recall"],
                "mesh.accuracy_rel": d["accuracy"] / diag, "mesh.completeness_rel": d["completeness"] / diag}

