"""What a garment-field training run is assembled from: the compute device, the camera and
pattern split, the shell scales, the training settings and the field's spec from the stage
config, the swatch-photo codes that initialise the materials, the lights of the dynamic
sequence (temporal smoothness), the normals stage's maps (normal agreement) and what a
checkpoint records for rendering. Plain functions over the capture, the config and arrays;
torch loads with this module."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .data import LightTable
from .field import FieldSpec
from .train import TrainSettings

SETTINGS_KEYS = ("steps", "batch_rays", "patch", "samples", "shell_rel", "mesh_guided", "uniform_samples", "lr",
                 "lr_grid", "lr_final_ratio", "loss_space", "w_opacity", "w_distortion", "w_texture", "w_normals",
                 "w_temporal", "w_assign_entropy", "w_regions", "w_saturation", "seed", "checkpoint_every", "mixed_precision")


def train_device(device: str) -> str:
    """"cuda" when asked for, or with "auto" when CUDA is available; else "cpu"."""
    if device == "cuda" or (device == "auto" and torch.cuda.is_available()):
        return "cuda"
    return "cpu"


def camera_split(capture, cams_doc: dict, index: dict) -> tuple[list, list, list]:
    """(registered, training, test) camera ids: the posed cameras ingest has shots of, split by
    the manifest's test cameras."""
    split = capture.manifest.split
    registered = [c for c, v in cams_doc["cameras"].items() if v.get("registered", True) and c in index["cameras"]]
    train_cams = [c for c in registered if c not in split.test_cameras]
    test_cams = [c for c in split.test_cameras if c in registered]
    return registered, train_cams, test_cams


def training_patterns(capture) -> list:
    """The patterns of the training shots, in manifest order."""
    shot_patterns = {s.pattern for s in capture.manifest.shots if capture.is_training_shot(s)}
    return [p for p in capture.patterns if p in shot_patterns]


def white_patterns(capture) -> list:
    """The patterns whose every light is white (a scalar weight or equal RGB weights), in
    manifest order: their shots show the garment's own colour."""
    out = []
    for p in capture.manifest.patterns:
        ws = list(p.weights.values())
        if ws and all(not isinstance(w, (list, tuple)) or max(w) - min(w) <= 1e-6 for w in ws):
            out.append(p.id)
    return out


def training_shot_filter(capture):
    """A function (camera id, ingest shot entry) → whether that shot is a training shot."""
    shots = {(s.camera, s.pattern): s for s in capture.manifest.shots}

    def is_training(cam_id, shot):
        return capture.is_training_shot(shots.get((cam_id, shot["pattern"]))) if (cam_id, shot["pattern"]) in shots else False

    return is_training


def shell_scales(cfg, diagonal: float) -> tuple[float, float, float]:
    """(shell half-width, shadow-ray offset, bounding-box margin) in scene units for a mesh of
    bounding-box `diagonal`."""
    return cfg.shell_rel * diagonal, cfg.shadow_offset_rel * diagonal, 0.02 * diagonal


def settings_from_config(cfg, device: str) -> TrainSettings:
    return TrainSettings(**{k: getattr(cfg, k) for k in SETTINGS_KEYS}, device=device)


def field_spec(cfg, caster, half_width: float, margin: float, material_ids: list, n_patterns: int) -> FieldSpec:
    """The field's architecture from the stage config, its box the mesh's plus `margin`, its
    density bias set for the shell's half-width."""
    return FieldSpec(bbox_min=(caster.bbox_min - margin).tolist(), bbox_max=(caster.bbox_max + margin).tolist(),
                     n_materials=len(material_ids), encoding=cfg.encoding, levels=cfg.levels, features=cfg.features,
                     log2_table=cfg.log2_table, base_resolution=cfg.base_resolution,
                     max_resolution=cfg.max_resolution, frequencies=cfg.frequencies, hidden=cfg.hidden,
                     geo_features=cfg.geo_features, material_dim=cfg.material_dim, sh_degree=cfg.sh_degree,
                     density_bias=float(np.log(4.0 / (2.0 * half_width))),
                     max_displacement=float(cfg.max_displacement_rel * caster.diagonal),
                     displacement_resolution=cfg.displacement_resolution,
                     use_lighting=cfg.use_lighting, use_material=cfg.use_material, material_names=material_ids,
                     appearance_codes=n_patterns if cfg.appearance_codes else 0)


def render_extra(cfg, half_width: float, shadow_offset: float, margin: float, material_ids: list,
                 frame: dict) -> dict:
    """What a checkpoint keeps beside the weights for rendering (`model_io.load_model`'s extra)."""
    return {"half_width": half_width, "samples": cfg.samples, "mesh_guided": cfg.mesh_guided,
            "uniform_samples": cfg.uniform_samples, "shadow_offset": shadow_offset, "bbox_margin": margin,
            "materials": material_ids, "frame": frame, "normal_smoothing": cfg.normal_smoothing,
            "edge_supersample": cfg.edge_supersample, "pixel_supersample": cfg.pixel_supersample}


def swatch_codes(paths: list, dim: int, seed: int = 0) -> torch.Tensor:
    """The small fixed swatch encoder: per swatch photo, linear colour mean and spread, texture
    energy (gradient magnitude) at two scales and chroma, whitened across the materials and
    projected to `dim` by a seeded random matrix. Missing swatches get zeros."""
    import cv2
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


def dynamic_lights(capture) -> LightTable | None:
    """The moving light of each frame of the dynamic-lighting sequence (its spot, else its
    pattern's first light), in time order, each once; None with fewer than two."""
    dyn = sorted((s.time, s.pattern) for s in capture.manifest.shots if s.time is not None)
    ids = []
    for _, p in dyn:
        moving = [lid for lid in capture.patterns[p].weights if lid.startswith("spot")] or \
                 list(capture.patterns[p].weights)[:1]
        if moving and moving[0] not in ids:
            ids.append(moving[0])
    return LightTable.from_capture(capture, ids) if len(ids) >= 2 else None


def load_normal_maps(index_path: Path, cams: list) -> dict | None:
    """Camera → (world normals (H, W, 3), confidence (H, W)) float32 from the normals stage's
    `index.json` at `index_path`, for the cameras it lists (confidence 1 where it has none);
    None when it lists none of `cams`."""
    listing = json.loads(index_path.read_text()).get("cameras", {})
    out = {}
    for cam in cams:
        files = listing.get(cam)
        if not files:
            continue
        folder = index_path.parent
        n = np.load(folder / files["world"]).astype(np.float32)
        c = np.load(folder / files["confidence"]).astype(np.float32) if "confidence" in files else \
            np.ones(n.shape[:2], np.float32)
        out[cam] = (n, c)
    return out or None
