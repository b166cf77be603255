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
