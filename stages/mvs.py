"""Multi-view stereo core of the mesh stage, usable without the pipeline.

Everything works on undistorted pinhole views (`View`): the mesh stage undistorts the shots with
OpenCV first. Pixel convention is OpenCV's (the first pixel's centre at 0, 0); `R`, `t` map world
to camera (x right, y down, z forward); depth is the camera z coordinate, 0 where invalid.

The pieces, in the order the stage uses them:
- `visual_hull`: carve a voxel grid with the masks;
- `hull_depth_bounds`: per pixel, where the ray enters and leaves the hull;
- `plane_sweep`: depth hypotheses offset from the hull's front surface (a sweep of surfaces
  parallel to the hull, rather than fronto-parallel planes), scored by windowed ZNCC against
  neighbouring views, best-k aggregated, winner-take-all with parabolic sub-step refinement;
- `consistency_filter`: keep depths that agree with neighbouring views' depth maps;
- `fuse_tsdf`: integrate the filtered depth maps into an open3d TSDF and extract a mesh;
- `clean_mesh`, `decimate`: pymeshlab clean-up and quadric decimation;
- `hull_side_walls`: which pixels enter the hull through a side wall (not a cap);
- `hull_wall_fill`: the hull's walls where the fused mesh leaves garment pixels unseen;
- `sample_surface`, `surface_distances`: point sampling and Chamfer / F-score for evaluation.

Torch runs the numeric loops on `default_device()` (CUDA when present, else the CPU).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


def default_device(prefer: str = "auto") -> torch.device:
    """`cuda` when asked for or available under `auto`, else `cpu`."""
    if prefer == "cuda" or (prefer == "auto" and torch.cuda.is_available()):
        return torch.device("cuda")
    return torch.device("cpu")


@dataclass
class View:
    """One undistorted pinhole view: intrinsics, world-to-camera pose, image size, and optional
    image (H, W, C float32) and mask (H, W bool)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    image: np.ndarray | None = None
    mask: np.ndarray | None = None

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def axis(self) -> np.ndarray:
        """Optical axis (unit, world frame)."""
        return self.R[2]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depth (N,) of world points (N, 3)."""
        pc = points @ self.R.T + self.t
        z = pc[:, 2]
        safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
        uv = (pc[:, :2] / safe[:, None]) @ self.K[:2, :2].T + self.K[:2, 2]
        return uv, z


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) under the pixel-centre convention
    (u' = (u + 0.5) sx - 0.5)."""
    out = np.array(K, dtype=np.float64).copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def select_sources(views: list[View], ref: int, count: int, min_angle_deg: float = 3.0,
                   max_angle_deg: float = 60.0, target: np.ndarray | None = None) -> list[int]:
    """Indices of the `count` views whose viewing direction (towards `target`, default the
    point nearest to the optical axes' origins) is closest in angle to the reference's, between
    `min_angle_deg` (too small a baseline) and `max_angle_deg` (too oblique)."""
    centres = np.array([v.center for v in views])
    if target is None:
        target = centres.mean(axis=0)
    dirs = target[None] - centres
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    cos = np.clip(dirs @ dirs[ref], -1.0, 1.0)
    angles = np.degrees(np.arccos(cos))
    order = [int(i) for i in np.argsort(angles, kind="stable")
             if i != ref and min_angle_deg <= angles[i] <= max_angle_deg]
    return order[:count]


# -- visual hull --------------------------------------------------------------------------------


@dataclass
class Hull:
    """A boolean voxel grid (D, H, W) = (z, y, x) over an axis-aligned box; voxel centres at
    `lo + (index + 0.5) * voxel`."""

    occupancy: np.ndarray
    lo: np.ndarray
    voxel: float

    @property
    def hi(self) -> np.ndarray:
        return self.lo + self.voxel * np.array(self.occupancy.shape[::-1], dtype=np.float64)

    def occupied_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box (lo, hi) around the occupied voxels."""
        idx = np.argwhere(self.occupancy)
        if len(idx) == 0:
            return self.lo.copy(), self.hi.copy()
        zyx_lo, zyx_hi = idx.min(axis=0), idx.max(axis=0) + 1
        return self.lo + self.voxel * zyx_lo[::-1], self.lo + self.voxel * zyx_hi[::-1]


def visual_hull(views: list[View], lo: np.ndarray, hi: np.ndarray, resolution: int,
                device: torch.device | None = None, min_seen: float = 0.2, max_reject: int = 0,
                holes: list[np.ndarray | None] | None = None, max_hole_reject: int = 0) -> Hull:
    """Carve the box [lo, hi] (longest side split into `resolution` voxels) with the views'
    masks: a voxel stays when at most `max_reject` of the views that see it (in front, inside
    their image) have it outside their mask, and at least a `min_seen` fraction of the views (and
    2) see it, so that space outside most frusta is not left standing. A `max_reject` of 1 or more
    keeps what one view's mask wrongly leaves out (a dark inside of a collar taken for
    background) at the price of a looser hull where only that many views carve; never beyond the
    box of the voxels no view carves, so the hull's extent is the strict one.

    With `holes` (per view, background its mask encloses, e.g. `enclosed_holes`, or None) a
    voxel in a view's hole is weaker evidence: it stays while at most `max_reject` views have it
    in their outer background and at most max(`max_hole_reject`, `max_reject`) views (the outer
    ones included) have it outside their mask. The inside of a collar seen from above lies in a hole of every upper
    view; a gap between columns that most views see through is still carved."""
    device = device or default_device()
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    voxel = float((hi - lo).max() / resolution)
    dims = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 1)  # x, y, z
    zs, ys, xs = (torch.arange(n, dtype=torch.float32, device=device) for n in dims[::-1])
    gz, gy, gx = torch.meshgrid(zs, ys, xs, indexing="ij")
    pts = torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)
    pts = (pts + 0.5) * voxel + torch.as_tensor(lo, dtype=torch.float32, device=device)
    alive = torch.arange(len(pts), device=device)  # voxels not yet carved by more than max_reject views
    seen = torch.zeros(len(pts), dtype=torch.int32, device=device)
    rejected = torch.zeros(len(pts), dtype=torch.int32, device=device)
    in_holes = torch.zeros(len(pts), dtype=torch.int32, device=device)
    holes = holes if holes is not None else [None] * len(views)
    max_outside = max(max_hole_reject, max_reject) if any(h is not None for h in holes) else None
    for v, hole in zip(views, holes):
        R, t, K = (torch.as_tensor(a, dtype=torch.float32, device=device) for a in (v.R, v.t, v.K))
        mask = torch.as_tensor(np.ascontiguousarray(v.mask), device=device).reshape(-1)
        pc = pts[alive] @ R.T + t
        z = pc[:, 2]
        uv = (pc[:, :2] / z.clamp_min(1e-12)[:, None]) @ K[:2, :2].T + K[:2, 2]
        uv = torch.round(uv).long()
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < v.width) & (uv[:, 1] >= 0) & (uv[:, 1] < v.height)
        flat = torch.where(ok, uv[:, 1] * v.width + uv[:, 0], torch.zeros_like(uv[:, 0]))
        seen[alive] += ok.int()
        out = ok & ~mask[flat]
        if hole is not None:
            in_hole = out & torch.as_tensor(np.ascontiguousarray(hole), device=device).reshape(-1)[flat]
            in_holes[alive] += in_hole.int()
            out &= ~in_hole
        rejected[alive] += out.int()
        keep = rejected[alive] <= max_reject
        if max_outside is not None:
            keep &= rejected[alive] + in_holes[alive] <= max_outside
        alive = alive[keep]
    enough = seen >= max(2, int(np.ceil(min_seen * len(views))))
    inside = torch.zeros(len(pts), dtype=torch.bool, device=device)
    inside[alive] = True
    occ = (inside & enough).reshape(int(dims[2]), int(dims[1]), int(dims[0])).cpu().numpy()
    if max(max_reject, max_hole_reject) > 0:  # not beyond the box of what no view carves: the hull's extent stays
        strict = np.argwhere(((rejected + in_holes == 0) & enough).reshape(occ.shape).cpu().numpy())
        box = np.zeros_like(occ)
        if len(strict):
            (z0, y0, x0), (z1, y1, x1) = strict.min(axis=0), strict.max(axis=0) + 1
            box[z0:z1, y0:y1, x0:x1] = True
        occ &= box
    return Hull(occupancy=occ, lo=lo, voxel=voxel)


def enclosed_holes(mask: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
    """The background `mask` encloses: every 4-connected region outside it that does not touch
    the image border. With `image` (H, W, any monotone brightness) only the holes that do not look
    like the background around the mask: whose median lies outside the 1st-99th percentile of the
    image there. The dark inside of a collar is darker than the garment but brighter than a dark
    stage; a gap between columns shows the stage itself."""
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    if count <= 1:
        return np.zeros(mask.shape, bool)
    x, y, w, h = (stats[:, k] for k in range(4))
    border = (x == 0) | (y == 0) | (x + w == mask.shape[1]) | (y + h == mask.shape[0])
    border[0] = True  # label 0: the mask itself
    holes = ~border[labels]
    outer = ~mask & ~holes
    if image is None or not holes.any() or not outer.any():
        return holes
    lo, hi = np.percentile(image[outer], [1, 99])
    keep = np.zeros(count, bool)
    for k in np.nonzero(~border)[0]:
        med = float(np.median(image[labels == k]))
        keep[k] = med < lo or med > hi
    return keep[labels]


def _pixel_rays(view: View, device) -> torch.Tensor:
    """K^-1 [u, v, 1] for every pixel, (3, H*W) float64: camera-frame rays with z = 1."""
    vs, us = torch.meshgrid(torch.arange(view.height, dtype=torch.float64, device=device),
                            torch.arange(view.width, dtype=torch.float64, device=device), indexing="ij")
    pix = torch.stack([us.reshape(-1), vs.reshape(-1), torch.ones(view.height * view.width, dtype=torch.float64,
                                                                  device=device)])
    return torch.linalg.inv(torch.as_tensor(view.K, device=device)) @ pix


def hull_depth_bounds(view: View, hull: Hull, device: torch.device | None = None,
                      step_voxels: float = 1.0, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of `view` (inside its mask, when it has one), the depths (camera z) where its
    ray first enters the hull and where it next leaves it; 0 for rays that miss. Rays are marched
    at `step_voxels` voxel steps over the depths the hull's box spans."""
    device = device or default_device()
    occ = torch.as_tensor(hull.occupancy, dtype=torch.float32, device=device)[None, None]
    corners = np.array([[x, y, z] for x in (hull.lo[0], hull.hi[0]) for y in (hull.lo[1], hull.hi[1])
                        for z in (hull.lo[2], hull.hi[2])])
    _, zc = view.project(corners)
    z_lo, z_hi = max(float(zc.min()), 1e-6), float(zc.max())
    near = np.zeros(view.height * view.width, np.float32)
    far = np.zeros_like(near)
    if z_hi <= z_lo:
        return near.reshape(view.height, view.width), far.reshape(view.height, view.width)
    step = hull.voxel * step_voxels
    depths = torch.arange(z_lo, z_hi + step, step, dtype=torch.float32, device=device)
    steps = torch.arange(len(depths), device=device)[None]
    rays = _pixel_rays(view, device)
    cols = np.arange(rays.shape[1])
    if view.mask is not None:
        cols = cols[view.mask.reshape(-1)]
    R = torch.as_tensor(view.R, device=device)
    C = torch.as_tensor(view.center, dtype=torch.float32, device=device)
    lo = torch.as_tensor(hull.lo, dtype=torch.float32, device=device)
    size = torch.as_tensor(hull.occupancy.shape[::-1], dtype=torch.float32, device=device)
    per = max(1, chunk * 64 // len(depths))
    for start in range(0, len(cols), per):
        idx = torch.as_tensor(cols[start:start + per], device=device)
        dirs = (R.T @ rays[:, idx]).T.float()  # world, z-depth 1
        pts = C + depths[None, :, None] * dirs[:, None, :]  # (n, steps, 3)
        g = (pts - lo) / (hull.voxel * size) * 2 - 1  # align_corners=False: voxel centres
        inside = F.grid_sample(occ, g.view(1, 1, len(idx), -1, 3), mode="bilinear", padding_mode="zeros",
                               align_corners=False).view(len(idx), -1) >= 0.5
        any_in = inside.any(dim=1)
        first = torch.argmax(inside.int(), dim=1)
        out_after = ~inside & (steps > first[:, None])
        leave = torch.where(out_after.any(dim=1), torch.argmax(out_after.int(), dim=1),
                            torch.full_like(first, len(depths) - 1))
        zero = torch.zeros(len(idx), dtype=torch.float32, device=device)
        near[cols[start:start + per]] = torch.where(any_in, depths[first], zero).cpu().numpy()
        far[cols[start:start + per]] = torch.where(any_in, depths[leave], zero).cpu().numpy()
    return near.reshape(view.height, view.width), far.reshape(view.height, view.width)


# -- plane sweep --------------------------------------------------------------------------------


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k box (odd k) at every pixel of (N, C, H, W), over the pixels inside the
    image: a column pass then a row pass (the same mean as one k x k pass, in half the time)."""
    x = F.avg_pool2d(x, (k, 1), stride=1, padding=(k // 2, 0), count_include_pad=False)
    return F.avg_pool2d(x, (1, k), stride=1, padding=(0, k // 2), count_include_pad=False)


def smooth_depth(depth: np.ndarray, sigma_px: float, depth_sigma: float) -> np.ndarray:
    """Edge-preserving smoothing of a depth map (0 = invalid): a bilateral filter of spatial
    sigma `sigma_px` pixels and range sigma `depth_sigma` (depth units), over valid pixels only
    (an invalid pixel, or one across a depth edge, gets no weight). Invalid pixels stay 0."""
    import cv2

    valid = depth > 0
    if sigma_px <= 0 or not valid.any():
        return depth.astype(np.float32, copy=True)
    far = float(depth[valid].max()) + 100.0 * depth_sigma
    src = np.where(valid, depth, far).astype(np.float32)
    out = cv2.bilateralFilter(src, int(2 * round(2.5 * sigma_px) + 1), float(depth_sigma), float(sigma_px))
    return np.where(valid, out, 0).astype(np.float32)


def plane_sweep(ref: View, sources: list[View], near: np.ndarray, far: np.ndarray, num_depths: int,
                window: int = 7, top_k: int = 2, device: torch.device | None = None,
                min_std: float = 1e-3, min_level: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth and matching cost (1 - ZNCC, 0 best, 2 worst) of every reference pixel with
    `far > near > 0`.

    Hypothesis i of pixel p lies at depth near(p) + i (far(p) - near(p)) / (num_depths - 1); the
    surfaces of equal i follow the near surface (the hull's front), so the window aggregation
    assumes the surface is locally parallel to the hull rather than to the image plane. Each
    source is warped by projecting the hypothesis points (bilinear sampling), the per-channel
    ZNCC over a `window` x `window` box is averaged over channels, and the `top_k` best sources
    are averaged (robust to occlusion). The winning hypothesis is refined by a parabola through
    its neighbours' costs; a win at either end of the range is rejected (depth 0). Pixels whose
    own level (first channel) is under `min_level` are not matched: too dark to carry texture,
    they match a smooth ramp at any depth, and the neighbours agree on the wrong one."""
    device = device or default_device()
    valid = (near > 0) & (far > near)
    depth_out = np.zeros(near.shape, np.float32)
    cost_out = np.full(near.shape, 2.0, np.float32)
    if not valid.any() or not sources or num_depths < 3:
        return depth_out, cost_out
    pad = window // 2 + 1
    rows, cols = np.nonzero(valid)
    r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, ref.height)
    c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, ref.width)
    h, w = r1 - r0, c1 - c0
    vmask = torch.as_tensor(valid[r0:r1, c0:c1], device=device)
    n_t = torch.as_tensor(near[r0:r1, c0:c1], dtype=torch.float32, device=device)
    f_t = torch.as_tensor(far[r0:r1, c0:c1], dtype=torch.float32, device=device)
    step = torch.where(vmask, (f_t - n_t) / (num_depths - 1), torch.zeros_like(n_t))
    n_t = torch.where(vmask, n_t, torch.ones_like(n_t))

    img = torch.as_tensor(ref.image[r0:r1, c0:c1], dtype=torch.float32, device=device).permute(2, 0, 1)[None]
    mu0 = _box(img, window)
    var0 = (_box(img * img, window) - mu0 * mu0).clamp_min(0)
    std0 = var0.sqrt()
    textured = (std0 > min_std).all(dim=1)[0] & (img[0, 0] >= min_level)

    # Source pixel of hypothesis depth d: x_s ~ d * A_s p + b_s (homogeneous).
    vs, us = torch.meshgrid(torch.arange(r0, r1, dtype=torch.float64, device=device),
                            torch.arange(c0, c1, dtype=torch.float64, device=device), indexing="ij")
    pix = torch.stack([us.reshape(-1), vs.reshape(-1), torch.ones(h * w, dtype=torch.float64, device=device)])
    K0inv = torch.linalg.inv(torch.as_tensor(ref.K, device=device))
    R0, t0 = torch.as_tensor(ref.R, device=device), torch.as_tensor(ref.t, device=device)
    Ap, b = [], []
    for s in sources:
        Ks, Rs, ts = (torch.as_tensor(x, device=device) for x in (s.K, s.R, s.t))
        Ap.append((Ks @ Rs @ R0.T @ K0inv @ pix).float())
        b.append((Ks @ (ts - Rs @ R0.T @ t0)).float())
    Ap = torch.stack(Ap)  # (S, 3, N)
    b = torch.stack(b)[:, :, None]  # (S, 3, 1)
    # Sources padded to a common size, with a ones channel whose warp is the coverage (1 inside).
    C = img.shape[1]
    H_max, W_max = max(s.height for s in sources), max(s.width for s in sources)
    src = torch.zeros((len(sources), C + 1, H_max, W_max), dtype=torch.float32, device=device)
    for j, s in enumerate(sources):
        src[j, :C, :s.height, :s.width] = torch.as_tensor(s.image, dtype=torch.float32, device=device).permute(2, 0, 1)
        src[j, C, :s.height, :s.width] = 1.0
    scale = torch.tensor([2.0 / max(W_max - 1, 1), 2.0 / max(H_max - 1, 1)], device=device)
    S = len(sources)
    k = max(1, min(top_k, S))
    volume = torch.empty((num_depths, h, w), dtype=torch.float32, device=device)
    flat_near, flat_step = n_t.reshape(-1), step.reshape(-1)
    img_s = img.expand(S, C, h, w)
    for i in range(num_depths):
        d = flat_near + i * flat_step  # (N,)
        x = d[None, None, :] * Ap + b  # (S, 3, N)
        z = x[:, 2:3]
        uv = torch.where(z > 1e-6, x[:, :2] / z.clamp_min(1e-6), torch.full_like(x[:, :2], -10.0))
        grid = (uv.permute(0, 2, 1) * scale - 1).view(S, h, w, 2)
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        cover, warped = warped[:, C], warped[:, :C]
        stats = _box(torch.cat([warped, warped * warped, warped * img_s], dim=1), window)
        mu1, m2, m12 = stats[:, :C], stats[:, C:2 * C], stats[:, 2 * C:]
        std1 = (m2 - mu1 * mu1).clamp_min(0).sqrt()
        zncc = (m12 - mu1 * mu0) / (std1 * std0 + 1e-12)
        ok = (std1 > min_std).all(dim=1) & (cover > 0.999)
        cost = torch.where(ok, 1.0 - zncc.mean(dim=1).clamp(-1, 1), torch.full_like(cover, 2.0))
        if k < S:
            cost = torch.topk(cost, k, dim=0, largest=False).values
        volume[i] = cost.mean(dim=0)
    best = torch.argmin(volume, dim=0)
    c_best = torch.gather(volume, 0, best[None])[0]
    lo_i = (best - 1).clamp_min(0)
    hi_i = (best + 1).clamp_max(num_depths - 1)
    c_lo = torch.gather(volume, 0, lo_i[None])[0]
    c_hi = torch.gather(volume, 0, hi_i[None])[0]
    denom = c_lo - 2 * c_best + c_hi
    offset = torch.where(denom > 1e-9, 0.5 * (c_lo - c_hi) / denom.clamp_min(1e-9), torch.zeros_like(denom))
    offset = offset.clamp(-0.5, 0.5)
    depth = n_t + (best.float() + offset) * step
    interior = (best > 0) & (best < num_depths - 1)
    good = vmask & textured & interior & (c_best < 2.0)
    depth = torch.where(good, depth, torch.zeros_like(depth))
    depth_out[r0:r1, c0:c1] = depth.cpu().numpy()
    cost_out[r0:r1, c0:c1] = torch.where(good, c_best, torch.full_like(c_best, 2.0)).cpu().numpy()
    return depth_out, cost_out


# -- filtering ----------------------------------------------------------------------------------


def consistency_filter(views: list[View], depths: list[np.ndarray], neighbours: list[list[int]],
                       max_px: float = 1.0, max_depth_rel: float = 0.005, min_views: int = 2,
                       device: torch.device | None = None) -> list[np.ndarray]:
    """Keep a depth where at least `min_views` of its neighbours (all of them, for a view with
    fewer) agree: the point projected into neighbour j, lifted with j's depth there (nearest
    pixel) and projected back lands within `max_px` pixels of where it started, at a depth
    within `max_depth_rel` (relative). A view without neighbours keeps nothing."""
    device = device or default_device()
    out = []
    for r, (ref, depth) in enumerate(zip(views, depths)):
        d0 = torch.as_tensor(depth, dtype=torch.float64, device=device).reshape(-1)
        sel = torch.nonzero(d0 > 0).view(-1)
        result = np.zeros_like(depth, dtype=np.float32)
        need = max(1, min(min_views, len(neighbours[r])))
        if len(sel) == 0 or not neighbours[r]:
            out.append(result)
            continue
        rays = _pixel_rays(ref, device)[:, sel]
        R0, t0 = torch.as_tensor(ref.R, device=device), torch.as_tensor(ref.t, device=device)
        K0 = torch.as_tensor(ref.K, device=device)
        pix0 = (K0 @ rays)[:2]
        X = R0.T @ (rays * d0[sel] - t0[:, None])  # world (3, n)
        count = torch.zeros(len(sel), dtype=torch.int32, device=device)
        for j in neighbours[r]:
            v = views[j]
            Rj, tj, Kj = (torch.as_tensor(a, device=device) for a in (v.R, v.t, v.K))
            pj = Rj @ X + tj[:, None]
            zj = pj[2]
            uv = (Kj @ (pj / zj.clamp_min(1e-12)))[:2]
            u = torch.round(uv[0]).long()
            w = torch.round(uv[1]).long()
            ok = (zj > 0) & (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height)
            dj = torch.zeros_like(zj)
            dj_map = torch.as_tensor(depths[j], dtype=torch.float64, device=device)
            dj[ok] = dj_map[w[ok], u[ok]]
            ok &= dj > 0
            lift = torch.linalg.inv(Kj) @ torch.stack([u.double(), w.double(), torch.ones_like(zj)])
            Xj = Rj.T @ (lift * dj - tj[:, None])
            back = R0 @ Xj + t0[:, None]
            zb = back[2]
            uvb = (K0 @ (back / zb.clamp_min(1e-12)))[:2]
            err_px = torch.linalg.norm(uvb - pix0, dim=0)
            err_d = (zb - d0[sel]).abs() / d0[sel]
            count += (ok & (err_px < max_px) & (err_d < max_depth_rel)).int()
        keep = count >= need
        flat = result.reshape(-1)
        flat[sel[keep].cpu().numpy()] = depth.reshape(-1)[sel[keep].cpu().numpy()]
        out.append(result)
    return out


# -- fusion -------------------------------------------------------------------------------------


def fuse_tsdf(views: list[View], depths: list[np.ndarray], voxel: float, trunc: float,
              colours: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate depth maps into an open3d TSDF (voxel edge `voxel`, truncation `trunc`, both in
    scene units) and extract its zero surface: vertices (V, 3) float64, faces (F, 3) int64 and
    vertex colours (V, 3) in 0..1. Only observed voxels are meshed, so a sheet seen from one side
    stays a sheet (no closed blob)."""
    import open3d as o3d

    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=float(voxel), sdf_trunc=float(trunc),
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    for i, (v, d) in enumerate(zip(views, depths)):
        if not (d > 0).any():
            continue
        if colours is not None:
            c = np.clip(colours[i], 0, 1)
            c = c if c.ndim == 3 and c.shape[2] == 3 else np.repeat(c.reshape(v.height, v.width, 1), 3, axis=2)
            colour = (c * 255 + 0.5).astype(np.uint8)
        else:
            colour = np.full((v.height, v.width, 3), 128, np.uint8)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(colour)), o3d.geometry.Image(np.ascontiguousarray(d, np.float32)),
            depth_scale=1.0, depth_trunc=float(d.max()) * 2 + 1.0, convert_rgb_to_intensity=False)
        intr = o3d.camera.PinholeCameraIntrinsic(v.width, v.height, float(v.K[0, 0]), float(v.K[1, 1]),
                                                 float(v.K[0, 2]), float(v.K[1, 2]))
        ext = np.eye(4)
        ext[:3, :3] = v.R
        ext[:3, 3] = v.t
        volume.integrate(rgbd, intr, ext)
    mesh = volume.extract_triangle_mesh()
    return (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64),
            np.asarray(mesh.vertex_colors, np.float64))


def mesh_depth(view: View, caster, with_side: bool = False):
    """Camera-z depth of a mesh (`caster`, a `raycast.MeshCaster`) at every pixel of `view`
    (inside its mask, when it has one); 0 where the ray misses. With `with_side`, also the side of
    the face each ray meets (`MeshCaster.side`: 1 where it sees the back of the face, 0 elsewhere)."""
    rays = _pixel_rays(view, "cpu").numpy()
    dirs = (view.R.T @ rays).T  # world, camera z = 1
    norm = np.linalg.norm(dirs, axis=1)
    hit = caster.cast(view.center[None], dirs / norm[:, None])
    z = np.where(hit["hit"], hit["t"] / norm, 0.0).reshape(view.height, view.width).astype(np.float32)
    side = hit["side"].reshape(view.height, view.width).astype(bool)
    if view.mask is not None:
        z[~view.mask] = 0
        side &= view.mask
    return (z, side) if with_side else z


def hull_side_walls(view: View, hull_near: np.ndarray, max_up: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Which of the view's pixels (inside its mask, when it has one) enter the hull (depth map
    `hull_near`, 0 where the ray misses) through a side wall: the hull's normal there, from the
    cross product of the back-projected neighbours, has a component along the world's up (+z)
    axis under `max_up` in magnitude. Returns that map and the map of pixels with a normal (a
    pixel whose four neighbours all enter the hull; not the image's border)."""
    h, w = view.height, view.width
    ok = hull_near > 0
    if view.mask is not None:
        ok &= view.mask
    valid = ok.copy()
    valid[:, 1:-1] &= ok[:, 2:] & ok[:, :-2]
    valid[1:-1] &= ok[2:] & ok[:-2]
    valid[:, [0, -1]] = False
    valid[[0, -1]] = False
    if not valid.any():
        return valid.copy(), valid
    dirs = (view.R.T @ _pixel_rays(view, "cpu").numpy()).T.reshape(h, w, 3)  # world, camera z = 1
    pts = view.center + hull_near[..., None] * dirs
    du = np.zeros_like(pts)
    dv = np.zeros_like(pts)
    du[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    dv[1:-1] = pts[2:] - pts[:-2]
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return valid & (np.abs(n[..., 2]) < max_up), valid


def hull_wall_fill(view: View, hull_near: np.ndarray, fused, max_up: float = 0.5,
                   hull_far: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depths (camera z; 0 elsewhere) from the visual hull for the view's garment pixels whose ray
    misses the fused mesh (`fused`, a `raycast.MeshCaster`) altogether, as two maps:

    - side: where the ray enters the hull (`hull_near`) through a side wall, whose normal's
      component along the world's up (+z) axis is under `max_up` in magnitude, the hull's front
      surface there;
    - cap: where it enters through a cap (any other face) and `hull_far` is given, the hull's far
      surface, where that ray leaves it again (all 0 without `hull_far`).

    The side walls are carved by the silhouettes of a ring of cameras and lie close to a convex
    cloth: the fallback where matching found no surface at all, as on a dark sequinned hem cut by
    the image border. A cap over an opening (a neckline seen from above) is never tangent to a ring
    camera's rays and would close the opening with a lid; the ray through it goes on to the cloth
    on the opening's far side (the inside of the collar's back), which the hull's far wall bounds.
    Whether a cap is a lid or the cloth itself (a shoulder seen from above) the hull cannot tell:
    the caller decides which pixels take the cap map.

    The hull stands in front of the cloth, so the side fill is moved back, and the cap fill
    forward, by the median lead of the view's side-wall pixels that do see the fused surface
    (none when fewer than 20 do)."""
    h, w = view.height, view.width
    side_out = np.zeros((h, w), np.float32)
    cap_out = np.zeros((h, w), np.float32)
    side, valid = hull_side_walls(view, hull_near, max_up)
    if not valid.any():
        return side_out, cap_out
    dirs = (view.R.T @ _pixel_rays(view, "cpu").numpy()).T.reshape(h, w, 3)  # world, camera z = 1
    cap = valid & ~side & (hull_far > hull_near) if hull_far is not None else np.zeros_like(side)
    use = side | cap
    if not use.any():
        return side_out, cap_out
    idx = np.nonzero(use.reshape(-1))[0]
    d = dirs.reshape(-1, 3)[idx]
    norm = np.linalg.norm(d, axis=1)
    hit = fused.cast(view.center[None], d / norm[:, None])
    seen, miss = hit["hit"], ~hit["hit"]
    near = hull_near.reshape(-1)[idx]
    is_side = side.reshape(-1)[idx]
    # Dilated silhouettes and voxel steps put the hull in front of the cloth: where a side-wall
    # pixel does see the fused surface, that lies a median `behind` deeper.
    behind = 0.0
    lead = seen & is_side
    if lead.sum() >= 20:
        behind = max(float(np.median(hit["t"][lead] / norm[lead] - near[lead])), 0.0)
    pick = miss & is_side
    side_out.reshape(-1)[idx[pick]] = near[pick] + behind
    if hull_far is not None:
        far = hull_far.reshape(-1)[idx]
        pick = miss & ~is_side
        cap_out.reshape(-1)[idx[pick]] = np.maximum(far[pick] - behind, near[pick])
    return side_out, cap_out


# -- evaluation ---------------------------------------------------------------------------------


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """`count` points uniformly distributed over a triangle mesh's area (deterministic for a seed)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0 or count <= 0:
        return np.zeros((0, 3))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=count, p=area / total)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


def surface_distances(pred: np.ndarray, gt: np.ndarray, threshold: float, workers: int = 1) -> dict[str, float]:
    """Chamfer (mean of the two mean nearest distances), accuracy/completeness (each mean),
    precision/recall (fraction within `threshold`) and their F-score between two point sets."""
    from scipy.spatial import cKDTree

    if len(pred) == 0 or len(gt) == 0:
        return {"chamfer": float("inf"), "accuracy": float("inf"), "completeness": float("inf"),
                "precision": 0.0, "recall": 0.0, "fscore": 0.0}
    d_pred, _ = cKDTree(gt).query(pred, workers=workers)
    d_gt, _ = cKDTree(pred).query(gt, workers=workers)
    precision = float((d_pred < threshold).mean())
    recall = float((d_gt < threshold).mean())
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"chamfer": float(0.5 * (d_pred.mean() + d_gt.mean())), "accuracy": float(d_pred.mean()),
            "completeness": float(d_gt.mean()), "precision": precision, "recall": recall, "fscore": float(f)}


# -- mesh cleaning ------------------------------------------------------------------------------


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None = None,
               min_component_rel: float = 0.05, max_hole_edges: int = 30,
               target_faces: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """pymeshlab clean-up: merge duplicates, drop components whose diagonal is under
    `min_component_rel` of the mesh's, repair non-manifold edges and vertices, close holes of up
    to `max_hole_edges` edges (a cloth's neckline and hem are far longer and stay open), then
    quadric-decimate to `target_faces` (0: keep all), keeping boundaries."""
    import pymeshlab

    if len(faces) == 0:
        return vertices, faces, colours
    ms = pymeshlab.MeshSet()
    kwargs = {}
    if colours is not None and len(colours) == len(vertices):
        kwargs["v_color_matrix"] = np.concatenate([np.clip(colours, 0, 1), np.ones((len(colours), 1))], axis=1)
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, np.float64),
                               face_matrix=np.asarray(faces, np.int32), **kwargs))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_connected_component_by_diameter(
        mincomponentdiag=pymeshlab.PercentageValue(100.0 * min_component_rel))
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_unreferenced_vertices()
    if max_hole_edges > 0:
        try:
            ms.meshing_close_holes(maxholesize=int(max_hole_edges), selfintersection=False, newfaceselected=False)
        except pymeshlab.PyMeshLabException:  # refuses meshes it still sees as non-manifold
            pass
    if target_faces and ms.current_mesh().face_number() > target_faces:
        ms.set_selection_none()  # a face selection silently stops the decimation
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target_faces), preserveboundary=True,
                                                    boundaryweight=2.0, preservenormal=True,
                                                    optimalplacement=True, autoclean=True)
    m = ms.current_mesh()
    out_c = m.vertex_color_matrix()[:, :3] if "v_color_matrix" in kwargs else None
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64), out_c


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int,
             colours: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Quadric edge-collapse decimation to `target_faces` (no clean-up)."""
    return clean_mesh(vertices, faces, colours, min_component_rel=0.0, max_hole_edges=0, target_faces=target_faces)
