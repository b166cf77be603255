"""Dense-geometry steps of the mesh stage over the multi-view stereo core `stages/mvs.py` (a
library module, not a stage).

- `load_view`, `load_views`: a camera's undistorted, resized matching channels, mask and colour
  from ingest's arrays and sfm's camera record;
- `sparse_points`, `carve_hull`, `region_hull`: the volume each ray's depth is searched in (a
  visual hull carved from the masks, or a full box over a region when there are no masks);
- `hull_sweep`: the first plane sweep behind the hull's front surface;
- `fuse_and_clean`: TSDF fusion and pymeshlab clean-up;
- `hull_fill`: the hull's side walls where the fused surface leaves garment pixels unseen;
- `refine_mesh`: the second, narrow sweep around the first mesh at `refine_scale`, fused again;
- `unseen_fill`: what stands in where the refined mesh leaves garment pixels unseen;
- `to_original_grid`, `write_ply`: depth maps back on the original image grid, and the mesh file;
- `surface_accuracy`: Chamfer distance and F-score against a ground-truth mesh.

`cfg` is the mesh stage's config; views are `mvs.View`s; `progress` wraps an iterable (a progress
bar), `say` prints one line.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from pipeline.errors import StageInputError

from . import mvs
from .geometry import closest_point_to_lines
from .imaging import luminance


def garment_level(view) -> float:
    """Median of the first matching channel over the view's mask (0 without a mask)."""
    if view.mask is None or not view.mask.any():
        return 0.0
    return float(np.median(view.image[..., 0][view.mask]))


def load_view(ingest_dir, entry: dict, cam: dict, patterns: list[str], cfg):
    """Undistorted, resized matching channels (square root of luminance), mask and colour of one
    camera (`entry`: its record in ingest's index; `cam`: its record in sfm's cameras.json): the
    view, its colour image and the original grid (`K`, `dist`, `width`, `height`)."""
    import cv2

    shots = np.load(ingest_dir / entry["array"], mmap_mode="r")
    by_pattern = {}
    for s in entry["shots"]:
        by_pattern.setdefault(s["pattern"], s["index"])
    W, H = int(entry["width"]), int(entry["height"])
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    dist = np.array((list(cam.get("distortion", [])) + [0.0] * 5)[:5], np.float64)
    mx, my = cv2.initUndistortRectifyMap(K, dist, None, K, (W, H), cv2.CV_32FC1)
    w, h = max(8, round(W * cfg.depth_scale)), max(8, round(H * cfg.depth_scale))
    Kw = mvs.scaled_intrinsics(K, w / W, h / H)

    def prep(img, interp):
        und = cv2.remap(img, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return cv2.resize(und, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != (W, H) else und

    def gray(img):
        return np.sqrt(np.clip(prep(img.astype(np.float32), cv2.INTER_LINEAR), 0, None))

    lum = [luminance(shots[by_pattern[p]].astype(np.float32) / 65535.0) for p in patterns]
    channels = [gray(np.median(np.stack(lum), axis=0))] if cfg.match_median else []
    channels += [gray(x) for x in lum[:cfg.patterns]]
    colour = np.sqrt(np.clip(prep(shots[by_pattern[patterns[0]]].astype(np.float32) / 65535.0,
                                  cv2.INTER_LINEAR), 0, 1))
    mask = cv2.imread(str(ingest_dir / entry["mask"]), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise StageInputError(f"mesh: cannot read ingest mask {entry['mask']}; re-run ingest (--force ingest)")
    if cfg.mask_dilate_px > 0:
        k = 2 * cfg.mask_dilate_px + 1
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    mask_w = prep((mask > 127).astype(np.float32), cv2.INTER_NEAREST) > 0.5
    R = np.array(cam["R"], np.float64)
    t = np.array(cam["t"], np.float64)
    view = mvs.View(K=Kw, R=R, t=t, width=w, height=h, image=np.stack(channels, axis=2), mask=mask_w)
    return view, colour, {"K": K, "dist": dist, "width": W, "height": H}


def load_views(ingest_dir, index: dict, cameras: dict, ids: list[str], patterns: list[str], cfg,
               progress=lambda it, **k: it):
    """`load_view` of every camera in `ids` at `cfg.depth_scale`: views, colours, originals."""
    views, colours, originals = [], [], []
    for cam_id in progress(ids, desc=f"undistorting at {cfg.depth_scale:g}"):
        v, colour, orig = load_view(ingest_dir, index["cameras"][cam_id], cameras[cam_id], patterns, cfg)
        views.append(v)
        colours.append(colour)
        originals.append(orig)
    return views, colours, originals


def sparse_points(model_dir) -> np.ndarray:
    """The 3D points of a COLMAP model folder (N, 3)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    return np.array([p.xyz for p in rec.points3D.values()], np.float64)


def carve_hull(views, cfg, device, points: np.ndarray | None = None) -> mvs.Hull:
    """Carve a coarse grid over the sparse `points`' box (2-98 % per axis, grown by half its size
    on every side; around the cameras' meeting point when there are fewer than 20 points or
    none), then a fine grid of `hull_resolution` over the coarse hull's box; a voxel outside the
    masks of up to `hull_reject_rel` of the views (rounded down) stays. Raises
    StageInputError when the masks carve everything away."""
    lo = hi = None
    if points is not None and len(points) >= 20:
        p_lo, p_hi = np.percentile(points, 2, axis=0), np.percentile(points, 98, axis=0)
        ext = (p_hi - p_lo).max()
        lo, hi = p_lo - 0.5 * ext, p_hi + 0.5 * ext
    if lo is None:
        centres = np.array([v.center for v in views])
        centre = closest_point_to_lines(centres, np.array([v.axis for v in views]))
        half = 0.6 * float(np.mean(np.linalg.norm(centres - centre, axis=1)))
        lo, hi = centre - half, centre + half
    max_reject = int(cfg.hull_reject_rel * len(views))
    holes = [mvs.enclosed_holes(v.mask, None if v.image is None else v.image[..., 0]) if v.mask is not None else None
             for v in views]
    max_hole_reject = int(cfg.hull_hole_reject_rel * len(views))
    coarse = mvs.visual_hull(views, lo, hi, 64, device=device, max_reject=max_reject, holes=holes,
                             max_hole_reject=max_hole_reject)
    if not coarse.occupancy.any():
        raise StageInputError("mesh: the masks' visual hull is empty; the masks and sfm poses disagree "
                              "(check ingest masks and sfm reprojection error)")
    c_lo, c_hi = coarse.occupied_bounds()
    pad = 2 * coarse.voxel
    return mvs.visual_hull(views, c_lo - pad, c_hi + pad, cfg.hull_resolution, device=device, max_reject=max_reject,
                           holes=holes, max_hole_reject=max_hole_reject)


def region_hull(cfg, region=None, points: np.ndarray | None = None) -> mvs.Hull:
    """A full hull over the region of interest when there are no masks: `region` (lo, hi) when
    given, else the sparse `points`' box (2-98 % per axis, grown by a tenth). Raises
    StageInputError with fewer than 20 points."""
    if region is not None:
        lo, hi = np.asarray(region[0], np.float64), np.asarray(region[1], np.float64)
    else:
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if len(pts) < 20:
            raise StageInputError(f"mesh: without garment masks the search region comes from the sparse points, "
                                  f"and sfm triangulated only {len(pts)}; give cameras[].mask or region in "
                                  "capture.yaml")
        p_lo, p_hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
        pad = 0.1 * (p_hi - p_lo).max()
        lo, hi = p_lo - pad, p_hi + pad
    voxel = float((hi - lo).max() / cfg.hull_resolution)
    dims = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 1)
    return mvs.Hull(occupancy=np.ones((dims[2], dims[1], dims[0]), bool), lo=lo, voxel=voxel)


def hull_sweep(views, hull: mvs.Hull, neighbours: list[list[int]], search: float, cfg, device,
               progress=lambda it, **k: it) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The first plane sweep of every view: `num_depths` hypotheses from just before the hull's
    front surface to at most `search` behind it (inside the hull), costs above `max_cost`
    dropped. The raw depth maps and each view's hull front depth."""
    raw, hull_fronts = [], []
    for i in progress(range(len(views)), total=len(views), desc="plane sweep"):
        near, far = mvs.hull_depth_bounds(views[i], hull, device=device)
        hull_fronts.append(near)
        ok = near > 0
        near = np.where(ok, np.maximum(near - 2 * hull.voxel, 1e-6), 0).astype(np.float32)
        far = np.where(ok, np.minimum(far, near + search), 0).astype(np.float32)
        far = np.where(ok & (far <= near), near + search, far)
        depth, cost = mvs.plane_sweep(views[i], [views[j] for j in neighbours[i]], near, far, cfg.num_depths,
                                      window=cfg.window, top_k=cfg.top_k, device=device,
                                      min_level=cfg.dark_rel * garment_level(views[i]))
        depth[cost > cfg.max_cost] = 0
        raw.append(depth)
    return raw, hull_fronts


def fuse_and_clean(views, depths, colours, cfg, voxel_rel: float, diag: float):
    """TSDF fusion at `voxel_rel` of the hull diagonal and pymeshlab clean-up (holes up to
    `max_hole_rel` of the diagonal, in voxels); the mesh, its vertex colours and the face
    count before clean-up."""
    voxel = voxel_rel * diag
    V, Fc, C = mvs.fuse_tsdf(views, depths, voxel=voxel, trunc=cfg.trunc_voxels * voxel, colours=colours)
    n = len(Fc)
    V, Fc, C = mvs.clean_mesh(V, Fc, C, min_component_rel=cfg.min_component_rel,
                              max_hole_edges=int(round(cfg.max_hole_rel / voxel_rel)),
                              target_faces=cfg.target_faces)
    return V, Fc, C, n


def hull_fill(views, hull_fronts: list[np.ndarray], V: np.ndarray, Fc: np.ndarray) -> list[np.ndarray]:
    """Per view, the hull's side-wall depth where the fused mesh (V, Fc) leaves a garment pixel
    unseen (`mvs.hull_wall_fill`'s side map), 0 elsewhere."""
    from .raycast import MeshCaster

    fused = MeshCaster(V, Fc)
    return [mvs.hull_wall_fill(v, near, fused)[0] for v, near in zip(views, hull_fronts)]


def refine_mesh(ingest_dir, index: dict, cameras: dict, ids: list[str], patterns: list[str], cfg,
                V: np.ndarray, Fc: np.ndarray, diag: float, centre: np.ndarray, device,
                say=print, progress=lambda it, **k: it, hull: mvs.Hull | None = None):
    """Sweep a narrow range around the first mesh (its depth smoothed by `mvs.smooth_depth`) at
    `refine_scale`, fuse what neighbours confirm at `refine_voxel_rel`, let the first mesh stand
    in (but not on dark pixels) where the new one leaves a view's garment pixels unseen and fuse again; where that still leaves pixels
    unseen, the visual `hull`'s walls and the first mesh on dark pixels stand in (`unseen_fill`;
    `hull` None: not this second fill), fused once more. Returns the new mesh, its fused face
    count, the views and refined depth maps at refinement resolution, and the fractions of garment
    pixels kept by the sweep, filled from the first mesh and filled by the second fill; None (the
    first mesh stays) when nothing was refined."""
    from .raycast import MeshCaster

    t0 = time.perf_counter()
    views, colours, _ = load_views(ingest_dir, index, cameras, ids, patterns,
                                   replace(cfg, depth_scale=cfg.refine_scale), progress=progress)
    first = MeshCaster(V, Fc)
    priors = [mvs.mesh_depth(v, first) for v in views]
    neighbours = [mvs.select_sources(views, i, cfg.num_sources, target=centre) for i in range(len(views))]
    ahead, behind = cfg.refine_ahead_rel * diag, cfg.refine_behind_rel * diag
    raw = []
    for i in progress(range(len(views)), total=len(views), desc="refinement sweep"):
        # The window's hypotheses follow the prior's surface: a smoothed prior, not the first
        # mesh's facets and bumps.
        prior = mvs.smooth_depth(priors[i], cfg.refine_smooth_px, cfg.refine_smooth_depth_rel * diag)
        ok = prior > 0
        near = np.where(ok, np.maximum(prior - ahead, 1e-6), 0).astype(np.float32)
        far = np.where(ok, prior + behind, 0).astype(np.float32)
        depth, cost = mvs.plane_sweep(views[i], [views[j] for j in neighbours[i]], near, far, cfg.refine_depths,
                                      window=cfg.refine_window, top_k=cfg.top_k, device=device,
                                      min_level=cfg.dark_rel * garment_level(views[i]))
        depth[cost > cfg.refine_max_cost] = 0
        raw.append(depth)
    refined = mvs.consistency_filter(views, raw, neighbours, max_px=cfg.refine_consistency_px,
                                     max_depth_rel=cfg.consistency_depth_rel, min_views=cfg.refine_min_consistent,
                                     device=device)
    masked = sum(int(v.mask.sum()) for v in views)
    kept = sum(int((d > 0).sum()) for d in refined)
    say(f"refinement sweep at {cfg.refine_scale:g} of the image size, {ahead:.3g} ahead to {behind:.3g} behind "
        f"the first mesh: {kept / max(masked, 1):.1%} of garment pixels kept ({time.perf_counter() - t0:.1f} s)")
    if kept == 0:
        say("refinement sweep kept no depth; the first mesh stays")
        return None

    def fuse(depths):
        return fuse_and_clean(views, depths, colours, cfg, cfg.refine_voxel_rel, diag)

    V2, F2, C2, n_fused = fuse(refined)
    if len(F2) == 0:
        say("refined fusion is empty; the first mesh stays")
        return None
    second = MeshCaster(V2, F2)
    holes = behind if cfg.refine_hole_fill else None
    firsts = [unseen_fill(v, p, second, hull, cfg.dark_rel * garment_level(v), device, behind=holes, walls=False)
              for v, p in zip(views, priors)]
    fills = [f[0] for f in firsts]
    n_fill = sum(int((f > 0).sum()) for f in fills)
    if n_fill:
        n_holes = sum(f[2] for f in firsts)
        through = f" ({n_holes / max(masked, 1):.2%} through a hole in its front)" if holes is not None else ""
        say(f"refined fusion: {n_fill / max(masked, 1):.1%} of garment pixels saw no refined surface{through}; "
            "the first mesh stands in there")
        V2, F2, C2, n_fused = fuse([np.where(f > 0, f, d).astype(np.float32) for f, d in zip(fills, refined)])
    n_wall = 0
    if hull is not None:
        # What the fused mesh still leaves unseen: the hull's walls, and the first mesh on dark pixels.
        third = MeshCaster(V2, F2)
        more = [unseen_fill(v, p, third, hull, cfg.dark_rel * garment_level(v), device,
                            garment=undilated_mask(v, cfg.mask_dilate_px * cfg.refine_scale), behind=holes)[0]
                for v, p in zip(views, priors)]
        n_wall = sum(int(((m > 0) & (f == 0)).sum()) for m, f in zip(more, fills))
        if n_wall:
            fills = [np.where(m > 0, m, f) for m, f in zip(more, fills)]
            say(f"coverage fill: {n_wall / max(masked, 1):.1%} of garment pixels still saw no surface; the hull's "
                "walls stand in there (its far wall behind a dark cap), or the first mesh on dark pixels")
            V2, F2, C2, n_fused = fuse([np.where(f > 0, f, d).astype(np.float32) for f, d in zip(fills, refined)])
        else:
            say("coverage fill: every garment pixel of every view sees the fused surface")
    return V2, F2, C2, n_fused, views, refined, {"kept": kept / max(masked, 1), "filled": n_fill / max(masked, 1),
                                                 "hull_filled": n_wall / max(masked, 1)}


def undilated_mask(view, dilate_px: float) -> np.ndarray:
    """`view.mask` shrunk back by the `dilate_px` (in the view's pixels) it was grown by before
    carving: the garment itself, not the band around it (dark background that a fill must not
    cover)."""
    import cv2

    r = int(round(dilate_px))
    if r <= 0:
        return view.mask.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.erode(view.mask.astype(np.uint8), k) > 0


def unseen_fill(view, prior: np.ndarray, fused, hull: mvs.Hull | None, dark_level: float, device,
                band_px: int = 9, garment: np.ndarray | None = None,
                behind: float | None = None, walls: bool = True) -> tuple[np.ndarray, int, int]:
    """Depths (0 elsewhere) for `view`'s garment pixels the mesh `fused` (a `raycast.MeshCaster`)
    misses, how many came from the hull's walls and how many missed pixels see through a hole
    (below). Without a `hull`: the `prior` depth (the first mesh) where it has one, except on dark
    pixels (`view.image[..., 0]` below `dark_level`). With it: dark pixels whose ray enters the
    hull through a cap take the hull's far wall (`mvs.hull_wall_fill`): the inside of a collar
    seen from above is that dark, the first mesh fused there is wrong (normals 30° off) and the
    cap is a lid over the opening; the other pixels take the prior, dark or not, and where it
    misses too the side wall. The hull is traced only over the missed pixels and a `band_px` band
    around them (where its lead over the mesh is measured).
    Only `garment` pixels are filled (default: `view.mask`).

    With `behind`, a pixel that is not dark and whose ray meets the back of a face more than
    `behind` beyond the prior (the refinement searched no deeper) counts as missed too: it looks
    through a hole in the front at the inside of the garment's far wall. With a `hull`, only in a
    region of such pixels most of whose rays enter the hull through a side wall
    (`mvs.hull_side_walls`): through a cap they may see the lit inside of a collar past the
    opening, which is cloth. `walls` False: the hull only tells those entries apart and stands in
    nowhere (the pixels take the prior, or nothing where dark, as without a hull)."""
    import cv2

    depth, back = mvs.mesh_depth(view, fused, with_side=True)
    dark = view.image[..., 0] < dark_level
    miss = depth == 0
    inside = view.mask if view.mask is not None else np.ones_like(miss)
    if garment is not None:
        inside = inside & garment
    hole = np.zeros_like(miss)
    if behind is not None:
        hole = inside & ~dark & back & (prior > 0) & (depth > prior + behind)
        if hull is not None and hole.any():
            # Two pixels around each: the hull's normal there needs its four neighbours.
            grown = cv2.dilate(hole.astype(np.uint8), np.ones((5, 5), np.uint8))
            traced = replace(view, mask=(grown > 0) & inside)
            near, _ = mvs.hull_depth_bounds(traced, hull, device=device, step_voxels=0.25)
            side = mvs.hull_side_walls(traced, near)[0]
            # Judged region by region (pixels a few apart are one region): an opening seen
            # through a cap has a rim of side-wall entries, a hole in a wall some odd normals.
            count, labels = cv2.connectedComponents(grown, connectivity=8)
            labels = np.where(hole, labels, 0).reshape(-1)
            walled = np.bincount(labels, weights=side.reshape(-1), minlength=count)
            kept = walled > 0.5 * np.bincount(labels, minlength=count)
            kept[0] = False
            hole = kept[labels].reshape(hole.shape)
        miss |= hole
    miss &= inside
    fill = np.where(miss & (prior > 0), prior, 0).astype(np.float32)
    n_holes = int((hole & (fill > 0)).sum())
    if hull is None or not walls:
        fill[dark] = 0
        return fill, 0, n_holes
    if not miss.any():
        return fill, 0, n_holes

    k = 2 * band_px + 1
    band = cv2.dilate(miss.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    if view.mask is not None:
        band &= view.mask
    traced = replace(view, mask=band)
    # Quarter-voxel steps: whole-voxel steps in the depth map tilt its normals at every step.
    near, far = mvs.hull_depth_bounds(traced, hull, device=device, step_voxels=0.25)
    side, cap = mvs.hull_wall_fill(traced, near, fused, hull_far=far)
    lid = miss & dark & (cap > 0)
    fill = np.where(lid, cap, fill)
    from_walls = lid | (miss & (fill == 0) & (side > 0))
    fill = np.where(miss & (fill == 0) & (side > 0), side, fill).astype(np.float32)
    return fill, int(from_walls.sum()), n_holes


def to_original_grid(depth: np.ndarray, view, orig: dict) -> np.ndarray:
    """Resample an undistorted, resized depth map onto the original (distorted) pixel grid
    (nearest neighbour, so invalid pixels never blend into valid ones)."""
    import cv2
    W, H = orig["width"], orig["height"]
    us, vs = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pts, orig["K"], orig["dist"]).reshape(-1, 2)
    u = np.round(norm[:, 0] * view.K[0, 0] + view.K[0, 2]).astype(np.int64)
    v = np.round(norm[:, 1] * view.K[1, 1] + view.K[1, 2]).astype(np.int64)
    ok = (u >= 0) & (u < view.width) & (v >= 0) & (v < view.height)
    out = np.zeros(H * W, np.float32)
    out[ok] = depth[v[ok], u[ok]]
    return out.reshape(H, W)


def write_ply(path, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None) -> None:
    """A binary PLY with vertex normals, and vertex colours (clipped to 0..1) when given."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    if colours is not None and len(colours) == len(vertices):
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colours, np.float64), 0, 1))
    mesh.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False)


def surface_accuracy(V: np.ndarray, Fc: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray, sim3,
                     threshold: float, points: int, seed: int = 0, workers: int = 1) -> dict[str, float]:
    """`mvs.surface_distances` between `points` samples of the mesh (V, Fc) mapped by `sim3`
    (s, R, t) and of the ground-truth mesh (seeds `seed` and `seed + 1`)."""
    s, R, t = sim3
    pred = mvs.sample_surface((s * (R @ V.T)).T + t, Fc, points, seed=seed)
    gt = mvs.sample_surface(gt_vertices, gt_faces, points, seed=seed + 1)
    return mvs.surface_distances(pred, gt, threshold, workers=workers)
