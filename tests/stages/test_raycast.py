"""Shadow rays of `MeshCaster.visibility` on a reconstructed-looking (bumpy) mesh."""

from __future__ import annotations

import math

import numpy as np

from stages.raycast import MeshCaster


def _zigzag_sheet(n: int = 40, spacing: float = 0.01, slope_deg: float = 12.0):
    """A 0.4 m sheet whose vertex rows alternate in height, so its faces tilt ±slope_deg about
    the y axis while its smooth vertex normals point straight up: triangle-scale bumps, as a
    TSDF mesh has them."""
    h = 0.5 * spacing * math.tan(math.radians(slope_deg))
    xs = np.arange(n + 1) * spacing - 0.5 * n * spacing
    x, y = np.meshgrid(xs, xs, indexing="ij")
    z = np.where(np.arange(n + 1)[:, None] % 2 == 0, h, -h) * np.ones_like(y)
    V = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F, h


def test_grazing_light_on_triangle_scale_bumps_is_judged_by_the_smooth_normal():
    V, F, h = _zigzag_sheet()
    caster = MeshCaster(V, F)
    rng = np.random.default_rng(0)
    o = np.concatenate([rng.uniform(-0.15, 0.15, (2000, 2)), np.ones((2000, 1))], 1)
    down = np.tile([0.0, 0.0, -1.0], (2000, 1))
    hits = caster.cast_hits(o, down)
    p = o[hits["pix"]] + hits["t"][:, None] * down[hits["pix"]]
    assert len(p) == 2000 and np.all(hits["normal"][:, 2] > 0.99)
    # A point light far along +x, 6° above the sheet: every face tilted away from it by 12°
    # faces away, but the cloth's surface (the smooth normal) faces it.
    elev = math.radians(6.0)
    light = np.array([[100 * math.cos(elev), 0.0, 100 * math.sin(elev)]])
    offset = 2.4 * h  # above every crest: no true occluder between any point and the light
    smooth = caster.visibility(p, hits["normal"], light, np.array([True]), offset)
    faces = caster.visibility(p, hits["geom"], light, np.array([True]), offset)
    assert smooth.mean() > 0.99
    # the face-normal rule leaves about half the sheet dark: the jagged shadows this avoids
    assert 0.3 < faces.mean() < 0.7
    # a light under the sheet still lights nothing seen from above (two-sided cloth)
    below = caster.visibility(p, hits["normal"], light * np.array([1.0, 1.0, -1.0]), np.array([True]), offset)
    assert below.max() == 0.0


def _pinhole(width=32, height=24, f=100.0):
    """A camera at the origin looking along +z (world = camera frame)."""
    return {"width": width, "height": height, "fx": f, "fy": f, "cx": (width - 1) / 2, "cy": (height - 1) / 2,
            "R": np.eye(3).tolist(), "t": [0.0, 0.0, 0.0], "distortion": [0.0] * 5}


def _half_plane_caster(cam, edge_u: float, z: float = 1.0):
    """A square at depth z covering every pixel column left of image x = edge_u."""
    x_edge = (edge_u - cam["cx"]) / cam["fx"] * z
    V = np.array([[-5.0, -5.0, z], [x_edge, -5.0, z], [x_edge, 5.0, z], [-5.0, 5.0, z]])
    return MeshCaster(V, np.array([[0, 1, 2], [0, 2, 3]]))


def test_silhouette_pixels_get_the_share_of_the_pixel_the_mesh_covers():
    from stages.raycast import view_rays

    cam = _pinhole()
    # Edge at x = 10.7: column 10 (9.5..10.5) is covered whole, column 11 (10.5..11.5) for 0.2 of
    # its width; 4 × 4 stratified sub-rays (x offsets ±0.125, ±0.375) see 1 of 4 columns there.
    caster = _half_plane_caster(cam, 10.7)
    plain = view_rays(cam, caster, 0)
    assert set(np.unique(plain["pix"] % 32)) == set(range(11)) and np.all(plain["coverage"] == 1)
    rays = view_rays(cam, caster, 4)
    col = rays["pix"] % 32
    assert set(np.unique(col)) == set(range(12))
    assert np.all(rays["coverage"][col <= 10] == 1.0)
    assert np.allclose(rays["coverage"][col == 11], 0.25)
    # column 11's ray is the hitting sub-ray nearest its centre (x = 11 − 0.375), on the square
    x_hit = rays["origins"][col == 11, 0] + rays["t"][col == 11] * rays["dirs"][col == 11, 0]
    assert np.allclose(x_hit, (10.625 - cam["cx"]) / cam["fx"], atol=1e-5)
    # with the edge anywhere in a pixel, the coverage is within the grid's 1/8 of the true share
    for edge in np.linspace(10.51, 11.49, 9):
        r = view_rays(cam, _half_plane_caster(cam, edge), 4)
        c = r["pix"] % 32
        share = edge - 10.5
        got = r["coverage"][c == 11]
        assert (len(got) == 0 and share < 0.125) or np.allclose(got, got[0]) and abs(got[0] - share) <= 0.125 + 1e-9
        assert np.all(r["coverage"][c <= 10] == 1.0) and not np.any(c >= 12)


def test_a_sliver_between_the_sub_rays_covers_nothing():
    """A strip 0.1 px wide through column 10's centre: its centre rays hit, but none of the
    4 × 4 sub-rays does, so with supersampling the column is not garment (coverage 0)."""
    from stages.raycast import view_rays

    cam = _pinhole()
    x0, x1 = ((10 - 0.05 - cam["cx"]) / cam["fx"], (10 + 0.05 - cam["cx"]) / cam["fx"])
    V = np.array([[x0, -5.0, 1.0], [x1, -5.0, 1.0], [x1, 5.0, 1.0], [x0, 5.0, 1.0]])
    caster = MeshCaster(V, np.array([[0, 1, 2], [0, 2, 3]]))
    assert set(np.unique(view_rays(cam, caster, 0)["pix"] % 32)) == {10}
    assert len(view_rays(cam, caster, 4)["pix"]) == 0


def test_sub_pixel_squares_cover_their_own_share_of_the_pixel():
    """`view_rays` with an offset and a footprint: the rays go through the sub-pixel square's
    centre, and the silhouette coverage is the share of that square. Over a 2 × 2 grid of
    squares the mean coverage is the pixel's share to within the combined 8 × 8 grid's 1/16."""
    from stages.raycast import view_rays

    cam = _pinhole()
    caster = _half_plane_caster(cam, 10.7)
    # Column 11's left square spans x = 10.5..11.0: its centre (10.75) misses, and 2 of its
    # 4 sub-ray columns (10.5625, 10.6875) hit.
    left = view_rays(cam, caster, 4, offset=(-0.25, -0.25), footprint=0.5)
    col = left["pix"] % 32
    assert np.allclose(left["coverage"][col == 11], 0.5) and np.all(left["coverage"][col <= 10] == 1.0)
    x_hit = left["origins"][col == 11, 0] + left["t"][col == 11] * left["dirs"][col == 11, 0]
    assert np.allclose(x_hit, (10.6875 - cam["cx"]) / cam["fx"], atol=1e-5)
    # Without edge supersampling the rays go through the squares' centres: column 10's right
    # square is centred at 10.25 (hits), column 11's left one at 10.75 (misses).
    right = view_rays(cam, caster, 0, offset=(0.25, 0.0), footprint=0.5)
    x = right["origins"][:, 0] + right["t"] * right["dirs"][:, 0]
    assert np.allclose(x, ((right["pix"] % 32) + 0.25 - cam["cx"]) / cam["fx"], atol=1e-6)
    assert set(np.unique(right["pix"] % 32)) == set(range(11))
    for edge in np.linspace(10.51, 11.49, 9):
        c = _half_plane_caster(cam, edge)
        total = 0.0
        for dx in (-0.25, 0.25):
            for dy in (-0.25, 0.25):
                r = view_rays(cam, c, 4, offset=(dx, dy), footprint=0.5)
                got = r["coverage"][(r["pix"] % 32) == 11]
                total += float(got[0]) if len(got) else 0.0
        assert abs(total / 4 - (edge - 10.5)) <= 1 / 16 + 1e-9
