"""The multi-view stereo core (stages/mvs.py) on analytic scenes with known depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages import mvs
from stages.raycast import MeshCaster

W, H, F = 96, 72, 90.0


def look_at(eye, target, up=(0.0, 1.0, 0.0)):
    """World-to-camera R, t (OpenCV axes) for a camera at `eye` looking at `target`."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    return R, -R @ eye


def pinhole(R, t, width=W, height=H, f=F):
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return mvs.View(K=K, R=R, t=t, width=width, height=height)


def rays(view):
    """World ray directions (H, W, 3) with camera z = 1, and the camera centre."""
    v, u = np.mgrid[0:view.height, 0:view.width].astype(float)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)
    cam = pix @ np.linalg.inv(view.K).T
    return cam @ view.R, view.center


def texture(p):
    """A smooth random-phase texture on world points (..., 3), values in 0.1..0.9."""
    rng = np.random.default_rng(3)
    value = np.zeros(p.shape[:-1])
    for _ in range(24):
        k = rng.normal(0, 30.0, 3)
        value += np.sin(p @ k + rng.uniform(0, 2 * np.pi))
    return 0.5 + 0.4 * np.tanh(value / 3)


# -- a textured slanted plane ----------------------------------------------------------------

PLANE_N = np.array([0.25, -0.15, 1.0]) / np.linalg.norm([0.25, -0.15, 1.0])
PLANE_D = 2.0  # n . X = d


def render_plane(view):
    """Image and exact depth of the plane n.X = d seen by `view`."""
    dirs, c = rays(view)
    s = (PLANE_D - PLANE_N @ c) / (dirs @ PLANE_N)  # camera z of the hit (dirs have z = 1)
    points = c + s[..., None] * dirs
    return texture(points)[..., None].astype(np.float32), s.astype(np.float32)


@pytest.fixture(scope="module")
def plane_rig():
    views, depths = [], []
    for eye in ([0, 0, 0], [0.25, 0, 0], [-0.25, 0, 0], [0, 0.2, 0], [0, -0.2, 0]):
        R, t = look_at(eye, np.array(eye) + [0, 0, 1.0])
        v = pinhole(R, t)
        v.image, d = render_plane(v)
        views.append(v)
        depths.append(d)
    return views, depths


def test_plane_sweep_recovers_a_slanted_plane(plane_rig):
    views, depths = plane_rig
    truth = depths[0]
    near = np.full((H, W), 1.6, np.float32)
    far = np.full((H, W), 2.6, np.float32)
    depth, cost = mvs.plane_sweep(views[0], views[1:], near, far, 64, window=7, top_k=2,
                                  device=torch.device("cpu"))
    inner = np.zeros((H, W), bool)
    inner[8:-8, 8:-8] = True  # every source sees these pixels
    good = depth > 0
    assert good[inner].mean() > 0.97
    rel = np.abs(depth - truth)[inner & good] / truth[inner & good]
    # Hypothesis step 1.0 / 63 = 0.016 (0.8 % of depth): with the parabola refinement the
    # measured relative error is 0.0013 median, 0.0046 at the 95th percentile.
    assert np.median(rel) < 0.003
    assert np.percentile(rel, 95) < 0.01
    assert np.all(np.isfinite(depth)) and np.all(np.isfinite(cost))
    assert cost[inner & good].mean() < 0.1


def test_plane_sweep_is_deterministic(plane_rig):
    views, _ = plane_rig
    near = np.full((H, W), 1.6, np.float32)
    far = np.full((H, W), 2.6, np.float32)
    a = mvs.plane_sweep(views[0], views[1:3], near, far, 16, device=torch.device("cpu"))
    b = mvs.plane_sweep(views[0], views[1:3], near, far, 16, device=torch.device("cpu"))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_plane_sweep_rejects_a_range_that_misses_the_surface(plane_rig):
    views, _ = plane_rig
    near = np.full((H, W), 1.0, np.float32)
    far = np.full((H, W), 1.4, np.float32)  # the plane lies beyond
    depth, cost = mvs.plane_sweep(views[0], views[1:], near, far, 16, device=torch.device("cpu"))
    # Wins at the far end are rejected; the rest are poor matches a cost threshold removes.
    assert ((depth > 0) & (cost < 0.3)).mean() < 0.05


def test_plane_sweep_leaves_pixels_darker_than_min_level_unmatched(plane_rig):
    views, depths = plane_rig
    near = np.full((H, W), 1.6, np.float32)
    far = np.full((H, W), 2.6, np.float32)
    level = float(np.percentile(views[0].image[..., 0], 30))
    dark = views[0].image[..., 0] < level
    depth, _ = mvs.plane_sweep(views[0], views[1:], near, far, 32, device=torch.device("cpu"), min_level=level)
    inner = np.zeros((H, W), bool)
    inner[8:-8, 8:-8] = True
    assert dark[inner].mean() > 0.2
    assert (depth[inner & dark] == 0).all()  # too dark: not matched at all
    bright = inner & ~dark
    assert (depth[bright] > 0).mean() > 0.95  # the rest as without the rule
    rel = np.abs(depth - depths[0])[bright & (depth > 0)] / depths[0][bright & (depth > 0)]
    assert np.median(rel) < 0.003


def test_consistency_filter_drops_depths_the_neighbours_contradict(plane_rig):
    views, depths = plane_rig
    corrupted = [d.copy() for d in depths]
    corrupted[0][20:40, 30:60] *= 1.05
    neighbours = [[j for j in range(len(views)) if j != i] for i in range(len(views))]
    out = mvs.consistency_filter(views, corrupted, neighbours, max_px=1.0, max_depth_rel=0.005, min_views=2,
                                 device=torch.device("cpu"))
    assert (out[0][20:40, 30:60] == 0).all()
    keep = out[0] > 0
    keep[20:40, 30:60] = True
    assert keep[10:-10, 10:-10].mean() > 0.98
    np.testing.assert_array_equal(out[0][keep & (out[0] > 0)], corrupted[0][keep & (out[0] > 0)])


# -- a sphere: hull, depth bounds, fusion ------------------------------------------------------

RADIUS = 0.5


def render_sphere(view):
    """Mask and exact depth (camera z, 0 off the sphere) of the sphere of RADIUS at the origin."""
    dirs, c = rays(view)
    a = np.sum(dirs * dirs, axis=-1)
    b = 2 * dirs @ c
    disc = b * b - 4 * a * (c @ c - RADIUS ** 2)
    hit = disc > 0
    s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    return hit, s.astype(np.float32)


@pytest.fixture(scope="module")
def sphere_rig():
    views, depths = [], []
    for k in range(12):
        az, el = 2 * np.pi * k / 12, np.radians(25.0 if k % 2 else -20.0)
        eye = 2.5 * np.array([np.cos(el) * np.cos(az), np.sin(el), np.cos(el) * np.sin(az)])
        R, t = look_at(eye, np.zeros(3))
        v = pinhole(R, t)
        v.mask, d = render_sphere(v)
        views.append(v)
        depths.append(d)
    return views, depths


def test_visual_hull_and_depth_bounds_of_a_sphere(sphere_rig):
    views, depths = sphere_rig
    import cv2

    dilated = [mvs.View(v.K, v.R, v.t, v.width, v.height,
                        mask=cv2.dilate(v.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) for v in views]
    hull = mvs.visual_hull(dilated, [-1, -1, -1], [1, 1, 1], 64, device=torch.device("cpu"))
    lo, hi = hull.occupied_bounds()
    assert np.all(np.abs(lo + RADIUS) < 0.08) and np.all(np.abs(hi - RADIUS) < 0.08)
    near, far = mvs.hull_depth_bounds(dilated[0], hull, device=torch.device("cpu"))
    inner = cv2.erode(views[0].mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # off grazing rays
    on = inner & (near > 0)
    assert on.sum() == inner.sum()
    # The hull (masks grown by a pixel) contains the sphere: the ray enters it before the
    # surface, close to it (a 12-view hull bulges between the views) and leaves behind it.
    gap = depths[0][on] - near[on]
    # Measured: at least -0.29 voxel (trilinear occupancy), median 0.95 voxel.
    assert gap.min() > -hull.voxel and np.median(gap) < 3 * hull.voxel
    assert np.all(far[on] > depths[0][on])



def test_visual_hull_keeps_what_up_to_max_reject_masks_leave_out(sphere_rig):
    # One view's mask loses a disc of the sphere (a dark patch taken for background): strict
    # carving cuts a tunnel through the sphere along that view's rays; with one rejection allowed
    # the tunnel stays filled, and outside the sphere the other eleven views still carve.
    views, _ = sphere_rig
    import cv2

    holed = [mvs.View(v.K, v.R, v.t, v.width, v.height, mask=v.mask.copy()) for v in views]
    cv2.circle(holed[0].mask.view(np.uint8), (W // 2, H // 2), 8, 0, -1)
    cpu = torch.device("cpu")
    strict = mvs.visual_hull(holed, [-1, -1, -1], [1, 1, 1], 48, device=cpu)
    robust = mvs.visual_hull(holed, [-1, -1, -1], [1, 1, 1], 48, device=cpu, max_reject=1)
    whole = mvs.visual_hull(views, [-1, -1, -1], [1, 1, 1], 48, device=cpu)
    centre = tuple(n // 2 for n in strict.occupancy.shape)
    assert whole.occupancy[centre] and robust.occupancy[centre] and not strict.occupancy[centre]
    assert (strict.occupancy <= whole.occupancy).all() and (whole.occupancy <= robust.occupancy).all()
    # Looser only where a single view carves (near the sphere, between the views' silhouettes).
    extra = robust.occupancy & ~whole.occupancy
    assert extra.sum() < 0.1 * whole.occupancy.sum()
    # The extent is the strict hull's.
    assert all(np.allclose(a, b) for a, b in zip(robust.occupied_bounds(), strict.occupied_bounds()))


def test_enclosed_holes_are_the_background_the_mask_surrounds():
    mask = np.zeros((12, 16), bool)
    mask[2:10, 2:14] = True
    mask[4:7, 4:7] = False  # enclosed
    mask[4:8, 9:11] = False  # enclosed
    mask[5:8, 12:14] = False  # a notch open to the background around the mask
    edge = np.zeros((6, 6), bool)
    edge[:, :4] = True
    edge[0:2, 1:3] = False  # background on the image border
    expected = np.zeros_like(mask)
    expected[4:7, 4:7] = True
    expected[4:8, 9:11] = True
    assert (mvs.enclosed_holes(mask) == expected).all()
    # With an image: a hole as dark as the stage around the mask is background (a gap between
    # columns); one brighter than it (the shadowed inside of a collar) is kept.
    image = np.where(mask, 50.0, 0.0) + 0.01 * np.arange(mask.size).reshape(mask.shape) % 1.0
    image[4:8, 9:11] = 5.0
    only_bright = np.zeros_like(mask)
    only_bright[4:8, 9:11] = True
    assert (mvs.enclosed_holes(mask, image) == only_bright).all()
    assert not mvs.enclosed_holes(edge).any()
    assert not mvs.enclosed_holes(np.zeros((4, 4), bool)).any() and not mvs.enclosed_holes(np.ones((4, 4), bool)).any()


def test_a_hole_inside_the_outline_is_weaker_evidence_than_the_background_around_it(sphere_rig):
    # Three of twelve views lose a disc inside the sphere's outline (a dark inside of a collar
    # taken for background). Counted as background, they cut a tunnel through the hull that one
    # allowed rejection does not close; counted as holes (up to three views) the hull is whole.
    # The same discs cut from the outline (open to the background) still carve.
    views, _ = sphere_rig
    import cv2

    cpu = torch.device("cpu")
    holed = [mvs.View(v.K, v.R, v.t, v.width, v.height, mask=v.mask.copy()) for v in views]
    for k in (0, 4, 8):
        cv2.circle(holed[k].mask.view(np.uint8), (W // 2, H // 2), 8, 0, -1)
    holes = [mvs.enclosed_holes(v.mask) for v in holed]
    assert holes[0].sum() > 150 and not holes[1].any()

    def hull(vs, **kw):
        return mvs.visual_hull(vs, [-1, -1, -1], [1, 1, 1], 48, device=cpu, max_reject=1, **kw)

    whole, tunnel = hull(views), hull(holed)
    kept = hull(holed, holes=holes, max_hole_reject=3)
    strict_holes = hull(holed, holes=holes, max_hole_reject=2)
    centre = tuple(n // 2 for n in whole.occupancy.shape)
    assert whole.occupancy[centre] and kept.occupancy[centre] and not tunnel.occupancy[centre]
    assert (kept.occupancy == whole.occupancy).all()
    # Allowing two hole views: the centre, in all three, is carved; what two carve stays.
    assert not strict_holes.occupancy[centre]
    assert (tunnel.occupancy <= strict_holes.occupancy).all() and (strict_holes.occupancy <= kept.occupancy).all()
    assert strict_holes.occupancy.sum() > tunnel.occupancy.sum()
    # Cut from the outline instead, the same three views carve whatever the hole allowance.
    notched = [mvs.View(v.K, v.R, v.t, v.width, v.height, mask=v.mask.copy()) for v in holed]
    for k in (0, 4, 8):
        notched[k].mask[H // 2 - 3:H // 2 + 3, :W // 2] = False
    notch_holes = [mvs.enclosed_holes(v.mask) for v in notched]
    assert not notch_holes[0].any()
    assert not hull(notched, holes=notch_holes, max_hole_reject=3).occupancy[centre]


def test_tsdf_fusion_of_exact_depths_gives_the_sphere(sphere_rig):
    views, depths = sphere_rig
    V, faces, _ = mvs.fuse_tsdf(views, depths, voxel=0.02, trunc=0.06)
    assert len(faces) > 1000
    radius = np.linalg.norm(V, axis=1)
    assert np.abs(radius - RADIUS).mean() < 0.006  # measured 0.0026 with 0.02 voxels
    V2, F2, _ = mvs.clean_mesh(V, faces, target_faces=2000)
    assert len(F2) <= 2000 and len(F2) > 1500
    pts = mvs.sample_surface(V2, F2, 5000, seed=1)
    assert np.abs(np.linalg.norm(pts, axis=1) - RADIUS).mean() < 0.01


def test_clean_mesh_drops_small_components():
    big = _grid_sheet(40, 1.0)
    small = _grid_sheet(3, 0.02)
    V = np.concatenate([big[0], small[0] + [2.0, 0, 0]])
    Fc = np.concatenate([big[1], small[1] + len(big[0])])
    V2, F2, _ = mvs.clean_mesh(V, Fc, min_component_rel=0.05)
    assert len(F2) == len(big[1])
    assert V2[:, 0].max() <= 1.0 + 1e-9


def _grid_sheet(n, size):
    u, v = np.meshgrid(np.linspace(0, size, n + 1), np.linspace(0, size, n + 1))
    V = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return V, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def test_surface_distances_and_sampling_are_deterministic():
    V, Fc = _grid_sheet(10, 1.0)
    a = mvs.sample_surface(V, Fc, 2000, seed=5)
    b = mvs.sample_surface(V, Fc, 2000, seed=5)
    np.testing.assert_array_equal(a, b)
    assert np.all((a[:, :2] >= 0) & (a[:, :2] <= 1)) and np.all(a[:, 2] == 0)
    same = mvs.surface_distances(a, mvs.sample_surface(V, Fc, 2000, seed=6), threshold=0.05)
    assert same["fscore"] > 0.99 and same["chamfer"] < 0.02  # nearest-neighbour spacing of 2000 points: 0.011
    shifted = mvs.surface_distances(a + [0, 0, 0.05], a, threshold=0.02)
    assert shifted["fscore"] == 0.0 and abs(shifted["chamfer"] - 0.05) < 1e-9


def test_select_sources_prefers_nearby_views(sphere_rig):
    views, _ = sphere_rig
    picked = mvs.select_sources(views, 0, 4, target=np.zeros(3))
    assert set(picked) == {1, 11, 2, 10}


# -- the hull fallback -------------------------------------------------------------------------


def _plane_depth(view, normal, d):
    """Camera z at which each pixel's ray meets the plane normal · X = d."""
    dirs, c = rays(view)
    return ((d - np.asarray(normal) @ c) / (dirs @ np.asarray(normal))).astype(np.float32)


def _quad(x0, x1, z0, z1, y=0.0):
    """A rectangle in the plane y = `y` (two triangles)."""
    V = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], float)
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_hull_wall_fill_stands_in_only_where_the_fused_mesh_is_missing_on_a_side_wall():
    # A camera 2 m in front of a vertical wall y = 0 (z up), looking along +y.
    R, t = look_at([0.0, -2.0, 0.5], [0.0, 0.0, 0.5], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    hull_near = _plane_depth(view, [0.0, 1.0, 0.0], 0.0)
    view.mask = np.ones((H, W), bool)
    view.mask[:, :8] = False  # not garment there
    V, F = _quad(-5.0, 5.0, 0.5, 5.0)  # the fused mesh covers the wall above z = 0.5 only
    fill, cap = mvs.hull_wall_fill(view, hull_near, MeshCaster(V, F))
    assert (cap == 0).all()  # no far wall given: no cap map
    dirs, c = rays(view)
    z_world = c[2] + hull_near * dirs[..., 2]
    inner = np.zeros((H, W), bool)
    inner[2:-2, 10:-2] = True  # away from the image and mask edges, which the normal estimate leaves out
    below, above = inner & view.mask & (z_world < 0.49), inner & (z_world > 0.51)
    assert below.sum() > 500 and above.sum() > 500
    assert np.allclose(fill[below], hull_near[below])  # missing wall: the hull's depth
    assert (fill[above] == 0).all()  # the mesh is there: nothing added
    assert (fill[~view.mask] == 0).all()  # not garment: nothing added


def test_hull_wall_fill_never_puts_a_lid_on_a_cap():
    # The same camera raised and looking down at 45° onto a horizontal hull face (the cap
    # over an opening); the fused mesh is elsewhere, so every ray misses it.
    R, t = look_at([0.0, -2.0, 2.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    hull_near = _plane_depth(view, [0.0, 0.0, 1.0], 0.0)
    V, F = _quad(-1.0, 1.0, 10.0, 11.0, y=50.0)
    side, cap = mvs.hull_wall_fill(view, hull_near, MeshCaster(V, F))
    assert (side == 0).all() and (cap == 0).all()
    # Tilted to a side wall (normal 20° above horizontal), the same face is filled.
    wall = _plane_depth(view, [0.0, np.cos(np.radians(20)), -np.sin(np.radians(20))], 0.0)
    assert (mvs.hull_wall_fill(view, np.where(wall > 0, wall, 0), MeshCaster(V, F))[0] > 0).mean() > 0.8


def test_hull_wall_fill_moves_back_by_the_hulls_measured_lead_over_the_fused_surface():
    # The hull's wall stands 10 mm in front of the cloth (y = -0.01 against y = 0); the fused
    # mesh covers the wall above z = 0.5. Below it the fill takes the hull's depth plus the lead
    # measured above, which is exactly 10 mm of camera z for a camera looking along +y.
    R, t = look_at([0.0, -2.0, 0.5], [0.0, 0.0, 0.5], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    hull_near = _plane_depth(view, [0.0, 1.0, 0.0], -0.01)
    view.mask = np.ones((H, W), bool)
    V, F = _quad(-5.0, 5.0, 0.5, 5.0)
    fill, cap = mvs.hull_wall_fill(view, hull_near, MeshCaster(V, F))
    assert (cap == 0).all()  # no far wall given: no cap map
    dirs, c = rays(view)
    z_world = c[2] + hull_near * dirs[..., 2]
    inner = np.zeros((H, W), bool)
    inner[2:-2, 2:-2] = True
    below = inner & (z_world < 0.49)
    assert below.sum() > 500
    assert np.allclose(fill[below], hull_near[below] + 0.01, atol=1e-4)
    truth = _plane_depth(view, [0.0, 1.0, 0.0], 0.0)
    assert np.abs(fill[below] - truth[below]).max() < 1e-4



def test_hull_wall_fill_looks_through_a_cap_to_the_far_wall_less_the_lead():
    # Looking down at 45° through a cap (z = 0) onto the hull's far wall (y = 1, behind the
    # opening); the fused mesh is elsewhere, so the cap map is the far wall's depth exactly.
    R, t = look_at([0.0, -2.0, 2.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    hull_near = _plane_depth(view, [0.0, 0.0, 1.0], 0.0)
    hull_far = _plane_depth(view, [0.0, 1.0, 0.0], 1.0)
    ok = (hull_near > 0) & (hull_far > hull_near)
    inner = np.zeros((H, W), bool)
    inner[2:-2, 2:-2] = True
    V, F = _quad(-1.0, 1.0, 10.0, 11.0, y=50.0)
    side, cap = mvs.hull_wall_fill(view, np.where(ok, hull_near, 0), MeshCaster(V, F), hull_far=hull_far)
    sel = inner & ok & (cap > 0)
    assert sel.sum() > 0.9 * (inner & ok).sum() > 1000 and (side == 0).all()  # all but ok's rim
    assert np.allclose(cap[sel], hull_far[sel])
    # A side wall next to it whose pixels see the fused surface 10 mm behind the hull: the far
    # wall comes 10 mm (of camera z along the wall's rays) forward.
    R, t = look_at([0.0, -2.0, 0.5], [0.0, 0.0, 0.5], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    wall = _plane_depth(view, [0.0, 1.0, 0.0], -0.01)
    dirs, c = rays(view)
    up = c[2] + wall * dirs[..., 2] > 0.5
    # Above z = 0.5 the hull's wall is a side wall seen by the mesh; below, a (pretended) cap
    # region: a depth map whose normal points up there, made by a plane z = 0.5 - y tilted 45°.
    cap_near = _plane_depth(view, [0.0, 1.0, 1.0] / np.sqrt(2.0), 0.5 / np.sqrt(2.0) - 0.01)
    near = np.where(up, wall, cap_near)
    far = np.where(up, wall + 0.2, _plane_depth(view, [0.0, 1.0, 0.0], 0.5))
    V, F = _quad(-5.0, 5.0, 0.5, 5.0)
    side, cap = mvs.hull_wall_fill(view, near, MeshCaster(V, F), hull_far=far)
    band = np.zeros((H, W), bool)
    band[3:-3, 3:-3] = True
    lower = band & ~up & (cap > 0) & (far - near > 0.02)  # not where the lead would cross the near wall
    assert lower.sum() > 300
    assert np.allclose(cap[lower], far[lower] - 0.01, atol=1e-4)
    assert (side[band & up] == 0).all()  # seen by the mesh: nothing added



def test_unseen_fill_takes_the_prior_the_far_wall_behind_a_dark_cap_and_nothing_dark_without_a_hull():
    from stages import meshing

    # A solid hull box (|x|, |y| <= 0.5, 0 <= z <= 1) seen from above at 45° through its top cap;
    # the fused mesh is far away (every ray misses it), the first mesh (prior) sits at depth 2.
    hull = mvs.Hull(occupancy=np.ones((20, 20, 20), bool), lo=np.array([-0.5, -0.5, 0.0]), voxel=0.05)
    R, t = look_at([0.0, -2.0, 3.0], [0.0, 0.0, 1.0], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    near, far = mvs.hull_depth_bounds(view, hull, device=torch.device("cpu"), step_voxels=0.25)  # as unseen_fill
    view.mask = near > 0
    view.image = np.ones((H, W, 1), np.float32)
    view.image[:, : W // 2] = 0.01  # the left half dark
    prior = np.where(view.mask, 2.0, 0.0).astype(np.float32)
    away = MeshCaster(*_quad(-1.0, 1.0, 10.0, 11.0, y=50.0))
    fill, walls, _ = meshing.unseen_fill(view, prior, away, hull, dark_level=0.1, device=torch.device("cpu"))
    dirs, c = rays(view)
    on_cap = view.mask & (c[2] + near * dirs[..., 2] > 1.0 - 1.5 * hull.voxel)  # enters through the top
    inner = np.zeros((H, W), bool)
    inner[2:-2, 2:-2] = True
    dark_cap = inner & on_cap & (view.image[..., 0] < 0.1) & (far > near + 0.2)
    bright = inner & view.mask & (view.image[..., 0] >= 0.1)
    assert dark_cap.sum() > 200 and bright.sum() > 200
    got = dark_cap & (fill != 2.0)
    assert got.sum() > 0.9 * dark_cap.sum()  # the rim of the cap has no normal estimate
    assert np.allclose(fill[got], far[got], atol=1e-4)  # no side wall sees the mesh: no lead
    assert (fill[bright] == 2.0).all()  # bright: the first mesh, cap or not
    assert walls == int((view.mask & (fill != 2.0) & (fill > 0)).sum())
    # Without a hull nothing tells a lid from cloth: the dark pixels take nothing, the bright the prior.
    fill, walls, _ = meshing.unseen_fill(view, prior, away, None, dark_level=0.1, device=torch.device("cpu"))
    assert walls == 0 and (fill[view.mask & (view.image[..., 0] < 0.1)] == 0).all() and (fill[bright] == 2.0).all()
    # Where the mesh is seen nothing is added; where the prior misses too, a side wall stands in.
    R, t = look_at([0.0, -3.0, 0.5], [0.0, 0.0, 0.5], up=(0.0, 0.0, 1.0))
    side = pinhole(R, t)
    near, _ = mvs.hull_depth_bounds(side, hull, device=torch.device("cpu"), step_voxels=0.25)
    side.mask = near > 0
    side.image = np.ones((H, W, 1), np.float32)
    front = MeshCaster(*_quad(-0.6, 0.6, 0.5, 1.2, y=-0.5))  # the cloth on the hull's front face, upper half
    fill, walls, _ = meshing.unseen_fill(side, np.zeros((H, W), np.float32), front, hull, 0.1, torch.device("cpu"))
    dirs, c = rays(side)
    z_world = c[2] + near * dirs[..., 2]
    import cv2

    inner = cv2.erode(side.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # the rim has no normal
    lower, upper = inner & (z_world < 0.45), side.mask & (z_world > 0.55)
    assert lower.sum() > 200 and upper.sum() > 200
    assert (fill[upper] == 0).all() and np.allclose(fill[lower], near[lower], atol=1e-4) and walls >= lower.sum()


def test_unseen_fill_takes_the_prior_where_the_mesh_is_seen_through_a_hole_in_its_front():
    from stages import meshing

    # The front of a garment (y = 0, its faces towards the camera) with a square hole, its back
    # 0.3 m behind (y = 0.3, its faces outwards: away from the camera), seen from 2 m in front;
    # the first mesh (prior) is the whole front. Through the hole the rays meet the back of the
    # far wall's faces, 0.3 m beyond the prior: a bright pixel there takes the prior, a dark one
    # nothing (the inside of a collar is dark and deep by right); every other pixel stays as it is.
    R, t = look_at([0.0, -2.0, 0.5], [0.0, 0.0, 0.5], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    front = _plane_depth(view, [0.0, 1.0, 0.0], 0.0)
    view.mask = front > 0
    view.image = np.ones((H, W, 1), np.float32)
    parts = [_quad(-5.0, -0.1, -5.0, 5.0), _quad(0.1, 5.0, -5.0, 5.0), _quad(-0.1, 0.1, -5.0, 0.4),
             _quad(-0.1, 0.1, 0.6, 5.0)]
    V = np.concatenate([p[0] for p in parts])
    Fc = np.concatenate([p[1] + 4 * i for i, p in enumerate(parts)])
    wall_v, wall_f = _quad(-5.0, 5.0, -5.0, 5.0, y=0.3)
    holed = MeshCaster(np.concatenate([V, wall_v]), np.concatenate([Fc, wall_f[:, ::-1] + len(V)]))
    depth = mvs.mesh_depth(view, holed)
    through = view.mask & (depth > front + 0.2)
    assert through.sum() > 40
    fill, _, n_holes = meshing.unseen_fill(view, front, holed, None, dark_level=0.1, device=torch.device("cpu"),
                                           behind=0.05)
    assert np.allclose(fill[through], front[through]) and n_holes == through.sum()
    assert (fill[view.mask & ~through] == 0).all()
    # Without `behind` the back counts as seen: nothing is filled. Nor is it where the far
    # surface faces the camera (the front of some other cloth, not the inside of this garment).
    fill, _, _ = meshing.unseen_fill(view, front, holed, None, dark_level=0.1, device=torch.device("cpu"))
    assert (fill == 0).all()
    facing = MeshCaster(np.concatenate([V, wall_v]), np.concatenate([Fc, wall_f + len(V)]))
    fill, _, _ = meshing.unseen_fill(view, front, facing, None, dark_level=0.1, device=torch.device("cpu"),
                                     behind=0.05)
    assert (fill == 0).all()
    # A dark hole takes nothing.
    view.image[:] = 0.01
    fill, _, n_holes = meshing.unseen_fill(view, front, holed, None, dark_level=0.1, device=torch.device("cpu"),
                                           behind=0.05)
    assert (fill == 0).all() and n_holes == 0
    # With the visual hull (a slab 2 cm in front of the front to 2 cm behind the far wall) the
    # rays through the hole enter it through a side wall: still a hole. `walls` False: the hull
    # only tells that, and fills nothing else (the slab's side wall would stand in elsewhere).
    view.image[:] = 1.0
    hull = mvs.Hull(occupancy=np.ones((100, 17, 100), bool), lo=np.array([-1.0, -0.02, -1.0]), voxel=0.02)
    fill, walls, _ = meshing.unseen_fill(view, front, holed, hull, dark_level=0.1, device=torch.device("cpu"),
                                         behind=0.05, walls=False)
    assert walls == 0 and np.allclose(fill[through], front[through])  # the rim too: judged as one region
    assert (fill[view.mask & ~through] == 0).all()
    # Seen from above through the opening of a collar (the front ends 10 cm under the hull's top
    # cap), the same far wall's inside is lit cloth: its rays enter the hull through the cap, so
    # with the hull nothing is taken for a hole, without it the lid (the prior) would stand in.
    R, t = look_at([0.0, -2.0, 3.0], [0.0, 0.15, 0.8], up=(0.0, 0.0, 1.0))
    above = pinhole(R, t)
    lid = _plane_depth(above, [0.0, 0.0, 1.0], 1.0)
    front_v, front_f = _quad(-5.0, 5.0, -5.0, 0.9)
    collar = MeshCaster(np.concatenate([front_v, wall_v]), np.concatenate([front_f, wall_f[:, ::-1] + 4]))
    depth = mvs.mesh_depth(above, collar)
    dirs, c = rays(above)
    entry = c + lid[..., None] * dirs
    over = (depth > lid + 0.05) & (entry[..., 1] > 0.02) & (entry[..., 1] < 0.28)  # through the cap, onto the wall
    above.mask = over | (depth > 0)
    above.image = np.ones((H, W, 1), np.float32)
    assert over.sum() > 200
    prior = np.where(above.mask, lid, 0).astype(np.float32)
    fill, _, _ = meshing.unseen_fill(above, prior, collar, None, 0.1, torch.device("cpu"), behind=0.05)
    assert (fill[over] > 0).mean() > 0.99
    fill, _, n_holes = meshing.unseen_fill(above, prior, collar, hull, 0.1, torch.device("cpu"), behind=0.05,
                                           walls=False)
    assert (fill == 0).all() and n_holes == 0  # the side wall's rim above the cloth's edge as well


# -- the refinement sweep's pieces --------------------------------------------------------------


def test_mesh_depth_is_the_camera_z_of_the_mesh_and_zero_where_rays_miss_or_outside_the_mask():
    R, t = look_at([0.0, -2.0, 0.5], [0.0, 0.0, 0.5], up=(0.0, 0.0, 1.0))
    view = pinhole(R, t)
    view.mask = np.ones((H, W), bool)
    view.mask[:, :8] = False
    V, F = _quad(-5.0, 5.0, 0.5, 5.0)  # the wall y = 0 above z = 0.5
    z = mvs.mesh_depth(view, MeshCaster(V, F))
    dirs, c = rays(view)
    truth = _plane_depth(view, [0.0, 1.0, 0.0], 0.0)
    z_world = c[2] + truth * dirs[..., 2]
    above, below = view.mask & (z_world > 0.51), z_world < 0.49
    assert above.sum() > 500 and below.sum() > 500
    assert np.allclose(z[above], truth[above], rtol=1e-5)  # camera z, not the distance along the ray
    assert (z[below] == 0).all() and (z[~view.mask] == 0).all()


def test_a_narrow_sweep_around_an_offset_prior_recovers_the_plane(plane_rig):
    # The refinement sweep's set-up: a prior surface 1.5 % of the depth in front of the plane
    # (30 mm at 2 m), searched from 1 % ahead of it to 3 % behind with 41 hypotheses (2 mm apart).
    views, depths = plane_rig
    prior = depths[0] * 0.985
    depth, cost = mvs.plane_sweep(views[0], views[1:], prior * 0.99, prior * 1.03, 41, window=7, top_k=2)
    inner = np.zeros((H, W), bool)
    inner[8:-8, 8:-8] = True
    ok = inner & (depth > 0)
    assert ok.sum() > 0.9 * inner.sum()
    err = np.abs(depth[ok] - depths[0][ok])
    # Measured: 0.0018 median, 0.0078 at the 95th percentile (a pixel here spans 0.022 at 2 m),
    # against the prior's 0.03 everywhere: about the full-range sweep's accuracy (test above).
    assert np.median(err) < 0.003 and np.percentile(err, 95) < 0.012


def test_a_bumpy_prior_smoothed_first_gives_a_better_narrow_sweep(plane_rig):
    # The refinement's hypotheses follow its prior surface across the ZNCC window: a prior with
    # 4-pixel bumps of ±1 % of the depth (20 mm at 2 m) tilts every window; smoothed first
    # (mvs.smooth_depth), the hypotheses are near-parallel to the plane again.
    views, depths = plane_rig
    v, u = np.mgrid[0:H, 0:W]
    bumps = np.where(((u // 4) + (v // 4)) % 2 == 0, 1.01, 0.99).astype(np.float32)
    prior = depths[0] * 0.995 * bumps
    inner = np.zeros((H, W), bool)
    inner[8:-8, 8:-8] = True

    def median_error(p):
        depth, _ = mvs.plane_sweep(views[0], views[1:], p * 0.97, p * 1.03, 31, window=7, top_k=2,
                                   device=torch.device("cpu"))
        ok = inner & (depth > 0)
        return float(np.median(np.abs(depth[ok] - depths[0][ok]))), ok.sum() / inner.sum()

    raw_err, _ = median_error(prior)
    smooth_err, smooth_cover = median_error(mvs.smooth_depth(prior, 3.0, 0.1))
    # Measured: 0.0202 median error with the bumpy prior, 0.0023 with it smoothed (the plane's
    # own full-range figure is 0.0018), both covering every inner pixel.
    assert smooth_cover > 0.95 and smooth_err < 0.004 and raw_err > 4 * smooth_err


def test_box_mean_counts_only_pixels_inside_the_image():
    x = torch.arange(25, dtype=torch.float32).reshape(1, 1, 5, 5)  # x[r, c] = 5 r + c
    m = mvs._box(x, 3)[0, 0]
    assert m[0, 0].item() == pytest.approx((0 + 1 + 5 + 6) / 4)  # a corner: 2 x 2 inside
    assert m[0, 2].item() == pytest.approx((1 + 2 + 3 + 6 + 7 + 8) / 6)  # an edge: 2 x 3
    assert m[2, 2].item() == pytest.approx(12.0)  # the centre: the mean of 6..18 is 12
    assert m[4, 4].item() == pytest.approx((18 + 19 + 23 + 24) / 4)


def test_smooth_depth_keeps_edges_holes_and_constant_surfaces():
    depth = np.full((40, 60), 2.0, np.float32)
    depth[:, 30:] = 2.5  # a 0.5 step: an occlusion edge
    depth[10:14, 5:9] = 0  # a hole
    out = mvs.smooth_depth(depth, 3.0, 0.02)
    assert (out[10:14, 5:9] == 0).all()  # holes stay holes
    valid = depth > 0
    # Neither the hole (0) nor the far side of the step pulls a pixel: constant on each side.
    assert np.abs(out[valid] - depth[valid]).max() < 1e-5
    rng = np.random.default_rng(0)
    noisy = np.where(valid, depth + rng.normal(0, 0.005, depth.shape), 0).astype(np.float32)
    out = mvs.smooth_depth(noisy, 3.0, 0.02)
    left, right = valid[:, :30] & (np.arange(30)[None] < 26), np.s_[:, 34:]
    assert np.std(out[:, :30][left] - 2.0) < 0.4 * 0.005  # noise averaged down
    assert np.abs(out[right] - 2.5).max() < 0.01  # and the edge kept
    assert np.isfinite(out).all()
    assert (mvs.smooth_depth(np.zeros((8, 8), np.float32), 3.0, 0.02) == 0).all()
    assert np.array_equal(mvs.smooth_depth(depth, 0.0, 0.02), depth)
