"""One report section per upstream stage: figures (PNG) and the numbers behind them.

Each `*_section(ev)` reads only artifacts (the upstream stages' folders and the capture's
ground truth) and returns a `Section`. Figures that need ground truth say so; when the capture has
none they are listed as unavailable with that reason, and only self-consistency figures
(reprojection, photometric residuals, agreement between estimators) are drawn."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..geometry import rotation_angle_deg
from ..ground_truth import align_to_ground_truth, material_kinds, normal_references, reference
from . import plots

NO_GT = "the capture has no ground truth"


@dataclass
class Figure:
    file: str
    """Path relative to the evaluate stage's folder."""
    title: str
    caption: str
    needs_ground_truth: bool = False


@dataclass
class Section:
    stage: str
    title: str
    status: str = "ok"
    """'ok', or 'skipped' with `reason` when the stage had no output."""
    reason: str = ""
    figures: list[Figure] = field(default_factory=list)
    unavailable: list[dict] = field(default_factory=list)
    """Figures not drawn: {"title", "reason", "needs_ground_truth"}."""
    tables: list[dict] = field(default_factory=list)
    """{"title", "columns": [...], "rows": [[...]]}."""
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)

    def missing(self, title: str, reason: str, needs_ground_truth: bool = False) -> None:
        self.unavailable.append({"title": title, "reason": reason, "needs_ground_truth": needs_ground_truth})


class GroundTruth:
    """The capture's ground-truth files that the evaluate stage declared (absent → None)."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.dir = ctx.capture.manifest.ground_truth

    def rel(self, name: str, camera: str | None = None) -> str | None:
        if not self.dir:
            return None
        rel = f"{self.dir}/views/{camera}/{name}" if camera else f"{self.dir}/{name}"
        return rel if rel in self.ctx.declared_inputs else None

    def path(self, name: str, camera: str | None = None) -> Path | None:
        rel = self.rel(name, camera)
        return self.ctx.input_path(rel) if rel else None

    def json(self, name: str) -> Any:
        p = self.path(name)
        return json.loads(p.read_text()) if p else None

    @property
    def available(self) -> bool:
        """Any ground-truth file the stage declared (a synthetic capture's or a real reference's)."""
        return bool(self.dir) and any(rel.startswith(f"{self.dir}/") for rel in self.ctx.declared_inputs)

    def image(self, camera: str, name: str) -> np.ndarray | None:
        p = self.path(name, camera)
        return cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p else None

    def material_kinds(self) -> dict[int, str]:
        return material_kinds(self.ctx.capture, self.ctx.declared_inputs)


class Evaluation:
    """What every section needs: the stage context, its config, the figures folder, ground truth,
    and the alignment of the reconstructed frame onto the ground-truth frame."""

    def __init__(self, ctx, out_dir: Path):
        self.ctx = ctx
        self.cfg = ctx.config
        self.out = out_dir
        self.figdir = out_dir / "figures"
        self.figdir.mkdir(parents=True, exist_ok=True)
        self.gt = GroundTruth(ctx)
        self.numbers: dict[str, Any] = {}
        self._cams: dict | None = None
        self._align: tuple | None = None

    def up(self, name: str):
        view = self.ctx.upstream.get(name)
        return view if view is not None and view.available else None

    def skipped(self, name: str, title: str) -> Section | None:
        view = self.ctx.upstream.get(name)
        if view is None:
            return Section(name, title, "skipped", f"stage {name} is not installed")
        if not view.available:
            return Section(name, title, "skipped", f"stage {name} {view.status}: {view.reason}")
        return None

    def fig(self, name: str) -> Path:
        return self.figdir / name

    def rel(self, path: Path) -> str:
        return str(path.relative_to(self.out))

    def cameras(self) -> dict | None:
        """The posed rig (sfm's cameras.json, or the manifest's poses)."""
        if self._cams is None:
            from ..cameras import posed_cameras

            try:
                self._cams = posed_cameras(self.ctx)
            except Exception as exc:  # noqa: BLE001 - no poses: sections that need them say why
                self.ctx.log.info("no camera poses: %s", exc)
                self._cams = {}
        return self._cams or None

    def alignment(self) -> tuple[float, np.ndarray, np.ndarray, list[str]] | None:
        """Similarity (s, R, t) mapping reconstructed camera centres onto the true ones, and the
        cameras used; None without ground truth or with fewer than 3 registered cameras."""
        if self._align is None:
            self._align = ()
            cams, gt = self.cameras(), self.gt.json("cameras.json")
            if cams and gt:
                sim3, ids = align_to_ground_truth(cams["cameras"], gt)
                if sim3 is not None:
                    self._align = (*sim3, ids)
        return self._align or None

    def diagonal(self) -> float | None:
        scene = self.gt.json("scene.json")
        return float(scene["bbox_diagonal"]) if scene and "bbox_diagonal" in scene else None


# -- calibrate ------------------------------------------------------------------------------------


def calibrate_section(ev: Evaluation) -> Section:
    sec = ev.skipped("calibrate", "Calibration")
    if sec:
        return sec
    sec = Section("calibrate", "Calibration")
    view = ev.up("calibrate")
    intr = json.loads(view.artifact("intrinsics").read_text())["cameras"]
    det = json.loads(view.artifact("detections").read_text())
    cams = sorted(intr)
    rms = [intr[c].get("rms_px") for c in cams]
    target = getattr(ev.cfg, "calibrate_reproj_rms_px_max", None)
    f = plots.bars(ev.fig("calibrate_reproj.png"), cams, {"RMS per camera": rms}, "reprojection RMS (px)",
                   "ChArUco reprojection RMS per camera (self-consistency)", target)
    sec.figures.append(Figure(ev.rel(f), "Reprojection per camera",
                              "RMS distance between detected ChArUco corners and the calibrated model's projection "
                              "of the board, over each camera's used photos."))
    shots = [s for s in det.get("shots", []) if s.get("rms_px") is not None]
    if shots:
        f = plots.scatter_by_group(ev.fig("calibrate_shots.png"), [s["camera"] for s in shots],
                                   [s["rms_px"] for s in shots], [bool(s.get("used")) for s in shots],
                                   "reprojection RMS (px)", "Per board photo", "used", "rejected")
        sec.figures.append(Figure(ev.rel(f), "Reprojection per board photo",
                                  "One dot per board photo; crosses are photos the calibration rejected (reason in "
                                  "detections.json)."))
    rejected = [s for s in det.get("shots", []) if not s.get("used")]
    sec.notes.append(f"{len(det.get('shots', [])) - len(rejected)} board photos used, {len(rejected)} rejected")
    errs = {c: intr[c].get("ground_truth_errors") for c in cams}
    if ev.gt.available and all(errs.values()):
        focal = [100 * errs[c]["focal_rel_err"] for c in cams]
        tgt = getattr(ev.cfg, "calibrate_focal_rel_err_max", None)
        f = plots.bars(ev.fig("calibrate_focal.png"), cams, {"focal error": focal}, "focal error (%)",
                       "Focal length error per camera", 100 * tgt if tgt is not None else None)
        sec.figures.append(Figure(ev.rel(f), "Focal error per camera",
                                  "|f − f_true| / f_true against the generator's intrinsics.", True))
        sec.tables.append({"title": "Per camera", "columns": ["camera", "RMS px", "focal err %", "principal pt px"],
                           "rows": [[c, intr[c].get("rms_px"), 100 * errs[c]["focal_rel_err"],
                                     errs[c].get("principal_point_err_px")] for c in cams]})
    else:
        sec.missing("Focal error per camera", NO_GT, True)
    ev.numbers["calibrate"] = {"rms_px": dict(zip(cams, rms)), "ground_truth_errors": errs}
    return sec


# -- sfm ------------------------------------------------------------------------------------------


def _sfm_reprojection(sparse: Path) -> dict[str, float]:
    """Mean reprojection error (px, in the SfM images) per image of a COLMAP model."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse))
    out = {}
    for im in rec.images.values():
        errs = []
        for p in im.points2D:
            if p.has_point3D():
                proj = im.project_point(rec.points3D[p.point3D_id].xyz)
                if proj is not None:
                    errs.append(float(np.linalg.norm(np.asarray(proj) - np.asarray(p.xy))))
        if errs:
            out[Path(im.name).stem] = float(np.mean(errs))
    return out


def sfm_section(ev: Evaluation) -> Section:
    sec = ev.skipped("sfm", "Camera poses")
    if sec:
        return sec
    sec = Section("sfm", "Camera poses")
    view = ev.up("sfm")
    cams = json.loads(view.artifact("cameras").read_text())
    sec.notes.append(f"frame: {cams.get('frame', {}).get('kind')} ({cams.get('frame', {}).get('description', '')})")
    numbers: dict = {}
    sparse = view.dir / "sparse" / "0"
    if sparse.is_dir():
        try:
            reproj = _sfm_reprojection(sparse)
        except Exception as exc:  # noqa: BLE001 - the figure is optional
            reproj = {}
            sec.missing("Reprojection per camera", f"could not read the sparse model: {exc}")
        if reproj:
            ids = sorted(reproj)
            f = plots.bars(ev.fig("sfm_reproj.png"), ids, {"mean": [reproj[i] for i in ids]},
                           "reprojection error (px)", "SfM reprojection per camera (self-consistency)")
            sec.figures.append(Figure(ev.rel(f), "Reprojection per camera",
                                      "Mean distance between each image's SIFT keypoints and the projection of their "
                                      "triangulated points (pixels of the SfM images, which may be downscaled)."))
            numbers["reproj_px"] = reproj
    else:
        sec.missing("Reprojection per camera", "sfm wrote no sparse model")
    unregistered = [k for k, c in cams["cameras"].items() if not c.get("registered", True)]
    if unregistered:
        sec.notes.append(f"not registered: {', '.join(unregistered)}")
    sources: dict[tuple[str, str], list[str]] = {}
    for k, c in cams["cameras"].items():
        if "pose_source" in c:
            sources.setdefault((c["pose_source"], c.get("intrinsics_source", "")), []).append(k)
    if sources:
        sec.tables.append({"title": "Where the poses and intrinsics came from",
                           "columns": ["pose", "intrinsics", "cameras"],
                           "rows": [[pose, intr, ", ".join(ids)] for (pose, intr), ids in sorted(sources.items())]})
    frame = cams.get("frame", {})
    residuals = frame.get("given_residuals") or {}
    if residuals:
        rejected = set(frame.get("given_rejected") or [])
        sec.tables.append({"title": "Given poses against the SfM fit",
                           "columns": ["camera", "rotation °", "centre", "centre % of rig", "used"],
                           "rows": [[k, r["rot_deg"], r["center"], 100 * r["center_rel"],
                                     "no: contradicted" if k in rejected else "held fixed"]
                                    for k, r in sorted(residuals.items())]})
    checks = frame.get("given_checks") or {}
    if checks:
        bad = frame.get("given_contradicted") or {}
        sec.tables.append({"title": "Given poses against the matches",
                           "columns": ["camera", "median reprojection px", "points", "verdict"],
                           "rows": [[k, c["reproj_px"], c["points"], bad.get(k, "agrees")]
                                    for k, c in sorted(checks.items())]})
    align, gt = ev.alignment(), ev.gt.json("cameras.json")
    if align and gt:
        s, Ra, ta, ids = align
        diag = ev.diagonal() or 1.0
        rot, cen = [], []
        for k in ids:
            c = cams["cameras"][k]
            rot.append(rotation_angle_deg(np.array(c["R"]) @ Ra.T @ np.array(gt[k]["R"]).T))
            cen.append(100 * float(np.linalg.norm(s * Ra @ np.array(c["center"]) + ta - np.array(gt[k]["center"]))) / diag)
        f = plots.bars(ev.fig("sfm_pose_err.png"), ids, {"rotation (°)": rot, "centre (% of diagonal)": cen},
                       "error", "Pose error per camera after Sim3 alignment")
        sec.figures.append(Figure(ev.rel(f), "Pose error per camera",
                                  "Rotation error (degrees) and camera-centre error (% of the ground-truth bounding-box "
                                  "diagonal) after the similarity that best maps the estimated centres onto the true "
                                  "ones.", True))
        numbers.update(rot_err_deg=dict(zip(ids, rot)), center_err_pct=dict(zip(ids, cen)), sim3_scale=s)
        sec.tables.append({"title": "Worst cameras", "columns": ["camera", "rotation °", "centre %"],
                           "rows": [[ids[i], rot[i], cen[i]] for i in np.argsort(rot)[::-1][:5]]})
    else:
        sec.missing("Pose error per camera", NO_GT if not ev.gt.available else "fewer than 3 registered cameras",
                    True)
    ev.numbers["sfm"] = numbers
    return sec


# -- mesh -----------------------------------------------------------------------------------------


def _orbit_views(centre: np.ndarray, radius: float, n: int, size: int, elevation_deg: float = 20.0) -> list[dict]:
    """Pinhole cameras (OpenCV convention, z up in the world) on a ring around `centre`."""
    views = []
    el = np.radians(elevation_deg)
    f = 0.5 * size / np.tan(np.radians(20.0))
    for i in range(n):
        az = 2 * np.pi * i / n
        eye = centre + radius * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        fwd = centre - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        views.append({"R": R, "eye": eye, "f": f, "size": size, "az": np.degrees(az)})
    return views


def _render_scalar(vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, view: dict, vmax: float) -> np.ndarray:
    """Ray-cast the mesh (open3d) from `view`; colour = per-vertex `values` interpolated by the
    barycentrics through a colour map, shaded by |n·d|; white background."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    n = view["size"]
    u, v = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
    d_cam = np.stack([(u - n / 2) / view["f"], (v - n / 2) / view["f"], np.ones_like(u)], -1).reshape(-1, 3)
    d = d_cam @ view["R"]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.concatenate([np.broadcast_to(view["eye"], d.shape), d], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    img = np.ones((n * n, 3))
    if ok.any():
        prim = hit["primitive_ids"].numpy()[ok].astype(np.int64)
        uv = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
        tri = faces[prim]
        w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
        val = (values[tri] * w).sum(1)
        nrm = hit["primitive_normals"].numpy()[ok]
        shade = 0.35 + 0.65 * np.abs((nrm * d[ok]).sum(1))
        img[ok] = plots.colourise(val, vmax) * shade[:, None]
    return img.reshape(n, n, 3)


def mesh_section(ev: Evaluation) -> Section:
    sec = ev.skipped("mesh", "Mesh")
    if sec:
        return sec
    sec = Section("mesh", "Mesh")
    import open3d as o3d

    view = ev.up("mesh")
    mesh = o3d.io.read_triangle_mesh(str(view.artifact("mesh")))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    sec.notes.append(f"{len(V)} vertices, {len(F)} faces")
    align, gt_path, diag = ev.alignment(), ev.gt.path("mesh.ply"), ev.diagonal()
    if not (align and gt_path and diag):
        sec.missing("Mesh error heat-map", NO_GT if not ev.gt.available else "no alignment to the ground truth", True)
        ev.numbers["mesh"] = {}
        return sec
    s, R, t, _ = align
    Va = (s * (R @ V.T)).T + t
    gt = o3d.io.read_triangle_mesh(str(gt_path))
    GV, GF = np.asarray(gt.vertices), np.asarray(gt.triangles)

    def distance(points, v, f):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)

    acc = distance(Va, GV, GF) / diag  # reconstruction → truth (accuracy)
    comp = distance(GV, Va, F) / diag  # truth → reconstruction (completeness)
    vmax = 2.0 * ev.cfg.mesh_heatmap_max_rel
    centre = 0.5 * (GV.min(0) + GV.max(0))
    radius = 1.6 * float(np.linalg.norm(GV.max(0) - GV.min(0)))
    views = _orbit_views(centre, radius, ev.cfg.mesh_views, ev.cfg.mesh_image_size)
    rows = [[_render_scalar(Va, F, 100 * acc, v, 100 * vmax) for v in views],
            [_render_scalar(GV, GF, 100 * comp, v, 100 * vmax) for v in views]]
    f = plots.image_grid(ev.fig("mesh_heatmap.png"), rows,
                         ["reconstruction → truth", "truth → reconstruction"],
                         [f"azimuth {v['az']:.0f}°" for v in views], "Mesh distance to the other surface",
                         colorbar=("distance (% of diagonal)", 100 * vmax, "magma"))
    sec.figures.append(Figure(ev.rel(f), "Mesh error heat-map",
                              "Top: each reconstructed vertex coloured by its distance to the ground-truth surface "
                              "(accuracy); bottom: each ground-truth vertex by its distance to the reconstruction "
                              "(completeness: bright = missing). Distances in % of the bounding-box diagonal, after "
                              "the Sim3 alignment of the cameras; ray cast with open3d.", True))
    pct = [50, 90, 99]
    sec.tables.append({"title": "Distance percentiles (% of diagonal)", "columns": ["direction"] + [f"p{p}" for p in pct],
                       "rows": [["reconstruction → truth"] + [100 * float(np.percentile(acc, p)) for p in pct],
                                ["truth → reconstruction"] + [100 * float(np.percentile(comp, p)) for p in pct]]})
    ev.numbers["mesh"] = {"accuracy_rel_percentiles": {p: float(np.percentile(acc, p)) for p in pct},
                          "completeness_rel_percentiles": {p: float(np.percentile(comp, p)) for p in pct}}
    return sec


# -- normals --------------------------------------------------------------------------------------


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    dot = np.sum(a * b, axis=-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return np.degrees(np.arccos(np.clip(dot, -1.0, 1.0)))


def normals_section(ev: Evaluation) -> Section:
    sec = ev.skipped("normals", "Normals")
    if sec:
        return sec
    sec = Section("normals", "Normals")
    view = ev.up("normals")
    idx_path = view.artifact("index")
    listing = json.loads(idx_path.read_text()).get("cameras", {})
    folder = idx_path.parent
    cams = sorted(listing)
    shown = cams[:: max(1, int(np.ceil(len(cams) / ev.cfg.normal_views)))][: ev.cfg.normal_views]
    cams_doc = ev.cameras() or {}
    refs, no_ref = (None, NO_GT)
    if cams_doc and ev.gt.dir:
        refs, no_ref = normal_references(ev.ctx.capture, ev.ctx.declared_inputs, cams_doc["cameras"],
                                         cams_doc.get("frame", {}).get("kind", "normalised"))
    kinds = ev.gt.material_kinds()
    per_view, per_mat_sum, rows, labels = {}, {}, [], []
    have_gt = refs is not None and all(c in refs for c in cams)
    agree_rows = []
    for cam in cams:
        files = listing[cam]
        n = np.load(folder / files["world"]).astype(np.float64)
        mesh_n = np.load(folder / files["mesh"]).astype(np.float64) if "mesh" in files else None
        conf = np.load(folder / files["confidence"]).astype(np.float64) if "confidence" in files else None
        valid = np.linalg.norm(n, axis=2) > 0.5
        if cam in shown and mesh_n is not None:
            dis = np.where(valid, _angle_deg(n, mesh_n), np.nan)
            agree_rows.append([_normal_rgb(n), dis, conf if conf is not None else np.zeros(n.shape[:2])])
        if not have_gt:
            continue
        ref = refs[cam]
        gt_n, mask = ref["normal"], ref["mask"]
        sel = mask & valid
        err = np.full(n.shape[:2], np.nan)
        err[sel] = _angle_deg(n[sel] @ ref["to_gt"].T, gt_n[sel])
        per_view[cam] = float(np.nanmean(err)) if sel.any() else None
        material = ref["material"]
        if material is not None:
            for mid in np.unique(material[sel]):
                if mid == 0:
                    continue
                e = err[sel & (material == mid)]
                acc = per_mat_sum.setdefault(kinds.get(int(mid), str(int(mid))), [0.0, 0])
                acc[0] += float(e.sum())
                acc[1] += int(e.size)
        if cam in shown:
            rows.append([_normal_rgb(gt_n * mask[..., None]), _normal_rgb(n @ ref["to_gt"].T), err])
            labels.append(cam)
    if agree_rows:
        f = plots.image_grid(ev.fig("normals_agreement.png"), [[r[0], r[1]] for r in agree_rows],
                             shown[: len(agree_rows)], ["fused normals", "angle to mesh normals"],
                             "Fused normals against the mesh's (self-consistency)", colorbar=("degrees", 30.0, "magma"))
        sec.figures.append(Figure(ev.rel(f), "Agreement with the mesh normals",
                                  "Angle between the fused (photometric-stereo) normals and the mesh's normals per "
                                  "pixel; large where photometric stereo adds detail or where either is wrong."))
    if have_gt and rows:
        f = plots.image_grid(ev.fig("normals_error_maps.png"), rows, labels, ["ground truth", "fused", "angular error"],
                             "Normal angular error per view", colorbar=("degrees", 30.0, "magma"))
        sec.figures.append(Figure(ev.rel(f), "Angular-error maps per view",
                                  "Ground-truth and fused normals (RGB = (n+1)/2 in the ground truth's frame) and the "
                                  "angle between them, 0–30°.", True))
        ids = sorted(per_view)
        tgt = getattr(ev.cfg, "normals_mae_deg_max", None)
        f = plots.bars(ev.fig("normals_per_view.png"), ids, {"fused MAE": [per_view[i] for i in ids]},
                       "mean angular error (°)", "Normal error per view", tgt)
        sec.figures.append(Figure(ev.rel(f), "Error per view", "Mean angular error of the fused normals over each "
                                                                 "view's garment pixels.", True))
        mats = sorted(per_mat_sum)
        mae = {m: per_mat_sum[m][0] / max(per_mat_sum[m][1], 1) for m in mats}
        mt = getattr(ev.cfg, "normals_material_mae_deg_max", None)
        f = plots.bars(ev.fig("normals_per_material.png"), mats, {"fused MAE": [mae[m] for m in mats]},
                       "mean angular error (°)", "Normal error per material", mt)
        sec.figures.append(Figure(ev.rel(f), "Error per material",
                                  "Mean angular error of the fused normals over each fabric's pixels (ground-truth "
                                  "material map), all views.", True))
        ev.numbers["normals"] = {"mae_deg_per_view": per_view, "mae_deg_per_material": mae}
        published = reference(ev.ctx.capture).get("published") or {}
        if published:  # a real benchmark's figures for the same object, beside ours
            ours = view.metrics
            rows = [[f"ours: {name}", round(float(ours[f"normals.{key}.mae_deg"]), 2)]
                    for key, name in (("ls", "least squares"), ("robust", "robust"),
                                      ("lobes", "robust with specular and sheen lobes"), ("fused", "fused"))
                    if ours.get(f"normals.{key}.mae_deg") is not None]
            rows += [[f"published: {key.removesuffix('_mae_deg').replace('_', ' ')}", round(float(value), 2)]
                     for key, value in published.items() if isinstance(value, (int, float))]
            sec.tables.append({"title": "Mean angular error against published figures (°)",
                               "columns": ["method", "MAE °"], "rows": rows})
    else:
        for title in ("Angular-error maps per view", "Error per view", "Error per material"):
            sec.missing(title, no_ref if refs is None else "no ground-truth normals for every view", True)
        ev.numbers["normals"] = {}
    return sec


def _normal_rgb(n: np.ndarray) -> np.ndarray:
    valid = np.linalg.norm(n, axis=2, keepdims=True) > 0.5
    return np.where(valid, (n + 1) / 2, 1.0)


# -- nerf -----------------------------------------------------------------------------------------


def nerf_section(ev: Evaluation) -> Section:
    sec = ev.skipped("nerf", "Radiance field")
    if sec:
        return sec
    sec = Section("nerf", "Radiance field")
    view = ev.up("nerf")
    evaluation = json.loads(view.artifact("evaluation").read_text()) if "evaluation" in view.artifacts else {}
    views = evaluation.get("views", [])
    if evaluation.get("lpips_variant"):
        sec.notes.append(f"LPIPS variant: {evaluation['lpips_variant']}")
    if evaluation.get("metric_notes"):
        sec.notes.append(evaluation["metric_notes"])
    static = [v for v in views if v.get("time") is None]
    dynamic = [v for v in views if v.get("time") is not None]
    gt_note = ("" if ev.gt.available else " Without ground truth the test shots are the reference and the mask is "
               "ingest's estimate.")
    try:
        renders = _render_test_views(ev, view, dynamic)
    except Exception as exc:
        ev.ctx.log.exception("re-rendering the test views")
        renders = {}
        sec.notes.append(f"could not re-render the test views ({type(exc).__name__}: {exc}); per-view figures "
                         "come from the nerf stage's evaluation.json")
    held_out = set(ev.ctx.capture.manifest.split.test_patterns)
    cells = [(cam, pat, r["psnr"], r["ssim"]) for (cam, pat, t), r in renders.items() if t is None]
    if not cells:
        cells = [(v["camera"], v["pattern"], v.get("psnr"), v.get("ssim")) for v in static]
    if cells:
        cams = sorted({c[0] for c in cells})
        pats = list(dict.fromkeys(c[1] for c in cells))
        cols = [f"{p} (held out)" if p in held_out else p for p in pats]
        for k, key, label, tgt, fmt in ((2, "psnr", "PSNR (dB)", "nerf_psnr_min", "{:.1f}"),
                                        (3, "ssim", "SSIM", "nerf_ssim_min", "{:.2f}")):
            m = np.full((len(cams), len(pats)), np.nan)
            for c in cells:
                if c[k] is not None:
                    m[cams.index(c[0]), pats.index(c[1])] = c[k]
            f = plots.heatmap(ev.fig(f"nerf_{key}.png"), m, cams, cols, label,
                              f"{label} per test view × light pattern (target {getattr(ev.cfg, tgt):g})", fmt)
            sec.figures.append(Figure(ev.rel(f), f"{label.split()[0]} per view × light",
                                      "Test cameras (never trained on) under every light pattern of the capture, "
                                      "against the captured shots (photometric residual; sRGB, garment mask); "
                                      "'held out' patterns are lit by no training shot either. The headline "
                                      f"nerf.psnr / nerf.ssim average the held-out patterns only.{gt_note}"))
        ev.numbers["nerf_views"] = [{"camera": c[0], "pattern": c[1], "psnr": c[2], "ssim": c[3]} for c in cells]
    else:
        sec.missing("PSNR/SSIM per view × light", "the nerf stage evaluated no test view under a static pattern")
    if dynamic:
        series = {}
        for cam in sorted({v["camera"] for v in dynamic}):
            pts = sorted((v["time"], v["psnr"]) for v in dynamic if v["camera"] == cam)
            series[cam] = ([p[0] for p in pts], [p[1] for p in pts])
        f = plots.lines(ev.fig("nerf_dynamic.png"), series, "time (s)", "PSNR (dB)",
                        "Dynamic-lighting sequence", getattr(ev.cfg, "nerf_relight_psnr_min", None))
        sec.figures.append(Figure(ev.rel(f), "Dynamic lighting: PSNR over time",
                                  "Each frame of the moving-spot / colour-sweep sequence rendered by the field and "
                                  f"compared with the captured frame.{gt_note}"))
    else:
        sec.missing("Dynamic lighting: PSNR over time", "the capture has no dynamic-lighting sequence on a test camera")
    if renders:
        sec.figures.append(_nerf_grid(ev, renders, held_out))
    else:
        sec.missing("Ground truth | render | error", "no test view was re-rendered")
    hist = {}
    log = view.dir / view.artifacts["train_log"] if "train_log" in view.artifacts else None
    if log and log.is_file():
        hist = json.loads(log.read_text()).get("history", [])
    if hist:
        f = plots.lines(ev.fig("nerf_training.png"),
                        {"train PSNR": ([h["seconds"] for h in hist], [h.get("train_psnr") for h in hist])},
                        "training time (s)", "PSNR (dB, linear)", "Training curve")
        sec.figures.append(Figure(ev.rel(f), "Training curve", "PSNR of the training batches against wall time."))
    ev.numbers["nerf"] = {"views": views}
    return sec


def _render_test_views(ev: Evaluation, view, dynamic: list) -> dict:
    """Re-render the test cameras with the trained field under every static pattern they were shot
    with, and `grid_images` frames of the dynamic sequence: {(camera, pattern, time): {pred, gt,
    mask, psnr, ssim}} (sRGB images)."""
    import torch

    from ..radiance.data import LightTable, pattern_lights, pattern_matrix
    from ..radiance.metrics import psnr, ssim, to_display
    from ..radiance.model_io import load_model
    from ..radiance.train import TrainSettings, render_view
    from ..raycast import MeshCaster

    cams, mesh, ingest = ev.cameras(), ev.up("mesh"), ev.up("ingest")
    if not ev.cfg.render_test_views or not cams or mesh is None or ingest is None:
        return {}
    torch.set_num_threads(max(1, ev.ctx.threads))
    model, extra = load_model(view.artifact("checkpoint"), "cpu")
    caster = MeshCaster.from_ply(mesh.artifact("mesh"), extra.get("normal_smoothing", 0))
    s = TrainSettings(samples=extra["samples"], mesh_guided=extra["mesh_guided"],
                      uniform_samples=extra["uniform_samples"], device="cpu", mixed_precision=False)
    index = json.loads(ingest.artifact("index").read_text())
    capture = ev.ctx.capture
    k = max(0, ev.cfg.grid_images - len(capture.manifest.split.test_cameras))
    order = sorted(dynamic, key=lambda v: (v["camera"], v["time"]))
    frames = {(v["camera"], v["pattern"]) for v in
              ([order[int(i)] for i in np.linspace(0, len(order) - 1, min(k, len(order)))] if order and k else [])}
    out = {}
    for cam_id in capture.manifest.split.test_cameras:
        entry = index["cameras"].get(cam_id)
        cam = cams["cameras"].get(cam_id)
        if entry is None or cam is None or not cam.get("registered", True):
            continue
        shots = [sh for sh in entry["shots"] if sh.get("time") is None or (cam_id, sh["pattern"]) in frames]
        if not shots:
            continue
        pats = [sh["pattern"] for sh in shots]
        ids = pattern_lights(capture, pats)
        images = render_view(model, cam, caster, LightTable.from_capture(capture, ids),
                             pattern_matrix(capture, pats, ids), s, extra["half_width"], extra["shadow_offset"],
                             extra["bbox_margin"], edge_supersample=extra.get("edge_supersample", 0),
                             pixel_supersample=extra.get("pixel_supersample", 1))
        arr = np.load(ingest.dir / entry["array"], mmap_mode="r")
        mask = ev.gt.image(cam_id, "mask.png")
        if mask is None:
            mask = cv2.imread(str(ingest.dir / entry["mask"]), cv2.IMREAD_GRAYSCALE)
        mask = mask > 127
        for sh, img in zip(shots, images):
            gt = np.asarray(arr[sh["index"]]).astype(np.float32) / 65535
            pred_d, gt_d = to_display(img), to_display(gt)
            out[(cam_id, sh["pattern"], sh.get("time"))] = {"pred": pred_d, "gt": gt_d, "mask": mask,
                                                            "psnr": psnr(pred_d, gt_d, mask),
                                                            "ssim": ssim(pred_d, gt_d, mask)}
    return out


def _nerf_grid(ev: Evaluation, renders: dict, held_out: set) -> Figure:
    """Ground truth | render | |error| rows: held-out static patterns first, then dynamic frames,
    then the other patterns, `grid_images` rows in all."""
    keys = sorted(renders, key=lambda k: (0 if (k[2] is None and k[1] in held_out) else 1 if k[2] is not None else 2,
                                          k[0], k[2] if k[2] is not None else 0.0, k[1]))[: max(1, ev.cfg.grid_images)]
    rows, labels = [], []
    for cam, pat, t in keys:
        r = renders[(cam, pat, t)]
        err = np.abs(r["pred"] - r["gt"]).mean(axis=2) * r["mask"]
        rows.append([r["gt"], r["pred"], err])
        when = f" t={t:g}s" if t is not None else ""
        labels.append(f"{cam} {pat}{when}\n{r['psnr']:.1f} dB")
    f = plots.image_grid(ev.fig("nerf_grid.png"), rows, labels, ["captured", "render", "|error| (sRGB)"],
                         "Test views and lights", colorbar=("mean |error|", 0.25, "magma"))
    return Figure(ev.rel(f), "Ground truth | render | error",
                  "Captured test shot, the field's render (re-rendered here from model.pt) and the per-pixel "
                  "absolute error of the sRGB images over the garment mask.")


# -- render ---------------------------------------------------------------------------------------


def render_section(ev: Evaluation) -> Section:
    sec = ev.skipped("render", "Real-time rendering")
    if sec:
        return sec
    sec = Section("render", "Real-time rendering")
    view = ev.up("render")
    if "bench" not in view.artifacts:
        sec.missing("Frame-time timeline", "the render stage wrote no benchmark")
        return sec
    bench = json.loads(view.artifact("bench").read_text())
    runs = bench.get("runs", [])
    series, box, rows = {}, {}, []
    for r in runs:
        label = f"{r.get('model')} {r.get('width')}×{r.get('height')} {r.get('camera', '')} {r.get('device', '')}".strip()
        ms = [float(x) for x in r.get("frame_ms", [])]
        if ms:
            series[label] = (np.cumsum(ms) / 1000.0 - ms[0] / 1000.0, ms)
            box[label] = ms
        rows.append([label, r.get("fps"), r.get("latency_ms_p50"), r.get("latency_ms_p95"), r.get("peak_mem_mb")])
    if series:
        tgt = getattr(ev.cfg, "render_fps_min", None)
        f = plots.lines(ev.fig("render_timeline.png"), series, "time (s)", "frame time (ms)", "Frame-time timeline",
                        1000.0 / tgt if tgt else None, markers=False,
                        target_label=f"{1000.0 / tgt:.1f} ms ({tgt:g} FPS target)" if tgt else None)
        sec.figures.append(Figure(ev.rel(f), "Frame-time timeline",
                                  "Time of every frame of each benchmark run; the dashed line is the frame time of the "
                                  "FPS target."))
        f = plots.boxes(ev.fig("render_latency.png"), box, "frame time (ms)", "Latency distribution")
        sec.figures.append(Figure(ev.rel(f), "Latency distribution", "Box plot of the frame times per run."))
    else:
        sec.missing("Frame-time timeline", "the benchmark recorded no frame times")
    sec.tables.append({"title": "Benchmark runs", "columns": ["run", "FPS", "p50 ms", "p95 ms", "peak MB"],
                       "rows": rows})
    for k in ("student_psnr", "full_psnr", "student_psnr_gap_db"):
        if bench.get(k) is not None:
            sec.notes.append(f"{k}: {bench[k]:.3f}")
    ev.numbers["render"] = {"runs": [{k: v for k, v in r.items() if k != "frame_ms"} for r in runs]}
    return sec


# -- cost -----------------------------------------------------------------------------------------


def cost_section(ev: Evaluation) -> Section:
    sec = Section("cost", "Stage timings and memory")
    names, wall, cpu, mem, rows = [], [], [], [], []
    for name, view in ev.ctx.upstream.items():
        if not view.available:
            rows.append([name, view.status, None, None, None])
            continue
        record = json.loads((view.dir / "_record.json").read_text()) if (view.dir / "_record.json").is_file() else {}
        names.append(name)
        wall.append(record.get("seconds") or 0.0)
        cpu.append(record.get("cpu_seconds") or 0.0)
        mem.append(record.get("peak_rss_mb") or 0.0)
        rows.append([name, view.status, wall[-1], cpu[-1], mem[-1]])
    if names:
        f = plots.stacked_costs(ev.fig("cost.png"), names, wall, cpu, mem)
        sec.figures.append(Figure(ev.rel(f), "Stage timings and memory",
                                  "Wall time, CPU time (all threads) and peak resident memory of each stage's run "
                                  "(from its _record.json; a cached stage shows the run that produced it)."))
    sec.tables.append({"title": "Stages", "columns": ["stage", "state", "wall s", "CPU s", "peak RSS MB"], "rows": rows})
    ev.numbers["cost"] = {r[0]: {"status": r[1], "seconds": r[2], "cpu_seconds": r[3], "peak_rss_mb": r[4]}
                          for r in rows}
    return sec
