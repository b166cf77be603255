"""Scoring a trained garment field on the held-out test views: the capture's own shots of the
test cameras under the test patterns, never trained on. `evaluate_views` renders every such
shot as a camera integrates it (sub-pixel and silhouette supersampling) and pools the squared
error over the garment mask into the headline metrics (display-referred PSNR, SSIM, LPIPS,
per-material PSNR; relighting PSNR and flicker on the dynamic sequence; linear-light PSNR beside
them), writing the side-by-side preview PNGs; `make_probe` is the cheap version the training
loop calls for its time-to-quality curve. Ground-truth images come through a
`gt_image(camera, name)` callable (None where the capture has none)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..raycast import MeshCaster
from .data import LightTable, pattern_lights, pattern_matrix
from .metrics import Lpips, flicker, mse, psnr, ssim, to_display
from .train import TrainSettings, render_view

GtImage = Callable[[str, str], "np.ndarray | None"]

HEADLINE = ("nerf.psnr", "nerf.ssim", "nerf.lpips", "nerf.relight_psnr")


@dataclass
class ViewRender:
    """How the stage renders a test view: `render_view` with its shell, shadow offset, box margin
    and supersampling."""

    caster: MeshCaster
    settings: TrainSettings
    half_width: float
    shadow_offset: float
    margin: float
    edge_supersample: int
    pixel_supersample: int

    def __call__(self, model, cam: dict, lights: LightTable, weights: np.ndarray) -> np.ndarray:
        return render_view(model, cam, self.caster, lights, weights, self.settings, self.half_width,
                           self.shadow_offset, self.margin, edge_supersample=self.edge_supersample,
                           pixel_supersample=self.pixel_supersample)


def view_mask(gt_image: GtImage, ingest_dir: Path, entry: dict, cam_id: str) -> np.ndarray:
    """(H, W) bool garment mask of a test view: the ground truth's, else ingest's."""
    mask = gt_image(cam_id, "mask.png")
    return (mask > 127) if mask is not None else \
        cv2.imread(str(ingest_dir / entry["mask"]), cv2.IMREAD_GRAYSCALE) > 127


def pooled_psnr(acc) -> float:
    """PSNR of a pooled [sum of squared errors, count]."""
    return -10 * np.log10(max(acc[0] / acc[1], 1e-12))


def make_probe(capture, index: dict, ingest_dir: Path, cams_doc: dict, test_cams: list, gt_image: GtImage,
               render: ViewRender, max_cameras: int = 2):
    """A function model → {"test_psnr"}: the display-space PSNR over the garment of up to
    `max_cameras` test cameras under the static test patterns, rendered as the final evaluation
    renders them (its sub-pixel and silhouette supersampling); None without such shots."""
    test_patterns = set(capture.manifest.split.test_patterns)
    views = []
    for cam_id in test_cams:
        entry = index["cameras"][cam_id]
        shots = [sh for sh in entry["shots"] if sh["pattern"] in test_patterns and sh.get("time") is None]
        if not shots:
            continue
        array = np.load(ingest_dir / entry["array"], mmap_mode="r")
        mask = view_mask(gt_image, ingest_dir, entry, cam_id)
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
            preds = render(model, cam, lights, W)
            for pred, gt in zip(preds, gts):
                e = mse(to_display(pred), gt, mask)
                err, n = err + e[0], n + e[1]
        return {"test_psnr": float(-10 * np.log10(max(err / max(n, 1), 1e-12)))}

    return probe


class _Scores:
    """The pooled errors and per-view records of an evaluation."""

    def __init__(self):
        self.static_err, self.dyn_err = [0.0, 0], [0.0, 0]
        self.static_lin, self.dyn_lin = [0.0, 0], [0.0, 0]
        self.ssims, self.lpipss, self.per_mat = [], [], {}
        self.seq = {}
        self.views = []

    def add(self, cam_id, sh, pred, gt, mask, material, kinds, lp) -> tuple[np.ndarray, np.ndarray, bool]:
        """Score one rendered shot; returns its sRGB prediction, ground truth and whether it is
        a frame of the dynamic sequence."""
        pred_d, gt_d = to_display(pred), to_display(gt)
        dynamic = sh.get("time") is not None
        for acc, err in ((self.dyn_err if dynamic else self.static_err, mse(pred_d, gt_d, mask)),
                         (self.dyn_lin if dynamic else self.static_lin, mse(pred, gt, mask))):
            acc[0] += err[0]
            acc[1] += err[1]
        rec = {"camera": cam_id, "pattern": sh["pattern"], "time": sh.get("time"),
               "psnr": psnr(pred_d, gt_d, mask), "psnr_linear": psnr(pred, gt, mask)}
        if not dynamic:
            rec["ssim"] = ssim(pred_d, gt_d, mask)
            self.ssims.append(rec["ssim"])
            if lp.available:
                rec["lpips"] = lp(pred, gt, mask)
                self.lpipss.append(rec["lpips"])
            if material is not None:
                for mid in np.unique(material[mask]):
                    if mid == 0:
                        continue
                    sel = mask & (material == mid)
                    e = mse(pred_d, gt_d, sel)
                    acc_m = self.per_mat.setdefault(kinds.get(int(mid), str(int(mid))), [0.0, 0])
                    acc_m[0] += e[0]
                    acc_m[1] += e[1]
        else:
            self.seq.setdefault(cam_id, []).append((sh["time"], pred_d, gt_d, mask))
        self.views.append(rec)
        return pred_d, gt_d, dynamic

    def static_metrics(self) -> dict:
        metrics = {"nerf.psnr": pooled_psnr(self.static_err), "nerf.psnr_linear": pooled_psnr(self.static_lin),
                   "nerf.ssim": float(np.mean(self.ssims)),
                   "nerf.lpips": float(np.mean(self.lpipss)) if self.lpipss else None}
        for kind, (se, n) in self.per_mat.items():
            metrics[f"nerf.psnr.{kind}"] = -10 * np.log10(max(se / max(n, 1), 1e-12))
        return metrics

    def dynamic_metrics(self) -> dict:
        metrics = {"nerf.relight_psnr": pooled_psnr(self.dyn_err),
                   "nerf.relight_psnr_linear": pooled_psnr(self.dyn_lin)}
        flick, ratio = [], []
        for frames in self.seq.values():
            frames.sort(key=lambda f: f[0])
            f, r = flicker([f[1] for f in frames], [f[2] for f in frames], frames[0][3])
            flick.append(f)
            ratio.append(r)
        metrics["nerf.flicker"] = float(np.nanmean(flick))
        metrics["nerf.flicker_ratio"] = float(np.nanmean(ratio))
        return metrics


def metric_notes(cfg) -> str:
    return ("PSNR, SSIM, LPIPS and flicker on sRGB-encoded images of the linear renders "
            "clipped to [0, 1] (peak 1), over ground-truth garment pixels; *_linear: on the "
            "linear images; SSIM: Gaussian σ=1.5 window, mean over the mask dilated by 5 px"
            + (f"; each pixel the mean of {cfg.pixel_supersample}² sub-pixel rays"
               if cfg.pixel_supersample > 1 else "")
            + (f"; silhouette (sub-)pixels anti-aliased with {cfg.edge_supersample}² rays"
               if cfg.edge_supersample > 1 else ""))


def evaluate_views(model, capture, cfg, index: dict, ingest_dir: Path, cams_doc: dict, test_cams: list,
                   gt_image: GtImage, kinds: dict, render: ViewRender, renders: Path,
                   skip: Callable[[str, str], None]) -> tuple[dict, dict]:
    """Render every test camera under every test pattern and score it against the capture's
    shot; up to `cfg.render_previews` side-by-side previews (render | capture) go to `renders`.
    `kinds` names the ground truth's material ids; `skip(what, why)` reports a metric left out.
    Returns (metrics, the evaluation report)."""
    test_patterns = set(capture.manifest.split.test_patterns)
    metrics: dict = {}
    lp = Lpips()
    if not lp.available:
        skip("nerf.lpips", lp.reason)
    # Headline metrics on display-referred (sRGB-encoded) images, as nerfstudio and
    # instant-ngp report them; linear-light PSNR (`*_linear`) flatters a dark garment.
    scores = _Scores()
    previews = 0
    t_render, n_rendered = 0.0, 0
    for cam_id in test_cams:
        entry = index["cameras"][cam_id]
        cam = cams_doc["cameras"][cam_id]
        shots = np.load(ingest_dir / entry["array"], mmap_mode="r")
        eval_shots = [sh for sh in entry["shots"] if sh["pattern"] in test_patterns]
        if not eval_shots:
            continue
        mask = view_mask(gt_image, ingest_dir, entry, cam_id)
        material = gt_image(cam_id, "material.png")
        pats = [sh["pattern"] for sh in eval_shots]
        light_ids = pattern_lights(capture, pats)
        lights = LightTable.from_capture(capture, light_ids)
        W = pattern_matrix(capture, pats, light_ids)
        t0 = time.perf_counter()
        images = render(model, cam, lights, W)
        t_render += time.perf_counter() - t0
        n_rendered += len(pats)
        for sh, pred in zip(eval_shots, images):
            gt = np.asarray(shots[sh["index"]]).astype(np.float32) / 65535.0
            pred_d, gt_d, dynamic = scores.add(cam_id, sh, pred, gt, mask, material, kinds, lp)
            if previews < cfg.render_previews and (not dynamic or previews == cfg.render_previews - 1):
                side = np.concatenate([pred_d, gt_d], axis=1)
                cv2.imwrite(str(renders / f"{cam_id}_{sh['pattern']}.png"),
                            np.round(side[..., ::-1] * 255).astype(np.uint8))
                previews += 1
    if scores.static_err[1]:
        metrics.update(scores.static_metrics())
    else:
        skip("novel-view evaluation", "no test-camera shot under a static test pattern")
    if scores.dyn_err[1]:
        metrics.update(scores.dynamic_metrics())
    else:
        skip("nerf.relight_psnr", "the capture has no dynamic-lighting sequence on a test camera")
    if n_rendered:
        metrics["nerf.eval_render_ms_per_image"] = 1000 * t_render / n_rendered
    report = {"views": scores.views, "lpips_variant": lp.variant or None, "metric_notes": metric_notes(cfg)}
    return metrics, report


def summary_line(metrics: dict) -> str:
    """The headline metrics as the stage prints them."""
    return ", ".join(f"{k.split('.', 1)[1]} {v:.3f}" for k, v in metrics.items() if k in HEADLINE and v is not None)
