"""Photometric stereo with specular and sheen lobes (stages.specular_ps): hand-computed lobe and
least-squares values, normals recovered from glints that Lambertian PS cannot use, and the
extremes that must stay finite."""

from __future__ import annotations

import numpy as np
import pytest

from stages import photometric as ps
from stages import specular_ps as sp


def _dome(n_ring: int = 5, rings=(20.0, 40.0, 60.0)) -> np.ndarray:
    """Light directions on rings of a dome around +z, plus the zenith (16 for the defaults)."""
    dirs = [[0.0, 0.0, 1.0]]
    for i, elev in enumerate(rings):
        for j in range(n_ring):
            phi = 2 * np.pi * (j + 0.5 * i) / n_ring
            t = np.radians(elev)
            dirs.append([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)])
    return np.asarray(dirs)


def _render(normal, view, lights, rho, sigma, alpha, eta=0.0, sheen_r=0.5):
    """Per-light s_k of the model in the module docstring, for one pixel (K,)."""
    h = ps.normalize(lights + view)
    cos_l = lights @ normal
    cos_h = np.clip(h @ normal, 0, 1)
    nv = max(float(view @ normal), 0.05)
    lit = cos_l > 0
    nl = np.maximum(cos_l, 1e-6)
    spec = sp.ggx(cos_h, alpha) / (4 * nv)
    sheen = sp.charlie(cos_h, sheen_r) * nl / (4 * (nl + nv - nl * nv))
    return np.where(lit, rho * np.maximum(cos_l, 0) + sigma * spec + eta * sheen, 0.0)


def _tilt(deg: float, azimuth_deg: float) -> np.ndarray:
    t, p = np.radians(deg), np.radians(azimuth_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def test_lobe_shapes_match_hand_computed_values():
    # GGX at the peak: 1 / (π α²); at cos θ = 0: α² / π.
    assert sp.ggx(np.array(1.0), 0.1) == pytest.approx(1 / (np.pi * 0.01))
    assert sp.ggx(np.array(0.0), 0.1) == pytest.approx(0.01 / np.pi)
    # Charlie: 0 at the peak, (2 + 1/r) / (2π) at 90°.
    assert sp.charlie(np.array(1.0), 0.5) == pytest.approx(0.0)
    assert sp.charlie(np.array(0.0), 0.5) == pytest.approx(4 / (2 * np.pi))
    # sin θ_h = 0.6 (cos 0.8), r = 0.5: (2 + 2) · 0.36 / (2π).
    assert sp.charlie(np.array(0.8), 0.5) == pytest.approx(4 * 0.36 / (2 * np.pi))


def test_nnls_closed_form_with_an_active_constraint():
    # min |Bx − y|² for B = [[1, 0], [0, 1], [1, 1]], y = (1, −1, 0): unconstrained x = (1, −1);
    # with x ≥ 0 the optimum is x = (0.5, 0) (residual 0.25 + 1 + 0.25 = 1.5).
    B = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    y = np.array([1.0, -1.0, 0.0])
    A = {(0, 0): np.array(B[:, 0] @ B[:, 0]), (0, 1): np.array(B[:, 0] @ B[:, 1]),
         (1, 1): np.array(B[:, 1] @ B[:, 1])}
    b = [np.array(B[:, 0] @ y), np.array(B[:, 1] @ y)]
    res, x = sp.nnls(A, b, np.array(y @ y))
    assert x == pytest.approx([0.5, 0.0])
    assert res == pytest.approx(1.5)
    # Three unknowns, all free: an exact fit has residual 0.
    B3 = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [1, 1, 1]])
    x_true = np.array([0.5, 0.25, 2.0])
    y3 = B3 @ x_true
    A3 = {(i, j): np.array(B3[:, i] @ B3[:, j]) for i in range(3) for j in range(i, 3)}
    res3, x3 = sp.nnls(A3, [np.array(B3[:, i] @ y3) for i in range(3)], np.array(y3 @ y3))
    assert x3 == pytest.approx(x_true)
    assert abs(res3) < 1e-9


@pytest.mark.parametrize("tilt,azimuth", [(12.0, 30.0), (18.0, 200.0), (5.0, 100.0)])
def test_a_mirror_facet_is_found_from_its_glint_and_its_tail(tilt, azimuth):
    """A sequin: almost no diffuse light, a sharp GGX lobe (α 0.05), tilted off the cloth normal
    (the prior, +z). Lambertian robust PS has nothing to stand on; the lobe fit finds the facet."""
    lights = _dome()
    view = ps.normalize(np.array([0.1, -0.05, 1.0]))
    normal = _tilt(tilt, azimuth)
    s = _render(normal, view, lights, rho=0.002, sigma=0.9, alpha=0.05)
    obs = np.repeat(s[None, :, None], 3, axis=2)
    k = len(lights)
    fit = sp.ps_specular(obs, lights[None], np.ones((1, k, 3)), view=view[None], prior=np.array([[0.0, 0.0, 1.0]]))
    assert ps.angular_error_deg(fit.normal[0], normal) < 1.5
    # The peak light clips; on a 1.25° grid lobe width and weight trade off, but the lobe is sharp.
    assert fit.roughness[0] <= 0.1 and fit.specular[0].min() > 0.1
    assert fit.confidence[0] > 0.5
    rob = ps.ps_robust(obs, lights[None], np.ones((1, k, 3)), prior=np.array([[0.0, 0.0, 1.0]]), view=view[None],
                       specular_cos=np.cos(np.radians(20)))
    assert ps.angular_error_deg(rob.normal[0], normal) > ps.angular_error_deg(fit.normal[0], normal) + 2.0


def test_lambertian_and_sheen_pixels():
    lights = _dome()
    view = np.array([0.0, 0.0, 1.0])
    k = len(lights)
    normals = np.stack([_tilt(10.0, 60.0), _tilt(15.0, 250.0)])
    s = np.stack([_render(normals[0], view, lights, rho=0.6, sigma=0.0, alpha=0.3),  # matte
                  _render(normals[1], view, lights, rho=0.15, sigma=0.0, alpha=0.3, eta=0.8)])  # velvet
    colour = np.array([1.0, 0.5, 0.25])
    obs = s[:, :, None] * colour
    fit = sp.ps_specular(obs, np.broadcast_to(lights, (2, k, 3)), np.ones((2, k, 3)),
                         view=np.tile(view, (2, 1)), prior=np.tile([0.0, 0.0, 1.0], (2, 1)))
    err = ps.angular_error_deg(fit.normal, normals)
    assert err.max() < 1.0
    assert fit.albedo[0] == pytest.approx(0.6 * colour, rel=0.02)
    assert fit.specular[0].max() < 0.01 and fit.sheen[0].max() < 0.01
    assert fit.sheen[1] == pytest.approx(0.8 * colour, rel=0.1)
    assert fit.albedo[1] == pytest.approx(0.15 * colour, rel=0.1)


def test_extremes_stay_finite_and_abstain():
    lights = _dome()
    k = len(lights)
    n = 6
    obs = np.zeros((n, k, 3))  # pixel 0: black
    obs[1] = 1.0  # saturated under every light
    obs[2] = np.nan
    obs[3, :, 1] = np.inf
    obs[4] = 0.3
    irr = np.ones((n, k, 3))
    irr[4] = 0.0  # no light reaches it
    obs[5, :6] = 0.2  # six usable lights: too few even for the fit without sheen (five unknowns + 2)
    valid = np.ones((n, k), bool)
    valid[5, 6:] = False
    fallback = np.tile([0.0, 0.6, 0.8], (n, 1))
    fit = sp.ps_specular(obs, np.broadcast_to(lights, (n, k, 3)), irr, valid, view=np.tile([0.0, 0.0, 1.0], (n, 1)),
                         prior=np.tile([0.0, 0.0, 1.0], (n, 1)), fallback=fallback)
    for value in (fit.normal, fit.albedo, fit.specular, fit.sheen, fit.roughness, fit.confidence, fit.std_deg):
        assert np.isfinite(value).all()
    assert np.allclose(np.linalg.norm(fit.normal, axis=1), 1.0)
    assert fit.confidence[[1, 4, 5]].max() == 0.0
    assert np.allclose(fit.normal[[1, 4, 5]], fallback[[1, 4, 5]])
    # An empty input and a pixel with no lights at all.
    empty = sp.ps_specular(np.zeros((0, k, 3)), np.zeros((0, k, 3)), np.zeros((0, k, 3)), view=np.zeros((0, 3)),
                           prior=np.zeros((0, 3)))
    assert empty.normal.shape == (0, 3)
    none = sp.ps_specular(np.zeros((2, 0, 3)), np.zeros((2, 0, 3)), np.zeros((2, 0, 3)), view=np.zeros((2, 3)),
                          prior=np.zeros((2, 3)))
    assert np.isfinite(none.normal).all() and (none.confidence == 0).all()


def test_threads_give_the_same_answer():
    rng = np.random.default_rng(3)
    lights = _dome()
    k = len(lights)
    normals = np.stack([_tilt(rng.uniform(0, 20), rng.uniform(0, 360)) for _ in range(40)])
    view = np.array([0.0, 0.0, 1.0])
    s = np.stack([_render(nrm, view, lights, rho=0.05, sigma=0.5, alpha=0.1) for nrm in normals])
    args = (np.repeat(s[..., None], 3, axis=2), np.broadcast_to(lights, (40, k, 3)), np.ones((40, k, 3)))
    kw = dict(view=np.tile(view, (40, 1)), prior=np.tile([0.0, 0.0, 1.0], (40, 1)), chunk=8)
    one = sp.ps_specular(*args, **kw, threads=1)
    two = sp.ps_specular(*args, **kw, threads=2)
    assert np.array_equal(one.normal, two.normal) and np.array_equal(one.confidence, two.confidence)
    assert np.median(ps.angular_error_deg(one.normal, normals)) < 1.5


def test_fusion_keeps_a_lobe_normal_the_mesh_disagrees_with():
    ps_n = np.array([[0.0, 0.0, 1.0]] * 2)
    mesh_n = ps.normalize(np.array([[0.0, 0.5, 1.0]] * 2))  # 26.6° away
    conf = np.array([0.5, 0.5])
    fused, _ = ps.fuse_normals(ps_n, conf, mesh_n, np.ones(2), mesh_weight=0.2, deviation_deg=15.0,
                               trust_ps=np.array([False, True]))
    theta = np.degrees(np.arctan(0.5))
    gate = 1 / (1 + (theta / 15.0) ** 2)
    # Lambertian PS far from the mesh loses weight; a lobe fit keeps its own and the mesh loses.
    expected_plain = ps.normalize(0.5 * gate * ps_n[0] + 0.2 * mesh_n[0])
    expected_trusted = ps.normalize(0.5 * ps_n[1] + 0.2 * gate * mesh_n[1])
    assert ps.angular_error_deg(fused[0], expected_plain) < 1e-6
    assert ps.angular_error_deg(fused[1], expected_trusted) < 1e-6
    assert ps.angular_error_deg(fused[1], ps_n[1]) < ps.angular_error_deg(fused[0], ps_n[0])


def test_seven_lights_fit_without_the_sheen_lobe():
    lights = _dome()
    k = len(lights)
    view = np.array([0.0, 0.0, 1.0])
    normal = _tilt(12.0, 140.0)
    s = _render(normal, view, lights, rho=0.3, sigma=0.1, alpha=0.2)  # nothing clips
    valid = np.zeros((1, k), bool)
    valid[0, np.argsort(-(lights @ normal))[:7]] = True  # the seven lights nearest the normal
    fit = sp.ps_specular(np.repeat(s[None, :, None], 3, axis=2), lights[None], np.ones((1, k, 3)), valid,
                         view=view[None], prior=np.array([[0.0, 0.0, 1.0]]))
    assert fit.used[0] == 7 and fit.confidence[0] > 0
    assert ps.angular_error_deg(fit.normal[0], normal) < 2.0
    assert (fit.sheen == 0).all()


def _lobe_inputs(s_rows, valid, view, mesh_n):
    """fit_lobes' arguments for pixels of irradiance-normalised observations `s_rows` (N, K) under
    the `_dome` lights, robust PS having abstained (confidence 0, the mesh normal as its normal)."""
    lights = _dome()
    n, k = s_rows.shape
    obs = np.repeat(s_rows[:, :, None], 3, axis=2)
    l = np.broadcast_to(lights, (n, k, 3)).copy()
    return (obs, l, np.ones((n, k, 3)), valid, np.broadcast_to(view, (n, 3)).copy(), mesh_n, np.ones(n, bool),
            mesh_n.copy(), np.zeros(n), np.zeros((n, 3)), valid.sum(axis=1))


def test_every_light_refit_needs_a_glint_above_the_noise():
    """Where the mesh's shadow rays leave a pixel too few lights, the lobe fit is redone with every
    light and kept if mirror-like (sequins, whose mesh and so its shadows are wrong). A sequin
    glinting under a light the mesh calls shadowed keeps that fit. A pixel that the mesh rightly
    shadows from most lights keeps the mesh normal: its observations are those of a pixel inside
    the neck opening of `pipeline sample --seed 6` (irradiance-normalised, rounded), 0.0049 at the
    brightest (2.5 dark levels), where a lobe fitted to the noise lands 30° off."""
    from stages import normal_fusion as nf
    from stages.normals import NormalsConfig
    cfg = NormalsConfig()
    lights = _dome()
    k = len(lights)
    view = ps.normalize(np.array([0.1, -0.05, 1.0]))
    facet = _tilt(12.0, 30.0)
    sequin = _render(facet, view, lights, rho=0.002, sigma=0.3, alpha=0.05)  # its glint 0.67, unclipped
    neck = np.array([0.0, 0.0001, 0.0041, 0.0001, 0.0015, 0.0027, 0.0, 0.0049, 0.0, 0.0001, 0.0, 0.0, 0.0, 0.0,
                     0.0, 0.0001])
    mesh_n = np.array([[0.0, 0.0, 1.0], _tilt(15.0, 250.0)])
    valid = np.zeros((2, k), bool)
    valid[0, np.argsort(-sequin)[-3:]] = True  # the sequin's mesh shadows hide its glint
    valid[1, [0, 2, 4, 5, 7]] = True
    args = _lobe_inputs(np.stack([sequin, neck]), valid, view, mesh_n)
    normal, conf, _, fitted = nf.fit_lobes(*args, cfg)
    assert fitted[0] and ps.angular_error_deg(normal[0], facet) < 2.0 and conf[0] > 0
    assert not fitted[1] and ps.angular_error_deg(normal[1], mesh_n[1]) < 1e-9 and conf[1] == 0
    # Without the brightness test the dim pixel takes the lobe.
    old = nf.GLINT_PEAK
    try:
        nf.GLINT_PEAK = 0.0
        normal0, _, _, fitted0 = nf.fit_lobes(*args, cfg)
    finally:
        nf.GLINT_PEAK = old
    assert fitted0[1] and ps.angular_error_deg(normal0[1], mesh_n[1]) > 20.0
