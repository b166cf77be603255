"""Photometric stereo core (stages.photometric): analytic Lambertian data, light models,
conditioning and the extremes that must stay finite."""

from __future__ import annotations

import numpy as np
import pytest

from stages import photometric as ps


def _hemisphere_dirs(rng, n: int, max_angle_deg: float, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Unit vectors within `max_angle_deg` of `axis` (uniform in solid angle)."""
    cos_min = np.cos(np.radians(max_angle_deg))
    z = rng.uniform(cos_min, 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(1 - z * z)
    v = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    if np.allclose(axis, [0, 0, 1]):
        return v
    # Rotate +z onto axis (Rodrigues).
    k = np.cross([0, 0, 1.0], axis)
    s, c = np.linalg.norm(k), axis[2]
    k = k / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + s * K + (1 - c) * K @ K
    return v @ R.T


def _render(normals, albedo, dirs, irradiance):
    """Lambertian obs (N, K, 3) = albedo · max(n·l, 0) · E."""
    shade = np.clip(np.einsum("nki,ni->nk", dirs, normals), 0.0, None)
    return albedo[:, None, :] * shade[..., None] * irradiance


@pytest.fixture
def scene():
    rng = np.random.default_rng(1)
    n = 2000
    normals = _hemisphere_dirs(rng, n, 25.0)
    albedo = rng.uniform(0.1, 0.9, (n, 3))
    light_dirs = _hemisphere_dirs(rng, 12, 60.0)
    light_dirs = light_dirs[light_dirs[:, 2] > np.cos(np.radians(60))]
    return rng, normals, albedo, light_dirs


def test_least_squares_recovers_lambertian_normals_with_distant_rgb_lights(scene):
    rng, normals, albedo, light_dirs = scene
    # Distant lights, as published PS data gives them: directions and per-light RGB intensities.
    intensities = rng.uniform(0.5, 2.0, (len(light_dirs), 3))
    lights = ps.LightSet.from_lists(directions=list(light_dirs * 3.7), intensities=list(intensities))
    dirs, irr, dist = ps.light_geometry(lights, np.zeros((len(normals), 3)))
    assert np.isinf(dist).all() and np.allclose(dirs[0], light_dirs)
    obs = _render(normals, albedo, dirs, irr)
    obs_noisy = obs * (1 + 0.002 * rng.standard_normal(obs.shape))
    for estimator in (ps.ps_least_squares, ps.ps_robust):
        exact = estimator(obs, dirs, irr)
        assert ps.angular_error_deg(exact.normal, normals).max() < 1e-6
        assert np.allclose(exact.albedo, albedo, rtol=1e-6)
        noisy = estimator(obs_noisy, dirs, irr)
        assert ps.angular_error_deg(noisy.normal, normals).max() < 0.5
        assert noisy.confidence.min() > 0.5


def test_point_lights_with_falloff_and_coloured_intensity():
    rng = np.random.default_rng(2)
    n = 500
    points = rng.uniform(-0.2, 0.2, (n, 3))
    normals = _hemisphere_dirs(rng, n, 20.0)
    albedo = rng.uniform(0.2, 0.8, (n, 3))
    positions = 2.5 * _hemisphere_dirs(rng, 8, 55.0)
    intensities = [[6.0, 5.0, 4.0], 5.0, [1.0, 7.0, 2.0], 6.0, 6.0, [3.0, 3.0, 9.0], 6.0, 4.0]
    lights = ps.LightSet.from_lists(positions=list(positions), intensities=intensities)
    dirs, irr, dist = ps.light_geometry(lights, points)
    to_light = positions[None] - points[:, None]
    assert np.allclose(dist, np.linalg.norm(to_light, axis=2))
    assert np.allclose(irr[:, 0, :], np.array([6.0, 5.0, 4.0]) / dist[:, 0, None] ** 2)
    obs = _render(normals, albedo, dirs, irr)
    result = ps.ps_robust(obs, dirs, irr)
    assert ps.angular_error_deg(result.normal, normals).max() < 1e-6
    assert np.allclose(result.albedo, albedo, rtol=1e-6)
    # Mixed point and distant lights and a change of frame give the same geometry.
    mixed = ps.LightSet.from_lists(positions=[positions[0], None], directions=[None, [0, 0, 2.0]],
                                   intensities=[1.0, [1, 2, 3]])
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    moved = mixed.transformed(R, [1.0, 2.0, 3.0])
    d0, e0, _ = ps.light_geometry(mixed, points[:3])
    d1, e1, _ = ps.light_geometry(moved, points[:3] @ R.T + [1.0, 2.0, 3.0])
    assert np.allclose(d0 @ R.T, d1) and np.allclose(e0, e1)


def test_three_lights_solve_exactly():
    rng = np.random.default_rng(3)
    normals = _hemisphere_dirs(rng, 300, 15.0)
    albedo = rng.uniform(0.2, 0.8, (300, 3))
    light_dirs = ps.normalize(np.array([[0.6, 0.0, 1.0], [-0.3, 0.5, 1.0], [-0.3, -0.5, 1.0]]))
    dirs = np.broadcast_to(light_dirs, (300, 3, 3)).copy()
    irr = np.ones((300, 3, 3))
    obs = _render(normals, albedo, dirs, irr)
    for estimator in (ps.ps_least_squares, ps.ps_robust):
        result = estimator(obs, dirs, irr)
        assert ps.angular_error_deg(result.normal, normals).max() < 1e-6
        assert np.allclose(result.albedo, albedo, rtol=1e-6)
        assert (result.used == 3).all()
        # Three lights leave no residual to check the fit with: confident, but not certain.
        assert 0.3 < result.confidence.min() and result.confidence.max() < 1.0


def test_near_coplanar_lights_give_low_confidence_not_nan():
    rng = np.random.default_rng(4)
    n = 400
    normals = _hemisphere_dirs(rng, n, 20.0, axis=(0.0, 1.0, 1.0))
    albedo = np.full((n, 3), 0.5)
    # Lights within 0.3° of the x-z plane: the y component of the normal is barely observable.
    az = np.radians(np.linspace(-60, 60, 8))
    el = np.radians(rng.uniform(-0.3, 0.3, 8))
    flat = np.stack([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)], axis=1)
    good = _hemisphere_dirs(rng, 8, 60.0, axis=(0.0, 0.5, 1.0))
    confidences = {}
    for name, light_dirs in (("coplanar", flat), ("spread", good)):
        dirs = np.broadcast_to(light_dirs, (n, 8, 3)).copy()
        irr = np.ones((n, 8, 3))
        obs = _render(normals, albedo, dirs, irr) * (1 + 0.01 * rng.standard_normal((n, 8, 3)))
        obs = np.clip(obs, 0.0, None)
        for estimator in (ps.ps_least_squares, ps.ps_robust):
            r = estimator(obs, dirs, irr, noise_floor=0.01)
            for value in (r.normal, r.albedo, r.confidence, r.std_deg):
                assert np.isfinite(value).all()
            assert np.allclose(np.linalg.norm(r.normal, axis=1), 1.0)
            confidences[name, estimator.__name__] = float(np.median(r.confidence))
    for est in ("ps_least_squares", "ps_robust"):
        assert confidences["coplanar", est] < 0.05
        assert confidences["spread", est] > 0.5


def test_robust_rejects_shadows_and_highlights_that_ruin_least_squares():
    rng = np.random.default_rng(5)
    n, k = 3000, 16
    normals = _hemisphere_dirs(rng, n, 30.0)
    albedo = rng.uniform(0.2, 0.7, (n, 3))
    light_dirs = _hemisphere_dirs(rng, k, 70.0)
    dirs = np.broadcast_to(light_dirs, (n, k, 3)).copy()
    irr = np.ones((n, k, 3))
    obs = _render(normals, albedo, dirs, irr)
    # Unflagged cast shadows on 2 lights per pixel and a highlight 4x the diffuse on 2 others.
    order = np.argsort(rng.random((n, k)), axis=1)
    rows = np.arange(n)[:, None]
    obs[rows, order[:, :2]] = 0.0
    obs[rows, order[:, 2:4]] *= 5.0
    obs = obs * (1 + 0.003 * rng.standard_normal(obs.shape))
    ls = ps.ps_least_squares(obs, dirs, irr)
    rob = ps.ps_robust(obs, dirs, irr)
    ls_err = ps.angular_error_deg(ls.normal, normals)
    rob_err = ps.angular_error_deg(rob.normal, normals)
    assert np.median(rob_err) < 0.5 and np.percentile(rob_err, 95) < 2.0
    assert np.median(ls_err) > 5.0


def test_extremes_stay_finite_with_zero_confidence():
    n, k = 6, 5
    rng = np.random.default_rng(6)
    dirs = np.broadcast_to(_hemisphere_dirs(rng, k, 50.0), (n, k, 3)).copy()
    irr = np.ones((n, k, 3))
    obs = np.zeros((n, k, 3))  # pixel 0: all in shadow
    obs[1] = 1.0  # pixel 1: every observation saturated
    obs[2] = np.nan  # pixel 2: garbage
    obs[3, :, 0] = np.inf
    obs[4] = 0.3
    irr[4] = 0.0  # pixel 4: no light reaches it
    obs[5, :2] = 0.4  # pixel 5: only two usable lights
    fallback = np.tile([0.0, 0.0, 1.0], (n, 1))
    for estimator in (ps.ps_least_squares, ps.ps_robust):
        r = estimator(obs, dirs, irr, fallback=fallback)
        for value in (r.normal, r.albedo, r.confidence, r.std_deg):
            assert np.isfinite(value).all(), estimator.__name__
        assert np.allclose(np.linalg.norm(r.normal, axis=1), 1.0)
        assert r.confidence[[0, 2, 4]].max() == 0.0
    rob = ps.ps_robust(obs, dirs, irr, fallback=fallback)
    assert rob.confidence[[1, 5]].max() == 0.0  # saturated; too few lights
    assert np.allclose(rob.normal[[0, 1, 2, 4, 5]], [0.0, 0.0, 1.0])
    # No lights at all, and coincident lights.
    empty = ps.ps_robust(np.zeros((3, 0, 3)), np.zeros((3, 0, 3)), np.zeros((3, 0, 3)))
    assert np.isfinite(empty.normal).all() and (empty.confidence == 0).all()
    same = np.broadcast_to([0.0, 0.0, 1.0], (3, 4, 3)).copy()
    r = ps.ps_least_squares(np.full((3, 4, 3), 0.5), same, np.ones((3, 4, 3)))
    assert np.isfinite(r.normal).all() and r.confidence.max() < 0.01
    with pytest.raises(ValueError):
        ps.LightSet.from_lists(directions=[[0.0, 0.0, 0.0]])


def test_fusion_follows_confidence():
    ps_n = np.array([[0.0, 0.0, 1.0]] * 3)
    mesh_n = ps.normalize(np.array([[0.0, 1.0, 1.0]] * 3))
    fused, conf = ps.fuse_normals(ps_n, np.array([1.0, 0.0, np.nan]), mesh_n, np.ones(3), mesh_weight=0.2)
    assert np.isfinite(fused).all() and np.isfinite(conf).all()
    assert ps.angular_error_deg(fused[0], ps_n[0]) < 10.0
    assert ps.angular_error_deg(fused[1], mesh_n[1]) < 1e-9
    assert ps.angular_error_deg(fused[2], mesh_n[2]) < 1e-9
    assert conf[0] == 1.0 and abs(conf[1] - 0.2) < 1e-12
