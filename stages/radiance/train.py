"""Training-set assembly, the training loop (resumable, deterministic for a seed on the CPU)
and full-view rendering."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from ..raycast import MeshCaster, view_rays
from .data import LightTable
from .field import GarmentField, pattern_colours

CHECKPOINT_FORMAT = 1


@dataclass
class TrainData:
    """Every training ray (mesh hit in a training camera) with its labels."""

    origins: torch.Tensor
    dirs: torch.Tensor
    t_hit: torch.Tensor
    normals: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    vis: torch.Tensor
    """(R, L) visibility of each training light (shadow rays against the mesh)."""
    targets: torch.Tensor
    """(R, P, 3) float16 linear colour under each training pattern."""
    valid: torch.Tensor
    """(R, P) bool: the camera has a training shot of the pattern."""
    mask: torch.Tensor
    """(R,) float: the ingest mask says garment."""
    ray_cam: torch.Tensor
    ray_pix: torch.Tensor
    cam_offset: torch.Tensor
    cam_w: torch.Tensor
    cam_h: torch.Tensor
    pixel_map: torch.Tensor
    """Concatenated per-camera (H·W) maps pixel → ray id or −1 (for patch batches)."""
    weights: torch.Tensor
    """(P, L, 3) pattern weights over the training lights."""
    lights: LightTable
    patterns: list
    side: torch.Tensor | None = None
    """(R,) uint8: 1 where the ray sees the back of its mesh face (`MeshCaster.side`)."""
    ps_normals: torch.Tensor | None = None
    ps_conf: torch.Tensor | None = None
    regions: torch.Tensor | None = None
    """(R,) int64 material index of each ray's pixel from the capture's regions, −1 unknown."""
    region_conf: torch.Tensor | None = None
    """(R,) float confidence of that label in [0, 1]."""

    @property
    def n_rays(self) -> int:
        return self.origins.shape[0]


def build_training_set(cams_doc: dict, index: dict, ingest_dir: Path, caster: MeshCaster, train_cams: list,
                       train_patterns: list, lights: LightTable, shadow_offset: float, bbox_margin: float,
                       weights: np.ndarray, normals: dict | None = None, is_training=None,
                       progress=lambda it, **k: it) -> TrainData:
    cols = {k: [] for k in ("origins", "dirs", "t", "normal", "near", "far", "vis", "targets", "valid", "mask",
                            "cam", "pix", "side", "ps_n", "ps_c")}
    offsets, widths, heights, maps = [], [], [], []
    total = 0
    pcol = {p: k for k, p in enumerate(train_patterns)}
    for ci, cam_id in enumerate(progress(train_cams, desc="rays")):
        cam = cams_doc["cameras"][cam_id]
        entry = index["cameras"][cam_id]
        w, h = int(cam["width"]), int(cam["height"])
        rays = view_rays(cam, caster)
        pix, origins, dirs = rays["pix"], rays["origins"], rays["dirs"]
        shots = np.load(ingest_dir / entry["array"], mmap_mode="r")
        targets = np.zeros((len(pix), len(train_patterns), 3), np.float16)
        valid = np.zeros((len(pix), len(train_patterns)), bool)
        seen = set()
        for shot in entry["shots"]:
            p = shot["pattern"]
            if p not in pcol or p in seen or (is_training is not None and not is_training(cam_id, shot)):
                continue
            seen.add(p)
            img = np.asarray(shots[shot["index"]]).reshape(-1, 3)[pix]
            targets[:, pcol[p]] = (img.astype(np.float32) / 65535.0).astype(np.float16)
            valid[:, pcol[p]] = True
        mask = cv2.imread(str(ingest_dir / entry["mask"]), cv2.IMREAD_GRAYSCALE).reshape(-1)[pix] > 127
        points = origins + rays["t"][:, None] * dirs
        vis = caster.visibility(points, rays["normal"], lights.pos, lights.is_point, shadow_offset)
        near, far = caster.near_far(origins, dirs, bbox_margin)
        cols["origins"].append(origins); cols["dirs"].append(dirs); cols["t"].append(rays["t"])
        cols["normal"].append(rays["normal"]); cols["near"].append(near); cols["far"].append(far)
        cols["vis"].append(vis.astype(np.float16)); cols["targets"].append(targets); cols["valid"].append(valid)
        cols["mask"].append(mask); cols["cam"].append(np.full(len(pix), ci)); cols["pix"].append(pix)
        cols["side"].append(rays["side"])
        if normals is not None:
            n_img, c_img = normals.get(cam_id, (None, None))
            if n_img is None:
                cols["ps_n"].append(np.zeros((len(pix), 3), np.float32)); cols["ps_c"].append(np.zeros(len(pix), np.float32))
            else:
                cols["ps_n"].append(n_img.reshape(-1, 3)[pix].astype(np.float32))
                cols["ps_c"].append(c_img.reshape(-1)[pix].astype(np.float32))
        pmap = np.full(w * h, -1, np.int64)
        pmap[pix] = total + np.arange(len(pix))
        offsets.append(sum(len(m) for m in maps)); widths.append(w); heights.append(h); maps.append(pmap)
        total += len(pix)

    def cat(key, dtype):
        return torch.from_numpy(np.concatenate(cols[key]).astype(dtype))

    data = TrainData(origins=cat("origins", np.float32), dirs=cat("dirs", np.float32), t_hit=cat("t", np.float32),
                     normals=cat("normal", np.float32), near=cat("near", np.float32), far=cat("far", np.float32),
                     vis=cat("vis", np.float16), targets=cat("targets", np.float16), valid=cat("valid", bool),
                     mask=cat("mask", np.float32), ray_cam=cat("cam", np.int64), ray_pix=cat("pix", np.int64),
                     cam_offset=torch.tensor(offsets), cam_w=torch.tensor(widths), cam_h=torch.tensor(heights),
                     pixel_map=torch.from_numpy(np.concatenate(maps)),
                     weights=torch.from_numpy(weights),
                     lights=lights, patterns=list(train_patterns), side=cat("side", np.uint8))
    if normals is not None:
        data.ps_normals, data.ps_conf = cat("ps_n", np.float32), cat("ps_c", np.float32)
    return data


@dataclass
class TrainSettings:
    steps: int = 2000
    batch_rays: int = 4096
    patch: int = 4
    samples: int = 4
    shell_rel: float = 0.0005
    mesh_guided: bool = True
    uniform_samples: int = 48
    lr: float = 5e-3
    lr_grid: float = 2e-2
    lr_final_ratio: float = 0.1
    loss_space: str = "srgb"
    w_opacity: float = 0.01
    w_distortion: float = 1e-3
    w_texture: float = 0.1
    w_normals: float = 0.02
    w_temporal: float = 0.01
    w_assign_entropy: float = 1e-3
    w_regions: float = 0.0
    """Weight of the cross-entropy of the material assignment against the region labels."""
    w_saturation: float = 0.0
    """Weight of the penalty on the appearance head's raw outputs beyond ±`saturation_bound`."""
    saturation_bound: float = 4.0
    seed: int = 0
    checkpoint_every: int = 200
    device: str = "cpu"
    mixed_precision: bool = True
    dynamic_lights: dict | None = None
    """Positions/intensities (torch dict) of the dynamic-sequence lights in time order, for the
    temporal smoothness term (labels only: no test image is used)."""
    log: list = field(default_factory=list)


def _lr_factor(step: int, steps: int, final: float) -> float:
    warm = min(1.0, (step + 1) / 50.0)
    return warm * final ** (step / max(steps, 1))


def make_optimizer(model: GarmentField, s: TrainSettings) -> torch.optim.Optimizer:
    # The displacement grid (`disp_encoder.`) learns at the MLPs' rate: at the hash tables' rate
    # a late jump of the surface cost one `small` run 1.5 dB (velvet 35.5 → 24.2 dB).
    tables = ("encoder.", "surface_grid.")
    grid = [p for n, p in model.named_parameters() if n.startswith(tables)]
    rest = [p for n, p in model.named_parameters() if not n.startswith(tables)]
    groups = [{"params": rest, "lr": s.lr, "base_lr": s.lr}]
    if grid:
        groups.append({"params": grid, "lr": s.lr_grid, "base_lr": s.lr_grid, "eps": 1e-15})
    return torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15)


def sample_patches(data: TrainData, n_patches: int, p: int, gen: torch.Generator):
    """Random p×p pixel patches anchored at training rays: ids (n, p, p) (−1 = no ray there)."""
    r0 = torch.randint(0, data.n_rays, (n_patches,), generator=gen)
    cam = data.ray_cam[r0]
    pix = data.ray_pix[r0]
    w, h = data.cam_w[cam], data.cam_h[cam]
    i, j = pix // w, pix % w
    d = torch.arange(p)
    ii = i[:, None, None] + d[None, :, None]
    jj = j[:, None, None] + d[None, None, :]
    inside = (ii < h[:, None, None]) & (jj < w[:, None, None])
    flat = (data.cam_offset[cam][:, None, None] + ii * w[:, None, None] + jj)
    flat = torch.where(inside, flat, torch.zeros_like(flat))
    ids = torch.where(inside, data.pixel_map[flat.clamp(max=data.pixel_map.numel() - 1)], torch.full_like(flat, -1))
    return ids


def ray_batch(data: TrainData, ids: torch.Tensor, device) -> dict:
    return {"origins": data.origins[ids].to(device), "dirs": data.dirs[ids].to(device),
            "t_hit": data.t_hit[ids].to(device), "normals": data.normals[ids].to(device),
            "near": data.near[ids].to(device), "far": data.far[ids].to(device)}


def forward_rays(model: GarmentField, rays: dict, vis: torch.Tensor, lights: dict, weights: torch.Tensor,
                 s: TrainSettings, half_width: float, jitter: bool, gen=None, code_override=None,
                 early_stop: float = 0.0) -> dict:
    """Colours (R, P, 3) of the rays under P patterns, and the intermediate quantities."""
    n = s.samples if s.mesh_guided else s.uniform_samples
    march = model.march(rays, n, half_width, jitter, s.mesh_guided, gen, early_stop)
    surf = model.surface(rays, march, code_override)
    if model.spec.use_lighting:
        resp = model.responses(rays, march, surf, lights, vis)
        colours = pattern_colours(resp["total"].float(), weights)
    else:
        resp = None
        c = model.unlit_colour(rays, march, surf, weights.shape[0]).float()
        colours = c if c.dim() == 3 else c[:, None, :].expand(-1, weights.shape[0], 3)
    return {"march": march, "surf": surf, "resp": resp, "colours": colours}


def srgb_tone(x: torch.Tensor) -> torch.Tensor:
    """The sRGB encoding, differentiable and safe everywhere: negative values clamp to 0, and above
    1 it continues with its slope at 1 (0.4396) so that highlights still get a gradient."""
    x = x.clamp(min=0.0)
    curve = 1.055 * x.clamp(0.0031308, 1.0) ** (1 / 2.4) - 0.055
    low = 12.92 * x
    return torch.where(x <= 0.0031308, low, torch.where(x <= 1.0, curve, 1.0 + 0.4396 * (x - 1.0)))


def saturation_penalty(logits: torch.Tensor, bound: float) -> torch.Tensor:
    """Mean squared excess of the appearance head's raw outputs beyond ±`bound`. A sigmoid's
    slope past ±4 is under 0.018 (7 % of its slope at 0): a head output driven there stops
    learning, and every point whose features map there is stuck with it."""
    over = (logits.float().abs() - bound).clamp(min=0.0)
    return (over * over).mean()


def training_step(model, data: TrainData, s: TrainSettings, gen, half_width: float, lights_t: dict, weights_t):
    dev = s.device
    p = max(1, s.patch)
    ids = sample_patches(data, max(1, s.batch_rays // (p * p)), p, gen)
    valid_px = ids >= 0
    flat = ids[valid_px]
    rays = ray_batch(data, flat, dev)
    vis = data.vis[flat].to(dev).float()
    use_amp = dev.startswith("cuda") and s.mixed_precision
    with torch.autocast(device_type="cuda", dtype=torch.float16, enabled=use_amp):
        out = forward_rays(model, rays, vis, lights_t, weights_t, s, half_width, True, gen)
    pred = out["colours"].float()
    target = data.targets[flat].to(dev).float()
    if s.loss_space == "srgb":
        pred, target = srgb_tone(pred), srgb_tone(target)
    valid = data.valid[flat].to(dev)
    vm = valid[..., None].float()
    mse = ((pred - target) ** 2 * vm).sum() / (vm.sum() * 3).clamp(min=1)
    losses = {"recon": mse}
    acc = out["march"]["acc"].float()
    mask = data.mask[flat].to(dev)
    losses["opacity"] = s.w_opacity * F.binary_cross_entropy(acc.clamp(1e-5, 1 - 1e-5), mask)
    if out["march"]["weights"] is not None and s.w_distortion > 0:
        w = out["march"]["weights"].float()
        t = out["march"]["t"] / half_width
        dist = (w[:, :, None] * w[:, None, :] * (t[:, :, None] - t[:, None, :]).abs()).sum((1, 2))
        losses["distortion"] = s.w_distortion * dist.mean()
    if p > 1 and s.w_texture > 0:
        # Texture statistics on p×p patches: match image gradients (finite differences) and the
        # per-patch standard deviation of every pattern's colours.
        np_, P = ids.shape[0], pred.shape[1]
        full_p = torch.zeros(np_, p, p, P, 3, device=dev)
        full_t = torch.zeros_like(full_p)
        full_v = torch.zeros(np_, p, p, P, 1, device=dev)
        vp = valid_px.to(dev)
        full_p[vp], full_t[vp], full_v[vp] = pred, target, vm
        gx = (full_v[:, :, 1:] * full_v[:, :, :-1])
        gy = (full_v[:, 1:] * full_v[:, :-1])
        dxp, dxt = full_p[:, :, 1:] - full_p[:, :, :-1], full_t[:, :, 1:] - full_t[:, :, :-1]
        dyp, dyt = full_p[:, 1:] - full_p[:, :-1], full_t[:, 1:] - full_t[:, :-1]
        grad = ((dxp - dxt).abs() * gx).sum() / (gx.sum() * 3).clamp(min=1) + \
            ((dyp - dyt).abs() * gy).sum() / (gy.sum() * 3).clamp(min=1)
        cnt = full_v.sum((1, 2)).clamp(min=1)
        def std(x):
            mu = (x * full_v).sum((1, 2)) / cnt
            return torch.sqrt(((x - mu[:, None, None]) ** 2 * full_v).sum((1, 2)) / cnt + 1e-8)
        full_patch = (full_v.sum((1, 2)) >= p * p).float()
        stats = ((std(full_p) - std(full_t)).abs() * full_patch).sum() / (full_patch.sum() * 3).clamp(min=1)
        losses["texture"] = s.w_texture * (grad + stats)
    if data.ps_normals is not None and s.w_normals > 0:
        n_ps = data.ps_normals[flat].to(dev)
        conf = data.ps_conf[flat].to(dev)
        cos = (out["surf"]["normal"].float() * n_ps).sum(-1)
        losses["normals"] = s.w_normals * (conf * (1 - cos)).sum() / conf.sum().clamp(min=1)
    if s.dynamic_lights is not None and s.w_temporal > 0 and model.spec.use_lighting:
        dl = s.dynamic_lights
        nt = dl["pos"].shape[0]
        if nt >= 2:
            k = int(torch.randint(0, nt - 1, (1,), generator=gen))
            sub = slice(0, min(512, flat.numel()))
            pair = {key: v[k:k + 2] for key, v in dl.items()}
            r_sub = {key: v[sub] for key, v in rays.items()}
            m_sub = {key: (v[sub] if torch.is_tensor(v) else v) for key, v in out["march"].items()}
            s_sub = {key: v[sub] for key, v in out["surf"].items()}
            resp = model.responses(r_sub, m_sub, s_sub, pair, torch.ones(r_sub["dirs"].shape[0], 2, device=dev))
            ind = resp["indirect"].float() / pair["intensity"][None].clamp(min=1e-6)
            losses["temporal"] = s.w_temporal * ((ind[:, 1] - ind[:, 0]) ** 2).mean() / (ind.detach().mean() ** 2 + 1e-6)
    if data.regions is not None and s.w_regions > 0 and model.spec.use_material:
        lab = data.regions[flat].to(dev)
        known = lab >= 0
        if bool(known.any()):
            a = out["surf"]["assign"].float()[known]
            conf = data.region_conf[flat].to(dev)[known]
            nll = -torch.log(a.gather(1, lab[known, None])[:, 0].clamp(min=1e-6))
            losses["regions"] = s.w_regions * (conf * nll).sum() / conf.sum().clamp(min=1e-6)
    if model.spec.use_material and s.w_assign_entropy > 0:
        a = out["surf"]["assign"].float()
        losses["assign_entropy"] = s.w_assign_entropy * -(a * torch.log(a.clamp(min=1e-8))).sum(-1).mean()
    if s.w_saturation > 0 and "logits" in out["surf"]:
        losses["saturation"] = s.w_saturation * saturation_penalty(out["surf"]["logits"], s.saturation_bound)
    total = sum(losses.values())
    return total, losses, mse


def psnr_from_mse(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


def train(model: GarmentField, data: TrainData, s: TrainSettings, half_width: float, resume: Path | None = None,
          progress=lambda it, **k: it, stop_after: int | None = None, meta: dict | None = None,
          probe=None, probe_every: int = 0) -> dict:
    """Train for `s.steps` steps. With `resume`, a checkpoint there (same `meta`) is continued and
    a new one is written every `checkpoint_every` steps; `stop_after` simulates an interruption.
    With `probe` (model → dict of figures) and `probe_every` > 0, the model is probed every that
    many steps and after the last: `curve` holds {step, seconds, **figures}, seconds being the
    training time so far (the probes' own time is not counted)."""
    dev = s.device
    model.to(dev)
    opt = make_optimizer(model, s)
    scaler = torch.amp.GradScaler("cuda", enabled=dev.startswith("cuda") and s.mixed_precision)
    gen = torch.Generator().manual_seed(s.seed)
    lights_t = data.lights.torch(dev)
    weights_t = data.weights.to(dev)
    start, elapsed, history, curve = 0, 0.0, [], []
    if resume is not None and (resume / "train_state.pt").is_file():
        state = torch.load(resume / "train_state.pt", weights_only=True, map_location=dev)
        if state.get("meta") == json.dumps(meta or {}, sort_keys=True):
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            gen.set_state(state["generator"])
            start, elapsed, history = int(state["step"]), float(state["elapsed"]), json.loads(state["history"])
            curve = json.loads(state.get("curve", "[]"))
    if start == 0:
        with torch.no_grad():  # exposure: match the mean brightness of a first batch
            ids = sample_patches(data, 256, 1, torch.Generator().manual_seed(s.seed + 1)).reshape(-1)
            ids = ids[ids >= 0]
            out = forward_rays(model, ray_batch(data, ids, dev), data.vis[ids].to(dev).float(), lights_t, weights_t,
                               s, half_width, False)
            tgt = data.targets[ids].float()[data.valid[ids]].mean()
            prd = out["colours"].float().cpu()[data.valid[ids]].mean()
            if prd > 0 and tgt > 0:
                model.log_exposure.fill_(float(torch.log(tgt / prd)))
    t0 = time.perf_counter()
    model.train()
    for step in progress(range(start, s.steps), total=s.steps - start, desc="training"):
        f = _lr_factor(step, s.steps, s.lr_final_ratio)
        for g in opt.param_groups:
            g["lr"] = g["base_lr"] * f
        total, losses, mse = training_step(model, data, s, gen, half_width, lights_t, weights_t)
        opt.zero_grad(set_to_none=True)
        scaler.scale(total).backward()
        scaler.step(opt)
        scaler.update()
        if step % 50 == 0 or step == s.steps - 1:
            history.append({"step": step + 1, "seconds": elapsed + time.perf_counter() - t0,
                            "train_psnr": psnr_from_mse(float(mse.detach())),
                            **{k: float(v.detach()) for k, v in losses.items()}})
        done = step + 1
        if probe is not None and probe_every > 0 and (done % probe_every == 0 or done == s.steps):
            paused = time.perf_counter()
            figures = probe(model)
            model.train()
            curve.append({"step": done, "seconds": elapsed + paused - t0, **figures})
            t0 += time.perf_counter() - paused  # the probe's time is not training time
        if resume is not None and (done % s.checkpoint_every == 0 or (stop_after is not None and done == stop_after)):
            resume.mkdir(parents=True, exist_ok=True)
            state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
                     "step": done, "elapsed": elapsed + time.perf_counter() - t0, "history": json.dumps(history),
                     "curve": json.dumps(curve),
                     "meta": json.dumps(meta or {}, sort_keys=True)}
            torch.save(state, resume / "train_state.tmp")
            (resume / "train_state.tmp").replace(resume / "train_state.pt")
        if stop_after is not None and done >= stop_after:
            raise KeyboardInterrupt(f"stopped after step {done} (simulated interruption)")
    model.eval()
    return {"seconds": elapsed + time.perf_counter() - t0, "history": history, "resumed_from": start, "curve": curve}


@torch.no_grad()
def strongest_material(model: GarmentField, data: TrainData, s: TrainSettings, half_width: float,
                       n_rays: int = 16384) -> tuple[torch.Tensor, torch.Tensor]:
    """(ray ids, index of the strongest material code at each) for a seeded subsample of the
    training rays: how the learned assignment splits the garment into regions."""
    model.eval()
    ids = torch.randperm(data.n_rays, generator=torch.Generator().manual_seed(s.seed))[:n_rays]
    rays = ray_batch(data, ids, s.device)
    n = s.samples if s.mesh_guided else s.uniform_samples
    march = model.march(rays, n, half_width, False, s.mesh_guided)
    return ids, model.materials(march["h"])[0].argmax(-1).cpu()


@torch.no_grad()
def render_view(model: GarmentField, cam: dict, caster: MeshCaster, lights: LightTable, weights: np.ndarray,
                s: TrainSettings, half_width: float, shadow_offset: float, bbox_margin: float,
                chunk: int = 32768, code_override=None, early_stop: float = 1e-4,
                edge_supersample: int = 0, pixel_supersample: int = 1) -> np.ndarray:
    """Linear images (P, H, W, 3) of a camera under P patterns (weights (P, L, 3) over `lights`).
    With `pixel_supersample` k > 1 each pixel is the mean of k×k rays through the centres of a
    stratified grid of sub-pixel squares (a camera pixel integrates light over its area). With
    `edge_supersample` > 1 the (sub-)pixels along the mesh's silhouette are scaled by the share of
    them the mesh covers (`raycast.silhouette_coverage`): anti-aliased edges, as a camera sees them."""
    k = max(1, int(pixel_supersample))
    grid = (np.arange(k) + 0.5) / k - 0.5  # k = 1: the pixel centre, footprint the whole pixel
    total = sum(_render_rays(model, cam, caster, lights, weights, s, half_width, shadow_offset, bbox_margin, chunk,
                             code_override, early_stop, edge_supersample, (float(dx), float(dy)), 1.0 / k)
                for dy in grid for dx in grid)
    return total / (k * k)


def _render_rays(model, cam, caster, lights, weights, s, half_width, shadow_offset, bbox_margin, chunk, code_override,
                 early_stop, edge_supersample, offset, footprint) -> np.ndarray:
    """`render_view` of the rays through the sub-pixel squares of side `footprint` at `offset`."""
    w, h = int(cam["width"]), int(cam["height"])
    rays_np = view_rays(cam, caster, edge_supersample, offset, footprint)
    pix = rays_np["pix"]
    out = np.zeros((weights.shape[0], w * h, 3), np.float32)
    if len(pix) == 0:
        return out.reshape(-1, h, w, 3)
    origins, dirs = rays_np["origins"], rays_np["dirs"]
    points = origins + rays_np["t"][:, None] * dirs
    vis = caster.visibility(points, rays_np["normal"], lights.pos, lights.is_point, shadow_offset)
    near, far = caster.near_far(origins, dirs, bbox_margin)
    dev = s.device
    lt = lights.torch(dev)
    wt = torch.from_numpy(weights).to(dev)
    model.eval()
    for a in range(0, len(pix), chunk):
        sl = slice(a, a + chunk)
        rays = {"origins": torch.from_numpy(origins[sl]).float().to(dev),
                "dirs": torch.from_numpy(dirs[sl]).float().to(dev),
                "t_hit": torch.from_numpy(rays_np["t"][sl]).float().to(dev),
                "normals": torch.from_numpy(rays_np["normal"][sl]).float().to(dev),
                "near": torch.from_numpy(near[sl]).float().to(dev), "far": torch.from_numpy(far[sl]).float().to(dev)}
        res = forward_rays(model, rays, torch.from_numpy(vis[sl]).to(dev), lt, wt, s, half_width, False,
                           code_override=code_override, early_stop=early_stop)
        colours = res["colours"].float().cpu().numpy() * rays_np["coverage"][sl, None, None]
        out[:, pix[sl]] = colours.transpose(1, 0, 2)
    return out.reshape(-1, h, w, 3)
