"""Stress: photometric stereo (stages.photometric) on degenerate light sets and pixels: finite unit
normals, confidence in [0, 1] and low or zero where the data cannot fix the normal, never NaN."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from stages import photometric as ps

N_PIX, K = 64, 8
NORMAL = ps.normalize(np.array([0.2, 0.3, 1.0]))
FALLBACK = np.array([0.0, 0.0, 1.0])
ESTIMATORS = [ps.ps_least_squares, ps.ps_robust]


def _coplanar_lights(elevation: float) -> np.ndarray:
    """K lights spread in azimuth over ±60° in the x-z plane, alternately `elevation` radians above
    and below it: the normal's y component is observable only through sin(elevation)."""
    az = np.radians(np.linspace(-60, 60, K))
    el = elevation * np.where(np.arange(K) % 2, 1.0, -1.0)
    return np.stack([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)], axis=1)


def _observe(lights: np.ndarray, albedo: float = 0.5, noise: float = 0.01, seed: int = 0):
    rng = np.random.default_rng(seed)
    dirs = np.broadcast_to(lights, (N_PIX, K, 3)).copy()
    irr = np.ones((N_PIX, K, 3))
    shade = np.clip(dirs @ NORMAL, 0.0, None)[..., None]
    obs = albedo * shade * irr * (1 + noise * rng.standard_normal((N_PIX, K, 3)))
    return np.clip(obs, 0.0, None), dirs, irr


def _check_sane(r: ps.PSResult, n: int = N_PIX) -> None:
    for value in (r.normal, r.albedo, r.confidence, r.std_deg):
        assert np.isfinite(value).all()
    assert r.normal.shape == (n, 3) and np.allclose(np.linalg.norm(r.normal, axis=1), 1.0)
    assert ((r.confidence >= 0) & (r.confidence <= 1)).all() and (r.albedo >= 0).all()
    assert ((r.std_deg >= 0) & (r.std_deg <= 180)).all()


@pytest.mark.parametrize("estimator", ESTIMATORS, ids=lambda e: e.__name__)
@pytest.mark.parametrize("elevation", [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 1e-3])
def test_near_coplanar_lights_give_low_confidence(estimator, elevation):
    obs, dirs, irr = _observe(_coplanar_lights(elevation))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow or invalid-value warnings either
        r = estimator(obs, dirs, irr, fallback=FALLBACK)
    _check_sane(r)
    # Measured: confidence ≤ 7e-4 and predicted std ≥ 120° up to 1e-3 rad (0.06°) off the plane.
    assert r.confidence.max() < 0.01
    assert np.median(r.std_deg) > 60.0


@pytest.mark.parametrize("estimator", ESTIMATORS, ids=lambda e: e.__name__)
def test_well_spread_lights_are_confident_for_contrast(estimator):
    """The same scene with lights 0.1 rad off the plane (≈ 6°) is already well conditioned: the
    confidence above is low because of the geometry, not because it is always low."""
    obs, dirs, irr = _observe(_coplanar_lights(0.1))
    r = estimator(obs, dirs, irr, fallback=FALLBACK)
    _check_sane(r)
    assert np.median(r.confidence) > 0.5 and np.median(ps.angular_error_deg(r.normal, NORMAL)) < 2.0


@pytest.mark.parametrize("estimator, level", [
    (ps.ps_least_squares, 0.0), (ps.ps_robust, 0.0), (ps.ps_robust, 1e-300), (ps.ps_robust, 1e-12),
    (ps.ps_robust, 1e-3),  # below dark_level = 0.002: a shadowed pixel's sensor noise
], ids=["ls-black", "robust-black", "robust-1e-300", "robust-1e-12", "robust-noise-floor"])
def test_all_shadow_pixels_get_the_fallback_with_zero_confidence(estimator, level):
    """Least squares has no dark-pixel handling by contract (the baseline): a uniform faint pixel
    fits a normal there, so only the exactly black pixel is checked for it."""
    lights = ps.normalize(np.random.default_rng(1).normal(size=(K, 3)) * [1, 1, 0.3] + [0, 0, 1])
    dirs = np.broadcast_to(lights, (N_PIX, K, 3)).copy()
    irr = np.ones((N_PIX, K, 3))
    obs = np.full((N_PIX, K, 3), level)
    r = estimator(obs, dirs, irr, fallback=FALLBACK)
    _check_sane(r)
    assert (r.confidence == 0).all() and (r.albedo == 0).all()
    assert np.array_equal(r.normal, np.broadcast_to(FALLBACK, (N_PIX, 3)))
    assert (r.std_deg == 180.0).all()


def test_pixels_shadowed_for_every_light_by_visibility_get_zero_confidence():
    obs, dirs, irr = _observe(_coplanar_lights(0.5))
    valid = np.zeros((N_PIX, K), bool)  # ray-cast shadows: no light reaches these points
    r = ps.ps_robust(obs, dirs, irr, valid, fallback=FALLBACK)
    _check_sane(r)
    assert (r.confidence == 0).all() and (r.used == 0).all()
    assert np.array_equal(r.normal, np.broadcast_to(FALLBACK, (N_PIX, 3)))


@pytest.mark.parametrize("saturated_lights", [K, K - 2, K - 3])
def test_saturated_pixels(saturated_lights):
    """ps_robust drops saturated observations: a pixel with fewer than min_lights = 3 left keeps the
    fallback at confidence 0; with 3 left it still solves the normal (3 exact lights)."""
    lights = ps.normalize(np.array([[0.5, 0.0, 1.0], [-0.3, 0.5, 1.0], [-0.3, -0.5, 1.0], [0.0, 0.0, 1.0],
                                    [0.4, 0.4, 1.0], [-0.4, 0.2, 1.0], [0.2, -0.5, 1.0], [0.6, -0.2, 1.0]]))
    obs, dirs, irr = _observe(lights, noise=0.0)
    obs[:, K - saturated_lights:] = 1.0  # clipped at the sensor's white level
    r = ps.ps_robust(obs, dirs, irr, fallback=FALLBACK)
    _check_sane(r)
    left = K - saturated_lights
    if left < 3:
        assert (r.confidence == 0).all()
        assert np.array_equal(r.normal, np.broadcast_to(FALLBACK, (N_PIX, 3)))
    else:
        assert (r.used == left).all()
        assert ps.angular_error_deg(r.normal, NORMAL).max() < 1e-6
        assert np.allclose(r.albedo, 0.5, rtol=1e-6)
        # Three lights leave no residual: confident, but less so than with all eight.
        full = ps.ps_robust(_observe(lights, noise=0.0)[0], dirs, irr, fallback=FALLBACK)
        assert 0.0 < r.confidence.max() < full.confidence.min()


@pytest.mark.parametrize("estimator", ESTIMATORS, ids=lambda e: e.__name__)
def test_saturated_and_dark_garbage_inputs_of_any_magnitude_stay_finite(estimator):
    lights = _coplanar_lights(0.4)
    dirs = np.broadcast_to(lights, (6, K, 3)).copy()
    irr = np.ones((6, K, 3))
    obs = np.stack([np.full((K, 3), v) for v in (1.0, 1e300, 1e-300, -1.0, np.inf, np.nan)])
    with np.errstate(over="ignore"):  # 1e300 overflows in intermediate norms; results stay finite
        r = estimator(obs, dirs, irr, fallback=FALLBACK)
    _check_sane(r, 6)
    assert r.confidence[5] == 0.0  # NaN observations read as black
    if estimator is ps.ps_least_squares:  # 1e-300 is below its irradiance-ratio scale: no solution
        assert r.confidence[2] == 0.0
    if estimator is ps.ps_robust:  # saturated, dark or negative (dark-subtracted noise): none usable
        assert r.confidence.max() == 0.0


def test_a_point_light_at_the_surface_point_is_ignored_not_nan():
    lights = ps.LightSet.from_lists(positions=[[0.0, 0.0, 0.0], [1.0, 0.0, 2.0], [-1.0, 0.5, 2.0], [0.0, -1.0, 2.0],
                                               [0.3, 0.3, 2.0]])
    dirs, irr, dist = ps.light_geometry(lights, np.zeros((4, 3)))
    assert np.isfinite(dirs).all() and np.isfinite(irr).all() and (dist[:, 0] == 0).all()
    assert (dirs[:, 0] == 0).all()  # no direction to a light sitting on the point
    shade = np.clip(dirs @ NORMAL, 0, None)[..., None]
    obs = 0.4 * shade * irr
    r = ps.ps_least_squares(obs, dirs, irr, fallback=FALLBACK)
    _check_sane(r, 4)
    assert (r.used == 4).all() and ps.angular_error_deg(r.normal, NORMAL).max() < 1e-6


def test_fusion_of_degenerate_estimates_falls_back_to_the_mesh():
    mesh = ps.normalize(np.array([[0.0, 1.0, 1.0]] * 4))
    ps_n = np.array([[np.nan, 0, 1], [0, 0, 0], [0, 0, 1], [np.inf, 0, 0]])
    with np.errstate(over="ignore", invalid="ignore"):
        fused, conf = ps.fuse_normals(ps_n, np.array([np.nan, 0.0, 0.0, 1.0]), mesh, np.ones(4), mesh_weight=0.2)
    assert np.isfinite(fused).all() and np.isfinite(conf).all()
    assert np.allclose(np.linalg.norm(fused, axis=1), 1.0)
    assert ps.angular_error_deg(fused[:3], mesh[:3]).max() < 1e-9
    assert np.allclose(conf[:3], 0.2)
